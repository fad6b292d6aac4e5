"""`tsdit-sumo bench` / `tools/bench.py`: what each phase of the loop costs, against native SUMO.

Scenarios are built with SUMO's own tools (netgenerate, randomTrips.py), seeded, and cached:
a signalised grid with about 100, 500 and 2,000 vehicles inserted at once at random positions, so
the count holds steady while the bench measures. For each case the bench runs the native SUMO
step alone and the learned loop (read, tensorize, infer, write, sumo) in turns, `rounds` learned
runs between `rounds + 1` native ones, and reports medians and spreads in milliseconds per step
over the pooled steps of each side (`native_before_ms` and `native_after_ms`, the first and last
native runs, show how far the host drifted; turns spread the drift of a shared host over both
sides). The cases take turns too: each round runs every case once, so the ratios between cases
(`scaling`) see the same host. The JSON keys are stable from commit to commit:

{"machine", "torch_threads", "host_probe_ms": {"start", "end"}, "model": {...}, "cases": [{"vehicles",
 "lanes", "replan_every", "native_ms", "learned_ms": {"read", "tensorize", "infer", "write", "sumo",
 "total"}, "spread_ms": {...}, "realtime_factor", "rss_mb", "host_probe_ms", ...}], "generate":
 [{"agents", "sampling_steps", "ms"}], "world_vs_agent_centric": {"agents", "world_ms", "agent_ms",
 "speedup"}, "scaling": {"vehicles_2000_over_500", "lanes_32_over_10"}}

`host_probe_ms` ({"cpu", "memory"}) times fixed work that does not depend on the code under test
(`host_probe_ms()`): on a quiet host it stays put, so a case beside higher figures ran on a slowed
host (a case's figure is the median of the probes before each of its rounds).

`overhead_vs_native_by_round` pairs each learned round's overhead with the two native runs beside it (its
own median over its own steps against theirs): where the host's speed drifts between rounds, their spread
shows how far the pooled `overhead_vs_native` can be trusted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bridge.network import default_cache_dir
from bridge.session import SessionOptions, SumoSession, sumo_environment, sumo_home

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class BenchCase:
    """One benchmark scenario.

    Attributes:
        vehicles: vehicles inserted at t=0 (held at once during the measured steps).
        grid: junctions per side of the signalised grid.
        replan_every: model call every K steps.
        safety: the safety layer on (the default of `tsdit-sumo run`); off, the bridge's own I/O alone.
    """

    vehicles: int
    grid: int = 10
    replan_every: int = 1
    safety: bool = True


def _run(cmd: list[str], cwd: Path) -> None:
    subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, env={**os.environ, **sumo_environment()})


def build_scenario(case: BenchCase, cache: Path | None = None, seed: int = 1) -> Path:
    """A grid of `case.grid`^2 junctions (200 m blocks, 2 lanes, signals) with `case.vehicles` at t=0."""
    root = (cache or default_cache_dir()) / "bench" / f"grid{case.grid}-v{case.vehicles}-s{seed}"
    cfg = root / "bench.sumocfg"
    if cfg.is_file():
        return cfg
    root.mkdir(parents=True, exist_ok=True)
    bin_ = sumo_home() / "bin"
    _run([str(bin_ / "netgenerate"), "--grid", "--grid.number", str(case.grid), "--grid.length", "200",
          "--default.lanenumber", "2", "--tls.guess", "true", "--no-turnarounds", "true",
          "--seed", str(seed), "-o", "bench.net.xml", "--no-warnings", "true"], root)  # fmt: skip
    _run([sys.executable, str(sumo_home() / "tools" / "randomTrips.py"), "-n", "bench.net.xml",
          "-o", "bench.trips.xml", "-r", "bench.rou.xml", "--seed", str(seed), "-b", "0", "-e", "1",
          "-p", f"{1.0 / case.vehicles:.8f}", "--min-distance", "1500", "--validate",
          "--trip-attributes", 'departPos="random" departLane="random" departSpeed="0"'], root)  # fmt: skip
    cfg.write_text(
        "<configuration>\n  <input><net-file value=\"bench.net.xml\"/><route-files value=\"bench.rou.xml\"/></input>\n"
        "  <time><begin value=\"0\"/><step-length value=\"0.1\"/></time>\n</configuration>\n"
    )
    return cfg


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def native_times(cfg: Path, warmup: int, steps: int) -> tuple[np.ndarray, int, int]:
    """SUMO's own step times [steps] (ms) after `warmup` steps with no bridge, mean vehicles, and lanes."""
    with SumoSession(SessionOptions(config=cfg, out_dir=None)) as sim:
        for _ in range(warmup):
            sim.step()
        times, counts = [], []
        for _ in range(steps):
            t = time.perf_counter()
            sim.step()
            times.append(time.perf_counter() - t)
            counts.append(sim.api.vehicle.getIDCount())
        lanes = sim.api.lane.getIDCount()
    return np.asarray(times) * 1e3, int(np.mean(counts)), int(lanes)


def learned_steps(cfg: Path, policy, replan_every: int, warmup: int, steps: int, seed: int = 0,
                  safety: bool = True) -> tuple[np.ndarray, int]:  # fmt: skip
    """The learned loop's phase times [steps, phases + 1] (ms; last column the step's total) after
    `warmup` steps, and its learned vehicle-steps."""
    from bridge.config import RunConfig
    from bridge.loop import Loop

    run_cfg = RunConfig(scenario=str(cfg), policy=policy.name, learned="all", steps=warmup + steps,
                        replan_every=replan_every, out=str(cfg.parent / "out"), fcd=False, progress=False,
                        seed=seed, monitor=False, safety=safety)  # fmt: skip
    loop = Loop(run_cfg, policy=policy)
    loop.run()
    return loop.stats.ring[warmup : warmup + steps] * 1e3, loop.stats.learned_vehicle_steps


def _summary(ring: np.ndarray, learned_vehicle_steps: int) -> dict:
    """Medians and interquartile ranges per phase of `ring` [steps, phases + 1] (ms)."""
    from bridge.loop import PHASES

    med = np.median(ring, axis=0)
    iqr = np.percentile(ring, 75, axis=0) - np.percentile(ring, 25, axis=0)
    names = (*PHASES, "total")
    return {"median": dict(zip(names, np.round(med, 3).tolist())), "iqr": dict(zip(names, np.round(iqr, 3).tolist())),
            "learned_vehicle_steps": learned_vehicle_steps}  # fmt: skip


def _overhead(ring: np.ndarray) -> float:
    """The bridge's overhead (ms a step) of the phase times `ring` [steps, phases + 1]: the medians of `read`,
    `tensorize` and `write`, summed, as the case's `bridge_overhead_ms` is."""
    from bridge.loop import PHASES

    med = np.median(ring, axis=0)
    return float(sum(med[PHASES.index(p)] for p in ("read", "tensorize", "write")))


def _model_and_policy(checkpoint: str | None):
    from bridge.policies import TSDiTPolicy, default_checkpoint

    path = Path(checkpoint) if checkpoint else default_checkpoint()
    if path.is_file():
        return TSDiTPolicy(path), str(path)
    # No trained checkpoint: time a freshly initialised tsdit-s (speed does not depend on the weights).
    from model.config import PRESETS
    from model.tsdit import TSDiT

    policy = TSDiTPolicy.__new__(TSDiTPolicy)
    policy.model, policy.extra, policy.checkpoint = TSDiT(PRESETS["tsdit-s"]).eval(), {}, None
    policy.step_s = float(policy.model.cfg.dt)
    return policy, None


def synthetic_scene(agents: int, lanes: int, seed: int = 0):
    """A random scene of `agents` vehicles on `lanes` straight lane pieces (for generate timing)."""
    from model.scene import LANE_ATTR_DIM, SceneTensors

    g = np.random.default_rng(seed)
    side = 40.0 * np.sqrt(max(agents, lanes) / 4.0)
    xy = g.uniform(-side, side, (agents, 2))
    yaw = g.uniform(-np.pi, np.pi, agents)
    speed = g.uniform(0, 15, agents)
    t = np.arange(-10, 1) * 0.1
    hist_xy = xy[:, None] + (speed[:, None] * t)[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, None]
    state = np.concatenate([hist_xy, np.broadcast_to(yaw[:, None, None], (agents, 11, 1)),
                            np.broadcast_to(speed[:, None, None], (agents, 11, 1))], -1)  # fmt: skip
    start = g.uniform(-side, side, (lanes, 2))
    ang = g.uniform(-np.pi, np.pi, lanes)
    pts = start[:, None] + (np.arange(16) * 2.0)[None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]
    attr = np.zeros((lanes, LANE_ATTR_DIM), np.float32)
    attr[:, 0] = 1
    return SceneTensors.from_numpy(
        agent_state=state, agent_valid=np.ones((agents, 11), bool), agent_size=np.tile([4.5, 1.9], (agents, 1)),
        agent_type=np.zeros(agents, np.int64), predicted=np.ones(agents, bool), lane_xy=pts,
        lane_valid=np.ones((lanes, 16), bool), lane_attr=attr, signal_xy=np.zeros((0, 2)),
        signal_state=np.zeros((0, 11), np.int64), signal_valid=np.zeros(0, bool), origin=np.zeros(2),
    )  # fmt: skip


def time_call(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def host_probe_ms(repeats: int = 9) -> dict[str, float]:
    """Median times (ms) of two fixed pieces of work that do not depend on the code under test: `cpu`,
    Python and numpy on data that fits the caches, and `memory`, a random gather from 16 MB. On a
    quiet host they stay put from run to run; beside a case, higher figures say the host was slowed
    (other tenants) while it ran, and how much (measured: SUMO's native step slows with `memory`)."""
    g = np.random.default_rng(0)
    small, big, idx = g.random(50_000), g.random(2_000_000), g.integers(0, 2_000_000, 500_000)

    def cpu() -> None:
        sum(range(100_000))
        np.sort(small)

    return {"cpu": round(time_call(cpu, repeats), 3), "memory": round(time_call(lambda: big[idx].sum(), repeats), 3)}


def bench_generate(model, sizes: list[int], repeats: int) -> list[dict]:
    """`ms`: as the bridge calls it, on a keyed (static) map whose lane encoding is kept from the
    first call; `ms_uncached`: a scene without a map key, everything encoded on every call."""
    out = []
    for a in sizes:
        scene = synthetic_scene(a, lanes=4 * a)
        keyed = dataclasses.replace(scene, map_key=f"bench-{a}")
        gen = torch.Generator().manual_seed(0)
        ms = time_call(lambda s=keyed, g=gen: model.generate(s, num_samples=1, generator=g), repeats)
        cold = time_call(lambda s=scene, g=gen: model.generate(s, num_samples=1, generator=g), repeats)
        out.append({"agents": a, "lanes": 4 * a, "sampling_steps": int(model.cfg.sampling_steps), "ms": round(ms, 3),
                    "ms_uncached": round(cold, 3)})  # fmt: skip
    return out


def bench_world_vs_agent(model, agents: int, repeats: int) -> dict:
    from model.agent_centric import agent_centric_generate

    scene = synthetic_scene(agents, lanes=4 * agents)
    world = time_call(lambda: model.generate(scene, num_samples=1, generator=torch.Generator().manual_seed(0)), repeats)
    agent = time_call(lambda: agent_centric_generate(model, scene, generator=torch.Generator().manual_seed(0)), 1)
    return {"agents": agents, "world_ms": round(world, 3), "agent_ms": round(agent, 3), "speedup": round(agent / world, 2)}


def default_cases(quick: bool = False) -> list[BenchCase]:
    """The bench's cases: 100, 500 and 2,000 vehicles (not with `quick`), 500 replanning every 5 steps,
    500 on a grid with about 10x the lanes (not with `quick`) and 500 without the safety layer."""
    cases = [BenchCase(v) for v in ((100, 500) if quick else (100, 500, 2000))] + [BenchCase(500, replan_every=5)]
    if not quick:
        cases.append(BenchCase(500, grid=32))  # about 10x the lanes, same vehicles
    return [*cases, BenchCase(500, safety=False)]  # what the safety layer's queries cost


def scaling(cases: list[dict]) -> dict:
    """The issue's growth figures from the cases' totals, where both cases of a ratio ran (else None):
    `vehicles_2000_over_500`, total(2,000) / total(500) on the 10x10 grid replanning every step, and
    `lanes_32_over_10`, total on the 32x32 grid over the 10x10 with the same 500 vehicles."""

    def total(vehicles: int, grid: int) -> float | None:
        for c in cases:
            if c["inserted"] == vehicles and c["grid"] == grid and c["replan_every"] == 1 and c["safety"]:
                return c["learned_ms"]["total"]
        return None

    def ratio(a: float | None, b: float | None) -> float | None:
        return round(a / b, 3) if a and b else None

    base = total(500, 10)
    return {"vehicles_2000_over_500": ratio(total(2000, 10), base), "lanes_32_over_10": ratio(total(500, 32), base)}


def run_bench(quick: bool = False, checkpoint: str | None = None, threads: int | None = None,
              cases: list[BenchCase] | None = None, rounds: int | None = None) -> dict:  # fmt: skip
    """Every case's native and learned figures (`cases`, default `default_cases(quick)`), `generate`
    alone and the world- against agent-centric comparison. `rounds`: learned runs per case, each
    between two native ones (default 3; 1 with `quick`)."""
    if threads:
        torch.set_num_threads(threads)
    policy, ck = _model_and_policy(checkpoint)
    model = policy.model
    warmup, steps = (10, 20) if quick else (30, 100)
    rounds = rounds or (1 if quick else 3)
    cases = default_cases(quick) if cases is None else cases
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
              "torch_threads": torch.get_num_threads(), "quick": quick,
              "host_probe_ms": {"start": host_probe_ms()},  # {"cpu", "memory"} each
              "rounds": rounds,
              "model": {"checkpoint": ck, "preset_params": model.num_parameters(),
                        "sampling_steps": int(model.cfg.sampling_steps)},
              "cases": []}  # fmt: skip
    # Every case takes its turn in every round (a native run, then a learned one), after one native run
    # of each: a host whose speed drifts during the bench moves every case alike, so the ratios between
    # cases (2,000 against 500 vehicles, 32x32 against 10x10) are as fair as each case's own overhead.
    cfgs = [build_scenario(case) for case in cases]
    probes = [[host_probe_ms()] for _ in cases]
    natives, rings, vehicle_steps, counts, lanes_of, rss = [], [[] for _ in cases], [0] * len(cases), [], [], []
    for cfg in cfgs:
        native, count, lanes = native_times(cfg, warmup, steps)
        natives.append([native])
        counts.append(count)
        lanes_of.append(lanes)
    for r in range(rounds):
        for c, (case, cfg) in enumerate(zip(cases, cfgs)):
            if r:
                probes[c].append(host_probe_ms())
            ring, vehicle_steps[c] = learned_steps(cfg, policy, case.replan_every, warmup, steps, safety=case.safety)
            rings[c].append(ring)
            if r == 0:  # the process's peak after the case's first learned run (cases run in order)
                rss.append(_rss_mb())
            natives[c].append(native_times(cfg, warmup, steps)[0])
    for c, case in enumerate(cases):
        pooled = np.concatenate(rings[c])
        lm = _summary(pooled, vehicle_steps[c])
        before, after = natives[c][0], natives[c][-1]
        q = np.percentile(np.concatenate(natives[c]), [25, 50, 75])
        nat, nat_iqr = float(q[1]), float(q[2] - q[0])
        total = lm["median"]["total"]
        overhead = _overhead(pooled)
        probe = {k: round(float(np.median([p[k] for p in probes[c]])), 3) for k in ("cpu", "memory")}
        by_round = [round(_overhead(ring) / float(np.median(np.concatenate(natives[c][r : r + 2]))), 3)
                    for r, ring in enumerate(rings[c])]  # fmt: skip
        result["cases"].append({
            "vehicles": counts[c], "inserted": case.vehicles, "grid": case.grid, "lanes": lanes_of[c],
            "replan_every": case.replan_every, "safety": case.safety, "native_ms": round(nat, 3), "native_iqr_ms": round(nat_iqr, 3),
            "native_before_ms": round(float(np.median(before)), 3), "native_after_ms": round(float(np.median(after)), 3),
            "learned_ms": lm["median"], "spread_ms": lm["iqr"],
            "bridge_overhead_ms": round(overhead, 3), "overhead_vs_native": round(overhead / nat, 3) if nat else None,
            "overhead_vs_native_by_round": by_round,
            "realtime_factor": round(100.0 / total, 3) if total else None, "rss_mb": round(rss[c], 1),
            "host_probe_ms": probe,
        })  # fmt: skip
        log.info("case %s: %s", case, result["cases"][-1])
    result["scaling"] = scaling(result["cases"])
    reps = 3 if quick else 7
    result["generate"] = bench_generate(model, [100, 500] if quick else [100, 500, 2000], reps)
    result["world_vs_agent_centric"] = bench_world_vs_agent(model, 50 if quick else 200, reps)
    result["host_probe_ms"]["end"] = host_probe_ms()
    return result


def plot_bench(path: Path, result: dict) -> None:
    """`path` (PNG): each case's bridge overhead (read, tensorize, write; ms per step) stacked beside
    SUMO's native step, with their ratio and the whole step's total; and `generate` time against
    agents."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = result["cases"]
    phases = ("read", "tensorize", "write")
    colors = dict(zip(phases, ("tab:blue", "tab:cyan", "tab:green")))
    fig, (ax, ag) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2.2, 1]})
    x = np.arange(len(cases))
    bottom = np.zeros(len(cases))
    for ph in phases:
        v = np.array([c["learned_ms"][ph] for c in cases])
        ax.bar(x - 0.2, v, 0.4, bottom=bottom, color=colors[ph], label=ph)
        bottom += v
    ax.bar(x + 0.2, [c["native_ms"] for c in cases], 0.4, color="black", label="native SUMO step")
    for xi, c in zip(x, cases):
        ax.text(xi - 0.2, bottom[xi], f"{c['overhead_vs_native']:.2f}x\ntotal {c['learned_ms']['total']:.0f}",
                ha="center", va="bottom", fontsize=7)  # fmt: skip
    ax.set_xticks(x, [f"{c['vehicles']} veh\n{c['grid']}x{c['grid']}, every {c['replan_every']}"
                      f"{'' if c['safety'] else chr(10) + 'no safety'}" for c in cases], fontsize=7)  # fmt: skip
    ax.set_ylabel("ms per step (median)")
    ax.set_ylim(0, 1.2 * max(float(bottom.max()), max(c["native_ms"] for c in cases)))
    ax.set_title("bridge overhead against SUMO's own step (label: ratio, whole step's total ms)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    gen = result["generate"]
    ag.plot([g["agents"] for g in gen], [g["ms"] for g in gen], "o-", label="keyed map (the bridge's path)")
    ag.plot([g["agents"] for g in gen], [g["ms_uncached"] for g in gen], "s--", label="no map key")
    ag.set_xlabel("agents")
    ag.set_ylabel("generate, ms")
    steps = gen[0]["sampling_steps"] if gen else "?"
    ag.set_title(f"generate(), tsdit-s, {steps} sampling steps", fontsize=9)
    ag.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def register(sub) -> None:
    p = sub.add_parser("bench", help="time every phase of the loop against native SUMO (JSON)")
    p.add_argument("--quick", action="store_true", help="small cases, under a minute")
    p.add_argument("--checkpoint", help="model checkpoint (default: the bundled one)")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--rounds", type=int, help="learned runs per case, in turns with native ones (default 3; quick 1)")
    p.add_argument("--vehicles", type=int, action="append",
                   help="only the cases of this many vehicles (repeat for several)")
    p.add_argument("--out", help="also write the JSON here (and a plot beside it, .png)")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    cases = default_cases(args.quick)
    if args.vehicles:
        cases = [c for c in cases if c.vehicles in args.vehicles]
        if not cases:
            sizes = ", ".join(str(v) for v in sorted({c.vehicles for c in default_cases(args.quick)}))
            sys.stderr.write(f"bench: --vehicles {args.vehicles[0]}: no such case (cases of {sizes} vehicles)\n")
            return 2
    result = run_bench(args.quick, args.checkpoint, args.threads, cases=cases, rounds=args.rounds)
    text = json.dumps(result, indent=2)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        plot_bench(out.with_suffix(".png"), result)
    sys.stdout.write(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["bench", *(argv if argv is not None else sys.argv[1:])])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)
