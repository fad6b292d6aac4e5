"""`SumoSession`: one running SUMO simulation, through libsumo (default) or a TraCI connection.

The connection is injected, never global: `with SumoSession(opts) as sim: sim.api.vehicle...`.
`sim.api` is the libsumo module or a labelled `traci.Connection`; both expose the same domains.
libsumo runs one simulation per process, so parallel runs use separate processes.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

from bridge.errors import SimulationError

log = logging.getLogger(__name__)


def sumo_home() -> Path:
    """SUMO_HOME of the `eclipse-sumo` wheel (binaries in bin/, tools in tools/, proj data in data/proj)."""
    import sumo

    return Path(sumo.SUMO_HOME)


def sumo_binary(gui: bool = False) -> Path:
    return sumo_home() / "bin" / ("sumo-gui" if gui else "sumo")


def sumo_environment() -> dict[str, str]:
    """The variables a SUMO process needs to run clean on geo-referenced networks (DESIGN.md section 8)."""
    home = sumo_home()
    return {"SUMO_HOME": str(home), "PROJ_LIB": str(home / "data" / "proj")}


@dataclasses.dataclass(frozen=True)
class SessionOptions:
    """How to start SUMO.

    Attributes:
        config: the .sumocfg.
        step_length_s: step length forced on the scenario (s); the model's step.
        seed: SUMO's random seed.
        end_s: end time (s), or None for the config's own.
        out_dir: where SUMO writes fcd.xml, tripinfo.xml, collisions.xml and sumo.log; None: nowhere.
        fcd: write FCD output.
        gui: run sumo-gui over TraCI instead of libsumo.
        port: connect over TraCI on this port (sumo, not gui) instead of libsumo.
        extra_args: further SUMO options, appended as given.
    """

    config: Path
    step_length_s: float = 0.1
    seed: int = 0
    end_s: float | None = None
    out_dir: Path | None = None
    fcd: bool = True
    gui: bool = False
    port: int | None = None
    extra_args: tuple[str, ...] = ()

    @property
    def use_traci(self) -> bool:
        return self.gui or self.port is not None


def sumo_command(opts: SessionOptions) -> list[str]:
    """The SUMO command line, as an explicit list."""
    cmd = [
        str(sumo_binary(opts.gui)),
        "-c", str(opts.config),
        "--step-length", f"{opts.step_length_s:g}",
        "--seed", str(opts.seed),
        # collisions involving moved vehicles are only detected with action warn (DESIGN.md section 8)
        "--collision.action", "warn",
        "--collision.check-junctions", "true",
        "--collision.mingap-factor", "0",  # a collision is physical contact, not a gap below minGap
        "--no-step-log", "true",
        "--duration-log.disable", "true",
    ]  # fmt: skip
    if opts.end_s is not None:
        cmd += ["--end", f"{opts.end_s:g}"]
    if opts.out_dir is not None:
        out = Path(opts.out_dir)
        cmd += [
            "--tripinfo-output", str(out / "tripinfo.xml"),
            "--collision-output", str(out / "collisions.xml"),
            "--log", str(out / "sumo.log"),
        ]  # fmt: skip
        if opts.fcd:
            cmd += ["--fcd-output", str(out / "fcd.xml")]
    if opts.gui:
        cmd += ["--start", "true", "--quit-on-end", "true"]
    return cmd + list(opts.extra_args)


# The vehicle calls the loop makes once per vehicle and step (read, locate, leader search, speed
# commands): thousands a step at 500 vehicles.
HOT_VEHICLE_CALLS = (
    "getPosition", "getAngle", "getSpeed", "getLaneID", "getLanePosition", "getLateralLanePosition",
    "getRouteIndex", "getLeader", "getSpeedWithoutTraCI", "setSpeed",
    "getJunctionFoes", "getNextLinks", "getNextTLS",  # (the survey's: a hundred or more a step)
)  # fmt: skip


class BoundCalls:
    """One of SUMO's domains (`api.vehicle`, `api.trafficlight`, ...) with its hot calls `names` bound to
    libsumo's compiled functions, skipping the Python wrapper libsumo puts around each (measured at
    500 vehicles: 0.22-0.31 us a call instead of 0.33-0.44, 0.63 instead of 0.78 for `getLeader`).
    Each compiled function is the one its wrapper calls, with the same arguments and result, except
    that `vehicle.getLeader` without a leader returns ("", -1.0) rather than libsumo's legacy None
    (callers accept both). Over TraCI, or where a libsumo lacks a function, the domain's own call is
    used; every other attribute is the domain's.
    """

    def __init__(self, api: Any, domain: str, names: tuple[str, ...]):
        self._domain = getattr(api, domain)
        core = getattr(api, "_libsumo", None)  # libsumo's SWIG module (absent on a traci.Connection)
        for name in names:
            fn = getattr(core, f"{domain}_{name}", None) if core is not None else None
            setattr(self, name, fn if callable(fn) else getattr(self._domain, name))

    def __getattr__(self, name: str) -> Any:  # only for names not bound above
        return getattr(self._domain, name)


class VehicleCalls(BoundCalls):
    """`api.vehicle` with `HOT_VEHICLE_CALLS` bound (see `BoundCalls`)."""

    def __init__(self, api: Any):
        super().__init__(api, "vehicle", HOT_VEHICLE_CALLS)


class SumoSession:
    """A context manager around one SUMO simulation. `api` is libsumo or a traci.Connection."""

    def __init__(self, opts: SessionOptions):
        self.opts = opts
        self.api = None
        self._label: str | None = None

    def __enter__(self) -> SumoSession:
        os.environ.update(sumo_environment())  # the SUMO process (libsumo: this one) reads these
        cmd = sumo_command(self.opts)
        log.debug("starting SUMO: %s", " ".join(cmd))
        if self.opts.use_traci:
            import traci

            self._label = f"tsdit-{os.getpid()}-{id(self):x}"
            try:
                traci.start(cmd, port=self.opts.port, label=self._label)
            except Exception as e:  # noqa: BLE001 - traci raises bare exceptions on start
                raise SimulationError(f"{self.opts.config}: SUMO failed to start ({e})") from None
            self.api = traci.getConnection(self._label)
        else:
            import libsumo

            try:
                libsumo.start(cmd)
            except libsumo.TraCIException as e:
                raise SimulationError(f"{self.opts.config}: SUMO failed to start ({e})") from None
            self.api = libsumo
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the simulation; SUMO flushes and closes its output files here."""
        if self.api is None:
            return
        api, self.api = self.api, None
        try:
            api.close()
        except Exception as e:  # noqa: BLE001 - a dead connection must not hide the original error
            log.warning("closing SUMO: %s", e)

    @property
    def time(self) -> float:
        return float(self.api.simulation.getTime())

    def step(self) -> None:
        try:
            self.api.simulationStep()
        except Exception as e:
            # libsumo raises TraCIException; traci raises FatalTraCIError when SUMO died
            raise SimulationError(f"{self.opts.config}: SUMO stopped during the step ({e})") from None
