import dataclasses
import math

import torch

from model.agent_centric import agent_centric_generate


def _rotate_scene(scene, angle, centre):
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]])
    ctr = torch.tensor(centre)

    def move(xy):
        return (xy - ctr) @ rot.T + ctr

    state = scene.agent_state.clone()
    state[..., :2] = move(state[..., :2])
    state[..., 2] = state[..., 2] + angle
    return dataclasses.replace(
        scene, agent_state=state, lane_xy=move(scene.lane_xy), signal_xy=move(scene.signal_xy)
    ), move


def test_agent_centric_returns_scene_frame_trajectories_for_predicted_agents(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=5)
    scene = dataclasses.replace(scene, predicted=torch.tensor([True, True, False, True, True]))
    out = agent_centric_generate(tiny_model, scene, torch.Generator().manual_seed(0))
    assert out.xy.shape == (1, 5, tiny_model.cfg.t_future, 2)
    assert out.valid[:, [0, 1, 3, 4]].all() and not out.valid[:, 2].any()
    # first predicted step lies within a few metres of the agent's current position
    first = out.xy[0, [0, 1, 3, 4], 0]
    assert ((first - scene.agent_state[[0, 1, 3, 4], -1, :2]).norm(dim=-1) < 10).all()


def test_agent_centric_is_invariant_to_rotating_and_moving_the_scene(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=4)
    ref = agent_centric_generate(tiny_model, scene, torch.Generator().manual_seed(0))
    rotated, move = _rotate_scene(scene, 0.7, (300.0, -200.0))
    out = agent_centric_generate(tiny_model, rotated, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.xy, move(ref.xy), atol=2e-3, rtol=0)
