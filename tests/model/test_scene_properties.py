"""Property-based tests: random and adversarial SceneTensors fed to validate() and generate()."""

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model.config import PRESETS
from model.scene import LANE_ATTR_DIM, SceneTensors, Trajectories
from model.tsdit import TSDiT


@st.composite
def scenes(draw, allow_bad: bool = False):
    a = draw(st.integers(0, 6))
    n_lanes = draw(st.integers(0, 5))
    n_sig = draw(st.integers(0, 3))
    scale = draw(st.sampled_from([1.0, 100.0, 1e5]))  # huge coordinates included
    seed = draw(st.integers(0, 2**31 - 1))
    g = np.random.default_rng(seed)
    state = g.normal(size=(a, 11, 4)).astype(np.float32)
    state[..., :2] *= scale
    valid = g.random((a, 11)) > draw(st.sampled_from([0.0, 0.3, 1.0]))  # all padding included
    predicted = valid[:, -1] & (g.random(a) > 0.3)
    lane_xy = (g.normal(size=(n_lanes, 16, 2)) * scale).astype(np.float32)
    fields = dict(
        agent_state=state, agent_valid=valid, agent_size=np.abs(g.normal(size=(a, 2))).astype(np.float32) + 1,
        agent_type=g.integers(0, 5, a), predicted=predicted, lane_xy=lane_xy,
        lane_valid=g.random((n_lanes, 16)) > 0.2, lane_attr=np.zeros((n_lanes, LANE_ATTR_DIM), np.float32),
        signal_xy=(g.normal(size=(n_sig, 2)) * scale).astype(np.float32),
        signal_state=g.integers(0, 4, (n_sig, 11)), signal_valid=np.ones(n_sig, bool), origin=np.zeros(2),
    )  # fmt: skip
    bad = None
    if allow_bad and a > 0:
        bad = draw(st.sampled_from(["nan_state", "inf_size", "bad_type", "predicted_missing"]))
        if bad == "nan_state":
            fields["agent_state"][0, -1, 0] = np.nan
        elif bad == "inf_size":
            fields["agent_size"][0, 0] = np.inf
        elif bad == "bad_type":
            fields["agent_type"][0] = 9
        else:
            fields["agent_valid"][0, -1] = False
            fields["predicted"][0] = True
    return SceneTensors.from_numpy(**fields), bad


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TSDiT(PRESETS["tsdit-tiny"]).eval()


@given(scenes(allow_bad=True))
@settings(max_examples=60, deadline=None)
def test_validate_accepts_good_scenes_and_names_the_bad_field(case):
    scene, bad = case
    if bad is None:
        scene.validate()
        return
    field = {"nan_state": "agent_state", "inf_size": "agent_size", "bad_type": "agent_type",
             "predicted_missing": "predicted"}[bad]  # fmt: skip
    with pytest.raises(ValueError, match=field):
        scene.validate()


@given(scenes())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_generate_handles_any_valid_scene(model, case):
    scene, _ = case
    scene.validate()
    out = model.generate(scene, num_samples=2, generator=torch.Generator().manual_seed(0))
    assert isinstance(out, Trajectories)
    a = scene.num_agents
    assert out.xy.shape == (2, a, model.cfg.t_future, 2)
    # only predicted agents are valid, and whatever is valid is finite
    assert not out.valid[:, ~scene.predicted].any()
    assert torch.isfinite(out.xy[out.valid]).all()
