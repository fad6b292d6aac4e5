"""`tsdit-sumo record`: run scenarios with SUMO's own drivers and write training windows as shards.

Every scenario variant (scenario x seed x car-following model x demand scale) runs natively (no
control) at the model's 0.1 s step through libsumo, one after another in this process. Every
`every` steps a window is cut: all vehicles present at that step, their history (T_h steps
including now, from the Observer's ring buffer) and their future (the next T_f steps). The future
needs look-ahead, so the recorder keeps the last T_f + 1 frames of every vehicle and emits window
`t` once step `t + T_f` has been read.

A window's agents are every vehicle present at its step; `predicted` marks those with at least one
future step (everyone is context). Each vehicle's own stop line (`agent_signal`) and its route ahead
(`agent_route`, `bridge.route`) are read from SUMO at the window's step. Each variant's windows go to
shards of at most `windows_per_shard` windows (each shard carries the whole network's map, so memory
stays bounded on networks with thousands of vehicles), and one `manifest.json` describes the folder.
The same arguments give byte-identical shards.

`--closed-loop` records DAgger's data instead: the learned loop drives every vehicle, and at each
window step `ExpertTap` hands a seeded share of them to SUMO's driver for the window's future; the
window predicts only those (everyone else is context). The loop's own summary and events of each
variant go to `out/closed-loop/<variant tag>/`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import shlex
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from bridge.convert import to_scene
from bridge.errors import InputError
from bridge.network import load_map
from bridge.observe import Observer, read_own_signals
from bridge.policies import default_checkpoint
from bridge.route import RouteAhead, route_points
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession
from model.data.shards import read_manifest, write_manifest, write_shard
from model.scene import OWN_SIGNAL_UNKNOWN, STEP_S, T_FUTURE, T_HISTORY

log = logging.getLogger(__name__)

CAR_FOLLOWING = ("Krauss", "IDM", "EIDM", "KraussPS", "KraussOrig1", "SmartSK", "Wiedemann", "W99", "ACC",
                 "CACC", "Daniel1", "PWagner2009", "BKerner")  # fmt: skip
LICENCE = "generated with SUMO (EPL-2.0) from the project's own networks; EPL-2.0"
HOLD_MIN_S = 3.0  # the shortest hold of a `hold_share` recording (s): long enough to come to a halt
STANDING_MPS = 0.3  # a released vehicle slower than this stands: its window is labelled


@dataclasses.dataclass(frozen=True)
class RecordOptions:
    """What `record` runs and writes.

    Attributes:
        scenarios: the .sumocfg files.
        out: the shard folder (created; its manifest is rewritten).
        seeds: SUMO seeds; each also spreads the drivers' speed factor (`--default.speeddev`).
        car_following: SUMO car-following models (`--default.carfollowmodel`, applies to every vType
            that names none).
        demand_scale: demand factors (`--scale`).
        steps: steps (0.1 s) to run each variant from the scenario's begin; None: to the config's end.
        every: steps between windows (10 = 1 s).
        windows_per_shard: at most this many windows per shard file.
        speeddev: base speed deviation; seed s uses speeddev * (1 + 0.5 * (s % 3 - 1)).
        startup_delay: the drivers' start-up delay (s, SUMO's vType `startupDelay`: how long a driver
            who had to stop waits before moving off), set on every vType of the route files that sets
            none; 0 leaves them as they are. SUMO's default drivers move off at the first step a
            light turns green or a gap opens, so without it the data hold almost no vehicle standing
            free at a green light (measured on the held-out windows: 2 of 1,138 free-standing
            vehicles; 952 stood at red).
        closed_loop: record from the learned loop instead of a native run (DAgger's data): the
            checkpoint drives every vehicle (safety layer on) and at every window step a share of them
            is handed to SUMO's driver for the window's future, which labels only them (`ExpertTap`).
            A model trained on native runs only never sees the states it drives itself into (standing
            where SUMO's drivers would have moved off); these windows show it SUMO's answer there.
        hold_share: 0 records as usual; above 0, SUMO's drivers restarting after a stop they did not
            choose (the states the safety layer leaves a learned vehicle in): at every window step
            this share of the vehicles not held is brought to a halt (`setSpeed(0)`, within the
            vehicle's own braking) and held for a random 3 s to `hold_s`, then given back to its
            driver; a window is cut at each release and predicts only the vehicles released there
            standing (their history: the halt; their future: their own driver's restart, or not, at
            the light, leader or junction where they stand). No other window is cut.
        hold_s: the longest hold (s).
        checkpoint: the model of the closed loop (None: the bundled one).
        expert_share: share of the learned vehicles handed to SUMO's driver at each window step.
        replan_every: the closed loop's model call every K steps.
        threads: torch threads of the closed loop's model (None: torch's default).
        progress: show a progress bar (None: when stderr is a terminal).
        command: the command line, stored in the manifest.
    """

    scenarios: tuple[Path, ...]
    out: Path
    seeds: tuple[int, ...] = (0,)
    car_following: tuple[str, ...] = ("Krauss",)
    demand_scale: tuple[float, ...] = (1.0,)
    steps: int | None = None
    every: int = 10
    windows_per_shard: int = 100
    speeddev: float = 0.1
    startup_delay: float = 0.0
    closed_loop: bool = False
    hold_share: float = 0.0
    hold_s: float = 8.0
    checkpoint: str | None = None
    expert_share: float = 0.08
    replan_every: int = 1
    threads: int | None = None
    progress: bool | None = None
    command: str = ""


@dataclasses.dataclass(frozen=True)
class Variant:
    """One SUMO run of the recording."""

    scenario: Path
    seed: int
    car_following: str
    demand_scale: float

    @property
    def tag(self) -> str:
        return f"{self.scenario.stem}-s{self.seed}-{self.car_following}-x{self.demand_scale:g}"


@dataclasses.dataclass
class _Stats:
    """Running sums of the feature statistics (mutable: the recorder's one accumulator)."""

    n_speed: int = 0
    s_speed: float = 0.0
    ss_speed: float = 0.0
    n_disp: int = 0
    s_disp: float = 0.0
    ss_disp: float = 0.0

    def add(self, speed: np.ndarray, disp: np.ndarray) -> None:
        self.n_speed += speed.size
        self.s_speed += float(speed.sum())
        self.ss_speed += float(np.square(speed).sum())
        self.n_disp += disp.size
        self.s_disp += float(disp.sum())
        self.ss_disp += float(np.square(disp).sum())

    @staticmethod
    def _ms(n: int, s: float, ss: float) -> tuple[float, float]:
        if n == 0:
            return 0.0, 0.0
        mean = s / n
        return mean, math.sqrt(max(ss / n - mean * mean, 0.0))

    def summary(self) -> dict:
        ms, ss = self._ms(self.n_speed, self.s_speed, self.ss_speed)
        md, sd = self._ms(self.n_disp, self.s_disp, self.ss_disp)
        return {"speed_mps": {"mean": ms, "std": ss, "count": self.n_speed},
                "step_displacement_m": {"mean": md, "std": sd, "count": self.n_disp}}  # fmt: skip


@dataclasses.dataclass
class _Window:
    """A window waiting for its future: the history snapshot taken at its step."""

    step: int
    uid: np.ndarray  # [A] i64, recorder-wide vehicle ids (sorted)
    state: np.ndarray  # [A, T_h, 4] f32
    valid: np.ndarray  # [A, T_h] bool
    size: np.ndarray  # [A, 2] f32
    agent_type: np.ndarray  # [A] i64
    signal_state: np.ndarray  # [S, T_h] i64
    agent_signal: np.ndarray  # [A] i64, each vehicle's own stop line (`SceneTensors.agent_signal`)
    agent_route: np.ndarray  # [A, R, 2] f32, each vehicle's route ahead (`SceneTensors.agent_route`)
    agent_route_valid: np.ndarray  # [A, R] bool
    labelled: np.ndarray | None = None  # [A] bool, the vehicles it predicts (None: all with a future)


class _Frames:
    """The last `capacity` frames: per frame the sorted vehicle uids and their (x, y, yaw, speed)."""

    def __init__(self, capacity: int):
        self.buf: collections.deque = collections.deque(maxlen=capacity)

    def push(self, step: int, uid: np.ndarray, state: np.ndarray) -> None:
        order = np.argsort(uid, kind="stable")
        self.buf.append((step, uid[order], state[order]))

    def future(self, uid: np.ndarray, t_future: int) -> tuple[np.ndarray, np.ndarray]:
        """State [A, T_f, 4] and valid [A, T_f] of `uid` in the last `t_future` frames (oldest first)."""
        frames = list(self.buf)[-t_future:]
        a = len(uid)
        state = np.zeros((a, t_future, 4), np.float32)
        valid = np.zeros((a, t_future), bool)
        for j, (_step, f_uid, f_state) in enumerate(frames):
            if len(f_uid) == 0 or a == 0:
                continue
            pos = np.clip(np.searchsorted(f_uid, uid), 0, len(f_uid) - 1)  # [A]
            hit = f_uid[pos] == uid  # [A]
            state[hit, j] = f_state[pos[hit]]
            valid[hit, j] = True
        return state, valid


def _pad(arrays: list[np.ndarray], a_max: int, fill=0) -> np.ndarray:
    out = np.full((len(arrays), a_max, *arrays[0].shape[1:]), fill, dtype=arrays[0].dtype)
    for i, x in enumerate(arrays):
        out[i, : len(x)] = x
    return out


def with_startup_delay(route_files, delay_s: float, folder: Path) -> list[Path]:
    """Copies of the route files in `folder` where every vType without a `startupDelay` gets `delay_s`
    (SUMO reads the attribute only from the vType definition; TraCI cannot set it)."""
    out = []
    for i, path in enumerate(route_files):
        try:
            tree = ET.parse(path)
        except (OSError, ET.ParseError) as e:
            raise InputError(str(path), f"cannot read the route file ({e})") from None
        for vt in tree.getroot().iter("vType"):
            vt.attrib.setdefault("startupDelay", f"{delay_s:g}")
        dst = folder / f"{i:02d}-{Path(path).name}"
        tree.write(dst, encoding="utf-8", xml_declaration=True)
        out.append(dst)
    return out


class Recorder:
    """Records every variant of `opts` into `opts.out`; `run()` returns the manifest dict."""

    def __init__(self, opts: RecordOptions):
        self.opts = opts
        if not opts.scenarios:
            raise InputError("record", "no scenario given")
        if opts.every < 1:
            raise InputError("--every", f"{opts.every}: expected >= 1")
        if opts.steps is not None and opts.steps < 1:
            raise InputError("--steps", f"{opts.steps}: expected >= 1")
        if opts.windows_per_shard < 1:
            raise InputError("--windows-per-shard", f"{opts.windows_per_shard}: expected >= 1")
        known = {m.lower(): m for m in CAR_FOLLOWING}
        for cf in opts.car_following:
            if cf.lower() not in known:
                raise InputError(
                    "--car-following", f"unknown model '{cf}'; known: {', '.join(CAR_FOLLOWING)}"
                )
        if not (opts.startup_delay >= 0 and math.isfinite(opts.startup_delay)):
            raise InputError("--startup-delay", f"{opts.startup_delay}: expected a number >= 0")
        if not 0 < opts.expert_share <= 1:
            raise InputError("--expert-share", f"{opts.expert_share}: expected a share in (0, 1]")
        if opts.replan_every < 1:
            raise InputError("--replan-every", f"{opts.replan_every}: expected >= 1")
        if not 0 <= opts.hold_share <= 1:
            raise InputError("--hold-share", f"{opts.hold_share}: expected a share in [0, 1]")
        if opts.hold_share > 0 and opts.closed_loop:
            raise InputError("--hold-share", "holds are for native recordings, not --closed-loop")
        if not (opts.hold_s >= HOLD_MIN_S and math.isfinite(opts.hold_s)):
            raise InputError("--hold-s", f"{opts.hold_s}: expected a number of seconds >= {HOLD_MIN_S:g}")
        for s in opts.demand_scale:
            if not (s > 0 and math.isfinite(s)):
                raise InputError("--demand-scale", f"{s}: expected a positive number")
        self.cf = tuple(known[c.lower()] for c in opts.car_following)
        self.scenarios = [load_scenario(p) for p in opts.scenarios]
        self.variants = [Variant(sc.config, seed, cf, scale) for sc in self.scenarios for seed in opts.seeds
                         for cf in self.cf for scale in opts.demand_scale]  # fmt: skip
        tags = [v.tag for v in self.variants]
        if len(set(tags)) != len(tags):
            raise InputError("record", "two scenarios share a file name; their shards would collide")

    def _steps(self, sc) -> int:
        if self.opts.steps is not None:
            return self.opts.steps
        if sc.end_s is None:
            raise InputError(str(sc.config), "sets no end time; pass --steps")
        return max(0, int(round((sc.end_s - sc.begin_s) / STEP_S)))

    def run(self) -> dict:
        from tqdm import tqdm

        opts = self.opts
        out = Path(opts.out)
        out.mkdir(parents=True, exist_ok=True)
        total = (
            sum(self._steps(sc) for sc in self.scenarios)
            * len(opts.seeds)
            * len(self.cf)
            * len(opts.demand_scale)
        )
        show = sys.stderr.isatty() if opts.progress is None else opts.progress
        stats = _Stats()
        entries: list[dict] = []
        counts = {"windows": 0, "agent_windows": 0, "predicted": 0, "vehicle_steps": 0, "variants": 0}
        t0 = time.perf_counter()
        by_config = {sc.config: sc for sc in self.scenarios}
        with tqdm(total=total, disable=not show, unit="step", desc="record") as bar:
            for v in self.variants:
                entries += self._record(v, by_config[v.scenario], out, stats, counts, bar)
                counts["variants"] += 1
        wall = time.perf_counter() - t0
        manifest = {
            "source": [str(sc.config) for sc in self.scenarios],
            "licence": LICENCE,
            "seeds": list(opts.seeds),
            "car_following": list(self.cf),
            "demand_scale": list(opts.demand_scale),
            "steps": opts.steps,
            "every": opts.every,
            "dt": STEP_S,
            "t_history": T_HISTORY,
            "t_future": T_FUTURE,
            "speeddev": opts.speeddev,
            "startup_delay": opts.startup_delay,
            "holds": None if not opts.hold_share else {"share": opts.hold_share, "min_s": HOLD_MIN_S,
                                                        "max_s": opts.hold_s},
            "closed_loop": None if not opts.closed_loop else {
                "checkpoint": str(Path(opts.checkpoint).resolve() if opts.checkpoint else default_checkpoint()),
                "expert_share": opts.expert_share, "replan_every": opts.replan_every,
            },  # fmt: skip
            "shards": entries,
            "counts": counts,
            "stats": stats.summary(),
            "command": opts.command,
        }
        write_manifest(out, manifest)
        log.info("recorded %d windows (%d agent-windows, %d predicted) from %d variants into %d shards in "
                 "%.1f s (%.1f windows/s) -> %s", counts["windows"], counts["agent_windows"], counts["predicted"],
                 counts["variants"], len(entries), wall, counts["windows"] / max(wall, 1e-9), out)  # fmt: skip
        return read_manifest(out)

    def _record(self, v: Variant, sc, out: Path, stats: _Stats, counts: dict, bar) -> list[dict]:
        opts = self.opts
        map_ = load_map(sc.net_file)
        n_steps = self._steps(sc)
        dev = opts.speeddev * (1.0 + 0.5 * (v.seed % 3 - 1))
        extra = ("--default.carfollowmodel", v.car_following, "--scale", f"{v.demand_scale:g}",
                 "--default.speeddev", f"{dev:g}", "--no-warnings", "true")  # fmt: skip
        tmp = None
        if opts.startup_delay > 0 and sc.route_files:
            tmp = tempfile.TemporaryDirectory(prefix="tsdit-record-")
            routes = with_startup_delay(sc.route_files, opts.startup_delay, Path(tmp.name))
            extra += ("--route-files", ",".join(str(r) for r in routes))
        try:
            return self._record_run(v, sc, out, stats, counts, bar, map_, n_steps, extra)
        finally:
            if tmp is not None:
                tmp.cleanup()

    def _record_run(self, v: Variant, sc, out: Path, stats: _Stats, counts: dict, bar, map_, n_steps: int,
                    extra: tuple[str, ...]) -> list[dict]:  # fmt: skip
        opts = self.opts
        cut = _Cutter(v, sc, out, map_, stats, counts, opts.windows_per_shard)
        if opts.closed_loop:
            return self._record_closed_loop(v, sc, out, cut, bar, n_steps, extra)
        sopts = SessionOptions(config=sc.config, step_length_s=STEP_S, seed=v.seed,
                               end_s=sc.begin_s + (n_steps + 1) * STEP_S, out_dir=None, fcd=False,
                               extra_args=extra)  # fmt: skip
        holds = _Holds(opts.hold_share, opts.hold_s, opts.every, v.seed) if opts.hold_share > 0 else None
        with SumoSession(sopts) as sim:
            obs = Observer(sim.api, map_, T_HISTORY, STEP_S)
            for k in range(n_steps):
                frame = obs.read()
                uid = cut.read(k, obs, frame)
                if k % opts.every == 0 and frame.num_vehicles:
                    if holds is None:
                        cut.open(k, obs, frame, uid)
                    else:
                        released = holds.step(k, sim.api, frame)  # [A] bool
                        if released.any():
                            cut.open(k, obs, frame, uid, labelled=released)
                cut.close_ready(k)
                sim.step()
                bar.update(1)
        cut.flush()
        log.debug("%s: %d shards", v.tag, len(cut.entries))
        return cut.entries

    def _record_closed_loop(self, v: Variant, sc, out: Path, cut: _Cutter, bar, n_steps: int,
                            extra: tuple[str, ...]) -> list[dict]:  # fmt: skip
        """Run the learned loop (`--learned all`, safety on) and record SUMO's driver from the states it
        makes: see `ExpertTap`. The loop's own summary and events go to `out/closed-loop/<tag>/`."""
        from bridge.config import RunConfig
        from bridge.loop import Loop

        opts = self.opts
        cfg = RunConfig(scenario=str(sc.config), policy="tsdit", checkpoint=opts.checkpoint, learned="all",
                        steps=n_steps, seed=v.seed, replan_every=opts.replan_every,
                        out=str(out / "closed-loop" / v.tag), fcd=False, threads=opts.threads, progress=False,
                        monitor=False).validate("record")  # fmt: skip
        tap = ExpertTap(cut, opts.every, opts.expert_share, v.seed)
        Loop(cfg, on_step=lambda k, st: bar.update(1), tap=tap, sumo_args=extra).run()
        cut.flush()
        log.debug("%s: %d shards, %d vehicles handed to SUMO's driver", v.tag, len(cut.entries), tap.handed)
        return cut.entries


class _Cutter:
    """Cuts the windows of one run step by step and writes them to shards.

    `read()` every step (keeps the last T_f frames), `open()` at a window's step (snapshots the
    history), `close_ready()` every step (a window is complete once its T_f future steps are read),
    `flush()` at the end. Shard files are named `<variant tag>-<part>.npz`.
    """

    def __init__(self, v: Variant, sc, out: Path, map_, stats: _Stats, counts: dict, windows_per_shard: int):
        self.v, self.sc, self.out, self.map = v, sc, out, map_
        self.stats, self.counts, self.windows_per_shard = stats, counts, windows_per_shard
        self.frames = _Frames(T_FUTURE)
        self.pending: collections.deque[_Window] = collections.deque()
        self.done: list[dict] = []
        self.entries: list[dict] = []
        self.uid_of: dict[str, int] = {}
        self.part = 0
        self.signal_xy: np.ndarray | None = None  # [S, 2] f32, scene frame, once SUMO runs
        self.routes: RouteAhead | None = None  # once SUMO runs

    def read(self, k: int, obs: Observer, frame) -> np.ndarray:
        """Keep step `k`'s frame; returns the recorder-wide uid [A] i64 of each vehicle of `frame`."""
        if self.signal_xy is None:
            self.signal_xy = to_scene(obs.signals.stop_xy, self.map.origin).astype(np.float32).reshape(-1, 2)
        for vid in frame.ids:
            if vid not in self.uid_of:
                self.uid_of[vid] = len(self.uid_of)
        uid = np.fromiter((self.uid_of[i] for i in frame.ids), np.int64, count=frame.num_vehicles)  # [A]
        head = obs.table.head
        state_now = obs.table.hist[frame.slot, head]  # [A, 4] scene frame
        self.frames.push(k, uid, state_now.copy())
        # statistics: speed of every vehicle-step, displacement where the previous step exists
        prev_valid = obs.table.hist_valid[frame.slot, (head - 1) % T_HISTORY]  # [A]
        prev_xy = obs.table.hist[frame.slot, (head - 1) % T_HISTORY, :2]  # [A, 2]
        disp = np.linalg.norm(state_now[:, :2] - prev_xy, axis=-1)[prev_valid]
        self.stats.add(frame.speed, disp)
        self.counts["vehicle_steps"] += frame.num_vehicles
        return uid

    def open(self, k: int, obs: Observer, frame, uid: np.ndarray, labelled: np.ndarray | None = None) -> None:
        """A window at step `k` of every vehicle of `frame`; `labelled` [A] bool: the vehicles whose future
        it predicts (None: every vehicle with a future)."""
        hist, hval = obs.table.history(frame.slot)  # [A, T_h, 4], [A, T_h]
        t = obs.table
        order = np.argsort(uid, kind="stable")
        s = frame.slot[order]
        ids = [frame.ids[i] for i in order.tolist()]
        if self.routes is None:
            self.routes = RouteAhead(obs.api, self.map.origin)
        route, route_valid = route_points(self.routes, ids)
        self.pending.append(_Window(
            step=k, uid=uid[order], state=hist[order], valid=hval[order],
            size=np.stack([t.length[s], t.width[s]], -1).astype(np.float32),
            agent_type=t.agent_type[s].copy(), signal_state=obs.signal_history(),
            agent_signal=read_own_signals(obs.api, obs.signals, ids), agent_route=route, agent_route_valid=route_valid,
            labelled=None if labelled is None else labelled[order],
        ))  # fmt: skip

    def close_ready(self, k: int) -> None:
        """Complete every window whose future is read by step `k`."""
        while self.pending and k - self.pending[0].step >= T_FUTURE:
            w = self.pending.popleft()
            fut, fval = self.frames.future(w.uid, T_FUTURE)
            pred = fval.any(-1) & w.valid[:, -1]
            if w.labelled is not None:
                pred &= w.labelled
            if not pred.any():
                continue
            self.done.append({"step": w.step, "uid": w.uid, "agent_state": w.state, "agent_valid": w.valid,
                              "agent_size": w.size, "agent_type": w.agent_type, "predicted": pred,
                              "future_state": fut, "future_valid": fval, "signal_state": w.signal_state,
                              "agent_signal": w.agent_signal, "agent_route": w.agent_route,
                              "agent_route_valid": w.agent_route_valid})  # fmt: skip
            self.counts["windows"] += 1
            self.counts["agent_windows"] += len(w.uid)
            self.counts["predicted"] += int(pred.sum())
            if len(self.done) >= self.windows_per_shard:
                self.flush()

    def flush(self) -> None:
        """Write the completed windows to the next shard."""
        done, map_, v, sc = self.done, self.map, self.v, self.sc
        if not done:
            return
        a_max = max(1, max(len(w["uid"]) for w in done))
        arrays = {
            "origin": map_.origin.astype(np.float64), "lane_xy": map_.lane_xy, "lane_valid": map_.lane_valid,
            "lane_attr": map_.lane_attr, "signal_xy": self.signal_xy,
            "signal_valid": np.ones(len(self.signal_xy), bool),
            "num_agents": np.array([len(w["uid"]) for w in done], np.int64),
        }  # fmt: skip
        for key in ("agent_state", "agent_valid", "agent_size", "agent_type", "predicted", "future_state",
                    "future_valid", "agent_route", "agent_route_valid"):  # fmt: skip
            arrays[key] = _pad([w[key] for w in done], a_max)
        arrays["agent_signal"] = _pad([w["agent_signal"] for w in done], a_max, OWN_SIGNAL_UNKNOWN)
        arrays["signal_state"] = np.stack([w["signal_state"] for w in done])
        path = self.out / f"{v.tag}-{self.part:03d}.npz"
        entry = write_shard(path, STEP_S, **arrays)
        entry.update({"scenario": str(sc.config), "seed": v.seed, "car_following": v.car_following,
                      "demand_scale": v.demand_scale, "network": sc.net_file.name,
                      "steps": [done[0]["step"], done[-1]["step"]]})  # fmt: skip
        self.entries.append(entry)
        self.part += 1
        self.done = []


class _Holds:
    """The holds of a recording with `hold_share` (see RecordOptions): which vehicles stand held, and
    until which step. Seeded, so a recording is reproducible."""

    def __init__(self, share: float, hold_s: float, every: int, seed: int):
        self.share, self.every = share, every
        # a hold lasts a whole number of window periods, from HOLD_MIN_S to hold_s
        period_s = every * STEP_S
        self.periods = (math.ceil(HOLD_MIN_S / period_s - 1e-9), max(1, math.floor(hold_s / period_s + 1e-9)))
        self.rng = np.random.default_rng([seed, 0x401D])
        self.until: dict[str, int] = {}  # vehicle id -> step of its release

    def step(self, k: int, api, frame) -> np.ndarray:
        """At a window step: give back the holds due, start new ones; returns [A] bool, the vehicles
        released now that stand (the window's labels)."""
        ids, v = frame.ids, api.vehicle
        self.until = {vid: end for vid, end in self.until.items() if vid in frame.id_set}  # arrived: gone
        due = np.fromiter((self.until.get(vid, -1) == k for vid in ids), bool, count=len(ids))  # [A]
        for j in np.flatnonzero(due).tolist():
            v.setSpeed(ids[j], -1.0)  # its own driver again from the next step
            del self.until[ids[j]]
        free = np.fromiter((vid not in self.until for vid in ids), bool, count=len(ids)) & ~due  # [A]
        cand = np.flatnonzero(free)
        for j in cand[self.rng.random(len(cand)) < self.share].tolist():
            v.setSpeed(ids[j], 0.0)
            self.until[ids[j]] = k + self.every * int(self.rng.integers(self.periods[0], self.periods[1] + 1))
        return due & (frame.speed < STANDING_MPS)


class ExpertTap:
    """The learned loop's hook for a closed-loop recording (DAgger's data: SUMO labels the states the
    model drives itself into).

    Called at every step with the vehicles the loop would drive; returns those SUMO's driver drives
    instead. Every `every` steps a random `share` of the learned vehicles is handed to SUMO's driver
    for the T_f steps of a window's future, and that window predicts only them: its history is the
    loop's (what the model and the safety layer did), its future SUMO's answer. Every other vehicle is
    context. The choice is seeded, so a recording is reproducible.
    """

    def __init__(self, cut: _Cutter, every: int, share: float, seed: int):
        self.cut, self.every, self.share = cut, every, share
        self.rng = np.random.default_rng([seed, 0x7A9])
        self.until: dict[str, int] = {}  # vehicle id -> step until which SUMO's driver has it
        self.handed = 0

    def __call__(self, k: int, obs: Observer, frame, learned: np.ndarray) -> np.ndarray:
        """`learned` [A] bool: the vehicles the loop would drive at step `k`; returns [A] bool, SUMO's."""
        uid = self.cut.read(k, obs, frame)
        self.until = {vid: end for vid, end in self.until.items() if end > k}
        expert = np.fromiter((vid in self.until for vid in frame.ids), bool, count=frame.num_vehicles)  # [A]
        if k % self.every == 0 and frame.num_vehicles:
            cand = np.flatnonzero(learned & ~expert)
            new = np.zeros(frame.num_vehicles, bool)
            new[cand[self.rng.random(len(cand)) < self.share]] = True
            for j in np.flatnonzero(new).tolist():
                self.until[frame.ids[j]] = k + T_FUTURE
            self.handed += int(new.sum())
            self.cut.open(k, obs, frame, uid, labelled=new)
            expert |= new
        self.cut.close_ready(k)
        return expert


def record(opts: RecordOptions) -> dict:
    """Record every variant of `opts`; returns the manifest."""
    return Recorder(opts).run()


# ---- command line ------------------------------------------------------------------------------
def register(subparsers) -> None:
    """Add the `record` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser("record", help="record training windows from SUMO's own drivers")
    p.add_argument("scenarios", nargs="+", help="the .sumocfg files to record")
    p.add_argument("--out", required=True, help="shard folder to write")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="SUMO seeds (default 0)")
    p.add_argument("--car-following", nargs="+", default=["Krauss"], dest="car_following",
                   help="car-following models, e.g. Krauss IDM EIDM (default Krauss)")  # fmt: skip
    p.add_argument("--demand-scale", type=float, nargs="+", default=[1.0], dest="demand_scale",
                   help="demand factors for SUMO's --scale (default 1.0)")  # fmt: skip
    p.add_argument("--steps", type=int, help="steps (0.1 s) per variant (default: to the config's end)")
    p.add_argument("--every", type=int, default=10, help="steps between windows (default 10 = 1 s)")
    p.add_argument("--windows-per-shard", type=int, default=100, dest="windows_per_shard",
                   help="at most this many windows per shard file (default 100)")  # fmt: skip
    p.add_argument(
        "--speeddev", type=float, default=0.1, help="base speed deviation of the drivers (default 0.1)"
    )
    p.add_argument("--startup-delay", type=float, default=0.0, dest="startup_delay",
                   help="drivers' start-up delay after a stop (s, SUMO vType startupDelay; default 0: as the routes say)")  # fmt: skip
    p.add_argument("--closed-loop", action="store_true", dest="closed_loop",
                   help="record from the learned loop: SUMO's driver takes a share of the learned vehicles "
                        "at each window step and labels their future (DAgger data)")  # fmt: skip
    p.add_argument("--hold-share", type=float, default=0.0, dest="hold_share",
                   help="record restarts after forced stops: share of the vehicles held standing at each "
                        "window step; windows only at releases (default 0: off)")  # fmt: skip
    p.add_argument("--hold-s", type=float, default=8.0, dest="hold_s",
                   help=f"the longest hold (s; the shortest is {HOLD_MIN_S:g} s; default 8)")
    p.add_argument("--checkpoint", help="the closed loop's model (default: the bundled checkpoint)")
    p.add_argument("--expert-share", type=float, default=0.08, dest="expert_share",
                   help="share of the learned vehicles SUMO's driver takes at each window step (default 0.08)")  # fmt: skip
    p.add_argument("--replan-every", type=int, default=1, dest="replan_every",
                   help="the closed loop's model call every K steps (default 1)")  # fmt: skip
    p.add_argument("--threads", type=int, help="torch threads of the closed loop's model")
    p.add_argument(
        "--no-progress", dest="progress", action="store_false", default=None, help="no progress bar"
    )
    p.set_defaults(func=_cmd_record)


def _cmd_record(args) -> int:
    opts = RecordOptions(
        scenarios=tuple(Path(s) for s in args.scenarios), out=Path(args.out), seeds=tuple(args.seeds),
        car_following=tuple(args.car_following), demand_scale=tuple(args.demand_scale), steps=args.steps,
        every=args.every, windows_per_shard=args.windows_per_shard, speeddev=args.speeddev,
        startup_delay=args.startup_delay, closed_loop=args.closed_loop, hold_share=args.hold_share,
        hold_s=args.hold_s, checkpoint=args.checkpoint,
        expert_share=args.expert_share, replan_every=args.replan_every, threads=args.threads, progress=args.progress, command=shlex.join(["tsdit-sumo", *sys.argv[1:]]),
    )  # fmt: skip
    record(opts)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m bridge.record SCENARIO... --out DIR ...` (the same as `tsdit-sumo record`)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bridge.record")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["record", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")  # fmt: skip
    try:
        return args.func(args)
    except InputError as e:
        log.error("%s", e)
        return 2


if __name__ == "__main__":
    sys.exit(main())
