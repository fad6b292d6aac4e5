"""`tsdit-sumo evaluate`: open loop on a tiny synthetic shard folder, closed loop on the grid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bridge.errors import InputError
from bridge.evaluate import constant_acceleration, evaluate_closed_loop, evaluate_open_loop
from model.data.shards import write_manifest, write_shard
from model.scene import LANE_ATTR_DIM

REPO = Path(__file__).resolve().parents[2]
T_H, T_F, DT = 11, 80, 0.1


def make_shards(
    folder: Path, windows: int = 3, agents: int = 4, accel: float = 0.0, signals: int = 0
) -> Path:
    """Agents driving straight with constant acceleration `accel` (speed >= 0) along random headings."""
    rng = np.random.default_rng(0)
    t = np.arange(T_H + T_F) * DT  # [T]
    state = np.zeros((windows, agents, T_H + T_F, 4), np.float32)
    for w in range(windows):
        yaw = rng.uniform(-np.pi, np.pi, agents)
        v0 = rng.uniform(8.0, 12.0, agents)
        xy0 = rng.uniform(-50.0, 50.0, (agents, 2))
        v = np.maximum(v0[:, None] + accel * t[None], 0.0)  # [A, T]
        dist = np.concatenate([np.zeros((agents, 1)), np.cumsum(v[:, 1:], 1) * DT], 1)
        state[w, :, :, 0] = xy0[:, :1] + dist * np.cos(yaw)[:, None]
        state[w, :, :, 1] = xy0[:, 1:] + dist * np.sin(yaw)[:, None]
        state[w, :, :, 2] = yaw[:, None]
        state[w, :, :, 3] = v
    return write_windows(folder, state, signals=signals)


def write_windows(folder: Path, state: np.ndarray, future_valid: np.ndarray | None = None, signals: int = 0) -> Path:
    """One shard of windows cut from `state` [W, A, T_H + T_F, 4] (every agent predicted, every
    history step valid; the future valid where `future_valid` [W, A, T_F] says, default everywhere)
    over three straight lanes, and its manifest."""
    windows, agents = state.shape[:2]
    if future_valid is None:
        future_valid = np.ones((windows, agents, T_F), bool)
    lanes = np.stack([np.linspace([-100.0, y], [100.0, y], 8) for y in (-20.0, 0.0, 20.0)])
    entry = write_shard(
        folder / "shard-000.npz", DT, origin=np.zeros(2), lane_xy=lanes, lane_valid=np.ones((3, 8), bool),
        lane_attr=np.zeros((3, LANE_ATTR_DIM)), signal_xy=np.zeros((signals, 2)), signal_valid=np.ones(signals, bool),
        agent_state=state[:, :, :T_H], agent_valid=np.ones((windows, agents, T_H), bool),
        agent_size=np.tile([4.5, 1.8], (windows, agents, 1)), agent_type=np.zeros((windows, agents)),
        predicted=np.ones((windows, agents), bool), future_state=state[:, :, T_H:],
        future_valid=future_valid, signal_state=np.zeros((windows, signals, T_H)),
        num_agents=np.full(windows, agents),
    )  # fmt: skip
    write_manifest(folder, {"source": "test", "licence": "none", "shards": [entry]})
    return folder


def test_open_loop_without_checkpoint_scores_baselines_only(tmp_path, monkeypatch):
    import bridge.policies

    monkeypatch.setattr(bridge.policies, "default_checkpoint", lambda: tmp_path / "no-bundled.pt")
    data = make_shards(tmp_path / "data")
    m = evaluate_open_loop(data, tmp_path / "out", checkpoint=None, k=2)
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    ol = saved["metrics"]["open_loop"]
    assert saved["model"] is None and ol["model"] is None and saved["note"]
    keys = {"windows", "agents", "k", "ade_1s", "ade_3s", "ade_5s", "ade_8s", "fde_8s", "min_ade_8s",
            "min_fde_8s", "speed_mmd", "heading_mmd", "fde_1s", "fde_3s", "fde_5s"}  # fmt: skip
    for p in ("cv", "ca"):
        assert keys <= set(ol[p])
        assert ol[p]["windows"] == 3 and ol[p]["agents"] == 12
    assert ol["cv"]["ade_8s"] == pytest.approx(0.0, abs=1e-3)  # constant-velocity data
    assert ol["cv"]["speed_mmd"] == pytest.approx(0.0, abs=1e-6)
    assert saved["mmd"]["speed_bandwidth_mps"] > 0
    for png in m["plots"]:
        assert (tmp_path / "out" / png).stat().st_size > 1000


def test_constant_acceleration_beats_constant_velocity_on_accelerating_agents(tmp_path):
    data = make_shards(tmp_path / "data", accel=-1.0)  # braking, some to a stop
    ol = evaluate_open_loop(data, tmp_path / "out", plots=False)["metrics"]["open_loop"]
    assert ol["ca"]["ade_8s"] < 0.05 < ol["cv"]["ade_8s"]


def test_the_open_loop_report_splits_the_error_by_what_each_logged_future_does(tmp_path):
    # per window: two agents stand, two drive straight, two turn (0.15 rad/s: 69 degrees in 8 s)
    a, t = 6, T_H + T_F
    speed = np.array([0.0, 0.0, 10.0, 10.0, 8.0, 8.0])
    rate = np.array([0.0, 0.0, 0.0, 0.0, 0.15, -0.15])
    state = np.zeros((1, a, t, 4), np.float32)
    yaw = np.zeros((a, t))
    xy = np.zeros((a, t, 2))
    xy[:, 0] = np.arange(a)[:, None] * [0.0, 10.0]
    for i in range(1, t):
        yaw[:, i] = yaw[:, i - 1] + rate * DT
        xy[:, i] = xy[:, i - 1] + DT * speed[:, None] * np.stack([np.cos(yaw[:, i]), np.sin(yaw[:, i])], -1)
    state[0] = np.concatenate([xy, yaw[..., None], np.broadcast_to(speed[:, None, None], (a, t, 1))], -1)
    valid = np.ones((1, a, T_F), bool)
    valid[0, 1, -1] = False  # not there at 8 s: not split
    data = write_windows(tmp_path / "data", state, valid)
    cv = evaluate_open_loop(data, tmp_path / "out", plots=False)["metrics"]["open_loop"]["cv"]
    start = cv["move_off_1s"]  # the two standing agents stay in the log and under constant velocity
    assert start["standing_agents"] == 2 and start["logged_share"] == start["sampled_share"] == 0.0
    split = cv["by_manoeuvre"]
    assert [split[n]["agents"] for n in ("standing", "straight", "turning")] == [1, 2, 2]
    assert split["turning"]["share"] == pytest.approx(0.4)
    assert split["standing"]["ade_8s"] == split["straight"]["ade_8s"] == pytest.approx(0.0, abs=1e-3)
    assert split["turning"]["ade_8s"] > 5.0 and split["turning"]["error_share"] == pytest.approx(1.0, abs=1e-3)


def test_constant_acceleration_clamps_speed_and_needs_two_steps():
    state = np.zeros((2, 5, 4))
    state[:, :, 3] = [[5.0, 4.0, 3.0, 2.0, 1.0], [5.0, 4.0, 3.0, 2.0, 1.0]]  # -10 m/s^2 at 0.1 s
    valid = np.ones((2, 5), bool)
    valid[1, :-1] = False  # agent 1: only the current step
    out = constant_acceleration(state, valid, 10, 0.1)
    assert out["speed"][0].min() == 0.0 and out["speed"][0, 0] == pytest.approx(0.0)
    assert out["speed"][1] == pytest.approx(np.ones(10))


def test_max_windows_and_missing_folder(tmp_path):
    data = make_shards(tmp_path / "data")
    ol = evaluate_open_loop(data, tmp_path / "out", max_windows=1, plots=False)["metrics"]["open_loop"]
    assert ol["cv"]["windows"] == 1
    with pytest.raises(InputError):
        evaluate_open_loop(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(InputError):
        evaluate_open_loop(data, tmp_path / "out", checkpoint=str(tmp_path / "missing.pt"))


def test_open_loop_with_a_tiny_checkpoint(tmp_path):
    pytest.importorskip("model.checkpoint")
    from model.checkpoint import save_checkpoint
    from model.config import PRESETS
    from model.tsdit import TSDiT

    ckpt = save_checkpoint(tmp_path / "tiny.pt", TSDiT(PRESETS["tsdit-tiny"]).eval())
    data = make_shards(tmp_path / "data", windows=2, signals=1)  # the model needs >= 1 signal
    m = evaluate_open_loop(data, tmp_path / "out", checkpoint=str(ckpt), k=3)
    row = m["metrics"]["open_loop"]["model"]
    assert m["model"] == str(ckpt) and row["k"] == 3 and row["windows"] == 2
    assert row["min_ade_1s"] <= row["ade_1s"] + 1e-9
    assert row["ade_8s"] is None  # the tiny model predicts 2 s: longer horizons are not scored


def test_closed_loop_reports_counts_and_realism(tmp_path):
    m = evaluate_closed_loop(str(REPO / "networks/grid/grid.sumocfg"), "cv", rollouts=1, steps=100,
                             out=tmp_path / "cl", jobs=2)  # fmt: skip
    cl = json.loads((tmp_path / "cl" / "metrics.json").read_text())["metrics"]["closed_loop"]
    assert cl == m["metrics"]["closed_loop"]
    assert set(cl["rollouts"]) == {"cv-s0"}
    assert cl["reference"]["steps"] == 100 and "collisions" in cl["reference"]["all"]
    meta = cl["realism"]["meta"]
    assert meta["valid"] and 0.0 < meta["value"] <= 1.0


def test_open_loop_runs_and_records_the_sampling_steps_asked_for(tmp_path):
    from bridge.policies import default_checkpoint
    from model.checkpoint import load_checkpoint

    data = make_shards(tmp_path / "data")
    own = evaluate_open_loop(data, tmp_path / "own", plots=False)
    one = evaluate_open_loop(data, tmp_path / "one", plots=False, sampling_steps=1)
    assert own["sampling_steps"] == load_checkpoint(default_checkpoint())[0].cfg.sampling_steps != 1
    assert one["sampling_steps"] == 1
    assert own["metrics"]["open_loop"]["model"]["ade_8s"] != one["metrics"]["open_loop"]["model"]["ade_8s"]


def test_open_loop_with_no_start_noise_has_no_diversity_and_records_the_scale(tmp_path):
    data = make_shards(tmp_path / "data")
    cold = evaluate_open_loop(data, tmp_path / "cold", k=3, plots=False, noise_scale=0.0)
    assert cold["start_noise_scale"] == 0.0
    row = cold["metrics"]["open_loop"]["model"]
    assert row["min_ade_8s"] == pytest.approx(row["ade_8s"])  # three samples, one future
