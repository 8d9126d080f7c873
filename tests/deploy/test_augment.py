"""Mirror augmentation: an involution that equals rasterising and encoding the mirrored world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy.data.augment import Mirrored, command_mirror, mirror_sample
from plop_runtime.bev import frame_cells, render_stack
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError
from plop_runtime.frames import Detections

CFG = PLOPConfig.preset("tiny")


def _sample(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, w = CFG.image_size
    n = CFG.max_neighbours
    return {
        "image": torch.randn(3, h, w, generator=g),
        "seg": torch.randint(0, len(CFG.seg_classes), (h, w), generator=g),
        "bev": torch.randn(*CFG.bev_shape, generator=g),
        "ego_past": torch.randn(CFG.ego_past, 2, generator=g),
        "nbr_past": torch.randn(n, CFG.nbr_past, 2, generator=g),
        "ego_future": torch.randn(CFG.horizon, 2, generator=g),
        "nbr_future": torch.randn(n, CFG.horizon, 2, generator=g),
        "nbr_mask": (torch.rand(n, generator=g) > 0.5).float(),
        "command": torch.tensor(1),
        "scene": torch.tensor(3),
    }


def test_commands_swap_left_and_right_only():
    m = command_mirror(CFG)
    names = list(CFG.commands)
    assert [names[i] for i in m.tolist()] == [{"left": "right", "right": "left"}.get(c, c) for c in names]


def test_config_without_left_right_is_refused():
    with pytest.raises(ConfigError, match="--augment none"):
        command_mirror(CFG.replace(commands=("follow", "straight")))


def test_mirror_is_an_involution_and_changes_what_it_should():
    s = _sample()
    m = command_mirror(CFG)
    once = mirror_sample(s, m)
    twice = mirror_sample(once, m)
    for k in s:
        assert torch.equal(s[k], twice[k]), k
    assert torch.equal(once["image"], s["image"].flip(-1))
    assert torch.equal(once["seg"], s["seg"].flip(-1))
    assert torch.equal(once["ego_future"][:, 0], s["ego_future"][:, 0])
    assert torch.equal(once["ego_future"][:, 1], -s["ego_future"][:, 1])
    assert torch.equal(once["nbr_past"][..., 1], -s["nbr_past"][..., 1])
    assert CFG.commands[int(once["command"])] == "right" and CFG.commands[int(s["command"])] == "left"
    assert torch.equal(once["nbr_mask"], s["nbr_mask"]) and torch.equal(once["scene"], s["scene"])
    assert torch.equal(s["image"], _sample()["image"])  # the input sample is not modified


def test_mirrored_bev_is_the_bev_of_the_mirrored_sweep():
    rng = np.random.default_rng(0)
    # Points away from cell borders (a point exactly on a border would bin to one side either way).
    cx = rng.integers(-50, 50, 300) + rng.uniform(-0.45, 0.45, 300)
    cy = rng.integers(-10, 11, 300) + rng.uniform(-0.45, 0.45, 300)
    lidar = np.stack([cx, cy, rng.uniform(0.5, 2.0, 300)], axis=1)
    mirrored = lidar * np.array([1.0, -1.0, 1.0])

    def bev(points: np.ndarray) -> torch.Tensor:
        cells, _ = frame_cells(points, Detections.empty(), CFG)
        pose = np.zeros(3)
        history = [None] * (CFG.bev_frames - 1) + [(cells, pose)]
        return torch.from_numpy(np.array(render_stack(history, pose, CFG)))  # (5, F, X, Y)

    got = mirror_sample({"bev": bev(lidar)}, command_mirror(CFG))["bev"]
    torch.testing.assert_close(got, bev(mirrored), atol=1e-5, rtol=0)


def test_mirrored_dataset_mirrors_about_half_and_is_reproducible():
    base = [_sample(i) for i in range(200)]
    ds = Mirrored(base, CFG, p=0.5)
    torch.manual_seed(1)
    first = [ds[i]["ego_future"] for i in range(200)]
    torch.manual_seed(1)
    again = [ds[i]["ego_future"] for i in range(200)]
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    flipped = sum(not torch.equal(f, b["ego_future"]) for f, b in zip(first, base))
    assert 70 < flipped < 130
    assert all(torch.equal(Mirrored(base, CFG, p=0.0)[i]["bev"], base[i]["bev"]) for i in range(5))
    with pytest.raises(ConfigError, match="probability"):
        Mirrored(base, CFG, p=1.5)
