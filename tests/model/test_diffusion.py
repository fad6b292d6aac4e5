import torch

from model.config import PRESETS
from model.diffusion import Denoiser, NoiseSchedule

GOLDEN = [[2.45295, -0.663132, -1.234542, 1.217677], [-1.000299, 0.031618, 0.260358, 0.998662]]


def _toy_loop(sched: NoiseSchedule, steps: int = 4) -> torch.Tensor:
    w = torch.randn(4, 4, generator=torch.Generator().manual_seed(1))
    x = torch.randn(2, 4, generator=torch.Generator().manual_seed(0))
    ts = sched.timesteps(steps)
    for i, t in enumerate(ts):
        t_prev = ts[i + 1] if i + 1 < len(ts) else -1
        eps = float(1 - sched.alpha_bar(t)) ** 0.5 * x + 0.05 * (x @ w.T)  # fixed tiny "denoiser"
        x = sched.step(eps, t, t_prev, x).prev_sample
    return x


def test_ddim_sampling_loop_matches_golden_values():
    x = _toy_loop(NoiseSchedule(100, 1e-4, 0.02))
    torch.testing.assert_close(x, torch.tensor(GOLDEN), atol=1e-5, rtol=0)


def test_schedule_has_no_hidden_state_and_loop_is_deterministic():
    sched = NoiseSchedule(100, 1e-4, 0.02)
    a = _toy_loop(sched)
    sched.timesteps(10)  # asking for another sampler changes nothing
    assert torch.equal(a, _toy_loop(sched))


def test_timesteps_descend_from_the_last_training_step():
    sched = NoiseSchedule(100)
    assert sched.timesteps(4) == [99, 74, 49, 24]
    assert sched.timesteps(100) == list(range(99, -1, -1))


def test_add_noise_follows_the_closed_form_per_batch_entry():
    sched = NoiseSchedule(100)
    x0, noise = torch.randn(3, 5, 2), torch.randn(3, 5, 2)
    t = torch.tensor([0, 50, 99])
    xt = sched.add_noise(x0, noise, t)
    for b in range(3):
        ab = float(sched.alpha_bar(int(t[b])))
        torch.testing.assert_close(xt[b], ab**0.5 * x0[b] + (1 - ab) ** 0.5 * noise[b])


def test_ddim_step_with_true_noise_recovers_x0():
    sched = NoiseSchedule(100)
    x0, noise = torch.randn(4, 3), torch.randn(4, 3)
    xt = sched.add_noise(x0, noise, torch.full((4,), 60))
    out = sched.step(noise, 60, -1, xt)
    torch.testing.assert_close(out.prev_sample, x0, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.pred_original_sample, x0, atol=1e-4, rtol=0)


def test_fresh_denoiser_starts_with_zeroed_adaln_and_output():
    cfg = PRESETS["tsdit-tiny"]
    den = Denoiser(cfg)
    assert all(float(p.detach().abs().sum()) == 0 for p in den.final.linear.parameters())
    for block in den.blocks:
        assert float(block.adaLN_modulation[-1].weight.detach().abs().sum()) == 0
