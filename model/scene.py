"""The contract between the bridge and the model: `SceneTensors` in, `Trajectories` out.

Axes (one vocabulary everywhere): `B` batch, `A` agents, `T` time steps (`T_h` history including the
current step, `T_f` future), `L` lane polylines, `P` points per polyline, `S` signal stop lines,
`D` hidden, `K` samples.

Frame: every position is in the *scene frame*: network coordinates (m, after SUMO's net offset)
minus `origin`. Positions are box centres, headings are yaw in radians counter-clockwise from +x,
speeds are m/s. No SUMO convention (front bumper, degrees clockwise from north) ever reaches here.

A single scene has no batch axis. `collate()` stacks scenes into a batch with a leading `B` axis,
padding every axis to the largest scene with masks; every field of a batched scene carries that
leading axis (`origin [B, 2]`, `dt` stays one float since a batch shares one step length).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np
import torch

T_HISTORY = 11  # steps of history including the current one (1 s at 0.1 s)
T_FUTURE = 80  # steps predicted (8 s at 0.1 s)
STEP_S = 0.1  # the model's step length (s)


class AgentType(enum.IntEnum):
    """Agent classes the model distinguishes (index into the type one-hot)."""

    PASSENGER = 0
    TRUCK_BUS = 1
    MOTORCYCLE = 2
    BICYCLE = 3
    PEDESTRIAN = 4


NUM_AGENT_TYPES = len(AgentType)


class SignalState(enum.IntEnum):
    """State of one controlled link's signal at one step."""

    OFF = 0  # off, unknown or not signalised at that step
    RED = 1
    YELLOW = 2
    GREEN = 3


NUM_SIGNAL_STATES = len(SignalState)

# `SceneTensors.agent_signal` values besides a signal row: the agent's lane ends at no signal on its
# route (on a junction, on an unsignalled lane, at its route's end) / its own signal is not given
OWN_SIGNAL_NONE = -1
OWN_SIGNAL_UNKNOWN = -2

# `SceneTensors.agent_route`: how far ahead along each agent's route (m, from its front bumper's place
# on its lane) its route points lie: dense near the agent, sparse far out (8 s at 30 m/s is 240 m)
ROUTE_AHEAD_M = (3.0, 6.0, 9.0, 12.0, 16.0, 20.0, 25.0, 31.0, 38.0, 46.0, 56.0, 70.0, 90.0, 120.0, 160.0, 220.0)
NUM_ROUTE_POINTS = len(ROUTE_AHEAD_M)

# lane_attr columns: [is_normal, is_internal_junction, allows x NUM_AGENT_TYPES, speed_limit_mps, width_m]
LANE_ATTR_DIM = 2 + NUM_AGENT_TYPES + 2
LANE_ATTR_SPEED = 2 + NUM_AGENT_TYPES  # column of the speed limit (m/s)
LANE_ATTR_WIDTH = LANE_ATTR_SPEED + 1  # column of the lane width (m)


def _check(name: str, t: torch.Tensor, shape: Sequence[int | None], dtype: torch.dtype) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != dtype:
        raise ValueError(f"{name}: dtype {t.dtype}, expected {dtype}")
    if t.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, t.shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: shape {list(t.shape)}, expected {want}")
    if t.is_floating_point() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains non-finite values")


_NOT_TENSORS = ("dt", "map_key")  # SceneTensors fields that are not tensors
_OPTIONAL = ("agent_signal", "agent_route", "agent_route_valid")  # tensor fields that may be None (not given)


@dataclasses.dataclass(frozen=True)
class SceneTensors:
    """One traffic scene (or a batch of them, with a leading `B` on every tensor field).

    Attributes:
        agent_state: [A, T_h, 4] f32, (x m, y m, yaw rad, speed m/s), scene frame; last step = now.
        agent_valid: [A, T_h] bool, the agent existed at that step (False: missing or padding).
        agent_size: [A, 2] f32, (length m, width m) of the box.
        agent_type: [A] i64, `AgentType`.
        predicted: [A] bool, True: the model drives it; False: "other" agent, context only.
        lane_xy: [L, P, 2] f32, m, scene frame, points along the lane's centre line in driving order.
        lane_valid: [L, P] bool, the point exists (pieces shorter than P points are padded).
        lane_attr: [L, LANE_ATTR_DIM] f32, see LANE_ATTR_DIM: kind one-hot, allowed classes, speed
            limit (m/s), width (m).
        signal_xy: [S, 2] f32, m, scene frame, stop line of each signal-controlled link.
        signal_state: [S, T_h] i64, `SignalState` of each link over the history.
        signal_valid: [S] bool, the stop line exists (False: padding).
        origin: [2] f64, network coordinates (m) of the scene frame's origin.
        dt: float, step length (s) of the history and of the predicted future.
        map_key: identifies the map: scenes with the same non-empty key carry identical lane tensors
            (the bridge passes the network file's hash), so `generate()` may reuse what it encoded of
            the lanes. "" (the default): nothing is reused.
        agent_signal: [A] i64 or None (not given), each agent's own stop line: the row of `signal_xy`
            of the signal-controlled link at the end of its current lane towards the next edge of its
            route; OWN_SIGNAL_NONE where its lane ends at none, OWN_SIGNAL_UNKNOWN where not known
            (sources without routes, agents the bridge does not drive). Read by models with
            `ModelConfig.own_signal`.
        agent_route: [A, R, 2] f32 or None (not given), m, scene frame: points on the centre lines of
            the lanes each agent's route takes next, `ROUTE_AHEAD_M` ahead of it along them (the lane it
            must be on for the next edge, the junction's internal lane, the next edges' lanes). Read by
            models with `ModelConfig.route_ahead`, for predicted agents.
        agent_route_valid: [A, R] bool or None (given with `agent_route`): the route goes that far
            (False: it ends before, the route is not known, or padding).
    """

    agent_state: torch.Tensor  # [A, T_h, 4] f32
    agent_valid: torch.Tensor  # [A, T_h] bool
    agent_size: torch.Tensor  # [A, 2] f32
    agent_type: torch.Tensor  # [A] i64
    predicted: torch.Tensor  # [A] bool
    lane_xy: torch.Tensor  # [L, P, 2] f32
    lane_valid: torch.Tensor  # [L, P] bool
    lane_attr: torch.Tensor  # [L, LANE_ATTR_DIM] f32
    signal_xy: torch.Tensor  # [S, 2] f32
    signal_state: torch.Tensor  # [S, T_h] i64
    signal_valid: torch.Tensor  # [S] bool
    origin: torch.Tensor  # [2] f64
    dt: float = STEP_S
    map_key: str = ""
    agent_signal: torch.Tensor | None = None  # [A] i64
    agent_route: torch.Tensor | None = None  # [A, R, 2] f32
    agent_route_valid: torch.Tensor | None = None  # [A, R] bool

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def batched(self) -> bool:
        return self.agent_state.ndim == 4

    @property
    def num_agents(self) -> int:
        return int(self.agent_state.shape[-3])

    @property
    def num_history(self) -> int:
        return int(self.agent_state.shape[-2])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_xy.shape[-3])

    @property
    def num_signals(self) -> int:
        return int(self.signal_xy.shape[-2])

    @property
    def device(self) -> torch.device:
        return self.agent_state.device

    # ---- checks and moves --------------------------------------------------------------------
    def validate(self) -> SceneTensors:
        """Check shapes, dtypes and finiteness; raise ValueError naming the first bad field."""
        b = [None] if self.batched else []
        a, t, lanes = self.agent_state.shape[-3], self.agent_state.shape[-2], self.lane_xy.shape[-3]
        p, s = self.lane_xy.shape[-2], self.signal_xy.shape[-2]
        if self.agent_state.ndim not in (3, 4):
            raise ValueError(f"agent_state: {self.agent_state.ndim} dims, expected 3 (or 4 batched)")
        _check("agent_state", self.agent_state, [*b, a, t, 4], torch.float32)
        _check("agent_valid", self.agent_valid, [*b, a, t], torch.bool)
        _check("agent_size", self.agent_size, [*b, a, 2], torch.float32)
        _check("agent_type", self.agent_type, [*b, a], torch.int64)
        _check("predicted", self.predicted, [*b, a], torch.bool)
        _check("lane_xy", self.lane_xy, [*b, lanes, p, 2], torch.float32)
        _check("lane_valid", self.lane_valid, [*b, lanes, p], torch.bool)
        _check("lane_attr", self.lane_attr, [*b, lanes, LANE_ATTR_DIM], torch.float32)
        _check("signal_xy", self.signal_xy, [*b, s, 2], torch.float32)
        _check("signal_state", self.signal_state, [*b, s, t], torch.int64)
        _check("signal_valid", self.signal_valid, [*b, s], torch.bool)
        _check("origin", self.origin, [*b, 2], torch.float64)
        if self.agent_signal is not None:
            _check("agent_signal", self.agent_signal, [*b, a], torch.int64)
            if a and bool((self.agent_signal < OWN_SIGNAL_UNKNOWN).any() | (self.agent_signal >= s).any()):
                raise ValueError(f"agent_signal: values outside {OWN_SIGNAL_UNKNOWN}..{s - 1} (rows of signal_xy)")
        if (self.agent_route is None) != (self.agent_route_valid is None):
            raise ValueError("agent_route and agent_route_valid: give both or neither")
        if self.agent_route is not None:
            _check("agent_route", self.agent_route, [*b, a, NUM_ROUTE_POINTS, 2], torch.float32)
            _check("agent_route_valid", self.agent_route_valid, [*b, a, NUM_ROUTE_POINTS], torch.bool)
        if not (isinstance(self.dt, float) and self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"dt: {self.dt!r}, expected a positive float (s)")
        if not isinstance(self.map_key, str):
            raise ValueError(f"map_key: {self.map_key!r}, expected a str")
        if t < 2:
            raise ValueError(f"agent_state: {t} history steps, need at least 2")
        if a and bool((self.agent_type < 0).any() | (self.agent_type >= NUM_AGENT_TYPES).any()):
            raise ValueError("agent_type: values outside AgentType")
        if s and bool((self.signal_state < 0).any() | (self.signal_state >= NUM_SIGNAL_STATES).any()):
            raise ValueError("signal_state: values outside SignalState")
        if a and bool((self.predicted & ~self.agent_valid[..., -1]).any()):
            raise ValueError("predicted: a predicted agent must be valid at the current step")
        return self

    def as_batch(self) -> SceneTensors:
        """This unbatched scene as a batch of one: views with a leading axis of 1, no copy (`collate`
        would copy every lane of the network, ~2 ms for a 32x32 grid's 67k lane pieces)."""
        return dataclasses.replace(
            self,
            **{name: t[None] for name, t in self._tensors()},
        )

    def to(self, device: torch.device | str) -> SceneTensors:
        """A copy with every tensor on `device` (origin stays float64)."""
        return dataclasses.replace(
            self,
            **{name: t.to(device) for name, t in self._tensors()},
        )

    def _tensors(self):
        """(name, tensor) of every tensor field that is given."""
        for f in dataclasses.fields(self):
            t = getattr(self, f.name)
            if f.name not in _NOT_TENSORS and t is not None:
                yield f.name, t

    @staticmethod
    def from_numpy(**arrays) -> SceneTensors:
        """Build from numpy arrays with the field names above, casting to the contract's dtypes."""
        dtypes = {
            "agent_state": torch.float32, "agent_valid": torch.bool, "agent_size": torch.float32,
            "agent_type": torch.int64, "predicted": torch.bool, "lane_xy": torch.float32,
            "lane_valid": torch.bool, "lane_attr": torch.float32, "signal_xy": torch.float32,
            "signal_state": torch.int64, "signal_valid": torch.bool, "origin": torch.float64,
            "agent_signal": torch.int64, "agent_route": torch.float32, "agent_route_valid": torch.bool,
        }  # fmt: skip
        dt = float(arrays.pop("dt", STEP_S))
        map_key = str(arrays.pop("map_key", ""))
        unknown = set(arrays) - set(dtypes)
        if unknown:
            raise ValueError(f"unknown SceneTensors fields: {sorted(unknown)}")
        fields = {k: torch.as_tensor(np.ascontiguousarray(v)).to(dtypes[k]) for k, v in arrays.items() if v is not None}
        return SceneTensors(**fields, dt=dt, map_key=map_key)


@dataclasses.dataclass(frozen=True)
class FutureTensors:
    """Ground truth for training and open-loop evaluation (aligned with a SceneTensors' agents).

    Attributes:
        state: [A, T_f, 4] f32, (x, y, yaw, speed) at steps 1..T_f after now, scene frame.
        valid: [A, T_f] bool, the agent existed at that step.
    """

    state: torch.Tensor  # [A, T_f, 4] f32
    valid: torch.Tensor  # [A, T_f] bool

    def to(self, device: torch.device | str) -> FutureTensors:
        return FutureTensors(self.state.to(device), self.valid.to(device))


@dataclasses.dataclass(frozen=True)
class Trajectories:
    """What `generate()` returns: K sampled futures for every agent of the scene, scene frame.

    Attributes:
        xy: [K, A, T_f, 2] f32, box centre (m), steps 1..T_f after now.
        yaw: [K, A, T_f] f32, rad, counter-clockwise from +x.
        speed: [K, A, T_f] f32, m/s.
        valid: [K, A, T_f] bool, True for predicted agents whose output is finite.
        dt: float, step length (s).
    """

    xy: torch.Tensor  # [K, A, T_f, 2]
    yaw: torch.Tensor  # [K, A, T_f]
    speed: torch.Tensor  # [K, A, T_f]
    valid: torch.Tensor  # [K, A, T_f]
    dt: float = STEP_S


def _pad_to(t: torch.Tensor, shape: Sequence[int], value=0) -> torch.Tensor:
    pad: list[int] = []
    for have, want in zip(reversed(t.shape), reversed(shape)):
        pad += [0, want - have]
    return torch.nn.functional.pad(t, pad, value=value) if any(pad) else t


def _not_known(name: str, num_agents: int) -> torch.Tensor:
    """An optional field's value for `num_agents` agents whose value is not known."""
    if name == "agent_signal":
        return torch.full((num_agents,), OWN_SIGNAL_UNKNOWN, dtype=torch.int64)
    if name == "agent_route":
        return torch.zeros(num_agents, NUM_ROUTE_POINTS, 2)
    return torch.zeros(num_agents, NUM_ROUTE_POINTS, dtype=torch.bool)  # agent_route_valid


def collate(scenes: Sequence[SceneTensors]) -> SceneTensors:
    """Stack single scenes into one batch, padding agents, lanes, points and signals with masks."""
    if not scenes:
        raise ValueError("collate: no scenes")
    dts = {s.dt for s in scenes}
    if len(dts) != 1:
        raise ValueError(f"collate: scenes with different dt {sorted(dts)}")
    out = {}
    keys = {s.map_key for s in scenes}
    for f in dataclasses.fields(SceneTensors):
        if f.name in _NOT_TENSORS:
            continue
        ts = [getattr(s, f.name) for s in scenes]
        if f.name in _OPTIONAL:
            if all(t is None for t in ts):
                continue
            # (a scene without the field: every agent's is not known; padding agents neither)
            ts = [_not_known(f.name, s.num_agents) if t is None else t for s, t in zip(scenes, ts)]
        shape = [max(t.shape[i] for t in ts) for i in range(ts[0].ndim)]
        pad = OWN_SIGNAL_UNKNOWN if f.name == "agent_signal" else 0
        out[f.name] = torch.stack([_pad_to(t, shape, pad) for t in ts])
    return SceneTensors(**out, dt=dts.pop(), map_key=keys.pop() if len(keys) == 1 else "")


def collate_future(futures: Sequence[FutureTensors], num_agents: int) -> FutureTensors:
    """Stack futures into a batch, padding agents to `num_agents`."""
    t_f = max(f.state.shape[1] for f in futures)
    return FutureTensors(
        torch.stack([_pad_to(f.state, [num_agents, t_f, 4]) for f in futures]),
        torch.stack([_pad_to(f.valid, [num_agents, t_f]) for f in futures]),
    )
