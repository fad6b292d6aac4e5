"""`tsdit-sumo`: every subcommand. Bad input: one line on stderr, exit 2. SUMO died: exit 3."""

from __future__ import annotations

import argparse
import logging
import sys

from bridge.errors import InputError, SimulationError

log = logging.getLogger("tsdit-sumo")


def _add_run(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run a SUMO scenario with learned agents")
    p.add_argument("scenario", help="the .sumocfg to run")
    p.add_argument("--config", help="run.yaml whose keys mirror these flags (flags win)")
    p.add_argument("--policy", choices=("sumo", "cv", "tsdit"), help="who drives the learned vehicles")
    p.add_argument("--checkpoint", help="model checkpoint (default: the bundled one)")
    p.add_argument("--learned", help="all | none | type:<vType> | class:<vClass> | ratio:<0..1> | ids:<regex>")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="model steps (0.1 s) to run from the scenario's begin")
    g.add_argument("--end", type=float, help="end time (s)")
    p.add_argument("--seed", type=int)
    p.add_argument("--replan-every", type=int, dest="replan_every", help="run the model every K steps")
    p.add_argument("--track-s", type=float, dest="track_s",
                   help="follow the plan's mean acceleration over this many seconds (default 1; 0: its next step)")
    p.add_argument("--candidates", type=int,
                   help="samples per learned vehicle at each replan; it follows the furthest one the safety layer "
                        "accepts (default 1: the model's one sample)")
    p.add_argument("--move-off", dest="move_off", action="store_true", default=None,
                   help="the safety layer starts a standing learned vehicle that is free to go and whose plan waits "
                        "(counted as a move_off intervention); without it, only one inside a junction or at its exit")
    p.add_argument("--gui", action="store_true", default=None, help="run sumo-gui over TraCI")
    p.add_argument("--port", type=int, help="use TraCI on this port instead of libsumo")
    p.add_argument("--out", help="output folder (default runs/latest)")
    p.add_argument("--no-fcd", dest="fcd", action="store_false", default=None, help="skip fcd.xml")
    p.add_argument("--no-safety", dest="safety", action="store_false", default=None,
                   help="write the model's plan unguarded")  # fmt: skip
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--device", help="torch device (cpu, cuda)")
    p.add_argument("--sampling-steps", type=int, dest="sampling_steps",
                   help="DDIM steps of the model's sampler (default: the checkpoint's)")
    p.add_argument("--noise-scale", type=float, dest="noise_scale",
                   help="the model sampler's start noise times this, 0..1 (default: the checkpoint's)")
    return p


def _cmd_run(args) -> int:
    from bridge.config import run_config
    from bridge.loop import Loop

    names = ("scenario", "policy", "checkpoint", "learned", "steps", "end", "seed", "replan_every", "track_s",
             "candidates", "move_off", "gui", "port", "out", "fcd", "safety", "threads", "device", "sampling_steps", "noise_scale")  # fmt: skip
    cfg = run_config(args.config, {n: getattr(args, n) for n in names})
    loop = Loop(cfg)
    summary = loop.run()
    ev = summary["events"]
    log.info(
        "%s: %d steps, %d vehicles (%d learned), %d collisions, %d teleports, hand-backs %s -> %s",
        summary["policy"], summary["steps"], summary["vehicles"]["seen"], summary["vehicles"]["learned"],
        ev["collisions"], ev["teleports"], ev["handbacks"] or "none", cfg.out,
    )  # fmt: skip
    return loop.exit_code


def _add_info(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="what a checkpoint is: preset, parameters, training data, validation")
    p.add_argument("checkpoint", nargs="?", help="checkpoint file (default: the bundled one)")
    return p


def _cmd_info(args) -> int:
    import json

    from bridge.policies import default_checkpoint
    from model.checkpoint import load_checkpoint
    from model.config import PRESETS

    path = args.checkpoint or str(default_checkpoint())
    model, extra = load_checkpoint(path)
    cfg = model.cfg.to_dict()
    preset = next((n for n, p in PRESETS.items() if {**p.to_dict(), "device": cfg["device"]} == cfg), None)
    train_cfg = extra.get("train_config", {})
    info = {
        "checkpoint": path,
        "preset": preset or train_cfg.get("preset"),
        "parameters": model.num_parameters(),
        "config": cfg,
        "step": extra.get("step"),
        "training_data": extra.get("manifest"),
        "validation": extra.get("validation"),
    }
    sys.stdout.write(json.dumps(info, indent=2, default=str) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tsdit-sumo", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub).set_defaults(func=_cmd_run)
    _add_info(sub).set_defaults(func=_cmd_info)
    for register in _registrars():
        register(sub)
    return parser


def _registrars():
    """Subcommands that live beside the code they run (each adds its parser and sets `func`)."""
    from bridge import bench, evaluate, record, regress
    from model import train
    from model.data import importers

    return [record.register, train.register, importers.register, evaluate.register, regress.register,
            bench.register]  # fmt: skip


def _user_errors() -> tuple[type[Exception], ...]:
    """Errors that mean bad input (exit 2, one line); anything else is a bug and keeps its traceback."""
    from model.checkpoint import CheckpointError
    from model.data.lanes import DataImportError
    from model.data.shards import ShardError
    from model.train import TrainConfigError

    return (InputError, CheckpointError, ShardError, DataImportError, TrainConfigError)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except _user_errors() as e:
        print(f"tsdit-sumo: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"tsdit-sumo: error: {e}", file=sys.stderr)
        return 3
    except OSError as e:  # disk full, permissions: what was complete on disk stays valid
        where = e.filename or "output"
        print(f"tsdit-sumo: error: {where}: {e.strerror or e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
