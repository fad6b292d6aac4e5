"""`tsdit-sumo train`: config checking, a short run, resume, and two-process DDP on gloo."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from model.checkpoint import load_checkpoint
from model.train import TrainConfigError, load_train_config, parse_set, register

ROOT = Path(__file__).resolve().parents[2]
GRID = ROOT / "networks" / "grid" / "grid.sumocfg"


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    pytest.importorskip("libsumo")
    from bridge.record import RecordOptions, record

    out = tmp_path_factory.mktemp("train-data") / "grid"
    record(RecordOptions(scenarios=(GRID,), out=out, steps=150, every=10, seeds=(0,),
                         car_following=("Krauss", "IDM"), progress=False))  # fmt: skip
    return out


def _config(tmp_path: Path, shard_dir: Path, **over) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "train-tiny.yaml").read_text())
    cfg.update({"data": [str(shard_dir)], "val_shards": ["*-IDM-*"], "out": str(tmp_path / "run"), **over})
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_training_writes_metrics_and_a_checkpoint_that_loads(shards, tmp_path):
    cfg = _config(tmp_path, shards)
    assert _cli(["train", str(cfg), "--no-progress"]) == 0
    run = tmp_path / "run"
    rows = _metrics(run)
    train = [r for r in rows if r["kind"] == "train"]
    val = [r for r in rows if r["kind"] == "val"]
    assert [r["step"] for r in train] == [5, 10, 15, 20]
    assert all(r["total"] == r["total"] for r in train) and "lr" in train[0]
    assert val and val[-1]["step"] == 20 and val[-1]["min_ade_2s"] is not None
    assert val[-1]["min_ade_2s"] <= val[-1]["ade_2s"] + 1e-6
    for name in ("last.pt", "best.pt"):
        model, extra = load_checkpoint(run / name)
        assert model.cfg.t_future == 20 and extra["train_config"]["preset"] == "tsdit-tiny"
        assert extra["manifest"][0]["counts"]["windows"] > 0 and "validation" in extra
    _, extra = load_checkpoint(run / "last.pt")
    assert extra["step"] == 20


def test_resume_continues_from_the_saved_step(shards, tmp_path):
    cfg = _config(tmp_path, shards, total_steps=10, eval_every=0)
    assert _cli(["train", str(cfg), "--no-progress"]) == 0
    assert _cli(["train", str(cfg), "--resume", "--set", "total_steps=20", "--no-progress"]) == 0
    rows = _metrics(tmp_path / "run")
    steps = [r["step"] for r in rows if r["kind"] == "train"]
    assert steps == [5, 10, 15, 20]
    _, extra = load_checkpoint(tmp_path / "run" / "last.pt")
    assert extra["step"] == 20


def test_init_from_starts_from_a_checkpoints_weights_with_new_loss_weights(shards, tmp_path):
    import shutil

    cfg = _config(tmp_path, shards, total_steps=5, eval_every=0)
    assert _cli(["train", str(cfg), "--no-progress"]) == 0
    start, _ = load_checkpoint(tmp_path / "run" / "last.pt")
    # fine-tune on data whose statistics differ: the start's normalisation must stay, and be what
    # the checkpoint reports
    other = tmp_path / "other-data"
    shutil.copytree(shards, other)
    manifest = json.loads((other / "manifest.json").read_text())
    for st in manifest["stats"].values():
        st["mean"] *= 2.0
    (other / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "tuned"
    sets = ["--set", f"init_from={tmp_path / 'run' / 'last.pt'}", "--set", f"out={out}", "--set", "total_steps=1",
            "--set", "lr=1e-9", "--set", "warmup_steps=0", "--set", "model.w_start=4", "--set", f"data=[{other}]",
            "--no-progress"]  # fmt: skip
    assert _cli(["train", str(cfg), *sets]) == 0
    tuned, extra = load_checkpoint(out / "last.pt")
    assert tuned.cfg.w_start == 4.0 and extra["train_config"]["lr"] == 1e-9  # "1e-9" read as a number
    assert tuned.norm == start.norm and extra["norm_stats"] == start.norm.to_list()
    for (name, a), b in zip(start.state_dict().items(), tuned.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0, msg=name)  # one step at lr 1e-9
    with pytest.raises(TrainConfigError, match="init_from"):
        load_train_config(cfg, parse_set(["init_from=/no/such.pt"]))
    # a route encoder may be added (it starts at zero); a change that needs other weights may not
    routed = tmp_path / "routed"
    assert _cli(["train", str(cfg), *sets, "--set", "model.route_ahead=true", "--set", f"out={routed}"]) == 0
    with_route, _ = load_checkpoint(routed / "last.pt")
    assert with_route.cfg.route_ahead and any(k.startswith("encoder.route.") for k in with_route.state_dict())
    with pytest.raises(TrainConfigError, match="missing weights"):
        _cli(["train", str(cfg), *sets, "--set", "model.use_embedding_block=false", "--set", f"out={tmp_path / 'x'}"])


def test_data_repeat_counts_a_folders_windows_that_many_times_per_epoch(shards, tmp_path, caplog):
    import logging

    counts = {}
    for times in (1, 3):
        (tmp_path / str(times)).mkdir()
        cfg = _config(tmp_path / str(times), shards, total_steps=1, eval_every=0, data_repeat={"*/grid": times})
        with caplog.at_level(logging.INFO, logger="model.train"):
            caplog.clear()
            assert _cli(["train", str(cfg), "--no-progress"]) == 0
        line = next(r.getMessage() for r in caplog.records if " windows from " in r.getMessage())
        counts[times] = int(line.split(" on ")[1].split(" windows")[0])
    assert counts[3] == 3 * counts[1] > 0


def test_resume_without_a_checkpoint_is_an_error(shards, tmp_path):
    with pytest.raises(TrainConfigError, match="nothing to resume"):
        _cli(["train", str(_config(tmp_path, shards)), "--resume", "--no-progress"])


@pytest.mark.parametrize(
    "edit, overrides, message",
    [
        ({"batch_sise": 2}, [], "unknown keys"),
        ({"batch_size": "two"}, [], "'batch_size' expects an integer"),
        ({}, ["lr=fast"], "'lr' expects a number"),
        ({}, ["model.no_such_field=1"], "unknown ModelConfig keys"),
        ({"data": ["/no/such/shards"]}, [], "has no manifest.json"),
        ({"preset": "tsdit-xxl"}, [], "unknown preset"),
        ({"data_repeat": {"*/no-such-folder": 2}}, [], "matches no folder"),
        ({"data_repeat": {"*": 0}}, [], "expects an integer >= 1"),
    ],
)
def test_bad_train_config_raises_one_line_naming_the_file(shards, tmp_path, edit, overrides, message):
    cfg = _config(tmp_path, shards, **edit)
    with pytest.raises(TrainConfigError, match=message) as e:
        load_train_config(cfg, parse_set(overrides))
    assert "\n" not in str(e.value)
    assert str(cfg) in str(e.value) or str(e.value).startswith("--set")


def test_ddp_on_two_gloo_processes_ends_with_identical_weights(shards, tmp_path):
    cfg = _config(tmp_path, shards, total_steps=6, log_every=3, eval_every=0, ckpt_every=0, num_workers=0)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
           "-m", "model.train", str(cfg), "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    end = [r for r in _metrics(tmp_path / "run") if r["kind"] == "end"][-1]
    assert end["world_size"] == 2 and end["step"] == 6
    assert len(end["param_hashes"]) == 2 and end["ranks_agree"]
    model, extra = load_checkpoint(tmp_path / "run" / "last.pt")
    assert extra["step"] == 6


def test_windows_without_signals_get_one_masked_signal_and_train(make_scene, tiny_cfg):
    from model.data.dataset import collate_windows, pad_empty_signals
    from model.tsdit import TSDiT

    items = [make_scene(num_agents=4, seed=s, num_signals=0) for s in range(2)]
    assert items[0][0].num_signals == 0
    padded = [(pad_empty_signals(s), f) for s, f in items]
    assert padded[0][0].num_signals == 1 and not bool(padded[0][0].signal_valid.any())
    scene, future = collate_windows(padded)
    losses = TSDiT(tiny_cfg).loss(scene.validate(), future)
    assert bool(losses["total"].isfinite())


def test_history_dropout_hides_only_the_past_of_predicted_agents(make_scene):
    import dataclasses

    from model.scene import collate
    from model.train import drop_history

    scene = collate([make_scene(num_agents=40, seed=s)[0] for s in range(4)])
    predicted = scene.predicted.clone()
    predicted[:, ::3] = False  # a third of the agents are context only
    scene = dataclasses.replace(scene, predicted=predicted)
    torch.manual_seed(0)
    dropped = drop_history(scene, 0.5)
    hidden = scene.agent_valid[..., :-1].any(-1) & ~dropped.agent_valid[..., :-1].any(-1)  # [B, A]
    assert hidden.any() and not (hidden & ~scene.predicted).any()  # some predicted, never the others
    assert torch.equal(dropped.agent_valid[..., -1], scene.agent_valid[..., -1])  # now stays
    assert torch.equal(dropped.agent_state, scene.agent_state)
    assert 0.3 < hidden.sum() / (scene.predicted & scene.agent_valid[..., :-1].any(-1)).sum() < 0.7


def test_rotate_turns_each_training_window_by_its_own_angle_each_epoch_and_the_same_for_the_same_seed(shards):
    import math

    from model.data.dataset import WindowDataset, list_shards

    found, _ = list_shards([shards])
    plain = WindowDataset(found, seed=0)
    turned, again = WindowDataset(found, seed=0, rotate=True), WindowDataset(found, seed=0, rotate=True)
    n = len(plain)

    def angle(a, b) -> float:  # the turn from window a to window b, read off the current headings
        s, fa = a
        t, fb = b
        m = s.agent_valid[:, -1] & (s.agent_state[:, -1, 3] > 1.0)
        d = torch.remainder(t.agent_state[m, -1, 2] - s.agent_state[m, -1, 2], 2 * math.pi)
        assert torch.allclose(d, d[:1], atol=1e-4)  # one angle for every agent of the window
        assert torch.equal(fa.valid, fb.valid)
        return float(d[0])

    angles = [angle(plain[i], turned[i]) for i in range(3)]
    assert len({round(a, 3) for a in angles}) == 3  # each window its own angle
    assert angle(plain[0], turned[n]) != pytest.approx(angles[0], abs=1e-3)  # another in the next epoch
    assert torch.equal(turned[1][0].agent_state, again[1][0].agent_state)  # same seed, same windows
    assert torch.equal(plain[1][0].agent_state, WindowDataset(found, seed=0)[1][0].agent_state)
