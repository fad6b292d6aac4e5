"""Scripted drivers for the loop's tests: plans along each learned car's heading at a constant acceleration
(the fixtures `straight` and `straight_samples`)."""

import numpy as np
import pytest
import torch

from bridge.policies import ConstantVelocityPolicy, Samples


def straight_samples(scene, start_speed, gain) -> Samples:
    """K plans for every learned car of `scene`: along its current heading from its place now, starting at
    `start_speed(speed)` and gaining `gain(speed)` (m/s, m/s^2, each [K, A_p] or broadcastable to it,
    given the cars' speeds now [A_p]) over the whole 8 s horizon."""
    rows = torch.nonzero(scene.predicted).flatten().numpy()  # [A_p]
    now = scene.agent_state[rows, -1].double().numpy()  # [A_p, 4] x, y, yaw, speed
    t = np.arange(1, 81) * scene.dt  # [T] s
    v0 = np.atleast_2d(start_speed(now[:, 3]))[..., None]  # [K, A_p, 1]
    a = np.atleast_2d(gain(now[:, 3]))[..., None]  # [K, A_p, 1]
    v0, a = np.broadcast_arrays(v0, a)
    s = v0 * t + 0.5 * a * t**2  # [K, A_p, T] m along the heading
    heading = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)  # [A_p, 2]
    xy = now[None, :, None, :2] + s[..., None] * heading[None, :, None]  # [K, A_p, T, 2]
    speed = v0 + a * t
    yaw = np.broadcast_to(now[None, :, 2:3], speed.shape)
    return Samples(rows, xy, yaw, speed, np.ones(speed.shape, bool))


class Straight(ConstantVelocityPolicy):
    """One plan per car (`straight_samples` with `start_speed` and `gain`, callables of the speeds now)."""

    def __init__(self, start_speed, gain):
        super().__init__()
        self.start_speed, self.gain = start_speed, gain

    def plan(self, scene, seed):
        samples = straight_samples(scene, self.start_speed, self.gain)
        return samples.take(np.zeros(len(samples.rows), dtype=np.int64))


@pytest.fixture
def straight():
    """The class `Straight`: a policy of one straight plan per car."""
    return Straight


@pytest.fixture(name="straight_samples")
def straight_samples_fixture():
    """The function `straight_samples`: K straight plans per car."""
    return straight_samples
