"""`tsdit-sumo record` on the bundled grid: shards, manifest, determinism, look-ahead futures."""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
import pytest

from bridge.errors import InputError
from bridge.policies import default_checkpoint
from bridge.record import RecordOptions, record, register
from model.data.dataset import WindowDataset, collate_windows, list_shards
from model.data.shards import read_manifest, read_shard
from model.scene import T_FUTURE, T_HISTORY

GRID = Path(__file__).resolve().parents[2] / "networks" / "grid" / "grid.sumocfg"
STEPS = 150


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "a"
    assert _cli(["record", str(GRID), "--out", str(out), "--steps", str(STEPS), "--every", "10",
                 "--seeds", "0", "--car-following", "Krauss", "IDM", "--no-progress"]) == 0  # fmt: skip
    return out


def test_record_writes_shards_whose_counts_match_the_manifest(recorded):
    m = read_manifest(recorded)
    assert m["car_following"] == ["Krauss", "IDM"] and m["seeds"] == [0]
    assert "EPL-2.0" in m["licence"] and m["source"] == [str(GRID.resolve())]
    windows = agents = predicted = 0
    for entry in m["shards"]:
        shard = read_shard(recorded / entry["file"], entry)
        a = shard.arrays
        assert a["agent_state"].shape[2] == T_HISTORY and a["future_state"].shape[2] == T_FUTURE
        windows += shard.num_windows
        agents += int(a["num_agents"].sum())
        predicted += int(a["predicted"].sum())
    assert windows == m["counts"]["windows"] > 0
    assert agents == m["counts"]["agent_windows"] and predicted == m["counts"]["predicted"] > 0
    # windows every 10 steps whose future fits in the run: steps 0, 10, ... <= STEPS - 1 - T_FUTURE
    assert windows <= 2 * ((STEPS - 1 - T_FUTURE) // 10 + 1)
    st = m["stats"]["speed_mps"]
    assert st["count"] == m["counts"]["vehicle_steps"] and 0 < st["mean"] < 20
    assert 0 < m["stats"]["step_displacement_m"]["mean"] < 2.0


def test_recording_twice_gives_identical_shard_bytes(recorded, tmp_path):
    out = tmp_path / "b"
    record(RecordOptions(scenarios=(GRID,), out=out, steps=STEPS, every=10, seeds=(0,),
                         car_following=("Krauss", "IDM"), progress=False))  # fmt: skip
    files = sorted(p.name for p in recorded.glob("*.npz"))
    assert files == sorted(p.name for p in out.glob("*.npz")) and files
    for name in files:
        assert (
            hashlib.sha256((recorded / name).read_bytes()).digest()
            == hashlib.sha256((out / name).read_bytes()).digest()
        ), name


def test_a_windows_future_agrees_with_the_history_recorded_later(recorded):
    entry = read_manifest(recorded)["shards"][0]
    a = read_shard(recorded / entry["file"], entry).arrays
    assert a["agent_state"].shape[0] >= 2
    checked = 0
    for w in range(a["agent_state"].shape[0] - 1):  # window w at step t, window w+1 at step t + 10
        n0, n1 = a["num_agents"][w], a["num_agents"][w + 1]
        fut, fval = a["future_state"][w, :n0], a["future_valid"][w, :n0]  # [A0, T_f, 4]
        hist, hval = a["agent_state"][w + 1, :n1], a["agent_valid"][w + 1, :n1]  # [A1, T_h, 4]
        for i in np.flatnonzero(fval[:, 9]):  # valid 10 steps later: present in the next window
            d = np.abs(hist[:, -1] - fut[i, 9]).max(-1)  # [A1]
            j = int(np.argmin(d))
            assert d[j] == 0.0, f"window {w} agent {i}: future at t+10 not in the next window"
            # steps t+1 .. t+10 of the future equal the next window's history (last 10 steps)
            both = fval[i, :10] & hval[j, 1:]
            np.testing.assert_array_equal(fut[i, :10][both], hist[j, 1:][both])
            checked += 1
    assert checked > 0


def test_dataset_returns_valid_scenes_and_crops_big_windows(recorded):
    shards, summaries = list_shards([recorded])
    assert summaries[0]["counts"]["windows"] == len(WindowDataset(shards))
    ds = WindowDataset(shards, max_agents=3, t_future=20)
    for i in range(len(ds)):
        scene, future = ds[i]
        scene.validate()
        assert scene.num_agents <= 3 and future.state.shape == (scene.num_agents, 20, 4)
    scene, future = collate_windows([ds[0], ds[len(ds) - 1]])
    scene.validate()
    assert future.state.shape[:2] == scene.agent_state.shape[:2]


def test_record_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="car-following"):
        record(RecordOptions(scenarios=(GRID,), out=tmp_path, car_following=("NoSuchModel",)))
    with pytest.raises(InputError, match="no such file"):
        record(RecordOptions(scenarios=(tmp_path / "missing.sumocfg",), out=tmp_path))


def test_startup_delay_makes_drivers_stand_longer_after_a_stop(recorded, tmp_path):
    from bridge.record import with_startup_delay

    routes = with_startup_delay([GRID.with_name("grid.rou.xml")], 3.0, tmp_path)
    text = routes[0].read_text()
    assert text.count("startupDelay=\"3\"") == text.count("<vType ") > 0
    out = tmp_path / "delayed"
    assert _cli(["record", str(GRID), "--out", str(out), "--steps", "600", "--every", "10", "--seeds", "0",
                 "--startup-delay", "3", "--no-progress"]) == 0  # fmt: skip
    plain = tmp_path / "plain"
    assert _cli(["record", str(GRID), "--out", str(plain), "--steps", "600", "--every", "10", "--seeds", "0",
                 "--no-progress"]) == 0  # fmt: skip
    assert read_manifest(out)["startup_delay"] == 3.0 and read_manifest(plain)["startup_delay"] == 0.0

    def standing_share(folder: Path) -> float:
        ds = WindowDataset(list_shards([folder])[0], random_crop=False)
        stand = total = 0
        for i in range(len(ds)):
            scene, _ = ds[i]
            now = scene.agent_valid[:, -1]
            stand += int((scene.agent_state[:, -1, 3][now] < 0.1).sum())
            total += int(now.sum())
        return stand / total

    delayed, undelayed = standing_share(out), standing_share(plain)
    assert delayed > undelayed + 0.03  # measured: 0.45 against 0.37
    with pytest.raises(InputError, match="startup-delay"):
        record(RecordOptions(scenarios=(GRID,), out=tmp_path / "bad", startup_delay=-1.0))


def test_a_closed_loop_recording_labels_only_the_vehicles_sumo_drives_through_their_whole_future(tmp_path):
    import csv

    steps, every = 300, 20
    out = tmp_path / "dagger"
    assert _cli(["record", str(GRID), "--out", str(out), "--steps", str(steps), "--every", str(every),
                 "--closed-loop", "--expert-share", "0.2", "--threads", "1", "--no-progress"]) == 0  # fmt: skip
    m = read_manifest(out)
    assert m["closed_loop"] == {"checkpoint": str(default_checkpoint()), "expert_share": 0.2, "replan_every": 1}
    with open(out / "closed-loop" / "grid-s0-Krauss-x1" / "interventions.csv") as f:
        rows = [(round(float(r["time_s"]) / 0.1), r["vehicle"], r["cause"]) for r in csv.DictReader(f)]
    handed = [(k, v) for k, v, cause in rows if cause == "recorded"]
    assert handed and all(k % every == 0 for k, _ in handed)
    # while SUMO's driver has a vehicle for a window's future, the loop neither moves nor guards it
    for k0, vid in handed:
        touched = [k for k, v, cause in rows if v == vid and k0 <= k < k0 + T_FUTURE and cause != "recorded"]
        assert not touched, (vid, k0, touched)
    # a window predicts exactly the vehicles handed over at its step (those whose future fits in the run)
    complete = [k for k, _ in handed if k + T_FUTURE <= steps - 1]
    assert m["counts"]["predicted"] == len(complete) > 0
    assert m["counts"]["agent_windows"] > 2 * m["counts"]["predicted"]  # everyone else is context
    with pytest.raises(InputError, match="expert-share"):
        record(RecordOptions(scenarios=(GRID,), out=tmp_path / "bad", closed_loop=True, expert_share=0.0))


def test_a_hold_recording_labels_vehicles_released_standing_and_sumo_restarts_most_of_them(tmp_path):
    def run(out: Path) -> dict:
        assert _cli(["record", str(GRID), "--out", str(out), "--steps", "600", "--every", "10",
                     "--hold-share", "0.1", "--no-progress"]) == 0  # fmt: skip
        return read_manifest(out)

    m = run(tmp_path / "a")
    assert m["holds"] == {"share": 0.1, "min_s": 3.0, "max_s": 8.0}
    moved, labelled = [], 0
    for entry in m["shards"]:
        sh = read_shard(tmp_path / "a" / entry["file"]).arrays
        assert all(step % 10 == 0 for step in entry["steps"])
        for w, a in zip(*np.nonzero(sh["predicted"])):
            labelled += 1
            assert sh["agent_state"][w, a, -1, 3] < 0.3  # released standing
            if sh["future_valid"][w, a, 29]:
                moved.append(float(np.linalg.norm(sh["future_state"][w, a, 29, :2] - sh["agent_state"][w, a, -1, :2])))
    assert labelled == m["counts"]["predicted"] > 30
    assert m["counts"]["agent_windows"] > 5 * labelled  # everyone else is context
    started = np.mean(np.array(moved) > 1.0)
    assert 0.3 < started < 0.95  # SUMO's drivers move most of them off; those at a red light or in a queue stay
    digest = lambda d: sorted(hashlib.sha256(p.read_bytes()).hexdigest() for p in d.glob("*.npz"))  # noqa: E731
    run(tmp_path / "b")
    assert digest(tmp_path / "a") == digest(tmp_path / "b")  # the holds are seeded
    for bad, match in (({"hold_share": 1.5}, "hold-share"), ({"hold_share": 0.1, "hold_s": 1.0}, "hold-s"),
                       ({"hold_share": 0.1, "closed_loop": True}, "hold-share")):  # fmt: skip
        with pytest.raises(InputError, match=match):
            record(RecordOptions(scenarios=(GRID,), out=tmp_path / "bad", **bad))


def test_recorded_windows_give_each_vehicle_its_own_stop_line_and_pad_the_rest_as_not_known(recorded):
    from model.scene import OWN_SIGNAL_NONE, OWN_SIGNAL_UNKNOWN

    own = real = 0
    for entry in read_manifest(recorded)["shards"]:
        a = read_shard(recorded / entry["file"]).arrays
        n_agents, rows = a["num_agents"], a["agent_signal"]  # [W], [W, A]
        real_agent = np.arange(rows.shape[1])[None] < n_agents[:, None]  # [W, A]
        assert (rows[~real_agent] == OWN_SIGNAL_UNKNOWN).all()
        assert ((rows[real_agent] >= OWN_SIGNAL_NONE) & (rows[real_agent] < len(a["signal_xy"]))).all()
        own += int((rows[real_agent] >= 0).sum())
        real += int(real_agent.sum())
    assert 0.2 * real < own < real  # on a signalised grid most lanes end at a light; junctions do not


def test_recorded_windows_give_each_vehicle_its_route_ahead_and_none_to_padding(recorded):
    """Route points start just ahead of each vehicle (its box centre is half its length behind the
    front bumper that they are measured from) and padding agents have none."""
    from model.scene import ROUTE_AHEAD_M

    given = real = 0
    for entry in read_manifest(recorded)["shards"]:
        a = read_shard(recorded / entry["file"]).arrays
        n_agents, valid = a["num_agents"], a["agent_route_valid"]  # [W], [W, A, R]
        real_agent = np.arange(valid.shape[1])[None] < n_agents[:, None]  # [W, A]
        assert not valid[~real_agent].any()
        first = valid[..., 0] & real_agent  # [W, A]
        gap = np.linalg.norm(a["agent_route"][..., 0, :] - a["agent_state"][:, :, -1, :2], axis=-1)[first]
        half = a["agent_size"][..., 0][first] / 2
        assert (gap <= half + ROUTE_AHEAD_M[0] + 0.01).all() and np.median(gap - half) > ROUTE_AHEAD_M[0] - 0.5
        given += int(first.sum())
        real += int(real_agent.sum())
    assert given > 0.9 * real  # every vehicle on a lane has a route ahead of it
