"""Closed-loop safety counters and realism features of one run, from the project's own checks.

`ClosedLoopMonitor` is built once per run and fed one `Frame` per step by the loop (after reading,
before the plan is written). Every check comes from `model.metrics`:

- collisions: `box_overlaps` of the vehicles' oriented boxes, every step. A pair is counted once
  when it starts to overlap and not again while it stays in contact (it counts again after it
  separated for at least one step).
- off-road: `DrivableArea.boxes_offroad` (lane strips = lane shape +- width / 2, plus junction
  polygons; any box corner outside is off-road), every `every` steps. Counted as vehicle-steps
  (of the checked steps), as onsets (on-road -> off-road between two checks) and as vehicles that
  were ever off-road.
- red-light violations: `red_light_crossings` of the front bumper's step from the previous step
  to this one over each stop line, every step. A stop line is the segment across the incoming
  lane (centre `stop_xy`, perpendicular to `stop_dir`, `stop_width` long). Several links that
  leave the same lane share one stop line; it counts as red only when every one of them is red
  at both ends of the step (a vehicle passing the line of a red left turn next to a green
  straight movement is not flagged: which link it takes is not known here). Steps longer than
  `max_speed_mps * dt` (teleports, re-insertions) are not tested.
- vehicle-km: sum of speed * dt over vehicle-steps (as in summary.json).

Each count is kept for all vehicles and for the learned ones (a pair counts as learned when at
least one of the two vehicles is learned at the onset).

Realism features (WOSAC names of `model.metrics.REALISM_FEATURES`) are sampled on every `every`-th
step for every vehicle present: `linear_speed` (m/s, SUMO's speed), `linear_acceleration` (m/s^2,
backward difference of speed), `angular_speed` (rad/s, backward difference of yaw),
`distance_to_nearest_object` (m, signed), `time_to_collision` (s) and `distance_to_road_edge`
(m, signed; nearest of the 3 nearest centres, clipped at 40 m; road edge clipped at 5 m, which
keeps the check cheap and only merges the far off-road bins). Memory is O(vehicles x sampled steps), capped at `max_samples` rows (sampling stops
there and `features.truncated` says so).

Keys of `result()` (also `monitor.json`):

    format                    1
    steps                     steps seen by `update`
    dt_s, every               step length (s) and the off-road / feature sampling period (steps)
    checked_steps             steps on which off-road and features were computed
    all, learned              one block each:
        vehicles                  distinct vehicles seen (learned: ever learned)
        vehicle_steps             vehicle-steps
        vehicle_km                km driven (speed * dt)
        collisions                new overlapping pairs (onsets)
        collision_vehicles        vehicles in at least one overlap
        offroad_events            on-road -> off-road onsets (first check of a vehicle included)
        offroad_vehicle_steps     off-road vehicle-steps among the checked ones
        offroad_checked_vehicle_steps  vehicle-steps that were checked
        offroad_fraction          {"value", "valid"} offroad_vehicle_steps / checked ones
        offroad_vehicles          vehicles ever off-road
        red_light_violations      red stop-line crossings
        per_1000_vkm              {"collisions", "offroad_events", "red_light_violations"}, each
                                  {"value", "valid"} (value null when no distance was driven)
    features                  {"file": "features.npz", "samples", "vehicles", "truncated"}
    checks                    the parameters used (tolerance, radius rules), for the record

`features.npz` (no pickle): vehicle_ids [V] str, vehicle_learned / vehicle_collided /
vehicle_offroad [V] bool (ever), sample_step [N] i32 (update index), sample_time_s [N] f64,
sample_vehicle [N] i32 (row in vehicle_ids), sample_learned [N] bool, one [N] f32 array per
feature name, dt_s, every.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from bridge.network import MapTensors
from bridge.observe import Frame, SignalLayout
from model.metrics import (
    RED,
    DrivableArea,
    box_overlaps,
    distance_to_nearest_object,
    distance_to_road_edge,
    rate_per_1000_vkm,
    red_light_crossings,
    time_to_collision,
)
from model.scene import STEP_S

log = logging.getLogger(__name__)

MONITOR_FORMAT = 1
FEATURES = (
    "linear_speed",
    "linear_acceleration",
    "angular_speed",
    "distance_to_nearest_object",
    "time_to_collision",
    "distance_to_road_edge",
)
GROUPS = ("all", "learned")
NEAREST_CANDIDATES = 3  # nearest centres tried for distance_to_nearest_object (cost grows with it)
ROAD_EDGE_MAX_M = 5.0  # distance_to_road_edge is clipped here (search radius; cost grows with it)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def stop_line_segments(signals: SignalLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One stop line per distinct incoming lane of `signals`.

    Returns:
        lines [S_l, 2, 2] m (endpoints, network coordinates), direction [S_l, 2] unit driving
        direction, group [S] i64 (the line of each controlled link).
    """
    n = signals.num_signals
    if n == 0:
        return np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    _, first, group = np.unique(np.asarray(signals.in_lane), return_index=True, return_inverse=True)
    c = signals.stop_xy[first]  # [S_l, 2]
    d = signals.stop_dir[first]  # [S_l, 2]
    normal = np.stack([-d[:, 1], d[:, 0]], 1) * (0.5 * signals.stop_width[first])[:, None]  # [S_l, 2]
    lines = np.stack([c + normal, c - normal], 1)  # [S_l, 2, 2]
    return lines, d, group.reshape(-1).astype(np.int64)


@dataclasses.dataclass
class _Counts:
    """Counters of one group (all or learned)."""

    vehicle_steps: int = 0
    vehicle_m: float = 0.0
    collisions: int = 0
    offroad_events: int = 0
    offroad_vehicle_steps: int = 0
    offroad_checked: int = 0
    red_light_violations: int = 0


class ClosedLoopMonitor:
    """Counts collisions, off-road and red-light violations, and samples realism features.

    Args:
        map_: the run's MapTensors (lane shapes and widths, junction shapes, network coordinates).
        signals: the run's SignalLayout (stop lines of the signal-controlled links).
        every: off-road check and feature sampling period in steps (collisions and red lights are
            checked every step).
        dt: step length (s).
        max_samples: cap on stored feature rows (vehicle x sampled step).
        offroad_tolerance_m: slack beyond half the lane width before a corner is off-road.
        max_speed_mps: steps longer than this speed x dt are not tested for red-light crossings.
    """

    def __init__(
        self,
        map_: MapTensors,
        signals: SignalLayout,
        every: int = 5,
        dt: float = STEP_S,
        max_samples: int = 2_000_000,
        offroad_tolerance_m: float = 0.1,
        max_speed_mps: float = 100.0,
    ) -> None:
        if every < 1:
            raise ValueError(f"every must be at least 1, got {every}")
        self.every = int(every)
        self.dt = float(dt)
        self.max_samples = int(max_samples)
        self.tolerance = float(offroad_tolerance_m)
        self.max_step_m = float(max_speed_mps) * self.dt + 1.0
        self.area = DrivableArea(
            map_.lane_shapes, np.asarray(map_.lane_width, np.float64), map_.junction_shapes,
            tolerance=self.tolerance,
        )  # fmt: skip
        self.lines, self.line_dir, self.line_of_link = stop_line_segments(signals)  # [S_l,2,2] [S_l,2] [S]
        self.steps = 0
        self.checked_steps = 0
        self.counts = {g: _Counts() for g in GROUPS}
        # per vehicle (row = first-seen order)
        self._row: dict[str, int] = {}
        self._ids: list[str] = []
        self._ever = {
            k: np.zeros(256, bool) for k in ("learned", "collided", "offroad", "offroad_l", "coll_l")
        }
        # previous step
        self._prev_row: dict[str, int] = {}  # id -> index in the previous frame
        self._prev_front = np.zeros((0, 2))
        self._prev_speed = np.zeros(0)
        self._prev_yaw = np.zeros(0)
        self._prev_line_red = np.zeros(len(self.lines), bool)
        self._active: set[tuple[str, str]] = set()
        self._last_off: dict[str, bool] = {}  # id -> off-road at its last check
        # feature samples: lists of per-step arrays
        self._samples: dict[str, list[np.ndarray]] = {
            k: [] for k in (*FEATURES, "step", "time", "vehicle", "learned")
        }
        self._n_samples = 0
        self.truncated = False

    # ---- per step ------------------------------------------------------------------------------
    def _rows(self, ids: tuple[str, ...]) -> np.ndarray:
        row = self._row
        for vid in ids:
            if vid not in row:
                row[vid] = len(self._ids)
                self._ids.append(vid)
        n = len(self._ids)
        if n > len(self._ever["learned"]):
            for k, a in self._ever.items():
                grown = np.zeros(max(2 * len(a), n), bool)
                grown[: len(a)] = a
                self._ever[k] = grown
        return np.fromiter((row[v] for v in ids), np.int64, len(ids))

    def _line_red(self, state: np.ndarray) -> np.ndarray:
        """[S] SignalState -> [S_l] bool, every link of the line is red."""
        if len(self.lines) == 0:
            return np.zeros(0, bool)
        not_red = np.bincount(
            self.line_of_link, weights=(np.asarray(state) != RED), minlength=len(self.lines)
        )
        return not_red == 0

    def update(self, frame: Frame, length: np.ndarray, width: np.ndarray, learned: np.ndarray) -> None:
        """Account one step.

        Args:
            frame: this step's Frame (xy box centre, network coordinates; yaw rad; speed m/s).
            length: [A] m, box length of each vehicle of `frame`.
            width: [A] m, box width.
            learned: [A] bool, the policy drives it at this step.
        """
        ids = frame.ids
        a = len(ids)
        xy = np.asarray(frame.xy, np.float64).reshape(-1, 2)  # [A, 2]
        yaw = np.asarray(frame.yaw, np.float64).reshape(-1)  # [A]
        speed = np.asarray(frame.speed, np.float64).reshape(-1)  # [A]
        size = np.stack([np.asarray(length, np.float64), np.asarray(width, np.float64)], -1).reshape(-1, 2)
        learned = np.asarray(learned, bool).reshape(-1)
        rows = self._rows(ids)  # [A]
        ever = self._ever
        ever["learned"][rows[learned]] = True
        all_c, lrn_c = self.counts["all"], self.counts["learned"]
        all_c.vehicle_steps += a
        lrn_c.vehicle_steps += int(learned.sum())
        all_c.vehicle_m += float(speed.sum()) * self.dt
        lrn_c.vehicle_m += float(speed[learned].sum()) * self.dt

        # collisions: onsets of overlapping pairs (by id, so they survive index changes)
        pairs = box_overlaps(xy, yaw, size) if a > 1 else np.zeros((0, 2), np.int64)  # [N, 2]
        now: set[tuple[str, str]] = set()
        for i, j in pairs.tolist():
            key = (ids[i], ids[j]) if ids[i] < ids[j] else (ids[j], ids[i])
            now.add(key)
            if key not in self._active:
                all_c.collisions += 1
                if learned[i] or learned[j]:
                    lrn_c.collisions += 1
        if len(pairs):
            ever["collided"][rows[pairs.ravel()]] = True
            lp = pairs[learned[pairs[:, 0]] | learned[pairs[:, 1]]]
            ever["coll_l"][rows[lp.ravel()]] = True
        self._active = now

        # red lights: the front bumper's step over a line red at both ends of the step
        front = xy + 0.5 * size[:, :1] * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # [A, 2]
        prev_idx = np.fromiter((self._prev_row.get(v, -1) for v in ids), np.int64, a)  # [A]
        line_red = self._line_red(frame.signal_state)
        red_both = line_red & self._prev_line_red
        has = prev_idx >= 0
        if red_both.any() and has.any():
            cur = np.flatnonzero(has)
            p = self._prev_front[prev_idx[cur]]
            q = front[cur]
            short = np.linalg.norm(q - p, axis=1) <= self.max_step_m
            cur, p, q = cur[short], p[short], q[short]
            if len(cur):
                state = np.where(red_both, RED, 0)
                hits = red_light_crossings(p, q, self.lines, self.line_dir, state)  # [N, 2]
                agents = cur[hits[:, 0]]
                all_c.red_light_violations += len(agents)
                lrn_c.red_light_violations += int(learned[agents].sum())
        self._prev_line_red = line_red

        # off-road and features on sampled steps
        if self.steps % self.every == 0:
            self._check(frame, ids, rows, xy, yaw, speed, size, learned, prev_idx)

        self._prev_row = {v: i for i, v in enumerate(ids)}
        self._prev_front = front
        self._prev_speed = speed
        self._prev_yaw = yaw
        self.steps += 1

    def _check(self, frame, ids, rows, xy, yaw, speed, size, learned, prev_idx) -> None:
        self.checked_steps += 1
        a = len(ids)
        if a == 0:
            return
        off = self.area.boxes_offroad(xy, yaw, size)  # [A] bool
        last = np.fromiter((self._last_off.get(v, False) for v in ids), bool, a)
        onset = off & ~last
        self._last_off = dict(zip(ids, off.tolist()))
        for g, m in (("all", np.ones(a, bool)), ("learned", learned)):
            c = self.counts[g]
            c.offroad_checked += int(m.sum())
            c.offroad_vehicle_steps += int((off & m).sum())
            c.offroad_events += int((onset & m).sum())
        self._ever["offroad"][rows[off]] = True
        self._ever["offroad_l"][rows[off & learned]] = True

        if self._n_samples + a > self.max_samples:
            if not self.truncated:
                log.warning(
                    "feature samples capped at %d rows; later steps are not sampled", self.max_samples
                )
            self.truncated = True
            return
        has = prev_idx >= 0
        pi = np.where(has, prev_idx, 0)
        acc = np.full(a, np.nan)
        yr = np.full(a, np.nan)
        if len(self._prev_speed):
            acc = np.where(has, (speed - self._prev_speed[pi]) / self.dt, np.nan)
            yr = np.where(has, _wrap(yaw - self._prev_yaw[pi]) / self.dt, np.nan)
        feats = {
            "linear_speed": speed,
            "linear_acceleration": acc,
            "angular_speed": yr,
            "distance_to_nearest_object": distance_to_nearest_object(
                xy, yaw, size, max_distance=40.0, max_neighbours=NEAREST_CANDIDATES
            ),
            "time_to_collision": time_to_collision(xy, yaw, speed, size),
            "distance_to_road_edge": distance_to_road_edge(self.area, xy, yaw, size, ROAD_EDGE_MAX_M),
        }
        s = self._samples
        for k, v in feats.items():
            s[k].append(np.asarray(v, np.float32))
        s["step"].append(np.full(a, self.steps, np.int32))
        s["time"].append(np.full(a, float(frame.time_s), np.float64))
        s["vehicle"].append(rows.astype(np.int32))
        s["learned"].append(learned.copy())
        self._n_samples += a

    # ---- results -------------------------------------------------------------------------------
    def features(self) -> dict[str, np.ndarray]:
        """The sampled features and per-vehicle flags as the arrays of `features.npz`."""
        n = len(self._ids)
        s = self._samples

        def cat(k: str, dtype) -> np.ndarray:
            return np.concatenate(s[k]).astype(dtype) if s[k] else np.zeros(0, dtype)

        out = {
            "vehicle_ids": np.asarray(self._ids, dtype=str) if n else np.zeros(0, "U1"),
            "vehicle_learned": self._ever["learned"][:n].copy(),
            "vehicle_collided": self._ever["collided"][:n].copy(),
            "vehicle_offroad": self._ever["offroad"][:n].copy(),
            "sample_step": cat("step", np.int32),
            "sample_time_s": cat("time", np.float64),
            "sample_vehicle": cat("vehicle", np.int32),
            "sample_learned": cat("learned", bool),
            "dt_s": np.float64(self.dt),
            "every": np.int64(self.every),
        }
        for k in FEATURES:
            out[k] = cat(k, np.float32)
        return out

    def result(self) -> dict:
        """JSON-ready counts and rates (keys in the module docstring)."""
        n = len(self._ids)
        ever = {k: v[:n] for k, v in self._ever.items()}
        out: dict = {
            "format": MONITOR_FORMAT,
            "steps": self.steps,
            "dt_s": self.dt,
            "every": self.every,
            "checked_steps": self.checked_steps,
        }
        for g in GROUPS:
            c = self.counts[g]
            vkm = c.vehicle_m / 1000.0
            frac_ok = c.offroad_checked > 0
            block = {
                "vehicles": int(n if g == "all" else ever["learned"].sum()),
                "vehicle_steps": c.vehicle_steps,
                "vehicle_km": round(vkm, 6),
                "collisions": c.collisions,
                "collision_vehicles": int((ever["collided"] if g == "all" else ever["coll_l"]).sum()),
                "offroad_events": c.offroad_events,
                "offroad_vehicle_steps": c.offroad_vehicle_steps,
                "offroad_checked_vehicle_steps": c.offroad_checked,
                "offroad_fraction": {
                    "value": round(c.offroad_vehicle_steps / c.offroad_checked, 9) if frac_ok else None,
                    "valid": frac_ok,
                },
                "offroad_vehicles": int((ever["offroad"] if g == "all" else ever["offroad_l"]).sum()),
                "red_light_violations": c.red_light_violations,
                "per_1000_vkm": {},
            }
            for name in ("collisions", "offroad_events", "red_light_violations"):
                r = rate_per_1000_vkm(getattr(c, name), vkm)
                block["per_1000_vkm"][name] = {
                    "value": round(r.value, 9) if r.valid else None,
                    "valid": r.valid,
                }
            out[g] = block
        out["features"] = {
            "file": "features.npz",
            "samples": self._n_samples,
            "vehicles": n,
            "truncated": self.truncated,
        }
        out["checks"] = {
            "collision": "model.metrics.box_overlaps (SAT), onsets per pair",
            "offroad": "model.metrics.DrivableArea.boxes_offroad (any corner)",
            "offroad_tolerance_m": self.tolerance,
            "red_light": "model.metrics.red_light_crossings, front bumper, line red at both ends of the step",
            "stop_lines": int(len(self.lines)),
        }
        return out

    def save(self, out_dir: str | Path) -> tuple[Path, Path]:
        """Write `monitor.json` and `features.npz` into `out_dir`, each atomically (temp + rename)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        js = out / "monitor.json"
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".monitor.json.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.result(), f, indent=2)
                f.write("\n")
            os.replace(tmp, js)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        npz = out / "features.npz"
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".features.", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **self.features())
            os.replace(tmp, npz)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return js, npz


def load_features(path: str | Path) -> dict[str, np.ndarray]:
    """Read a `features.npz` written by `ClosedLoopMonitor.save`."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def run_with_monitor(cfg) -> dict:
    """Run `Loop(cfg)` with the monitor on; `monitor.json` and `features.npz` land in `cfg.out`."""
    from bridge.loop import Loop

    return Loop(dataclasses.replace(cfg, monitor=True)).run()
