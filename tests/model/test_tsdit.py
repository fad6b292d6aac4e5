import dataclasses

import pytest
import torch

from model.config import NormStats
from model.scene import FutureTensors, SceneTensors, collate, collate_future
from model.tsdit import TSDiT, generate

OFFSET = (1234.5, -987.6)


def _gen(model: TSDiT, scene: SceneTensors, seed: int = 7, k: int = 2):
    return model.generate(scene, num_samples=k, generator=torch.Generator().manual_seed(seed))


def _pad(scene: SceneTensors, agents: int = 3, lanes: int = 2, signals: int = 1) -> SceneTensors:
    """Append padding (invalid, finite garbage) agents, lane pieces and signals."""
    g = torch.Generator().manual_seed(99)
    a, t, p = scene.num_agents, scene.num_history, scene.lane_xy.shape[1]

    def cat(x, extra):
        return torch.cat([x, extra.to(x.dtype)], 0)

    return (
        dataclasses.replace(
            scene,
            agent_state=cat(scene.agent_state, torch.randn(agents, t, 4, generator=g) * 30),
            agent_valid=cat(scene.agent_valid, torch.zeros(agents, t, dtype=torch.bool)),
            agent_size=cat(scene.agent_size, torch.ones(agents, 2)),
            agent_type=cat(scene.agent_type, torch.zeros(agents, dtype=torch.long)),
            predicted=cat(scene.predicted, torch.zeros(agents, dtype=torch.bool)),
            lane_xy=cat(scene.lane_xy, torch.randn(lanes, p, 2, generator=g)),
            lane_valid=cat(scene.lane_valid, torch.zeros(lanes, p, dtype=torch.bool)),
            lane_attr=cat(scene.lane_attr, torch.ones(lanes, scene.lane_attr.shape[1])),
            signal_xy=cat(scene.signal_xy, torch.randn(signals, 2, generator=g)),
            signal_state=cat(scene.signal_state, torch.ones(signals, t, dtype=torch.long)),
            signal_valid=cat(scene.signal_valid, torch.zeros(signals, dtype=torch.bool)),
        ).validate()
        if a
        else scene
    )


def _translate(scene: SceneTensors, off) -> SceneTensors:
    o = torch.tensor(off)
    state = scene.agent_state.clone()
    state[..., :2] += o
    return dataclasses.replace(
        scene, agent_state=state, lane_xy=scene.lane_xy + o, signal_xy=scene.signal_xy + o
    )


def test_generate_returns_k_samples_for_every_agent(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=5)
    scene = dataclasses.replace(scene, predicted=torch.tensor([True, False, True, True, True]))
    out = _gen(tiny_model, scene, k=3)
    t_f = tiny_model.cfg.t_future
    assert out.xy.shape == (3, 5, t_f, 2) and out.yaw.shape == out.speed.shape == out.valid.shape == (
        3,
        5,
        t_f,
    )
    assert out.valid[:, [0, 2, 3, 4]].all() and not out.valid[:, 1].any()  # non-predicted: invalid
    assert torch.isfinite(out.xy).all() and (out.speed >= 0).all()
    assert generate(tiny_model, scene, 3, torch.Generator().manual_seed(7)).xy.equal(out.xy)


def test_padded_agent_changes_nothing_for_others(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=5)
    ref = _gen(tiny_model, scene, k=1)
    padded = _gen(tiny_model, _pad(scene), k=1)
    torch.testing.assert_close(padded.xy[:, :5], ref.xy, atol=1e-5, rtol=0)
    torch.testing.assert_close(padded.yaw[:, :5], ref.yaw, atol=1e-5, rtol=0)
    assert not padded.valid[:, 5:].any()


def test_agent_permutation_permutes_the_output(tiny_model, tiny_cfg, make_scene, jitter):
    scene, _ = make_scene(num_agents=6)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    fields = ["agent_state", "agent_valid", "agent_size", "agent_type", "predicted"]
    permuted = dataclasses.replace(scene, **{f: getattr(scene, f)[perm] for f in fields})
    # with the latent fixed (no diffusion) generate() itself is equivariant
    torch.manual_seed(0)
    plain = jitter(TSDiT(tiny_cfg.replace(use_diffusion=False))).eval()
    torch.testing.assert_close(_gen(plain, permuted).xy, _gen(plain, scene).xy[:, perm], atol=1e-5, rtol=0)
    # with diffusion: the same noise per agent, permuted with the agents, through the same pipeline
    m = tiny_model
    with torch.inference_mode():
        noise = torch.randn(1, 6, m.cfg.latent_dim, generator=torch.Generator().manual_seed(3))
        outs = []
        for sc, nz in ((scene, noise), (permuted, noise[:, perm])):
            enc = m.encode(collate([sc]))
            z = m.sample_latent(nz, enc.h, enc.nb) * enc.nb.predicted[..., None]
            outs.append(m._integrate(m.decoder(enc.h, z, enc.nb), enc, sc.dt)[0])
    torch.testing.assert_close(outs[1], outs[0][:, perm], atol=1e-5, rtol=0)


def test_lane_and_signal_permutation_changes_nothing(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=5, extra_lanes=4, num_signals=4)
    lp = torch.randperm(scene.num_lanes, generator=torch.Generator().manual_seed(1))
    sp = torch.randperm(scene.num_signals, generator=torch.Generator().manual_seed(2))
    permuted = dataclasses.replace(
        scene, lane_xy=scene.lane_xy[lp], lane_valid=scene.lane_valid[lp], lane_attr=scene.lane_attr[lp],
        signal_xy=scene.signal_xy[sp], signal_state=scene.signal_state[sp], signal_valid=scene.signal_valid[sp],
    )  # fmt: skip
    torch.testing.assert_close(_gen(tiny_model, permuted).xy, _gen(tiny_model, scene).xy, atol=1e-5, rtol=0)


def test_translating_the_scene_translates_the_trajectories(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=6)
    ref = _gen(tiny_model, scene)
    moved = _gen(tiny_model, _translate(scene, OFFSET))
    torch.testing.assert_close(moved.xy - torch.tensor(OFFSET), ref.xy, atol=1e-3, rtol=0)
    torch.testing.assert_close(moved.yaw, ref.yaw, atol=1e-3, rtol=0)


def test_same_seed_gives_same_samples_and_different_seeds_differ(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=4)
    a, b, c = _gen(tiny_model, scene, 1), _gen(tiny_model, scene, 1), _gen(tiny_model, scene, 2)
    assert torch.equal(a.xy, b.xy)
    assert (a.xy - c.xy).abs().max() > 1e-3
    assert (a.xy[0] - a.xy[1]).abs().max() > 1e-3  # the K samples of one call differ too


@pytest.mark.parametrize(
    "flag",
    [
        "use_embedding_block",
        "use_other_agent_former",
        "use_map_former",
        "use_decoder_attention",
        "use_diffusion",
        "all",
    ],
)
def test_each_ablation_builds_trains_and_generates(tiny_cfg, make_scene, flag):
    flags = [
        "use_embedding_block",
        "use_other_agent_former",
        "use_map_former",
        "use_decoder_attention",
        "use_diffusion",
    ]
    cfg = (
        tiny_cfg.replace(**{f: False for f in flags}) if flag == "all" else tiny_cfg.replace(**{flag: False})
    )
    torch.manual_seed(0)
    model = TSDiT(cfg)
    scene, future = make_scene(num_agents=4)
    out = model.loss(collate([scene]), collate_future([future], 4))
    assert set(out) >= {"total", "diffusion", "ade", "fde", "virtual"}
    out["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    if not cfg.use_diffusion:
        assert float(out["diffusion"]) == 0.0
    assert torch.isfinite(_gen(model.eval(), scene).xy).all()


def test_non_predicted_agents_and_missing_steps_never_enter_the_loss(tiny_model, make_scene):
    scene, future = make_scene(num_agents=5)
    scene = dataclasses.replace(scene, predicted=torch.tensor([True, True, False, True, True]))
    valid = future.valid.clone()
    valid[0, 12:] = False

    def loss(state):
        torch.manual_seed(0)
        out = tiny_model.loss(collate([scene]), collate_future([FutureTensors(state, valid)], 5))
        return {k: float(v.detach()) for k, v in out.items()}

    ref = loss(future.state)
    changed = future.state.clone()
    changed[2] += 100.0  # the non-predicted agent
    changed[0, 12:] -= 50.0  # missing steps
    assert loss(changed) == ref


def test_batched_loss_matches_single_scene_loss_with_padding(tiny_cfg, make_scene):
    torch.manual_seed(0)
    model = TSDiT(tiny_cfg.replace(use_diffusion=False))
    s1, f1 = make_scene(num_agents=4, seed=1)
    s2, f2 = make_scene(num_agents=7, seed=2, extra_lanes=5)
    batch = collate([s1, s2])
    both = model.loss(batch, collate_future([f1, f2], 7))
    one = model.loss(collate([s1]), collate_future([f1], 4))
    two = model.loss(collate([s2]), collate_future([f2], 7))
    # the batch is the step-weighted mean of the two scenes
    w1, w2 = 4 * f1.valid.shape[1], 7 * f2.valid.shape[1]
    torch.testing.assert_close(
        both["ade_m"], (one["ade_m"] * w1 + two["ade_m"] * w2) / (w1 + w2), atol=1e-5, rtol=0
    )


def test_non_finite_outputs_are_marked_invalid(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=3)

    def poison(_module, _inputs, out):
        out = out.clone()
        out[:, 1, 4] = float("nan")
        return out

    handle = tiny_model.decoder.register_forward_hook(poison)
    try:
        out = _gen(tiny_model, scene)
    finally:
        handle.remove()
    assert out.valid[:, [0, 2]].all()
    assert not out.valid[:, 1, 4:].any() and out.valid[:, 1, :4].all()


def test_model_overfits_a_handful_of_synthetic_windows(tiny_cfg, make_scene):
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # faster for a model this small
    try:
        model = TSDiT(
            tiny_cfg.replace(latent_noise_std=0.02), NormStats(delta_scale_m=0.8, speed_scale_mps=8.0)
        )
        data = [make_scene(num_agents=6, seed=s) for s in range(4)]
        scene = collate([d[0] for d in data])
        future = collate_future([d[1] for d in data], scene.num_agents)
        steps = 300
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=steps, pct_start=0.2)
        best = float("inf")
        for _ in range(steps):
            out = model.loss(scene, future)
            opt.zero_grad()
            out["total"].backward()
            opt.step()
            sched.step()
            best = min(best, float(out["ade_m"]))
            if best < 0.1:
                break
    finally:
        torch.set_num_threads(threads)
    assert best < 0.1, f"training ADE {best:.3f} m"


def test_bf16_inference_stays_close_to_fp32(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=5)
    ref = _gen(tiny_model, scene)
    fast = TSDiT(tiny_model.cfg.replace(bf16_inference=True))
    fast.load_state_dict(tiny_model.state_dict())
    out = _gen(fast.eval(), scene)
    assert out.xy.dtype == torch.float32 and out.valid.all()
    assert (out.xy - ref.xy).abs().max() < 1.0  # m, over a 2 s horizon


@pytest.mark.parametrize(
    "kw", [dict(num_agents=0), dict(num_agents=1), dict(num_agents=3, extra_lanes=0, num_signals=0)]
)
def test_degenerate_scenes_generate(tiny_model, make_scene, kw):
    scene, _ = make_scene(**kw)
    if kw.get("extra_lanes") == 0:  # no lanes at all
        scene = dataclasses.replace(scene, lane_xy=scene.lane_xy[:0], lane_valid=scene.lane_valid[:0],
                                    lane_attr=scene.lane_attr[:0])  # fmt: skip
    out = _gen(tiny_model, scene)
    assert out.xy.shape == (2, scene.num_agents, tiny_model.cfg.t_future, 2)
    assert out.valid.all()


def test_a_keyed_map_is_encoded_once_and_gives_the_same_trajectories(tiny_model, make_scene):
    """With a map_key, generate() keeps the map's lane encoding and the stop lines' k-d tree and
    reuses them; the output is that of the uncached path (float rounding aside), for the first call
    and the ones after, and for stop lines that moved or were hidden under the same key."""
    scene, _ = make_scene(num_agents=8, extra_lanes=20, num_signals=6)
    keyed = dataclasses.replace(scene, map_key="net-a")
    plain = _gen(tiny_model, scene)
    first = _gen(tiny_model, keyed)
    assert len(tiny_model._map_cache) == 1
    again = _gen(tiny_model, keyed)
    assert torch.equal(first.xy, again.xy)
    # the same stop lines, none of them valid (the tree kept for them must not be reused)
    hidden = dataclasses.replace(keyed, signal_valid=torch.zeros_like(keyed.signal_valid))
    torch.testing.assert_close(_gen(tiny_model, hidden).xy, _gen(tiny_model, dataclasses.replace(hidden, map_key="")).xy,
                               atol=1e-3, rtol=0)  # fmt: skip
    assert not torch.allclose(_gen(tiny_model, hidden).xy, first.xy, atol=1e-3)  # the signals did count
    torch.testing.assert_close(first.xy, plain.xy, atol=1e-3, rtol=0)
    # other agents on the same map reuse the encoding too
    moved = dataclasses.replace(keyed, agent_state=keyed.agent_state + torch.tensor([3.0, -2.0, 0.0, 0.0]))
    torch.testing.assert_close(_gen(tiny_model, moved).xy, _gen(tiny_model, dataclasses.replace(moved, map_key="")).xy,
                               atol=1e-3, rtol=0)  # fmt: skip
    assert len(tiny_model._map_cache) == 1 and len(tiny_model._signal_cache) == 1
    shifted = dataclasses.replace(keyed, signal_xy=keyed.signal_xy.flip(0))  # same key, other stop lines
    torch.testing.assert_close(_gen(tiny_model, shifted).xy, _gen(tiny_model, dataclasses.replace(shifted, map_key="")).xy,
                               atol=1e-3, rtol=0)  # fmt: skip


def test_the_map_cache_is_dropped_when_the_weights_or_the_mode_change(tiny_model, make_scene):
    scene, _ = make_scene(num_agents=4)
    keyed = dataclasses.replace(scene, map_key="net-b")
    _gen(tiny_model, keyed)
    assert tiny_model._map_cache and tiny_model._signal_cache
    tiny_model.load_state_dict(tiny_model.state_dict())
    assert not tiny_model._map_cache and not tiny_model._signal_cache
    _gen(tiny_model, keyed)
    tiny_model.train()
    assert not tiny_model._map_cache
    tiny_model.eval()
    with torch.no_grad():
        tiny_model.encode(collate([keyed]))  # training-style calls (no inference mode) never fill it
    assert not tiny_model._map_cache
