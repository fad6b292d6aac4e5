#!/usr/bin/env python3
"""Regenerate the bundled SUMO scenarios (and, optionally, larger training scenarios).

Every scenario is a folder ``<out>/<name>/`` holding ``<name>.net.xml``, ``<name>.rou.xml`` and
``<name>.sumocfg``.  Generation is deterministic: all random number generators get fixed seeds and the
"generated on <date> ..." header comments that SUMO's tools write (which carry the date, the options and
absolute paths) are replaced by a fixed one, so running the script twice gives byte-identical files.

SUMO is found through the ``eclipse-sumo`` wheel (``import sumo; sumo.SUMO_HOME``); no ``SUMO_HOME``
environment variable is needed by the caller.

Usage::

    python tools/make_networks.py [--out networks] [--only NAME ...] [--training DIR]

``--training DIR`` writes the larger, more varied training scenarios (600 s of demand each) under DIR
instead of the bundled ones; they are not meant to be committed.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import sumo

LOG = logging.getLogger("make_networks")

SUMO_HOME = Path(sumo.SUMO_HOME)
BIN = SUMO_HOME / "bin"
RANDOM_TRIPS = SUMO_HOME / "tools" / "randomTrips.py"

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO_ROOT / "networks"

STEP_LENGTH = 0.1
SUMO_LANE_WIDTH = 3.2  # m, netconvert's default lane width (the networks here set no other)

# Every vehicle departs on the best lane at the highest possible speed.
TRIP_ATTRIBUTES = 'type="mix" departLane="best" departSpeed="max"'

_HEADER_RE = re.compile(r"<!-- generated on .*?-->\n*", re.DOTALL)


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def _env() -> dict[str, str]:
    """Environment for SUMO's binaries and tools: SUMO_HOME taken from the wheel."""
    env = dict(os.environ)
    env["SUMO_HOME"] = str(SUMO_HOME)
    return env


def _run(args: Sequence[str | os.PathLike[str]], cwd: Path) -> None:
    """Run one SUMO program (argument list, no shell); raise with its output if it fails."""
    argv = [str(a) for a in args]
    LOG.debug("running %s", " ".join(argv))
    proc = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, check=False)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise RuntimeError(f"{Path(argv[0]).name} {' '.join(argv[1:])} failed ({proc.returncode}):\n{out}")
    for line in out.splitlines():
        if line.strip() and line.strip() != "Success.":
            LOG.debug("  %s", line)


def _strip_header(path: Path, note: str) -> None:
    """Replace SUMO's time-stamped header comments by one fixed comment (for byte-identical reruns)."""
    text = path.read_text(encoding="utf-8")
    text = _HEADER_RE.sub("", text)
    head = '<?xml version="1.0" encoding="UTF-8"?>\n'
    if text.startswith(head):
        text = text[len(head) :].lstrip("\n")
    path.write_text(f"{head}\n<!-- {note} -->\n\n{text}", encoding="utf-8")


def _write(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8")


def _fmt(x: float) -> str:
    return f"{x:.2f}"


# --------------------------------------------------------------------------------------------------
# plain-XML network builders (netconvert)
# --------------------------------------------------------------------------------------------------


@dataclass
class PlainNet:
    """Plain-XML nodes / edges / connections, written to files and fed to netconvert."""

    nodes: list[str] = field(default_factory=list)
    edges: list[str] = field(default_factory=list)
    connections: list[str] = field(default_factory=list)
    extra_edge_elements: list[str] = field(default_factory=list)

    def node(self, nid: str, x: float, y: float, ntype: str = "priority") -> None:
        self.nodes.append(f'    <node id="{nid}" x="{_fmt(x)}" y="{_fmt(y)}" type="{ntype}"/>')

    def edge(
        self,
        src: str,
        dst: str,
        lanes: int,
        speed: float,
        priority: int,
        eid: str | None = None,
        shape: Sequence[tuple[float, float]] | None = None,
    ) -> str:
        eid = eid or f"{src}_{dst}"
        attrs = (
            f'id="{eid}" from="{src}" to="{dst}" numLanes="{lanes}" speed="{speed:.2f}" priority="{priority}"'
        )
        if shape:
            attrs += ' shape="' + " ".join(f"{_fmt(x)},{_fmt(y)}" for x, y in shape) + '"'
        self.edges.append(f"    <edge {attrs}/>")
        return eid

    def connection(self, src: str, dst: str, from_lane: int, to_lane: int) -> None:
        self.connections.append(
            f'    <connection from="{src}" to="{dst}" fromLane="{from_lane}" toLane="{to_lane}"/>'
        )

    def build(self, net_file: Path, tmp: Path, extra_args: Sequence[str] = ()) -> None:
        nod, edg, con = tmp / "plain.nod.xml", tmp / "plain.edg.xml", tmp / "plain.con.xml"
        _write(nod, "<nodes>\n" + "\n".join(self.nodes) + "\n</nodes>\n")
        _write(edg, "<edges>\n" + "\n".join(self.edges + self.extra_edge_elements) + "\n</edges>\n")
        args: list[str | Path] = [BIN / "netconvert", "--node-files", nod, "--edge-files", edg]
        if self.connections:
            _write(con, "<connections>\n" + "\n".join(self.connections) + "\n</connections>\n")
            args += ["--connection-files", con]
        args += ["--output-file", net_file, "--no-warnings", *extra_args]
        _run(args, cwd=tmp)


def _netgenerate(net_file: Path, tmp: Path, seed: int, args: Sequence[str | float | os.PathLike[str]]) -> None:
    """netgenerate with the options every generated network shares (seed, output, no warnings)."""
    _run([BIN / "netgenerate", *args, "--seed", seed, "--output-file", net_file, "--no-warnings"], cwd=tmp)


def grid_builder(
    n_x: int,
    n_y: int,
    length: float,
    lanes: int,
    tls_type: str = "static",
    speed: float = 13.89,
    attach: float | None = None,
) -> Callable[[Path, Path, int], None]:
    """Signalised grid (netgenerate --grid); every inner junction gets a traffic light."""

    def build(net_file: Path, tmp: Path, seed: int) -> None:
        _netgenerate(
            net_file,
            tmp,
            seed,
            [
                "--grid",
                "--grid.x-number",
                n_x,
                "--grid.y-number",
                n_y,
                "--grid.length",
                length,
                "--grid.attach-length",
                attach if attach is not None else length,
                "--default.lanenumber",
                lanes,
                "--default.speed",
                speed,
                # netgenerate names the grid junctions <column letter><row number>: A0, A1, ...
                "--tls.set",
                ",".join(f"{chr(65 + i)}{j}" for i in range(n_x) for j in range(n_y)),
                "--tls.default-type",
                tls_type,
                "--no-turnarounds",
            ],
        )

    return build


def spider_builder(
    arms: int, circles: int, radius: float, lanes: int, tls_type: str = "actuated"
) -> Callable[[Path, Path, int], None]:
    def build(net_file: Path, tmp: Path, seed: int) -> None:
        _netgenerate(
            net_file,
            tmp,
            seed,
            [
                "--spider",
                "--spider.arm-number",
                arms,
                "--spider.circle-number",
                circles,
                "--spider.space-radius",
                radius,
                "--spider.attach-length",
                radius,
                "--spider.omit-center",
                "--default.lanenumber",
                lanes,
                "--default.speed",
                13.89,
                "--tls.guess",
                "--tls.default-type",
                tls_type,
                "--no-turnarounds",
            ],
        )

    return build


def random_builder(iterations: int, lanes: int) -> Callable[[Path, Path, int], None]:
    def build(net_file: Path, tmp: Path, seed: int) -> None:
        _netgenerate(
            net_file,
            tmp,
            seed,
            [
                "--rand",
                "--rand.iterations",
                iterations,
                "--rand.min-distance",
                120,
                "--rand.max-distance",
                250,
                "--rand.min-angle",
                60,
                "--rand.connectivity",
                0.9,
                "--default.lanenumber",
                lanes,
                "--default.speed",
                13.89,
                "--tls.guess",
                "--tls.guess.threshold",
                40,
                "--tls.default-type",
                "actuated",
                "--no-turnarounds.except-deadend",
                "--junctions.join",
            ],
        )

    return build


def arterial_builder(
    length: float = 1500.0,
    spacing: float = 250.0,
    lanes: int = 2,
    signals: Sequence[int] = (2, 4),
    side_length: float = 150.0,
    speed: float = 13.89,
) -> Callable[[Path, Path, int], None]:
    """Multi-lane arterial with 1+1-lane side streets; junctions listed in *signals* are signalised.

    Junction i (1-based) lies at x = i * spacing; the others are priority junctions with the arterial
    as the major road.
    """

    def build(net_file: Path, tmp: Path, seed: int) -> None:
        del seed
        net = PlainNet()
        n_junctions = int(round(length / spacing)) - 1
        chain = ["W"] + [f"J{i}" for i in range(1, n_junctions + 1)] + ["E"]
        net.node("W", 0.0, 0.0)
        net.node("E", length, 0.0)
        for i in range(1, n_junctions + 1):
            x = i * spacing
            net.node(f"J{i}", x, 0.0, "traffic_light" if i in signals else "priority")
            net.node(f"N{i}", x, side_length)
            net.node(f"S{i}", x, -side_length)
            for outer in (f"N{i}", f"S{i}"):
                net.edge(outer, f"J{i}", 1, 13.89, 1)
                net.edge(f"J{i}", outer, 1, 13.89, 1)
        for a, b in zip(chain, chain[1:], strict=False):
            net.edge(a, b, lanes, speed, 3)
            net.edge(b, a, lanes, speed, 3)
        net.build(net_file, tmp, ["--no-turnarounds.except-deadend", "--tls.default-type", "static"])

    return build


def highway_builder(
    lanes: int = 3,
    speed: float = 33.33,
    on_ramps: Sequence[float] = (1000.0,),
    off_ramps: Sequence[float] = (2200.0,),
    length: float = 3000.0,
    accel_length: float = 250.0,
    ramp_length: float = 300.0,
) -> Callable[[Path, Path, int], None]:
    """One-directional multi-lane highway with on-ramps (each with an acceleration lane) and off-ramps.

    An on-ramp at x=pos joins the mainline as an extra rightmost lane that ends ``accel_length`` metres
    further on (it has no onward connection, so ramp traffic has to merge).  Off-ramps (one lane)
    diverge from the rightmost lane at their x position.
    """

    def build(net_file: Path, tmp: Path, seed: int) -> None:
        del seed
        net = PlainNet()
        ramp_dx = ramp_length * math.cos(math.radians(10))
        ramp_dy = -ramp_length * math.sin(math.radians(10))
        # The mainline's lanes lie right of its node line (netconvert's default spread), so a ramp's line
        # runs along their right edge: its lane then lies beside the rightmost lane, never across them.
        side = -lanes * SUMO_LANE_WIDTH
        # (x, node id, ramp edge id or "", whether the mainline edge *ending* here is an acceleration edge)
        stops: list[tuple[float, str, str]] = [(length, "end", "")]
        accel_ends: set[str] = set()
        for k, pos in enumerate(on_ramps):
            stops.append((pos, f"merge{k}", f"onRamp{k}"))
            stops.append((pos + accel_length, f"accelEnd{k}", ""))
            accel_ends.add(f"accelEnd{k}")
        for k, pos in enumerate(off_ramps):
            stops.append((pos, f"diverge{k}", f"offRamp{k}"))
        stops.sort()
        net.node("start", 0.0, 0.0)
        mainline: list[str] = []
        prev = "start"
        for x, nid, ramp in stops:
            net.node(nid, x, 0.0)
            mainline.append(net.edge(prev, nid, lanes + 1 if nid in accel_ends else lanes, speed, 10))
            if ramp.startswith("onRamp"):
                k = ramp.removeprefix("onRamp")
                net.node(f"rampStart{k}", x - ramp_dx, ramp_dy + side)
                # the last 80 m run almost parallel to the mainline, so the merge junction stays compact
                shape = [(x - ramp_dx, ramp_dy + side), (x - 80.0, side - 4.0), (x, side)]
                net.edge(f"rampStart{k}", nid, 1, 22.22, 5, eid=ramp, shape=shape)
            elif ramp.startswith("offRamp"):
                k = ramp.removeprefix("offRamp")
                net.node(f"rampEnd{k}", x + ramp_dx, ramp_dy + side)
                shape = [(x, side), (x + 80.0, side - 4.0), (x + ramp_dx, ramp_dy + side)]
                net.edge(nid, f"rampEnd{k}", 1, 22.22, 5, eid=ramp, shape=shape)
            prev = nid
        for i, (_, nid, _) in enumerate(stops):
            if nid not in accel_ends:
                continue
            k = nid.removeprefix("accelEnd")
            upstream, accel, downstream = mainline[i - 1], mainline[i], mainline[i + 1]
            for lane in range(lanes):
                net.connection(upstream, accel, lane, lane + 1)
                net.connection(accel, downstream, lane + 1, lane)
            net.connection(f"onRamp{k}", accel, 0, 0)
        net.build(net_file, tmp, ["--no-turnarounds"])

    return build


def roundabout_builder(
    arms: int = 4,
    radius: float = 20.0,
    arm_length: float = 200.0,
    ring_lanes: int = 1,
    arm_lanes: int = 1,
) -> Callable[[Path, Path, int], None]:
    """Roundabout with *arms* two-way arms; the ring is one-way, counter-clockwise (right-hand traffic)."""

    def build(net_file: Path, tmp: Path, seed: int) -> None:
        del seed
        net = PlainNet()
        ring_nodes, ring_edges = [], []
        angles = [2 * math.pi * k / arms for k in range(arms)]
        for k, a in enumerate(angles):
            net.node(f"R{k}", radius * math.cos(a), radius * math.sin(a))
            d = radius + arm_length
            net.node(f"A{k}", d * math.cos(a), d * math.sin(a))
            ring_nodes.append(f"R{k}")
        for k, a in enumerate(angles):
            b = angles[(k + 1) % arms] if k + 1 < arms else 2 * math.pi
            n_pts = 8
            shape = [
                (radius * math.cos(a + (b - a) * t / n_pts), radius * math.sin(a + (b - a) * t / n_pts))
                for t in range(n_pts + 1)
            ]
            ring_edges.append(net.edge(f"R{k}", f"R{(k + 1) % arms}", ring_lanes, 8.33, 5, shape=shape))
            net.edge(f"A{k}", f"R{k}", arm_lanes, 13.89, 3)
            net.edge(f"R{k}", f"A{k}", arm_lanes, 13.89, 3)
        net.extra_edge_elements.append(
            f'    <roundabout nodes="{" ".join(ring_nodes)}" edges="{" ".join(ring_edges)}"/>'
        )
        net.build(net_file, tmp, ["--no-turnarounds.except-deadend"])

    return build


# --------------------------------------------------------------------------------------------------
# demand and configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Demand:
    period: float  # mean seconds between two departures (randomTrips --period)
    end: float = 300.0  # seconds of demand
    drain: float = 200.0  # extra simulated seconds so that the last vehicles can arrive
    fringe_factor: str = "10"
    min_distance: float = 300.0
    truck_share: float = 0.1
    extra: tuple[str, ...] = ()


@dataclass(frozen=True)
class Scenario:
    name: str
    build_net: Callable[[Path, Path, int], None]
    demand: Demand
    seed: int
    description: str = ""


def _vtypes_xml(truck_share: float) -> str:
    car, truck = 1.0 - truck_share, truck_share
    return (
        "<additional>\n"
        '    <vTypeDistribution id="mix">\n'
        f'        <vType id="car" vClass="passenger" probability="{car:.2f}" length="5.00" minGap="2.50"'
        ' accel="2.6" decel="4.5" sigma="0.5" maxSpeed="50.00"/>\n'
        f'        <vType id="truck" vClass="truck" probability="{truck:.2f}" length="12.00" minGap="3.00"'
        ' accel="1.3" decel="4.0" sigma="0.5" maxSpeed="25.00"/>\n'
        "    </vTypeDistribution>\n"
        "</additional>\n"
    )


def _make_demand(sc: Scenario, net_file: Path, rou_file: Path, tmp: Path) -> None:
    d = sc.demand
    vtypes = tmp / "vtypes.add.xml"
    _write(vtypes, _vtypes_xml(d.truck_share))
    _run(
        [
            sys.executable,
            RANDOM_TRIPS,
            "--net-file",
            net_file,
            "--additional-files",
            vtypes,
            "--output-trip-file",
            tmp / "trips.xml",
            "--route-file",
            rou_file,
            "--seed",
            sc.seed,
            "--begin",
            0,
            "--end",
            d.end,
            "--period",
            d.period,
            "--binomial",
            4,
            "--fringe-factor",
            d.fringe_factor,
            "--min-distance",
            d.min_distance,
            "--lanes",
            "--validate",
            "--prefix",
            f"{sc.name}_",
            "--trip-attributes",
            TRIP_ATTRIBUTES,
            *d.extra,
        ],
        cwd=tmp,
    )


def _sumocfg_xml(sc: Scenario) -> str:
    n = sc.name
    end = sc.demand.end + sc.demand.drain
    desc = f"<!-- {sc.description} -->\n" if sc.description else ""
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n\n'
        "<!-- generated by tools/make_networks.py; do not edit by hand -->\n"
        f"{desc}\n"
        "<configuration>\n"
        "    <input>\n"
        f"        <net-file value={quoteattr(n + '.net.xml')}/>\n"
        f"        <route-files value={quoteattr(n + '.rou.xml')}/>\n"
        "    </input>\n"
        "    <time>\n"
        '        <begin value="0"/>\n'
        f'        <end value="{end:g}"/>\n'
        f'        <step-length value="{STEP_LENGTH:g}"/>\n'
        "    </time>\n"
        "    <random_number>\n"
        f'        <seed value="{sc.seed}"/>\n'
        "    </random_number>\n"
        "</configuration>\n"
    )


def generate(sc: Scenario, out: Path) -> Path:
    folder = out / sc.name
    folder.mkdir(parents=True, exist_ok=True)
    net_file = (folder / f"{sc.name}.net.xml").resolve()
    rou_file = (folder / f"{sc.name}.rou.xml").resolve()
    with tempfile.TemporaryDirectory(prefix=f"mknet_{sc.name}_") as tmpdir:
        tmp = Path(tmpdir)
        sc.build_net(net_file, tmp, sc.seed)
        _make_demand(sc, net_file, rou_file, tmp)
    note = f"generated by tools/make_networks.py (scenario {sc.name}); do not edit by hand"
    _strip_header(net_file, note)
    _strip_header(rou_file, note)
    for stray in folder.glob(f"{sc.name}.rou.alt.xml"):
        stray.unlink()
    _write(folder / f"{sc.name}.sumocfg", _sumocfg_xml(sc))
    n_veh = rou_file.read_text(encoding="utf-8").count("<vehicle ")
    LOG.info("%-22s %s (%d vehicles)", sc.name, folder, n_veh)
    return folder


# --------------------------------------------------------------------------------------------------
# scenario catalogue
# --------------------------------------------------------------------------------------------------

BUNDLED: list[Scenario] = [
    Scenario(
        "grid",
        grid_builder(3, 3, 100.0, 2, "static", attach=100.0),
        Demand(period=1.9, end=300.0, drain=200.0, min_distance=250.0),
        seed=42,
        description="3x3 signalised grid, 100 m blocks, 2 lanes per direction, 300 s of demand",
    ),
    Scenario(
        "arterial",
        arterial_builder(1500.0, 250.0, 2, signals=(2, 4)),
        Demand(period=1.2, end=300.0, drain=250.0, min_distance=400.0),
        seed=43,
        description="1.5 km arterial, 2 lanes each way, 5 side streets (2 signalised), 300 s of demand",
    ),
    Scenario(
        "highway",
        highway_builder(3, 33.33, on_ramps=(1000.0,), off_ramps=(2200.0,), length=3000.0),
        Demand(period=0.9, end=300.0, drain=200.0, min_distance=500.0, fringe_factor="max"),
        seed=44,
        description="3-lane highway (120 km/h) with an on-ramp (250 m acceleration lane) and an off-ramp",
    ),
    Scenario(
        "roundabout",
        roundabout_builder(4, 20.0, 200.0, 1, 1),
        Demand(period=2.0, end=300.0, drain=200.0, min_distance=150.0, fringe_factor="max"),
        seed=45,
        description="single-lane roundabout (radius 20 m) with 4 arms of 200 m, 300 s of demand",
    ),
]

_T = dict(end=600.0, drain=300.0)

TRAINING: list[Scenario] = [
    Scenario(
        "t_grid4_static",
        grid_builder(4, 4, 150.0, 2, "static"),
        Demand(period=1.0, min_distance=400.0, **_T),
        seed=101,
    ),
    Scenario(
        "t_grid5_actuated",
        grid_builder(5, 5, 120.0, 1, "actuated"),
        Demand(period=0.9, min_distance=400.0, **_T),
        seed=102,
    ),
    Scenario(
        "t_grid3x6_3lane",
        grid_builder(6, 3, 200.0, 3, "actuated", speed=16.67),
        Demand(period=0.6, min_distance=500.0, truck_share=0.15, **_T),
        seed=103,
    ),
    Scenario(
        "t_spider",
        spider_builder(6, 4, 120.0, 1, "actuated"),
        Demand(period=1.0, min_distance=300.0, **_T),
        seed=104,
    ),
    Scenario(
        "t_random",
        random_builder(60, 1),
        Demand(period=1.2, min_distance=400.0, fringe_factor="5", **_T),
        seed=105,
    ),
    Scenario(
        "t_highway4",
        highway_builder(
            4, 36.11, on_ramps=(800.0, 2600.0), off_ramps=(1800.0,), length=4000.0, accel_length=300.0
        ),
        Demand(period=0.5, min_distance=800.0, fringe_factor="max", truck_share=0.2, **_T),
        seed=106,
    ),
    Scenario(
        "t_arterial3",
        arterial_builder(2000.0, 200.0, 3, signals=(2, 5, 8), speed=16.67),
        Demand(period=1.0, min_distance=500.0, **_T),
        seed=107,
    ),
    Scenario(
        "t_roundabout2",
        roundabout_builder(5, 30.0, 250.0, 2, 2),
        Demand(period=1.0, min_distance=200.0, fringe_factor="max", **_T),
        seed=108,
    ),
]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: networks/)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="generate only these scenarios")
    parser.add_argument(
        "--training",
        type=Path,
        metavar="DIR",
        help="write the training scenarios under DIR instead of the bundled ones",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log the SUMO command lines")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )

    catalogue, out = (TRAINING, args.training) if args.training else (BUNDLED, args.out)
    by_name = {sc.name: sc for sc in catalogue}
    if args.only:
        unknown = [n for n in args.only if n not in by_name]
        if unknown:
            parser.error(f"unknown scenario(s) {unknown}; known: {sorted(by_name)}")
        selected = [by_name[n] for n in args.only]
    else:
        selected = catalogue
    for exe in (BIN / "netgenerate", BIN / "netconvert", BIN / "duarouter", RANDOM_TRIPS):
        if not exe.exists():
            LOG.error("SUMO component missing: %s", exe)
            return 1
    out.mkdir(parents=True, exist_ok=True)
    for sc in selected:
        folder = out / sc.name
        if folder.exists():
            shutil.rmtree(folder)
        generate(sc, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
