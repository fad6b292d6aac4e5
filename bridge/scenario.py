"""Reading and checking a `.sumocfg` before SUMO sees it, so bad input fails with one clear line."""

from __future__ import annotations

import dataclasses
import gzip
import xml.etree.ElementTree as ET
from pathlib import Path

from bridge.errors import InputError


@dataclasses.dataclass(frozen=True)
class Scenario:
    """What the bridge needs to know about a SUMO scenario.

    Attributes:
        config: the .sumocfg file.
        net_file: the network (.net.xml) it names, resolved to a path.
        route_files: route/trip files it names, resolved.
        additional_files: additional files it names, resolved.
        begin_s: simulation begin time (s) from the config (0 when unset).
        end_s: end time (s) from the config, or None when unset.
        step_length_s: the config's step length (s); SUMO's default is 1 s.
    """

    config: Path
    net_file: Path
    route_files: tuple[Path, ...]
    additional_files: tuple[Path, ...]
    begin_s: float
    end_s: float | None
    step_length_s: float


def _value(root: ET.Element, section: str, key: str) -> str | None:
    for sec in root.iter(section):
        el = sec.find(key)
        if el is not None:
            return el.get("value")
    for el in root.iter(key):  # some configs put options outside their section
        if el.get("value") is not None:
            return el.get("value")
    return None


def _files(cfg: Path, value: str | None, what: str) -> tuple[Path, ...]:
    if not value:
        return ()
    out = []
    for name in value.replace(";", ",").split(","):
        name = name.strip()
        if not name:
            continue
        p = (cfg.parent / name).resolve() if not Path(name).is_absolute() else Path(name)
        if not p.is_file():
            raise InputError(str(cfg), f"{what} '{name}' does not exist ({p})")
        if p.stat().st_size == 0:
            raise InputError(str(p), f"{what} is empty")
        out.append(p)
    return tuple(out)


def _float(cfg: Path, key: str, value: str | None, default: float | None) -> float | None:
    if value is None:
        return default
    try:
        return float(value)
    except ValueError:
        raise InputError(str(cfg), f"{key} value '{value}' is not a number") from None


def load_scenario(path: str | Path) -> Scenario:
    """Parse and check a .sumocfg; raise InputError (one line naming the file) on any problem."""
    cfg = Path(path)
    if not cfg.exists():
        raise InputError(str(cfg), "no such file")
    if not cfg.is_file():
        raise InputError(str(cfg), "not a file")
    if cfg.stat().st_size == 0:
        raise InputError(str(cfg), "the file is empty")
    try:
        root = ET.parse(cfg).getroot()
    except ET.ParseError as e:
        raise InputError(str(cfg), f"malformed XML ({e})") from None
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise InputError(str(cfg), f"not a SUMO configuration (root element <{root.tag}>)")
    net = _files(cfg, _value(root, "input", "net-file"), "net-file")
    if not net:
        raise InputError(str(cfg), "names no net-file")
    check_network_file(net[0])
    return Scenario(
        config=cfg.resolve(),
        net_file=net[0],
        route_files=_files(cfg, _value(root, "input", "route-files"), "route file"),
        additional_files=_files(cfg, _value(root, "input", "additional-files"), "additional file"),
        begin_s=_float(cfg, "begin", _value(root, "time", "begin"), 0.0),
        end_s=_float(cfg, "end", _value(root, "time", "end"), None),
        step_length_s=_float(cfg, "step-length", _value(root, "time", "step-length"), 1.0),
    )


def check_network_file(net: Path) -> None:
    """Cheap structural check of a .net.xml (well-formed, a <net> root); lanes are checked on load."""
    opener = gzip.open if net.suffix == ".gz" else open
    try:
        with opener(net, "rb") as f:
            events = ET.iterparse(f, events=("start",))
            _event, el = next(events)
            if el.tag != "net":
                raise InputError(str(net), f"not a SUMO network (root element <{el.tag}>)")
    except (ET.ParseError, OSError, EOFError) as e:
        raise InputError(str(net), f"malformed XML ({e})") from None
    except StopIteration:
        raise InputError(str(net), "the file has no XML elements") from None
