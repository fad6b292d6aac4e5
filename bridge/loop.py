"""The co-simulation loop: observe -> plan -> write back -> step, and the run's summary.

One step of `run`:
  read     every vehicle's pose and speed, the signal states            (bridge/observe.py)
  plan     every `replan_every` steps: SceneTensors -> policy.plan()     (bridge/policies.py)
  write    the next pose of each learned vehicle from its plan          (bridge/actuate.py)
           (along its heading, the plan's mean acceleration over `track_s`: `tracked_speed`)
  sumo     simulationStep(); collisions, teleports, arrivals are collected
Every moment of a step is timed into one phase (`summary.json`'s `timing_ms_per_step`, the bench's
phases): `read` (with the loop's bookkeeping, the safety layer's survey and the events read after
the step), `tensorize` (the SceneTensors), `infer` (the policy), `write` (from the plan's rows to the
last move command) and `sumo` (simulationStep alone); an optional monitor is timed on its own.
Every vehicle the policy cannot serve at a step is handed back to SUMO for that step, and each
hand-back is counted by cause in `summary.json`.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import gc
import json
import logging
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from bridge import crossing, safety
from bridge.actuate import AHEAD_S, Actuator, LinkTable, Located, along_own_lane, table_get
from bridge.config import RunConfig
from bridge.convert import centre_to_front, to_net
from bridge.crossing import Crossings, LaneEnds
from bridge.errors import InputError, SimulationError
from bridge.events import EventLog
from bridge.monitor import ClosedLoopMonitor
from bridge.network import load_map
from bridge.observe import Observer, VehicleTable
from bridge.policies import Plan, Policy, Samples, make_policy
from bridge.route import RouteAhead
from bridge.safety import every_row, pick
from bridge.scenario import load_scenario
from bridge.select import LearnedSelector
from bridge.session import SessionOptions, SumoSession
from model.scene import NUM_ROUTE_POINTS, OWN_SIGNAL_UNKNOWN, STEP_S, T_HISTORY

log = logging.getLogger(__name__)

PHASES = ("read", "tensorize", "infer", "write", "sumo")
RING_STEPS = 4096
LOOKAHEAD_STEPS = round(AHEAD_S / STEP_S)  # plan steps ahead that show a lane change in progress
MERGE_S = 3.0  # a learned car whose route needs a lane change that SUMO's gap check refuses is SUMO's this long
HELD_S = 1.0  # a learned vehicle the box check holds this long with its back on a junction is SUMO's for MERGE_S


def _grown(a: np.ndarray, n: int) -> np.ndarray:
    """`a` [k] extended with zeros to [n]."""
    return np.concatenate([a, np.zeros(n - len(a), dtype=a.dtype)])


def _where(ids: list[str], mask: np.ndarray) -> list[str]:
    """The ids [n] where `mask` [n] is set."""
    return pick(ids, np.flatnonzero(mask)) if mask.any() else []


def tracked_speed(speed_now: np.ndarray, ahead_m: np.ndarray, horizon_s: float, dt: float) -> np.ndarray:
    """The speed [n] m/s after one step of the constant acceleration that covers `ahead_m` [n] (the plan's
    point `horizon_s` ahead, along the current heading) in `horizon_s` from `speed_now` [n]; not below 0.

    Why not the plan's next step: the model hedges the moment a standing car moves off (the plan starts
    a little later than the data do, and the next replan starts later again), so a car that follows only
    the first 0.1 s of each new plan never starts. Following the plan's mean acceleration over its first
    second pulls a start it plans into the present, and brakes earlier for a stop it plans. Measured with
    the bundled checkpoint, 3,000 steps with every vehicle learned (README, "Following the plan"): mean
    speed 45 / 27 / 83 / 21 % higher on the grid / arterial / highway / roundabout at 1 s than at the next
    step; the safety layer's corrections fell on three networks and rose on the highway (1.06 -> 1.89 %)."""
    acc = 2.0 * (ahead_m - speed_now * horizon_s) / horizon_s**2  # [n] m/s^2
    return np.maximum(speed_now + acc * dt, 0.0)


def _plan_rows(table: VehicleTable, frame_slot: np.ndarray, slots: np.ndarray,
               admitted: np.ndarray) -> np.ndarray:  # fmt: skip
    """Each vehicle's row in the plan [A] (-1: none) for the frame's vehicles in rows `frame_slot` [A] of the
    vehicle table, of a plan made for the vehicles then in rows `slots` [P] with admission numbers `admitted`
    [P] (`VehicleTable.rows_now`: no id lookup)."""
    now = table.rows_now(frame_slot, slots, admitted)  # [P] each plan row's frame row (-1: gone)
    out = np.full(len(frame_slot), -1, dtype=np.int64)
    here = now >= 0
    out[now[here]] = np.flatnonzero(here)
    return out


_STATE_NEVER, _STATE_ALWAYS = -2, -1  # `_link_states` codes of a link whose state is never / always one asked for


def _state_table(states: frozenset[str]) -> np.ndarray:
    """[256] bool: which (ASCII) signal state characters are among `states` (`_link_states`' table)."""
    table = np.zeros(256, dtype=bool)
    table[[ord(c) for c in states]] = True
    table.flags.writeable = False
    return table


_GIVES_WAY, _HAS_WAY = _state_table(crossing.MINOR), _state_table(crossing.MAJOR)


def _link_states(code: np.ndarray, chars: str, table: np.ndarray) -> np.ndarray:
    """[n] bool: whether each link's state is one of those of `table` (`_state_table`), from its code [n]:
    _STATE_NEVER, _STATE_ALWAYS (a link without a signal, whose state stays), or the index of its signal's
    character in `chars` (the frame's signal states)."""
    out = code == _STATE_ALWAYS
    lit = np.flatnonzero(code >= 0)
    if len(lit):
        out[lit] = table[np.frombuffer(chars.encode("ascii"), np.uint8)[code[lit]]]
    return out


_SIGNAL_NONE, _SIGNAL_FAR = -1, -2  # `_signal_codes`: no signal known at the lane's end; none close enough to slow


@numba.njit(cache=True, error_model="numpy")
def _signal_codes(lane, nxt, signalled, keys, values, to_end, edge_length, within) -> np.ndarray:
    """`Loop._signals_at_end`' loop over the vehicles on lane rows `lane` [k] going on to edge ids `nxt` [k]: the
    index of the state character of the signal link at each lane's end towards that edge (`signalled` [rows]
    bool, the lane rows with one; the link table's sorted `keys` and `values`), _SIGNAL_FAR where the lane has
    none and its rest `to_end` [k] m plus the next edge's length (`edge_length` [E] m, by edge id) is beyond
    `within` [k] m, else _SIGNAL_NONE (off lane, on a junction, the route's end, no link towards that edge)."""
    out = np.full(len(lane), _SIGNAL_NONE, np.int64)
    for i in range(len(lane)):
        if lane[i] <= 0 or nxt[i] <= 0:
            continue
        if signalled[lane[i]]:  # (a junction's internal lane never is)
            out[i] = table_get(keys, values, lane[i], nxt[i], _SIGNAL_NONE)
        elif to_end[i] + edge_length[nxt[i]] > within[i]:
            out[i] = _SIGNAL_FAR
    return out


@dataclasses.dataclass(frozen=True)
class _Survey:
    """What the write needs of SUMO for the vehicles it may move this step, read before the model
    runs: its forward pass evicts SUMO's data from the caches, and none of this depends on the plan
    (measured at 500 vehicles: the first SUMO calls after a forward pass took 1.7x as long).

    Attributes:
        vids: [m] ids of the vehicles surveyed (taken by the bridge).
        pos_of: [A] i64, each frame row's position among them (-1: not surveyed).
        loc: where they are (`Located` [m]).
        env: what lies ahead of them (`Surroundings` [m]; `nothing` where gone or off lane); None
            without the safety layer.
        longest: m, the longest vehicle in the frame (the whole simulation's).
    """

    vids: list[str]
    pos_of: np.ndarray
    loc: Located
    env: safety.Surroundings | None
    longest: float

    def present(self) -> tuple[np.ndarray, list[str], np.ndarray]:
        """The surveyed vehicles still present: their positions in the survey [m'], their ids and their
        frame rows [m']."""
        here = np.flatnonzero(self.loc.present)
        return here, pick(self.vids, here), np.flatnonzero(self.pos_of >= 0)[here]


@contextlib.contextmanager
def _frozen_heap():
    """Keep what exists before the run (the model, the map, the scenario) out of the garbage
    collector's view while it runs: its full collections then scan only what the run allocates
    (measured over 600 steps of 500 vehicles on a slowed host: one full collection of 220 ms
    without, none with; the young generations' collections are unchanged)."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON to a temporary file in the same folder, then rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror, str(path)) from None  # name the file the user asked for
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclasses.dataclass
class RunStats:
    """Counters gathered over a run (mutable on purpose: the loop's one accumulator)."""

    steps: int = 0
    seen: set = dataclasses.field(default_factory=set)
    learned: set = dataclasses.field(default_factory=set)
    arrived: int = 0
    released_at_route_end: int = 0
    learned_vehicle_steps: int = 0
    collisions: int = 0
    teleports: int = 0
    emergency_brakes: int = 0
    handbacks: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    interventions: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    moves: collections.Counter = dataclasses.field(default_factory=collections.Counter)  # "along" / "xy" writes
    speed_sum: float = 0.0
    vehicle_steps: int = 0
    vehicle_m: float = 0.0
    depart: dict = dataclasses.field(default_factory=dict)
    travel_times: list = dataclasses.field(default_factory=list)
    phase_s: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    # the last RING_STEPS steps' phase times (s), columns PHASES + total: bounded memory for any run length
    ring: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((RING_STEPS, len(PHASES) + 1)))
    replans: int = 0
    monitor_s: float = 0.0


class _Laps:
    """The loop's stopwatch: each `lap(phase)` adds the time since the last lap to that phase, so every
    moment of a step between `restart()` and its last lap lands in exactly one phase."""

    def __init__(self, phase_s: dict[str, float]):
        self.phase_s = phase_s
        self.mark = time.perf_counter()

    def restart(self) -> None:
        self.mark = time.perf_counter()

    def lap(self, phase: str | None) -> float:
        """Add the seconds since the last lap to `phase` (None: to no phase) and return them."""
        now = time.perf_counter()
        elapsed, self.mark = now - self.mark, now
        if phase is not None:
            self.phase_s[phase] += elapsed
        return elapsed


class _Stop:
    """Set by SIGTERM or SIGINT (Ctrl-C): the loop finishes the step, writes everything and exits 143 or 130. A
    KeyboardInterrupt raised where the signal arrives could land inside a compiled loop (numba), whose
    dispatcher then fails with a SystemError instead (measured: 1 of 16 runs of the grid interrupted at random
    exited 1 with that traceback)."""

    def __init__(self):
        self.signum: int | None = None

    def __call__(self, signum, _frame):
        self.signum = signum


def _step_count(cfg: RunConfig, begin: float, end_cfg: float | None, dt: float) -> int | None:
    if cfg.steps is not None:
        return cfg.steps
    end = cfg.end if cfg.end is not None else end_cfg
    return None if end is None else max(0, int(round((end - begin) / dt)))


class Loop:
    """One run of one scenario with one policy. `run()` returns the summary dict."""

    def __init__(self, cfg: RunConfig, policy: Policy | None = None, on_step=None, tap=None,
                 sumo_args: tuple[str, ...] = ()):  # fmt: skip
        """`on_step(k, stats)`, when given, is called after every step (tools/soak.py samples memory).
        `tap(k, observer, frame, learned) -> mask`, when given, sees every step's frame and the vehicles
        the policy would drive ([A] bool), and returns those SUMO's driver drives at this step instead
        (`bridge.record.ExpertTap` records them). `sumo_args`: further SUMO options."""
        self.cfg = cfg
        self.on_step = on_step
        self.tap = tap
        self.sumo_args = tuple(sumo_args)
        self.scenario = load_scenario(cfg.scenario)
        self.policy = policy or make_policy(cfg.policy, cfg.checkpoint, cfg.device, cfg.threads, cfg.sampling_steps,
                                            cfg.noise_scale)  # fmt: skip
        self.selector = LearnedSelector.parse(cfg.learned if self.policy.drives else "none", cfg.seed)
        self.dt = float(getattr(self.policy, "step_s", STEP_S))
        if abs(self.dt - STEP_S) > 1e-9:
            raise InputError(
                str(self.policy.checkpoint), f"model step {self.dt:g} s is not the bridge's {STEP_S:g} s"
            )
        if abs(self.scenario.step_length_s - self.dt) > 1e-9:
            log.warning(
                "%s steps at %g s; running it (and any native baseline) at the model's %g s step",
                self.scenario.config.name, self.scenario.step_length_s, self.dt,
            )  # fmt: skip
        # samples drawn for each learned vehicle at a replan: more than one only where they differ and the
        # safety layer can judge them (`_choose`)
        self.candidates = cfg.candidates if self.policy.stochastic and cfg.safety else 1
        self.map = load_map(self.scenario.net_file)
        self.out = Path(cfg.out)
        self.stats = RunStats()
        self.events: EventLog | None = None
        self.signals = None  # the SignalLayout, once SUMO runs
        self._minor_links: dict[tuple[str, str], bool] = {}  # (lane, next edge) -> minor link, unsignalised lanes
        # what the survey looks up per lane row of the actuator's lane columns (`_lane_facts`): the signal links at
        # lane ends (SignalLayout.link_char by lane row and edge id), whether each lane has one, and whether each
        # ends at an inner waiting point of its junction
        self._links_by_lane: dict[str, list[tuple[int, int]]] | None = None
        self._signal_link_table = LinkTable()
        self._signalled_row = np.zeros(0, dtype=bool)  # [rows]
        self._waits_row = np.zeros(0, dtype=bool)  # [rows]
        self._crossings: Crossings | None = None  # the junction topology of the crossing rule (`_drive`)
        self._lane_ends: LaneEnds | None = None  # what lies past each lane's end (`_free_ahead`; None: unread)
        # the crossing rule's crossings: each one's foe lanes as rows of the actuator's lane columns and its junction
        # (whose lanes in are read once, `_junction_of`); and, over all crossings, their foe lanes one after the
        # other, where each crossing's begin, how many it has, and its `_link_states` code (its vehicle gives way)
        self._crossing_of = LinkTable()  # (lane row, next edge id) -> crossing (-1: none)
        self._crossing_foes: list[np.ndarray] = []
        self._crossing_junction: list[int] = []  # (an index into `_junction_feeders`)
        self._junction_index: dict[str, int] = {}
        self._junction_feeders: list[np.ndarray] = []
        self._crossing_index = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
        self._crossing_top = 0  # the highest lane row in `_crossing_index`'s foe lanes
        # the arrivals the crossing rule yields to, per (lane row, next edge) of a located vehicle: its way's
        # junction lanes as lane rows, the foes of the first, and its link's `_link_states` code for a major link
        self._approach_of = LinkTable()  # (lane row, next edge id) -> approach
        self._approach_path: list[np.ndarray] = []
        self._approach_foes: list[frozenset[int]] = []  # the foe lanes (rows) of the junction lane it enters
        self._approach_major: list[int] = []
        self.interrupted = False
        self.exit_code = 0

    # ---- the run -----------------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        n_steps = _step_count(cfg, self.scenario.begin_s, self.scenario.end_s, self.dt)
        opts = SessionOptions(
            config=self.scenario.config, step_length_s=self.dt, seed=cfg.seed,
            end_s=None if n_steps is None else self.scenario.begin_s + (n_steps + 1) * self.dt,
            out_dir=self.out, fcd=cfg.fcd, gui=cfg.gui, port=cfg.port, extra_args=self.sumo_args,
        )  # fmt: skip
        stop = _Stop()
        old_term, old_int = signal.signal(signal.SIGTERM, stop), signal.signal(signal.SIGINT, stop)
        t0 = time.perf_counter()
        self.events = EventLog(self.out)
        # the summary's counters are the event log's: a count and its rows in interventions.csv agree
        self.stats.handbacks, self.stats.interventions = self.events.counts["handback"], self.events.counts["intervention"]
        try:
            with SumoSession(opts) as sim, _frozen_heap():
                try:
                    self._drive(sim, n_steps, stop)
                except self._connection_errors() as e:
                    raise SimulationError(f"{self.scenario.config}: the connection to SUMO dropped ({e})") from None
        except KeyboardInterrupt:
            self.interrupted, self.exit_code = True, 130
        except (SimulationError, OSError):  # SUMO gone, or an output could not be written (disk full)
            self.interrupted, self.exit_code = True, 3
            raise
        finally:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)
            wall = time.perf_counter() - t0
            close_error = None
            try:
                self.events.close()
            except OSError as e:
                close_error = e
                self.interrupted, self.exit_code = True, 3
            summary = self.summary(wall)
            write_json_atomic(self.out / "summary.json", summary)
            if getattr(self, "monitor", None) is not None:
                self.monitor.save(self.out)
            if close_error is not None:
                raise close_error
        return summary

    def _drive(self, sim: SumoSession, n_steps: int | None, stop: _Stop) -> None:
        from tqdm import tqdm

        api, st, cfg = sim.api, self.stats, self.cfg
        obs = Observer(api, self.map, T_HISTORY, self.dt)
        self.signals = obs.signals
        self.table = obs.table
        self.routes = RouteAhead(api, self.map.origin) if self.policy.reads_route else None
        self.monitor = ClosedLoopMonitor(self.map, obs.signals, dt=self.dt) if cfg.monitor else None
        option = api.simulation.getOption
        act = Actuator(api, euler=str(option("step-method.ballistic")).lower() != "true",
                       lateral=float(option("lateral-resolution")) > 0 or float(option("lanechange.duration")) > 0)
        self._crossings = act.crossings
        self._read_topology(act, api)
        active_collisions: set[tuple[str, str]] = set()  # pairs in contact at the last step
        # per vehicle table row: the selector's choice for the row's vehicle, the admission number of the
        # vehicle it was made for (a row whose vehicle was admitted since holds a new one, not yet chosen), and
        # that of the vehicle once it was moved (`_write`)
        chosen = np.zeros(0, dtype=bool)  # [C]
        chosen_at = np.zeros(0, dtype=np.int64)  # [C]
        self._learned_at = np.zeros(0, dtype=np.int64)  # [C]
        taken: set[str] = set()  # under our control right now
        finished: set[str] = set()  # released at their route's end: SUMO's for good
        plan: Plan | None = None
        # the vehicle table's rows of the vehicles `plan` was made for [P], and their admission numbers then
        plan_slots = plan_admitted = np.zeros(0, dtype=np.int64)
        plan_row = np.zeros(0, dtype=np.int64)  # [A] this step's row of each vehicle in `plan` (-1: none)
        plan_step = 0
        last_ids: list[str] = []  # the vehicles moved at the last step ...
        last_xy = np.zeros((0, 2))  # ... the box centres they were moved to [n, 2] (net) ...
        last_slots = np.zeros(0, dtype=np.int64)  # ... and their rows [n] of the vehicle table then
        last_admitted = last_slots  # [n] those rows' admission numbers then (`VehicleTable.rows_now`)
        given_back: dict[str, int] = {}  # vehicle id -> step until which it is SUMO's (just teleported, or merging)
        held: dict[str, tuple[int, int]] = {}  # vehicle id -> (first, last) step of the box check holding it on a junction
        show = sys.stderr.isatty() if cfg.progress is None else cfg.progress
        bar = tqdm(total=n_steps, disable=not show, unit="step", desc=self.scenario.config.stem)
        laps = _Laps(st.phase_s)
        k = 0
        while n_steps is None or k < n_steps:
            if n_steps is None and api.simulation.getMinExpectedNumber() <= 0:
                break
            before = dict(st.phase_s)
            laps.restart()
            frame = obs.read()
            ids = frame.ids
            current = frame.id_set
            # (set operations first: on most steps nobody came or went)
            if not taken <= current:
                for vid in [v for v in taken if v not in current]:
                    taken.discard(vid)
                    act.forget(vid)
            if not finished <= current:
                finished &= current
            table = obs.table
            if len(chosen) < table.capacity:  # (the table grew)
                chosen = _grown(chosen, table.capacity)
                chosen_at = _grown(chosen_at, table.capacity)
                self._learned_at = _grown(self._learned_at, table.capacity)
            admitted = table.admitted[frame.slot]  # [A]
            for j in np.flatnonzero(chosen_at[frame.slot] != admitted).tolist():  # first seen
                s = frame.slot[j]
                chosen[s] = self.selector.chooses(ids[j], table.vtype[s], table.vclass[s])
                chosen_at[s] = admitted[j]
                st.seen.add(ids[j])
            # a vehicle SUMO has just teleported is SUMO's until its history is continuous again: the
            # jump in it is no motion the model knows (measured over an hour of a jammed grid: SUMO
            # collisions 28 -> 3; 24 of the 28 were our placements, mostly of just-teleported vehicles).
            # One merging as SUMO's driver (`_write`, MERGE_S) is SUMO's until then too, never taken meanwhile
            if given_back:
                given_back = {v: until for v, until in given_back.items() if until > k and v in current}
                sumo_now = table.among(frame.slot, given_back)  # [A]
                back = table.among(frame.slot, [v for v in given_back if v in taken])  # [A]
                self._hand_back_rows(act, taken, frame, np.flatnonzero(back), "teleported")
            # moves SUMO placed far from their target (silent snapping) are hand-backs
            if last_ids:
                rows = table.rows_now(frame.slot, last_slots, last_admitted)
                here = rows >= 0  # (a row >= 0 holds the same vehicle as at the last step)
                if given_back:  # not judged: SUMO's for now
                    rows[here] = np.where(sumo_now[rows[here]], -1, rows[here])
                    here = rows >= 0
                snapped = safety.row_norms(frame.xy[rows[here]] - last_xy[here]) > cfg.snap_tolerance_m
                if snapped.any():
                    self._hand_back_rows(act, taken, frame, rows[here][snapped], "snapped")
            # emergency braking: deceleration at or beyond the vehicle type's emergency limit
            speeds = frame.speed
            # (the history keeps speeds in f32: hence the tolerance, far below any type's decel limits)
            decel = (table.previous_speed(frame.slot) - speeds.astype(np.float32)) / self.dt
            lim = table.emergency_decel[frame.slot]
            st.emergency_brakes += int(np.count_nonzero(decel >= lim - 1e-3))  # (NaN, not seen before: False)
            st.speed_sum += float(speeds.sum())
            st.vehicle_steps += len(ids)
            st.vehicle_m += float(speeds.sum()) * self.dt

            # ---- plan ----
            learned_now = chosen[frame.slot]  # [A]
            if finished:
                learned_now &= ~table.among(frame.slot, finished)
            if given_back:
                learned_now &= ~sumo_now
            if self.tap is not None:
                sumo_drives = self.tap(k, obs, frame, learned_now)  # [A] bool
                handed = [j for j in np.flatnonzero(sumo_drives).tolist() if ids[j] in taken]  # logged once
                self._hand_back_rows(act, taken, frame, handed, "recorded")
                learned_now &= ~sumo_drives
            if self.monitor is not None:
                laps.lap("read")
                self.monitor.update(frame, table.length[frame.slot], table.width[frame.slot], learned_now)
                st.monitor_s += laps.lap(None)  # (an optional check, timed on its own)
            replan = self.policy.drives and k % cfg.replan_every == 0 and learned_now.any()
            survey = None
            if replan or (plan is not None and len(plan.rows)):
                if replan:
                    moving = learned_now  # [A]
                else:
                    # [A] (the plan stays the same until a replan)
                    plan_row = _plan_rows(table, frame.slot, plan_slots, plan_admitted)
                    moving = learned_now & (plan_row >= 0)
                survey = self._survey(act, api, frame, np.flatnonzero(moving), taken, k)
            laps.lap("read")
            if replan:
                own = self._own_signals(act, frame, survey) if self.policy.reads_own_signal else None
                route = self._route_points(act, frame, survey) if self.policy.reads_route else None
                scene = obs.scene(frame, learned_now, own, route)
                laps.lap("tensorize")
                # one seed for the whole run: the model's noise per scene row stays the same from replan
                # to replan, so a driver keeps its sampled "intent" while its row does. A row moves when
                # SUMO's id list changes before it (2.6 % of vehicle-steps on the grid, 6 % on the highway,
                # natively). Noise keyed by vehicle id instead was tried (seventeenth stop, README "A colder
                # sampler") and not kept: no better, and slower on the highway
                if self.candidates > 1:
                    samples = self.policy.samples(scene, seed=cfg.seed, k=self.candidates)
                    laps.lap("infer")
                    plan = self._choose(act, frame, samples, survey)  # (timed with the write)
                else:
                    plan = self.policy.plan(scene, seed=cfg.seed)
                    laps.lap("infer")
                st.replans += 1
                plan_slots = frame.slot[plan.rows]
                plan_admitted = table.admitted[plan_slots]
                plan_row = np.full(len(ids), -1, dtype=np.int64)  # [A]
                plan_row[plan.rows] = np.arange(len(plan.rows))
                plan_step = k

            # ---- write back ----
            last_ids, last_xy, last_slots = [], last_xy[:0], last_slots[:0]
            if plan is not None and len(plan.rows):
                last_ids, last_xy, last_slots = self._write(act, frame, plan, plan_row, k - plan_step, learned_now,
                                                            taken, finished, survey, given_back, held, k)  # fmt: skip
            last_admitted = table.admitted[last_slots]
            laps.lap("write")

            # ---- SUMO step and events ----
            sim.step()
            laps.lap("sumo")
            for vid in api.simulation.getDepartedIDList():
                st.depart[vid] = api.simulation.getTime() - self.dt
            for vid in api.simulation.getArrivedIDList():
                st.arrived += 1
                if vid in st.depart:
                    st.travel_times.append(api.simulation.getTime() - st.depart.pop(vid))
            st.teleports += int(api.simulation.getStartingTeleportNumber())
            for vid in api.simulation.getEndingTeleportIDList():
                given_back[vid] = k + 1 + T_HISTORY
            pairs = {(c.collider, c.victim) for c in api.simulation.getCollisions()}
            st.collisions += len(pairs - active_collisions)  # a pair counts once while in contact
            active_collisions = pairs
            laps.lap("read")  # (the step's events, read from SUMO)
            row = st.ring[k % RING_STEPS]
            row[: len(PHASES)] = [st.phase_s[p] - before[p] for p in PHASES]
            row[-1] = row[: len(PHASES)].sum()
            k += 1
            st.steps = k
            bar.update(1)
            if self.on_step is not None:
                self.on_step(k, st)
            if stop.signum is not None:
                self.interrupted, self.exit_code = True, 128 + stop.signum
                break
        bar.close()

    def _read_topology(self, act: Actuator, api) -> None:
        """Read every drivable lane of the network and, for the safety layer's crossing rule, every junction
        lane a vehicle can enter from each of them, with its links, foes and junction, once before the first
        step. Read as vehicles first met them instead, they cost about 0.3 ms a step over the bench's first 13 s
        at 500 vehicles (`Loop._crossing_wait`, replanning every 5 steps); reading them all takes 46 ms once on
        the bench's 10x10 grid (2,336 lanes) and 0.6 s on its 32x32 grid (27,152). Lanes that are not in the
        map (no road traffic) are read when met, as are the keys of a vehicle whose route leaves a lane by
        no link of it. Over TraCI (`--gui`, `--port`), where each call is a round trip to SUMO's process
        (~0.3 ms), all of it is read when met, as before."""
        if getattr(api, "_libsumo", None) is None or not self.policy.drives:  # (a traci.Connection; SUMO drives all)
            return
        lanes = self.map.lane_ids.tolist()
        rows = act.lane_rows(lanes).tolist()  # (in the map's order)
        act.lane_columns()
        if not self.cfg.safety:
            return
        # (lane row, next edge id) of a vehicle on each lane towards each edge its links lead to
        at, towards = [], []
        for lane, row in zip(lanes, rows):
            for edge in self._crossings.read_lane(lane):
                at.append(row)
                towards.append(act.edge_id(edge))
        self._add_crossings(act, api, np.array(at, dtype=np.int64), np.array(towards, dtype=np.int64))
        self._lane_ends = act.lane_ends()

    def _survey(self, act: Actuator, api, frame, rows: np.ndarray, taken: set, k: int) -> _Survey:
        """Take the vehicles at frame `rows` [m], locate them (at step `k`, from where they were at the step before:
        `Actuator.locate`) and, with the safety layer, read what lies ahead of them (see `_Survey`)."""
        vids = pick(frame.ids, rows)
        errors = self._traci_errors()
        if not taken.issuperset(vids):
            for vid in [v for v in vids if v not in taken]:
                try:
                    act.take(vid)
                    taken.add(vid)
                except errors:
                    pass  # removed since the read: located as absent below
        loc = act.locate(vids, errors, k, frame.speed[rows], self.dt)
        pos_of = np.full(frame.num_vehicles, -1, dtype=np.int64)
        pos_of[rows] = np.arange(len(rows))
        longest = float(self.table.length[frame.slot].max(initial=0.0))  # m
        env = None
        if self.cfg.safety:
            on = np.flatnonzero(loc.present & loc.on_lane)  # [m'] positions in rows
            everyone = len(on) > 0 and every_row(on, len(rows))  # (most steps: every one surveyed is on a lane)
            env = None if everyone else safety.Surroundings.nothing(len(rows))
            if len(on):
                table, fr = self.table, rows[on]
                slot, ids, speed_now = frame.slot[fr], pick(vids, on), frame.speed[fr]
                top = np.minimum(table.max_speed[slot], speed_now + table.accel[slot] * self.dt)  # [m'] m/s
                lanes = self._lanes_of_all(act, frame, rows, loc, errors)
                got = safety.read_surroundings(
                    act.vehicle, ids, frame.speed_of, speed_now, table.decel[slot],
                    loc.to_end[on], top, table.tau[slot],
                    lambda r, within: self._signals_at_end(act, frame, loc, on[r], within),
                    min_gap=table.min_gap[slot], longest=longest,
                    **self._free_ahead(act, frame, fr, lanes, longest),
                    commanded=act.commanded_at(loc.row[on]), dawdle=table.sigma[slot] * table.accel[slot] * self.dt,
                    minor_at_end=lambda r: self._minor_at_end(act, api, loc, on[r]),
                    crossing_wait=lambda r: self._crossing_wait(act, api, loc, on[r], frame, rows, lanes), dt=self.dt,
                )  # fmt: skip
                if everyone:
                    env = got
                else:
                    env.leader_gap[on], env.leader_speed[on] = got.leader_gap, got.leader_speed
                    env.stop_dist[on], env.sumo_speed[on], env.held[on] = got.stop_dist, got.sumo_speed, got.held
                    env.yield_dist[on] = got.yield_dist
        return _Survey(vids, pos_of, loc, env, longest)

    def _lanes_of_all(self, act: Actuator, frame, rows: np.ndarray, loc, errors) -> tuple[np.ndarray, np.ndarray] | None:
        """Every vehicle's lane [N] (row of `Actuator.lane_columns()`, 0: on none) and position on it [N] (m,
        front bumper) in `frame`: those at the surveyed `rows` [m] from `loc`, the others read here when
        they are no more than the surveyed ones (each read costs about what a leader search it saves
        does). None where that is not known: more others, or one gone since the frame was read."""
        others = np.ones(frame.num_vehicles, dtype=bool)
        others[rows] = False
        o = np.flatnonzero(others)
        if len(o) > len(rows):
            return None
        lane, pos = np.zeros(frame.num_vehicles, dtype=np.int64), np.zeros(frame.num_vehicles)
        lane[rows], pos[rows] = loc.lane_row, loc.pos
        if len(o):
            ids = pick(frame.ids, o)
            try:
                lane[o] = act.lane_rows(list(map(act.vehicle.getLaneID, ids)))
                pos[o] = np.fromiter(map(act.vehicle.getLanePosition, ids), np.float64, len(ids))
            except errors:
                return None
        return lane, pos

    def _free_ahead(self, act: Actuator, frame, at: np.ndarray, lanes: tuple[np.ndarray, np.ndarray] | None,
                    longest: float) -> dict:  # fmt: skip
        """`read_surroundings`' `free_ahead`, `mate_gap` and `mate_speed` [m'] of the vehicles at frame rows `at`
        [m'] (`safety.free_ahead`), from every vehicle's lane and position `lanes` (`_lanes_of_all`). Empty
        (every vehicle asks SUMO) where those are not known, or where vehicles can stand beside each other
        on a lane (sublanes), whose leaders are not simply the next ones along it. Past a lane's end, where the
        network's lane ends are known (`safety.free_past_end`; `longest`: the longest vehicle, m)."""
        if act.lateral or lanes is None:
            return {}
        lane, pos = lanes
        length = self.table.length[frame.slot]  # [N] m
        free, mate = safety.free_ahead(lane, pos, length)
        if self._lane_ends is not None:  # (read with the crossing rule's topology, under libsumo)
            if int(lane.max(initial=0)) >= len(self._lane_ends.junction):  # a lane met since
                self._lane_ends = act.lane_ends()
            free = safety.free_past_end(free, lane, pos, length, act.lane_columns()[3], longest, self._lane_ends)
        m = mate[at]  # [m'] the frame row of each one's next vehicle along the lane (-1: not known)
        known = m >= 0
        mate_gap, mate_speed = np.full(len(at), np.nan), np.zeros(len(at))
        # (SUMO's own operations: the leader's back position, less the position, less the minGap)
        mate_gap[known] = pos[m[known]] - length[m[known]] - pos[at[known]] - self.table.min_gap[frame.slot[at[known]]]
        mate_speed[known] = frame.speed[m[known]]
        return {"free_ahead": free[at], "mate_gap": mate_gap, "mate_speed": mate_speed}

    def _write(self, act, frame, plan, plan_row, age, learned_now, taken, finished, survey: _Survey,
               given_back: dict[str, int], held: dict[str, tuple[int, int]],
               k: int) -> tuple[list[str], np.ndarray, np.ndarray]:  # fmt: skip
        """Move every learned vehicle to the next pose of its plan (its advance along the heading from the plan's
        mean acceleration over `track_s`, its sideways step as planned; guarded unless --no-safety); returns the
        ids of the vehicles moved, their targets [n, 2] (box centre, net coordinates) and their rows [n] of
        the vehicle table. A vehicle handed to SUMO's driver to merge (at step `k`), or because the box check
        has held it on a junction for HELD_S (`held`, kept here), enters `given_back` until MERGE_S later."""
        nothing = ([], np.zeros((0, 2)), np.zeros(0, dtype=np.int64))
        st, table, ev, t_s = self.stats, self.table, self.events, frame.time_s
        if age >= plan.xy.shape[1]:
            rows = np.flatnonzero(learned_now & (plan_row >= 0))
            self._hand_back_rows(act, taken, frame, rows, "plan_exhausted")
            return nothing
        # frame rows and plan rows of the learned vehicles that have a plan
        fr = np.flatnonzero(learned_now & (plan_row >= 0))  # [n] frame rows
        if not len(fr):
            return nothing
        pr = plan_row[fr]  # [n] plan rows
        ok = plan.valid[pr, age]
        if not ok.all():
            self._hand_back_rows(act, taken, frame, fr[~ok], "non_finite")
            fr, pr = fr[ok], pr[ok]
        pos = survey.pos_of[fr]  # [n] positions in the survey (every vehicle with a plan was surveyed)
        if len(pos) and pos.min() < 0:  # a -1 would silently index the survey's last vehicle
            raise RuntimeError("bridge: a vehicle to be moved was not surveyed")
        vids = pick(survey.vids, pos)
        errors = self._traci_errors()
        loc = survey.loc.subset(pos)
        gone = ~loc.present  # removed since the read (by a policy or a hook that calls SUMO)
        # removed since the survey (a vehicle whose speed command stays the same gets no call to fail): only
        # the policy, planning at this step (age 0), runs code of others between the survey and here, and
        # only one that says it calls SUMO (`getIDCount` builds SUMO's whole id list: ~60-120 us at 500
        # vehicles). No other TraCI client can: SUMO serves the next client only once this one steps
        if age == 0 and self.policy.calls_sumo and act.api.vehicle.getIDCount() != frame.num_vehicles:
            now = set(act.api.vehicle.getIDList())
            gone |= np.fromiter((v not in now for v in vids), bool, len(vids))
            loc = dataclasses.replace(loc, present=~gone)
        if gone.any():
            ev.add("handback", "vanished", t_s, _where(vids, gone), frame.xy[fr[gone]])
            taken.difference_update(_where(vids, gone))
        no_lane = loc.present & ~loc.on_lane
        if no_lane.any():
            self._hand_back_rows(act, taken, frame, fr[no_lane], "no_lane")
        target = to_net(plan.xy[pr, age], self.map.origin)  # [n, 2] box centre, net coordinates
        xy = frame.xy[fr]  # [n, 2] box centre now
        d = target - xy  # [n, 2]
        yaw = frame.yaw[fr]  # [n] current heading
        heading = frame.heading[fr]  # [n, 2] its unit vectors
        lateral = -heading[:, 1] * d[:, 0] + heading[:, 0] * d[:, 1]  # [n] m, left positive
        # the plan LOOKAHEAD_STEPS ahead decides whether the vehicle is leaving its lane's centre line
        # (a lane change in progress is placed step by step; a single step's drift is too small to see)
        ahead = to_net(plan.xy[pr, min(age + LOOKAHEAD_STEPS, plan.xy.shape[1] - 1)], self.map.origin) - xy
        lateral_ahead = -heading[:, 1] * ahead[:, 0] + heading[:, 0] * ahead[:, 1]  # [n] m, left positive
        lanes = act.plan_lanes(loc, lateral, lateral_ahead, frame.speed[fr], table.length[frame.slot[fr]])
        for j in np.flatnonzero(lanes.release & loc.present):
            act.release(vids[j])
            taken.discard(vids[j])
            finished.add(vids[j])
            st.released_at_route_end += 1
        keep = loc.present & loc.on_lane & ~lanes.release  # [n] the vehicles moved this step
        cur_lane = loc.lane_index
        hint_lane = lanes.hint_lane.copy()
        along = lanes.along.copy()
        if self.cfg.safety:
            change = np.flatnonzero(keep & (hint_lane >= 0) & (hint_lane != cur_lane))
            refused = [j for j in change if not act.lane_change_safe(vids[j], int(hint_lane[j] - cur_lane[j]))]
            # an optional change SUMO's own gap check refuses: stay on the lane. One the route needs (off an
            # on-ramp's acceleration lane, into a turn lane): SUMO's driver makes it, for MERGE_S, finding the gap
            # as SUMO's drivers do, with the others' cooperation. Made without that check, a learned car left the
            # highway's acceleration lane 0.35 m ahead of a SUMO car 10 m/s faster, which hit it (half the
            # traffic learned, seed 1, 27.5 s; the box check keeps only its 0.3 m margin). Waiting at the lane's
            # end for the check to pass instead locked a learned car beside a SUMO car that stood for it
            merge = np.array([j for j in refused if lanes.required[j]], dtype=np.int64)
            blocked = [j for j in refused if not lanes.required[j]]
            if blocked:
                ev.add("intervention", "lane_change_blocked", t_s, [vids[j] for j in blocked], frame.xy[fr[blocked]])
            for j in blocked:
                hint_lane[j] = cur_lane[j]
                along[j] = along_own_lane(abs(loc.lat[j] + lateral[j]), act.lateral, act.euler)

            def to_sumo(at: np.ndarray, cause: str) -> None:  # the vehicles at `at` (of `vids`): SUMO's for MERGE_S
                self._hand_back_rows(act, taken, frame, fr[at], cause)
                given_back.update(dict.fromkeys(pick(vids, at), k + round(MERGE_S / self.dt)))
                keep[at] = False

            if len(merge):
                to_sumo(merge, "merge")
            # one the box check has held at a junction's exit for HELD_S, its back still on the junction: SUMO's
            # driver takes it off, as it does its own (whose bodies' overlaps SUMO does not check). A learned 12 m
            # truck, held with its back across another entry to the arterial's junction after its left turn, stood
            # there 18 s, and the SUMO truck waiting at that entry drove into it at green (half the traffic
            # learned, seed 0, 271 s)
            if held:
                long_s = round(HELD_S / self.dt)  # steps
                # held until the last step, since HELD_S or longer
                long_held = {v for v, (first, last) in held.items() if last == k - 1 and k - first >= long_s}
                if long_held:
                    stuck = np.array([j for j, v in enumerate(vids) if v in long_held and keep[j]], np.int64)
                    if len(stuck):
                        to_sumo(stuck, "held_on_junction")
        sel = np.flatnonzero(keep)
        if not len(sel):
            return nothing
        fr, pr, target, yaw, xy, heading = fr[sel], pr[sel], target[sel], yaw[sel], xy[sel], heading[sel]
        ids = pick(vids, sel)
        speed = plan.speed[pr, age].astype(np.float64)  # [n]
        track = min(round(self.cfg.track_s / self.dt), plan.xy.shape[1] - age)  # plan steps ahead followed
        if track > 1:  # the step's advance along the heading from the plan's mean acceleration (its lateral stays)
            ahead_m = np.einsum("ij,ij->i", to_net(plan.xy[pr, age + track - 1], self.map.origin) - xy, heading)  # [n]
            speed = tracked_speed(frame.speed[fr], ahead_m, track * self.dt, self.dt)
            target = target + heading * (speed * self.dt - np.einsum("ij,ij->i", target - xy, heading))[:, None]
        # The box is turned by the vehicle's current heading, not the plan's: the plan's heading of a
        # (nearly) standing vehicle is the direction of a millimetre of noise, and turning the box by it
        # put the front bumper metres behind the vehicle (measured: a stopped car jumped back into its
        # follower). Within one step the heading changes little, and SUMO aligns it with the lane.
        slot = frame.slot[fr]
        if self.cfg.safety:
            speed_now = frame.speed[fr]  # [n] m/s
            env = survey.env.subset(pos[sel])
            within = np.full(len(ids), np.inf)  # (every light on the lane's end is wanted)
            max_speed = self._max_speed(loc, sel, slot)
            # the vehicles the layer may start (`safety.move_off`), always: those that creep on a junction's lane
            # that SUMO's drivers leave without stopping, and those that stand where a vehicle behind them may still
            # be inside the junction they left (their back within the longest vehicle's length of their lane's
            # start). With a part of the grid's traffic learned, 3,000-step runs had SUMO collisions where neither
            # was: SUMO's drivers drove into a learned car that stood or crept inside a junction, or, stuck inside
            # one behind a learned car that stood at its exit, were hit there. With --move-off: every standing one.
            clears = self._clears(act, loc, sel)  # [n]
            exit_zone = ~loc.internal[sel] & (loc.left_row[sel] > 0) & (loc.pos[sel] - table.length[slot] < survey.longest)
            kickable = self.cfg.move_off or bool(clears.any() or exit_zone.any())
            ask = speed
            if kickable:  # a standing vehicle asks its link as if it planned to start: the layer may start it
                start = speed_now + table.accel[slot] * self.dt  # [n] m/s, a start at the type's acceleration
                standing = np.where(exit_zone | self.cfg.move_off, safety.MOVE_OFF_BELOW_MPS, 0.0)  # [n]
                below = np.where(clears, safety.JUNCTION_CLEAR_MPS, standing)  # [n]
                ask = np.where(speed_now < below, np.maximum(speed, start), speed)
            safety.let_go(act.vehicle, ids, env, ask,
                          lambda r: self._signals_at_end(act, frame, loc, sel[r], within[r]),
                          loc.internal[sel])  # fmt: skip
            speed, cause = self._guard(speed_now, speed, env, slot, max_speed)
            target, backwards = safety.clamp_advance(xy, target, speed, self.dt, yaw, heading)
            ev.add_where("intervention", "reverse", t_s, ids, backwards, xy)
            rest = np.ones(frame.num_vehicles, dtype=bool)
            rest[fr] = False
            others = np.flatnonzero(rest)
            size = np.stack([table.length, table.width], axis=-1)
            # the boxes are checked where SUMO will put them
            placed, shift = safety.sumo_lane_shift(along[sel], hint_lane[sel], cur_lane[sel], loc.width[sel],
                                                   loc.lat[sel])  # fmt: skip

            changing = hint_lane[sel] != cur_lane[sel]
            others_boxes = (frame.xy[others], frame.yaw[others], size[frame.slot[others]])  # where they stand

            def boxes(to: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # `keep_clear_placed` of the moves to `to`
                return safety.keep_clear_placed(xy, to, yaw, size[slot], *others_boxes, placed, shift, -loc.lat[sel],
                                                changing, heading=heading, pairs=pairs)  # fmt: skip

            def reach(to: np.ndarray) -> np.ndarray:  # [n] m
                return safety.placed_reach(xy, to, heading, placed, shift, -loc.lat[sel], changing)

            checked = None  # `boxes` of the final targets, where the start's check already is that
            pairs = None  # the boxes' pairs: found in `boxes`, or once for both checks where a start is checked
            if kickable:
                kick = np.zeros(len(ids), dtype=bool)  # [n]
                c = np.flatnonzero(speed_now < below)  # (a few: `move_off` starts no faster one)
                if len(c):
                    kick[c] = safety.move_off(speed_now[c], speed[c], start[c], env.subset(c), below[c],
                                              accel=table.accel[slot[c]], decel=table.decel[slot[c]], tau=table.tau[slot[c]],
                                              max_speed=max_speed[c], dt=self.dt)  # fmt: skip
                if kick.any():  # started only where the box check lets the start through
                    started = target.copy()
                    started[kick] = xy[kick] + heading[kick] * (start[kick] * self.dt)[:, None]
                    # (each final target is the start's or the plan's: one search serves both checks)
                    pairs = safety.BoxPairs.find(xy, np.maximum(reach(started), reach(target)), yaw, size[slot],
                                                 *others_boxes)  # fmt: skip
                    checked = boxes(started)
                    blocked = kick & checked[1]
                    kick &= ~blocked
                    speed[kick], cause[kick], target[kick] = start[kick], safety.OK, started[kick]
                    if blocked.any():  # (those keep their plan: the targets changed, checked again below)
                        checked = None
                ev.add_where("intervention", "move_off", t_s, ids, kick, xy)
            ev.add_coded("intervention", cause, safety.CAUSES, t_s, ids, xy)
            wanted = target  # [n, 2] (before the box check)
            target, held_now, off = boxes(target) if checked is None else checked
            hint_lane[sel[off]] = cur_lane[sel[off]]
            ev.add_where("intervention", "lane_change_blocked", t_s, ids, off, xy)
            speed = np.where(held_now, np.minimum(speed, safety.row_norms(target - xy) / self.dt), speed)
            ev.add_where("intervention", "box_overlap", t_s, ids, held_now, xy)
            # (the held ones whose front is on the lane after a junction, their back still on the junction's
            # lane; the others leave `held`. One whose front is on the junction too stays the layer's where
            # another learned vehicle is near: given SUMO's driver, two learned cars the check held apart on a
            # junction of the bench's grid drove into each other. Where none is, SUMO's vehicles alone hold
            # it, and SUMO's driver goes on as its own do: on the arterial a SUMO truck waiting inside J5 to
            # turn left stuck its corner into the oncoming lane, a learned car going straight was held against
            # it, and the truck waited for it among the oncoming traffic; both stood from 143.8 s until the
            # run ended (10 % learned, seed 0))
            on_junction = held_now & ~loc.internal[sel] & (loc.left_row[sel] > 0) & (loc.pos[sel] < table.length[slot])
            inside = np.flatnonzero(held_now & loc.internal[sel])
            if len(inside):
                on_junction[inside] = ~safety.near_any(inside, xy, wanted, size[slot])
            before = held.copy() if held else held
            held.clear()
            for v in _where(ids, on_junction):
                first, last = before.get(v, (k, -1))
                held[v] = (first if last == k - 1 else k, k)  # (held at the last step too: since then)
        # a speed command advances the vehicle along its lane by the target's component along its heading
        advance = np.maximum(np.einsum("ij,ij->i", target - xy, heading), 0.0) / self.dt
        along_sel = along[sel]
        rows = np.flatnonzero(along_sel)
        failed = act.advance_all(pick(ids, rows), advance[along_sel], errors, loc.row[sel[rows]])
        failed = rows[failed].tolist()
        xy_moves = np.flatnonzero(~along_sel)  # [n_xy] the moves written with moveToXY
        front = centre_to_front(target[xy_moves], yaw[xy_moves], table.length[slot[xy_moves]]).tolist()  # [n_xy, 2]
        for j, front_xy in zip(xy_moves.tolist(), front):
            try:
                act.move(ids[j], lanes.hint_edge(sel[j]), int(hint_lane[sel[j]]), front_xy, float(speed[j]))
            except errors:
                failed.append(j)
        moved = np.ones(len(sel), dtype=bool)
        moved[failed] = False
        if failed:  # a vehicle removed since the survey (another TraCI client) vanished; others refused
            present = set(act.api.vehicle.getIDList())
            vanished = [j for j in failed if ids[j] not in present]
            refused = [j for j in failed if ids[j] in present]
            for j in vanished:
                taken.discard(ids[j])
                act.forget(ids[j])
            for j in refused:
                self._hand_back(act, taken, ids[j])
            ev.add("handback", "vanished", t_s, [ids[j] for j in vanished], frame.xy[fr[vanished]])
            ev.add("handback", "move_failed", t_s, [ids[j] for j in refused], frame.xy[fr[refused]])
        moved_ids = _where(ids, moved) if failed else ids
        ms = slot[moved]  # [m] table rows of the vehicles moved
        first = np.flatnonzero(self._learned_at[ms] != table.admitted[ms])  # moved for the first time
        if len(first):
            st.learned.update(pick(moved_ids, first))
            self._learned_at[ms[first]] = table.admitted[ms[first]]
        st.learned_vehicle_steps += int(moved.sum())
        st.moves["along"] += int((moved & along[sel]).sum())
        st.moves["xy"] += int((moved & ~along[sel]).sum())
        return moved_ids, target[moved], ms

    def _max_speed(self, loc: Located, at: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """The fastest speed [n] (m/s) the vehicles at `at` [n] (positions in `loc`; table rows `slot` [n]) may
        drive: their type's limit and the traffic rules' (`safety.allowed_speed`)."""
        t = self.table
        allowed = safety.allowed_speed(loc.speed_limit[at], loc.next_speed_limit[at], loc.to_end[at], t.decel[slot],
                                       t.speed_factor[slot])  # fmt: skip
        return np.minimum(t.max_speed[slot], allowed)

    def _guard(self, speed_now: np.ndarray, speed: np.ndarray, env: safety.Surroundings, slot: np.ndarray,
               max_speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The safety layer's answer to the speeds [n] (m/s) planned this step for vehicles of table rows `slot`
        [n] (speeds now `speed_now` [n]; what lies ahead `env` [n]; their `_max_speed` [n]): the speed [n] it
        lets each drive and the cause code [n] of any correction (`safety.guard_speed`)."""
        t = self.table
        return safety.guard_speed(
            speed_now, speed, env, self.dt, accel=t.accel[slot], decel=t.decel[slot],
            emergency_decel=t.emergency_decel[slot], max_speed=max_speed, tau=t.tau[slot],
        )  # fmt: skip

    def _choose(self, act: Actuator, frame, samples: Samples, survey: _Survey) -> Plan:
        """Each learned vehicle's plan among the model's K samples: the one whose first step (tracked over
        `track_s`, as `_write` tracks it) the safety layer accepts unchanged and that drives the vehicle
        furthest; where the layer accepts none of them, the one it changes least; sample 0 where the
        vehicle is not on a lane (`safety.fastest_accepted`).

        Why: the model hedges the moment a standing car moves off (README, "The bundled checkpoint": 1.0 %
        of its samples start a standing car within 1 s, against 7.8 % in the data), and with one sample a
        car freed at a green light or behind a leader that drives on waits for a start that comes late. Of
        two samples, one more often starts; the layer's check keeps the choice from the samples that run a
        light, close on a leader or speed. Measured with the bundled checkpoint, every vehicle learned, the
        four bundled networks over 3,000 steps (README, "More samples"): mean speed -6 to +43 % against 1
        sample with 2 samples, +16 to +93 % with 4, corrections 0.3-2.5 % of learned steps (1 sample:
        0.3-1.8 %); the traffic still locks up."""
        choice = np.zeros(len(samples.rows), dtype=np.int64)  # [A_p]
        pos = survey.pos_of[samples.rows]  # [A_p] positions in the survey (-1: not surveyed)
        on = np.flatnonzero(pos >= 0)  # [m] plan rows judged
        k, m = samples.xy.shape[0], len(on)
        if m == 0 or k == 1:
            return samples.take(choice)
        fr, at = samples.rows[on], pos[on]  # [m] frame rows, survey positions
        xy, heading, speed_now, slot = frame.xy[fr], frame.heading[fr], frame.speed[fr], frame.slot[fr]
        track = min(round(self.cfg.track_s / self.dt), samples.xy.shape[2])
        if track > 1:
            ahead = to_net(samples.xy[:, on, track - 1], self.map.origin) - xy  # [K, m, 2]
            speed = tracked_speed(speed_now, np.einsum("kij,ij->ki", ahead, heading), track * self.dt, self.dt)
        else:
            speed = samples.speed[:, on, 0].astype(np.float64)  # [K, m]
        valid = samples.valid[:, on, 0] & samples.valid[:, on, max(track, 1) - 1]  # [K, m]
        loc = survey.loc.subset(at)
        env = survey.env.subset(at)
        if env.held is not None:  # a vehicle our command holds: SUMO's link says whether it may move off
            within = np.full(m, np.inf)
            safety.let_go(act.vehicle, pick(survey.vids, at), env, np.where(valid, speed, 0.0).max(0),
                          lambda r: self._signals_at_end(act, frame, loc, r, within[r]),
                          loc.internal)  # fmt: skip
            survey.env.sumo_speed[at] = env.sumo_speed  # (the write does not ask again)
        tile = np.tile(np.arange(m), k)  # [K * m] each vehicle once per sample
        guarded, cause = self._guard(speed_now[tile], speed.ravel(), env.subset(tile), slot[tile],
                                     self._max_speed(loc, np.arange(m), slot)[tile])  # fmt: skip
        best = safety.fastest_accepted(speed, guarded.reshape(k, m), cause.reshape(k, m), valid)  # [m]
        judged = loc.present & loc.on_lane
        choice[on[judged]] = best[judged]
        return samples.take(choice)

    def _signals_at_end(self, act: Actuator, frame, loc, sel: np.ndarray, within: np.ndarray) -> list[str]:
        """State character of the signal link at the end of each vehicle's lane towards its next route
        edge. Where the lane has no signal at its end, or the vehicle is on a junction, the next stop
        line on its route lies at least the rest of this lane plus the next edge's shortest lane ahead
        (SUMO measures it along the lanes): `safety.NO_SIGNAL_WITHIN` where that is further than
        `within` [k] m (measured on the 500-vehicle bench grid: 94 % of SUMO's `getNextTLS` calls were
        for vehicles on a junction, their next light 179 m or more ahead). "" where none of this is
        known: SUMO is asked."""
        self._lane_facts(act)
        lane, nxt = loc.lane_row[sel], act.next_edge_ids_at(loc.row[sel])  # [k] (0: off lane, or the route's end)
        codes = _signal_codes(lane, nxt, self._signalled_row, *self._signal_link_table.arrays, loc.to_end[sel],
                              act.edge_length_table(nxt), np.asarray(within, dtype=np.float64))  # fmt: skip
        chars = frame.signal_chars
        return [chars[c] if c >= 0 else "" if c == _SIGNAL_NONE else safety.NO_SIGNAL_WITHIN for c in codes.tolist()]

    def _lane_facts(self, act: Actuator) -> None:
        """Extend what the survey looks up per lane row by the lanes met since the last call: the signal links at
        their ends (`_signal_link_table`: each one's character in the frame's signal states, by lane row and the
        edge it leads to), whether each lane has one (`_signalled_row`), and whether each is a junction lane that
        ends at an inner waiting point (`_waits_row`)."""
        rows = len(act.lane_columns()[0])
        start = len(self._signalled_row)
        if rows <= start:
            return
        if self._links_by_lane is None:
            self._links_by_lane = {}
            for (lane, edge), c in self.signals.link_char.items():
                self._links_by_lane.setdefault(lane, []).append((act.edge_id(edge), c))
        lanes = act.lane_ids(np.arange(start, rows))
        got = [(row, e, c) for row, lane in zip(range(start, rows), lanes) for e, c in self._links_by_lane.get(lane, ())]
        if got:
            self._signal_link_table.add(*(np.array(col, dtype=np.int64) for col in zip(*got)))
        signalled, cx = self.signals.signalled_lanes, self._crossings
        self._signalled_row = np.concatenate([self._signalled_row, [lane in signalled for lane in lanes]])
        self._waits_row = np.concatenate([self._waits_row, [lane.startswith(":") and bool(cx.after_wait(lane))
                                                            for lane in lanes]])  # fmt: skip

    def _minor_at_end(self, act: Actuator, api, loc, sel: np.ndarray) -> np.ndarray:
        """Whether the link at the end of each vehicle's lane towards its route's next edge is a minor one
        [k] (`safety.read_surroundings`' minor_at_end, for lanes whose light is not known from the frame):
        on an unsignalised lane, where the link has no priority (read once per lane and next edge,
        `lane.getLinks`); False on a signalised lane without a link to that edge."""
        signalled, minor, out = self.signals.signalled_lanes, self._minor_links, []
        for lane, nxt in zip(act.lane_ids(loc.lane_row[sel]), act.next_edges_at(loc.row[sel])):
            if not lane or not nxt or lane.startswith(":") or lane in signalled:
                out.append(False)
                continue
            key = (lane, nxt)
            if key not in minor:
                prio = [bool(link[1]) for link in api.lane.getLinks(lane) if str(link[0]).rpartition("_")[0] == nxt]
                minor[key] = bool(prio) and not prio[0]
            out.append(minor[key])
        return np.asarray(out, dtype=bool)

    def _clears(self, act: Actuator, loc, sel: np.ndarray) -> np.ndarray:
        """[n] bool: the located vehicles at `sel` [n] that are on a junction's internal lane without an inner
        waiting point at its end (`move_off` keeps them moving: SUMO's drivers leave a junction without
        stopping). On the first part of a turn that waits inside the junction a car may have to stop for the
        crossing rule, so it is not started there (measured on the grid with `--move-off`, seed 1, 91 s: a
        left-turner started on that part reached its waiting point at 3.6 m/s, too fast to stop for an
        oncoming car, and the two locked the junction)."""
        self._lane_facts(act)
        return loc.internal[sel] & ~self._waits_row[loc.lane_row[sel]]

    def _crossing_wait(self, act: Actuator, api, loc, sel: np.ndarray, frame, rows: np.ndarray,
                       lanes: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:  # fmt: skip
        """`safety.read_surroundings`' crossing_wait [k] m for the located vehicles at `sel` [k]: from a
        normal lane, its end where the junction lane the vehicle enters towards its route's next edge has
        a foe with a vehicle on it; on a junction lane that ends at an inner waiting point, that point where
        the lane after it has one (`bridge.crossing`); inf elsewhere. Where the vehicle's link there gives
        way, also while a located vehicle arrives on a major link whose way crosses one of those foes
        (`_arriving`), unless that one can still stop comfortably and its own junction lane has the
        vehicle's lane as a foe: it waits for the vehicle by this same rule, and waiting for it too would
        lock both. `loc` locates the vehicles at `rows` [m] of `frame`.
        `lanes`: every vehicle's lane and position (`_lanes_of_all`; no calls), which then tell which lanes are
        taken: those with a vehicle's front on them, SUMO's own count (`lane.getLastStepVehicleNumber`, which
        counts no vehicle whose back only is on the lane: measured on the arterial, none of 1,396 backs
        still on the junction lane their vehicle drove off), and those a located vehicle's back is still on.
        Where `lanes` is None, SUMO is asked how many vehicles are on each foe lane, once a step."""
        lane_row, next_edge = loc.lane_row[sel], act.next_edge_ids_at(loc.row[sel])  # [k]
        ids = self._crossing_of.get(lane_row, next_edge, -2)  # [k]
        miss = np.flatnonzero(ids == -2)  # (met for the first time: not read before the first step)
        if len(miss):
            ids[miss] = self._add_crossings(act, api, lane_row[miss], next_edge[miss])
        out = np.full(len(sel), np.inf)
        at = np.flatnonzero(ids >= 0)
        if not len(at):
            return out
        flat, first, sizes, gives = self._crossing_index
        if lanes is not None:
            lane = lanes[0]
            size = max(int(lane.max(initial=0)), int(loc.left_row.max(initial=0)), self._crossing_top)
            taken = np.zeros(size + 1, dtype=bool)
            taken[lane] = True
            taken[loc.left_row[loc.pos < self.table.length[frame.slot[rows]]]] = True  # (measured: a car turned into a truck's back)
            taken[0] = False  # (row 0: off any lane)
        else:  # the foe lanes of the crossings asked about now
            foes = np.unique(np.concatenate([self._crossing_foes[c] for c in np.unique(ids[at]).tolist()]))
            taken = np.zeros(self._crossing_top + 1, dtype=bool)
            taken[foes] = [api.lane.getLastStepVehicleNumber(x) > 0 for x in act.lane_ids(foes)]

        asked = ids[at]  # [k'] the crossings of the vehicles at `at`
        busy = crossing.any_taken(taken, flat, first, sizes, asked)  # [k']
        minor = _link_states(gives[asked], frame.signal_chars, _GIVES_WAY) & ~busy  # [k'] their link gives way
        if minor.any():  # the arrivals on the lanes into their junctions
            junctions = set(map(self._crossing_junction.__getitem__, ids[at[minor]].tolist()))
            arriving = self._arriving(act, loc, frame, rows, [self._junction_feeders[j] for j in junctions])
            if arriving:
                ways = np.concatenate([self._approach_path[a] for a, _calm in arriving])
                coming = np.zeros(max(int(ways.max(initial=0)), self._crossing_top) + 1, dtype=bool)
                coming[ways] = True
                for q in np.flatnonzero(minor & crossing.any_taken(coming, flat, first, sizes, asked)).tolist():  # (a few a step)
                    lane = int(loc.lane_row[sel[at[q]]])
                    kept = [self._approach_path[a] for a, calm in arriving if not (calm and lane in self._approach_foes[a])]
                    busy[q] = len(kept) == len(arriving) or (
                        bool(kept) and bool(np.isin(self._crossing_foes[ids[at[q]]], np.concatenate(kept)).any()))
        hit = at[busy]  # [h] positions in sel
        if len(hit):
            sel_hit = sel[hit]
            length = np.array([loc.lane(i).length if loc.internal[i] else 0.0 for i in sel_hit.tolist()])
            dist = np.where(loc.internal[sel_hit], length - loc.pos[sel_hit], loc.to_end[sel_hit])
            out[hit] = dist - safety.STOP_MARGIN_M
        return out

    def _add_crossings(self, act: Actuator, api, lane_rows: np.ndarray, edge_ids: np.ndarray) -> list[int]:
        """The crossings (`_crossing_of`) of the pairs (lane row, next edge id) [k] not known yet, read and kept
        (each pair once): the junction lane a vehicle on that lane enters towards that edge or, on a junction
        lane, the one after its inner waiting point (-1: none), with its foe lanes, its `_link_states` code and
        its junction."""
        cx, got = self._crossings, {}
        new, gives_new = [], []  # the foe rows and `_link_states` codes of the crossings read now
        keys = LinkTable.keys(lane_rows, edge_ids).tolist()
        once = LinkTable.once(lane_rows, edge_ids)
        lanes = act.lane_ids(lane_rows[once])
        for j, lane in zip(once.tolist(), lanes):
            key, nxt = keys[j], act.edge_name(int(edge_ids[j]))
            ahead = (cx.after_wait(lane) if lane.startswith(":") else cx.entered(lane, nxt) if nxt else "") if lane else ""
            if ahead:  # (its own lane is never its foe: a car queued at an inner waiting point waits for others)
                new.append(act.lane_rows([f for f in cx.foes(ahead) if f != lane]))
                gives_new.append(self._gives_way(lane, nxt, ahead))
                self._crossing_foes.append(new[-1])
                self._crossing_junction.append(self._junction_of(act, api, ahead))
            got[key] = len(self._crossing_foes) - 1 if ahead else -1
        self._crossing_of.add(lane_rows[once], edge_ids[once], np.array(list(got.values()), dtype=np.int64))
        if new:  # (appended: the crossings read before stay where they are)
            flat, first, sizes, gives = self._crossing_index
            added = np.fromiter(map(len, new), np.int64, len(new))
            self._crossing_index = (np.concatenate([flat, *new]), np.concatenate([first, len(flat) + np.cumsum(added) - added]),
                                    np.concatenate([sizes, added]), np.concatenate([gives, gives_new]))  # fmt: skip
            self._crossing_top = int(self._crossing_index[0].max(initial=0))
        return [got[key] for key in keys]

    def _gives_way(self, lane: str, next_edge: str, ahead: str) -> int:
        """Whether a vehicle at the end of `lane` (towards `next_edge`), about to enter junction lane `ahead`,
        gives way to arrivals on major links (`_link_states`' code: the state of its link there). On a
        normal lane whose way has an inner waiting point it does so at that point instead (never here)."""
        cx = self._crossings
        if lane.startswith(":"):
            return _STATE_ALWAYS if cx.wait_state(lane) in crossing.MINOR else _STATE_NEVER
        if cx.after_wait(ahead):
            return _STATE_NEVER
        return self._link_code(lane, next_edge, cx.entry_state(lane, next_edge), crossing.MINOR)

    def _link_code(self, lane: str, next_edge: str, static: str, states: frozenset[str]) -> int:
        """`_link_states`' code of the link from `lane` towards `next_edge` for the states `states`: its
        signal's character, or (no signal) whether its state `static` is one of them."""
        c = self.signals.link_char.get((lane, next_edge), -1) if lane in self.signals.signalled_lanes else -1
        return c if c >= 0 else _STATE_ALWAYS if static in states else _STATE_NEVER

    def _junction_of(self, act: Actuator, api, internal: str) -> int:
        """The junction of the junction lane `internal`, as an index into `_junction_feeders`: its lanes into the
        junction as lane rows, read once per junction (none where SUMO does not say: no arrivals are looked for)."""
        junction = crossing.junction_of(internal)
        got = self._junction_index.get(junction)
        if got is None:
            try:
                edges = api.junction.getIncomingEdges(junction)
                lanes = [f"{e}_{i}" for e in edges for i in range(int(api.edge.getLaneNumber(e)))]
            except self._traci_errors():
                lanes = []
            got = self._junction_index[junction] = len(self._junction_feeders)
            self._junction_feeders.append(act.lane_rows(lanes))
        return got

    def _arriving(self, act: Actuator, loc, frame, rows: np.ndarray, lanes: list[np.ndarray]) -> list[tuple[int, bool]]:
        """The approaches (`_approach_path`, `_approach_foes`) of the vehicles located by `loc` (at `rows` [m] of
        `frame`) on `lanes` (lane rows, a few arrays) that arrive on a major link within
        `safety.YIELD_HORIZON_S`, faster than `safety.FOE_MOVING_MPS`, each with whether the vehicle can still
        stop comfortably before its lane's end (a vehicle that can waits by the crossing rule where its
        junction lane has a foe taken)."""
        t, slot, speed = self.table, frame.slot[rows], frame.speed[rows]
        on = np.zeros(max(int(loc.lane_row.max(initial=0)), *(int(x.max(initial=0)) for x in lanes)) + 1, dtype=bool)
        for x in lanes:
            on[x] = True
        on[0] = False
        cand = np.flatnonzero(on[loc.lane_row] & loc.present & (speed > safety.FOE_MOVING_MPS)
                              & (loc.to_end < speed * safety.YIELD_HORIZON_S))  # fmt: skip
        if not len(cand):
            return []
        cx = self._crossings
        lane_row, next_edge = loc.lane_row[cand], act.next_edge_ids_at(loc.row[cand])  # [c]
        ids = self._approach_of.get(lane_row, next_edge, -1)  # [c]
        miss = np.flatnonzero(ids < 0)
        if len(miss):  # met for the first time (each pair once)
            once = miss[LinkTable.once(lane_row[miss], next_edge[miss])]
            for j, lane in zip(once.tolist(), act.lane_ids(lane_row[once])):
                nxt = act.edge_name(int(next_edge[j]))
                path = cx.path(lane, nxt) if nxt else ()
                self._approach_path.append(act.lane_rows(list(path)))
                self._approach_foes.append(frozenset(act.lane_rows(list(cx.foes(path[0]))).tolist()) if path else frozenset())
                self._approach_major.append(self._link_code(lane, nxt, cx.entry_state(lane, nxt), crossing.MAJOR) if path
                                            else _STATE_NEVER)  # fmt: skip
            self._approach_of.add(lane_row[once], next_edge[once], len(self._approach_path) - len(once) + np.arange(len(once)))
            ids[miss] = self._approach_of.get(lane_row[miss], next_edge[miss], -1)
        codes = np.fromiter(map(self._approach_major.__getitem__, ids.tolist()), np.int64, len(ids))  # (not the whole list)
        major = _link_states(codes, frame.signal_chars, _HAS_WAY)
        cand, ids = cand[major], ids[major]
        s, d = slot[cand], t.decel[slot[cand]]
        calm = safety.safe_speed(loc.to_end[cand] - safety.STOP_MARGIN_M, np.zeros(len(cand)), d, t.tau[s]) \
            >= speed[cand] - d * self.dt  # fmt: skip
        return list(dict.fromkeys(zip(ids.tolist(), calm.tolist())))

    def _own_signals(self, act: Actuator, frame, survey: _Survey) -> np.ndarray:
        """`SceneTensors.agent_signal` [A] of the frame's vehicles: each surveyed one's own stop line,
        from the lane and route index its survey found (the link `observe.read_own_signals` asks SUMO
        for, with no calls); OWN_SIGNAL_UNKNOWN for the others (SUMO's, or gone)."""
        out = np.full(frame.num_vehicles, OWN_SIGNAL_UNKNOWN, dtype=np.int64)
        here, vids, rows = survey.present()
        loc = survey.loc
        out[rows] = self.signals.own_rows(act.lane_ids(loc.lane_row[here]), act.next_edges_at(loc.row[here]))
        return out

    def _route_points(self, act: Actuator, frame, survey: _Survey) -> tuple[np.ndarray, np.ndarray]:
        """`SceneTensors.agent_route` [A, R, 2] and its validity [A, R] of the frame's vehicles: each
        surveyed one's route ahead, from the lane, position and route index its survey found (what
        `route.route_points` asks SUMO for, with no calls); no points for the others (SUMO's, or gone)."""
        loc = survey.loc
        here, vids, rows = survey.present()
        rows_here = loc.lane_row[here]
        got = self.routes.points(vids, act.lane_ids(rows_here), loc.pos[here], act.routes_at(loc.row[here]),
                                 loc.route_index[here], lane_keys=rows_here)  # fmt: skip
        if len(rows) == frame.num_vehicles:  # every vehicle (rows are in order): the points as they are
            return got
        xy = np.zeros((frame.num_vehicles, NUM_ROUTE_POINTS, 2), dtype=np.float32)
        valid = np.zeros((frame.num_vehicles, NUM_ROUTE_POINTS), dtype=bool)
        xy[rows], valid[rows] = got
        return xy, valid

    def _hand_back_rows(self, act: Actuator, taken: set, frame, rows, cause: str) -> None:
        """Hand the vehicles at frame `rows` back to SUMO for this step and log why."""
        rows = np.asarray(rows, dtype=np.int64)
        vids = pick(frame.ids, rows)
        self.events.add("handback", cause, frame.time_s, vids, frame.xy[rows])
        for vid in vids:
            self._hand_back(act, taken, vid)

    def _hand_back(self, act: Actuator, taken: set, vid: str) -> None:
        if vid in taken:
            taken.discard(vid)
            try:
                act.release(vid)
            except self._traci_errors():
                pass  # the vehicle has just left: nothing to hand back

    @staticmethod
    def _connection_errors():
        import traci

        return (traci.FatalTraCIError, ConnectionError, BrokenPipeError)

    @staticmethod
    def _traci_errors():
        import libsumo
        import traci

        return (libsumo.TraCIException, traci.TraCIException)

    # ---- the summary -------------------------------------------------------------------------
    def summary(self, wall_s: float) -> dict:
        st = self.stats
        steps = max(st.steps, 1)
        sim_time = st.steps * self.dt
        tt = st.travel_times
        return {
            "scenario": str(self.scenario.config),
            "policy": self.policy.name,
            "checkpoint": self.policy.checkpoint,
            "sampling_steps": self.policy.sampling_steps,
            "start_noise_scale": self.policy.start_noise_scale,
            "learned": self.selector.kind + (f":{self.selector.value}" if self.selector.value else ""),
            "seed": self.cfg.seed,
            "step_length_s": self.dt,
            "scenario_step_length_s": self.scenario.step_length_s,
            "replan_every": self.cfg.replan_every,
            "track_s": self.cfg.track_s,
            "candidates": self.candidates,
            "move_off": self.cfg.move_off and self.cfg.safety,
            "steps": st.steps,
            "sim_time_s": round(sim_time, 6),
            "wall_s": round(wall_s, 3),
            "interrupted": self.interrupted,
            "vehicles": {
                "seen": len(st.seen),
                "learned": len(st.learned),
                "arrived": st.arrived,
                "released_at_route_end": st.released_at_route_end,
            },
            "learned_vehicle_steps": st.learned_vehicle_steps,
            "vehicle_km": round(st.vehicle_m / 1000.0, 6),
            "events": {
                "collisions": st.collisions,
                "teleports": st.teleports,
                "emergency_brakes": st.emergency_brakes,
                "handbacks": dict(sorted(st.handbacks.items())),
                "interventions": dict(sorted(st.interventions.items())),
                "moves": {"along": st.moves["along"], "xy": st.moves["xy"]},
            },
            "traffic": {
                "mean_speed_mps": round(st.speed_sum / st.vehicle_steps, 6) if st.vehicle_steps else None,
                "mean_travel_time_s": round(float(np.mean(tt)), 6) if tt else None,
                "throughput_veh_per_h": round(st.arrived / (sim_time / 3600.0), 6) if sim_time else None,
            },
            "timing_ms_per_step": {
                **{p: round(1000.0 * st.phase_s[p] / steps, 4) for p in PHASES},
                "monitor": round(1000.0 * st.monitor_s / steps, 4),
            },
        }
