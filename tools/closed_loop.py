#!/usr/bin/env python3
"""Closed-loop table for the README: every bundled network x {sumo, cv, tsdit, tsdit --no-safety}.

Each run is `tsdit-sumo run` (through bridge.loop) with `--learned all` (or `--learned SPEC`), in its own process
(libsumo: one simulation per process), two at a time with one torch thread each. Writes
closed_loop.json, closed_loop.md and closed_loop.png (mean speeds and corrections by network) into --out:

    python tools/closed_loop.py [--steps 3000] [--checkpoint PATH] [--sampling-steps N] [--noise-scale S]
                                [--track-s S] [--replan-every K] [--candidates K] [--move-off] [--learned SPEC]
                                [--out runs/closed-loop] [-j 2] [--networks grid ...] [--policies tsdit ...]

`--policies` picks rows from sumo, cv, tsdit and tsdit-nosafety; the native `sumo` run of each network,
which every row is compared with, always runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import logging
import multiprocessing
import sys
from pathlib import Path

from bridge.config import RunConfig

ROOT = Path(__file__).resolve().parents[1]
NETWORKS = ("grid", "arterial", "highway", "roundabout")
# row name -> (policy, safety layer on), in the table's order
ROWS = {"sumo": ("sumo", True), "cv": ("cv", True), "tsdit": ("tsdit", True), "tsdit-nosafety": ("tsdit", False)}


# the flags passed on to every run's RunConfig, as they are
PASSED = ("steps", "checkpoint", "seed", "sampling_steps", "noise_scale", "track_s", "replan_every", "candidates",
          "move_off", "learned")  # fmt: skip


def _one(args: tuple) -> dict:
    network, policy, safety, out, passed = args  # passed: the PASSED flags' values by name
    from bridge.loop import Loop

    name = f"{network}-{policy}{'' if safety else '-nosafety'}"
    cfg = RunConfig(scenario=str(ROOT / "networks" / network / f"{network}.sumocfg"), policy=policy,
                    out=str(Path(out) / name), fcd=False, progress=False, threads=1, safety=safety, **passed)  # fmt: skip
    s = Loop(cfg).run()
    mon = json.loads((Path(cfg.out) / "monitor.json").read_text())
    return {"name": name, "network": network, "policy": policy, "safety": safety, "summary": s, "monitor": mon}


def _row(r: dict, native: dict) -> dict:
    s, m = r["summary"], r["monitor"]
    ev = s["events"]
    lvs = max(s["learned_vehicle_steps"], 1)
    fixes = sum(ev["handbacks"].values()) + sum(ev["interventions"].values())
    tr, nt = s["traffic"], native["summary"]["traffic"]
    rel = lambda a, b: None if a is None or not b else round(100.0 * (a - b) / b, 1)  # noqa: E731
    per = m["learned"]["per_1000_vkm"] if r["policy"] != "sumo" else m["all"]["per_1000_vkm"]
    dt = s["step_length_s"]
    speed = lambda km, steps: round(1000.0 * km / (steps * dt), 3) if steps else None  # noqa: E731  (m/s)
    learned = m["learned"] if r["policy"] != "sumo" else {"vehicle_km": 0.0, "vehicle_steps": 0}
    return {
        "network": r["network"], "policy": r["policy"] + ("" if r["safety"] else " (no safety)"),
        "vehicles": s["vehicles"]["seen"], "learned_vehicle_steps": s["learned_vehicle_steps"],
        "vehicle_km": s["vehicle_km"], "collisions_sumo": ev["collisions"], "teleports": ev["teleports"],
        "collisions_box": (m["learned"] if r["policy"] != "sumo" else m["all"])["collisions"],
        "collisions_per_1000_vkm": per["collisions"]["value"],
        "offroad_per_1000_vkm": per["offroad_events"]["value"],
        "red_light_per_1000_vkm": per["red_light_violations"]["value"],
        "handbacks": ev["handbacks"], "interventions": ev["interventions"],
        "fixes_pct_of_learned_steps": round(100.0 * fixes / lvs, 3) if s["learned_vehicle_steps"] else None,
        "mean_speed_mps": tr["mean_speed_mps"], "mean_speed_vs_native_pct": rel(tr["mean_speed_mps"], nt["mean_speed_mps"]),
        # the monitor's vehicle-km over its vehicle-steps: the learned vehicles' own, and the rest's (SUMO's drivers)
        "learned_mean_speed_mps": speed(learned["vehicle_km"], learned["vehicle_steps"]),
        "sumo_driven_mean_speed_mps": speed(m["all"]["vehicle_km"] - learned["vehicle_km"],
                                            m["all"]["vehicle_steps"] - learned["vehicle_steps"]),
        "throughput_veh_per_h": tr["throughput_veh_per_h"],
        "throughput_vs_native_pct": rel(tr["throughput_veh_per_h"], nt["throughput_veh_per_h"]),
        "ms_per_step": round(1000.0 * s["wall_s"] / max(s["steps"], 1), 2),
    }  # fmt: skip


def plot(path: Path, rows: list[dict], learned: str) -> None:
    """`path` (PNG): per network, each row's mean speed of all traffic (bars; the native run first), with the
    learned vehicles' own mean speed as a dot where they are a subset, and the layer's corrections (% of
    learned steps) written above each learned row's bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    networks = list(dict.fromkeys(r["network"] for r in rows))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(networks), 4))
    for j, policy in enumerate(policies):
        at = {r["network"]: r for r in rows if r["policy"] == policy}
        x = np.arange(len(networks)) + (j - (len(policies) - 1) / 2) * width
        speed = [at[n]["mean_speed_mps"] if n in at else np.nan for n in networks]
        ax.bar(x, speed, width, label=policy, color="black" if policy == "sumo" else None)
        for xi, n in zip(x, networks):
            r = at.get(n)
            if r is None or r["policy"] == "sumo":
                continue
            if learned != "all" and r["learned_mean_speed_mps"] is not None:
                ax.plot(xi, r["learned_mean_speed_mps"], "v", color="white", markeredgecolor="black", markersize=6)
            fixes = r["fixes_pct_of_learned_steps"]
            ax.text(xi, r["mean_speed_mps"], "" if fixes is None else f"{fixes:.1f}%", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(networks)), networks)
    ax.set_ylabel("mean speed of all traffic, m/s")
    extra = "" if learned == "all" else "\ntriangles: the learned vehicles' own mean speed"
    ax.set_title(f"closed loop, --learned {learned}\nlabels: the safety layer's corrections, % of learned steps{extra}",
                 fontsize=8)  # fmt: skip
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "closed-loop"))
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--networks", nargs="*", default=list(NETWORKS))
    ap.add_argument("--policies", nargs="*", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--sampling-steps", type=int, default=None, help="the model's DDIM steps (default: the checkpoint's)")
    ap.add_argument("--noise-scale", type=float, default=None, help="the sampler's start noise scale (default: the checkpoint's)")
    ap.add_argument("--track-s", type=float, default=RunConfig.track_s,
                    help="follow the plan's mean acceleration over this many seconds (0: its next step)")
    ap.add_argument("--replan-every", type=int, default=RunConfig.replan_every, help="run the model every K steps")
    ap.add_argument("--candidates", type=int, default=RunConfig.candidates,
                    help="the model's samples per learned vehicle at each replan (1: one sample)")
    ap.add_argument("--move-off", action=argparse.BooleanOptionalAction, default=RunConfig.move_off,
                    help="the safety layer starts standing learned vehicles that are free to go")
    ap.add_argument("--learned", default="all", help="which vehicles the policy drives (`tsdit-sumo run --learned`)")
    args = ap.parse_args(argv)
    asked = {"sumo", *args.policies}  # the native run: every row is compared with it
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passed = {k: getattr(args, k) for k in PASSED}
    jobs = [(n, p, safe, args.out, passed) for n in args.networks for row, (p, safe) in ROWS.items() if row in asked]
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        results = list(pool.map(_one, jobs))
    native = {r["network"]: r for r in results if r["policy"] == "sumo"}
    rows = [_row(r, native[r["network"]]) for r in results]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: passed[k] for k in PASSED if k != "checkpoint"}  # (the keys closed_loop.json has always had)
    (out / "closed_loop.json").write_text(json.dumps({**settings, "rows": rows}, indent=2) + "\n")
    cols = ["network", "policy", "vehicles", "learned_vehicle_steps", "collisions_sumo", "collisions_box",
            "collisions_per_1000_vkm", "red_light_per_1000_vkm", "offroad_per_1000_vkm", "teleports",
            "fixes_pct_of_learned_steps", "mean_speed_mps", "mean_speed_vs_native_pct", "learned_mean_speed_mps",
            "sumo_driven_mean_speed_mps", "throughput_veh_per_h", "throughput_vs_native_pct"]  # fmt: skip
    fmt = lambda v: "" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))  # noqa: E731
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    (out / "closed_loop.md").write_text("\n".join(md) + "\n")
    plot(out / "closed_loop.png", rows, args.learned)
    sys.stdout.write("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
