"""`tsdit-sumo train CONFIG.yaml [--set key=value ...] [--resume]`: train TSDiT on recorded shards.

AdamW, linear warm-up then cosine decay, gradient clipping, EMA weights (the checkpoint stores the
EMA weights as the model's weights), periodic validation with the EMA model (ADE/FDE of one sample
and minADE/minFDE over `val_samples`, at the horizon), `metrics.jsonl`, `last.pt` / `best.pt`, and
`--resume` from `last.pt` plus its side file `last.state.pt` (raw weights, optimizer, scheduler,
step, sampler position, RNG states).

Multi-process training through torchrun: `torchrun --nproc_per_node N -m model.train CONFIG.yaml`.
With WORLD_SIZE > 1 every rank joins a process group (gloo on CPU, nccl on CUDA), reads its own part
of each epoch, and gradients are averaged by DDP; only rank 0 logs, validates and saves.

Never imports SUMO (model/ stands alone).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import fnmatch
import hashlib
import json
import logging
import math
import os
import random
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

log = logging.getLogger(__name__)


class TrainConfigError(ValueError):
    """A training config that is missing, malformed or names data that is not there (one line)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs (saved inside every checkpoint).

    Attributes:
        data: shard folders to train on.
        data_repeat: fnmatch pattern of a `data` folder -> how many times its windows count per epoch
            (an integer >= 1; the first matching pattern wins, unmatched folders count once). Used to
            give a small closed-loop (DAgger) recording its weight beside the native data.
        val: shard folders held out for validation (e.g. other networks).
        val_shards: fnmatch patterns of shard file names moved from `data` to validation.
        preset: the ModelConfig preset (model.config.PRESETS).
        model: ModelConfig overrides on top of the preset.
        batch_size: windows per step (per process under DDP).
        lr: peak learning rate of AdamW.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps from 0 to `lr`.
        total_steps: optimizer steps; the cosine decays to `min_lr_ratio * lr` at the end.
        min_lr_ratio: final learning rate as a fraction of `lr`.
        grad_clip: max global gradient norm (0: no clipping).
        ema_decay: decay of the exponential moving average of the weights.
        seed: seeds torch, numpy, Python and the data order.
        log_every: steps between training lines of metrics.jsonl.
        eval_every: steps between validations (0: only at the end).
        ckpt_every: steps between `last.pt` saves (0: only at the end).
        val_windows: validation windows used (evenly spread over the validation shards; 0: all).
        val_samples: samples per window for minADE / minFDE.
        out: output folder (metrics.jsonl, last.pt, best.pt).
        num_workers: DataLoader worker processes (persistent).
        threads: torch intra-op threads of each process (0: leave torch's default).
        max_agents: crop windows to this many agents around a random predicted agent (0: never).
        cache_shards: decompressed shards each loader process keeps.
        device: "cpu" or "cuda" (under DDP each rank takes cuda:LOCAL_RANK).
        history_dropout: probability that a predicted agent's past (every history step but the current
            one) is hidden in a training window, so that the model learns to read the scene rather
            than copy its own past motion (ChauffeurNet's past-motion dropout).
        rotate: turn every training window by a random angle (seeded by the window and the epoch)
            about its frame's origin: positions and headings, lanes and stop lines alike. The pose
            embedding sees headings in the scene frame, so a few scenes (a small real dataset) would
            otherwise teach the model their orientations.
        init_from: a checkpoint whose weights and normalisation start the run (fine-tuning); its
            architecture is kept, and `model` may change only what does not touch the weights (loss
            weights, sampling steps) or adds weights that start at zero (`route_ahead`). "" trains
            from scratch.
    """

    data: tuple[str, ...] = ()  # shard folders to train on
    data_repeat: dict = dataclasses.field(default_factory=dict)  # folder pattern -> repeats per epoch
    val: tuple[str, ...] = ()  # held-out shard folders for validation
    val_shards: tuple[str, ...] = ()  # fnmatch patterns of shard files of `data` used for validation
    preset: str = "tsdit-s"  # model preset
    model: dict = dataclasses.field(default_factory=dict)  # ModelConfig overrides
    batch_size: int = 8  # windows per step and process
    lr: float = 3e-4  # peak learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    warmup_steps: int = 200  # linear warm-up steps
    total_steps: int = 5000  # optimizer steps
    min_lr_ratio: float = 0.05  # final lr / peak lr
    grad_clip: float = 1.0  # max gradient norm (0: off)
    ema_decay: float = 0.999  # EMA decay per step
    seed: int = 0  # seeds everything
    log_every: int = 20  # steps between training log lines
    eval_every: int = 500  # steps between validations (0: only at the end)
    ckpt_every: int = 500  # steps between last.pt saves (0: only at the end)
    val_windows: int = 64  # validation windows, evenly spread over the shards (0: all)
    val_samples: int = 6  # samples for minADE / minFDE
    out: str = "runs/train"  # output folder
    num_workers: int = 1  # loader workers (persistent)
    threads: int = 0  # torch threads per process (0: torch's default)
    max_agents: int = 256  # crop windows to this many agents (0: never)
    cache_shards: int = 2  # decompressed shards kept per loader process
    device: str = "cpu"  # cpu or cuda
    history_dropout: float = 0.0  # probability of hiding a predicted agent's past in a training window
    rotate: bool = False  # turn each training window by a random angle about its frame's origin
    init_from: str = ""  # checkpoint to fine-tune from ("": from scratch)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_KINDS = {name: type(getattr(TrainConfig(), name)) for name in _FIELDS}  # tuple, dict, str, int, float


def _coerce(source: str, key: str, value: Any) -> Any:
    """`value` checked against the type of TrainConfig.`key`; TrainConfigError naming `source`."""
    want = _KINDS[key]
    bad = lambda what: TrainConfigError(f"{source}: '{key}' expects {what}, got {value!r}")  # noqa: E731
    if want is tuple:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise bad("a list of strings")
        return tuple(value)
    if want is dict:
        if not isinstance(value, Mapping):
            raise bad("a mapping")
        return dict(value)
    if want is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if want is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if want is float:
        if isinstance(value, str):  # YAML 1.1 reads "2e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise bad("a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if want is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    raise bad(want.__name__)  # pragma: no cover


def _check(source: str, cfg: TrainConfig) -> TrainConfig:
    from model.config import PRESETS, preset

    if not cfg.data:
        raise TrainConfigError(f"{source}: 'data' names no shard folder")
    for folder in (*cfg.data, *cfg.val):
        if not (Path(folder) / "manifest.json").is_file():
            raise TrainConfigError(f"{source}: data folder '{folder}' has no manifest.json (record it first)")
    for pattern, times in cfg.data_repeat.items():
        if isinstance(times, bool) or not isinstance(times, int) or times < 1:
            raise TrainConfigError(f"{source}: 'data_repeat' {pattern}: expects an integer >= 1, got {times!r}")
        if not any(fnmatch.fnmatch(str(f), str(pattern)) for f in cfg.data):
            raise TrainConfigError(f"{source}: 'data_repeat' {pattern}: matches no folder of 'data'")
    if cfg.preset not in PRESETS:
        raise TrainConfigError(
            f"{source}: unknown preset '{cfg.preset}'; known: {', '.join(sorted(PRESETS))}"
        )
    try:
        preset(cfg.preset, **cfg.model)
    except (ValueError, TypeError) as e:
        raise TrainConfigError(f"{source}: model: {e}") from None
    positive = ("batch_size", "total_steps", "log_every", "val_samples")
    for key in positive:
        if getattr(cfg, key) < 1:
            raise TrainConfigError(f"{source}: '{key}' must be >= 1, got {getattr(cfg, key)}")
    for key in ("warmup_steps", "eval_every", "ckpt_every", "val_windows", "num_workers", "threads",
                "max_agents", "weight_decay", "grad_clip", "min_lr_ratio"):  # fmt: skip
        if getattr(cfg, key) < 0:
            raise TrainConfigError(f"{source}: '{key}' must be >= 0, got {getattr(cfg, key)}")
    if not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        raise TrainConfigError(f"{source}: 'lr' must be a positive number, got {cfg.lr}")
    if not 0.0 <= cfg.ema_decay < 1.0:
        raise TrainConfigError(f"{source}: 'ema_decay' must be in [0, 1), got {cfg.ema_decay}")
    if cfg.device not in ("cpu", "cuda"):
        raise TrainConfigError(f"{source}: 'device' must be cpu or cuda, got {cfg.device!r}")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise TrainConfigError(f"{source}: device cuda asked for, but no CUDA device is available")
    if not 0.0 <= cfg.history_dropout < 1.0:
        raise TrainConfigError(f"{source}: 'history_dropout' must be in [0, 1), got {cfg.history_dropout}")
    if cfg.init_from and not Path(cfg.init_from).is_file():
        raise TrainConfigError(f"{source}: 'init_from' {cfg.init_from}: no such checkpoint file")
    if cfg.cache_shards < 1:
        raise TrainConfigError(f"{source}: 'cache_shards' must be >= 1, got {cfg.cache_shards}")
    return cfg


def repeats(cfg: TrainConfig, folder: str) -> int:
    """How many times the windows of the `data` folder count per epoch (`data_repeat`)."""
    for pattern, times in cfg.data_repeat.items():
        if fnmatch.fnmatch(str(folder), str(pattern)):
            return int(times)
    return 1


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """`key=value` strings (values parsed as YAML; `model.KEY=value` sets one model override)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise TrainConfigError(f"--set {item}: expected key=value")
        key, text = item.split("=", 1)
        try:
            value = yaml.safe_load(text) if text else ""
        except yaml.YAMLError as e:
            raise TrainConfigError(f"--set {item}: malformed value ({str(e).splitlines()[0]})") from None
        if key.startswith("model."):
            out.setdefault("model", {})[key[len("model.") :]] = value
        else:
            out[key.strip()] = value
    return out


def load_train_config(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """TrainConfig from YAML `path` (unknown keys rejected) with `--set` overrides on top."""
    raw: dict[str, Any] = {}
    source = str(path) if path is not None else "--set"
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise TrainConfigError(f"{p}: no such config file")
        try:
            loaded = yaml.safe_load(p.read_text())
        except yaml.YAMLError as e:
            raise TrainConfigError(f"{p}: malformed YAML ({str(e).splitlines()[0]})") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise TrainConfigError(f"{p}: expected a mapping of keys, got {type(loaded).__name__}")
        raw.update(loaded)
    for key, value in (overrides or {}).items():
        if key == "model" and isinstance(value, Mapping) and isinstance(raw.get("model"), Mapping):
            raw["model"] = {**raw["model"], **value}
        else:
            raw[key] = value
    unknown = sorted(set(raw) - set(_FIELDS))
    if unknown:
        raise TrainConfigError(f"{source}: unknown keys {unknown}; known: {', '.join(sorted(_FIELDS))}")
    clean = {k: _coerce(source, k, v) for k, v in raw.items()}
    return _check(source, TrainConfig(**clean))


# ---- schedule and EMA ----------------------------------------------------------------------------
def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of `lr` at optimizer step `step`: linear warm-up, then cosine to `min_lr_ratio`."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.total_steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema = decay * ema + (1 - decay) * model for parameters; buffers are copied."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def param_hash(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def drop_history(scene, p: float):
    """The batched scene with the past (all history steps but the current one) of each predicted
    agent hidden with probability `p` (torch's global generator, so seeded and resumable)."""
    hide = scene.predicted & (torch.rand(scene.predicted.shape, device=scene.predicted.device) < p)  # [B, A]
    valid = scene.agent_valid.clone()  # [B, A, T_h]
    valid[..., :-1] &= ~hide[..., None]
    return dataclasses.replace(scene, agent_valid=valid)


# ---- validation ----------------------------------------------------------------------------------
@torch.no_grad()
def validate(model, dataset, cfg: TrainConfig, device: torch.device) -> dict[str, Any]:
    """ADE/FDE of one sample and minADE/minFDE over `val_samples` at the model's horizon (m)."""
    from model.metrics import displacement_errors

    model.eval()
    n = len(dataset) if not cfg.val_windows else min(cfg.val_windows, len(dataset))
    horizon = model.cfg.t_future * model.cfg.dt
    tag = f"{int(round(horizon))}s" if abs(horizon - round(horizon)) < 1e-9 else f"{horizon:g}s"
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for i in np.unique(np.linspace(0, len(dataset) - 1, n).round().astype(np.int64)).tolist():
        scene, future = dataset[i]
        if not bool(scene.predicted.any()):
            continue
        g = torch.Generator(device=device.type)
        g.manual_seed(cfg.seed * 1_000_003 + i)
        one = model.generate(scene, num_samples=1, generator=g)
        many = model.generate(scene, num_samples=cfg.val_samples, generator=g)
        gt, gv, mask = future.state[..., :2], future.valid, scene.predicted
        e1 = displacement_errors(one.xy.cpu(), gt, gv, mask, dt=scene.dt, horizons_s=(horizon,))
        ek = displacement_errors(many.xy.cpu(), gt, gv, mask, dt=scene.dt, horizons_s=(horizon,))
        for name, res in (("ade", e1[f"ade_{tag}"]), ("fde", e1[f"fde_{tag}"]),
                          ("min_ade", ek[f"min_ade_{tag}"]), ("min_fde", ek[f"min_fde_{tag}"])):  # fmt: skip
            if res.valid:
                c = int(res.count)
                sums[name] = sums.get(name, 0.0) + float(res.value) * c
                counts[name] = counts.get(name, 0) + c
    out: dict[str, Any] = {"horizon_s": horizon, "windows": n, "samples": cfg.val_samples}
    for name in ("ade", "fde", "min_ade", "min_fde"):
        out[f"{name}_{tag}"] = sums[name] / counts[name] if counts.get(name) else None
        out[f"{name}_agents"] = counts.get(name, 0)
    return out


# ---- the run -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Dist:
    """Where this process stands in a torchrun job."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_dist(cfg: TrainConfig) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if cfg.device == "cuda" else "gloo"
    if cfg.device == "cuda":
        torch.cuda.set_device(local)
    dist.init_process_group(backend=backend, timeout=datetime.timedelta(minutes=30))
    return Dist(rank, local, world)


def _rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(s: Mapping[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])


def combined_stats(summaries: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Count-weighted mean speed and per-step displacement over the training manifests."""
    out = {}
    for key in ("speed_mps", "step_displacement_m"):
        n = s = 0.0
        for m in summaries:
            st = (m.get("stats") or {}).get(key) or {}
            c = float(st.get("count", 0) or 0)
            n += c
            s += c * float(st.get("mean", 0.0) or 0.0)
        out[key] = s / n if n else float("nan")
    return out


def train(cfg: TrainConfig, resume: bool = False, progress: bool | None = None) -> dict[str, Any]:
    """Run one training job (or this rank's part of one); returns the last validation figures."""
    from tqdm import tqdm

    from model.checkpoint import load_checkpoint, save_checkpoint
    from model.config import NormStats, preset
    from model.data.dataset import ShardSampler, WindowDataset, list_shards, make_loader
    from model.tsdit import TSDiT

    dist_info = _init_dist(cfg)
    try:
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        device = torch.device(f"cuda:{dist_info.local_rank}" if cfg.device == "cuda" else "cpu")
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        out = Path(cfg.out)
        if dist_info.main:
            out.mkdir(parents=True, exist_ok=True)
        mcfg = preset(cfg.preset, **{**cfg.model, "device": device.type})

        shards, summaries = [], []
        for folder in cfg.data:
            folder_shards, folder_summary = list_shards([folder], exclude=cfg.val_shards)
            shards += folder_shards * repeats(cfg, folder)
            summaries += folder_summary
        val_list = list_shards(cfg.val)[0] if cfg.val else []
        if cfg.val_shards:
            val_list += list_shards(cfg.data, include=cfg.val_shards)[0]
        if not shards:
            raise TrainConfigError(f"{cfg.data}: no training shards (all held out for validation?)")
        train_ds = WindowDataset(shards, cfg.max_agents, mcfg.t_future, cfg.seed, cfg.cache_shards, rotate=cfg.rotate)
        val_ds = WindowDataset(val_list, cfg.max_agents, mcfg.t_future, cfg.seed, 1, random_crop=False)
        if len(train_ds) == 0:
            raise TrainConfigError(f"{cfg.data}: the shards hold no windows")
        if cfg.init_from:  # its weights come with its normalisation: the new data's is not used
            start, _ = load_checkpoint(cfg.init_from, map_location=device)
            norm = start.norm
            try:
                mcfg = start.cfg.replace(**cfg.model, device=device.type)
                model = TSDiT(mcfg, norm).to(device)
                # (a route encoder added by `model.route_ahead` starts at zero: the only weights it may lack)
                missing, unexpected = model.load_state_dict(start.state_dict(), strict=False)
                added = [k for k in missing if not k.startswith("encoder.route.")]
                if added or unexpected:
                    raise ValueError(f"missing weights {added}, unexpected {list(unexpected)}")
            except (ValueError, RuntimeError) as e:
                raise TrainConfigError(f"{cfg.init_from}: cannot start from it with model={cfg.model} ({e})") from e
            model.train()
            del start
        else:
            stats = combined_stats(summaries)
            norm = NormStats(
                delta_scale_m=float(stats["step_displacement_m"]) if stats["step_displacement_m"] > 0.05 else 1.0,
                speed_scale_mps=float(stats["speed_mps"]) if stats["speed_mps"] > 0.5 else 10.0,
            )  # fmt: skip
            model = TSDiT(mcfg, norm).to(device)
        ema = copy.deepcopy(model).eval()
        for p in ema.parameters():
            p.requires_grad_(False)
        decay, no_decay = [], []
        for name, p in model.named_parameters():
            (no_decay if p.ndim < 2 or name.endswith(".bias") else decay).append(p)
        opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                 {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)  # fmt: skip
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))

        step, epoch, offset, best = 0, 0, 0, math.inf
        if resume:
            last, side = out / "last.pt", out / "last.state.pt"
            if not last.is_file() or not side.is_file():
                raise TrainConfigError(f"{out}: nothing to resume (last.pt and last.state.pt are needed)")
            ema_loaded, _extra = load_checkpoint(last, map_location=device)
            ema.load_state_dict(ema_loaded.state_dict())
            state = torch.load(side, map_location=device, weights_only=False)
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            step, epoch, offset, best = state["step"], state["epoch"], state["offset"], state["best"]
            _set_rng_state(state["rng"])
            if dist_info.main:
                log.info("resumed from %s at step %d", last, step)

        net: torch.nn.Module = model
        if dist_info.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)

        sampler = ShardSampler(train_ds, cfg.seed, dist_info.rank, dist_info.world_size)
        loader = make_loader(train_ds, cfg.batch_size, sampler, cfg.num_workers, cfg.seed + dist_info.rank)
        batches_per_epoch = len(loader)
        manifest = [{k: v for k, v in m.items()} for m in summaries]
        metrics_path = out / "metrics.jsonl"
        validation: dict[str, Any] = {}

        def write_metrics(rec: dict) -> None:
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec, sort_keys=True) + "\n")

        def save(kind: str) -> None:
            extra = {"train_config": cfg.to_dict(), "manifest": manifest, "validation": validation,
                     "step": step, "norm_stats": norm.to_list()}  # fmt: skip
            save_checkpoint(out / f"{kind}.pt", ema, extra)
            if kind == "last":
                side = {"model": model.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(), "step": step, "epoch": epoch, "offset": offset,
                        "best": best, "rng": _rng_state()}  # fmt: skip
                tmp = out / f".last.state.pt.tmp{os.getpid()}"
                torch.save(side, tmp)
                os.replace(tmp, out / "last.state.pt")

        def run_validation() -> None:
            nonlocal validation, best
            if dist_info.main and len(val_ds):
                t_v = time.perf_counter()
                validation = validate(ema, val_ds, cfg, device)
                validation["step"] = step
                validation["seconds"] = round(time.perf_counter() - t_v, 3)
                write_metrics({"kind": "val", **validation})
                key = next(k for k in validation if k.startswith("min_ade_") and not k.endswith("agents"))
                score = validation[key]
                if score is not None and score < best:
                    best = score
                    save("best")
                log.info("step %d: val %s", step, {k: round(v, 3) if isinstance(v, float) else v
                                                    for k, v in validation.items()})  # fmt: skip
            if dist_info.world_size > 1:
                torch.distributed.barrier()

        if dist_info.main:
            log.info("training %s (%d parameters) on %d windows from %d shards (%d validation windows), "
                     "%d processes, batch %d each, %d steps -> %s", cfg.preset, model.num_parameters(),
                     len(train_ds), len(shards), len(val_ds), dist_info.world_size, cfg.batch_size,
                     cfg.total_steps, out)  # fmt: skip
        show = (sys.stderr.isatty() if progress is None else progress) and dist_info.main
        bar = tqdm(total=cfg.total_steps, initial=step, disable=not show, unit="step", desc="train")
        acc: dict[str, float] = {}
        acc_n = 0
        t_log, windows_log = time.perf_counter(), 0
        model.train()
        while step < cfg.total_steps:
            sampler.set_epoch(epoch, offset * cfg.batch_size)
            for scene, future in loader:
                scene, future = scene.to(device), future.to(device)
                if cfg.history_dropout > 0:
                    scene = drop_history(scene, cfg.history_dropout)
                losses = net(scene, future)
                opt.zero_grad(set_to_none=True)
                losses["total"].backward()
                gnorm = torch.nn.utils.clip_grad_norm_(
                    model.parameters(), cfg.grad_clip if cfg.grad_clip else math.inf
                )
                opt.step()
                sched.step()
                ema_update(ema, model, cfg.ema_decay if step >= cfg.warmup_steps else min(cfg.ema_decay, 0.9))
                step += 1
                offset += 1
                windows_log += scene.agent_state.shape[0]
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + float(v.detach())
                acc["grad_norm"] = acc.get("grad_norm", 0.0) + float(gnorm)
                acc_n += 1
                bar.update(1)
                if step % cfg.log_every == 0 or step == cfg.total_steps:
                    vals = torch.tensor([acc[k] / acc_n for k in sorted(acc)], dtype=torch.float64)
                    if dist_info.world_size > 1:
                        vals = vals.to(device)
                        torch.distributed.all_reduce(vals)
                        vals = vals.cpu() / dist_info.world_size
                    if dist_info.main:
                        dt_log = time.perf_counter() - t_log
                        rec = {"kind": "train", "step": step, "epoch": epoch, "lr": sched.get_last_lr()[0],
                               **{k: float(v) for k, v in zip(sorted(acc), vals.tolist())},
                               "steps_per_s": acc_n / dt_log, "windows_per_s": windows_log * dist_info.world_size / dt_log}  # fmt: skip
                        write_metrics(rec)
                        bar.set_postfix(
                            loss=f"{rec['total']:.3f}", ade=f"{rec.get('ade_m', float('nan')):.2f}"
                        )
                    acc, acc_n, t_log, windows_log = {}, 0, time.perf_counter(), 0
                if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.total_steps:
                    run_validation()
                if (
                    cfg.ckpt_every
                    and step % cfg.ckpt_every == 0
                    and step < cfg.total_steps
                    and dist_info.main
                ):
                    save("last")
                if step >= cfg.total_steps:
                    break
            else:
                epoch, offset = epoch + 1, 0
                if batches_per_epoch == 0:
                    break
        bar.close()
        run_validation()
        hashes = [param_hash(model)]
        if dist_info.world_size > 1:
            gathered: list[Any] = [None] * dist_info.world_size
            torch.distributed.all_gather_object(gathered, hashes[0])
            hashes = gathered
        if dist_info.main:
            save("last")
            if not (out / "best.pt").is_file():
                save("best")
            write_metrics({"kind": "end", "step": step, "world_size": dist_info.world_size, "param_hashes": hashes,
                           "ranks_agree": len(set(hashes)) == 1})  # fmt: skip
            log.info("done at step %d -> %s (ranks agree: %s)", step, out, len(set(hashes)) == 1)
        return validation
    finally:
        if dist_info.world_size > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


# ---- command line --------------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="training config (YAML)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config key (repeatable; model.KEY=VALUE for a model field)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--no-progress", dest="progress", action="store_false", default=None, help="no progress bar"
    )


def register(subparsers) -> None:
    """Add the `train` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser("train", help="train TSDiT on recorded shards (torchrun for several processes)")
    _add_arguments(p)
    p.set_defaults(func=_cmd_train)


def _cmd_train(args) -> int:
    cfg = load_train_config(args.config, parse_set(args.overrides))
    train(cfg, resume=args.resume, progress=args.progress)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m model.train CONFIG.yaml ...` (what torchrun runs in every process)."""
    p = argparse.ArgumentParser(prog="python -m model.train", description=__doc__.splitlines()[0])
    _add_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    args = p.parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s [rank {rank}] %(name)s: %(message)s")  # fmt: skip
    try:
        return _cmd_train(args)
    except ValueError as e:  # TrainConfigError, ShardError, CheckpointError: one line, exit 2
        log.error("%s", e)
        return 2


if __name__ == "__main__":
    sys.exit(main())
