"""ClosedLoopMonitor on hand-made frames: collisions, red lights and off-road, counted once each."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bridge.monitor import FEATURES, ClosedLoopMonitor, load_features
from bridge.network import MapTensors
from bridge.observe import Frame, SignalLayout
from model.scene import SignalState


def straight_map() -> MapTensors:
    """One 200 m lane along +x at y = 0, 3.2 m wide (network coordinates)."""
    shape = np.array([[0.0, 0.0], [200.0, 0.0]])
    z = np.zeros
    return MapTensors(
        origin=np.zeros(2), lane_xy=z((1, 2, 2), np.float32), lane_valid=np.ones((1, 2), bool),
        lane_attr=z((1, 9), np.float32), lane_of_piece=z(1, np.int64), lane_ids=np.array(["e_0"]),
        lane_shapes=[shape], lane_width=np.array([3.2], np.float32), lane_length=np.array([200.0], np.float32),
        junction_shapes=[], bounds=np.array([0.0, -2.0, 200.0, 2.0]),
    )  # fmt: skip


def stop_line_at(x: float) -> SignalLayout:
    """One signalised link whose stop line crosses the lane at x, driving direction +x."""
    return SignalLayout(("tls",), np.array([0]), np.array([[x, 0.0]]), np.array([[1.0, 0.0]]),
                        np.array([3.2]), ("e_0",))  # fmt: skip


def no_signals() -> SignalLayout:
    return SignalLayout((), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), ())


def frame(t: int, ids, xy, yaw=None, speed=None, signal=()) -> Frame:
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    a = len(xy)
    return Frame(
        time_s=0.1 * t, ids=tuple(ids), slot=np.arange(a), xy=xy,
        yaw=np.zeros(a) if yaw is None else np.asarray(yaw, np.float64),
        speed=np.full(a, 10.0) if speed is None else np.asarray(speed, np.float64),
        signal_state=np.asarray(signal, np.int64),
    )  # fmt: skip


def feed(mon, frames, learned=None):
    for f in frames:
        a = f.num_vehicles
        mon.update(f, np.full(a, 4.0), np.full(a, 1.8), np.ones(a, bool) if learned is None else learned)


def test_collision_pair_is_counted_once_while_in_contact():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=1)
    apart = [frame(t, ["a", "b"], [[10.0, 0.0], [30.0, 0.0]]) for t in range(2)]
    touching = [frame(t, ["a", "b"], [[10.0 + t * 0.1, 0.0], [12.0, 0.0]]) for t in range(2, 6)]
    feed(mon, apart + touching, learned=np.array([True, False]))
    res = mon.result()
    assert res["all"]["collisions"] == 1
    assert res["learned"]["collisions"] == 1  # one of the pair is learned
    assert res["all"]["collision_vehicles"] == 2


def test_collision_counts_again_after_separating():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=1)
    xs = [30.0, 12.0, 12.0, 30.0, 12.0]  # b: apart, contact x2, apart, contact
    feed(mon, [frame(t, ["a", "b"], [[10.0, 0.0], [x, 0.0]]) for t, x in enumerate(xs)])
    assert mon.result()["all"]["collisions"] == 2


def test_red_light_crossing_is_counted_once():
    mon = ClosedLoopMonitor(straight_map(), stop_line_at(50.0), every=1)
    red = [SignalState.RED]
    # the front bumper (centre + 2 m) passes x = 50 between steps 2 and 3, then creeps on past it
    centres = [44.0, 46.0, 47.5, 48.5, 49.0, 52.0, 55.0]
    feed(mon, [frame(t, ["a"], [[x, 0.0]], signal=red) for t, x in enumerate(centres)])
    res = mon.result()
    assert res["all"]["red_light_violations"] == 1
    assert res["all"]["per_1000_vkm"]["red_light_violations"]["valid"]


def test_green_or_backwards_crossing_is_not_a_violation():
    mon = ClosedLoopMonitor(straight_map(), stop_line_at(50.0), every=1)
    green = [SignalState.GREEN]
    feed(mon, [frame(t, ["a"], [[x, 0.0]], signal=green) for t, x in enumerate([46.0, 49.0, 52.0])])
    feed(mon, [frame(t, ["b"], [[x, 0.0]], yaw=[np.pi], signal=[SignalState.RED])
               for t, x in enumerate([52.0, 49.0, 46.0])])  # fmt: skip
    assert mon.result()["all"]["red_light_violations"] == 0


def test_offroad_box_is_detected_and_counted_per_vehicle():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=1)
    # a on the lane; b's left corners 0.9 + 1.0 = 1.9 m from the centre line (> 1.6 + 0.1)
    feed(mon, [frame(t, ["a", "b"], [[20.0 + t, 0.0], [60.0 + t, 1.0]]) for t in range(3)])
    res = mon.result()["all"]
    assert res["offroad_vehicle_steps"] == 3
    assert res["offroad_events"] == 1  # one onset, then it stays off
    assert res["offroad_vehicles"] == 1
    assert res["offroad_fraction"]["value"] == pytest.approx(0.5)


def test_offroad_is_checked_only_every_n_steps():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=5)
    feed(mon, [frame(t, ["b"], [[60.0 + t, 1.0]]) for t in range(10)])
    res = mon.result()
    assert res["checked_steps"] == 2
    assert res["all"]["offroad_checked_vehicle_steps"] == 2


def test_vehicle_km_and_rates():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=1)
    feed(mon, [frame(t, ["a"], [[10.0 + t, 0.0]], speed=[20.0]) for t in range(50)])
    res = mon.result()["all"]
    assert res["vehicle_km"] == pytest.approx(50 * 20.0 * 0.1 / 1000.0)
    assert res["per_1000_vkm"]["collisions"] == {"value": 0.0, "valid": True}


def test_no_distance_gives_invalid_rates():
    mon = ClosedLoopMonitor(straight_map(), no_signals())
    res = mon.result()
    assert res["all"]["per_1000_vkm"]["collisions"] == {"value": None, "valid": False}
    json.dumps(res)  # JSON-ready


def test_save_writes_monitor_json_and_features(tmp_path):
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=2)
    feed(mon, [frame(t, ["a", "b"], [[10.0 + t, 0.0], [40.0 + t, 0.0]]) for t in range(6)],
         learned=np.array([True, False]))  # fmt: skip
    js, npz = mon.save(tmp_path)
    assert json.loads(js.read_text())["features"]["samples"] == 6  # 3 sampled steps x 2 vehicles
    z = load_features(npz)
    assert list(z["vehicle_ids"]) == ["a", "b"]
    assert z["sample_learned"].tolist() == [True, False] * 3
    for f in FEATURES:
        assert z[f].shape == (6,)
    assert np.isnan(z["linear_acceleration"][:2]).all()  # no previous step yet
    assert z["linear_acceleration"][2:] == pytest.approx(0.0)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left


def test_feature_samples_are_capped():
    mon = ClosedLoopMonitor(straight_map(), no_signals(), every=1, max_samples=5)
    feed(mon, [frame(t, ["a", "b"], [[10.0 + t, 0.0], [40.0 + t, 0.0]]) for t in range(6)])
    res = mon.result()["features"]
    assert res["samples"] == 4 and res["truncated"]


def test_update_is_fast_for_2000_vehicles():
    import time

    lanes = [np.array([[0.0, 4.0 * i], [2000.0, 4.0 * i]]) for i in range(20)]
    m = MapTensors(origin=np.zeros(2), lane_xy=np.zeros((1, 2, 2), np.float32), lane_valid=np.ones((1, 2), bool),
                   lane_attr=np.zeros((1, 9), np.float32), lane_of_piece=np.zeros(1, np.int64),
                   lane_ids=np.array([f"l{i}" for i in range(20)]), lane_shapes=lanes,
                   lane_width=np.full(20, 3.2, np.float32), lane_length=np.full(20, 2000.0, np.float32),
                   junction_shapes=[], bounds=np.array([0.0, 0.0, 2000.0, 80.0]))  # fmt: skip
    mon = ClosedLoopMonitor(m, no_signals(), every=5)
    x = np.tile(np.arange(100) * 20.0, 20)
    y = np.repeat(np.arange(20) * 4.0, 100)
    xy = np.stack([x, y], 1)
    ids = [f"v{i}" for i in range(2000)]
    times = []
    for t in range(10):
        f = frame(t, ids, xy + [t * 1.0, 0.0])
        t0 = time.perf_counter()
        feed(mon, [f])
        times.append(time.perf_counter() - t0)
    plain = np.median([s for i, s in enumerate(times) if i % 5])
    assert plain < 0.05, f"{plain * 1000:.1f} ms a step"  # a few ms; generous for a shared CI core
    assert mon.result()["all"]["collisions"] == 0
