"""Is every sensor read: branch spreads, encoder gradients, and the initialisation that keeps them alive."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from plop_deploy.activity import branch_codes, code_spreads, encoder_grad_norms, spread
from plop_deploy.data.dataset import collate
from plop_deploy.model import PLOP, init_convolutions
from plop_deploy.train import train_on_datasets
from plop_runtime.config import PLOPConfig

TINY = PLOPConfig.preset("tiny")


def test_spread_is_zero_for_a_constant_code_and_order_one_for_noise():
    assert spread(torch.ones(8, 5) * 3.0) == 0.0
    assert 0.5 < spread(torch.randn(256, 32, generator=torch.Generator().manual_seed(0))) < 2.0
    code = torch.randn(4, 3)
    assert math.isnan(spread(code, torch.tensor([1.0, 0, 0, 0])))  # one row: no spread to measure
    rows = torch.tensor([1.0, 1.0, 0.0, 0.0])
    assert spread(code, rows) == pytest.approx(spread(code[:2]))


def _codes(model: PLOP, seed: int = 1) -> dict[str, float]:
    model.eval()
    ex = model.example_inputs(batch=16, neighbours=3, seed=seed)
    with torch.no_grad(), branch_codes(model) as codes:
        out = model(**ex)
    assert set(out) == set(model.output_names)  # the hooks do not change the outputs
    return code_spreads(codes, ex["nbr_mask"])


def test_convolutions_start_alive_and_pytorch_defaults_would_collapse_them():
    """The measured cause of the dead camera path (issue 24): under PyTorch's default convolution init
    the BN-free encoders shrink the signal layer by layer and the image code is constant across inputs."""
    torch.manual_seed(0)
    model = PLOP(TINY)
    alive = _codes(model)
    assert alive["image"] > 0.05 and alive["bev"] > 0.1, alive
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            m.reset_parameters()  # what the model had before init_convolutions
    dead = _codes(model)
    assert dead["image"] < 1e-3 and dead["image"] < alive["image"] / 100, dead
    init_convolutions(model)
    assert _codes(model)["image"] > 0.05


class _ImageMatters(Dataset):
    """The future speed is written in the image (its brightness), nowhere else: a model that learns the
    futures must read its camera."""

    def __init__(self, size: int, seed: int = 0) -> None:
        self.size, self.seed = size, seed

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        cfg = TINY
        g = torch.Generator().manual_seed(self.seed * 1000 + i)
        fast = float(i % 2)
        fut_t = cfg.dt * torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
        v = 2.0 + 8.0 * fast
        image = torch.randn(3, cfg.image_height, cfg.image_width, generator=g) * 0.3 + (1.5 * fast - 0.75)
        n = 1
        return {"image": image, "bev": torch.zeros(cfg.bev_shape), "ego_past": torch.zeros(cfg.ego_past, 2),
                "command": torch.tensor(0), "nbr_past": torch.zeros(n, cfg.nbr_past, 2), "nbr_mask": torch.zeros(n),
                "ego_future": torch.stack([v * fut_t, torch.zeros_like(fut_t)], -1),
                "ego_future_mask": torch.ones(cfg.horizon), "nbr_future": torch.zeros(n, cfg.horizon, 2),
                "nbr_future_mask": torch.zeros(n, cfg.horizon),
                "seg": torch.zeros(cfg.image_height, cfg.image_width, dtype=torch.int64),
                "has_seg": torch.tensor(False), "scene": torch.tensor(0)}


def test_a_briefly_trained_model_reads_its_camera(tmp_path):
    result = train_on_datasets(_ImageMatters(32), _ImageMatters(8, seed=5), TINY, epochs=3, batch_size=8, lr=3e-3,
                               out=tmp_path / "m.pt", seed=0, progress=False, refit_weights=False)
    record = result["history"][-1]
    act = record["activity"]
    # No neighbour is present in these samples: their code has no spread to measure and is left out.
    assert set(act) == {f"{k}_{b}" for k in ("spread", "grad") for b in ("image", "bev", "ego", "nbr")} - {"spread_nbr"}
    assert act["grad_image"] > 0 and act["spread_image"] > 0.05, act
    from plop_deploy.checkpoint import load_checkpoint

    model, meta = load_checkpoint(result["last"])
    assert meta["train"]["history"][-1]["activity"] == act  # recorded in the checkpoint meta
    # Held-out inputs: the image code still varies with the image after training ...
    batch = collate([_ImageMatters(16, seed=9)[i] for i in range(16)])
    model.eval()
    with torch.no_grad(), branch_codes(model) as codes:
        model(**{k: batch[k] for k in ("image", "bev", "ego_past", "command", "nbr_past", "nbr_mask")})
    assert spread(codes["image"]) > 0.05


def test_encoder_gradients_are_measured_per_encoder():
    torch.manual_seed(0)
    model = PLOP(TINY)
    assert encoder_grad_norms(model) == {"image": 0.0, "bev": 0.0, "ego": 0.0, "nbr": 0.0}
    ex = model.example_inputs(batch=2, neighbours=2)
    out = model(**ex)
    out["ego_coef"].sum().backward()  # reaches the image, BEV and ego encoders, not the neighbours'
    grads = encoder_grad_norms(model)
    assert grads["image"] > 0 and grads["bev"] > 0 and grads["ego"] > 0 and grads["nbr"] == 0.0
