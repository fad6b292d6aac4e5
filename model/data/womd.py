"""Waymo Open Motion Dataset `Scenario` TFRecords -> shards, without TensorFlow or the waymo package.

Two small readers do the work:

* TFRecord framing: records of `uint64 length | uint32 masked crc32c(length) | data | uint32 masked
  crc32c(data)`, little endian; both CRCs are checked by default (pure-Python CRC-32C).
* A protobuf wire-format decoder (varint, 64-bit, length-delimited, 32-bit; packed or unpacked
  repeated scalars) with a hand-written schema of the fields used, by field number from the public
  `scenario.proto` / `map.proto`:

      Scenario: 1 timestamps_seconds (double*), 2 tracks (Track*), 4 objects_of_interest (int32*),
                5 scenario_id (string), 6 sdc_track_index, 7 dynamic_map_states*, 8 map_features*,
                10 current_time_index, 11 tracks_to_predict (RequiredPrediction*: 1 track_index,
                2 difficulty)
      Track: 1 id, 2 object_type (1 vehicle, 2 pedestrian, 3 cyclist, 4 other), 3 states (ObjectState*)
      ObjectState: 2/3/4 center_x/y/z (double), 5/6/7 length/width/height, 8 heading, 9/10 velocity_x/y
                (float), 11 valid (bool)
      DynamicMapState: 1 lane_states (TrafficSignalLaneState*: 1 lane, 2 state, 3 stop_point MapPoint)
      MapFeature: 1 id, 3 lane (LaneCenter: 1 speed_limit_mph, 2 type (3 = bike lane), 3 interpolating,
                8 polyline (MapPoint*: 1/2/3 x/y/z double), 9 entry_lanes, 10 exit_lanes (int64*))

Unknown fields are skipped, so newer files with more fields still read.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from model.data.lanes import (
    MPH_TO_MPS,
    WAYMO_LICENCE,
    DataImportError,
    RawScene,
    agent_size_and_type,
    default_currents,
    lane_attr_rows,
    vehicle_lane_allows,
    write_scenes,
)
from model.scene import NUM_AGENT_TYPES, AgentType, SignalState

log = logging.getLogger(__name__)


class _WireError(ValueError):
    """Malformed protobuf or TFRecord bytes (turned into a DataImportError naming the file)."""


# ---- CRC-32C (Castagnoli), as TFRecord uses it --------------------------------------------------
def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


def crc32c(data: bytes | memoryview) -> int:
    """CRC-32C of `data` (check value: crc32c(b"123456789") == 0xE3069283)."""
    crc = 0xFFFFFFFF
    table = _CRC_TABLE
    for b in bytes(data):
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | memoryview) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_tfrecord(path: str | Path, verify_crc: bool = True) -> Iterator[bytes]:
    """The records of a TFRecord file (uncompressed). Raises DataImportError on bad framing/CRC."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise DataImportError(path, f"cannot read ({e.strerror or e})") from None
    pos, n = 0, len(buf)
    while pos < n:
        if n - pos < 12:
            raise DataImportError(path, f"truncated record header at byte {pos}")
        (length,) = struct.unpack_from("<Q", buf, pos)
        (len_crc,) = struct.unpack_from("<I", buf, pos + 8)
        if verify_crc and masked_crc32c(buf[pos : pos + 8]) != len_crc:
            raise DataImportError(path, f"length CRC mismatch at byte {pos} (not a TFRecord file?)")
        start, end = pos + 12, pos + 12 + length
        if end + 4 > n:
            raise DataImportError(path, f"truncated record at byte {pos} ({length} bytes announced)")
        data = buf[start:end]
        (data_crc,) = struct.unpack_from("<I", buf, end)
        if verify_crc and masked_crc32c(data) != data_crc:
            raise DataImportError(path, f"data CRC mismatch in the record at byte {pos}")
        yield data
        pos = end + 4


# ---- protobuf wire format ------------------------------------------------------------------------
def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end:
            raise _WireError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise _WireError("varint longer than 10 bytes")


def _fields(buf: bytes, pos: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """(field number, wire type, a, b) per field in buf[pos:end]: wire 0 a=value; wire 1/5 a=offset of
    the 8/4 bytes; wire 2 a, b = start, end of the payload."""
    while pos < end:
        key, pos = _varint(buf, pos, end)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, pos = _varint(buf, pos, end)
            yield field, 0, v, 0
        elif wt == 1:
            if pos + 8 > end:
                raise _WireError("truncated 64-bit field")
            yield field, 1, pos, 0
            pos += 8
        elif wt == 2:
            ln, pos = _varint(buf, pos, end)
            if pos + ln > end:
                raise _WireError(f"length-delimited field {field} runs past its message")
            yield field, 2, pos, pos + ln
            pos += ln
        elif wt == 5:
            if pos + 4 > end:
                raise _WireError("truncated 32-bit field")
            yield field, 5, pos, 0
            pos += 4
        else:
            raise _WireError(f"unsupported wire type {wt} (field {field})")
    if pos != end:
        raise _WireError("message overruns its length")


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _double(buf: bytes, wt: int, a: int) -> float:
    if wt != 1:
        raise _WireError(f"expected a double, got wire type {wt}")
    return struct.unpack_from("<d", buf, a)[0]


def _float(buf: bytes, wt: int, a: int) -> float:
    if wt != 5:
        raise _WireError(f"expected a float, got wire type {wt}")
    return struct.unpack_from("<f", buf, a)[0]


def _int(wt: int, a: int) -> int:
    if wt != 0:
        raise _WireError(f"expected a varint, got wire type {wt}")
    return _signed(a)


def _repeated_int(buf: bytes, wt: int, a: int, b: int, out: list) -> None:
    if wt == 0:
        out.append(_signed(a))
    elif wt == 2:  # packed
        pos = a
        while pos < b:
            v, pos = _varint(buf, pos, b)
            out.append(_signed(v))
    else:
        raise _WireError(f"expected repeated varints, got wire type {wt}")


def _repeated_double(buf: bytes, wt: int, a: int, b: int, out: list) -> None:
    if wt == 1:
        out.append(struct.unpack_from("<d", buf, a)[0])
    elif wt == 2:  # packed
        if (b - a) % 8:
            raise _WireError("packed doubles with a length not a multiple of 8")
        out.extend(struct.unpack_from(f"<{(b - a) // 8}d", buf, a))
    else:
        raise _WireError(f"expected repeated doubles, got wire type {wt}")


# ---- schema ------------------------------------------------------------------------------------
_STATE_FIELDS = 10  # center_x, center_y, center_z, length, width, height, heading, vx, vy, valid


def _object_state(buf: bytes, s: int, e: int) -> list[float]:
    out = [0.0] * _STATE_FIELDS
    for f, wt, a, _ in _fields(buf, s, e):
        if 2 <= f <= 4:
            out[f - 2] = _double(buf, wt, a)
        elif 5 <= f <= 10:
            out[f - 2] = _float(buf, wt, a)
        elif f == 11:
            out[9] = float(_int(wt, a) != 0)
    return out


@dataclasses.dataclass
class WomdTrack:
    id: int
    object_type: int  # 0 unset, 1 vehicle, 2 pedestrian, 3 cyclist, 4 other
    states: np.ndarray  # [T, 10] f64: center_x/y/z, length, width, height, heading, velocity_x/y, valid


@dataclasses.dataclass
class WomdLane:
    id: int
    speed_limit_mph: float
    type: int  # 0 undefined, 1 freeway, 2 surface street, 3 bike lane
    interpolating: bool
    polyline: np.ndarray  # [N, 3] f64
    entry_lanes: list[int]
    exit_lanes: list[int]


@dataclasses.dataclass
class WomdLaneState:
    lane: int
    state: int  # TrafficSignalLaneState.State
    stop_point: tuple[float, float, float]


@dataclasses.dataclass
class WomdScenario:
    """The decoded fields of one `Scenario` message."""

    scenario_id: str
    timestamps_seconds: np.ndarray  # [T]
    current_time_index: int
    tracks: list[WomdTrack]
    dynamic_map_states: list[list[WomdLaneState]]  # [T] lists
    lanes: list[WomdLane]  # the lane map features (other feature kinds are counted only)
    num_map_features: int
    sdc_track_index: int
    tracks_to_predict: list[tuple[int, int]]  # (track_index, difficulty)
    objects_of_interest: list[int]


def _track(buf: bytes, s: int, e: int) -> WomdTrack:
    tid, ttype, states = 0, 0, []
    for f, wt, a, b in _fields(buf, s, e):
        if f == 1:
            tid = _int(wt, a)
        elif f == 2:
            ttype = _int(wt, a)
        elif f == 3 and wt == 2:
            states.append(_object_state(buf, a, b))
    arr = np.asarray(states, np.float64).reshape(len(states), _STATE_FIELDS)
    return WomdTrack(tid, ttype, arr)


def _map_point(buf: bytes, s: int, e: int) -> tuple[float, float, float]:
    p = [0.0, 0.0, 0.0]
    for f, wt, a, _ in _fields(buf, s, e):
        if 1 <= f <= 3:
            p[f - 1] = _double(buf, wt, a)
    return p[0], p[1], p[2]


def _lane_center(buf: bytes, s: int, e: int, fid: int) -> WomdLane:
    speed, ltype, interp, poly, entry, exit_ = 0.0, 0, False, [], [], []
    for f, wt, a, b in _fields(buf, s, e):
        if f == 1:
            speed = _double(buf, wt, a)
        elif f == 2:
            ltype = _int(wt, a)
        elif f == 3:
            interp = _int(wt, a) != 0
        elif f == 8 and wt == 2:
            poly.append(_map_point(buf, a, b))
        elif f == 9:
            _repeated_int(buf, wt, a, b, entry)
        elif f == 10:
            _repeated_int(buf, wt, a, b, exit_)
    return WomdLane(fid, speed, ltype, interp, np.asarray(poly, np.float64).reshape(-1, 3), entry, exit_)


def _map_feature(buf: bytes, s: int, e: int) -> WomdLane | None:
    fid, lane_span = 0, None
    for f, wt, a, b in _fields(buf, s, e):
        if f == 1:
            fid = _int(wt, a)
        elif f == 3 and wt == 2:
            lane_span = (a, b)
    return None if lane_span is None else _lane_center(buf, *lane_span, fid)


def _lane_state(buf: bytes, s: int, e: int) -> WomdLaneState:
    lane, state, stop = 0, 0, (0.0, 0.0, 0.0)
    for f, wt, a, b in _fields(buf, s, e):
        if f == 1:
            lane = _int(wt, a)
        elif f == 2:
            state = _int(wt, a)
        elif f == 3 and wt == 2:
            stop = _map_point(buf, a, b)
    return WomdLaneState(lane, state, stop)


def _dynamic_map_state(buf: bytes, s: int, e: int) -> list[WomdLaneState]:
    return [_lane_state(buf, a, b) for f, wt, a, b in _fields(buf, s, e) if f == 1 and wt == 2]


def _required_prediction(buf: bytes, s: int, e: int) -> tuple[int, int]:
    idx, diff = 0, 0
    for f, wt, a, _ in _fields(buf, s, e):
        if f == 1:
            idx = _int(wt, a)
        elif f == 2:
            diff = _int(wt, a)
    return idx, diff


def parse_scenario(data: bytes) -> WomdScenario:
    """Decode one serialized `Scenario` message (raises ValueError on malformed bytes)."""
    ts: list[float] = []
    sid, cur, sdc = "", 0, -1
    tracks, dyn, lanes, ttp, ooi = [], [], [], [], []
    n_features = 0
    for f, wt, a, b in _fields(data, 0, len(data)):
        if f == 1:
            _repeated_double(data, wt, a, b, ts)
        elif f == 2 and wt == 2:
            tracks.append(_track(data, a, b))
        elif f == 4:
            _repeated_int(data, wt, a, b, ooi)
        elif f == 5 and wt == 2:
            try:
                sid = data[a:b].decode("utf-8")
            except UnicodeDecodeError:
                raise _WireError("scenario_id is not UTF-8") from None
        elif f == 6:
            sdc = _int(wt, a)
        elif f == 7 and wt == 2:
            dyn.append(_dynamic_map_state(data, a, b))
        elif f == 8 and wt == 2:
            n_features += 1
            lane = _map_feature(data, a, b)
            if lane is not None:
                lanes.append(lane)
        elif f == 10:
            cur = _int(wt, a)
        elif f == 11 and wt == 2:
            ttp.append(_required_prediction(data, a, b))
    return WomdScenario(sid, np.asarray(ts, np.float64), cur, tracks, dyn, lanes, n_features, sdc, ttp, ooi)


def read_scenarios(path: str | Path, verify_crc: bool = True) -> Iterator[WomdScenario]:
    """Every `Scenario` in a TFRecord file."""
    for i, rec in enumerate(read_tfrecord(path, verify_crc)):
        try:
            sc = parse_scenario(rec)
        except (_WireError, struct.error, IndexError) as e:
            raise DataImportError(path, f"record {i}: not a Waymo Scenario message ({e})") from None
        if not sc.tracks or len(sc.timestamps_seconds) == 0:
            raise DataImportError(path, f"record {i}: no tracks or timestamps (not a Waymo Scenario?)")
        yield sc


# ---- to RawScene -------------------------------------------------------------------------------
# TrafficSignalLaneState.State -> SignalState
_SIGNAL = {0: SignalState.OFF, 1: SignalState.RED, 2: SignalState.YELLOW, 3: SignalState.GREEN,
           4: SignalState.RED, 5: SignalState.YELLOW, 6: SignalState.GREEN, 7: SignalState.RED,
           8: SignalState.YELLOW}  # fmt: skip
_TYPES = {2: AgentType.PEDESTRIAN, 3: AgentType.BICYCLE}  # 1 vehicle: by length; 0/4 dropped


def step_length(ts: np.ndarray, default: float = 0.1) -> float:
    if len(ts) < 2:
        return default
    return float(np.round(np.median(np.diff(ts)), 4))


def scenario_to_raw(sc: WomdScenario, source: str, stride: int | None = None) -> tuple[RawScene, int]:
    """A RawScene from a decoded Scenario, and how many tracks were dropped (type unset/other).
    `stride`: one window every `stride` steps from the current step (default: one window)."""
    t_n = len(sc.timestamps_seconds)
    keep = [i for i, tr in enumerate(sc.tracks) if tr.object_type in (1, 2, 3)]
    for i in keep:
        if len(sc.tracks[i].states) != t_n:
            raise DataImportError(source, f"scenario {sc.scenario_id}: track {sc.tracks[i].id} has "
                                  f"{len(sc.tracks[i].states)} states for {t_n} timestamps")  # fmt: skip
    st = np.stack([sc.tracks[i].states for i in keep]) if keep else np.zeros((0, t_n, _STATE_FIELDS))
    valid = st[..., 9] > 0.5
    sizes, types = [], []
    for k, i in enumerate(keep):
        kind = {1: "vehicle", 2: "pedestrian", 3: "cyclist"}[sc.tracks[i].object_type]
        ln, wd, t = agent_size_and_type(st[k, :, 3], st[k, :, 4], valid[k], sc.current_time_index, kind)
        sizes.append((ln, wd))
        types.append(t)

    polys = [ln.polyline[:, :2] for ln in sc.lanes]
    bike = np.array([ln.type == 3 for ln in sc.lanes], bool)
    allows = np.tile(vehicle_lane_allows(), (len(sc.lanes), 1))
    only_bike = np.zeros(NUM_AGENT_TYPES, bool)
    only_bike[AgentType.BICYCLE] = True
    allows[bike] = only_bike
    attr = lane_attr_rows(
        len(sc.lanes),
        speed_mps=np.array([ln.speed_limit_mph * MPH_TO_MPS for ln in sc.lanes]),
        internal=np.array([ln.interpolating for ln in sc.lanes], bool),
        allows=allows,
    )

    sig_lanes: list[int] = []
    sig_xy: dict[int, tuple[float, float]] = {}
    for step in sc.dynamic_map_states:
        for ls in step:
            if ls.lane not in sig_xy:
                sig_lanes.append(ls.lane)
                sig_xy[ls.lane] = ls.stop_point[:2]
    row = {lane: r for r, lane in enumerate(sig_lanes)}
    sig_state = np.zeros((len(sig_lanes), t_n), np.int64)
    for t, step in enumerate(sc.dynamic_map_states[:t_n]):
        for ls in step:
            sig_state[row[ls.lane], t] = int(_SIGNAL.get(ls.state, SignalState.OFF))

    track_ids = [sc.tracks[i].id for i in keep]
    raw = RawScene(
        scene_id=sc.scenario_id or Path(source).stem, source=source,
        dt=step_length(sc.timestamps_seconds), xy=st[..., :2], yaw=st[..., 6],
        speed=np.hypot(st[..., 7], st[..., 8]), valid=valid,
        size=np.asarray(sizes, np.float64).reshape(-1, 2), agent_type=np.asarray(types, np.int64),
        agent_ids=track_ids, lanes=polys, lane_ids=[ln.id for ln in sc.lanes], lane_attr=attr,
        lane_next={ln.id: ln.exit_lanes for ln in sc.lanes},
        signal_xy=np.asarray([sig_xy[k] for k in sig_lanes], np.float64).reshape(-1, 2),
        signal_state=sig_state, signal_lane=sig_lanes,
        currents=default_currents(t_n, stride, current=sc.current_time_index),
        extra={
            "lane_prev": {str(ln.id): ln.entry_lanes for ln in sc.lanes},
            "sdc_track_id": sc.tracks[sc.sdc_track_index].id if 0 <= sc.sdc_track_index < len(sc.tracks) else None,
            "tracks_to_predict_ids": [sc.tracks[i].id for i, _ in sc.tracks_to_predict if 0 <= i < len(sc.tracks)],
            "objects_of_interest": sc.objects_of_interest,
            "current_time_index": sc.current_time_index,
        },
    )  # fmt: skip
    return raw, len(sc.tracks) - len(keep)


def import_womd(paths: list[Path], out_dir: Path, verify_crc: bool = True, stride: int | None = None) -> dict:
    """Convert Waymo Open Motion Scenario TFRecords into shards (one per scenario) + manifest."""
    paths = [Path(p) for p in paths]
    extra = {"dropped_tracks_other_type": 0}  # filled while write_scenes consumes the generator

    def scenes():
        for p in paths:
            if not p.is_file():
                raise DataImportError(p, "no such file")
            n = 0
            for sc in read_scenarios(p, verify_crc):
                raw, d = scenario_to_raw(sc, str(p), stride)
                extra["dropped_tracks_other_type"] += d
                n += 1
                yield raw
            if n == 0:
                raise DataImportError(p, "no records (empty TFRecord file)")

    return write_scenes(scenes(), out_dir, "waymo-open-motion", WAYMO_LICENCE, paths, counts=extra)
