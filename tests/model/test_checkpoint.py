import pytest
import torch

from model.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from model.config import NormStats


def _save(tmp_path, model):
    model.set_norm_stats(NormStats(delta_scale_m=0.7, speed_scale_mps=9.0))
    extra = {"manifest": {"source": "synthetic", "windows": 4}, "val_ade_m": [1.5, 1.2]}
    return save_checkpoint(tmp_path / "m.pt", model, extra), extra


def test_checkpoint_round_trip_keeps_config_weights_stats_and_extra(tmp_path, tiny_model, make_scene):
    path, extra = _save(tmp_path, tiny_model)
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temporary file left behind
    loaded, got = load_checkpoint(path)
    assert got == extra and loaded.cfg == tiny_model.cfg and loaded.norm == tiny_model.norm
    scene, _ = make_scene(num_agents=4)
    a = tiny_model.generate(scene, 2, torch.Generator().manual_seed(5))
    b = loaded.generate(scene, 2, torch.Generator().manual_seed(5))
    assert torch.equal(a.xy, b.xy)


def _expect_error(path, match):
    with pytest.raises(CheckpointError, match=match) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert str(path) in msg and "\n" not in msg
    assert isinstance(info.value, ValueError)


def test_other_format_version_is_rejected(tmp_path, tiny_model):
    path, _ = _save(tmp_path, tiny_model)
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, path)
    _expect_error(path, "format version")


def test_truncated_and_corrupted_files_are_rejected(tmp_path, tiny_model):
    path, _ = _save(tmp_path, tiny_model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _expect_error(path, "not a readable checkpoint")
    path.write_bytes(b"\x00garbage" * 100)
    _expect_error(path, "not a readable checkpoint")
    _expect_error(tmp_path / "missing.pt", "no such")


def test_a_non_checkpoint_is_rejected(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    _expect_error(path, "not a tsdit-sumo-checkpoint")
    torch.save([1, 2, 3], path)
    _expect_error(path, "not a tsdit-sumo-checkpoint")


def test_config_that_does_not_match_the_weights_is_rejected(tmp_path, tiny_model):
    path, _ = _save(tmp_path, tiny_model)
    payload = torch.load(path, weights_only=True)
    payload["config"]["d_model"] = 64
    torch.save(payload, path)
    _expect_error(path, "does not match the weights")
    payload["config"]["no_such_key"] = 1
    torch.save(payload, path)
    _expect_error(path, "bad config")


def test_sampling_steps_given_at_load_replace_the_checkpoints_and_change_only_the_sampler(tmp_path, tiny_model, make_scene):
    path, _ = _save(tmp_path, tiny_model)
    steps = tiny_model.cfg.sampling_steps
    fewer, _ = load_checkpoint(path, sampling_steps=1)
    assert fewer.cfg == tiny_model.cfg.replace(sampling_steps=1)
    same, _ = load_checkpoint(path, sampling_steps=steps)
    scene, _ = make_scene(num_agents=4)
    sample = lambda m: m.generate(scene, 1, torch.Generator().manual_seed(3)).xy  # noqa: E731
    assert torch.equal(sample(same), sample(tiny_model))
    assert not torch.equal(sample(fewer), sample(tiny_model))
    for bad in (0, tiny_model.cfg.diffusion_train_steps + 1):
        with pytest.raises(ValueError, match=f"sampling steps {bad} outside 1..") as info:
            load_checkpoint(path, sampling_steps=bad)
        assert not isinstance(info.value, CheckpointError)  # the file is fine: the request is not


def test_a_start_noise_scale_given_at_load_cools_the_sampler_and_zero_gives_one_future(tmp_path, tiny_model, make_scene):
    path, _ = _save(tmp_path, tiny_model)
    scene, _ = make_scene(num_agents=4)
    sample = lambda m, seed: m.generate(scene, 1, torch.Generator().manual_seed(seed)).xy  # noqa: E731
    same, _ = load_checkpoint(path, start_noise_scale=1.0)
    assert torch.equal(sample(same, 3), sample(tiny_model, 3))  # 1: the learned distribution, unchanged
    cold, _ = load_checkpoint(path, start_noise_scale=0.0)
    assert cold.cfg == tiny_model.cfg.replace(start_noise_scale=0.0)
    assert torch.equal(sample(cold, 3), sample(cold, 4))  # 0: the same future whatever the seed
    assert not torch.equal(sample(same, 3), sample(same, 4))
    half, _ = load_checkpoint(path, start_noise_scale=0.5)
    assert not torch.equal(sample(half, 3), sample(same, 3)) and not torch.equal(sample(half, 3), sample(cold, 3))
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match=f"start noise scale {bad} outside 0..1") as info:
            load_checkpoint(path, start_noise_scale=bad)
        assert not isinstance(info.value, CheckpointError)
