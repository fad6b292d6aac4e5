"""`tsdit-sumo import womd|gpudrive|commonroad FILES... --out DIR`: real data into training shards.

Wire it into the CLI with `register(subparsers)`; the parser's `func` default is `run_import`,
which returns the exit code (0 done, 2 bad input: one line naming the file, logged).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from model.data.lanes import DataImportError

log = logging.getLogger("tsdit-sumo")

SOURCES = ("womd", "gpudrive", "commonroad")

__all__ = ["DataImportError", "SOURCES", "import_files", "register", "run_import"]


def import_files(source: str, paths: list[Path], out_dir: Path, *, verify_crc: bool = True,
                 stride: int | None = None) -> dict:  # fmt: skip
    """Run the importer for `source`; returns the manifest it wrote."""
    paths = [Path(p) for p in paths]
    if source == "womd":
        from model.data.womd import import_womd

        return import_womd(paths, Path(out_dir), verify_crc=verify_crc, stride=stride)
    if source == "gpudrive":
        from model.data.gpudrive import import_gpudrive

        return import_gpudrive(paths, Path(out_dir), stride=stride)
    if source == "commonroad":
        from model.data.commonroad import import_commonroad

        return import_commonroad(paths, Path(out_dir), stride=stride)
    raise ValueError(f"unknown source {source!r}, expected one of {', '.join(SOURCES)}")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `import` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser(
        "import", help="convert Waymo TFRecords, GPUDrive JSON or CommonRoad XML into training shards",
        description=__doc__.splitlines()[0],
    )  # fmt: skip
    p.add_argument(
        "source", choices=SOURCES, help="womd: Scenario TFRecords; gpudrive: JSON; commonroad: XML"
    )
    p.add_argument("files", nargs="+", type=Path, help="input files")
    p.add_argument("--out", required=True, type=Path, help="output folder for the shards and manifest.json")
    p.add_argument("--no-verify-crc", dest="verify_crc", action="store_false",
                   help="womd: skip the TFRecord CRC checks")  # fmt: skip
    p.add_argument("--stride", type=int, default=None,
                   help="one window every STRIDE steps (default: one window per scene)")  # fmt: skip
    p.set_defaults(func=run_import)
    return p


def run_import(args: argparse.Namespace) -> int:
    if args.stride is not None and args.stride < 1:
        log.error("tsdit-sumo import: --stride must be >= 1, got %d", args.stride)
        return 2
    try:
        m = import_files(args.source, args.files, args.out, verify_crc=args.verify_crc, stride=args.stride)
    except DataImportError as e:
        log.error("tsdit-sumo import: %s", e)
        return 2
    c = m["counts"]
    log.info("imported %d scenes, %d windows (%d without a future) -> %s", c["scenes"], c["windows"],
             c["history_only_scenes"], Path(args.out) / "manifest.json")  # fmt: skip
    return 0
