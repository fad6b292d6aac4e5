"""Which vehicles the model drives: `--learned all | none | type:<vType> | class:<vClass> | ratio:<r> | ids:<regex>`.

The choice is made once per vehicle, when it is first seen, and never changes during a run.
`ratio` picks by a seeded hash of the vehicle id, so the same vehicles are chosen on every run
with the same seed, whatever the order in which they appear.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re

from bridge.errors import InputError

KINDS = ("all", "none", "type", "class", "ratio", "ids")


@dataclasses.dataclass(frozen=True)
class LearnedSelector:
    """A parsed `--learned` selector.

    Attributes:
        kind: one of KINDS.
        value: the vType id, vClass, ratio (as text) or regex; '' for all/none.
        seed: seed of the ratio hash.
    """

    kind: str
    value: str = ""
    seed: int = 0

    @staticmethod
    def parse(spec: str, seed: int = 0) -> LearnedSelector:
        kind, _, value = spec.partition(":")
        if kind in ("all", "none") and not value:
            return LearnedSelector(kind, "", seed)
        if kind not in KINDS or not value:
            raise InputError("--learned", f"unknown selector '{spec}' (use {' | '.join(_FORMS)})")
        if kind == "ratio":
            try:
                r = float(value)
            except ValueError:
                raise InputError("--learned", f"ratio '{value}' is not a number") from None
            if not 0.0 <= r <= 1.0:
                raise InputError("--learned", f"ratio {r} is outside [0, 1]")
        if kind == "ids":
            try:
                re.compile(value)
            except re.error as e:
                raise InputError("--learned", f"bad regex '{value}' ({e})") from None
        return LearnedSelector(kind, value, seed)

    def hash01(self, vid: str) -> float:
        """A uniform number in [0, 1) from the seed and the vehicle id (stable across runs and machines)."""
        digest = hashlib.blake2b(f"{self.seed}:{vid}".encode(), digest_size=8).digest()
        return int.from_bytes(digest, "big") / 2.0**64

    def chooses(self, vid: str, vtype: str, vclass: str) -> bool:
        k = self.kind
        if k == "all":
            return True
        if k == "none":
            return False
        if k == "type":
            return vtype == self.value
        if k == "class":
            return vclass == self.value
        if k == "ratio":
            return self.hash01(vid) < float(self.value)
        return re.fullmatch(self.value, vid) is not None


_FORMS = ("all", "none", "type:<vType id>", "class:<vClass>", "ratio:<0..1>", "ids:<regex>")
