import dataclasses
import math

import torch

from model.encoder import SIGNAL_BEHIND_M, on_path
from model.tsdit import TSDiT


def test_on_path_keeps_the_keys_within_the_corridor_ahead_whatever_the_heading():
    keys = torch.tensor([[5.0, 0.0], [5.0, 2.4], [5.0, -2.6], [-0.5 * SIGNAL_BEHIND_M, 1.0], [-2.0, 0.0], [40.0, 1.0]])
    want = torch.tensor([True, True, False, True, False, True])
    for yaw in (0.0, 1.0, -2.5):
        c, s = math.cos(yaw), math.sin(yaw)
        turned = keys @ torch.tensor([[c, s], [-s, c]])  # the same offsets in the agent's heading frame
        xy = torch.tensor([[[12.0, -7.0]]])
        got = on_path(xy, torch.tensor([[yaw]]), xy[:, :, None] + turned, 2.5)  # [1, 1, 6]
        assert torch.equal(got[0, 0], want), yaw


def test_with_a_signal_corridor_a_stop_line_beside_the_agent_changes_nothing_and_one_ahead_does(tiny_cfg, make_scene, jitter):
    scene, _ = make_scene(num_agents=1, num_signals=1)
    p, yaw = scene.agent_state[0, -1, :2], float(scene.agent_state[0, -1, 2])
    ahead = p + 10.0 * torch.tensor([math.cos(yaw), math.sin(yaw)])
    beside = p + 10.0 * torch.tensor([-math.sin(yaw), math.cos(yaw)])

    def xy(model, where):
        if where is None:  # no stop line at all
            s = dataclasses.replace(scene, signal_valid=torch.zeros_like(scene.signal_valid))
        else:
            s = dataclasses.replace(scene, signal_xy=where[None].float())
        return model.generate(s, num_samples=1, generator=torch.Generator().manual_seed(1)).xy

    torch.manual_seed(0)
    plain = jitter(TSDiT(tiny_cfg)).eval()
    corridor = TSDiT(tiny_cfg.replace(signal_corridor_m=2.5)).eval()
    corridor.load_state_dict(plain.state_dict())
    assert torch.equal(xy(corridor, beside), xy(corridor, None))  # off its path: not read
    assert not torch.allclose(xy(corridor, ahead), xy(corridor, None), atol=1e-4)
    assert not torch.allclose(xy(plain, beside), xy(plain, None), atol=1e-4)  # without it: the nearest are read
