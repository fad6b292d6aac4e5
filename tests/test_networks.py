"""The bundled SUMO scenarios under networks/ are complete, consistent and reproducible."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parent.parent
NETWORKS = REPO / "networks"
SCRIPT = REPO / "tools" / "make_networks.py"
BUNDLED = ["grid", "arterial", "highway", "roundabout"]
SMALLEST = "grid"


def _cfg(name: str) -> ET.Element:
    return ET.parse(NETWORKS / name / f"{name}.sumocfg").getroot()


def _value(root: ET.Element, section: str, key: str) -> str:
    el = root.find(f"{section}/{key}")
    assert el is not None, f"<{section}><{key}> missing"
    return el.get("value", "")


def test_every_bundled_scenario_is_present():
    found = sorted(p.name for p in NETWORKS.iterdir() if p.is_dir())
    assert found == sorted(BUNDLED)


@pytest.mark.parametrize("name", BUNDLED)
def test_folder_has_the_three_files(name):
    folder = NETWORKS / name
    for suffix in (".net.xml", ".rou.xml", ".sumocfg"):
        f = folder / f"{name}{suffix}"
        assert f.is_file(), f
        assert f.stat().st_size < 500_000, f"{f} is larger than expected"


@pytest.mark.parametrize("name", BUNDLED)
def test_sumocfg_references_existing_files(name):
    root = _cfg(name)
    assert root.tag == "configuration"
    net = _value(root, "input", "net-file")
    routes = _value(root, "input", "route-files")
    assert net == f"{name}.net.xml" and routes == f"{name}.rou.xml"  # relative names
    for ref in (net, *routes.split(",")):
        assert (NETWORKS / name / ref).is_file()
    assert float(_value(root, "time", "step-length")) == pytest.approx(0.1)
    assert float(_value(root, "time", "begin")) == 0.0
    assert float(_value(root, "time", "end")) > 300.0
    int(_value(root, "random_number", "seed"))


@pytest.mark.parametrize("name", BUNDLED)
def test_net_has_drivable_lanes(name):
    net = sumolib.net.readNet(str(NETWORKS / name / f"{name}.net.xml"))
    lanes = [lane for edge in net.getEdges() for lane in edge.getLanes()]
    assert len(lanes) >= 8
    drivable = [lane for lane in lanes if lane.allows("passenger") and lane.getLength() > 1.0]
    assert len(drivable) == len(lanes)
    assert any(lane.allows("truck") for lane in lanes)
    assert any(lane.getOutgoing() for lane in lanes)  # lanes are connected


@pytest.mark.parametrize("name", BUNDLED)
def test_routes_use_known_edges_and_mixed_types(name):
    net = sumolib.net.readNet(str(NETWORKS / name / f"{name}.net.xml"))
    edge_ids = {e.getID() for e in net.getEdges()}
    root = ET.parse(NETWORKS / name / f"{name}.rou.xml").getroot()
    vclass = {vt.get("id"): vt.get("vClass") for vt in root.iter("vType")}
    assert set(vclass.values()) == {"passenger", "truck"}
    vehicles = list(root.iter("vehicle"))
    assert 50 <= len(vehicles) <= 1000
    for veh in vehicles:
        assert veh.get("type") in vclass
        assert veh.get("departLane") == "best" and veh.get("departSpeed") == "max"
        route = veh.find("route")
        assert route is not None
        assert set(route.get("edges", "").split()) <= edge_ids


def test_regenerating_the_smallest_scenario_is_byte_identical(tmp_path):
    subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path), "--only", SMALLEST],
        check=True,
        cwd=tmp_path,  # the script must not depend on the working directory
        capture_output=True,
        timeout=120,
    )
    committed = sorted(p.name for p in (NETWORKS / SMALLEST).iterdir())
    regenerated = sorted(p.name for p in (tmp_path / SMALLEST).iterdir())
    assert regenerated == committed
    for fname in committed:
        assert (tmp_path / SMALLEST / fname).read_bytes() == (NETWORKS / SMALLEST / fname).read_bytes(), fname


def _lane_points(shape, step: float, margin: float) -> np.ndarray:
    """Points every `step` m along a lane's centre line [N, 2], leaving out `margin` m at either end
    (where the lane meets its junction and its neighbours' lanes)."""
    xy = np.asarray(shape, dtype=np.float64)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.arange(margin, s[-1] - margin, step)
    return np.stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])], axis=1).reshape(-1, 2)


def _crossing_lanes(net_file: Path) -> list[tuple[str, str]]:
    """Pairs of lanes of different edges whose strips overlap (by more than 0.3 m) outside junctions."""
    net = sumolib.net.readNet(str(net_file))
    lanes = [lane for edge in net.getEdges() for lane in edge.getLanes()]
    points = [_lane_points(lane.getShape(), 0.5, 1.0) for lane in lanes]
    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(points)])
    tree = cKDTree(np.concatenate(points))
    half = np.array([lane.getWidth() / 2 for lane in lanes])
    edge = [lane.getEdge().getID() for lane in lanes]
    crossing = set()
    for i, j in tree.query_pairs(2.0 * half.max() - 0.3):
        a, b = owner[i], owner[j]
        if edge[a] != edge[b] and np.linalg.norm(tree.data[i] - tree.data[j]) < half[a] + half[b] - 0.3:
            crossing.add(tuple(sorted((lanes[a].getID(), lanes[b].getID()))))
    return sorted(crossing)


@pytest.mark.parametrize("name", BUNDLED)
def test_lanes_of_different_edges_never_overlap_outside_junctions(name):
    """Another edge's lane never runs across a lane: a vehicle drawn on one would stand in the other
    (the highway's ramps used to cross the mainline's three lanes on their way to its right side)."""
    assert _crossing_lanes(NETWORKS / name / f"{name}.net.xml") == []


def test_the_training_highway_s_ramps_stay_beside_its_mainline(tmp_path):
    subprocess.run([sys.executable, str(SCRIPT), "--training", str(tmp_path), "--only", "t_highway4"],
                   check=True, capture_output=True)  # fmt: skip
    assert _crossing_lanes(tmp_path / "t_highway4" / "t_highway4.net.xml") == []
