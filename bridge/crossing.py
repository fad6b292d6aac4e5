"""Which junction lane a learned vehicle enters next, and its foes (the safety layer's crossing rule).

Learned vehicles do not meet each other in SUMO's junction model: measured on the grid with every vehicle
learned, `getJunctionFoes` listed no foe for a car turning left across an oncoming learned car, before it
entered the junction and on the junction, and the lane's link read open the whole time. Both cars drove
in, the box check held each against the other, and the junction locked (README, "The safety
layer"). So the safety layer keeps its own rule, in the spirit of SUMO's: a vehicle does not drive onto a
junction lane (an internal lane) while another vehicle is on a lane of that junction that crosses or
merges with it (SUMO's internal foes, `lane.getInternalFoes`). A left turn with an inner waiting point
is two internal lanes: the vehicle enters the first while its foes are clear, waits at its end, and
goes on while the second's foes are clear.

A vehicle whose link gives way (a minor link: SUMO's state `g`, `m` or `s`; the link at an inner
waiting point always is one) also waits while a learned vehicle arrives on a major link (`G`, `M`)
within `safety.YIELD_HORIZON_S` whose way through the junction (`path`) takes one of those foe lanes.
At a priority junction SUMO does list such an arriving car among the waiting car's junction foes, but
yielding to it there stops the car short of the conflict point, past its waiting point, with its box in
the arriving car's way; the arriving car, which has the right of way, lists no foe. Measured on the
arterial with `--move-off` (seed 0, 164 s): a left-turner crept on from its waiting point while an
oncoming learned car was 8 m from the junction at 11.5 m/s, and the two stood locked in the junction
for the rest of the run. A vehicle whose way has an inner waiting point waits for arrivals at that
point, not before the junction, as in SUMO. It does not wait for an arriving vehicle that can still
stop comfortably and whose own junction lane has the waiting vehicle's lane as a foe: that one waits
for it by the rule above (on the bundled grid the first part of a left turn is a foe of the oncoming
lanes), and waiting for each other would lock both.

The topology is read once per lane. Which lanes are taken comes from the lanes the loop located every
vehicle on, where it located every vehicle (every one learned), counting the junction lane a vehicle
drove off while its back is still on it (measured: a left-turner touched the back of a 12 m truck that
had just left the junction, a SUMO collision); else SUMO is asked once per foe lane and step
(`lane.getLastStepVehicleNumber`), only for the vehicles near a junction; SUMO counts a vehicle on the lane of
its front only, so there a vehicle's back is not seen. (Counting the backs of the vehicles the loop located
there too was tried at this stop and not kept: the arterial with `--move-off` then had three box-overlap
onsets over two 3,000-step runs, where it had none; not traced.) The arriving vehicles are the
learned ones the loop located (SUMO's own drivers register their approach, and SUMO's junction model
makes the learned vehicle's own driver wait for them: `safety.read_surroundings`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numba
import numpy as np

MINOR = frozenset("gms")  # link states that give way to arrivals on major links (SUMO's LinkState)
MAJOR = frozenset("GM")  # link states with the right of way


class Crossings:
    """SUMO's junction topology as the crossing rule needs it, read once per lane (`lane` is SUMO's lane
    domain, `api.lane`)."""

    def __init__(self, lane):
        self.lane = lane
        # (normal lane, next edge) -> the internal lane entered ("": none) and the link's state when first read
        self._entered: dict[tuple[str, str], tuple[str, str]] = {}
        # internal lane -> the internal lane after its inner waiting point ("") and that link's state
        self._after_wait: dict[str, tuple[str, str]] = {}
        self._foes: dict[str, tuple[str, ...]] = {}  # internal lane -> its internal foe lanes
        # lane -> (the lane it leads to, the internal lane it leads through: "" none) of each of its links
        self._next: dict[str, tuple[tuple[str, str], ...]] = {}

    def _entry(self, lane: str, next_edge: str) -> tuple[str, str]:
        key = (lane, next_edge)
        if key not in self._entered:
            self.read_lane(lane)
            self._entered.setdefault(key, ("", ""))  # (no link onto that edge)
        return self._entered[key]

    def _wait(self, internal: str) -> tuple[str, str]:
        if internal not in self._after_wait:
            self.read_lane(internal)
        return self._after_wait[internal]

    def entered(self, lane: str, next_edge: str) -> str:
        """The internal lane a vehicle enters from the end of normal `lane` towards `next_edge` ("": none known)."""
        return self._entry(lane, next_edge)[0]

    def entry_state(self, lane: str, next_edge: str) -> str:
        """The state of the link from the end of normal `lane` towards `next_edge` as SUMO gave it when first
        read: a signal's state changes since (read the light instead), any other link's stays."""
        return self._entry(lane, next_edge)[1]

    def after_wait(self, internal: str) -> str:
        """The internal lane after the inner waiting point at the end of `internal` ("": it has none)."""
        return self._wait(internal)[0]

    def wait_state(self, internal: str) -> str:
        """The state of the link at the inner waiting point at the end of `internal` ("": none; SUMO's give way,
        `m`)."""
        return self._wait(internal)[1]

    def next_lanes(self, lane: str) -> tuple[tuple[str, str], ...]:
        """(The lane it leads to, the internal lane it leads through: "" none) of each of `lane`'s links."""
        if lane not in self._next:
            self.read_lane(lane)
        return self._next[lane]

    def path(self, lane: str, next_edge: str) -> tuple[str, ...]:
        """The internal lanes a vehicle drives from the end of normal `lane` towards `next_edge`: the one it
        enters and each one after an inner waiting point."""
        out, internal = [], self.entered(lane, next_edge)
        while internal and internal not in out:
            out.append(internal)
            internal = self.after_wait(internal)
        return tuple(out)

    def read_lane(self, lane: str) -> tuple[str, ...]:
        """Read `lane`'s links with one `getLinks` and keep what `entered` and `entry_state` (the first link
        onto each edge) and `after_wait` and `wait_state` (the first link through an inner waiting point)
        answer of it: the loop reads every lane so before the first step, and the answers are the same
        whenever a lane is read. Returns the edges its links lead to, in SUMO's order."""
        links = self.lane.getLinks(lane)
        self._next.setdefault(lane, tuple((str(link[0]), str(link[4])) for link in links))
        for link in links:
            self._entered.setdefault((lane, str(link[0]).rpartition("_")[0]), (str(link[4]), str(link[5])))
        inner = [link for link in links if str(link[4]).startswith(":")]
        self._after_wait.setdefault(lane, (str(inner[0][4]), str(inner[0][5])) if inner else ("", ""))
        return tuple(dict.fromkeys(str(link[0]).rpartition("_")[0] for link in links))

    def foes(self, internal: str) -> tuple[str, ...]:
        got = self._foes.get(internal)
        if got is None:
            got = self._foes[internal] = tuple(self.lane.getInternalFoes(internal))
        return got


def junction_of(internal: str) -> str:
    """The junction of the internal lane `internal` (SUMO's ids: ":<junction>_<link>_<lane>")."""
    return internal[1:].rpartition("_")[0].rpartition("_")[0]


@dataclasses.dataclass(frozen=True)
class LaneEnds:
    """What lies past the end of each lane, as `safety.free_past_end` needs it (arrays [R] over the rows of
    `Actuator.lane_columns()`; junctions are numbered 0 .. junctions - 1).

    Attributes:
        junction: [R] i64, the junction of an internal lane (-1: a normal lane, or none).
        end_junction: [R] i64, the junction whose internal lanes every link of a normal lane leads through
            (-1: none, or a link that leads through none).
        from_junction: [R] i64, the junction whose internal lanes lead onto a normal lane (-1: none).
        first, count: [R] i64, where each lane's next lanes begin in `flat`, and how many it has.
        flat: [E] i64, the rows of the lanes each lane's links lead to, one lane after the other: the normal
            lanes after its junction (for an internal lane, the one its way through the junction ends on).
        junctions: the number of junctions.
    """

    junction: np.ndarray
    end_junction: np.ndarray
    from_junction: np.ndarray
    first: np.ndarray
    count: np.ndarray
    flat: np.ndarray
    junctions: int

    @staticmethod
    def of(ids: list[str], next_lanes: Callable[[str], tuple[tuple[str, str], ...]],
           from_junction: Callable[[str], str]) -> LaneEnds:  # fmt: skip
        """The lane ends of the lanes `ids` [R] (by row; "": row 0, no lane), from `next_lanes(lane)`
        (`Crossings.next_lanes`) of each lane and `from_junction(edge)`, the junction each normal
        lane's edge leaves (SUMO's `edge.getFromJunction`). A lane whose links lead to a lane not among `ids` has no
        end junction (nothing is known past its end)."""
        index: dict[str, int] = {}
        row_of = {lane: r for r, lane in enumerate(ids)}
        n = len(ids)
        junction, end, start = np.full(n, -1, np.int64), np.full(n, -1, np.int64), np.full(n, -1, np.int64)
        count, flat = np.zeros(n, np.int64), []
        for r, lane in enumerate(ids):
            if not lane:
                continue
            links = next_lanes(lane)  # (an internal lane's: to the normal lane its way through the junction ends on)
            to = [row_of.get(to, -1) for to, _via in links]
            if lane.startswith(":"):
                junction[r] = index.setdefault(junction_of(lane), len(index))
                if len(links) == 1 and to[0] > 0 and not ids[to[0]].startswith(":"):
                    count[r] = 1
                    flat.append(np.asarray(to, dtype=np.int64))
                continue
            start[r] = index.setdefault(from_junction(lane.rpartition("_")[0]), len(index))
            through = {junction_of(via) if via else "" for _to, via in links}
            if links and min(to) > 0 and len(through) == 1 and "" not in through:
                end[r] = index.setdefault(through.pop(), len(index))
                count[r] = len(to)
                flat.append(np.asarray(to, dtype=np.int64))
        first = np.cumsum(count) - count
        flat = np.concatenate(flat) if flat else np.zeros(0, np.int64)
        return LaneEnds(junction, end, start, first, count, flat, len(index))


@numba.njit(cache=True)
def any_taken(taken: np.ndarray, flat: np.ndarray, first: np.ndarray, sizes: np.ndarray,
              crossings: np.ndarray) -> np.ndarray:  # fmt: skip
    """[k] bool: whether one of the foe lanes of each of the `crossings` [k] is `taken` [lane rows] (bool; the
    crossings' foe lanes are `flat`, crossing c's the `sizes[c]` from `first[c]`). A loop over the asked
    crossings only (3-4 us for the crossings asked at one step of the bench's 500-vehicle grid, against 82-97 us
    for a `reduceat` over all of its 1,616 crossings, 13,760 foe lanes)."""
    out = np.zeros(len(crossings), np.bool_)
    for q in range(len(crossings)):
        c = crossings[q]
        for k in range(first[c], first[c] + sizes[c]):
            if taken[flat[k]]:
                out[q] = True
                break
    return out
