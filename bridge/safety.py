"""The safety layer between a plan and its write-back (on by default; `--no-safety` turns it off).

Each learned vehicle's planned step is checked, vectorised over vehicles:
- leader: the planned speed must not exceed the Krauss safe speed for the gap SUMO reports to the
  leader (`getLeader`: front bumper + minGap to the leader's back), so the gap never falls below
  the vehicle type's `minGap`;
- signals: a red stop line ahead (`getNextTLS`) is a standing obstacle; a yellow one too when the
  vehicle can still stop comfortably;
- right of way: where SUMO says the vehicle must yield to a foe approaching the same junction
  (`getJunctionFoes`) and the foe reaches the conflict point within a few seconds, the conflict
  point is a standing obstacle (moved vehicles ignore junction priority otherwise); so is a conflict
  point that a foe already occupies, whoever has priority; and a moving vehicle whose lane ends in a
  minor link (a permissive green, a side street) stops before it while SUMO says it is closed;
- direction: no step backwards along the current heading (SUMO would place the vehicle behind
  itself on its route, into its follower);
- physical limits: speed within [0, the type's maxSpeed], acceleration within the type's `accel`,
  braking within its `emergencyDecel`;
- speed limits: no faster than the lane's limit times the vehicle's `speedFactor`, as SUMO's drivers,
  braking ahead of a slower next edge on the route (`allowed_speed`);
- junctions: near a junction the plan may not exceed the speed SUMO's own driver would take there
  (`getSpeedWithoutTraCI`, which weighs links, foes and right of way) by more than a margin while
  that driver drives on, nor at all where it brakes or waits. That driver is computed with the last
  speed command as its top speed, so for a vehicle the command holds standing, SUMO's link at the
  lane's end says whether it may move off (`getNextLinks`' isOpen; see `read_surroundings`);
- lane changes: a lane change SUMO's own gap check refuses (`couldChangeLane`) is not made;
- boxes: a step whose box would come within `BOX_MARGIN_M` of another vehicle's box (or overlap it)
  is shortened to half, else the vehicle waits where it is for the step.
A violating step is corrected by clamping the longitudinal advance (a box conflict: by shortening
or holding the move), and every correction is counted by cause.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence

import numba
import numpy as np

from bridge.convert import unit_heading
from model.metrics import OVERLAP_EPS_M

# cause codes of a guarded step
OK, LEADER, SIGNAL, ACCEL, DECEL, SPEED, JUNCTION = 0, 1, 2, 3, 4, 5, 6
CAUSES = {LEADER: "leader_gap", SIGNAL: "red_light", ACCEL: "accel_limit", DECEL: "decel_limit",
          SPEED: "speed_limit", JUNCTION: "junction_priority"}  # fmt: skip
JUNCTION_MARGIN_MPS = 1.0  # near a junction the plan may exceed SUMO's own driver's speed by this much
STOP_MARGIN_M = 0.5  # stop this far before a red stop line
TOLERANCE_MPS = 0.05  # a plan within this of a limit passes (0.5 m/s^2 over a 0.1 s step)
REVERSE_TOLERANCE_M = 0.01  # a backward component above this (per step) counts as an intervention
JUNCTION_LOOKAHEAD_M = 60.0  # look for junction foes this far ahead
YIELD_HORIZON_S = 6.0  # yield to a foe with right of way that reaches the conflict point within this
FOE_MOVING_MPS = 1.0  # a foe slower than this is standing, not arriving
MOVING_MPS = 0.1  # near a junction, a vehicle slower than this goes on only where SUMO's driver moves off
LOOKAHEAD_S = 6.0  # junction look-ahead: this many seconds at the current speed (at least 30 m)
RED = "rRu"  # SUMO's signal state characters that mean stop: red ('r', 'R') and red-yellow ('u')
NO_SIGNAL_WITHIN = "-"  # `read_surroundings`' signal_at_end: no stop line on the route close enough to slow
LEADER_SLACK_M = 1.0  # the leader search reaches this far beyond the longest gap that can still bind
# every box is grown by this on each side in the overlap check: where SUMO places a vehicle after a
# speed command on a curved junction lane differs from the plan's point by ~0.1-0.2 m (measured: the
# exact check let creeping junction collisions through)
BOX_MARGIN_M = 0.3
CLOSE_KEEP_M = 0.05  # two boxes within the margin already keep this gap, or part towards it ...
CLOSE_PART_M = 0.005  # ... by at least this much a step (m)
HOLD_FRACTIONS = (0.5, 0.0)  # a move that would come too close is shortened to these parts, in turn
MOVE_OFF_BELOW_MPS = 0.5  # `move_off`: a vehicle slower than this stands ...
MOVE_OFF_FREE_MPS = 3.0  # ... and is free to go where nothing ahead would keep it below this
JUNCTION_CLEAR_MPS = 3.0  # `move_off`: on a junction's internal lane a vehicle slower than this is started


# The module's compiled loops (numba) do the arithmetic of the numpy calls they replaced in the same order,
# so they give the same bits. numba caches them beside this file and compiles them again when it changes;
# a constant of another module is passed in.
def _f64(a: np.ndarray) -> np.ndarray:
    """`a` as a C-ordered float64 array (no copy where it is one): each compiled loop is compiled once, for
    that layout."""
    return np.ascontiguousarray(a, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class Surroundings:
    """What the guard needs to know ahead of each vehicle (arrays [n]).

    Attributes:
        leader_gap: m, gap beyond minGap to the leader's back (inf: no leader in range).
        leader_speed: m/s (0 where there is no leader).
        stop_dist: m, distance to the next signal's stop line that must be respected (inf: none).
        sumo_speed: m/s, the speed SUMO's own driver would take near a junction (inf: not asked).
        held: bool, our last speed command holds the vehicle standing near a junction, so `sumo_speed`
            (0) is only that command back: `let_go` asks SUMO's link whether it may move off.
        yield_dist: m, distance to the point before which the vehicle must wait for right of way: a
            junction's conflict point with a foe that has it, or a closed minor link (inf: none).
    """

    leader_gap: np.ndarray
    leader_speed: np.ndarray
    stop_dist: np.ndarray
    sumo_speed: np.ndarray | None = None
    held: np.ndarray | None = None
    yield_dist: np.ndarray | None = None

    def subset(self, idx: np.ndarray) -> Surroundings:
        """The rows `idx` [m] (positions into these arrays; all of them in order: this one itself)."""
        if every_row(idx, len(self.leader_gap)):
            return self
        return Surroundings(self.leader_gap[idx], self.leader_speed[idx], self.stop_dist[idx],
                            None if self.sumo_speed is None else self.sumo_speed[idx],
                            None if self.held is None else self.held[idx],
                            None if self.yield_dist is None else self.yield_dist[idx])  # fmt: skip

    @staticmethod
    def nothing(n: int) -> Surroundings:
        """No leader, no stop line, nothing to yield to, SUMO's driver not asked, for n vehicles."""
        return Surroundings(np.full(n, np.inf), np.zeros(n), np.full(n, np.inf), np.full(n, np.inf), np.zeros(n, bool),
                            np.full(n, np.inf))  # fmt: skip


_RED_STATES = frozenset(RED)  # (one character each: "" -- not known -- and NO_SIGNAL_WITHIN are not among them)
_YELLOW_STATES = frozenset("yY")
_NO_SIGNAL = frozenset(NO_SIGNAL_WITHIN)
_MINOR_LIGHTS = frozenset("go")  # a light's states of a link that gives way


def _states_in(states: Sequence[str], of: frozenset[str]) -> np.ndarray:
    """[k] bool: whether each of `states` [k] (signal state characters) is one of `of`."""
    return np.fromiter(map(of.__contains__, states), bool, len(states))


def read_surroundings(v, ids: list[str], speed_of: Callable[[Sequence[str]], np.ndarray], speed: np.ndarray,
                      decel: np.ndarray, to_lane_end: np.ndarray, top_speed: np.ndarray, tau: np.ndarray,
                      signal_at_end: Callable[[np.ndarray, np.ndarray], list[str]] | None = None, *,
                      min_gap: np.ndarray, longest: float, free_ahead: np.ndarray | None = None,
                      mate_gap: np.ndarray | None = None, mate_speed: np.ndarray | None = None,
                      commanded: np.ndarray | None = None, dawdle: np.ndarray | None = None,
                      minor_at_end: Callable[[np.ndarray], np.ndarray] | None = None,
                      crossing_wait: Callable[[np.ndarray], np.ndarray] | None = None, dt: float = 0.1) -> Surroundings:  # fmt: skip
    """One getLeader per vehicle, looking as far as a leader could slow it (a standing one: as far as
    `move_off` reads whether it may go); SUMO's junction speed for
    those near the end of their lane; the junction's foes and signal for those that could reach its
    stop line too fast to stop. `v` is SUMO's vehicle domain (`api.vehicle`, or the
    `bridge.session.VehicleCalls` of it). `speed_of(ids)` gives the speeds [k] (m/s) of the vehicles
    with these ids (0 where unknown): those of the frame, as read this step.

    `to_lane_end` [n] (m) is the distance to the end of the current lane; a junction can only be
    reached within the look-ahead when that is short. `top_speed` [n] (m/s), with the Krauss `tau`
    [n] (s), is the fastest speed the guard lets each vehicle drive this step: a stop
    line beyond `stopping_gap(top_speed)` cannot slow it (every conflict point and stop line lies at
    or beyond the lane's end), so its foes and signal are not asked. `signal_at_end(rows)`
    gives, for the vehicles at `rows` [k], the state character of the signal link at the end of each
    one's lane on its route, known from the frame ("" where there is none: SUMO's `getNextTLS` is
    asked, ~9 us a call). `min_gap` [n] (m): the vehicle types' minGap (SUMO's leader gaps exclude it,
    its look-ahead does not); `longest` (m): the longest vehicle in the simulation.

    `free_ahead` [n] (m, `free_ahead` below; None: not known, every vehicle asks SUMO): SUMO's leader
    search returns the next vehicle on the lane whenever there is one, however far, and searches past
    the lane's end only when there is none. So a vehicle whose every lane-mate ahead is too far to
    bind, or that has none and is too far from its lane's end for anything past it to bind, is not
    asked: whatever SUMO would report cannot slow it. `mate_gap` [n] (m; NaN, or None for all: not known)
    is SUMO's leader gap to the next vehicle along the lane, where `free_ahead`'s `mate` knows it, and
    `mate_speed` [n] (m/s) that one's speed: those vehicles are not asked either (SUMO would answer with
    that vehicle, at that gap to the bit: checked on the bundled networks and the bench's grid).

    `commanded` [n] (m/s; NaN, or None for all: not commanded since taken) is the last `setSpeed` sent
    to each vehicle, `dawdle` [n] (m/s; None: 0) how far below it SUMO's driver may drop a step by its
    own imperfection (sigma x accel x dt). SUMO's driver is computed with that command as its top speed:
    `getSpeedWithoutTraCI` never exceeds it (measured on the grid: a car held at 0 at a red light read
    0 through the whole green that followed, with no leader and no foe; commanded 10 m/s from
    standing, it read 0.25, then 9.9). So it tells only whether that driver would go slower than the
    command. Where it would not, beyond its dawdling, the driver goes on at least at the command
    (`sumo_speed` is the command). Where the command holds the vehicle (nearly) standing, that says
    nothing about moving off: those are marked `held`, for `let_go`.

    `minor_at_end(rows)` [k] bool (None: not checked): for the vehicles at `rows`, whose lane's end shows no
    light known from `signal_at_end`, whether the link there towards the route's next edge is a minor
    one (it must yield: an unsignalised link without priority); at a light, a permissive green 'g' or a
    blinking 'o' is one. The last command also switches off right
    of way in SUMO's driver (speed mode 0), and `getJunctionFoes` does not report every foe (measured
    on the arterial: a car on a side street approached its closed minor link at 13 m/s, SUMO's driver
    kept 12.9 and reported no foe, and it hit the main road's car on the junction). So a moving vehicle
    that can reach such a link asks it (`getNextLinks`' isOpen, ~22 us a call) and, where it is
    closed and the vehicle can still stop braking at its comfortable deceleration over the step `dt`
    (s), stops before it. Standing vehicles are `held` and ask their link in `let_go`.

    `crossing_wait(rows)` [k] m (None: not checked): for the vehicles at `rows` near a junction, the
    distance to the point before which each must wait because another vehicle is on a junction lane
    crossing or merging with the one it enters next (`bridge.crossing`; inf: none). A vehicle that can
    still stop there, as at a closed minor link, does.
    """
    n = len(ids)
    gap = np.full(n, np.inf)
    lspeed = np.zeros(n)
    stop = np.full(n, np.inf)
    yld = np.full(n, np.inf)
    sumo_speed = np.full(n, np.inf)
    # whose leader SUMO is asked for and how far each search looks, which vehicles are near a junction, and
    # how far ahead a stop line (or conflict point) can still slow each (`_reach`)
    free = np.zeros(n) if free_ahead is None else _f64(free_ahead)
    ask, look, near, binds = _reach(_f64(speed), _f64(top_speed), _f64(decel), _f64(tau), _f64(min_gap),
                                    _f64(to_lane_end), float(longest), free, free_ahead is not None)  # fmt: skip
    if mate_gap is not None:  # the leaders known from the lane-mates, as SUMO's search would report them
        mate = ask & ~np.isnan(mate_gap)  # [n]
        gap[mate], lspeed[mate] = mate_gap[mate], mate_speed[mate]
        ask &= ~mate
    ask = np.flatnonzero(ask)  # [k]
    found = list(map(v.getLeader, pick(ids, ask), look[ask].tolist()))  # (leader id, gap), or ("", -1) / None
    if len(found):
        if None in found:  # libsumo's wrapper and TraCI say None where the compiled call says ("", -1)
            found = [f or ("", -1.0) for f in found]
        leader, leader_gap = zip(*found)
        hit = np.fromiter(map(bool, leader), bool, len(found))  # [k] a leader in range
        gap[ask[hit]] = np.asarray(leader_gap, dtype=np.float64)[hit]
        lspeed[ask[hit]] = speed_of(pick(leader, np.flatnonzero(hit)))
    # near a junction, also SUMO's own driver's speed for this vehicle (right of way, foes, links)
    sumo_speed[near] = np.fromiter(map(v.getSpeedWithoutTraCI, pick(ids, np.flatnonzero(near))), np.float64,
                                   int(near.sum()))  # fmt: skip
    if commanded is not None:  # (see the docstring: SUMO's answer is capped by our own command)
        slack = TOLERANCE_MPS + (0.0 if dawdle is None else dawdle)
        capped = near & (sumo_speed >= commanded - slack)  # [n] (NaN commanded: False, SUMO's own answer)
        sumo_speed[capped] = np.maximum(sumo_speed[capped], commanded[capped])
        held = capped & (commanded < MOVING_MPS)  # [n] the command holds them standing
    else:
        held = np.zeros(n, dtype=bool)
    # a stop line (or conflict point) further ahead than `binds` [n] m plus the stop margin cannot slow it
    binding = near & (to_lane_end - STOP_MARGIN_M <= binds)
    rows = np.flatnonzero(binding)  # [k]
    known = signal_at_end(rows, binds[rows] + STOP_MARGIN_M) if signal_at_end is not None else [""] * len(rows)
    # at a red stop line at its lane's end the vehicle stops before every conflict point of the junction
    # (they lie beyond it): its foes are not asked
    asking = rows[~_states_in(known, _RED_STATES)]  # [k']
    foes = list(map(v.getJunctionFoes, pick(ids, asking), itertools.repeat(JUNCTION_LOOKAHEAD_M)))
    per = np.fromiter(map(len, foes), np.int64, len(foes))  # [k'] foes of each
    if per.any():  # one row per (vehicle, foe) pair
        pairs = list(itertools.chain(*foes))
        foe_id, ego_dist, foe_dist, _ego_exit, foe_exit, _el, _fl, ego_yields, _foe_yields = zip(*pairs)
        ego_dist, foe_dist, foe_exit = (np.asarray(c, dtype=np.float64) for c in (ego_dist, foe_dist, foe_exit))
        foe_speed = np.asarray(speed_of(foe_id), dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):  # (a standing foe's time to arrive is not used)
            # a foe that stands (at its own red light, say) is not arriving: yielding to it deadlocks
            soon = foe_dist / foe_speed < YIELD_HORIZON_S
            arriving = np.asarray(ego_yields, dtype=bool) & (foe_speed > FOE_MOVING_MPS) & soon
        occupying = (foe_dist <= 0.0) & (0.0 < foe_exit)  # in the conflict area already, priority or not
        hit = (ego_dist > 0.0) & (arriving | occupying)
        np.minimum.at(yld, np.repeat(asking, per)[hit], ego_dist[hit] - STOP_MARGIN_M)
    # the next signal of each that may have one: the one at the lane's end where the frame knows it, else
    # SUMO's `getNextTLS` (none: SUMO knows no light ahead)
    lens = np.fromiter(map(len, known), np.int64, len(known))  # [k] (0: not known)
    lit = (lens == 1) & ~_states_in(known, _NO_SIGNAL)  # [k] the light at the lane's end known
    at = np.flatnonzero(lit)  # [k1] positions in rows
    state, dist = [known[a] for a in at.tolist()], to_lane_end[rows[at]].tolist()
    nxt = [(a, t[0]) for a in np.flatnonzero(lens == 0).tolist() if (t := v.getNextTLS(ids[rows[a]]))]
    if nxt:  # (SUMO asked where nothing is known; each row is met once, so the order does not matter)
        at = np.concatenate([at, np.array([a for a, _t in nxt], dtype=np.int64)])
        state += [t[3] for _a, t in nxt]
        dist += [t[2] for _a, t in nxt]
    if len(at):
        r = rows[at]
        dist = np.asarray(dist, dtype=np.float64)
        red, yellow = _states_in(state, _RED_STATES), _states_in(state, _YELLOW_STATES)
        sp, dec = np.asarray(speed, dtype=np.float64)[r], np.asarray(decel, dtype=np.float64)[r]
        hit = red | (yellow & (sp**2 / (2.0 * dec) < dist - STOP_MARGIN_M))
        stop[r[hit]] = np.minimum(stop[r[hit]], dist[hit] - STOP_MARGIN_M)
    if minor_at_end is not None and len(rows):
        # right of way at a minor link: a moving vehicle on a normal lane yields where its link is closed, if it
        # can still stop braking at its comfortable deceleration, with its reaction time; a link that closes
        # later is passed, as SUMO's drivers do (braking harder counted as emergency brakes)
        sp, dist = np.asarray(speed)[rows], to_lane_end[rows] - STOP_MARGIN_M  # [k] m/s, m
        calm = safe_speed(dist, np.zeros(len(rows)), decel[rows], tau[rows]) >= sp - decel[rows] * dt
        at = np.flatnonzero((sp >= MOVING_MPS) & (to_lane_end[rows] > 0.0) & calm)  # [k'] positions in rows
        # the light at the lane's end is known already (`known`); the other links are minor_at_end's
        light = lit[at]
        minor = _states_in([known[a] for a in at.tolist()], _MINOR_LIGHTS)  # [k']
        if (~light).any():
            minor[~light] = minor_at_end(rows[at[~light]])
        at = at[minor]
        if len(at):
            closed = np.fromiter((bool(links) and not links[0][2] for links in map(v.getNextLinks, pick(ids, rows[at]))),
                                 bool, len(at))  # fmt: skip
            hit = rows[at[closed]]
            yld[hit] = np.minimum(yld[hit], dist[at[closed]])
    if crossing_wait is not None and len(rows):
        wait = crossing_wait(rows)  # [k] m
        at = np.flatnonzero(np.isfinite(wait))
        if len(at):
            r = rows[at]
            sp = np.asarray(speed)[r]
            calm = safe_speed(wait[at], np.zeros(len(at)), decel[r], tau[r]) >= sp - decel[r] * dt
            yld[r[calm]] = np.minimum(yld[r[calm]], wait[at[calm]])
    return Surroundings(gap, lspeed, stop, sumo_speed, held, yld)


@numba.njit(cache=True, error_model="numpy")
def _stopping_gap(v: float, decel: float, tau: float) -> float:
    """`stopping_gap` of one vehicle (the same operations in the same order)."""
    return v * (v + 2.0 * decel * tau) / (2.0 * decel)


@numba.njit(cache=True, error_model="numpy")
def _moving_off_gap(decel: float, tau: float) -> float:
    """The gap (m) behind a standing leader at which the Krauss safe speed (`safe_speed`) is MOVE_OFF_FREE_MPS:
    `move_off` lets a standing vehicle go behind a leader at least this far."""
    return MOVE_OFF_FREE_MPS * MOVE_OFF_FREE_MPS / (2.0 * decel) + MOVE_OFF_FREE_MPS * tau


@numba.njit(cache=True, error_model="numpy")
def _reach(speed, top_speed, decel, tau, min_gap, to_lane_end, longest, free_ahead, has_free) -> tuple[np.ndarray, ...]:  # fmt: skip
    """`read_surroundings`' reach of each vehicle [n] (see there; `has_free`: `free_ahead` is known): whether
    SUMO is asked for its leader, how far that search looks (m), whether it is near a junction, and
    `binds` (m). One loop, the same bits as the numpy calls it replaced."""
    n = len(speed)
    ask, look, near, binds = np.ones(n, np.bool_), np.empty(n), np.zeros(n, np.bool_), np.empty(n)
    for i in range(n):
        reach = _maximum(30.0, LOOKAHEAD_S * speed[i])  # m
        # SUMO's leader search costs more the further it looks (across junctions, into the next lanes): it
        # looks only as far as a leader could still slow the vehicle below `top_speed` (every leader
        # nearer than that is found; the search may report one further, which cannot bind)
        gap = _stopping_gap(top_speed[i] + TOLERANCE_MPS, decel[i], tau[i])
        far = gap + min_gap[i] + LEADER_SLACK_M
        end = to_lane_end[i]
        # standing (on a junction's lane: slower than `move_off` starts it there): as far as `move_off`
        # reads whether it may go
        if speed[i] < (MOVE_OFF_BELOW_MPS if end > 0.0 else JUNCTION_CLEAR_MPS):
            far = _maximum(far, _moving_off_gap(decel[i], tau[i]) + min_gap[i] + LEADER_SLACK_M)
        # a leader whose front has left the lane while its back is still on it is found only by a search
        # past the lane's end (measured: missed otherwise); on a junction (to_lane_end 0) as far as before
        past_end = end - longest < far
        if has_free:  # (a lane-mate's gap is at least `free_ahead` - min_gap; binding ones are below look - min_gap)
            f = free_ahead[i]  # (on a junction's lane: inf where nothing is known, none ahead on it or not)
            clear = (not past_end) if np.isinf(f) else f > far
            ask[i] = not (clear if end > 0.0 else (not np.isinf(f)) and f > far)
        if end > 0.0:
            look[i] = _maximum(far, end + LEADER_SLACK_M) if past_end else far
        else:
            look[i] = reach
        near[i] = end <= _maximum(reach, JUNCTION_LOOKAHEAD_M)
        binds[i] = gap + 1.0
    return ask, look, near, binds


def let_go(v, ids: list[str], env: Surroundings, speed_plan: np.ndarray,
           signal_at_end: Callable[[np.ndarray], list[str]] | None = None,
           on_junction: np.ndarray | None = None) -> None:  # fmt: skip
    """For the `held` vehicles [n] whose plan moves them off (`speed_plan` [n] m/s beyond the tolerance),
    ask SUMO's link at the end of the lane (`getNextLinks`' isOpen: the signal, right of way and foes,
    for this vehicle): where it is open, SUMO's driver would move off, and the junction limit is lifted
    (`sumo_speed` inf, in place); closed, the vehicle stays held. Asked only here, after the plan:
    most held vehicles plan to stand (measured at 500 vehicles: asking every held one each step made
    the read 1.6 ms slower). `signal_at_end(rows)` (as `read_surroundings`' argument, for the vehicles
    at `rows` [k]): where the link at the end of a vehicle's lane is known to show red, it is closed
    without asking (SUMO's link is closed at red for drivers that do not drive after red, SUMO's
    default; measured at 500 vehicles replanning every 5 steps: 75 % of the links asked, at ~22 us a
    call).

    `on_junction` [n] bool (None: none is): the vehicles on a junction's internal lane. They are let go
    without asking: `getNextLinks` lists only links from normal lanes, so its first link is the next
    junction's, and a car standing inside one junction waited for the light of the next (measured on the
    bench's 500-vehicle grid, every 5 steps, 300 steps: 10 cars held so on junction lanes for 1,462 steps,
    one of them 263 steps, 194 m short of the red light that held it). Inside the junction the layer's own
    rules hold them where they must wait: its foes (`getJunctionFoes`), the crossing rule at an inner
    waiting point, the leader and the box check."""
    if env.held is None:
        return
    # (one let go already, by the choice among the model's samples, is not asked again)
    ask = env.held & (speed_plan > TOLERANCE_MPS) & (env.sumo_speed < np.inf)  # [n]
    if on_junction is not None:
        env.sumo_speed[ask & on_junction] = np.inf
        ask &= ~on_junction
    ask = np.flatnonzero(ask)  # [k]
    if len(ask) and signal_at_end is not None:
        ask = ask[~_states_in(signal_at_end(ask), _RED_STATES)]
    if len(ask):
        opened = np.fromiter((not links or bool(links[0][2]) for links in map(v.getNextLinks, pick(ids, ask))),
                             bool, len(ask))  # fmt: skip
        env.sumo_speed[ask[opened]] = np.inf


def free_ahead(lane: np.ndarray, pos: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For vehicles on lanes `lane` [N] (ids, 0: on none) at `pos` [N] (m, front bumper on the lane), with
    lengths `length` [N] (m): the distance `free` [N] (m) from each front to the nearest back of any other
    vehicle on its lane at the same position or ahead (inf: none; -inf for vehicles level with another,
    whose order on the lane is SUMO's to decide, and off lanes), and `mate` [N] i64, the vehicle whose
    back that is where it is also the next one along the lane, level with no other (-1 elsewhere): that
    one is SUMO's leader of this vehicle, however far (`getLeader` answers with the next vehicle on the
    lane whenever there is one), at the gap `free - minGap`. One sort by lane and position, then one
    walk from each lane's far end (a compiled loop: 9-19 us on 100 recorded steps of the bench's
    500-vehicle grid, against 106 for the numpy calls it replaced, which offset each lane's backs by a
    multiple of its id and so could miss the exact gap by ~1e-11 m)."""
    return _free_ahead(np.ascontiguousarray(lane, dtype=np.int64), _f64(pos), _f64(length))


@numba.njit(cache=True, error_model="numpy")
def _by_lane_and_position(lane: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The order [N] of the vehicles by lane (ids >= 0), then by position (`np.lexsort((pos, lane))`, ties in
    index order): a stable sort by lane, then each lane's few vehicles sorted by insertion (a stable merge
    sort where a lane holds many). Its cost grows with the vehicles, not with the lanes: a counting sort over
    the lane ids took 243 us a step on the bench's 32x32 grid (27,152 lanes), against 49 on its 10x10."""
    n = len(lane)
    order = np.argsort(lane, kind="mergesort")
    lo = 0
    while lo < n:
        hi = lo + 1
        while hi < n and lane[order[hi]] == lane[order[lo]]:
            hi += 1
        if hi - lo > 32:
            group = order[lo:hi].copy()
            order[lo:hi] = group[np.argsort(pos[group], kind="mergesort")]
        else:
            for m in range(lo + 1, hi):
                a, q = order[m], m
                while q > lo and pos[order[q - 1]] > pos[a]:
                    order[q] = order[q - 1]
                    q -= 1
                order[q] = a
        lo = hi
    return order


@numba.njit(cache=True, error_model="numpy")
def _free_ahead(lane: np.ndarray, pos: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`free_ahead`'s loop (see there)."""
    n = len(lane)
    out, mate = np.full(n, -np.inf), np.full(n, -1, np.int64)
    order = _by_lane_and_position(lane, pos)
    nearest, who = np.inf, -1  # the nearest back ahead on the lane walked, from its far end, and whose it is
    next_level = False  # the vehicle walked before (the next one along the lane) is level with another
    for k in range(n - 1, -1, -1):
        a = order[k]
        after = k + 1 < n and lane[order[k + 1]] == lane[a]  # the next in the order is on the same lane
        before = k > 0 and lane[order[k - 1]] == lane[a]
        if not after:
            nearest, who = np.inf, -1
        level = (after and pos[order[k + 1]] == pos[a]) or (before and pos[order[k - 1]] == pos[a])
        out[a] = -np.inf if level or lane[a] == 0 else nearest - pos[a]
        if after and not level and not next_level and lane[a] != 0 and who == order[k + 1]:
            mate[a] = who
        back = pos[a] - length[a]
        if back < nearest or back != back:  # (np.minimum's NaN)
            nearest, who = back, a
        next_level = level
    return out, mate


def free_past_end(free: np.ndarray, lane: np.ndarray, pos: np.ndarray, length: np.ndarray, lane_length: np.ndarray,
                  longest: float, ends) -> np.ndarray:  # fmt: skip
    """`free_ahead`'s `free` [N] (m) of the vehicles on lanes `lane` [N] (rows of `Actuator.lane_columns()`,
    0: on none; `lane_length` [R] m, of the normal lanes) at `pos` [N] (m, front bumper), of lengths `length` [N]
    (m), carried on past the lane's end where it is inf (no vehicle's back ahead
    on the lane): a lower bound on the distance to the nearest back along any way on (`ends`, the
    `bridge.crossing.LaneEnds` of every lane row in `lane`; `longest`: the longest vehicle, m).

    SUMO's leader search past a lane's end (`MSLane::getLeaderOnConsecutive`) finds a vehicle whose back is
    still on the lane, then the junction's vehicles on the foe lanes of the link it takes, then the
    rearmost vehicle of each lane on, the lane's last vehicle (its front or its back on it) until it has
    looked far enough. So where no vehicle's front is on an internal lane of the junction at the lane's end,
    none has its back there (its front on a lane just after that junction), and each lane after the
    junction has its rearmost back ahead of this one and is longer than `longest` (so that nothing beyond it
    reaches back onto it), every vehicle that search can find lies at least the rest of this lane plus the
    nearest of those further on (the junction's own lanes taken as 0 m). From a junction's internal lane the
    search goes on the same way, through the junction onto the lane the vehicle's way ends on: where no
    other vehicle is on that junction, by its front or its back, the bound is that lane's rearmost back.
    Elsewhere `free` stays."""
    return _free_past_end(_f64(free), np.ascontiguousarray(lane, dtype=np.int64), _f64(pos), _f64(length),
                          _f64(lane_length), float(longest), ends.junction,
                          ends.end_junction, ends.from_junction, ends.first, ends.count, ends.flat,
                          ends.junctions)  # fmt: skip


@numba.njit(cache=True, error_model="numpy")
def _free_past_end(free, lane, pos, length, lane_length, longest, junction, end_junction,
                   from_junction, first, count, flat, junctions) -> np.ndarray:  # fmt: skip
    """`free_past_end`'s loops (see there): how many vehicles' fronts each junction holds, which hold a back,
    and each lane's rearmost back, then each vehicle's way on."""
    n, rows = len(lane), len(junction)
    fronts = np.zeros(junctions, np.int64)
    backed = np.zeros(junctions, np.bool_)
    rear = np.full(rows, np.inf)  # [R] m, the rearmost back on each normal lane (-inf: not known)
    for a in range(n):
        r = lane[a]
        if r <= 0:
            continue
        if r >= rows:  # (a lane met since `ends` was read: nothing is known)
            return free.copy()
        if junction[r] >= 0:
            fronts[junction[r]] += 1
            continue
        back = pos[a] - length[a]
        rear[r] = min(rear[r], back) if back == back else -np.inf
        if from_junction[r] >= 0 and not back >= 0.0:  # its back still on the junction before the lane
            backed[from_junction[r]] = True
    out = free.copy()
    for a in range(n):
        r = lane[a]
        if r <= 0 or free[a] != np.inf:
            continue
        inside = junction[r] >= 0  # on one of the junction's own lanes: the only vehicle there?
        j = junction[r] if inside else end_junction[r]  # (-1 where no link or an unknown lane leads on)
        if j < 0 or count[r] == 0 or backed[j] or fronts[j] > (1 if inside else 0):
            continue
        clear = np.inf  # m past the lane's end (past the junction, from one of its own lanes)
        for k in range(first[r], first[r] + count[r]):
            s = flat[k]
            clear = min(clear, rear[s], lane_length[s] - longest)
        if clear > 0.0:
            out[a] = clear if inside else (lane_length[r] - pos[a]) + clear
    return out


def every_row(rows: np.ndarray, n: int) -> bool:
    """Whether `rows` [k] is every position 0 .. n - 1 in order (with every vehicle learned, most of the
    loop's selections are): told by its length, ends and order, 2.5 us at 500 vehicles against 7.5 for
    `np.array_equal` with an `arange`."""
    return len(rows) == n and (n == 0 or bool(rows[0] == 0 and rows[-1] == n - 1 and (rows[1:] > rows[:-1]).all()))


def pick(seq: Sequence, rows: np.ndarray) -> list:
    """The items of `seq` at `rows` [k] (positions into `seq`), a new list: a plain copy where `rows` is
    every position in order (`every_row`)."""
    if every_row(rows, len(seq)):
        return list(seq)
    return list(map(seq.__getitem__, rows.tolist()))


def stopping_gap(v: np.ndarray, decel: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The gap [n] (m) whose Krauss safe speed behind a standing obstacle is `v` [n] (m/s): the inverse
    of `safe_speed(gap, 0, ...)`; an obstacle further away cannot slow a vehicle driving at most `v`."""
    return v * (v + 2.0 * decel * tau) / (2.0 * decel)


def safe_speed(gap: np.ndarray, leader_speed: np.ndarray, decel: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Krauss safe speed [n] (m/s) for a gap [n] (m) to a leader driving at leader_speed [n] (m/s)."""
    bt = decel * tau
    g = np.maximum(gap, 0.0)
    return -bt + np.sqrt(bt * bt + leader_speed * leader_speed + 2.0 * decel * g)


def allowed_speed(limit: np.ndarray, next_limit: np.ndarray, to_end: np.ndarray, decel: np.ndarray,
                  speed_factor: np.ndarray) -> np.ndarray:  # fmt: skip
    """The fastest speed [n] (m/s) the traffic rules allow, as SUMO's drivers keep them: the speed limit
    of the current lane `limit` [n] (inf on a junction) and, braking at `decel` [n] over the `to_end`
    [n] m left of the lane, that of the route's next edge `next_limit` [n] (inf: none), each times
    the vehicle's own `speed_factor` [n]."""
    ahead = np.sqrt(next_limit * next_limit + 2.0 * decel * to_end)  # [n] (inf stays inf)
    return speed_factor * np.minimum(limit, ahead)


def guard_speed(
    speed_now: np.ndarray, speed_plan: np.ndarray, env: Surroundings, dt: float, *, accel: np.ndarray,
    decel: np.ndarray, emergency_decel: np.ndarray, max_speed: np.ndarray, tau: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The speed [n] each vehicle may drive this step, and the cause code [n] of any correction. The limits,
    in this order (the first that corrects a plan names the cause):
    - SPEED: the type's and the rules' `max_speed`; ACCEL: `accel` over the step;
    - LEADER: the Krauss safe speed behind the leader; SIGNAL: before a red stop line; JUNCTION: before a
      point to yield at (`yield_dist`);
    - JUNCTION: near a junction, never faster than SUMO's driver by more than JUNCTION_MARGIN_MPS, and not
      at all where that driver brakes or waits (a foe with priority, a blocked exit): with the margin
      there, learned vehicles crept into junctions at 1 m/s. Measured over 1,500 steps of the four bundled
      networks: SUMO collisions 17 -> 3, mean speeds lower (vehicles wait where SUMO's would);
    - DECEL: the physical floor, never braking harder than the type's `emergency_decel`.
    A plan beyond a limit by more than TOLERANCE_MPS is corrected and counted. The leader, the stop line
    and the junction hold a plan within the tolerance to the limit too, uncounted (at a stop line, a creep
    of a few mm a step adds up: measured, red-light crossings by 5 mm steps of standing cars). A compiled
    loop over the vehicles: 20-24 us on 100 recorded steps of the bench's 500-vehicle grid, against 160 for
    the numpy calls it replaced, with the same bits."""
    n = len(speed_plan)
    unused = np.zeros(n)
    yield_dist, sumo_speed = env.yield_dist, env.sumo_speed
    return _guard(
        _f64(speed_now), _f64(speed_plan), _f64(env.leader_gap), _f64(env.leader_speed), _f64(env.stop_dist),
        unused if yield_dist is None else _f64(yield_dist), yield_dist is not None,
        unused if sumo_speed is None else _f64(sumo_speed), sumo_speed is not None, float(dt),
        _f64(accel), _f64(decel), _f64(emergency_decel), _f64(max_speed), _f64(tau),
    )  # fmt: skip


@numba.njit(cache=True, error_model="numpy")
def _maximum(a: float, b: float) -> float:
    """`np.maximum` of two floats (NaN if either is)."""
    return a if a >= b or a != a else b


@numba.njit(cache=True, error_model="numpy")
def _safe_speed(gap: float, leader_speed: float, decel: float, tau: float) -> float:
    """`safe_speed` of one vehicle (the same operations in the same order)."""
    bt = decel * tau
    return -bt + np.sqrt(bt * bt + leader_speed * leader_speed + 2.0 * decel * _maximum(gap, 0.0))


@numba.njit(cache=True, error_model="numpy")
def _clamp(v: float, cause: int, limit: float, code: int, below: bool, strict: bool) -> tuple[float, int]:
    """One of `guard_speed`'s limits for one vehicle: the speed `v` and `cause` after `limit` (`below`: an
    upper limit, else a lower one; `strict`: held to the limit within the tolerance too, uncounted)."""
    hit = v > limit + TOLERANCE_MPS if below else v < limit - TOLERANCE_MPS
    fix = v > limit if strict else hit
    return (limit if fix else v), (code if hit and cause == OK else cause)


@numba.njit(cache=True, error_model="numpy")
def _guard(speed_now, speed_plan, leader_gap, leader_speed, stop_dist, yield_dist, has_yield, sumo_speed, has_sumo,
           dt, accel, decel, emergency_decel, max_speed, tau) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """`guard_speed`'s loop (see there; `has_yield`, `has_sumo`: whether `yield_dist` and `sumo_speed` are known)."""
    n = len(speed_plan)
    out, causes = np.empty(n), np.zeros(n, np.int64)
    for i in range(n):
        v, c, d, t = speed_plan[i], OK, decel[i], tau[i]
        v, c = _clamp(v, c, max_speed[i], SPEED, True, False)
        v, c = _clamp(v, c, speed_now[i] + accel[i] * dt, ACCEL, True, False)
        v, c = _clamp(v, c, _safe_speed(leader_gap[i], leader_speed[i], d, t), LEADER, True, True)
        v, c = _clamp(v, c, _safe_speed(stop_dist[i], 0.0, d, t), SIGNAL, True, True)
        if has_yield:
            v, c = _clamp(v, c, _safe_speed(yield_dist[i], 0.0, d, t), JUNCTION, True, True)
        if has_sumo:
            s = sumo_speed[i]
            goes = s >= _maximum(speed_now[i] - TOLERANCE_MPS, MOVING_MPS)
            v, c = _clamp(v, c, s + JUNCTION_MARGIN_MPS if goes else s, JUNCTION, True, True)
        v, c = _clamp(v, c, _maximum(speed_now[i] - emergency_decel[i] * dt, 0.0), DECEL, False, False)
        out[i], causes[i] = _maximum(v, 0.0), c
    return out, causes


def move_off(speed_now: np.ndarray, speed: np.ndarray, start: np.ndarray, env: Surroundings, below: np.ndarray, *,
             accel: np.ndarray, decel: np.ndarray, tau: np.ndarray, max_speed: np.ndarray, dt: float) -> np.ndarray:
    """[n] bool: the standing vehicles the layer starts itself, at `start` [n] m/s (the caller's: the
    type's acceleration `accel` [n] over the step `dt` from `speed_now` [n]). Each:
    - stands: slower than `below` [n] m/s (MOVE_OFF_BELOW_MPS; JUNCTION_CLEAR_MPS on a junction's internal
      lane, which SUMO's drivers leave without stopping, but at a junction's inner waiting point);
    - waits by its own plan: its guarded `speed` [n] gains less than half of `accel` over the step;
    - is free to go: no stop line, point to yield at or speed limit (`max_speed` [n]) would keep it below
      MOVE_OFF_FREE_MPS; its leader is as far, or rolls (MOVE_OFF_BELOW_MPS or faster) with room for
      `start` (its Krauss safe speed, with `decel` and `tau` [n]); and near a junction SUMO's own driver
      goes on (as `guard_speed` reads `sumo_speed`: a car our command holds goes where its link is
      open, `let_go`).

    Why: the model hedges the moment a standing car moves off (README, "The bundled checkpoint": 1.0 %
    of its samples start a standing car within 1 s, against 7.8 % in the data), and in closed loop a
    start that comes a little late at every step never comes: queues discharge slowly and the traffic
    locks up. SUMO's own drivers start as soon as their leader rolls or their light turns green. On a
    junction the model also slows cars to a creep (measured on the grid: a car going straight slowed
    from 2.3 to 0.1 m/s in the middle of a junction, free ahead); a car that stays there blocks the
    crossing traffic, and learned cars held against each other by the box check lock the junction."""
    zero = np.zeros(len(speed_now))
    free = (np.asarray(max_speed) >= MOVE_OFF_FREE_MPS) & (safe_speed(env.stop_dist, zero, decel, tau) >= MOVE_OFF_FREE_MPS)
    if env.yield_dist is not None:
        free &= safe_speed(env.yield_dist, zero, decel, tau) >= MOVE_OFF_FREE_MPS
    behind = safe_speed(env.leader_gap, env.leader_speed, decel, tau)  # [n] m/s (inf: no leader)
    free &= (behind >= MOVE_OFF_FREE_MPS) | ((env.leader_speed >= MOVE_OFF_BELOW_MPS) & (behind >= start))
    if env.sumo_speed is not None:
        free &= env.sumo_speed >= np.maximum(speed_now - TOLERANCE_MPS, MOVING_MPS)
    return free & (speed_now < below) & (speed < speed_now + 0.5 * accel * dt)


def fastest_accepted(speed: np.ndarray, guarded: np.ndarray, cause: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Which of K candidate speeds [K, n] (m/s) each vehicle takes, given the layer's answer to each
    (`guarded` [K, n] m/s and `cause` [K, n] codes from `guard_speed`; `valid` [K, n]: the candidate
    is usable): the fastest the layer accepts unchanged (cause OK) and, where it accepts none, the
    one it changes least (ties: the lowest index). Returns [n] i64 indices into K."""
    accepted = valid & (cause == OK)  # [K, n]
    best = np.where(accepted, speed, -np.inf).argmax(0)  # [n]
    none = ~accepted.any(0)
    if none.any():
        change = np.where(valid, np.abs(guarded - speed), np.inf)[:, none]  # [K, n_none]
        best[none] = change.argmin(0)
    return best


def clamp_advance(
    xy_now: np.ndarray, xy_plan: np.ndarray, speed: np.ndarray, dt: float, yaw_now: np.ndarray,
    heading: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Shorten each planned displacement [n, 2] to at most speed * dt, keeping its direction, and
    drop any backward component along the current heading yaw_now [n] (road vehicles do not reverse;
    SUMO would place a target behind the vehicle behind it on its route). Returns the targets [n, 2]
    and whether a backward component beyond REVERSE_TOLERANCE_M was dropped [n]. `heading` [n, 2]:
    the unit vectors of `yaw_now`, where the caller has them (`unit_heading`). A compiled loop (the
    same bits as the numpy calls it replaced: 12 us on 100 recorded steps of the bench's 500-vehicle grid,
    against 83)."""
    heading = unit_heading(yaw_now) if heading is None else heading  # [n, 2]
    return _clamp_advance(_f64(xy_now), _f64(xy_plan), _f64(speed), float(dt), _f64(heading))


@numba.njit(cache=True, error_model="numpy")
def _clamp_advance(xy_now: np.ndarray, xy_plan: np.ndarray, speed: np.ndarray, dt: float,
                   heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """`clamp_advance`'s loop (see there)."""
    n = len(xy_now)
    out, reversed_ = np.empty((n, 2)), np.zeros(n, np.bool_)
    for i in range(n):
        hx, hy = heading[i, 0], heading[i, 1]
        dx, dy = xy_plan[i, 0] - xy_now[i, 0], xy_plan[i, 1] - xy_now[i, 1]
        along = dx * hx + dy * hy  # m
        if along < 0.0:  # (the backward part dropped)
            dx, dy = dx - along * hx, dy - along * hy
        reversed_[i] = along < -REVERSE_TOLERANCE_M
        dist, reach = np.sqrt(dx * dx + dy * dy), speed[i] * dt
        scale = reach / _maximum(dist, 1e-9) if dist > reach else 1.0
        out[i, 0], out[i, 1] = xy_now[i, 0] + dx * scale, xy_now[i, 1] + dy * scale
    return out, reversed_


def sumo_lane_shift(along: np.ndarray, hint_lane: np.ndarray, lane: np.ndarray, width: np.ndarray,
                    lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Which moves [n] SUMO puts on a lane by its own rule, and how far left of where each vehicle is
    now (m; see `placed_by_sumo`): on a normal lane (`hint_lane` >= 0), a speed command (`along`)
    moves the vehicle along its lane with no sideways part, and a `moveToXY` lands on the hint lane's
    centre line (`lane` the current lane index, `width` its width, `lat` the vehicle's offset from
    its centre line, m); on a junction (no hint) the route decides, and the plan's point is checked.

    Measured: checked with the plan's sideways drift, a car creeping beside a merging one was let
    through into a 0.06 mm overlap (the highway on-ramp, before the eighth stop)."""
    placed = hint_lane >= 0
    return placed, np.where(along, 0.0, (hint_lane - lane) * width - lat)


def row_norms(d: np.ndarray) -> np.ndarray:
    """Lengths [n] of the vectors `d` [n, 2]: `np.linalg.norm(d, axis=1)`, the same values, without its
    checks (4.3 us against 13.9 at 500 vehicles)."""
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def placed_by_sumo(xy_now: np.ndarray, target: np.ndarray, yaw: np.ndarray, lane_shift: np.ndarray,
                   heading: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Where SUMO puts a box [n, 2] that `moveToXY` sends to `target` with a lane hint: SUMO's lane model
    (no sublane) sets the vehicle on the hint lane's centre line, so the box lands `lane_shift` [n] m
    left of its position now (the hint lane's centre; a lane width for a whole change, however little
    of it the plan's step makes), at the target's advance along the heading `yaw` [n]. A straight lane
    over the one step is assumed (lane changes happen on normal edges).

    Measured: the boxes checked at the plan's partly shifted point came clear, while SUMO placed the
    changing vehicle a lane width over, into its new neighbour (the three SUMO collisions of the
    one-hour grid soak). `heading` [n, 2]: `unit_heading(yaw)`, where the caller has it."""
    heading = unit_heading(yaw) if heading is None else heading  # [n, 2]
    return _landed(_f64(xy_now), _f64(target), _f64(heading), np.ones(len(xy_now), dtype=bool), _f64(lane_shift))


@numba.njit(cache=True, error_model="numpy")
def _landed(xy_now: np.ndarray, target: np.ndarray, heading: np.ndarray, placed: np.ndarray,
            lane_shift: np.ndarray) -> np.ndarray:  # fmt: skip
    """Where each box lands [n, 2]: `placed_by_sumo` where `placed` [n], else at its `target` (a compiled loop,
    6-12 us at 500 vehicles against 38-78 for the numpy calls it replaced, the same bits)."""
    out = target.copy()
    for i in range(len(xy_now)):
        if placed[i]:
            hx, hy = heading[i, 0], heading[i, 1]
            lon = (target[i, 0] - xy_now[i, 0]) * hx + (target[i, 1] - xy_now[i, 1]) * hy  # m
            out[i, 0] = xy_now[i, 0] + lon * hx + lane_shift[i] * -hy
            out[i, 1] = xy_now[i, 1] + lon * hy + lane_shift[i] * hx
    return out


def keep_clear_placed(xy_now: np.ndarray, target: np.ndarray, yaw: np.ndarray, size: np.ndarray,
                      xy_rest: np.ndarray, yaw_rest: np.ndarray, size_rest: np.ndarray, placed: np.ndarray,
                      lane_shift: np.ndarray, own_shift: np.ndarray, changing: np.ndarray,
                      heading: np.ndarray | None = None,
                      pairs: BoxPairs | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """`keep_clear` for moves checked where SUMO will put them: the moves `placed` [n] (bool) land
    `lane_shift` [n] m left of where they are now (`placed_by_sumo`), the others at their target. SUMO
    makes a lane change (`changing` [n]) whole or not at all, so a shortened one would still jump the
    full width: a change that conflicts is called off and every move checked again, the called-off
    ones on their own lane (`own_shift` [n] m). Returns the targets [n, 2], which moves were shortened
    [n] and which lane changes were called off [n]. `heading` [n, 2]: `unit_heading(yaw)`, where the
    caller has it.

    Both checks share one `BoxPairs`, found for the longer of each vehicle's two possible moves (measured
    at 500 vehicles replanning every 5 steps: the re-check ran on 65 % of the steps, and searched the
    same boxes again). `pairs`: found for moves at least as long (`placed_reach`; None: found here)."""

    heading = _f64(unit_heading(yaw) if heading is None else heading)
    xy_now, first, at, may_change = _placements(xy_now, target, heading, placed, lane_shift, changing)
    if pairs is None:
        move = _reach_placed(xy_now, first, at, may_change, lane_shift, own_shift)
        pairs = BoxPairs.find(xy_now, move, yaw, size, xy_rest, yaw_rest, size_rest)
    cleared, held = keep_clear(xy_now, first, yaw, size, xy_rest, yaw_rest, size_rest, pairs=pairs)
    off = may_change & held
    if off.any():
        cleared, held = keep_clear(xy_now, at(np.where(off, own_shift, lane_shift)), yaw, size, xy_rest, yaw_rest,
                                   size_rest, pairs=pairs)  # fmt: skip
    return cleared, held, off


def placed_reach(xy_now: np.ndarray, target: np.ndarray, heading: np.ndarray, placed: np.ndarray,
                 lane_shift: np.ndarray, own_shift: np.ndarray, changing: np.ndarray) -> np.ndarray:  # fmt: skip
    """How far [n] (m) each box may move in `keep_clear_placed`'s checks of these moves (the same arguments):
    `BoxPairs` found for these or longer moves give it the same answer, so one search can serve the checks of
    several sets of targets."""
    xy_now, first, at, may_change = _placements(xy_now, target, _f64(heading), placed, lane_shift, changing)
    return _reach_placed(xy_now, first, at, may_change, lane_shift, own_shift)


def _placements(xy_now, target, heading, placed, lane_shift, changing) -> tuple:
    """What `keep_clear_placed` and `placed_reach` check (their arguments): the boxes now [n, 2] (f64), where
    each lands [n, 2], the function `at(shift)` [n, 2] that places them with other lane shifts, and which
    moves may have their lane change called off [n]."""
    xy_now, target, placed = _f64(xy_now), _f64(target), np.asarray(placed, dtype=bool)

    def at(shift: np.ndarray) -> np.ndarray:  # [n, 2] where each box lands
        return _landed(xy_now, target, heading, placed, _f64(shift))

    return xy_now, at(lane_shift), at, placed & changing


def _reach_placed(xy_now, first, at, may_change, lane_shift, own_shift) -> np.ndarray:
    """[n] m: the longer of each box's two possible moves in `keep_clear_placed` (landing at `first` [n, 2], or
    where `at(shift)` puts it with a lane change called off)."""
    move = row_norms(first - xy_now)  # [n] m
    if may_change.any():  # a change called off lands on the own lane instead: that move may be longer
        move = np.maximum(move, row_norms(at(np.where(may_change, own_shift, lane_shift)) - xy_now))
    return move


# ---- the box check's compiled loops ----------------------------------------------------------
# Over a few hundred boxes and a few dozen pairs numpy's cost is its calls, not its arithmetic (measured
# at 500 vehicles, the bench's grid: `BoxPairs.find` 300 us, most of it the k-d tree, and `keep_clear`
# 88 us). These loops do the same arithmetic in the same order, so they give the same bits.
_PARTS = np.array([1.0, *HOLD_FRACTIONS])  # [F] the part of its move each vehicle may make, in turn


@numba.njit(cache=True, error_model="numpy")
def _close_pairs(xy: np.ndarray, radius: np.ndarray, reach: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (i [N], j [N]) of the boxes at `xy` [n + m, 2] whose centres lie within `reach` and within
    `radius` [n + m] of each other (the sum of the two, + 1e-6 m), each with i a moved box (i < n) and i < j
    where both are, sorted by (i, j): a grid of `reach`-sized cells, swept in cell order (the pairs the
    k-d tree found before, 40-70 us against about 160 at 500 boxes)."""
    count = xy.shape[0]
    out_i, out_j = np.empty(256, np.int64), np.empty(256, np.int64)
    found = 0
    if count == 0:
        return out_i[:0], out_j[:0]
    x0, y0 = xy[0, 0], xy[0, 1]
    for a in range(count):
        x0, y0 = min(x0, xy[a, 0]), min(y0, xy[a, 1])
    inv = 1.0 / reach
    cx, cy = np.empty(count, np.int64), np.empty(count, np.int64)
    rows = 0
    for a in range(count):
        cx[a], cy[a] = np.int64((xy[a, 0] - x0) * inv), np.int64((xy[a, 1] - y0) * inv)
        rows = max(rows, cy[a])
    rows += 3  # (a cell's key leaves room for the rows above and below it)
    key = cx * rows + cy + 1  # [n + m] cell of each box; the cells (x, y - 1 .. y + 1) are consecutive keys
    order = np.argsort(key)
    sorted_key = key[order]
    r2 = reach * reach
    start = np.zeros(3, np.int64)  # where each of the three columns' cells begin in sorted_key (only grows)
    for t in range(count):
        a = order[t]
        if a >= n:  # (a standing box's pairs are found from the moved box's side)
            continue
        ax, ay, ra = xy[a, 0], xy[a, 1], radius[a]
        for c in range(3):
            first = key[a] + (c - 1) * rows - 1
            q = start[c]
            while q < count and sorted_key[q] < first:
                q += 1
            start[c] = q
            while q < count and sorted_key[q] <= first + 2:
                b = order[q]
                q += 1
                if b == a or (b < n and b < a):
                    continue
                dx, dy = ax - xy[b, 0], ay - xy[b, 1]
                d2 = dx * dx + dy * dy
                if d2 <= r2 and np.sqrt(d2) <= ra + radius[b] + 1e-6:
                    if found == len(out_i):
                        out_i = np.concatenate((out_i, np.empty(found, np.int64)))
                        out_j = np.concatenate((out_j, np.empty(found, np.int64)))
                    out_i[found], out_j[found] = a, b
                    found += 1
    o = np.argsort(out_i[:found] * count + out_j[:found])
    return out_i[:found][o], out_j[:found][o]


@numba.njit(cache=True, error_model="numpy")
def _pair_geometry(i: np.ndarray, j: np.ndarray, xy: np.ndarray, cos_yaw: np.ndarray, sin_yaw: np.ndarray,
                   size: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Each pair's separating axes [N, 4, 2] (`pair_axes`) and the extents [N, 4] m `keep_clear` tests
    (`BoxPairs.extents`), for the boxes at `xy` [n + m, 2] with headings (`cos_yaw`, `sin_yaw`) [n + m]
    and `size` [n + m, 2] (length, width) m: `pair_extents` of the boxes grown by BOX_MARGIN_M, or, for a
    pair that close already (`centres_overlap`, with `eps` its OVERLAP_EPS_M), of the exact boxes plus the gap
    they keep."""
    pairs = len(i)
    axes, extents = np.empty((pairs, 4, 2)), np.empty((pairs, 4))
    grown, exact = np.empty(4), np.empty(4)
    for p in range(pairs):
        a, b = i[p], j[p]
        ci, si, cj, sj = cos_yaw[a], sin_yaw[a], cos_yaw[b], sin_yaw[b]
        axes[p, 0, 0], axes[p, 0, 1], axes[p, 1, 0], axes[p, 1, 1] = ci, si, -si, ci
        axes[p, 2, 0], axes[p, 2, 1], axes[p, 3, 0], axes[p, 3, 1] = cj, sj, -sj, cj
        cos_d, sin_d = abs(ci * cj + si * sj), abs(-si * cj + ci * sj)  # `pair_turns`
        for out, add in ((grown, 2.0 * BOX_MARGIN_M), (exact, 0.0)):
            hi0, hi1 = 0.5 * (size[a, 0] + add), 0.5 * (size[a, 1] + add)
            hj0, hj1 = 0.5 * (size[b, 0] + add), 0.5 * (size[b, 1] + add)
            out[0] = hi0 + hj0 * cos_d + hj1 * sin_d  # along i's heading
            out[1] = hi1 + hj0 * sin_d + hj1 * cos_d  # along i's left
            out[2] = hj0 + hi0 * cos_d + hi1 * sin_d  # along j's heading
            out[3] = hj1 + hi0 * sin_d + hi1 * cos_d  # along j's left
        dx, dy = xy[b, 0] - xy[a, 0], xy[b, 1] - xy[a, 1]
        apart_grown, apart = -np.inf, -np.inf  # `centres_separation` of the grown and the exact boxes
        for k in range(4):
            gap = abs(axes[p, k, 0] * dx + axes[p, k, 1] * dy)
            apart_grown, apart = max(apart_grown, gap - grown[k]), max(apart, gap - exact[k])
        # a close pair is checked without the margin, but the two must part by CLOSE_PART_M a step until they
        # are CLOSE_KEEP_M apart: checked exactly, two cars creeping past each other on a junction touched by
        # up to 4 mm where SUMO placed them on their curved lanes (the bundled grid and highway, 3,000 steps:
        # 5 and 1 such onsets), and kept only at their gap, a pair at the highway's merge still touched (1 mm)
        if apart_grown < -eps:
            keep_apart = min(max(apart + CLOSE_PART_M, 0.0), CLOSE_KEEP_M)
            for k in range(4):
                extents[p, k] = exact[k] + keep_apart
        else:
            for k in range(4):
                extents[p, k] = grown[k]
    return axes, extents


@numba.njit(cache=True, error_model="numpy")
def _keep_clear_tries(xy_now: np.ndarray, target: np.ndarray, xy_rest: np.ndarray, i: np.ndarray, j: np.ndarray,
                      axes: np.ndarray, extents: np.ndarray, moved: int, eps: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """`keep_clear`'s tries over the pairs (i, j) of `BoxPairs` (see there): where the moved boxes end up
    [n, 2] and the index into _PARTS [n] of the part of its move each makes (`eps`: OVERLAP_EPS_M)."""
    n, pairs, last = len(xy_now), len(i), len(_PARTS) - 1
    xy_all = np.empty((n + len(xy_rest), 2))  # where each box ends up
    for a in range(n):
        for d in range(2):
            xy_all[a, d] = xy_now[a, d] + _PARTS[0] * (target[a, d] - xy_now[a, d])
    xy_all[n:] = xy_rest
    level = np.zeros(n, np.int64)
    bad = np.zeros(pairs, np.bool_)
    dirty = np.ones(pairs, np.bool_)  # pairs to test again: a box of theirs moved since
    hit = np.zeros(n, np.bool_)  # the moved boxes that wait a little more at this try
    # every try that holds someone takes one vehicle a part further, so this many tries settle every
    # conflict (a queue's holds travel back one car a try; a fixed six left longer ones unresolved)
    for _ in range(moved * last + 1):
        for p in range(pairs):
            if dirty[p]:
                a, b = i[p], j[p]
                dx, dy = xy_all[b, 0] - xy_all[a, 0], xy_all[b, 1] - xy_all[a, 1]
                apart = -np.inf
                for k in range(4):
                    apart = max(apart, abs(axes[p, k, 0] * dx + axes[p, k, 1] * dy) - extents[p, k])
                bad[p] = apart < -eps  # `centres_overlap`
        hit[:] = False
        for p in range(pairs):
            if not bad[p]:
                continue
            a, b = i[p], j[p]
            if b >= n:  # a moved vehicle against one that is not moved: the moved one waits
                hit[a] = True
                continue
            ahead_of_a = (xy_all[b, 0] - xy_all[a, 0]) * axes[p, 0, 0] + (xy_all[b, 1] - xy_all[a, 1]) * axes[p, 0, 1]
            ahead_of_b = (xy_all[a, 0] - xy_all[b, 0]) * axes[p, 2, 0] + (xy_all[a, 1] - xy_all[b, 1]) * axes[p, 2, 1]
            a_gives, b_gives = ahead_of_a >= ahead_of_b, ahead_of_b >= ahead_of_a
            # one held in full already cannot give way: then the other does (measured: a standing car, a
            # centimetre behind a car changing into its lane, was the one to wait, and the change went
            # through into it)
            a_stuck, b_stuck = level[a] == last, level[b] == last
            if (a_gives and not a_stuck) or (b_gives and b_stuck):
                hit[a] = True
            if (b_gives and not b_stuck) or (a_gives and a_stuck):
                hit[b] = True
        waits = False
        for a in range(n):
            hit[a] = hit[a] and level[a] < last
            waits = waits or hit[a]
        if not waits:
            break
        for a in range(n):
            if hit[a]:
                level[a] += 1
                for d in range(2):
                    xy_all[a, d] = xy_now[a, d] + _PARTS[level[a]] * (target[a, d] - xy_now[a, d])
        for p in range(pairs):
            dirty[p] = hit[i[p]] or (j[p] < n and hit[j[p]])
    return xy_all[:n].copy(), level


def _grown_radius(size: np.ndarray) -> np.ndarray:
    """The radius [n] (m) of the circle round each box of `size` [n, 2] (length, width, m) grown by BOX_MARGIN_M on
    each side: half its diagonal."""
    grown = size + 2.0 * BOX_MARGIN_M
    return 0.5 * np.hypot(grown[:, 0], grown[:, 1])


def near_any(at: np.ndarray, xy_now: np.ndarray, target: np.ndarray, size: np.ndarray) -> np.ndarray:
    """[k] bool: whether another of the moved boxes at `xy_now` [n, 2] (size [n, 2], length and width, m),
    moving to `target` [n, 2], could come within the box check's margin of each box at `at` [k] (positions in
    n) on these moves: their centres no further apart than the circles round the two grown boxes plus both
    moves."""
    radius = _grown_radius(size) + row_norms(target - xy_now)  # [n] m
    apart = np.hypot(*(xy_now[None, :, :] - xy_now[at, None, :]).transpose(2, 0, 1))  # [k, n] m
    close = apart <= radius[at, None] + radius[None, :]
    close[np.arange(len(at)), at] = False  # (not itself)
    return close.any(axis=1)


@dataclasses.dataclass(frozen=True)
class BoxPairs:
    """The pairs of boxes `keep_clear` tests: n moved boxes (rows 0..n-1) and m standing ones (rows n..),
    each pair (i, j) with i < j, i always a moved box, j a moved one where j < n. Only the pairs whose
    circles round the grown boxes can meet on moves of at most `move` [n] m are kept (the others can
    neither be close now nor come close: a shortcut, not a change of the result, so a search for
    longer moves than a check makes gives that check the same answer)."""

    n: int  # moved boxes
    i: np.ndarray  # [N] int, the pair's moved box
    j: np.ndarray  # [N] int, the other box (moved where j < n)
    axes: np.ndarray  # [N, 4, 2] the pair's separating axes (`pair_axes`)
    extents: np.ndarray  # [N, 4] m, the extents tested along them (`pair_extents`, see `find`)
    moved: int  # moved boxes in some pair

    @staticmethod
    def find(xy_now: np.ndarray, move: np.ndarray, yaw: np.ndarray, size: np.ndarray, xy_rest: np.ndarray,
             yaw_rest: np.ndarray, size_rest: np.ndarray) -> BoxPairs:  # fmt: skip
        """The pairs for boxes at `xy_now` [n, 2] (heading `yaw` [n], size [n, 2] (length, width) m) that move
        at most `move` [n] m, among the rest [m] that stand, in (i, j) order."""
        n = len(xy_now)
        xy0 = _f64(np.concatenate([xy_now, xy_rest]))  # [n + m, 2]
        yaw_all, size_all = np.concatenate([yaw, yaw_rest]), np.concatenate([size, size_rest])
        reach_of = np.zeros(len(xy0))  # [n + m] m, how far each box may move (the rest stand)
        reach_of[:n] = move
        half_diag = _grown_radius(size_all)  # [n + m] m
        reach = 2.0 * float(half_diag.max() + reach_of.max()) if len(xy0) else 1.0
        i, j = _close_pairs(xy0, half_diag + reach_of, reach, n)
        # the boxes only move, never turn: each pair's axes and extents hold for every try (numpy's cos and
        # sin, as `pair_axes` takes them)
        axes, extents = _pair_geometry(i, j, xy0, np.cos(yaw_all), np.sin(yaw_all), _f64(size_all), OVERLAP_EPS_M)
        in_pair = np.zeros(n, dtype=bool)
        in_pair[i], in_pair[j[j < n]] = True, True
        return BoxPairs(n, i, j, axes, extents, int(np.count_nonzero(in_pair)))


def keep_clear(xy_now: np.ndarray, target: np.ndarray, yaw: np.ndarray, size: np.ndarray, xy_rest: np.ndarray,
               yaw_rest: np.ndarray, size_rest: np.ndarray,
               pairs: BoxPairs | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Shorten the moves [n] (boxes at `xy_now` [n, 2] going to `target` [n, 2], heading `yaw` [n], size
    [n, 2]) whose box at the target would overlap another box grown by BOX_MARGIN_M: to the parts of
    HOLD_FRACTIONS in turn, ending with no move at all. The other boxes are the rest [m] where they are
    and the moved ones where they end up; it repeats until no move conflicts (a vehicle held back can
    block its follower's move).

    Of two moved vehicles that come too close, the one the other is more in front of gives way (a
    follower, not its leader; at a crossing, the one whose path the other is already in), unless it
    waits in full already: then the other gives way. Two vehicles
    that are that close already where they stand are checked without the margin, so that they never
    lock each other in place. Each try tests again only the pairs one of whose boxes moved since the
    last (the others' results cannot change). `pairs`: found for these boxes and moves at least as long
    (None: found here). Returns the targets [n, 2] and which moves were shortened [n]."""
    n = len(xy_now)
    if pairs is None:
        move = row_norms(target - xy_now)  # [n] m
        pairs = BoxPairs.find(xy_now, move, yaw, size, xy_rest, yaw_rest, size_rest)
    elif pairs.n != n:
        raise ValueError(f"keep_clear: pairs found for {pairs.n} moved boxes, given {n}")
    if len(pairs.i) == 0:
        return xy_now + _PARTS[0] * (target - xy_now), np.zeros(n, dtype=bool)
    ends, level = _keep_clear_tries(_f64(xy_now), _f64(target), _f64(xy_rest), pairs.i, pairs.j, pairs.axes,
                                    pairs.extents, pairs.moved, OVERLAP_EPS_M)  # fmt: skip
    return ends, level > 0
