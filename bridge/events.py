"""interventions.csv: where the model needed help, one row per safety intervention or hand-back.

Columns: `time_s` (simulation time of the step), `vehicle`, `kind` (`intervention` or `handback`),
`cause` (the same names as `summary.json`'s `events.interventions` / `events.handbacks`), `x`, `y`
(box centre before the move, network coordinates, m). Rows are streamed to `.interventions.csv.part`
as the run goes (memory does not grow with run length) and the file is renamed into place when the run
ends, so a reader never sees a half-written `interventions.csv`.
"""

from __future__ import annotations

import collections
import itertools
import os
from pathlib import Path

import numpy as np

HEADER = "time_s,vehicle,kind,cause,x,y\n"
KINDS = ("intervention", "handback")


class EventLog:
    """Counts events by cause (the summary's counters) and streams them to interventions.csv."""

    def __init__(self, out_dir: Path | None):
        self.counts = {kind: collections.Counter() for kind in KINDS}
        self.path = None if out_dir is None else Path(out_dir) / "interventions.csv"
        self._part = None if self.path is None else self.path.with_name(f".{self.path.name}.part")
        self._f = None
        if self._part is not None:
            self._f = open(self._part, "w", encoding="utf-8", newline="")  # noqa: SIM115 (closed in close())
            self._f.write(HEADER)

    def add(self, kind: str, cause: str, time_s: float, vids, xy: np.ndarray) -> None:
        """Count and log one event per vehicle in `vids` [n] at `xy` [n, 2]."""
        n = len(vids)
        if n == 0:
            return
        self.counts[kind][cause] += n
        self._write(kind, time_s, vids, itertools.repeat(cause), np.asarray(xy, dtype=np.float64).reshape(n, 2))

    def add_where(self, kind: str, cause: str, time_s: float, vids, mask: np.ndarray, xy: np.ndarray) -> None:
        """`add` for the vehicles of `vids` [n] where `mask` [n] is set, each at its row of `xy` [n, 2] (nothing
        is selected where none is set: the common case)."""
        if mask.any():
            at = np.flatnonzero(mask)
            self.add(kind, cause, time_s, [vids[j] for j in at.tolist()], xy[at])

    def add_coded(self, kind: str, codes: np.ndarray, names: dict[int, str], time_s: float, vids,
                  xy: np.ndarray) -> None:  # fmt: skip
        """`add` for each cause of `names` (code -> cause) in `codes` [n] (a code not in `names`: no event), in
        the order of the codes, each cause's vehicles in their order in `vids` [n] (at `xy` [n, 2]): the rows
        a call of `add` per cause would give, in one write. Codes are never negative."""
        codes = np.asarray(codes, dtype=np.int64)
        # (a lookup table and bincount, not np.isin and np.unique: 104 -> 56 us a call with 500 codes, 20 named;
        # a code beyond the table's range names nothing)
        named = np.zeros(max(names, default=0) + 2, dtype=bool)  # [C + 2] (the last: every code out of range)
        named[list(names)] = True
        at = np.flatnonzero(named[np.minimum(codes, len(named) - 1)])  # (np.minimum: np.clip's wrapper costs more)
        if not len(at):
            return
        at = at[np.argsort(codes[at], kind="stable")]
        counts = np.bincount(codes[at])
        for c in np.flatnonzero(counts).tolist():
            self.counts[kind][names[c]] += int(counts[c])
        self._write(kind, time_s, [vids[j] for j in at.tolist()], map(names.__getitem__, codes[at].tolist()),
                    np.asarray(xy, dtype=np.float64).reshape(-1, 2)[at])  # fmt: skip

    def _write(self, kind: str, time_s: float, vids, causes, xy: np.ndarray) -> None:
        """Stream one row per vehicle in `vids` [n], with its cause from `causes` and its place `xy` [n, 2]."""
        if self._f is None:
            return
        t = f"{time_s:.2f}"
        try:
            self._f.writelines(f"{t},{vid},{kind},{cause},{p[0]:.2f},{p[1]:.2f}\n"
                               for vid, cause, p in zip(vids, causes, xy.tolist()))  # fmt: skip
        except OSError as e:
            self._discard()
            raise OSError(e.errno, e.strerror, str(self.path)) from None

    def close(self) -> None:
        """Flush and rename the file into place (idempotent). A file that could not be written whole
        (disk full) is removed, never renamed into place."""
        if self._f is None:
            return
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
        except OSError as e:
            self._discard()
            raise OSError(e.errno, e.strerror, str(self.path)) from None
        self._f = None
        os.replace(self._part, self.path)

    def _discard(self) -> None:
        f, self._f = self._f, None
        try:
            f.close()
        except OSError:
            pass  # its buffer could not be written either: the file goes anyway
        self._part.unlink(missing_ok=True)
