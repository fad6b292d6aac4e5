"""Training windows from shard folders as a torch Dataset, a shard-grouped sampler and a DataLoader.

`WindowDataset` indexes every window of every shard listed in the folders' manifests (each shard is
checked against its manifest line when first read). An item is `(SceneTensors, FutureTensors)`;
windows with more than `max_agents` agents are cropped to the `max_agents` agents nearest a random
centre (a predicted agent), keeping every lane and signal (the model attends to the nearest ones);
a window without signals gets one masked padding signal.

Decompressing a shard costs far more than cutting a window from it, so `ShardSampler` visits shards
in a random order and the windows of each shard in a random order, and every worker keeps the last
few shards it read. It also splits the stream between DDP ranks (like DistributedSampler). A
sampled index carries its epoch (`index = epoch * len + window`), so crops differ between epochs
and stay reproducible, even with persistent workers.
"""

from __future__ import annotations

import collections
import dataclasses
import fnmatch
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from model.data.shards import Shard, ShardError, read_manifest, read_shard
from model.scene import FutureTensors, SceneTensors, collate, collate_future


def list_shards(folders: Sequence[str | Path], exclude: Sequence[str] = (), include: Sequence[str] | None = None
                ) -> tuple[list[tuple[Path, dict]], list[dict]]:  # fmt: skip
    """(path, manifest entry) of every shard in `folders`, and each folder's manifest summary.

    `include` / `exclude` are fnmatch patterns on shard file names (e.g. "t_grid*"); `include=None`
    takes every shard.
    """
    shards: list[tuple[Path, dict]] = []
    summaries: list[dict] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            raise ShardError(f"{folder}: no such shard folder")
        m = read_manifest(folder)
        summaries.append({"folder": str(folder), **{k: m.get(k) for k in ("source", "licence", "seeds",
                          "car_following", "demand_scale", "startup_delay", "closed_loop", "counts", "stats",
                          "command")}})  # fmt: skip
        for entry in m["shards"]:
            name = entry.get("file", "")
            if include is not None and not any(fnmatch.fnmatch(name, p) for p in include):
                continue
            if any(fnmatch.fnmatch(name, p) for p in exclude):
                continue
            path = folder / name
            if not path.is_file():
                raise ShardError(f"{path}: listed in {folder / 'manifest.json'} but missing")
            shards.append((path, entry))
    return shards, summaries


def crop_window(scene: SceneTensors, future: FutureTensors, max_agents: int, rng: np.random.Generator
                ) -> tuple[SceneTensors, FutureTensors]:  # fmt: skip
    """Keep the `max_agents` agents nearest a random predicted agent (by current position)."""
    a = scene.num_agents
    if a <= max_agents:
        return scene, future
    cur = scene.agent_state[:, -1, :2].numpy()  # [A, 2]
    cand = np.flatnonzero(scene.predicted.numpy())
    centre = cur[rng.choice(cand)] if len(cand) else cur[rng.integers(a)]
    dist = np.linalg.norm(cur - centre, axis=-1)  # [A]
    keep = torch.from_numpy(np.sort(np.argsort(dist, kind="stable")[:max_agents]))  # [max_agents]
    pick = lambda t: t[keep]  # noqa: E731
    scene = SceneTensors(
        agent_state=pick(scene.agent_state), agent_valid=pick(scene.agent_valid),
        agent_size=pick(scene.agent_size), agent_type=pick(scene.agent_type), predicted=pick(scene.predicted),
        lane_xy=scene.lane_xy, lane_valid=scene.lane_valid, lane_attr=scene.lane_attr,
        signal_xy=scene.signal_xy, signal_state=scene.signal_state, signal_valid=scene.signal_valid,
        origin=scene.origin, dt=scene.dt, agent_signal=None if scene.agent_signal is None else pick(scene.agent_signal),
        agent_route=None if scene.agent_route is None else pick(scene.agent_route),
        agent_route_valid=None if scene.agent_route_valid is None else pick(scene.agent_route_valid),
    )  # fmt: skip
    return scene, FutureTensors(pick(future.state), pick(future.valid))


def rotate_window(scene: SceneTensors, future: FutureTensors, angle: float) -> tuple[SceneTensors, FutureTensors]:
    """The window turned by `angle` (rad, counter-clockwise) about the scene frame's origin: every
    position (agents, lanes, stop lines, the future) rotated and every heading turned by the same
    angle, wrapped to (-pi, pi]. Speeds, sizes, masks and signal states are unchanged, and so is
    `origin`: the window is a turned copy of the recorded world (training augmentation), not the same
    place in the network."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, s], [-s, c]], dtype=torch.float32)  # row vectors: xy @ rot turns by angle

    def turn_state(state: torch.Tensor) -> torch.Tensor:  # [..., 4] (x, y, yaw, speed)
        yaw = state[..., 2] + angle
        yaw = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        return torch.cat([state[..., :2] @ rot, yaw[..., None], state[..., 3:]], -1)

    scene = dataclasses.replace(
        scene, agent_state=turn_state(scene.agent_state), lane_xy=scene.lane_xy @ rot,
        signal_xy=scene.signal_xy @ rot, map_key="",
        agent_route=None if scene.agent_route is None else scene.agent_route @ rot,
    )  # fmt: skip
    return scene, FutureTensors(turn_state(future.state), future.valid)


def pad_empty_signals(scene: SceneTensors) -> SceneTensors:
    """A scene without signals gets one invalid padding signal (`signal_valid` False).

    Networks without traffic lights (highways) give S = 0, and a batch of such windows once made the
    model's neighbour gather fail on the empty axis (model.layers.gather_rows); one masked entry means
    the same thing and keeps every batch non-empty on that axis.
    """
    if scene.num_signals:
        return scene
    t_h = scene.num_history
    return dataclasses.replace(
        scene,
        signal_xy=torch.zeros(1, 2, dtype=torch.float32),
        signal_state=torch.zeros(1, t_h, dtype=torch.int64),
        signal_valid=torch.zeros(1, dtype=torch.bool),
    )


class WindowDataset(Dataset):
    """Every window of the given shards; items are `(SceneTensors, FutureTensors)`.

    Args:
        shards: (path, manifest entry) pairs, e.g. from `list_shards()`.
        max_agents: crop windows with more agents than this (0: never crop).
        t_future: future steps returned (the first `t_future` of the recorded ones; None: all).
        seed: seeds the crops (with the epoch and the window's index).
        cache_shards: shards kept decompressed per process.
        random_crop: False: crop around the first predicted agent (deterministic, for validation).
        rotate: turn each window by a random angle (`rotate_window`), seeded like the crops.
    """

    def __init__(self, shards: Sequence[tuple[Path, dict]], max_agents: int = 0, t_future: int | None = None,
                 seed: int = 0, cache_shards: int = 2, random_crop: bool = True, rotate: bool = False):  # fmt: skip
        self.shards = list(shards)
        self.max_agents = max_agents
        self.t_future = t_future
        self.seed = seed
        self.cache_shards = max(1, cache_shards)
        self.random_crop = random_crop
        self.rotate = rotate
        counts = [int(e["windows"]) for _, e in self.shards]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # [N_shards + 1]
        self._cache: collections.OrderedDict[int, Shard] = collections.OrderedDict()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(shard, window within the shard) of a dataset index."""
        s = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return s, index - int(self.offsets[s])

    def shard(self, s: int) -> Shard:
        if s in self._cache:
            self._cache.move_to_end(s)
            return self._cache[s]
        path, entry = self.shards[s]
        shard = read_shard(path, entry)
        if t := self.t_future:
            if shard.arrays["future_state"].shape[2] < t:
                raise ShardError(f"{path}: {shard.arrays['future_state'].shape[2]} future steps, need {t}")
        self._cache[s] = shard
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return shard

    def __getitem__(self, index: int) -> tuple[SceneTensors, FutureTensors]:
        n = len(self)
        epoch, index = divmod(int(index), n)
        s, w = self.locate(index)
        scene, future = self.shard(s).window(w)
        if self.t_future is not None:
            future = FutureTensors(future.state[:, : self.t_future], future.valid[:, : self.t_future])
        if self.max_agents and scene.num_agents > self.max_agents:
            if self.random_crop:
                rng = np.random.default_rng([self.seed, epoch, index])
            else:
                rng = np.random.default_rng([self.seed, index])
            scene, future = crop_window(scene, future, self.max_agents, rng)
        if self.rotate:
            angle = np.random.default_rng([self.seed, epoch, index, 1]).uniform(-math.pi, math.pi)
            scene, future = rotate_window(scene, future, float(angle))
        return pad_empty_signals(scene), future


class ShardSampler(Sampler[int]):
    """Shards in random order, windows of each shard in random order, split between DDP ranks.

    Every rank gets `ceil(N / world_size)` indices per epoch (the stream is padded by wrapping around,
    as DistributedSampler does). `start` skips that many of this rank's indices of the first epoch
    iterated (used to resume mid-epoch).
    """

    def __init__(self, dataset: WindowDataset, seed: int = 0, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True):  # fmt: skip
        self.dataset = dataset
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.epoch = 0
        self.start = 0

    def __len__(self) -> int:
        return math.ceil(len(self.dataset) / self.world_size)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = epoch
        self.start = start

    def order(self, epoch: int) -> np.ndarray:
        ds = self.dataset
        n = len(ds)
        if not self.shuffle:
            idx = np.arange(n)
        else:
            rng = np.random.default_rng([self.seed, epoch])
            parts = [int(ds.offsets[s]) + rng.permutation(int(ds.offsets[s + 1] - ds.offsets[s]))
                     for s in rng.permutation(len(ds.shards))]  # fmt: skip
            idx = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        per_rank = len(self)
        if len(idx) and len(idx) < per_rank * self.world_size:
            idx = np.resize(idx, per_rank * self.world_size)
        # contiguous blocks per rank keep each rank's reads within few shards
        return idx[self.rank * per_rank : (self.rank + 1) * per_rank] + epoch * n

    def __iter__(self) -> Iterator[int]:
        idx = self.order(self.epoch)[self.start :]
        return iter(int(i) for i in idx)


def collate_windows(
    items: Sequence[tuple[SceneTensors, FutureTensors]],
) -> tuple[SceneTensors, FutureTensors]:
    """A batch of windows: `model.scene.collate` of the scenes, futures padded to the same agents."""
    scene = collate([s for s, _ in items])
    return scene, collate_future([f for _, f in items], scene.num_agents)


def make_loader(dataset: WindowDataset, batch_size: int, sampler: Sampler, num_workers: int = 1,
                seed: int = 0) -> DataLoader:  # fmt: skip
    """A DataLoader with persistent workers (so both cores are busy) and a seeded generator."""
    g = torch.Generator()
    g.manual_seed(seed)
    return DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, collate_fn=collate_windows, num_workers=num_workers,
        persistent_workers=num_workers > 0, generator=g, drop_last=False,
        prefetch_factor=4 if num_workers > 0 else None,
    )  # fmt: skip
