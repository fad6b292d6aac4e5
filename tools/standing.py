#!/usr/bin/env python3
"""Why do learned cars stand? Closed-loop diagnosis of the model's plans for standing vehicles.

Runs a bundled network with the model driving every vehicle (safety layer on), keeps the scenes the
policy saw at a few replans, and for every learned vehicle standing there (speed < 0.3 m/s) reports
the plan's displacement after 1 s and 3 s, by situation (queued behind a leader, free at a red or
green stop line, free with no stop line ahead). For the free-standing ones it then asks the model
again with one input changed at a time: every other agent hidden, the car's own past hidden, the
signals hidden, a made-up history of driving at 2 m/s, and, for a car whose lane ends at a light on
its route, that link red / green over the whole history (every scene carries each car's own stop
line, `SceneTensors.agent_signal`; a model without `own_signal` reads the link among its nearest
stop lines). A car is free at a light when its own stop line is within STOP_LINE_M. JSON to stdout
and `--out`:

    python tools/standing.py [--network grid] [--checkpoint PATH] [--at 600 900 1200] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from bridge.config import RunConfig
from bridge.loop import Loop
from bridge.policies import TSDiTPolicy, default_checkpoint
from model.scene import SceneTensors, SignalState

ROOT = Path(__file__).resolve().parents[1]
STANDING_MPS = 0.3  # a vehicle slower than this stands
AHEAD_M, BAND_M = 30.0, 2.0  # a leader: another agent up to AHEAD_M ahead, within BAND_M of the heading line
STOP_LINE_M = 15.0  # a stop line up to this far ahead, within 2.5 m of the heading line, is the car's


class _Keeper(TSDiTPolicy):
    """The checkpoint's policy, keeping the scenes of the chosen replans (with each car's own stop line)."""

    def __init__(self, checkpoint: Path, at: set[int]):
        super().__init__(checkpoint, threads=1)
        self.reads_own_signal = True  # (a model without `own_signal` does not read it)
        self.at, self.calls, self.scenes = at, 0, []

    def plan(self, scene: SceneTensors, seed: int):
        self.calls += 1
        if self.calls in self.at:
            self.scenes.append(scene)
        return super().plan(scene, seed)


def _moved(model, scene: SceneTensors, rows: np.ndarray, steps: list[int]) -> np.ndarray:
    """Displacement (m) [n, len(steps)] of the agents at `rows` [n] after each of `steps` + 1 plan steps
    (one seeded sample)."""
    traj = model.generate(scene, 1, torch.Generator().manual_seed(0))
    now = scene.agent_state[rows, -1, :2]
    return torch.linalg.norm(traj.xy[0, rows][:, steps] - now[:, None], dim=-1).numpy()


def _situation(scene: SceneTensors, i: int) -> str:
    st = scene.agent_state[:, -1].numpy()
    xy, yaw, speed = st[:, :2], st[:, 2], st[:, 3]
    now = scene.agent_valid[:, -1].numpy()
    heading = np.array([np.cos(yaw[i]), np.sin(yaw[i])])
    left = np.array([-heading[1], heading[0]])
    d = xy - xy[i]
    ahead = now & (d @ heading > 0.1) & (d @ heading < AHEAD_M) & (np.abs(d @ left) < BAND_M)
    if ahead.any():
        j = np.flatnonzero(ahead)[np.argmin((d @ heading)[ahead])]
        return "queued, leader standing" if speed[j] < STANDING_MPS else "queued, leader moving"
    own = int(scene.agent_signal[i])
    if own < 0 or float((scene.signal_xy[own].numpy() - xy[i]) @ heading) > STOP_LINE_M:
        return "free, no stop line ahead"
    state = int(scene.signal_state[own, -1])
    return {SignalState.RED: "free at red", SignalState.YELLOW: "free at yellow",
            SignalState.GREEN: "free at green"}.get(state, "free, signal off")  # fmt: skip


def _variants(scene: SceneTensors, i: int) -> dict[str, SceneTensors]:
    """The scene with one input changed for agent i."""
    alone = torch.zeros_like(scene.predicted)
    alone[i] = True
    no_past = scene.agent_valid.clone()
    no_past[i, :-1] = False
    state = scene.agent_state.clone()
    t_h = state.shape[1]
    back = torch.arange(t_h - 1, -1, -1, dtype=torch.float32) * 0.2  # m behind now at 2 m/s
    yaw = float(state[i, -1, 2])
    state[i, :, 0] = state[i, -1, 0] - back * np.cos(yaw)
    state[i, :, 1] = state[i, -1, 1] - back * np.sin(yaw)
    state[i, :, 2], state[i, :, 3] = yaw, 2.0
    moving_valid = scene.agent_valid.clone()
    moving_valid[i] = True
    own = int(scene.agent_signal[i])
    lights = {}
    for name, colour in (("own light red", SignalState.RED), ("own light green", SignalState.GREEN)):
        if own >= 0:
            signal_state = scene.signal_state.clone()
            signal_state[own] = int(colour)
            lights[name] = dataclasses.replace(scene, signal_state=signal_state)
    return {
        "others hidden": dataclasses.replace(scene, agent_valid=scene.agent_valid & alone[:, None],
                                             predicted=scene.predicted & alone),  # fmt: skip
        "own past hidden": dataclasses.replace(scene, agent_valid=no_past),
        "signals hidden": dataclasses.replace(scene, signal_valid=torch.zeros_like(scene.signal_valid)),
        "history driving at 2 m/s": dataclasses.replace(scene, agent_state=state, agent_valid=moving_valid),
        **lights,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--network", default="grid", choices=["grid", "arterial", "highway", "roundabout"])
    ap.add_argument("--checkpoint", type=Path, default=default_checkpoint())
    ap.add_argument("--at", type=int, nargs="+", default=[600, 900, 1200], help="replans whose scenes are kept")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "standing.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    policy = _Keeper(args.checkpoint, set(args.at))
    cfg = RunConfig(scenario=str(ROOT / "networks" / args.network / f"{args.network}.sumocfg"),
                    checkpoint=str(args.checkpoint), steps=max(args.at) + 1,
                    out=str(args.out.with_name(f"{args.out.stem}-run")),  # beside --out: runs can go side by side
                    fcd=False, threads=1, progress=False)  # fmt: skip
    Loop(cfg, policy=policy).run()
    model = policy.model
    by_situation: dict[str, list[tuple[float, float]]] = {}
    changed: dict[str, list[tuple[float, float]]] = {"as driven": []}  # plan after 1 s and 3 s
    for scene in policy.scenes:
        speed = scene.agent_state[:, -1, 3].numpy()
        rows = np.flatnonzero(scene.predicted.numpy() & scene.agent_valid[:, -1].numpy() & (speed < STANDING_MPS))
        if not len(rows):
            continue
        moved = _moved(model, scene, rows, [9, 29])  # [n, 2] after 1 s and 3 s
        for i, (a, b) in zip(rows.tolist(), moved.tolist()):
            kind = _situation(scene, i)
            by_situation.setdefault(kind, []).append((a, b))
            if kind.startswith("free"):
                changed["as driven"].append((a, b))
                for name, variant in _variants(scene, i).items():
                    changed.setdefault(name, []).append(tuple(_moved(model, variant, np.array([i]), [9, 29])[0].tolist()))
    report = {
        "network": args.network, "checkpoint": str(args.checkpoint), "replans": args.at,
        "standing_by_situation": {k: {"vehicles": len(v), "plan_1s_m": round(float(np.mean([x[0] for x in v])), 3),
                                      "plan_3s_m": round(float(np.mean([x[1] for x in v])), 3)}
                                  for k, v in sorted(by_situation.items())},
        **{f"free_standing_plan_{t}s_m": {k: round(float(np.mean([x[c] for x in v])), 3) if v else None
                                          for k, v in changed.items()} for c, t in enumerate((1, 3))},
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    sys.stdout.write(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
