"""A SUMO network turned into map tensors once, cached on disk by the network file's hash.

Lanes (normal and internal junction lanes) are resampled by arc length and cut into pieces of at
most `P` points, so every lane polyline token has bounded extent. Everything is vectorised: one
pass of numpy over all lanes' points, no Python loop over sample points.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import tempfile
import xml.sax
from pathlib import Path

import numpy as np

from bridge.convert import to_scene, vclass_to_agent_type
from bridge.errors import InputError
from model.data.lanes import resample_polylines
from model.scene import LANE_ATTR_DIM, LANE_ATTR_SPEED, LANE_ATTR_WIDTH, NUM_AGENT_TYPES

log = logging.getLogger(__name__)

CACHE_VERSION = 3

# Vehicle classes that make a lane "drivable" for road traffic (the model's agent types).
ROAD_CLASSES = ("passenger", "truck", "bus", "delivery", "motorcycle", "bicycle")


@dataclasses.dataclass(frozen=True)
class MapTensors:
    """The static map of one network, in the scene frame (network coordinates minus `origin`).

    Attributes:
        origin: [2] f64, network coordinates (m) of the scene frame's origin (the network's centre).
        lane_xy: [L, P, 2] f32, m, resampled points of each lane piece, driving order.
        lane_valid: [L, P] bool, the point exists.
        lane_attr: [L, LANE_ATTR_DIM] f32, see model.scene.
        lane_of_piece: [L] i64, index into `lane_ids` of the lane each piece was cut from.
        lane_ids: [N_lanes] str, SUMO lane ids (drivable lanes only, normal and internal).
        lane_shapes: list of [P_i, 2] f64 arrays, the original SUMO shapes in network coordinates.
        lane_width: [N_lanes] f32, m.
        lane_length: [N_lanes] f32, m (SUMO's lane length).
        junction_shapes: list of [N_j, 2] f64 polygons (network coordinates) of junction areas.
        bounds: [4] f64, (xmin, ymin, xmax, ymax) of the network (m).
        key: the network file's hash and the resampling settings (the scenes' `map_key`).
    """

    origin: np.ndarray
    lane_xy: np.ndarray
    lane_valid: np.ndarray
    lane_attr: np.ndarray
    lane_of_piece: np.ndarray
    lane_ids: np.ndarray
    lane_shapes: list
    lane_width: np.ndarray
    lane_length: np.ndarray
    junction_shapes: list
    bounds: np.ndarray
    key: str = ""

    @property
    def num_pieces(self) -> int:
        return int(self.lane_xy.shape[0])


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:24]


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tsdit-sumo"


def _read_sumolib(net_file: Path):
    import sumolib  # the bridge's only reader of .net.xml files

    try:
        return sumolib.net.readNet(str(net_file), withInternal=True)
    except (xml.sax.SAXException, ValueError, KeyError, IndexError) as e:
        raise InputError(str(net_file), f"cannot read network ({type(e).__name__}: {e})") from None


def build_map(net_file: Path, spacing: float = 2.0, points: int = 16) -> MapTensors:
    """Read a .net.xml with sumolib and build its MapTensors (no cache)."""
    net = _read_sumolib(net_file)
    ids, shapes, widths, lengths, speeds, internal, allows = [], [], [], [], [], [], []
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        if func in ("walkingarea", "crossing"):
            continue
        for lane in edge.getLanes():
            allowed = [c for c in ROAD_CLASSES if lane.allows(c)]
            if not allowed:
                continue
            shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
            if len(shape) < 2:
                continue
            types = np.zeros(NUM_AGENT_TYPES, dtype=np.float32)
            types[[vclass_to_agent_type(c) for c in allowed]] = 1.0
            ids.append(lane.getID())
            shapes.append(shape)
            widths.append(lane.getWidth())
            lengths.append(lane.getLength())
            speeds.append(lane.getSpeed())
            internal.append(func == "internal")
            allows.append(types)
    if not ids:
        raise InputError(str(net_file), "the network has no drivable lanes")
    xmin, ymin, xmax, ymax = net.getBoundary()
    origin = np.array([(xmin + xmax) / 2.0, (ymin + ymax) / 2.0], dtype=np.float64)
    xy, valid, poly = resample_polylines(shapes, spacing, points)
    internal_a = np.asarray(internal)
    attr = np.zeros((len(poly), LANE_ATTR_DIM), dtype=np.float32)
    attr[:, 0] = ~internal_a[poly]
    attr[:, 1] = internal_a[poly]
    attr[:, 2 : 2 + NUM_AGENT_TYPES] = np.stack(allows)[poly]
    attr[:, LANE_ATTR_SPEED] = np.asarray(speeds, dtype=np.float32)[poly]
    attr[:, LANE_ATTR_WIDTH] = np.asarray(widths, dtype=np.float32)[poly]
    junctions = []
    for node in net.getNodes():
        shape = node.getShape()
        if shape and len(shape) >= 3:
            junctions.append(np.asarray(shape, dtype=np.float64)[:, :2])
    lane_xy = to_scene(xy, origin)
    lane_xy[~valid] = 0.0
    return MapTensors(
        origin=origin,
        lane_xy=lane_xy,
        lane_valid=valid,
        lane_attr=attr,
        lane_of_piece=poly.astype(np.int64),
        lane_ids=np.asarray(ids),
        lane_shapes=shapes,
        lane_width=np.asarray(widths, dtype=np.float32),
        lane_length=np.asarray(lengths, dtype=np.float32),
        junction_shapes=junctions,
        bounds=np.array([xmin, ymin, xmax, ymax], dtype=np.float64),
    )


def _ragged_save(shapes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lens = np.array([len(s) for s in shapes], dtype=np.int64)
    flat = np.concatenate(shapes) if shapes else np.zeros((0, 2))
    return flat, lens


def _ragged_load(flat: np.ndarray, lens: np.ndarray) -> list[np.ndarray]:
    return np.split(flat, np.cumsum(lens)[:-1]) if len(lens) else []


def load_map(
    net_file: Path, cache_dir: Path | None = None, spacing: float = 2.0, points: int = 16
) -> MapTensors:
    """MapTensors for `net_file`, from the on-disk cache when the file's hash and settings match."""
    cache_dir = default_cache_dir() if cache_dir is None else cache_dir
    key = f"{_file_hash(net_file)}-s{spacing:g}-p{points}-v{CACHE_VERSION}"
    path = cache_dir / f"map-{key}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                return MapTensors(
                    origin=z["origin"], lane_xy=z["lane_xy"], lane_valid=z["lane_valid"],
                    lane_attr=z["lane_attr"], lane_of_piece=z["lane_of_piece"], lane_ids=z["lane_ids"],
                    lane_shapes=_ragged_load(z["shapes_flat"], z["shapes_len"]),
                    lane_width=z["lane_width"], lane_length=z["lane_length"],
                    junction_shapes=_ragged_load(z["junctions_flat"], z["junctions_len"]),
                    bounds=z["bounds"], key=key,
                )  # fmt: skip
        except (OSError, KeyError, ValueError) as e:
            log.warning("ignoring unreadable map cache %s (%s)", path, e)
    m = dataclasses.replace(build_map(net_file, spacing, points), key=key)
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        sf, sl = _ragged_save(m.lane_shapes)
        jf, jl = _ragged_save(m.junction_shapes)
        fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f, origin=m.origin, lane_xy=m.lane_xy, lane_valid=m.lane_valid, lane_attr=m.lane_attr,
                lane_of_piece=m.lane_of_piece, lane_ids=m.lane_ids, shapes_flat=sf, shapes_len=sl,
                lane_width=m.lane_width, lane_length=m.lane_length, junctions_flat=jf,
                junctions_len=jl, bounds=m.bounds,
            )  # fmt: skip
        os.replace(tmp, path)
    except OSError as e:  # a read-only or full cache directory costs speed, never the run
        log.warning("could not write map cache %s (%s)", path, e)
    return m
