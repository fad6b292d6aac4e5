"""Checkpoints: one file holding the format version, the config, the weights, the normalisation
statistics and an `extra` dict (training manifest, validation figures), in plain containers so that
`torch.load(weights_only=True)` reads it. Every failure to load is a `CheckpointError` naming the file."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import torch

from model.config import NormStats, config_from_dict
from model.tsdit import TSDiT

FORMAT_NAME = "tsdit-sumo-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a loadable checkpoint of this format (one-line message naming the file)."""


def save_checkpoint(path: str | os.PathLike, model: TSDiT, extra: dict[str, Any] | None = None) -> Path:
    """Write `model` (config, weights, normalisation statistics) and `extra` to `path` atomically
    (a temporary file in the same folder, then a rename). `extra` must hold plain containers
    (dict, list, str, numbers, bool, None, tensors). Returns the path."""
    path = Path(path)
    payload = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "config": model.cfg.to_dict(),
        "norm_stats": model.norm.to_list(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu", sampling_steps: int | None = None,
    start_noise_scale: float | None = None,
) -> tuple[TSDiT, dict[str, Any]]:
    """Read a checkpoint -> (model in eval mode on `map_location`, extra). The config's device is
    replaced by `map_location`, its DDIM `sampling_steps` by `sampling_steps` and its
    `start_noise_scale` by `start_noise_scale` where given (inference settings: the weights do not
    depend on them). Raises CheckpointError for a missing, truncated or corrupted file, a
    non-checkpoint, another format version, or a config that does not match the weights; ValueError
    for `sampling_steps` outside 1..the schedule's training steps or `start_noise_scale` outside 0..1."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; say so rather than quote torch
        raise CheckpointError(f"{path}: not a readable checkpoint (not a torch.save archive: truncated or another file)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated, corrupted, not a torch file, or unsafe contents
        raise CheckpointError(f"{path}: not a readable checkpoint ({_one_line(e)})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{path}: not a {FORMAT_NAME} file")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version!r}, this code reads {FORMAT_VERSION}")
    missing = sorted({"config", "norm_stats", "state_dict", "extra"} - set(payload))
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    try:
        device = (
            torch.device(map_location).type
            if not isinstance(map_location, torch.device)
            else map_location.type
        )
        cfg = config_from_dict({**payload["config"], "device": device})
        stats = NormStats.from_list(list(payload["norm_stats"]))
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: bad config ({_one_line(e)})") from e
    if sampling_steps is not None:
        if not 1 <= sampling_steps <= cfg.diffusion_train_steps:
            raise ValueError(f"sampling steps {sampling_steps} outside 1..{cfg.diffusion_train_steps} "
                             f"(the diffusion steps {path.name} was trained with)")  # fmt: skip
        cfg = cfg.replace(sampling_steps=sampling_steps)
    if start_noise_scale is not None:
        if not 0.0 <= start_noise_scale <= 1.0:
            raise ValueError(f"start noise scale {start_noise_scale} outside 0..1")
        cfg = cfg.replace(start_noise_scale=float(start_noise_scale))
    model = TSDiT(cfg, stats)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{path}: config does not match the weights ({_one_line(e)})") from e
    if model.norm != stats:
        raise CheckpointError(f"{path}: normalisation statistics disagree with the weights' buffer")
    return model.eval(), payload["extra"]
