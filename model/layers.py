"""Shared building blocks: MLPs, `modulate()`, the neighbour search and gathered local attention.

Attention here is *local*: every query attends to `k` keys named by an index tensor `idx [B, Q, k]`
with a mask `[B, Q, k]`, so cost is O(Q * k), never O(Q * N). Absolute positions never enter a
token; the geometry of each (query, key) pair enters as a learned embedding of relative features
(`relative_features()`), added to the keys and values. That makes the network translation-equivariant.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

REL_DIM = 6  # relative features per (query, key) pair, see relative_features()
ATTN_CHUNK_BYTES = 1 << 20  # gathered keys and values per chunk of queries in LocalAttention (bytes)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN modulation: x * (1 + scale) + shift (all broadcast to x's shape)."""
    return x * (1 + scale) + shift


class MLP(nn.Module):
    """Linear -> ReLU -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def knn_indices(
    query_xy: torch.Tensor,  # [B, Q, 2] m
    query_valid: torch.Tensor,  # [B, Q] bool
    key_xy: torch.Tensor,  # [B, N, 2] m
    key_valid: torch.Tensor,  # [B, N] bool
    k: int,
    chunk: int = 1024,
    method: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the `k` nearest valid keys of every query, by Euclidean distance.

    Returns `idx [B, Q, k']` (i64) and `mask [B, Q, k']` (bool) with k' = min(k, N): fewer than k valid
    keys leave masked slots; invalid queries get an all-False mask. Slots are sorted nearest
    first, so `idx[..., :j]` are the j nearest. On CPU a k-d tree
    (scipy cKDTree, O((Q + N) log N)); elsewhere a brute-force cdist + topk chunked over queries so that
    2,000 x 5,000 stays small in memory. `method`: "auto", "kdtree" or "brute".
    """
    if method not in ("auto", "kdtree", "brute"):
        raise ValueError(f"knn_indices: method {method!r}")
    b, q, n = query_xy.shape[0], query_xy.shape[1], key_xy.shape[1]
    kk = min(k, n)
    if kk == 0 or q == 0:
        z = torch.zeros(b, q, kk, dtype=torch.long, device=query_xy.device)
        return z, z.bool()
    if method == "kdtree" or (method == "auto" and query_xy.device.type == "cpu"):
        return _knn_kdtree(query_xy, query_valid, key_xy, key_valid, kk)
    idx_parts, mask_parts = [], []
    key_xy = key_xy.float()
    for s in range(0, q, chunk):
        qx = query_xy[:, s : s + chunk].float()  # [B, q, 2]
        d = torch.cdist(qx, key_xy, compute_mode="donot_use_mm_for_euclid_dist")  # [B, q, N]
        d = d.masked_fill(~key_valid[:, None, :], math.inf)  # [B, q, N]
        dist, idx = d.topk(kk, dim=-1, largest=False, sorted=True)  # [B, q, k']
        mask = torch.isfinite(dist) & query_valid[:, s : s + chunk, None]  # [B, q, k']
        idx_parts.append(idx)
        mask_parts.append(mask)
    return torch.cat(idx_parts, 1), torch.cat(mask_parts, 1)  # [B, Q, k'] x2


def _knn_kdtree(
    query_xy: torch.Tensor, query_valid: torch.Tensor, key_xy: torch.Tensor, key_valid: torch.Tensor, kk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """knn_indices() with one scipy cKDTree per scene (CPU)."""
    b, q = query_xy.shape[:2]
    idx = np.zeros((b, q, kk), np.int64)  # [B, Q, k']
    mask = np.zeros((b, q, kk), bool)  # [B, Q, k']
    for i in range(b):
        tree = KeyTree.build(key_xy[i].detach().cpu().numpy().astype(np.float64), key_valid[i].cpu().numpy())
        idx[i], mask[i] = tree.query(query_xy[i].detach().cpu().numpy().astype(np.float64), query_valid[i].cpu().numpy(), kk)
    dev = query_xy.device
    return torch.from_numpy(idx).to(dev), torch.from_numpy(mask).to(dev)


class KeyTree:
    """A k-d tree over the valid keys of one scene, kept to answer nearest-key queries (CPU)."""

    def __init__(self, tree: cKDTree | None, keep: np.ndarray):
        self.tree = tree
        self.keep = keep  # [N_valid] i64, key index of each tree point

    @staticmethod
    def build(key_xy: np.ndarray, key_valid: np.ndarray) -> KeyTree:
        """key_xy [N, 2] f64 m, key_valid [N] bool."""
        keep = np.flatnonzero(key_valid)
        return KeyTree(cKDTree(key_xy[keep]) if keep.size else None, keep)

    def query(self, query_xy: np.ndarray, query_valid: np.ndarray, kk: int) -> tuple[np.ndarray, np.ndarray]:
        """The kk nearest keys of each query (query_xy [Q, 2] f64 in the keys' frame) -> idx, mask
        [Q, kk] (missing neighbours and invalid queries: masked, index 0)."""
        q = len(query_xy)
        idx, mask = np.zeros((q, kk), np.int64), np.zeros((q, kk), bool)
        rows = np.flatnonzero(query_valid)
        if self.tree is None or rows.size == 0 or kk == 0:
            return idx, mask
        dist, j = self.tree.query(query_xy[rows], k=kk)
        dist, j = dist.reshape(rows.size, kk), j.reshape(rows.size, kk)  # [Q_valid, k'] (missing: inf, index N_valid)
        ok = np.isfinite(dist)
        idx[rows] = np.where(ok, self.keep[np.minimum(j, self.keep.size - 1)], 0)
        mask[rows] = ok
        return idx, mask


def gather_tokens(tokens: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """tokens [B or 1, N, D], idx [B or 1, Q, k] -> [B, Q, k, D] (the keys named by idx)."""
    b, n, d = tokens.shape
    bi, q, k = idx.shape
    if n == 0 or k == 0:
        return tokens.new_zeros(max(b, bi), q, k, d)
    if b == 1:
        return tokens[0].index_select(0, idx.reshape(-1)).view(bi, q, k, d)  # [Bi, Q, k, D]
    idx = idx.expand(b, q, k)  # [B, Q, k]
    flat = idx + torch.arange(b, device=idx.device)[:, None, None] * n  # [B, Q, k]
    return tokens.reshape(b * n, d).index_select(0, flat.reshape(-1)).view(b, q, k, d)  # [B, Q, k, D]


def gather_rows(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values [B, N, C...], idx [B, Q, k] -> [B, Q, k, C...] (any trailing shape)."""
    b, n = values.shape[:2]
    trail = values.shape[2:]
    flat = values.reshape(b, n, math.prod(trail))  # [B, N, C]
    return gather_tokens(flat, idx).reshape(*idx.shape, *trail)


def relative_features(
    query_xy: torch.Tensor,  # [B, Q, 2] m
    query_yaw: torch.Tensor,  # [B, Q] rad
    key_xy: torch.Tensor,  # [B, Q, k, 2] m
    key_dir: torch.Tensor | None,  # [B, Q, k, 2] unit heading (cos, sin) of each key, or None
    scale_m: float,
) -> torch.Tensor:
    """Geometry of each (query, key) pair in the query's heading frame -> [B, Q, k, REL_DIM].

    Columns: dx, dy (rotated into the query's frame, / scale_m), log(1 + distance), cos and sin of
    the key's heading relative to the query's (0 where the key has no heading), has-heading flag.
    """
    c, s = torch.cos(query_yaw)[..., None], torch.sin(query_yaw)[..., None]  # [B, Q, 1] x2
    d = key_xy - query_xy[:, :, None, :]  # [B, Q, k, 2]
    dx = c * d[..., 0] + s * d[..., 1]  # [B, Q, k]
    dy = -s * d[..., 0] + c * d[..., 1]  # [B, Q, k]
    dist = torch.sqrt(dx * dx + dy * dy + 1e-12)  # [B, Q, k]
    if key_dir is None:
        rc = rs = has = torch.zeros_like(dx)  # [B, Q, k]
    else:
        rc = c * key_dir[..., 0] + s * key_dir[..., 1]  # [B, Q, k] cos(yaw_j - yaw_i)
        rs = -s * key_dir[..., 0] + c * key_dir[..., 1]  # [B, Q, k] sin(yaw_j - yaw_i)
        has = (key_dir.abs().sum(-1) > 0).to(dx.dtype)  # [B, Q, k]
    return torch.stack([dx / scale_m, dy / scale_m, torch.log1p(dist), rc, rs, has], -1)  # [B, Q, k, 6]


class LocalAttention(nn.Module):
    """Multi-head attention of each query over its k gathered keys, with relative-geometry embedding.

    Keys and values are projected per *token* (`tokens [B or 1, N, D]`), then gathered by
    `idx [B or 1, Q, k]`; the embedding of the pair geometry `rel [B or 1, Q, k, REL_DIM]` is added to
    every gathered key and value (equivalent to adding it to the token before a linear projection).
    Masked keys get exactly zero weight; a query with no valid key gets a zero output.
    """

    def __init__(self, d: int, heads: int, rel_dim: int = REL_DIM, d_rel: int = 16) -> None:
        super().__init__()
        self.heads = heads
        self.rel = MLP(rel_dim, d_rel, 2 * d)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def rel_embed(self, rel: torch.Tensor) -> torch.Tensor:
        """[.., REL_DIM] -> [.., 2D]: the geometry's contribution to keys and values (cacheable)."""
        return self.rel(rel)

    def forward(
        self,
        x: torch.Tensor,  # [B, Q, D] queries
        tokens: torch.Tensor,  # [B or 1, N, D] key tokens
        idx: torch.Tensor,  # [B or 1, Q, k]
        mask: torch.Tensor,  # [B or 1, Q, k] bool
        rel: torch.Tensor,  # [B or 1, Q, k, REL_DIM]
        rel_kv: torch.Tensor | None = None,  # [B or 1, Q, k, 2D] precomputed rel_embed(rel)
        kv_tok: torch.Tensor | None = None,  # [B or 1, N, 2D] precomputed self.kv(tokens)
    ) -> torch.Tensor:
        b, q, d = x.shape
        k, h = idx.shape[-1], self.heads
        if k == 0 or q == 0:
            return torch.zeros_like(x)
        kv_tok = self.kv(tokens) if kv_tok is None else kv_tok  # [B or 1, N, 2D]
        qh = self.q(x).view(b, q, 1, h, d // h)  # [B, Q, 1, H, Dh]
        # Queries in chunks whose gathered keys and values (and their geometry embedding) stay within
        # a core's cache: the work is memory-bound (measured at 500 queries x 32 keys: 5.9 ms in one
        # piece). Each query's arithmetic is the same in every chunk.
        step = max(1, ATTN_CHUNK_BYTES // max(1, b * k * 2 * d * kv_tok.element_size()))
        parts = []
        for s in range(0, q, step):
            part_kv = self.rel_embed(rel[:, s : s + step]) if rel_kv is None else rel_kv[:, s : s + step]
            parts.append(self._attend(qh[:, s : s + step], kv_tok, idx[:, s : s + step], mask[:, s : s + step], part_kv))
        return self.out(torch.cat(parts, 1).reshape(b, q, d))  # [B, Q, D]

    def _attend(self, qh: torch.Tensor, kv_tok: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor,
                rel_kv: torch.Tensor) -> torch.Tensor:  # fmt: skip
        """Attention of the queries qh [B, q, 1, H, Dh] over their gathered keys -> [B, q, H, Dh]."""
        b, q, _, h, dh = qh.shape
        k = idx.shape[-1]
        kv = gather_tokens(kv_tok, idx)  # [B, q, k, 2D] (a fresh tensor: safe to add in place)
        kv = kv.add_(rel_kv) if rel_kv.shape[0] == kv.shape[0] else kv + rel_kv  # [B, q, k, 2D]
        key, val = kv.view(kv.shape[0], q, k, 2, h, dh).unbind(3)  # [B, q, k, H, Dh] x2
        logits = (key * qh).sum(-1) / math.sqrt(dh)  # [B, q, k, H]
        logits = logits.masked_fill(~mask[..., None], torch.finfo(logits.dtype).min)  # [B, q, k, H]
        w = torch.softmax(logits, 2) * mask.any(-1)[:, :, None, None]  # [B, q, k, H]
        return (w.to(val.dtype)[..., None] * val).sum(2)  # [B, q, H, Dh]


class AttentionBlock(nn.Module):
    """Pre-LN residual block: x + attn(LN(x), LN(tokens)); x + MLP(LN(x)). Self-attention: tokens = x."""

    def __init__(self, d: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attn = LocalAttention(d, heads)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = MLP(d, int(d * mlp_ratio), d)

    def token_kv(self, tokens: torch.Tensor) -> torch.Tensor:
        """Keys and values of un-normalised tokens [.., N, D] -> [.., N, 2D] (cacheable for static tokens)."""
        return self.attn.kv(self.norm_kv(tokens))

    def forward(
        self,
        x: torch.Tensor,  # [B, Q, D]
        tokens: torch.Tensor,  # [B or 1, N, D] un-normalised key tokens
        idx: torch.Tensor,  # [B or 1, Q, k]
        mask: torch.Tensor,  # [B or 1, Q, k]
        rel: torch.Tensor,  # [B or 1, Q, k, REL_DIM]
        kv_tok: torch.Tensor | None = None,  # [B or 1, N, 2D] precomputed token_kv(tokens)
    ) -> torch.Tensor:
        if kv_tok is None:
            kv_tok = self.token_kv(tokens)  # [B or 1, N, 2D]
        x = x + self.attn(self.norm_q(x), tokens, idx, mask, rel, kv_tok=kv_tok)  # [B, Q, D]
        return x + self.mlp(self.norm_mlp(x))  # [B, Q, D]


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps t [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)  # [dim/2]
    args = t.float()[:, None] * freqs[None]  # [B, dim/2]
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)  # [B, 2*(dim/2)]
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], -1)  # [B, dim]
    return emb
