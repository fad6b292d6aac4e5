"""Training-window augmentation (`rotate_window`) and window cutting (`default_currents`)."""

from __future__ import annotations

import math

import pytest
import torch

from model.data.dataset import rotate_window
from model.data.lanes import default_currents


@pytest.mark.parametrize("angle", [0.7, -2.5, math.pi])
def test_a_turned_window_keeps_every_distance_and_moves_along_its_turned_headings(make_scene, angle):
    scene, future = make_scene(num_agents=8, seed=3)
    turned, turned_future = rotate_window(scene, future, angle)
    points = lambda s, f: torch.cat([s.agent_state[..., :2].reshape(-1, 2), s.lane_xy.reshape(-1, 2),  # noqa: E731
                                     s.signal_xy, f.state[..., :2].reshape(-1, 2)])  # fmt: skip
    before, after = points(scene, future), points(turned, turned_future)
    dist = lambda p: torch.linalg.norm(p[:, None] - p[None], dim=-1)  # noqa: E731
    assert torch.allclose(dist(before), dist(after), atol=1e-3)
    assert not torch.allclose(before, after, atol=1.0)  # it did move
    # the synthetic agents drive along their headings: a turned copy must, too (positions and
    # headings turned the same way round)
    state = torch.cat([turned.agent_state, turned_future.state], 1)  # [A, T, 4]
    step = state[:, 1:, :2] - state[:, :-1, :2]  # [A, T-1, 2]
    yaw = state[:, 1:, 2]
    along = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    assert torch.allclose(step, along * torch.linalg.norm(step, dim=-1, keepdim=True), atol=1e-4)
    turn = torch.remainder(turned.agent_state[..., 2] - scene.agent_state[..., 2] - angle + math.pi, 2 * math.pi)
    assert torch.allclose(turn, torch.full_like(turn, math.pi), atol=1e-4)
    assert turned.agent_state[..., 2].abs().max() <= math.pi + 1e-6  # wrapped
    for name in ("agent_valid", "agent_size", "predicted", "lane_valid", "lane_attr", "signal_state", "origin"):
        assert torch.equal(getattr(turned, name), getattr(scene, name)), name
    assert torch.equal(turned.agent_state[..., 3], scene.agent_state[..., 3])  # speeds
    back, back_future = rotate_window(turned, turned_future, -angle)
    assert torch.allclose(back.agent_state[..., :2], scene.agent_state[..., :2], atol=1e-4)
    assert torch.allclose(back_future.state[..., :2], future.state[..., :2], atol=1e-4)


def test_a_stride_cuts_a_window_every_stride_steps_while_a_future_step_is_left():
    assert default_currents(91) == [10]  # one window per scene: now at the last history step
    assert default_currents(11) == [10]  # history only: written, no future
    assert default_currents(10) == []  # shorter than the history
    assert default_currents(91, stride=20) == [10, 30, 50, 70]  # now at 90 would have no future step
    assert default_currents(91, stride=10)[-1] == 80
    assert default_currents(12, stride=5) == [10]
    assert default_currents(11, stride=5) == [10]  # no future step left: the single window remains


def test_own_stop_lines_survive_the_shard_the_crop_and_the_batch_padded_as_not_known(make_scene, tmp_path):
    import dataclasses

    import numpy as np

    from model.data.dataset import crop_window
    from model.data.shards import ShardError, read_shard, write_shard
    from model.scene import OWN_SIGNAL_NONE, OWN_SIGNAL_UNKNOWN, collate

    scene, future = make_scene(num_agents=4, num_signals=3)
    own = np.array([2, OWN_SIGNAL_NONE, 0, OWN_SIGNAL_UNKNOWN])
    per_window = ("agent_state", "agent_valid", "agent_size", "agent_type", "predicted", "signal_state")
    shared = ("origin", "lane_xy", "lane_valid", "lane_attr", "signal_xy", "signal_valid")
    arrays = {k: getattr(scene, k).numpy()[None] for k in per_window} | {k: getattr(scene, k).numpy() for k in shared}
    arrays.update(future_state=future.state.numpy()[None], future_valid=future.valid.numpy()[None],
                  num_agents=np.array([4]), agent_signal=own[None])  # fmt: skip
    write_shard(tmp_path / "a.npz", scene.dt, **arrays)
    back, _ = read_shard(tmp_path / "a.npz").window(0)
    assert back.agent_signal.tolist() == own.tolist()
    with pytest.raises(ShardError, match="agent_signal"):  # a row the shard's signals do not have
        write_shard(tmp_path / "b.npz", scene.dt, **{**arrays, "agent_signal": np.array([[3, 0, 0, 0]])})
    del arrays["agent_signal"]  # a shard from before the field (or a source without routes)
    write_shard(tmp_path / "c.npz", scene.dt, **arrays)
    old, _ = read_shard(tmp_path / "c.npz").window(0)
    assert old.agent_signal is None

    cropped, _ = crop_window(back, future, 2, np.random.default_rng(0))
    kept = torch.cdist(cropped.agent_state[:, -1, :2], back.agent_state[:, -1, :2]).argmin(1)
    assert torch.equal(cropped.agent_signal, back.agent_signal[kept])
    batch = collate([back, dataclasses.replace(cropped, agent_signal=None)])  # agents padded to 4
    assert batch.agent_signal.tolist() == [own.tolist(), [OWN_SIGNAL_UNKNOWN] * 4]
    batch.validate()
    with pytest.raises(ValueError, match="agent_signal"):
        dataclasses.replace(back, agent_signal=torch.tensor([3, 0, 0, 0])).validate()


def test_route_points_survive_the_shard_the_crop_and_the_rotation(make_scene, tmp_path):
    import math

    import numpy as np

    from model.data.dataset import crop_window, rotate_window
    from model.data.shards import ShardError, read_shard, write_shard
    from model.scene import NUM_ROUTE_POINTS

    scene, future = make_scene(num_agents=4)
    rng = np.random.default_rng(0)
    route = rng.normal(0, 50, (1, 4, NUM_ROUTE_POINTS, 2)).astype(np.float32)
    route_valid = rng.random((1, 4, NUM_ROUTE_POINTS)) > 0.3
    per_window = ("agent_state", "agent_valid", "agent_size", "agent_type", "predicted", "signal_state")
    shared = ("origin", "lane_xy", "lane_valid", "lane_attr", "signal_xy", "signal_valid")
    arrays = {k: getattr(scene, k).numpy()[None] for k in per_window} | {k: getattr(scene, k).numpy() for k in shared}
    arrays.update(future_state=future.state.numpy()[None], future_valid=future.valid.numpy()[None],
                  num_agents=np.array([4]), agent_route=route, agent_route_valid=route_valid)  # fmt: skip
    write_shard(tmp_path / "a.npz", scene.dt, **arrays)
    back, _ = read_shard(tmp_path / "a.npz").window(0)
    assert np.array_equal(back.agent_route.numpy(), route[0]) and np.array_equal(back.agent_route_valid.numpy(), route_valid[0])
    with pytest.raises(ShardError, match="together"):
        write_shard(tmp_path / "b.npz", scene.dt, **{k: v for k, v in arrays.items() if k != "agent_route_valid"})
    with pytest.raises(ShardError, match="agent_route"):
        write_shard(tmp_path / "b.npz", scene.dt, **{**arrays, "agent_route": route[:, :, :3]})

    cropped, _ = crop_window(back, future, 2, np.random.default_rng(0))
    kept = torch.cdist(cropped.agent_state[:, -1, :2], back.agent_state[:, -1, :2]).argmin(1)
    assert torch.equal(cropped.agent_route, back.agent_route[kept])
    turned, _ = rotate_window(back, future, math.pi / 2)  # the route turns with the agents
    rel = lambda s: s.agent_route - s.agent_state[:, -1, None, :2]  # noqa: E731
    torch.testing.assert_close(rel(turned)[..., 0], -rel(back)[..., 1], atol=1e-3, rtol=0)
    torch.testing.assert_close(rel(turned)[..., 1], rel(back)[..., 0], atol=1e-3, rtol=0)
