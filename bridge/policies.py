"""Who drives the learned vehicles: one interface, three documented policies.

- `sumo`: no control. The native run, the baseline every comparison needs.
- `cv`: constant velocity along the current heading, the standard sim-agent baseline
  (Montali et al., WOSAC 2023). It does not brake for anything: what it hits is counted.
- `tsdit`: the model. The bridge calls `model.generate(scene)` and nothing else.

A policy maps the scene to a `Plan` for the predicted agents; the loop follows a plan for
`replan_every` steps before asking again.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import torch

from bridge.errors import InputError
from model.scene import SceneTensors

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Plan:
    """Planned future of the predicted agents, scene frame.

    Attributes:
        rows: [A_p] i64, index of each planned agent in the scene's agent axis.
        xy: [A_p, T, 2] f32 or f64, box centre (m), steps 1..T after now.
        yaw: [A_p, T] f32 or f64, rad.
        speed: [A_p, T] f32 or f64, m/s.
        valid: [A_p, T] bool, finite and usable.
    (The model's plans stay in its f32; the loop reads the rows it needs as f64.)
    """

    rows: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray


@dataclasses.dataclass(frozen=True)
class Samples:
    """K sampled plans of the predicted agents, scene frame: the loop takes one of them for each agent
    (`Loop._choose`).

    Attributes:
        rows: [A_p] i64, index of each planned agent in the scene's agent axis.
        xy: [K, A_p, T, 2] f32 or f64, box centre (m), steps 1..T after now.
        yaw: [K, A_p, T] f32 or f64, rad.
        speed: [K, A_p, T] f32 or f64, m/s.
        valid: [K, A_p, T] bool, finite and usable.
    """

    rows: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray

    def take(self, choice: np.ndarray) -> Plan:
        """The plan made of sample `choice[i]` for agent i (`choice` [A_p] i64)."""
        if self.xy.shape[0] == 1:  # (one sample: views, no copy)
            return Plan(self.rows, self.xy[0], self.yaw[0], self.speed[0], self.valid[0])
        a = np.arange(len(self.rows))
        return Plan(self.rows, self.xy[choice, a], self.yaw[choice, a], self.speed[choice, a], self.valid[choice, a])


class Policy:
    """Base class: `plan(scene)` for the agents marked `predicted`; `samples(scene, k)` where the policy
    can draw more than one plan (`stochastic`)."""

    name = "base"
    drives = True  # False: the policy never moves a vehicle (the native run)
    checkpoint: str | None = None
    sampling_steps: int | None = None  # the model's DDIM steps (None: no model)
    start_noise_scale: float | None = None  # the model's start-noise scale (None: no model)
    reads_own_signal = False  # True: the loop gives each learned vehicle's own stop line (`agent_signal`)
    reads_route = False  # True: the loop gives each learned vehicle's route ahead (`agent_route`)
    # True: plan() may itself call SUMO (remove or move vehicles), so after it the loop checks which of
    # the surveyed vehicles are still there; False promises it never does (the policies here, and a
    # subclass of them unless it says True), which spares that check (~0.1 ms a step at 500 vehicles)
    calls_sumo = True
    # True: `samples` draws k different plans (the model); False: the policy has one plan per scene
    stochastic = False

    def plan(self, scene: SceneTensors, seed: int) -> Plan:
        raise NotImplementedError

    def samples(self, scene: SceneTensors, seed: int, k: int) -> Samples:
        """k plans of the predicted agents; a policy that is not `stochastic` has one, whatever k."""
        p = self.plan(scene, seed)
        return Samples(p.rows, p.xy[None], p.yaw[None], p.speed[None], p.valid[None])


class SumoPolicy(Policy):
    """SUMO's own drivers for everyone: no vehicle is moved by the bridge."""

    name = "sumo"
    drives = False
    calls_sumo = False

    def plan(self, scene: SceneTensors, seed: int) -> Plan:
        empty = np.zeros((0, 1))
        return Plan(np.zeros(0, np.int64), np.zeros((0, 1, 2)), empty, empty, empty.astype(bool))


class ConstantVelocityPolicy(Policy):
    """Keep the current speed along the current heading for `horizon` steps."""

    name = "cv"
    calls_sumo = False

    def __init__(self, horizon: int = 80):
        self.horizon = horizon

    def plan(self, scene: SceneTensors, seed: int) -> Plan:
        rows = torch.nonzero(scene.predicted).flatten().numpy()  # [A_p]
        now = scene.agent_state[rows, -1].double().numpy()  # [A_p, 4]
        k = np.arange(1, self.horizon + 1, dtype=np.float64) * scene.dt  # [T] s
        heading = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)  # [A_p, 2]
        xy = now[:, None, :2] + (now[:, 3, None] * k[None, :])[..., None] * heading[:, None, :]  # [A_p, T, 2]
        yaw = np.repeat(now[:, 2:3], self.horizon, axis=1)
        speed = np.repeat(now[:, 3:4], self.horizon, axis=1)
        return Plan(rows, xy, yaw, speed, np.isfinite(xy).all(-1))


class TSDiTPolicy(Policy):
    """The learned model: one `generate` call for every predicted agent of the scene."""

    name = "tsdit"
    calls_sumo = False
    stochastic = True

    def __init__(self, checkpoint: Path, device: str = "cpu", threads: int | None = None,
                 sampling_steps: int | None = None, noise_scale: float | None = None):  # fmt: skip
        if threads:
            torch.set_num_threads(threads)
        self.model, self.extra = load_model(checkpoint, device, sampling_steps, noise_scale)
        self.checkpoint = str(checkpoint)
        self.sampling_steps = int(self.model.cfg.sampling_steps)
        self.start_noise_scale = float(self.model.cfg.start_noise_scale)
        self.step_s = float(self.model.cfg.dt)
        self.reads_own_signal = bool(self.model.cfg.own_signal)
        self.reads_route = bool(self.model.cfg.route_ahead)

    def plan(self, scene: SceneTensors, seed: int) -> Plan:
        return self.samples(scene, seed, 1).take(np.zeros(int(scene.predicted.sum()), dtype=np.int64))

    def samples(self, scene: SceneTensors, seed: int, k: int) -> Samples:
        """One `generate` call for k samples of every predicted agent."""
        rows = torch.nonzero(scene.predicted).flatten()
        gen = torch.Generator().manual_seed(seed)
        traj = self.model.generate(scene, num_samples=k, generator=gen)
        xy = traj.xy[:, rows].numpy()  # [K, A_p, T_f, 2] f32
        return Samples(
            rows.numpy(),
            xy,
            traj.yaw[:, rows].numpy(),
            traj.speed[:, rows].numpy(),
            traj.valid[:, rows].numpy() & np.isfinite(xy).all(-1),
        )


def load_model(checkpoint: Path, device: str = "cpu", sampling_steps: int | None = None,
               noise_scale: float | None = None):  # fmt: skip
    """A checkpoint for inference -> (model in eval mode, extra); `sampling_steps` replaces its DDIM
    steps and `noise_scale` its start-noise scale. A bad file, a bad number of steps or a scale outside
    0..1 is an InputError naming the file or the flag."""
    from model.checkpoint import CheckpointError, load_checkpoint

    if noise_scale is not None and not 0.0 <= noise_scale <= 1.0:
        raise InputError("--noise-scale", f"must be within 0..1, got {noise_scale}")
    try:
        model, extra = load_checkpoint(checkpoint, map_location=device, sampling_steps=sampling_steps,
                                       start_noise_scale=noise_scale)  # fmt: skip
    except CheckpointError as e:
        raise InputError(str(checkpoint), str(e).split(": ", 1)[-1]) from None
    except ValueError as e:  # the sampling steps asked for
        raise InputError("--sampling-steps", str(e)) from None
    return model.eval(), extra


def default_checkpoint() -> Path:
    """The checkpoint shipped with the package."""
    return Path(__file__).resolve().parent / "checkpoints" / "tsdit-s.pt"


def make_policy(name: str, checkpoint: str | None, device: str = "cpu", threads: int | None = None,
                sampling_steps: int | None = None, noise_scale: float | None = None) -> Policy:  # fmt: skip
    if name == "sumo":
        return SumoPolicy()
    if name == "cv":
        return ConstantVelocityPolicy()
    if name == "tsdit":
        path = Path(checkpoint) if checkpoint else default_checkpoint()
        if not path.is_file():
            where = "--checkpoint" if checkpoint else "the bundled checkpoint"
            raise InputError(str(path), f"no checkpoint available ({where} does not exist)")
        return TSDiTPolicy(path, device=device, threads=threads, sampling_steps=sampling_steps, noise_scale=noise_scale)
    raise InputError("--policy", f"unknown policy '{name}' (choose sumo, cv or tsdit)")
