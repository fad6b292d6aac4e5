"""Synthetic scenes for the model tests: agents moving with constant acceleration and turn rate,
one lane piece along each agent's path plus a few distractor lanes, a few signals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import PRESETS
from model.scene import LANE_ATTR_DIM, FutureTensors, SceneTensors


def synthetic_scene(
    num_agents: int = 6,
    seed: int = 0,
    t_history: int = 11,
    t_future: int = 20,
    num_points: int = 8,
    extra_lanes: int = 3,
    num_signals: int = 3,
    extent_m: float = 60.0,
    dt: float = 0.1,
) -> tuple[SceneTensors, FutureTensors]:
    rng = np.random.default_rng(seed)
    a, t = num_agents, t_history + t_future
    xy = np.zeros((a, t, 2))
    yaw = np.zeros((a, t))
    v = np.zeros((a, t))
    xy[:, 0] = rng.uniform(-extent_m, extent_m, (a, 2))
    yaw[:, 0] = rng.uniform(-np.pi, np.pi, a)
    v[:, 0] = rng.uniform(4.0, 12.0, a)
    acc = rng.uniform(-1.0, 1.0, a)
    rate = rng.uniform(-0.15, 0.15, a)
    for i in range(1, t):
        v[:, i] = np.maximum(v[:, i - 1] + acc * dt, 0.5)
        yaw[:, i] = yaw[:, i - 1] + rate * dt
        xy[:, i] = xy[:, i - 1] + dt * v[:, i, None] * np.stack([np.cos(yaw[:, i]), np.sin(yaw[:, i])], -1)
    state = np.concatenate([xy, yaw[..., None], v[..., None]], -1).astype(np.float32)  # [A, T, 4]
    pick = np.linspace(0, t - 1, num_points).round().astype(int)
    lanes = [xy[i, pick] for i in range(a)]
    for _ in range(extra_lanes):
        start = rng.uniform(-extent_m, extent_m, 2)
        ang = rng.uniform(-np.pi, np.pi)
        lanes.append(start + np.linspace(0, 40, num_points)[:, None] * np.array([np.cos(ang), np.sin(ang)]))
    lane_xy = np.stack(lanes).astype(np.float32)  # [L, P, 2]
    lane_attr = np.zeros((len(lanes), LANE_ATTR_DIM), np.float32)
    lane_attr[:, 0] = 1.0
    lane_attr[:, 2] = 1.0
    lane_attr[:, -2] = 13.9
    lane_attr[:, -1] = 3.2
    scene = SceneTensors.from_numpy(
        agent_state=state[:, :t_history],
        agent_valid=np.ones((a, t_history), bool),
        agent_size=np.tile(np.array([[4.5, 1.8]], np.float32), (a, 1)),
        agent_type=np.zeros(a, np.int64),
        predicted=np.ones(a, bool),
        lane_xy=lane_xy,
        lane_valid=np.ones(lane_xy.shape[:2], bool),
        lane_attr=lane_attr,
        signal_xy=rng.uniform(-extent_m, extent_m, (num_signals, 2)).astype(np.float32),
        signal_state=rng.integers(0, 4, (num_signals, t_history)),
        signal_valid=np.ones(num_signals, bool),
        origin=np.zeros(2),
        dt=dt,
    ).validate()
    future = FutureTensors(torch.from_numpy(state[:, t_history:]), torch.ones(a, t_future, dtype=torch.bool))
    return scene, future


@pytest.fixture
def tiny_cfg():
    return PRESETS["tsdit-tiny"]


@pytest.fixture
def make_scene():
    return synthetic_scene


def jitter_(model: torch.nn.Module, std: float = 0.05, seed: int = 0) -> torch.nn.Module:
    """Perturb every parameter (zero-initialised adaLN layers included) so that every path of an
    untrained model is exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(std * torch.randn(p.shape, generator=g))
    return model


@pytest.fixture
def tiny_model(tiny_cfg):
    from model.tsdit import TSDiT

    torch.manual_seed(0)
    return jitter_(TSDiT(tiny_cfg)).eval()


@pytest.fixture
def jitter():
    return jitter_
