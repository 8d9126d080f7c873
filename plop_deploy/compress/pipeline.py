"""Compress a trained checkpoint: structured channel pruning, then bounded fine-tuning (with distillation
from the unpruned model by default), written as an ordinary checkpoint that ``plop-export`` takes.

The new checkpoint's config is the narrower :class:`PLOPConfig` (plop_deploy.compress.channels), and
its ``meta["metrics"]["compress"]`` records the source checkpoint, the pruning report (parameters and
multiply-adds before and after, the criterion), the fine-tuning run and the validation accuracy of
the teacher, of the pruned model before fine-tuning and of the result. ``plop-export`` copies that
record into the bundle manifest (``source_checkpoint.compress``).

After fine-tuning, the mixture weights are refitted on the val split as ``plop-train`` does
(plop_deploy.calibrate): measured on the edge model, 60 fine-tuning steps without it left the
means close to the teacher's but the weights uncalibrated (ego confADE 0.40 -> 2.1 m on val).
"""

from __future__ import annotations

import hashlib
import logging
import time
from pathlib import Path
from typing import Any

from plop_runtime.errors import CheckpointError, CheckpointFileError, DataError
from plop_runtime.files import read_regular

from ..checkpoint import load_checkpoint, save_checkpoint
from ..model import PLOP
from .channels import prune_channels
from .distill import FineTuneConfig, fine_tune, pruned_modules

log = logging.getLogger("plop_deploy.compress")


def _accuracy(model: PLOP, dataset, batch_size: int, progress: bool) -> dict[str, float]:
    """Ego and neighbour minADE_K and confADE on ``dataset`` beside the constant-velocity ADE."""
    from ..evaluate import score_dataset

    evaluator, _ = score_dataset(model, dataset, model.config, batch_size=batch_size, progress=progress, desc="val")
    s = evaluator.summary()
    k = model.config.num_modes
    values = {"ego_minADE_K": s["ego"]["model"][f"minADE_{k}"], "ego_confADE": s["ego"]["model"]["confADE"],
              "nbr_minADE_K": s["nbr"]["model"][f"minADE_{k}"], "nbr_confADE": s["nbr"]["model"]["confADE"],
              "ego_cv_ADE": s["ego"]["cv"]["minADE_1"], "nbr_cv_ADE": s["nbr"]["cv"]["minADE_1"]}
    return {"samples": len(dataset), **{name: float(v) for name, v in values.items()}}


def compress(checkpoint: str | Path, out: str | Path, *, data: str | Path, ratio: float, multiple: int = 8,
             fine_tune_config: FineTuneConfig | None = None, distill: bool = True, eval_samples: int | None = None,
             refit_weights: bool = True, progress: bool = True) -> dict[str, Any]:
    """Prune ``checkpoint`` by ``ratio`` of its image-encoder / image-code / decoder channels, fine-tune on
    ``data``'s train split (distilled from the unpruned model unless ``distill`` is False), write ``out``.

    refit_weights: refit the mixture weights on the whole val split after fine-tuning (plop_deploy.calibrate).
    Accuracy is measured on the val split (its first ``eval_samples`` samples when given). Returns the
    record stored in the new checkpoint's ``meta["metrics"]["compress"]`` plus ``out``.
    """
    from torch.utils.data import Subset

    from ..evaluate import open_split

    path = Path(checkpoint)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass the .pt file plop-train wrote")
    ft = fine_tune_config or FineTuneConfig()
    if not distill:
        ft = FineTuneConfig(**{**ft.to_dict(), "distill_weight": 0.0})
    started = time.perf_counter()
    teacher, meta = load_checkpoint(path)
    train_set = open_split(data, "train", teacher.config)
    val_set = open_split(data, "val", teacher.config)
    refit_set = val_set
    if len(train_set) == 0:
        raise DataError(f"{data}: the train split is empty; build samples with plop-data build --config "
                        f"{teacher.config.name}")
    if eval_samples is not None and len(val_set) > eval_samples:
        val_set = Subset(val_set, range(eval_samples))
    batch = ft.batch_size
    student, report = prune_channels(teacher, ratio, multiple)
    log.info("pruned %s -> %s: %s -> %s parameters, %.3f -> %.3f G multiply-adds", report.config_before,
             report.config_after, f"{report.params_before:,}", f"{report.params_after:,}",
             report.macs_before / 1e9, report.macs_after / 1e9)
    accuracy: dict[str, Any] = {"split": "val"}
    if len(val_set):
        accuracy["teacher"] = _accuracy(teacher, val_set, batch, progress)
        accuracy["pruned"] = _accuracy(student, val_set, batch, progress)
    trainable = pruned_modules(teacher, student) if ft.freeze_unpruned else None
    run = fine_tune(student, train_set, ft, teacher=teacher if distill else None, progress=progress,
                    trainable=trainable)
    if refit_weights and run["steps"] and len(refit_set):
        from ..calibrate import refit_mode_weights
        from ..loss import LossConfig

        refit_mode_weights(student, refit_set, student.config, temperature=LossConfig().mode_temperature,
                           progress=progress, frozen=[getattr(student, name) for name in run["frozen"]])
        run["refit_weights"] = "val"
    if len(val_set):
        accuracy["fine_tuned"] = _accuracy(student, val_set, batch, progress)
    record = {"source": {"name": path.name, "sha256": hashlib.sha256(read_regular(path, "checkpoint", CheckpointFileError,
                                                                             CheckpointError)).hexdigest(),
                         "config": teacher.config.name, "step": meta.get("step")},
              "prune": report.to_dict(), "fine_tune": {**ft.to_dict(), **run, "distill": distill},
              "accuracy": accuracy, "seconds": round(time.perf_counter() - started, 1)}
    out = Path(out)
    save_checkpoint(out, student, step=run["steps"], epoch=0, metrics={"compress": record},
                    train_meta={"compressed_from": path.name})
    log.info("wrote %s (%.1f MB) in %.0f s", out, out.stat().st_size / 1e6, record["seconds"])
    return {**record, "out": str(out)}
