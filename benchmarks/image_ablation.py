"""How much a checkpoint's trajectories use the camera: its test-split metrics with the images as
stored, and with every image replaced by zeros (the normalised mean image), same samples, same model.

    python -m benchmarks.image_ablation CKPT --data work/paper/data --json work/edge/no_image.json

A model whose trajectory metrics do not move when the camera goes dark reads its futures off the BEV,
the tracks and the command alone: pruning its image encoder then cannot cost trajectory accuracy, and
a table of pruning ratios says nothing about what the image encoder is worth (issue-11 note).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.utils.data import Dataset

from plop_deploy.checkpoint import load_checkpoint
from plop_deploy.evaluate import open_split, score_dataset

METRICS = ("minADE_12", "confADE", "MR_1")


class ZeroImage(Dataset):
    """The samples of ``base`` with the image tensor zeroed."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict:
        sample = dict(self.base[i])
        sample["image"] = torch.zeros_like(sample["image"])
        return sample


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--json", required=True)
    args = p.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    split = open_split(args.data, args.split, model.config)
    out: dict = {"checkpoint": args.checkpoint, "split": args.split, "samples": len(split)}
    for name, data in (("image", split), ("zero_image", ZeroImage(split))):
        evaluator, _ = score_dataset(model, data, model.config, batch_size=16, num_workers=0, progress=False,
                                     desc=name)
        summary = evaluator.summary()
        out[name] = {who: {k: summary[who]["model"][k] for k in METRICS} for who in ("ego", "nbr")}
        print(name, json.dumps(out[name]))
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
