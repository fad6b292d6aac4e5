"""`tsdit-sumo regress SUITE.yaml`: scenarios x seeds x policies against a stored baseline.

A suite (YAML, paths relative to the suite file):

    name: bundled                      # optional, default: the file's stem
    steps: 600                         # model steps per run
    seeds: [0]
    policies: [sumo, cv]
    learned: all                       # optional selector (bridge/select.py)
    replan_every: 1                    # optional
    track_s: null                      # optional: seconds of each plan followed (null: the run's default)
    candidates: null                   # optional, for tsdit: samples per learned vehicle (null: the run's default)
    move_off: false                    # optional: the safety layer starts standing learned cars (`run --move-off`)
    checkpoint: null                   # optional, for tsdit
    sampling_steps: null               # optional, for tsdit: the sampler's DDIM steps (null: the checkpoint's)
    noise_scale: null                  # optional, for tsdit: its start-noise scale, 0..1 (null: the checkpoint's)
    scenarios:                         # paths, or {path, name}
      - grid/grid.sumocfg
    metrics:                           # dotted path -> tolerance
      events.collisions: {abs: 2, worse: higher}
      traffic.mean_speed_mps: {rel: 0.05, worse: lower}
      monitor.all.collisions: {abs: 2, rel: 0.2, worse: higher}

A metric path starting with `monitor.` is read from the run's monitor.json, any other from its
summary.json; a `{"value", "valid"}` leaf gives its value. A metric regressed when the new value is
worse than the baseline by more than the tolerance, max(abs, rel * |baseline|) (abs and rel default
to 0), in the `worse` direction; a value that is missing on one side only, a case without a
baseline and a case that failed are regressions too.

Every case runs headless in its own spawned process (libsumo allows one simulation per process),
writing into out/<case>/. A worker that raises or dies is reported with its error; the other cases
finish. Outputs: report.json (numbers only in `cases`, wall times apart in `timing`, so two runs of
one suite give identical `cases`), report.md and report.png. Exit codes: 0 nothing regressed, 1
something did, 2 bad input.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.errors import InputError

log = logging.getLogger(__name__)

BASELINE_FORMAT = 1
SUITE_KEYS = {"name", "description", "steps", "seeds", "policies", "learned", "replan_every", "track_s", "candidates",
              "move_off", "checkpoint", "sampling_steps", "noise_scale", "scenarios", "metrics"}  # fmt: skip
TOLERANCE_KEYS = {"abs", "rel", "worse"}
POLICIES = ("sumo", "cv", "tsdit")


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """Allowed change of one metric.

    Attributes:
        abs: absolute slack, in the metric's unit.
        rel: relative slack, as a fraction of |baseline|.
        worse: "higher" (larger is worse, e.g. collisions) or "lower" (e.g. mean speed).
    """

    abs: float = 0.0
    rel: float = 0.0
    worse: str = "higher"

    def allowed(self, base: float) -> float:
        return max(self.abs, self.rel * abs(base))

    def regressed(self, base: float, new: float) -> bool:
        slack = self.allowed(base) + 1e-9
        return new > base + slack if self.worse == "higher" else new < base - slack


@dataclasses.dataclass(frozen=True)
class Case:
    """One run of the suite: a scenario, a seed and a policy."""

    name: str
    scenario: str  # absolute path of the .sumocfg
    seed: int
    policy: str
    steps: int
    learned: str
    replan_every: int
    checkpoint: str | None
    threads: int | None = None  # torch threads of the case's process (set from -j: cores / jobs)
    sampling_steps: int | None = None  # the model sampler's DDIM steps (None: the checkpoint's)
    noise_scale: float | None = None  # the model sampler's start-noise scale (None: the checkpoint's)
    track_s: float | None = None  # seconds of each plan the loop follows (None: RunConfig's default)
    candidates: int | None = None  # the model's samples per learned vehicle (None: RunConfig's default)
    move_off: bool = False  # the safety layer starts standing learned vehicles (RunConfig.move_off)


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    path: Path
    cases: tuple[Case, ...]
    metrics: dict[str, Tolerance]


def _int_list(src: str, key: str, value) -> list[int]:
    value = [value] if isinstance(value, int) and not isinstance(value, bool) else value
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise InputError(src, f"'{key}' must be an integer or a non-empty list of integers")
    return value


def load_suite(path: str | Path) -> Suite:
    """Parse and check a suite file; InputError (one line) on anything wrong."""
    from bridge.config import load_yaml

    p = Path(path)
    data = load_yaml(p)
    src = str(p)
    unknown = sorted(set(map(str, data)) - SUITE_KEYS)
    if unknown:
        raise InputError(src, f"unknown key '{unknown[0]}' (known: {', '.join(sorted(SUITE_KEYS))})")
    for key in ("scenarios", "metrics", "steps"):
        if key not in data:
            raise InputError(src, f"missing key '{key}'")
    steps = data["steps"]
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise InputError(src, f"'steps' must be a positive integer, got {steps!r}")
    seeds = _int_list(src, "seeds", data.get("seeds", [0]))
    policies = data.get("policies", ["sumo"])
    policies = [policies] if isinstance(policies, str) else policies
    if not isinstance(policies, list) or not policies or any(q not in POLICIES for q in policies):
        raise InputError(src, f"'policies' must list some of {', '.join(POLICIES)}, got {policies!r}")
    learned = data.get("learned", "all")
    if not isinstance(learned, str):
        raise InputError(src, f"'learned' must be a string, got {learned!r}")
    from bridge.select import LearnedSelector

    try:
        LearnedSelector.parse(learned)
    except InputError as e:
        raise InputError(src, e.problem) from None
    replan = data.get("replan_every", 1)
    if not isinstance(replan, int) or isinstance(replan, bool) or replan < 1:
        raise InputError(src, f"'replan_every' must be a positive integer, got {replan!r}")
    sampling_steps, noise_scale = data.get("sampling_steps"), data.get("noise_scale")
    if sampling_steps is not None and (not isinstance(sampling_steps, int) or isinstance(sampling_steps, bool)
                                       or sampling_steps < 1):  # fmt: skip
        raise InputError(src, f"'sampling_steps' must be a positive integer, got {sampling_steps!r}")
    if noise_scale is not None and (isinstance(noise_scale, bool) or not isinstance(noise_scale, (int, float))
                                    or not 0.0 <= noise_scale <= 1.0):  # fmt: skip
        raise InputError(src, f"'noise_scale' must be a number within 0..1, got {noise_scale!r}")
    from bridge.config import MAX_TRACK_S

    track_s = data.get("track_s")
    if track_s is not None and (isinstance(track_s, bool) or not isinstance(track_s, (int, float))
                                or not 0.0 <= track_s <= MAX_TRACK_S):  # fmt: skip
        raise InputError(src, f"'track_s' must be a number within 0..{MAX_TRACK_S:g}, got {track_s!r}")
    from bridge.config import MAX_CANDIDATES

    candidates = data.get("candidates")
    if candidates is not None and (not isinstance(candidates, int) or isinstance(candidates, bool)
                                   or not 1 <= candidates <= MAX_CANDIDATES):  # fmt: skip
        raise InputError(src, f"'candidates' must be an integer within 1..{MAX_CANDIDATES}, got {candidates!r}")
    move_off = data.get("move_off", False)
    if not isinstance(move_off, bool):
        raise InputError(src, f"'move_off' must be true or false, got {move_off!r}")
    ckpt = data.get("checkpoint")
    if ckpt is not None:
        ckpt = str((p.parent / str(ckpt)).resolve())
    scen = data["scenarios"]
    if not isinstance(scen, list) or not scen:
        raise InputError(src, "'scenarios' must be a non-empty list")
    scenarios: list[tuple[str, Path]] = []
    for item in scen:
        if isinstance(item, str):
            rel, label = item, None
        elif isinstance(item, dict) and set(item) <= {"path", "name"} and isinstance(item.get("path"), str):
            rel, label = item["path"], item.get("name")
        else:
            raise InputError(src, f"scenario entry {item!r} must be a path or {{path, name}}")
        f = (p.parent / rel).resolve()
        if not f.is_file():
            raise InputError(src, f"scenario '{rel}' does not exist ({f})")
        scenarios.append((str(label or Path(rel).name.split(".")[0]), f))
    labels = [s[0] for s in scenarios]
    if len(set(labels)) != len(labels):
        raise InputError(src, f"scenario names are not unique: {labels} (give each a 'name')")
    mets = data["metrics"]
    if not isinstance(mets, dict) or not mets:
        raise InputError(src, "'metrics' must be a non-empty mapping of metric path -> tolerance")
    metrics: dict[str, Tolerance] = {}
    for name, tol in mets.items():
        if not isinstance(tol, dict):
            raise InputError(src, f"metric '{name}': tolerance must be a mapping {{abs|rel, worse}}")
        bad = sorted(set(map(str, tol)) - TOLERANCE_KEYS)
        if bad:
            raise InputError(src, f"metric '{name}': unknown key '{bad[0]}' (known: abs, rel, worse)")
        if "abs" not in tol and "rel" not in tol:
            raise InputError(src, f"metric '{name}': give 'abs' or 'rel'")
        worse = tol.get("worse", "higher")
        if worse not in ("higher", "lower"):
            raise InputError(src, f"metric '{name}': worse must be 'higher' or 'lower', got {worse!r}")
        vals = {}
        for k in ("abs", "rel"):
            v = tol.get(k, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise InputError(src, f"metric '{name}': {k} must be a number >= 0, got {v!r}")
            vals[k] = float(v)
        metrics[str(name)] = Tolerance(vals["abs"], vals["rel"], worse)
    cases = tuple(
        Case(f"{label}-{pol}-s{seed}", str(f), seed, pol, steps, learned, replan, ckpt,
             sampling_steps=sampling_steps, noise_scale=None if noise_scale is None else float(noise_scale),
             track_s=None if track_s is None else float(track_s), candidates=candidates, move_off=move_off)
        for label, f in scenarios
        for pol in policies
        for seed in seeds
    )
    return Suite(str(data.get("name") or p.stem), p, cases, metrics)


# ---- running ------------------------------------------------------------------------------------


def run_case(case: Case, out_dir: str) -> dict:
    """Worker (its own process): run one case into out_dir -> {"summary", "monitor"}."""
    from bridge.config import RunConfig
    from bridge.monitor import run_with_monitor

    track = {} if case.track_s is None else {"track_s": case.track_s}
    if case.candidates is not None:
        track["candidates"] = case.candidates
    cfg = RunConfig(
        scenario=case.scenario, policy=case.policy, checkpoint=case.checkpoint, learned=case.learned,
        steps=case.steps, seed=case.seed, replan_every=case.replan_every, out=out_dir, fcd=False,
        progress=False, threads=case.threads, sampling_steps=case.sampling_steps, noise_scale=case.noise_scale,
        move_off=case.move_off, **track,
    ).validate(case.name)  # fmt: skip
    summary = run_with_monitor(cfg)
    mon = Path(out_dir) / "monitor.json"
    return {"summary": summary, "monitor": json.loads(mon.read_text()) if mon.is_file() else None}


def _guarded(fn: Callable, case: Case, out_dir: str) -> dict:
    """Run fn in the worker and turn an exception into a result with its error (one line + trace)."""
    t0 = time.perf_counter()
    try:
        res = fn(case, out_dir)
        return {"ok": True, **res, "wall_s": time.perf_counter() - t0}
    except BaseException as e:  # noqa: BLE001 - every failure of a case is reported, never fatal
        return {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0],
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0}  # fmt: skip


def _run_local(cases, out: Path, jobs: int, fn: Callable) -> dict[str, dict]:
    """Run every case in spawned worker processes; a worker that dies breaks the pool, so the
    cases in flight are retried one at a time in fresh pools to find which one died."""
    ctx = multiprocessing.get_context("spawn")
    results: dict[str, dict] = {}
    todo = list(cases)
    with cf.ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=ctx) as pool:
        futs = {pool.submit(_guarded, fn, c, str(out / c.name)): c for c in todo}
        for fut in cf.as_completed(futs):
            c = futs[fut]
            try:
                results[c.name] = fut.result()
            except cf.process.BrokenProcessPool:
                pass  # retried alone below
    for c in todo:
        if c.name in results:
            continue
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            try:
                results[c.name] = pool.submit(_guarded, fn, c, str(out / c.name)).result()
            except cf.process.BrokenProcessPool:
                results[c.name] = {
                    "ok": False,
                    "error": "the worker process died (no result)",
                    "wall_s": None,
                }
    return results


def _run_ray(cases, out: Path, address: str, fn: Callable) -> dict[str, dict]:
    try:
        import ray
    except ImportError:
        raise InputError("--ray", "ray is not installed (pip install 'tsdit-sumo[ray]')") from None
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=0)(_guarded)
    refs = {c.name: remote.remote(fn, c, str(out / c.name)) for c in cases}
    results = {}
    for name, ref in refs.items():
        try:
            results[name] = ray.get(ref)
        except Exception as e:  # noqa: BLE001 - a lost worker is a failed case
            results[name] = {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0], "wall_s": None}
    return results


# ---- comparing ----------------------------------------------------------------------------------


def lookup(result: dict, path: str) -> float | None:
    """Value of a dotted metric path in a case result (monitor.* from monitor.json, else summary)."""
    parts = path.split(".")
    node: Any = result.get("monitor") if parts[0] == "monitor" else result.get("summary")
    for key in parts[1:] if parts[0] == "monitor" else parts:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    if isinstance(node, dict) and "value" in node:
        node = node["value"] if node.get("valid", True) else None
    if isinstance(node, bool) or not isinstance(node, (int, float)) or not math.isfinite(node):
        return None
    return float(node)


def compare(suite: Suite, results: dict[str, dict], baseline: dict | None) -> dict:
    """The report's `cases` block (numbers only) and whether anything regressed."""
    cases: dict[str, dict] = {}
    regressions: list[str] = []
    base_cases = (baseline or {}).get("cases", {})
    for c in suite.cases:
        r = results[c.name]
        entry: dict[str, Any] = {"scenario": c.scenario, "policy": c.policy, "seed": c.seed,
                                 "steps": c.steps, "ok": bool(r["ok"]), "error": r.get("error"),
                                 "metrics": {}}  # fmt: skip
        if not r["ok"]:
            regressions.append(f"{c.name}: failed ({r.get('error')})")
        b = base_cases.get(c.name)
        for name, tol in suite.metrics.items():
            new = lookup(r, name) if r["ok"] else None
            base = None if b is None else b.get(name)
            if not r["ok"]:
                status = "error"
            elif b is None:
                status = "no_baseline"
            elif base is None and new is None:
                status = "pass"
            elif base is None or new is None:
                status = "missing"
            else:
                status = "fail" if tol.regressed(base, new) else "pass"
            if status in ("fail", "missing", "no_baseline"):
                regressions.append(f"{c.name}: {name} baseline {base} new {new} ({status})")
            entry["metrics"][name] = {"baseline": base, "new": new, "status": status,
                                      "allowed": None if base is None else round(tol.allowed(base), 9),
                                      "worse": tol.worse}  # fmt: skip
        entry["pass"] = r["ok"] and all(m["status"] == "pass" for m in entry["metrics"].values())
        cases[c.name] = entry
    return {"cases": cases, "regressions": regressions, "passed": not regressions}


def make_baseline(suite: Suite, results: dict[str, dict]) -> dict:
    return {
        "format": BASELINE_FORMAT,
        "suite": suite.name,
        "cases": {
            c.name: {m: lookup(results[c.name], m) for m in suite.metrics}
            for c in suite.cases
            if results[c.name]["ok"]
        },  # fmt: skip
    }


def write_markdown(path: Path, suite: Suite, report: dict) -> None:
    lines = [f"# Regression report: {suite.name}", "",
             f"Result: **{'PASS' if report['passed'] else 'REGRESSED'}** "
             f"({sum(c['pass'] for c in report['cases'].values())}/{len(report['cases'])} cases pass)", "",
             "| case | metric | baseline | new | allowed | status |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, c in report["cases"].items():
        if not c["ok"]:
            lines.append(f"| {name} | (run) | | | | error: {c['error']} |")
        for m, v in c["metrics"].items():
            mark = "pass" if v["status"] == "pass" else f"**{v['status']}**"
            lines.append(f"| {name} | {m} | {v['baseline']} | {v['new']} | {v['allowed']} | {mark} |")
    if report["regressions"]:
        lines += ["", "## Regressions", ""] + [f"- {r}" for r in report["regressions"]]
    path.write_text("\n".join(lines) + "\n")


def plot_report(path: Path, suite: Suite, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(report["cases"])
    mets = list(suite.metrics)
    fig, axes = plt.subplots(
        len(mets), 1, figsize=(max(6, 0.6 * len(names) + 2), 2.4 * len(mets)), squeeze=False
    )
    x = np.arange(len(names))
    for ax, m in zip(axes[:, 0], mets):
        vals = [report["cases"][n]["metrics"][m] for n in names]
        base = [np.nan if v["baseline"] is None else v["baseline"] for v in vals]
        new = [np.nan if v["new"] is None else v["new"] for v in vals]
        ax.bar(x - 0.2, base, 0.4, label="baseline", color="0.6")
        colors = ["tab:green" if v["status"] == "pass" else "tab:red" for v in vals]
        ax.bar(x + 0.2, new, 0.4, label="new", color=colors)
        ax.set_title(m, fontsize=9)
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=30, ha="right", fontsize=7)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def regress(
    suite_path: str | Path,
    out: str | Path,
    baseline_path: str | Path | None = None,
    update_baseline: bool = False,
    jobs: int = 2,
    ray_address: str | None = None,
    case_fn: Callable = run_case,
) -> tuple[int, dict]:
    """Run a suite and compare it with its baseline -> (exit code, report). `case_fn(case, out_dir)`
    is the worker (a module-level function, picklable for the spawned processes)."""
    from bridge.loop import write_json_atomic

    suite = load_suite(suite_path)
    if baseline_path is None:
        baseline_path = suite.path.with_name(f"{suite.path.stem}-baseline.json")
    baseline_path = Path(baseline_path)
    baseline = None
    if baseline_path.is_file():
        try:
            baseline = json.loads(baseline_path.read_text())
        except json.JSONDecodeError as e:
            raise InputError(str(baseline_path), f"malformed JSON ({e})") from None
        if not isinstance(baseline, dict) or not isinstance(baseline.get("cases"), dict):
            raise InputError(str(baseline_path), "not a baseline (no 'cases' mapping)")
    elif not update_baseline:
        raise InputError(str(baseline_path), "no such baseline (run with --update-baseline to create it)")
    if jobs < 1:
        raise InputError("-j", f"must be at least 1, got {jobs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if ray_address:
        results = _run_ray(suite.cases, out, ray_address, case_fn)
    else:
        # torch threads per worker: the cores shared out (two 2-thread workers on 2 cores spin-wait ~50x slower)
        threads = max(1, (os.cpu_count() or 1) // jobs)
        cases = [dataclasses.replace(c, threads=threads) for c in suite.cases]
        results = _run_local(cases, out, jobs, case_fn)
    wall = time.perf_counter() - t0
    if update_baseline:
        write_json_atomic(baseline_path, make_baseline(suite, results))
        log.info("wrote baseline %s", baseline_path)
        baseline = json.loads(baseline_path.read_text())
    cmp = compare(suite, results, baseline)
    report = {
        "suite": suite.name,
        "suite_file": str(suite.path),
        "baseline_file": str(baseline_path),
        "passed": cmp["passed"],
        "regressions": cmp["regressions"],
        "tolerances": {m: dataclasses.asdict(t) for m, t in suite.metrics.items()},
        "cases": cmp["cases"],
        "timing": {
            "wall_s": round(wall, 3),
            "cases_wall_s": {
                n: None if r.get("wall_s") is None else round(r["wall_s"], 3) for n, r in results.items()
            },
        },  # fmt: skip
    }
    write_json_atomic(out / "report.json", report)
    write_markdown(out / "report.md", suite, report)
    plot_report(out / "report.png", suite, report)
    for r in cmp["regressions"]:
        log.warning("regressed: %s", r)
    log.info("%s: %d cases, %s -> %s", suite.name, len(suite.cases),
             "pass" if cmp["passed"] else "REGRESSED", out / "report.md")  # fmt: skip
    return (0 if cmp["passed"] else 1), report


def register(subparsers) -> argparse.ArgumentParser:
    """Add `regress` to the CLI's subparsers; sets func=handler."""
    p = subparsers.add_parser("regress", help="run a regression suite against its baseline")
    p.add_argument("suite", help="suite YAML (scenarios x seeds x policies, metrics with tolerances)")
    p.add_argument("--baseline", help="baseline JSON (default: <suite>-baseline.json beside the suite)")
    p.add_argument("--update-baseline", dest="update_baseline", action="store_true",
                   help="write the baseline from this run")  # fmt: skip
    p.add_argument("-j", "--jobs", type=int, default=2, help="parallel processes")
    p.add_argument("--out", default="runs/regress", help="output folder")
    p.add_argument("--ray", help="run the cases on a Ray cluster at this address")
    p.set_defaults(func=handler)
    return p


def handler(args) -> int:
    code, _ = regress(args.suite, args.out, args.baseline, args.update_baseline, args.jobs, args.ray)
    return code
