"""Training-time augmentation: the mirrored world.

A sample mirrored about the ego vehicle's x axis (y -> -y) is another valid driving situation:
the camera is a centred pinhole (principal point at W / 2, so flipping the pixel columns is exactly
the mirrored view), the BEV grid is symmetric in y (``bev_y_range`` centred on the ego vehicle), and
a left turn becomes a right turn. The world it shows drives on the other side of the road; the
point is that every scene is seen from two sides, which halves how much a small model can memorise
per scene (issue 10: the small preset over-fits the main job's 128 training scenes after one epoch).

    ds = Mirrored(PLOPDataset("work/data", "train"), p=0.5)
    sample = ds[i]  # mirrored with probability p, drawn from torch's generator (seeded by training)

What a mirror changes, per field of :class:`plop_deploy.data.dataset.PLOPDataset`:
    image (3, H, W), seg (H, W): columns reversed
    bev (5, F, X, Y): Y reversed; channel ``mean_dy`` (an offset along y) negated
    ego_past, nbr_past, ego_future, nbr_future (..., 2): y negated
    command: left <-> right (config.commands)
Masks, ids and the other channels are unchanged.
"""

from __future__ import annotations

import torch
from torch.utils.data import Dataset

from plop_runtime.config import BEV_CHANNELS, PLOPConfig
from plop_runtime.errors import ConfigError

_Y_FIELDS = ("ego_past", "nbr_past", "ego_future", "nbr_future")
_DY = BEV_CHANNELS.index("mean_dy")

AUGMENTATIONS = ("none", "mirror")


def command_mirror(config: PLOPConfig) -> torch.Tensor:
    """(num_commands,) int64: the command index each command becomes in the mirrored world."""
    names = list(config.commands)
    if "left" not in names or "right" not in names:
        raise ConfigError(f"mirror augmentation swaps the 'left' and 'right' commands; config {config.name!r} has "
                          f"commands {names}: train with --augment none")
    swap = {"left": "right", "right": "left"}
    return torch.tensor([names.index(swap.get(n, n)) for n in names], dtype=torch.int64)


def mirror_sample(sample: dict[str, torch.Tensor], mirror_command: torch.Tensor) -> dict[str, torch.Tensor]:
    """The sample mirrored about the ego x axis (a new dict; the input is not modified)."""
    out = dict(sample)
    for name in ("image", "seg"):
        if name in out:
            out[name] = out[name].flip(-1)  # (..., H, W)
    if "bev" in out:
        bev = out["bev"].flip(-1)  # (C, F, X, Y)
        bev[_DY] = -bev[_DY]
        out["bev"] = bev
    for name in _Y_FIELDS:
        if name in out:
            track = out[name].clone()  # (..., 2)
            track[..., 1] = -track[..., 1]
            out[name] = track
    if "command" in out:
        out["command"] = mirror_command[out["command"]]
    return out


class Mirrored(Dataset):
    """``dataset`` whose samples are mirrored with probability ``p`` (torch's global generator)."""

    def __init__(self, dataset: Dataset, config: PLOPConfig, p: float = 0.5) -> None:
        if not 0.0 <= p <= 1.0:
            raise ConfigError(f"mirror probability must be in [0, 1], got {p}")
        self.dataset = dataset
        self.p = float(p)
        self.mirror_command = command_mirror(config)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = self.dataset[i]
        if self.p > 0 and float(torch.rand(())) < self.p:
            return mirror_sample(sample, self.mirror_command)
        return sample
