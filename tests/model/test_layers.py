import math

import torch

from model.layers import REL_DIM, LocalAttention, knn_indices, modulate, relative_features


def test_modulate_scales_and_shifts():
    x = torch.ones(2, 3)
    assert torch.equal(modulate(x, torch.full((2, 3), 2.0), torch.full((2, 3), 0.5)), torch.full((2, 3), 3.5))


def test_knn_kdtree_matches_brute_force_and_masks_missing():
    g = torch.Generator().manual_seed(0)
    q = torch.rand(2, 50, 2, generator=g) * 100  # [B, Q, 2]
    k = torch.rand(2, 30, 2, generator=g) * 100  # [B, N, 2]
    qv = torch.rand(2, 50, generator=g) > 0.2
    kv = torch.rand(2, 30, generator=g) > 0.5
    i1, m1 = knn_indices(q, qv, k, kv, 8, method="kdtree")
    i2, m2 = knn_indices(q, qv, k, kv, 8, method="brute", chunk=7)
    assert torch.equal(m1, m2)
    assert torch.equal(i1.masked_fill(~m1, -1), i2.masked_fill(~m2, -1))  # both nearest first
    assert not m1[~qv].any()  # invalid queries attend to nothing
    assert kv[torch.arange(2)[:, None, None], i1][m1].all()  # only valid keys
    few = knn_indices(q, qv, k, kv, 100)[1]  # k > N: k' = N, slots beyond the valid keys masked
    assert few.shape[-1] == 30 and torch.equal(few.sum(-1)[qv], kv.sum(-1)[:, None].expand(2, 50)[qv])


def test_knn_scales_to_2000_queries_and_5000_keys():
    g = torch.Generator().manual_seed(0)
    q, k = torch.rand(1, 2000, 2, generator=g) * 3000, torch.rand(1, 5000, 2, generator=g) * 3000
    idx, mask = knn_indices(
        q, torch.ones(1, 2000, dtype=torch.bool), k, torch.ones(1, 5000, dtype=torch.bool), 32
    )
    assert idx.shape == (1, 2000, 32) and mask.all()


def test_local_attention_with_big_k_equals_dense():
    torch.manual_seed(0)
    d, h, qn, n = 16, 4, 7, 11
    attn = LocalAttention(d, h)
    x, tok = torch.randn(1, qn, d), torch.randn(1, n, d)
    qxy, kxy = torch.randn(1, qn, 2) * 20, torch.randn(1, n, 2) * 20
    qyaw = torch.randn(1, qn)
    kdir = torch.nn.functional.normalize(torch.randn(1, n, 2), dim=-1)
    kvalid = torch.ones(1, n, dtype=torch.bool)
    kvalid[0, 3] = False
    idx, mask = knn_indices(qxy, torch.ones(1, qn, dtype=torch.bool), kxy, kvalid, k=64)
    rel = relative_features(qxy, qyaw, kxy[0][idx], kdir[0][idx], 20.0)  # [1, Q, k, R]
    local = attn(x, tok, idx, mask, rel)  # [1, Q, D]
    # dense reference: every query over every valid key
    rel_all = relative_features(
        qxy, qyaw, kxy[:, None].expand(1, qn, n, 2), kdir[:, None].expand(1, qn, n, 2), 20.0
    )
    assert rel_all.shape[-1] == REL_DIM
    kv = attn.kv(tok)[:, None] + attn.rel(rel_all)  # [1, Q, N, 2D]
    key, val = kv.view(1, qn, n, 2, h, d // h).unbind(3)  # [1, Q, N, H, Dh]
    qh = attn.q(x).view(1, qn, h, d // h)  # [1, Q, H, Dh]
    logits = torch.einsum("bqhc,bqnhc->bqhn", qh, key) / math.sqrt(d // h)
    logits = logits.masked_fill(~kvalid[:, None, None, :], -math.inf)
    dense = attn.out(torch.einsum("bqhn,bqnhc->bqhc", logits.softmax(-1), val).reshape(1, qn, d))
    torch.testing.assert_close(local, dense, atol=1e-5, rtol=1e-5)


def test_query_without_valid_keys_gets_zero_attention():
    attn = LocalAttention(8, 2)
    out = attn.forward(torch.randn(1, 3, 8), torch.randn(1, 4, 8), torch.zeros(1, 3, 2, dtype=torch.long),
                       torch.zeros(1, 3, 2, dtype=torch.bool), torch.zeros(1, 3, 2, REL_DIM))  # fmt: skip
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, attn.out.bias.expand(1, 3, 8))
