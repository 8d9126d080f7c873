"""``plop-compress``: channel-prune a trained checkpoint and fine-tune it, distilled from the unpruned model.

    plop-compress work/edge/edge.pt --data work/paper/data --ratio 0.5 --out work/edge/edge-p50.pt
    plop-export work/edge/edge-p50.pt --out bundle --no-seg --int8 --calib work/paper/data

Parses arguments and calls :func:`plop_deploy.compress.compress`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Sequence

from plop_runtime.errors import PlopError


def build_parser() -> argparse.ArgumentParser:
    from ..train import PRECISIONS
    from .distill import FineTuneConfig

    d = FineTuneConfig()
    p = argparse.ArgumentParser(prog="plop-compress", description="Structured channel pruning of a PLOP checkpoint "
                                                                  "plus bounded fine-tuning with distillation.")
    p.add_argument("checkpoint", help="checkpoint written by plop-train")
    p.add_argument("--data", required=True, help="dataset folder with samples for the checkpoint's config "
                                                 "(train split to fine-tune on, val split to score)")
    p.add_argument("--ratio", type=float, required=True,
                   help="share of the image-encoder, image-code and decoder channels to remove, in [0, 1)")
    p.add_argument("--out", required=True, help="the new checkpoint (plop-export takes it as usual)")
    p.add_argument("--multiple", type=int, default=8, help="round kept widths to this many channels (default 8)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"fine-tuning steps (default {d.steps}; 0: none)")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help=f"peak learning rate, cosine decay (default {d.lr})")
    p.add_argument("--distill-weight", type=float, default=d.distill_weight,
                   help=f"weight of the distillation term (default {d.distill_weight})")
    p.add_argument("--no-distill", action="store_true", help="plain fine-tuning: no teacher")
    p.add_argument("--eval-samples", type=int, default=None, help="score on the first N val samples only")
    p.add_argument("--no-refit", action="store_true", help="keep the fine-tuned mixture weights (default: refit them "
                                                           "on the val split, as plop-train does)")
    p.add_argument("--train-all", action="store_true",
                   help="fine-tune every layer (default: only the pruned layers and those reading their channels; "
                        "the rest, e.g. the BEV encoder and the neighbour path, keep the source's weights)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--precision", default=d.precision, choices=PRECISIONS,
                   help="fine-tuning steps' precision, as plop-train's --precision (default fp32)")
    p.add_argument("--json", default=None, help="also write the record here")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    from .pipeline import compress
    from .distill import FineTuneConfig

    try:
        ft = FineTuneConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                            distill_weight=args.distill_weight, seed=args.seed, precision=args.precision,
                            freeze_unpruned=not args.train_all)
        record = compress(args.checkpoint, args.out, data=args.data, ratio=args.ratio, multiple=args.multiple,
                          fine_tune_config=ft, distill=not args.no_distill, eval_samples=args.eval_samples,
                          refit_weights=not args.no_refit,
                          progress=not args.no_progress)
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(record, indent=2, default=str)
    if args.json:
        from pathlib import Path

        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
