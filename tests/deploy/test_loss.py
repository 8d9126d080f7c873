"""plop_loss against hand-computed values: both objectives, one mode, two modes, masks, alpha, the best-mode term,
segmentation."""

from __future__ import annotations

import math

import pytest
import torch

from plop_deploy.loss import (LossConfig, best_mode, mixture_nll, paper_nll, plop_loss, segmentation_ce,
                              trajectory_nll)
from plop_runtime.errors import ConfigError
from plop_deploy.model import PLOP
from plop_runtime.config import PLOPConfig

C = 0.5 * math.log(2 * math.pi)  # -log N(mu | mu, 1)
# One step per second, mean(t) = a t: every number below is checkable on paper.
CFG = PLOPConfig.preset("tiny").replace(num_modes=2, horizon=2, degree=1, dt=1.0, alpha_y=3.0, seg_weight=0.5,
                                           accel_prior_steps=0)
TRAJ = LossConfig(objective="trajectory", mode_weight=0.0, pi_from="mixture")
PAPER = LossConfig(objective="paper", mode_weight=0.0, pi_from="mixture")


def _outputs(ego_coef, ego_pi, nbr_coef=None, nbr_pi=None, sigma=1.0, seg_logits=None):
    ego_coef = torch.tensor(ego_coef, dtype=torch.float32)  # (B, K, 2, 1)
    b, k = ego_coef.shape[:2]
    nbr_coef = torch.zeros(b, 0, k, 2, 1) if nbr_coef is None else torch.tensor(nbr_coef, dtype=torch.float32)
    n = nbr_coef.shape[1]
    return {"ego_coef": ego_coef, "ego_sigma": torch.full((b, k, 2, 2), sigma), "ego_pi": torch.tensor(ego_pi),
            "nbr_coef": nbr_coef, "nbr_sigma": torch.full((b, n, k, 2, 2), sigma),
            "nbr_pi": torch.full((b, n, k), 1.0 / k) if nbr_pi is None else torch.tensor(nbr_pi),
            "seg_logits": torch.zeros(b, 3, 2, 2) if seg_logits is None else seg_logits}


def _batch(ego_future, ego_mask=None, nbr_future=None, nbr_future_mask=None, nbr_mask=None, seg=None, has_seg=None):
    ego_future = torch.tensor(ego_future, dtype=torch.float32)  # (B, T, 2)
    b = len(ego_future)
    nbr_future = torch.zeros(b, 0, 2, 2) if nbr_future is None else torch.tensor(nbr_future, dtype=torch.float32)
    n = nbr_future.shape[1]
    return {"ego_future": ego_future,
            "ego_future_mask": torch.ones(b, 2) if ego_mask is None else torch.tensor(ego_mask, dtype=torch.float32),
            "nbr_future": nbr_future,
            "nbr_future_mask": torch.ones(b, n, 2) if nbr_future_mask is None else torch.tensor(nbr_future_mask),
            "nbr_mask": torch.ones(b, n) if nbr_mask is None else torch.tensor(nbr_mask),
            "seg": torch.zeros(b, 2, 2, dtype=torch.int64) if seg is None else seg,
            "has_seg": torch.zeros(b, dtype=torch.bool) if has_seg is None else has_seg}


def test_one_mode_hand_computed() -> None:
    cfg = CFG.replace(num_modes=1)
    # mean x = t, y = 0; truth x = (1, 3), y = (0, 1): unit errors at t = 2 on both axes.
    out = _outputs([[[[1.0], [0.0]]]], [[1.0]])
    loss = plop_loss(out, _batch([[[1.0, 0.0], [3.0, 1.0]]]), cfg)
    # x: 2 steps of -C, one with -0.5 more; y: the same, times alpha = 3.
    expected = (2 * C + 0.5) + 3.0 * (2 * C + 0.5)
    assert loss["ego_nll"].item() == pytest.approx(expected, rel=1e-6)
    assert loss["nbr_nll"].item() == 0.0 and loss["seg_ce"].item() == 0.0
    assert loss["total"].item() == pytest.approx(expected, rel=1e-6)


def test_sigma_enters_the_density() -> None:
    cfg = CFG.replace(num_modes=1, alpha_y=1.0)
    out = _outputs([[[[1.0], [0.0]]]], [[1.0]], sigma=2.0)
    loss = plop_loss(out, _batch([[[1.0, 0.0], [4.0, 0.0]]]), cfg)
    # 4 terms of C + log 2; the x error of 2 m at t = 2 adds 0.5 (2 / 2)^2.
    assert loss["ego_nll"].item() == pytest.approx(4 * (C + math.log(2.0)) + 0.5, rel=1e-6)


def test_two_modes_trajectory_objective() -> None:
    # Mode 0 is exact; mode 1 is off by 1 m in x at both steps (mean x = 2t vs truth t).
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    loss = plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), CFG, TRAJ)
    log_l0 = -(2 * C) - 3.0 * (2 * C)
    log_l1 = log_l0 - 0.5 * (1 + 4)  # errors 1 m at t = 1 and 2 m at t = 2, x only
    expected = -math.log(0.25 * math.exp(log_l0) + 0.75 * math.exp(log_l1))
    assert loss["ego_nll"].item() == pytest.approx(expected, rel=1e-6)


def test_two_modes_paper_objective_mixes_per_step_and_axis() -> None:
    # Same modes and truth: a mixture per step and axis, weights shared by all steps.
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    loss = plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), CFG, PAPER)
    x1 = -C + math.log(0.25 + 0.75 * math.exp(-0.5))  # mode 1 off 1 m at t = 1
    x2 = -C + math.log(0.25 + 0.75 * math.exp(-2.0))  # off 2 m at t = 2
    y = -C  # both modes exact in y: log(0.25 + 0.75) = 0
    expected = -(x1 + x2 + 3.0 * 2 * y)
    assert loss["ego_nll"].item() == pytest.approx(expected, rel=1e-6)
    # The two objectives are different functions when K > 1.
    assert expected != pytest.approx(plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), CFG, TRAJ)["ego_nll"].item())


def test_paper_objective_masked_step() -> None:
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    loss = plop_loss(out, _batch([[[1.0, 0.0], [math.nan, math.nan]]], ego_mask=[[1.0, 0.0]]), CFG, PAPER)
    expected = -((-C + math.log(0.25 + 0.75 * math.exp(-0.5))) + 3.0 * -C)
    assert loss["ego_nll"].item() == pytest.approx(expected, rel=1e-6)


def test_objectives_agree_with_one_mode() -> None:
    g = torch.Generator().manual_seed(3)
    coef, sigma = torch.randn(5, 1, 2, 4, generator=g), 0.5 + torch.rand(5, 1, 2, 40, generator=g)
    future, mask = torch.randn(5, 40, 2, generator=g), (torch.rand(5, 40, generator=g) > 0.2).float()
    log_pi = torch.zeros(5, 1)
    a = paper_nll(coef, sigma, log_pi, future, mask, dt=0.1, alpha_y=3.0)
    b = trajectory_nll(coef, sigma, log_pi, future, mask, dt=0.1, alpha_y=3.0)
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-5)


def test_best_mode_term_is_cross_entropy_on_the_closest_mode() -> None:
    # Mode 0 is exact, so it is the best mode: the term is -log pi_0.
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]]])
    loss = plop_loss(out, batch, CFG, LossConfig(objective="paper", mode_weight=2.0))
    assert loss["ego_mode"].item() == pytest.approx(-math.log(0.25), rel=1e-6)
    expected = loss["ego_nll"].item() + 2.0 * (loss["ego_mode"].item() + loss["nbr_mode"].item()) + 0.5 * loss["seg_ce"].item()
    assert loss["total"].item() == pytest.approx(expected, rel=1e-6)
    # Masked steps do not vote: with only step 1 valid and mode 1 exact there, mode 1 wins.
    coef = torch.tensor([[[[3.0], [0.0]], [[1.0], [0.0]]]])
    assert best_mode(coef, torch.tensor([[[1.0, 0.0], [9.0, 0.0]]]), torch.tensor([[1.0, 0.0]]), dt=1.0).item() == 1
    assert best_mode(coef, torch.tensor([[[1.0, 0.0], [9.0, 0.0]]]), torch.tensor([[1.0, 1.0]]), dt=1.0).item() == 0


def test_loss_config_validates_and_round_trips() -> None:
    lc = LossConfig(objective="trajectory", mode_weight=0.5)
    assert LossConfig.from_dict(lc.to_dict()) == lc
    with pytest.raises(ConfigError, match="unknown loss objective 'nope'"):
        LossConfig(objective="nope")
    with pytest.raises(ConfigError, match="mode_weight must be a finite number >= 0"):
        LossConfig(mode_weight=-1.0)
    with pytest.raises(ConfigError, match="unknown fields"):
        LossConfig.from_dict({"objective": "paper", "alpha": 3})


def test_alpha_weights_the_y_log_density() -> None:
    # With a pure lateral error the NLL is the x part plus alpha times the y part.
    out = _outputs([[[[1.0], [0.0]]]], [[1.0]])
    batch = _batch([[[1.0, 0.5], [2.0, 1.0]]])
    y_part = 2 * C + 0.5 * (0.25 + 1.0)
    for alpha in (1.0, 3.0, 0.0):
        loss = plop_loss(out, batch, CFG.replace(num_modes=1, alpha_y=alpha))
        assert loss["ego_nll"].item() == pytest.approx(2 * C + alpha * y_part, rel=1e-6), alpha


def test_step_mask_and_garbage_in_masked_steps() -> None:
    cfg = CFG.replace(num_modes=1)
    out = _outputs([[[[1.0], [0.0]]]], [[1.0]])
    out["ego_coef"].requires_grad_(True)
    # Step 2 is missing and holds NaN: only step 1 (exact) counts, and the gradient stays finite.
    loss = plop_loss(out, _batch([[[1.0, 0.0], [math.nan, math.nan]]], ego_mask=[[1.0, 0.0]]), cfg)
    assert loss["ego_nll"].item() == pytest.approx(C + 3 * C, rel=1e-6)
    loss["total"].backward()
    assert torch.isfinite(out["ego_coef"].grad).all()


def test_neighbours_masked_and_normalised_by_valid_agents() -> None:
    cfg = CFG.replace(num_modes=1, alpha_y=1.0)
    ego = [[[[1.0], [0.0]]]]
    # Three neighbour rows: 0 exact, 1 off 1 m in y at both steps, 2 absent with NaN futures.
    nbr = [[[[[1.0], [0.0]]], [[[1.0], [1.0]]], [[[5.0], [5.0]]]]]
    out = _outputs(ego, [[1.0]], nbr_coef=nbr, nbr_pi=[[[1.0], [1.0], [1.0]]])
    future = [[[[1.0, 0.0], [2.0, 0.0]], [[1.0, 0.0], [2.0, 1.0]], [[math.nan] * 2] * 2]]
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]]], nbr_future=future, nbr_mask=[[1.0, 1.0, 0.0]])
    loss = plop_loss(out, batch, cfg)
    exact = 4 * C
    off = 4 * C + 0.5 * 2  # y errors: 1 m at t = 1 (mean 1 vs 0), 1 m at t = 2 (2 vs 1)
    assert loss["nbr_nll"].item() == pytest.approx((exact + off) / 2, rel=1e-6)
    # A present neighbour whose future is entirely missing counts as no agent at all.
    batch["nbr_future_mask"][0, 1] = 0.0
    assert plop_loss(out, batch, cfg)["nbr_nll"].item() == pytest.approx(exact, rel=1e-6)


def test_ego_normalised_over_samples_with_a_future() -> None:
    cfg = CFG.replace(num_modes=1, alpha_y=1.0)
    out = _outputs([[[[1.0], [0.0]]], [[[1.0], [0.0]]]], [[1.0], [1.0]])
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]], ego_mask=[[1.0, 1.0], [0.0, 0.0]])
    assert plop_loss(out, batch, cfg)["ego_nll"].item() == pytest.approx(4 * C, rel=1e-6)


def test_zero_weight_mode_is_finite_for_both_objectives() -> None:
    coef = torch.zeros(1, 2, 2, 1)
    for objective in ("paper", "trajectory"):
        nll = mixture_nll(coef, torch.ones(1, 2, 2, 2), torch.tensor([[1.0, 0.0]]), torch.zeros(1, 2, 2),
                          torch.ones(1, 2), dt=1.0, alpha_y=1.0, objective=objective)
        assert torch.isfinite(nll).all() and nll.item() == pytest.approx(4 * C, rel=1e-6), objective


def test_log_softmax_weights_keep_the_gradient_of_a_vanishing_mode() -> None:
    # A mode whose weight underflows float32 (logit 200 below the other) must still be pushed up
    # when it is the one that explains the future: log(clamp(softmax)) would give it no gradient.
    cfg = CFG
    model_logits = torch.tensor([[200.0, 0.0]], requires_grad=True)
    out = _outputs([[[[5.0], [0.0]], [[1.0], [0.0]]]], [[1.0, 0.0]])
    out["ego_pi"] = torch.softmax(model_logits, -1)
    out["ego_log_pi"] = torch.log_softmax(model_logits, -1)
    assert out["ego_pi"][0, 1].item() == 0.0  # underflowed
    loss = plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), cfg, LossConfig(objective="paper", mode_weight=1.0))
    loss["total"].backward()
    assert model_logits.grad[0, 1].item() < -0.5  # descent raises the exact mode's logit


def test_segmentation_only_on_labelled_samples() -> None:
    logits = torch.zeros(2, 3, 2, 2)
    logits[1, 0] = 10.0  # confidently class 0 on sample 1
    seg = torch.tensor([[[1, 1], [1, 1]], [[2, 2], [2, 2]]])
    assert segmentation_ce(logits, seg, torch.tensor([False, False])).item() == 0.0
    # Uniform logits over 3 classes: CE = log 3 wherever the label is.
    assert segmentation_ce(logits, seg, torch.tensor([True, False])).item() == pytest.approx(math.log(3), rel=1e-6)
    both = segmentation_ce(logits, seg, torch.tensor([True, True])).item()
    wrong = -torch.log_softmax(torch.tensor([10.0, 0.0, 0.0]), 0)[2].item()
    assert both == pytest.approx((math.log(3) + wrong) / 2, rel=1e-6)
    # Labels of unlabelled samples may be out of range: ignored, not an index error.
    seg[1] = -1
    assert segmentation_ce(logits, seg, torch.tensor([True, False])).item() == pytest.approx(math.log(3), rel=1e-6)


def test_total_weights_segmentation() -> None:
    out = _outputs([[[[1.0], [0.0]]]], [[1.0]])
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]]], has_seg=torch.tensor([True]))
    loss = plop_loss(out, batch, CFG.replace(num_modes=1))
    assert loss["seg_ce"].item() == pytest.approx(math.log(3), rel=1e-6)
    expected = loss["ego_nll"].item() + loss["nbr_nll"].item() + 0.5 * math.log(3)
    assert loss["total"].item() == pytest.approx(expected, rel=1e-6)


def test_every_parameter_gets_a_gradient_without_neighbours_or_labels() -> None:
    # DistributedDataParallel needs every parameter in the graph of every step.
    cfg = PLOPConfig.preset("tiny")
    model = PLOP(cfg)
    inputs = model.example_inputs(batch=2, neighbours=2)
    b, t, n = 2, cfg.horizon, 2
    batch = {**inputs, "ego_future": torch.randn(b, t, 2), "ego_future_mask": torch.ones(b, t),
             "nbr_future": torch.randn(b, n, t, 2), "nbr_future_mask": torch.zeros(b, n, t),
             "seg": torch.zeros(b, cfg.image_height, cfg.image_width, dtype=torch.int64),
             "has_seg": torch.zeros(b, dtype=torch.bool)}
    model.emit_log_pi = True
    loss = plop_loss(model(**inputs), batch, cfg)
    assert loss["nbr_nll"].item() == 0.0 and loss["seg_ce"].item() == 0.0
    loss["total"].backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert not missing


def test_weights_from_the_best_mode_term_only() -> None:
    # pi_from="best_mode": the mixture NLL sees log pi detached, so the logits' gradient is the
    # best-mode cross-entropy's alone: softmax(logits) - onehot(best) times mode_weight.
    logits = torch.tensor([[0.3, -0.2]], requires_grad=True)
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.5, 0.5]])
    out["ego_pi"], out["ego_log_pi"] = torch.softmax(logits, -1), torch.log_softmax(logits, -1)
    lc = LossConfig(objective="paper", mode_weight=2.0, pi_from="best_mode")
    plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), CFG, lc)["total"].backward()
    expected = 2.0 * (torch.softmax(logits.detach(), -1) - torch.tensor([[1.0, 0.0]]))  # mode 0 is exact
    torch.testing.assert_close(logits.grad, expected)
    with pytest.raises(ConfigError, match="needs mode_weight > 0"):
        LossConfig(pi_from="best_mode", mode_weight=0.0)
    with pytest.raises(ConfigError, match="pi_from must be one of"):
        LossConfig(pi_from="nll")


def test_top_mode_term_is_the_followed_modes_own_nll() -> None:
    # pi favours mode 1 (off 1 m in x at t = 1 and 2 m at t = 2): the term is -log L_1, not the mixture.
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    loss = plop_loss(out, _batch([[[1.0, 0.0], [2.0, 0.0]]]), CFG, LossConfig(mode_weight=0.0, pi_from="mixture", top_weight=0.5))
    log_l1 = -(2 * C) - 3.0 * (2 * C) - 0.5 * (1 + 4)
    assert loss["ego_top"].item() == pytest.approx(-log_l1, rel=1e-6)
    expected = loss["ego_nll"].item() + 0.5 * (loss["ego_top"].item() + loss["nbr_top"].item()) + 0.5 * loss["seg_ce"].item()
    assert loss["total"].item() == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ConfigError, match="top_weight must be a finite number >= 0"):
        LossConfig(top_weight=float("nan"))


def test_soft_best_mode_target() -> None:
    # Mode 0 exact (ADE 0), mode 1 off 1 m then 2 m (ADE 1.5): target softmax(-ADE / tau).
    out = _outputs([[[[1.0], [0.0]], [[2.0], [0.0]]]], [[0.25, 0.75]])
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]]])
    loss = plop_loss(out, batch, CFG, LossConfig(mode_weight=1.0, mode_temperature=1.0))
    q1 = math.exp(-1.5) / (1.0 + math.exp(-1.5))
    expected = -((1 - q1) * math.log(0.25) + q1 * math.log(0.75))
    assert loss["ego_mode"].item() == pytest.approx(expected, rel=1e-6)
    # A tiny temperature is the hard target.
    hard = plop_loss(out, batch, CFG, LossConfig(mode_weight=1.0, mode_temperature=1e-4))["ego_mode"].item()
    assert hard == pytest.approx(-math.log(0.25), rel=1e-6)


def test_winner_takes_all_regresses_the_closest_mean_and_the_nll_trains_the_sigmas() -> None:
    # Mode 0 off 0.5 m in x at every step (its squared error 0.25), mode 1 off 1 and 2 m: mode 0 is the
    # closest, so only its mean moves; the mixture NLL sees the means detached (issue 24).
    coef = torch.tensor([[[[1.5], [0.0]], [[2.0], [0.0]]]], requires_grad=True)  # (B, K, 2, D=1): x(t) = a t
    out = _outputs([[[[0.0], [0.0]], [[0.0], [0.0]]]], [[0.5, 0.5]])
    out["ego_coef"] = coef
    sigma = torch.ones(1, 2, 2, 2, requires_grad=True)
    out["ego_sigma"] = sigma
    batch = _batch([[[1.0, 0.0], [2.0, 0.0]]])
    lc = LossConfig(mode_weight=0.0, pi_from="mixture", means="wta")
    loss = plop_loss(out, batch, CFG, lc)
    assert loss["ego_wta"].item() == pytest.approx((0.5 ** 2 + 1.0 ** 2) / 2)  # x(1) = 1.5 vs 1, x(2) = 3 vs 2
    loss["ego_nll"].backward(retain_graph=True)
    assert coef.grad is None or float(coef.grad.abs().sum()) == 0.0  # the NLL moves no mean ...
    assert float(sigma.grad.abs().sum()) > 0  # ... only the sigmas
    loss["ego_wta"].backward()
    assert float(coef.grad[0, 1].abs().sum()) == 0.0 and float(coef.grad[0, 0, 0].abs().sum()) > 0
    from plop_deploy.loss import mode_sq_error

    err = mode_sq_error(coef.detach(), batch["ego_future"], batch["ego_future_mask"], dt=1.0, alpha_y=3.0)
    torch.testing.assert_close(err, torch.tensor([[0.625, (1.0 + 4.0) / 2]]))
    # The anchor under wta is mode 0's squared error on every agent, whatever mode is closest.
    anchored = plop_loss(out, batch, CFG, LossConfig(mode_weight=0.0, pi_from="mixture", means="wta", anchor_weight=1.0))
    assert anchored["ego_anchor"].item() == pytest.approx(0.625)
    # With config.prior_mode mode 0 is the prior (it cannot learn): the anchor is mode 1.
    pm = plop_loss(out, batch, CFG.replace(prior_mode=True),
                   LossConfig(mode_weight=0.0, pi_from="mixture", means="wta", anchor_weight=1.0))
    assert pm["ego_anchor"].item() == pytest.approx((1.0 + 4.0) / 2)
    with pytest.raises(ConfigError, match="means must be one of"):
        LossConfig(means="median")


def test_situation_heads_are_supervised_where_the_truth_is_known() -> None:
    from plop_deploy.loss import situation_loss

    light = torch.zeros(3, 5, requires_grad=True)  # uniform logits over none / green / yellow / red, distance 0
    lead = torch.zeros(3, 4, requires_grad=True)
    batch = {"light_state": torch.tensor([3, 0, -1]), "light_gap": torch.tensor([40.0, float("inf"), float("nan")]),
             "lead": torch.tensor([[20.0, 10.0, -2.0], [float("inf"), 0.0, 0.0], [float("nan")] * 3])}
    parts = situation_loss({"aux_light": light, "aux_lead": lead}, batch)
    # Light: CE of uniform logits (log 4) over the two known samples, distance (40 / 20 - 0)^2 on the one light.
    assert parts["aux_light"].item() == pytest.approx(math.log(4) + 4.0, rel=1e-6)
    # Lead: BCE at logit 0 (log 2) over the two known, (1^2 + 1^2 + 1^2) on the one leader.
    assert parts["aux_lead"].item() == pytest.approx(math.log(2) + 3.0, rel=1e-6)
    (parts["aux_light"] + parts["aux_lead"]).backward()
    assert float(light.grad[2].abs().sum()) == 0.0 and float(lead.grad[2].abs().sum()) == 0.0  # no truth: no pull
    unknown = {"light_state": torch.tensor([-1]), "light_gap": torch.tensor([float("nan")]),
               "lead": torch.full((1, 3), float("nan"))}
    none = situation_loss({"aux_light": torch.zeros(1, 5), "aux_lead": torch.zeros(1, 4)}, unknown)
    assert none["aux_light"].item() == 0.0 and none["aux_lead"].item() == 0.0


def test_the_situation_heads_are_training_only() -> None:
    cfg = PLOPConfig.preset("tiny").replace(aux_heads=True)
    model = PLOP(cfg)
    x = model.example_inputs(2, 3)
    assert set(model(**x)) == set(model.output_names)  # the exported contract: no aux output
    model.emit_aux = True
    out = model(**x)
    assert out["aux_light"].shape == (2, 5) and out["aux_lead"].shape == (2, 4)
    assert PLOP(PLOPConfig.preset("tiny")).situation is None  # configs without the field: no heads
