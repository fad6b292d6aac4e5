#!/usr/bin/env python3
"""Soak: a bundled network with continuous demand, learned agents, for an hour of simulated time.

Reports memory (RSS) and step time at the start and at the end, and over the part of the run whose
load (vehicles in the network) is steady (no growth beyond noise expected there), collisions and
interventions, as JSON (and a PNG of RSS and step time over the run):

    python tools/soak.py [--network grid] [--sim-hours 1.0] [--policy tsdit] [--no-safety] [--out runs/soak]
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np

from bridge.config import RunConfig
from bridge.loop import Loop
from bridge.network import default_cache_dir
from bridge.session import sumo_home

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("soak")


def rss_mb() -> float:
    """Current resident set size (MB), from /proc (ru_maxrss is the peak, not the current value)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def soak_scenario(network: str, seconds: float, seed: int = 7) -> Path:
    """The bundled network with `seconds` of random demand (randomTrips.py, seeded), cached."""
    net = ROOT / "networks" / network / f"{network}.net.xml"
    root = default_cache_dir() / "soak" / f"{network}-{int(seconds)}-s{seed}"
    cfg = root / "soak.sumocfg"
    if cfg.is_file():
        return cfg
    root.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [sys.executable, str(sumo_home() / "tools" / "randomTrips.py"), "-n", str(net), "-o", "soak.trips.xml",
         "-r", "soak.rou.xml", "--seed", str(seed), "-b", "0", "-e", str(seconds), "-p", "2.0",
         "--fringe-factor", "10", "--validate", "--trip-attributes", 'departLane="best" departSpeed="max"'],
        cwd=root, check=True, capture_output=True,
    )  # fmt: skip
    cfg.write_text(f'<configuration><input><net-file value="{net}"/><route-files value="soak.rou.xml"/></input>'
                   f'<time><begin value="0"/><step-length value="0.1"/></time></configuration>\n')  # fmt: skip
    return cfg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--network", default="grid", choices=["grid", "arterial", "highway", "roundabout"])
    ap.add_argument("--sim-hours", type=float, default=1.0)
    ap.add_argument("--policy", default="tsdit", choices=["tsdit", "cv", "sumo"])
    ap.add_argument("--replan-every", type=int, default=5)
    ap.add_argument("--no-safety", dest="safety", action="store_false",
                    help="the model's raw driving (no jams: a steady load for the memory and step-time check)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "soak"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    seconds = args.sim_hours * 3600.0
    steps = int(round(seconds / 0.1))
    cfg = RunConfig(scenario=str(soak_scenario(args.network, seconds)), policy=args.policy, steps=steps,
                    replan_every=args.replan_every, out=args.out, fcd=False, progress=None,
                    safety=args.safety)  # fmt: skip
    every = 600  # a sample each simulated minute
    samples: list[dict] = []

    last = {"vehicle_steps": 0}

    def on_step(k: int, st) -> None:
        if k % every == 0:
            ring = st.ring[np.arange(k - every, k) % len(st.ring), -1] * 1e3
            # vehicles in the network on average over the minute: step time grows with them, not with time
            present = (st.vehicle_steps - last["vehicle_steps"]) / every
            last["vehicle_steps"] = st.vehicle_steps
            samples.append({"step": k, "sim_min": k * 0.1 / 60, "rss_mb": round(rss_mb(), 1),
                            "step_ms_median": round(float(np.median(ring)), 3), "vehicles_seen": len(st.seen),
                            "vehicles_present": round(present, 1)})  # fmt: skip

    summary = Loop(cfg, on_step=on_step).run()
    n = max(1, len(samples) // 6)
    start, end = samples[1 : 1 + n], samples[-n:]  # skip the first (warm-up) minute
    report = {
        "network": args.network, "policy": args.policy, "safety": args.safety, "sim_hours": args.sim_hours,
        "replan_every": args.replan_every, "steps": summary["steps"], "wall_s": summary["wall_s"],
        "start": {k: _mean(start, f) for k, f in (("rss_mb", "rss_mb"), ("step_ms", "step_ms_median"),
                                                   ("vehicles", "vehicles_present"))},
        "end": {k: _mean(end, f) for k, f in (("rss_mb", "rss_mb"), ("step_ms", "step_ms_median"),
                                               ("vehicles", "vehicles_present"))},
        "steady": steady_load(samples, n),
        "collisions": summary["events"]["collisions"], "teleports": summary["events"]["teleports"],
        "interventions": summary["events"]["interventions"], "handbacks": summary["events"]["handbacks"],
        "learned_vehicle_steps": summary["learned_vehicle_steps"], "samples": samples,
    }  # fmt: skip
    out = Path(args.out)
    monitor = out / "monitor.json"
    if monitor.is_file():
        # the monitor keeps its feature samples (features.npz) up to a fixed cap of rows: a bounded
        # part of the memory growth, which stops when the cap is reached
        report["monitor_features"] = json.loads(monitor.read_text()).get("features")
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    _plot(samples, out / "soak.png")
    sys.stdout.write(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=2) + "\n")
    return 0


def _mean(samples: list[dict], key: str) -> float:
    return round(float(np.mean([x[key] for x in samples])), 3)


def steady_load(samples: list[dict], n: int, within: float = 0.1) -> dict | None:
    """Memory and step time over the part of the run whose load is steady: from the first sample with
    at least (1 - within) of the final vehicle count (the mean of the last `n` samples) to the end.
    Step time and memory follow the number of vehicles, so a leak shows as growth at a steady load;
    start-to-end figures of a run whose traffic builds up show the load instead."""
    if len(samples) < 2 * n:
        return None
    final = float(np.mean([x["vehicles_present"] for x in samples[-n:]]))
    first = next(i for i, x in enumerate(samples) if x["vehicles_present"] >= (1.0 - within) * final)
    if first >= len(samples) - n:
        return None  # the load was still growing at the end
    a, b = samples[first : first + n], samples[-n:]
    return {"from_min": samples[first]["sim_min"], "minutes": samples[-1]["sim_min"] - samples[first]["sim_min"],
            "vehicles": [_mean(a, "vehicles_present"), _mean(b, "vehicles_present")],
            "rss_mb": [_mean(a, "rss_mb"), _mean(b, "rss_mb")], "step_ms": [_mean(a, "step_ms_median"), _mean(b, "step_ms_median")],
            "rss_growth_mb": round(_mean(b, "rss_mb") - _mean(a, "rss_mb"), 1)}  # fmt: skip


def _plot(samples: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [s["sim_min"] for s in samples]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(t, [s["rss_mb"] for s in samples])
    ax[0].set(xlabel="simulated minutes", ylabel="RSS (MB)", title="memory")
    ax[1].plot(t, [s["step_ms_median"] for s in samples])
    ax[1].set(xlabel="simulated minutes", ylabel="ms per step (median over a minute)", title="step time")
    if all("vehicles_present" in s for s in samples):
        twin = ax[1].twinx()
        twin.plot(t, [s["vehicles_present"] for s in samples], color="tab:gray", linestyle="--")
        twin.set_ylabel("vehicles in the network (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
