"""Torch view of sample shards: one sample -> a dict of tensors, batched by the default collate.

    ds = PLOPDataset("work/data", "train")
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=2)
    batch = next(iter(loader))  # batch["image"]: (16, 3, H, W) float32, normalised
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from plop_runtime.image import normalise_image
from plop_runtime.samples import SampleReader, check_names
from plop_runtime.spec import INPUT_NAMES

# Stored dtype -> tensor dtype for training: images are normalised, labels become class indices.
_LONG = ("command", "seg", "scene", "frame", "nbr_track_id", "situation", "light_state")


class PLOPDataset(Dataset):
    """Samples of one split as tensors.

    Per sample: image float32 (3, H, W) normalised as the runtime does; bev float32 (5, F, X, Y);
    ego_past (P, 2), nbr_past (N, Pn, 2), nbr_mask (N,), ego_future (T, 2), ego_future_mask (T,),
    nbr_future (N, T, 2), nbr_future_mask (N, T), has_seg () float32; command (), seg (H, W),
    nbr_track_id (N,) (-1 for empty rows), situation () (the strata bits), light_state (), scene (), frame ()
    int64; light_gap (), lead (3,) float32 (NaN where the source has no ground truth).
    ``fields`` restricts what is loaded (default all).
    """

    def __init__(self, dataset: str | Path | SampleReader, split: str = "train",
                 image_size: tuple[int, int] | str | None = None, fields: tuple[str, ...] | None = None) -> None:
        self.reader = dataset if isinstance(dataset, SampleReader) else SampleReader(dataset, split, image_size)
        self.config = self.reader.config
        self.fields = tuple(self.reader.fields) if fields is None else tuple(fields)
        check_names(self.fields, self.reader.fields, "field")

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = self.reader[i]
        out = {}
        for name in self.fields:
            value = sample[name]
            if name == "image":
                out[name] = torch.from_numpy(normalise_image(value, self.config))  # (3, H, W)
            elif name in _LONG:
                out[name] = torch.from_numpy(np.array(value, np.int64))
            else:
                out[name] = torch.from_numpy(np.array(value, np.float32))
        return out


def model_inputs(batch: dict[str, torch.Tensor], device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """The six graph inputs of a batch dict (moved to ``device`` if given)."""
    return {name: batch[name] if device is None else batch[name].to(device) for name in INPUT_NAMES}


def collate(samples: list[dict]) -> dict[str, torch.Tensor]:
    """Stack sample dicts (tensors or numpy arrays) into a batch dict of tensors."""
    return torch.utils.data.default_collate(samples)
