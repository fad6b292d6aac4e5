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

The topology is read once per lane. Which lanes are taken comes from the lanes the loop located every
vehicle on, where it located every vehicle (every one learned); else SUMO is asked once per foe lane
and step (`lane.getLastStepVehicleNumber`), only for the vehicles near a junction.
"""

from __future__ import annotations


class Crossings:
    """SUMO's junction topology as the crossing rule needs it, read once per lane (`lane` is SUMO's lane
    domain, `api.lane`)."""

    def __init__(self, lane):
        self.lane = lane
        self._entered: dict[tuple[str, str], str] = {}  # (normal lane, next edge) -> the internal lane entered ("": none)
        self._after_wait: dict[str, str] = {}  # internal lane -> the internal lane after its inner waiting point ("")
        self._foes: dict[str, tuple[str, ...]] = {}  # internal lane -> its internal foe lanes

    def entered(self, lane: str, next_edge: str) -> str:
        """The internal lane a vehicle enters from the end of normal `lane` towards `next_edge` ("": none known)."""
        key = (lane, next_edge)
        got = self._entered.get(key)
        if got is None:
            vias = [str(link[4]) for link in self.lane.getLinks(lane) if str(link[0]).rpartition("_")[0] == next_edge]
            got = self._entered[key] = vias[0] if vias else ""
        return got

    def after_wait(self, internal: str) -> str:
        """The internal lane after the inner waiting point at the end of `internal` ("": it has none)."""
        got = self._after_wait.get(internal)
        if got is None:
            vias = [str(link[4]) for link in self.lane.getLinks(internal) if str(link[4]).startswith(":")]
            got = self._after_wait[internal] = vias[0] if vias else ""
        return got

    def foes(self, internal: str) -> tuple[str, ...]:
        got = self._foes.get(internal)
        if got is None:
            got = self._foes[internal] = tuple(self.lane.getInternalFoes(internal))
        return got
