import dataclasses

import pytest

from model.config import PRESETS, ModelConfig, config_from_dict, preset
from model.tsdit import TSDiT


def test_presets_build_with_expected_sizes():
    counts = {name: TSDiT(cfg.replace(device="cpu")).num_parameters() for name, cfg in PRESETS.items()}
    assert set(counts) == {"tsdit-s", "tsdit-b", "tsdit-tiny"}
    assert 300_000 <= counts["tsdit-s"] <= 1_500_000
    assert counts["tsdit-tiny"] < counts["tsdit-s"] < counts["tsdit-b"]


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="d_modle"):
        config_from_dict({"d_modle": 64})


def test_config_from_dict_checks_types_and_coerces_ints_to_floats():
    with pytest.raises(ValueError, match="d_model"):
        config_from_dict({"d_model": "64"})
    with pytest.raises(ValueError, match="use_diffusion"):
        config_from_dict({"use_diffusion": 1})
    assert config_from_dict({"w_ade": 2}).w_ade == 2.0


def test_overrides_apply_on_top_of_a_preset_and_round_trip():
    cfg = preset("tsdit-s", k_agents=24)
    assert cfg.k_agents == 24 and cfg.d_model == PRESETS["tsdit-s"].d_model
    assert config_from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown preset"):
        preset("tsdit-xl")


def test_config_is_frozen_and_validated():
    cfg = ModelConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.d_model = 1  # type: ignore[misc]
    with pytest.raises(ValueError):
        ModelConfig(d_model=30, heads=4)
    with pytest.raises(ValueError):
        ModelConfig(sampling_steps=0)
