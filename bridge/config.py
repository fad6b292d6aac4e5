"""Run configuration: one frozen dataclass, loaded from YAML whose keys mirror the CLI flags."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import yaml

from bridge.errors import InputError

MAX_TRACK_S = 8.0  # s, the longest `track_s`: the model's plan horizon (T_f = 80 steps of 0.1 s)
MAX_CANDIDATES = 16  # the most samples a replan draws for each learned vehicle (`candidates`)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything `tsdit-sumo run` needs.

    Attributes:
        scenario: path of the .sumocfg.
        policy: who drives the learned vehicles: sumo | cv | tsdit.
        checkpoint: model checkpoint (tsdit); None: the bundled one.
        learned: which vehicles the policy drives (see bridge/select.py).
        steps: model steps to run from the scenario's begin time; None: until `end` or the scenario ends.
        end: end time (s); None: the scenario's own end.
        seed: seed of SUMO, of the learned-vehicle choice and of the model's sampling.
        replan_every: run the model every K steps and follow the plan in between.
        track_s: each step the vehicle takes the plan's mean acceleration over this many seconds ahead
            (the constant acceleration that reaches the plan's point `track_s` ahead along the heading);
            0: the plan's next step itself. See `tracked_speed` in bridge/loop.py for why.
        candidates: samples the model draws for every learned vehicle at each replan; each vehicle
            follows the one whose step the safety layer accepts unchanged and that drives it furthest
            (1, the default: the model's one sample). Needs the safety layer; a policy with one plan per
            scene (sumo, cv) ignores it. See `Loop._choose` for why, and README "More samples" for why
            it is not the default yet.
        move_off: the safety layer starts a learned vehicle that stands on a road where nothing ahead
            holds it and its plan gains less than half its type's acceleration: it gets that
            acceleration for the step, counted as a `move_off` intervention. Without it the layer does
            so only for a vehicle that creeps on a junction's lane it could leave or stands at a
            junction's exit (always, with the layer on: SUMO's drivers drive into such cars). Needs the safety
            layer. See `safety.move_off` for the rule and why, and README "Starting standing cars" for
            why it is not the default.
        gui: run sumo-gui over TraCI.
        port: connect to SUMO over TraCI on this port instead of libsumo.
        out: output folder.
        fcd: write SUMO's FCD output (fcd.xml).
        threads: torch threads (None: torch's default).
        device: torch device of the model.
        sampling_steps: DDIM steps of the model's sampler (None: the checkpoint's own).
        noise_scale: the model sampler's start noise times this, 0..1 (None: the checkpoint's own;
            lower: colder, more alike drivers; 0: one deterministic plan per scene).
        safety: guard each planned step before it is written (off: the model's raw behaviour).
        snap_tolerance_m: a move that SUMO placed farther than this from its target is a hand-back.
        progress: show a progress bar (None: only on a terminal).
        monitor: run the project's own closed-loop checks (box collisions, off-road, red lights)
            and write monitor.json and features.npz.
    """

    scenario: str = ""
    policy: str = "tsdit"
    checkpoint: str | None = None
    learned: str = "all"
    steps: int | None = None
    end: float | None = None
    seed: int = 0
    replan_every: int = 1
    track_s: float = 1.0
    candidates: int = 1
    move_off: bool = False
    gui: bool = False
    port: int | None = None
    out: str = "runs/latest"
    fcd: bool = True
    threads: int | None = None
    device: str = "cpu"
    sampling_steps: int | None = None
    noise_scale: float | None = None
    safety: bool = True
    snap_tolerance_m: float = 3.0
    progress: bool | None = None
    monitor: bool = True

    def validate(self, source: str = "run config") -> RunConfig:
        if not self.scenario:
            raise InputError(source, "no scenario given")
        if self.policy not in ("sumo", "cv", "tsdit"):
            raise InputError(source, f"policy '{self.policy}' is not one of sumo, cv, tsdit")
        if self.steps is not None and self.steps < 1:
            raise InputError(source, f"steps must be at least 1, got {self.steps}")
        if self.replan_every < 1:
            raise InputError(source, f"replan_every must be at least 1, got {self.replan_every}")
        if not 0.0 <= self.track_s <= MAX_TRACK_S:
            raise InputError(source, f"track_s must be within 0..{MAX_TRACK_S:g} (the plan's horizon), got {self.track_s}")
        if not 1 <= self.candidates <= MAX_CANDIDATES:
            raise InputError(source, f"candidates must be within 1..{MAX_CANDIDATES}, got {self.candidates}")
        if self.sampling_steps is not None and self.sampling_steps < 1:
            raise InputError(source, f"sampling_steps must be at least 1, got {self.sampling_steps}")
        if self.noise_scale is not None and not 0.0 <= self.noise_scale <= 1.0:
            raise InputError(source, f"noise_scale must be within 0..1, got {self.noise_scale}")
        if self.threads is not None and self.threads < 1:
            raise InputError(source, f"threads must be at least 1, got {self.threads}")
        if self.snap_tolerance_m <= 0:
            raise InputError(source, f"snap_tolerance_m must be positive, got {self.snap_tolerance_m}")
        return self


def _coerce(source: str, name: str, value: Any, default: Any) -> Any:
    """Check a YAML value against the field's default type (None-able fields accept null)."""
    types = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}
    if value is None:
        return None
    want = type(default) if default is not None else None
    field_type = {f.name: f.type for f in dataclasses.fields(RunConfig)}[name]
    if want is None:  # None default: infer from the annotation text
        want = int if "int" in field_type else float if "float" in field_type else str if "str" in field_type else bool
    if want is not bool and isinstance(value, bool):
        raise InputError(source, f"'{name}' must be {want.__name__}, got {value!r}")
    if not isinstance(value, types[want]):
        raise InputError(source, f"'{name}' must be {want.__name__}, got {type(value).__name__} {value!r}")
    return float(value) if want is float else value


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; raise InputError naming the file on anything else."""
    p = Path(path)
    if not p.is_file():
        raise InputError(str(p), "no such file")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(str(p), f"malformed YAML ({first})") from None
    if data is None:
        raise InputError(str(p), "the file is empty")
    if not isinstance(data, dict):
        raise InputError(str(p), f"expected a mapping of options, got {type(data).__name__}")
    return data


def run_config(yaml_path: str | None, overrides: dict[str, Any]) -> RunConfig:
    """RunConfig from defaults, then the YAML file, then explicit overrides (flags given on the CLI)."""
    defaults = RunConfig()
    values: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(RunConfig)}
    if yaml_path:
        data = load_yaml(yaml_path)
        for key, value in data.items():
            name = str(key).replace("-", "_")
            if name not in names:
                raise InputError(str(yaml_path), f"unknown key '{key}' (known: {', '.join(sorted(names))})")
            values[name] = _coerce(str(yaml_path), name, value, getattr(defaults, name))
    values.update({k: v for k, v in overrides.items() if v is not None})
    return dataclasses.replace(defaults, **values).validate(str(yaml_path) if yaml_path else "command line")
