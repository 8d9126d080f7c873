"""Structured channel pruning: a valid narrower PLOP for every backbone, an equal copy at ratio 0, the same
function when the removed channels were zero, the strongest channels kept, and the distillation loss."""

from __future__ import annotations

import math

import pytest
import torch

from plop_deploy.compress.channels import (PruneChannelsError, _tensors, channel_groups, importance,
                                           narrower_config, prune_channels)
from plop_deploy.compress.distill import distill_loss
from plop_deploy.model import BACKBONES, PLOP
from plop_runtime.config import PLOPConfig

TINY = PLOPConfig.preset("tiny").replace(image_widths=(8, 8, 16, 16, 16), seg_widths=(16, 16, 8, 8, 8))


def model_for(backbone: str, seed: int = 0) -> PLOP:
    torch.manual_seed(seed)
    model = PLOP(TINY.replace(image_backbone=backbone, image_depths=(2, 2, 2, 1, 2))).eval()
    with torch.no_grad():  # batch norms with non-trivial statistics, as a trained model has
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return model


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
@pytest.mark.parametrize("ratio", [0.25, 0.5, 0.75])
def test_pruned_graph_is_a_valid_narrower_plop(backbone, ratio):
    model = model_for(backbone)
    student, report = prune_channels(model, ratio, multiple=4)
    cfg = student.config
    assert cfg == narrower_config(model.config, ratio, multiple=4)
    assert all(a <= b for a, b in zip(cfg.image_widths + cfg.seg_widths, model.config.image_widths + model.config.seg_widths))
    assert cfg.image_widths != model.config.image_widths
    assert report.params_after < report.params_before and report.macs_after < report.macs_before
    assert report.params_after == student.num_parameters()
    out = student(**student.example_inputs(batch=2, neighbours=3))
    assert all(torch.isfinite(v).all() for v in out.values())
    # An ordinary model of its config: the state dict loads strictly into a fresh PLOP(cfg).
    PLOP(cfg).load_state_dict(student.state_dict(), strict=True)


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_ratio_zero_is_an_equal_copy(backbone):
    model = model_for(backbone)
    student, _ = prune_channels(model, 0.0)
    assert student.config.image_widths == model.config.image_widths
    for key, value in model.state_dict().items():
        assert torch.equal(student.state_dict()[key], value), key
    feeds = model.example_inputs(batch=2, neighbours=3)
    a, b = model(**feeds), student(**feeds)
    assert all(torch.equal(a[k], b[k]) for k in a)


def zero_weakest(model: PLOP, ratio: float, multiple: int) -> None:
    """Zero the output of the channels each group loses at ``ratio``: producers' weights and biases (batch
    norm scale and shift), so each removed channel carries exactly 0 into every reader."""
    small = PLOP(narrower_config(model.config, ratio, multiple))
    sizes = {g.name: g.size for g in channel_groups(small)}
    generator = torch.Generator().manual_seed(1)
    state = model.state_dict()
    with torch.no_grad():
        for g in channel_groups(model):
            drop = torch.randperm(g.size, generator=generator)[: g.size - sizes[g.name]]
            for member in g.members:
                if member.side == "out":
                    for key, dim in _tensors(model, member):
                        if not key.endswith(("running_mean", "running_var")):
                            state[key].index_fill_(dim, drop, 0.0)


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_removing_zero_channels_keeps_the_function(backbone):
    model = model_for(backbone, seed=3)
    zero_weakest(model, 0.5, multiple=4)
    student, _ = prune_channels(model, 0.5, multiple=4)  # the zeroed channels score 0: they go
    feeds = model.example_inputs(batch=2, neighbours=3)
    with torch.no_grad():
        a, b = model(**feeds), student(**feeds)
    for name in a:
        # Equal up to float summation order: the sums lose only terms that are exactly 0.
        torch.testing.assert_close(b[name], a[name], rtol=1e-5, atol=1e-5, msg=name)


def test_importance_keeps_the_strongest_filters():
    model = model_for("vgg16")
    group = next(g for g in channel_groups(model) if g.name == "image.0.0")
    conv = model.image_encoder.stages[0][0]
    with torch.no_grad():
        conv.weight.mul_(0.01)
        conv.weight[[1, 5]] *= 1000.0
    l1 = conv.weight.detach().abs().flatten(1).sum(1).double()
    torch.testing.assert_close(importance(model, group), l1 / l1.mean())
    student, _ = prune_channels(model, 0.75, multiple=1)  # 8 -> 2 channels: the two strong ones
    torch.testing.assert_close(student.image_encoder.stages[0][0].weight, conv.weight[[1, 5]])


def test_bad_ratio_says_what_to_do():
    with pytest.raises(PruneChannelsError, match=r"in \[0, 1\), got 1.0; 0.5 removes half"):
        prune_channels(model_for("vgg16"), 1.0)


def test_distillation_loss_by_hand():
    cfg = PLOPConfig.preset("tiny").replace(num_modes=2, horizon=2, degree=1, dt=0.5, accel_prior_steps=0)
    # One sample, one neighbour present and one absent; degree 1: mean(t) = a * t, t = 0.5, 1.0.
    ego_coef_t = torch.tensor([[[[1.0], [0.0]], [[0.0], [2.0]]]])  # (1, K=2, 2, D=1)
    ego_coef_s = ego_coef_t + torch.tensor([[[[1.0], [0.0]], [[0.0], [0.0]]]])  # mode 0 x: +1 m/s
    sigma_t = torch.ones(1, 2, 2, 2)
    sigma_s = sigma_t * math.e  # log ratio = 1 everywhere
    pi_t, pi_s = torch.tensor([[0.5, 0.5]]), torch.tensor([[0.25, 0.75]])
    teacher = {"ego_coef": ego_coef_t, "ego_sigma": sigma_t, "ego_pi": pi_t,
               "nbr_coef": torch.zeros(1, 2, 2, 2, 1), "nbr_sigma": torch.ones(1, 2, 2, 2, 2),
               "nbr_pi": torch.full((1, 2, 2), 0.5)}
    student = {"ego_coef": ego_coef_s, "ego_sigma": sigma_s, "ego_pi": pi_s,
               "nbr_coef": torch.zeros(1, 2, 2, 2, 1), "nbr_sigma": torch.ones(1, 2, 2, 2, 2),
               "nbr_pi": torch.full((1, 2, 2), 0.5)}
    student["nbr_coef"][0, 1] = 100.0  # the absent neighbour: ignored
    parts = distill_loss(student, teacher, torch.tensor([[1.0, 0.0]]), cfg)
    # Gaussian KL per (mode, axis, step): log(e / 1) + (1 + d^2) / (2 e^2) - 1/2, d the mean error;
    # the ego's d is 0.5 and 1.0 m for mode 0 x, 0 for the 6 other values. Summed over (axis, step),
    # averaged over the 2 modes. Ego and neighbours are averaged apart and added; neighbour 0 is exact.
    per = lambda d: 1.0 + (1.0 + d * d) / (2 * math.e ** 2) - 0.5  # noqa: E731
    ego_gauss = (per(0.5) + per(1.0) + 6 * per(0.0)) / 2
    torch.testing.assert_close(parts["distill_gauss"], torch.tensor(ego_gauss))
    kl = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    torch.testing.assert_close(parts["distill_pi"], torch.tensor(kl), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts["distill"], parts["distill_gauss"] + parts["distill_pi"])
    # Reported, not optimised: mean |mu_s - mu_t| (1.5 m over 8 values) and |log ratio| (1).
    torch.testing.assert_close(parts["distill_mean"], torch.tensor(1.5 / 8))
    torch.testing.assert_close(parts["distill_sigma"], torch.tensor(1.0))
    assert not parts["distill_mean"].requires_grad
    # A student equal to its teacher has nothing to learn: every term is zero.
    same = distill_loss(teacher, teacher, torch.tensor([[1.0, 0.0]]), cfg)
    for value in same.values():
        torch.testing.assert_close(value, torch.tensor(0.0), atol=1e-6, rtol=0)


# Fine-tuning is the training step with one more term (plop_deploy.train.train_step's extra_loss). ---

def _samples(cfg: PLOPConfig, count: int) -> list[dict[str, torch.Tensor]]:
    from plop_deploy.model import example_inputs

    g = torch.Generator().manual_seed(1)
    n, t = cfg.max_neighbours, cfg.horizon
    return [{**{k: v[0] for k, v in example_inputs(cfg, seed=i).items()},
             "ego_future": torch.cumsum(torch.rand(t, 2, generator=g), 0), "ego_future_mask": torch.ones(t),
             "nbr_future": torch.cumsum(torch.rand(n, t, 2, generator=g), 1), "nbr_future_mask": torch.ones(n, t),
             "seg": torch.zeros(cfg.image_size, dtype=torch.int64), "has_seg": torch.tensor(False)}
            for i in range(count)]


def test_train_step_minimises_and_reports_the_extra_term():
    from plop_deploy.data.dataset import collate
    from plop_deploy.train import train_step

    cfg = PLOPConfig.preset("tiny")
    torch.manual_seed(0)
    model = PLOP(cfg)
    model.emit_log_pi = True
    batch = collate(_samples(cfg, 2))
    seen = {}

    def extra(outputs, inputs):
        seen["inputs"] = sorted(inputs)
        term = outputs["ego_sigma"].mean()
        return 2.0 * term, {"sigma_mean": term}

    losses = train_step(model, torch.optim.SGD(model.parameters(), lr=0.0), batch, cfg, extra_loss=extra)
    assert seen["inputs"] == sorted(["image", "bev", "ego_past", "command", "nbr_past", "nbr_mask"])
    assert losses["objective"] == pytest.approx(losses["total"] + 2.0 * losses["sigma_mean"], rel=1e-6)
    assert "objective" not in train_step(model, torch.optim.SGD(model.parameters(), lr=0.0), batch, cfg)


@pytest.mark.parametrize("distill", [True, False])
def test_fine_tuning_runs_the_training_step(distill, monkeypatch):
    from plop_deploy import train
    from plop_deploy.compress.distill import FineTuneConfig, fine_tune

    calls = []
    real_step = train.train_step

    def step(*args, **kwargs):
        calls.append(kwargs.get("extra_loss") is not None)
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train, "train_step", step)
    cfg = PLOPConfig.preset("tiny")
    torch.manual_seed(0)
    teacher = PLOP(cfg).eval()
    student, _ = prune_channels(teacher, 0.5)
    run = fine_tune(student, _samples(cfg, 4), FineTuneConfig(steps=2, batch_size=2, distill_weight=float(distill)),
                    teacher=teacher, progress=False)
    assert calls == [distill, distill]
    last = run["last_tenth"]
    assert ("distill" in last) is distill
    assert last["objective"] == pytest.approx(last["total"] + (last["distill"] if distill else 0.0), rel=1e-6)
