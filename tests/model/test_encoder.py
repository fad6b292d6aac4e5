import dataclasses
import math

import torch

from model.encoder import SIGNAL_BEHIND_M, on_path, own_signal_only
from model.scene import OWN_SIGNAL_NONE, OWN_SIGNAL_UNKNOWN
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


def test_own_signal_only_gives_an_agent_its_own_stop_line_alone_none_no_line_and_unknown_its_nearest():
    idx = torch.tensor([[[4, 2, 7], [1, 0, 3], [5, 6, 2]]])  # [B=1, A=3, Ks=3] nearest signals
    mask = torch.tensor([[[True, True, False], [True, True, True], [True, True, True]]])
    own = torch.tensor([[9, OWN_SIGNAL_NONE, OWN_SIGNAL_UNKNOWN]])
    got_idx, got_mask = own_signal_only(idx, mask, own)
    assert got_idx[0, 0, 0] == 9 and got_mask[0, 0].tolist() == [True, False, False]  # its own, nearest or not
    assert got_mask[0, 1].tolist() == [False, False, False]  # its lane ends at no signal: none read
    assert torch.equal(got_idx[0, 2], idx[0, 2]) and torch.equal(got_mask[0, 2], mask[0, 2])  # not known


def test_with_own_signal_an_agent_reads_its_own_stop_line_and_not_the_nearer_ones(tiny_cfg, make_scene, jitter):
    scene, _ = make_scene(num_agents=1, num_signals=3)
    p = scene.agent_state[0, -1, :2]
    near = torch.stack([p + 3.0, p - 4.0, p + torch.tensor([30.0, 0.0])]).float()  # the own line (2) the farthest
    scene = dataclasses.replace(scene, signal_xy=near, signal_state=torch.full_like(scene.signal_state, 3))

    def xy(model, changed: int | None, own: int | None = 2):
        state = scene.signal_state.clone()
        if changed is not None:
            state[changed] = 1  # that link turns red over the whole history
        s = dataclasses.replace(scene, signal_state=state, agent_signal=None if own is None else torch.tensor([own]))
        return model.generate(s, num_samples=1, generator=torch.Generator().manual_seed(1)).xy

    torch.manual_seed(0)
    plain = jitter(TSDiT(tiny_cfg)).eval()
    own = TSDiT(tiny_cfg.replace(own_signal=True)).eval()
    own.load_state_dict(plain.state_dict())  # (the option adds no weights)
    assert torch.equal(xy(own, 0), xy(own, None)) and torch.equal(xy(own, 1), xy(own, None))  # nearer: not read
    assert not torch.allclose(xy(own, 2), xy(own, None), atol=1e-4)  # its own is
    assert torch.equal(xy(own, 0, own=OWN_SIGNAL_UNKNOWN), xy(plain, 0))  # not known: the nearest, as without it
    assert torch.equal(xy(plain, 0, own=2), xy(plain, 0, own=None))  # a model without the option ignores it
    assert not torch.allclose(xy(plain, 0), xy(plain, None), atol=1e-4)


def _route(scene, turn: float, valid: bool = True):
    """Route points ahead of every agent (ROUTE_AHEAD_M along its heading, bending by `turn` rad per 100 m)."""
    from model.scene import ROUTE_AHEAD_M

    d = torch.tensor(ROUTE_AHEAD_M)  # [R]
    cur = scene.agent_state[:, -1]  # [A, 4]
    ang = cur[:, 2, None] + turn * d / 100.0  # [A, R]
    xy = cur[:, None, :2] + d[None, :, None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)  # [A, R, 2]
    return dataclasses.replace(scene, agent_route=xy.float(), agent_route_valid=torch.full(xy.shape[:2], valid))


def test_a_route_reading_model_starts_as_the_model_without_it_and_reads_the_route_of_its_predicted_agents(
        tiny_cfg, make_scene, jitter):  # fmt: skip
    scene, _ = make_scene(num_agents=4)

    def xy(model, s):
        return model.generate(s, num_samples=1, generator=torch.Generator().manual_seed(1)).xy

    torch.manual_seed(0)
    plain = jitter(TSDiT(tiny_cfg)).eval()
    route = TSDiT(tiny_cfg.replace(route_ahead=True)).eval()
    missing, unexpected = route.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(k.startswith("encoder.route.") for k in missing) and not unexpected
    left, right = _route(scene, 1.0), _route(scene, -1.0)
    assert torch.equal(xy(route, left), xy(plain, scene))  # its last layer starts at zero: as before
    with torch.no_grad():
        for p in route.encoder.route.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    assert not torch.allclose(xy(route, left), xy(route, right), atol=1e-3)  # trained: it reads the route
    assert torch.equal(xy(route, scene), xy(plain, scene))  # no route given: as before
    assert torch.equal(xy(route, _route(scene, 1.0, valid=False)), xy(plain, scene))  # none valid: neither
    assert torch.equal(xy(plain, left), xy(plain, scene))  # a model without the option ignores it
    # an agent that is not predicted (context only) does not read its route
    ctx = _route(dataclasses.replace(scene, predicted=torch.tensor([True, True, True, False])), 1.0)
    only_ctx = ctx.agent_route_valid & torch.tensor([False, False, False, True])[:, None]  # [A, R]
    unrouted = dataclasses.replace(ctx, agent_route=None, agent_route_valid=None)
    assert torch.equal(xy(route, dataclasses.replace(ctx, agent_route_valid=only_ctx)), xy(route, unrouted))


def test_a_scene_gives_its_route_points_with_their_validity_or_neither(make_scene):
    import pytest

    scene, _ = make_scene(num_agents=3)
    routed = _route(scene, 0.5).validate()
    with pytest.raises(ValueError, match="both or neither"):
        dataclasses.replace(routed, agent_route_valid=None).validate()
    with pytest.raises(ValueError, match="agent_route"):
        dataclasses.replace(routed, agent_route=routed.agent_route[:, :4]).validate()
    from model.scene import NUM_ROUTE_POINTS, collate

    batch = collate([routed, make_scene(num_agents=5, seed=1)[0]])  # one without routes, more agents
    assert batch.agent_route.shape == (2, 5, NUM_ROUTE_POINTS, 2)
    assert batch.agent_route_valid[0, :3].all() and not batch.agent_route_valid[0, 3:].any()
    assert not batch.agent_route_valid[1].any()
