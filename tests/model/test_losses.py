import torch

from model import losses


def _cubic(b: int = 2, a: int = 3, t: int = 20) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    tau = torch.linspace(0, 1, t)
    c = torch.randn(b, a, 4, 2, generator=g) * 10
    return sum(c[:, :, p, None, :] * tau[None, None, :, None] ** p for p in range(4))  # [B, A, T, 2]


def test_losses_are_zero_for_a_perfect_prediction_and_positive_otherwise():
    gt = _cubic()
    valid = torch.ones(gt.shape[:3], dtype=torch.bool)
    for fn in (losses.weighted_ade, losses.fde):
        assert float(fn(gt, gt, valid)) < 1e-5
        assert float(fn(gt + 0.5, gt, valid)) > 0.5
    assert float(losses.virtual_huber(gt, gt, valid, 1.0)) < 1e-4
    assert float(losses.virtual_huber(gt + 0.5, gt, valid, 1.0)) > 0.1
    noise = torch.randn(2, 3, 4)
    assert float(losses.diffusion_mse(noise, noise, valid[..., 0])) == 0.0
    assert float(losses.diffusion_mse(noise + 1, noise, valid[..., 0])) > 0.9


def test_virtual_trajectory_is_the_cubic_fit_of_the_valid_steps():
    gt = _cubic()
    valid = torch.ones(gt.shape[:3], dtype=torch.bool)
    valid[0, 0, 5:9] = False
    corrupt = gt.clone()
    corrupt[0, 0, 5:9] += 100.0  # invalid steps must not move the fit
    torch.testing.assert_close(losses.virtual_trajectory(corrupt, valid), gt, atol=2e-3, rtol=0)


def test_masked_steps_and_agents_never_enter_a_loss():
    gt = _cubic()
    valid = torch.ones(gt.shape[:3], dtype=torch.bool)
    valid[:, 1] = False  # a whole agent out
    valid[0, 0, 10:] = False  # missing future steps
    pred = gt + 0.3
    ref = [float(f(pred, gt, valid)) for f in (losses.weighted_ade, losses.fde)]
    pred2 = pred.clone()
    pred2[:, 1] += 50.0
    pred2[0, 0, 10:] += 50.0
    assert [float(f(pred2, gt, valid)) for f in (losses.weighted_ade, losses.fde)] == ref
    assert float(losses.weighted_ade(pred, gt, torch.zeros_like(valid))) == 0.0


def test_fde_uses_each_agents_last_valid_step():
    gt = torch.zeros(1, 1, 10, 2)
    pred = torch.zeros(1, 1, 10, 2)
    pred[0, 0, 6] = torch.tensor([3.0, 4.0])
    valid = torch.zeros(1, 1, 10, dtype=torch.bool)
    valid[0, 0, :7] = True
    torch.testing.assert_close(losses.fde(pred, gt, valid), torch.tensor(5.0))


def test_start_weights_count_standing_agents_that_move_off_more_and_keep_the_loss_in_metres():
    gt = torch.zeros(1, 3, 10, 2)
    gt[0, 0, :, 0] = torch.linspace(0.5, 5.0, 10)  # standing now, moves off 5 m
    gt[0, 1] = 0.0  # standing, stays
    gt[0, 2, :, 0] = torch.linspace(1.0, 10.0, 10)  # moving
    speed = torch.tensor([[0.0, 0.0, 10.0]])
    valid = torch.ones(1, 3, 10, dtype=torch.bool)
    cur = torch.zeros(1, 3, 2)
    assert losses.start_weights(speed, cur, gt, valid, 1.0, 1.0, 0.5, 2.0) is None  # the plain losses
    w = losses.start_weights(speed, cur, gt, valid, 2.0, 3.0, 0.5, 2.0)
    assert w.tolist() == [[6.0, 2.0, 1.0]]
    valid[0, 0] = False  # an agent without a valid future is no starter
    assert losses.start_weights(speed, cur, gt, valid, 2.0, 3.0, 0.5, 2.0).tolist() == [[2.0, 2.0, 1.0]]
    valid[0, 0] = True
    pred = gt + 1.0  # every agent 1.41 m off at every step: the weighted mean is the same
    for fn in (losses.weighted_ade, losses.fde):
        torch.testing.assert_close(fn(pred, gt, valid, w), fn(pred, gt, valid))
    pred[0, 0] += 10.0  # the starter's error counts 6 times that of the moving agent
    err = torch.tensor([torch.hypot(torch.tensor(11.0), torch.tensor(11.0)), 2**0.5, 2**0.5])
    torch.testing.assert_close(losses.fde(pred, gt, valid, w), (err * w[0]).sum() / w.sum())
