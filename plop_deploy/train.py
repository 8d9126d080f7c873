"""Train PLOP: RAdam on the mixture NLL + segmentation loss, validation each epoch, resumable, DDP-ready.

Mini-batches mix segmentation and trajectory samples by construction: the training split is one
shuffled pool, and within each batch the segmentation cross-entropy applies to the samples that
carry labels (``has_seg``) and the NLL to every agent with a valid future step. A source without
labels (nuScenes) trains the trajectories alone; a seg-only sample (future mask all zero) trains
the decoder alone. No batch is ever split by task.

Under ``torchrun`` (WORLD_SIZE > 1) each process trains on its DistributedSampler shard inside
DistributedDataParallel (gloo on CPU, NCCL on GPUs); rank 0 alone validates, prints and writes
checkpoints. Single process otherwise.

Checkpoints: the best so far (lowest validation ego minADE over all K modes) at ``out``; the last
at ``out.with_suffix(".last.pt")`` after every epoch and when training stops. ``resume=True``
continues from the last checkpoint: weights, optimizer, step, epoch, the position inside the
epoch (the shuffle of an epoch depends only on seed and epoch, so the batches already seen are
skipped) and the torch RNG state.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError, ConfigMismatchError, DataError, PlopError
from plop_runtime.tools.sysinfo import read_cpuinfo

from .activity import ActivityMeter, branch_codes, code_spreads, encoder_grad_norms
from .checkpoint import load_checkpoint, save_checkpoint
from .data.augment import AUGMENTATIONS, Mirrored
from .data.dataset import collate, model_inputs
from .evaluate import open_split, score_dataset
from .loss import SITUATION_FIELDS, LossConfig, plop_loss
from .model import PLOP

# The paper trains the full network with lr 1e-5. The narrow presets, trained for minutes on a CPU,
# need larger steps: fitting 14 synthetic samples for 30 steps, "small" reached an ego minADE_12 of
# 2.04 / 1.18 / 0.78 m at lr 1e-3 / 3e-3 / 1e-2 (constant velocity: 1.75 m). 3e-3 is the middle
# ground until longer runs show 1e-2 stays stable. Custom configs get the conservative 1e-3.
# The rate is the peak of a cosine schedule (LR_WARMUP of the steps linear warm-up, then cosine
# decay to 0 at the last step): at a constant 3e-3 the small preset reached its best validation
# scores within two epochs and then oscillated (neighbour minADE 0.47 -> 1.06 -> 0.71 m).
DEFAULT_LR = {"paper": 1e-5, "small": 2e-3, "edge": 2e-3, "tiny": 3e-3}  # edge: as scripts/edge.sh measured
LR_WARMUP = 0.05
FALLBACK_LR = 1e-3
# The summed NLL of a far-off initial prediction has gradient norms of ~1e4, and RAdam's first
# steps (before its variance rectification starts) are plain momentum SGD: unclipped, lr 1e-3 blows
# the weights up to Inf within three steps. Later, small sigmas give rare spikes of the same kind.
GRAD_CLIP_NORM = 100.0
# A fresh model's coefficient rows (weights and biases of each head's last layer that give the
# polynomial departures from the motion prior) start at this fraction of PyTorch's default init, so
# every mode starts near the prior (within centimetres instead of metres at the horizon) while the
# modes still differ, which is what lets them specialise. 1.0 keeps the default init. Measured
# (small preset, main job's data, CA prior, 3 epochs, val split): 0.1 against 1.0 gave ego confADE
# 0.554 / 0.588 m, ego MR_1 0.287 / 0.407, neighbour confADE 0.508 / 0.550 m.
DEPARTURE_INIT_GAIN = 0.1
# Training-sample augmentation by default (plop_deploy.data.augment; --augment none turns it off).
DEFAULT_AUGMENT = "none"
# Training precision (--precision): "bf16" runs the convolutional encoders and the segmentation
# decoder under autocast (PLOP.encoder_dtype; the track encoders, heads, motion prior, loss and
# optimizer stay float32), "auto" is bf16 on a CPU with native BF16 kernels (AMX or AVX-512 BF16)
# and fp32 elsewhere. Validation always runs in float32, the precision that is exported. Measured
# (edge preset, 224 x 400, batch 16, 2 cores of an AMX Xeon): 2.6 s per step in fp32, 1.0 s in bf16.
PRECISIONS = ("fp32", "bf16", "auto")
DEFAULT_PRECISION = "fp32"
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_has_native_bf16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool:
    """Whether the CPU advertises AMX-BF16 or AVX-512 BF16 (False where /proc/cpuinfo cannot be read)."""
    return any(flag in read_cpuinfo(str(cpuinfo))[1] for flag in _BF16_FLAGS)


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a PlopError naming them."""
    if precision not in PRECISIONS:
        raise PlopError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return precision


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """"fp32" or "bf16" for ``precision`` (one of :data:`PRECISIONS`) on ``device``."""
    if check_precision(precision) == "auto":
        return "bf16" if torch.device(device).type == "cpu" and cpu_has_native_bf16() else "fp32"
    return precision


def encoder_dtype(precision: str) -> torch.dtype | None:
    """PLOP.encoder_dtype for a resolved precision ("fp32" -> None, "bf16" -> torch.bfloat16)."""
    return torch.bfloat16 if precision == "bf16" else None


def default_lr(config: PLOPConfig) -> float:
    """DEFAULT_LR by preset name, FALLBACK_LR for a custom config."""
    return DEFAULT_LR.get(config.name, FALLBACK_LR)


def scheduled_lr(peak: float, step: int, total: int) -> float:
    """Learning rate for optimizer step ``step`` (0-based) of ``total``: linear warm-up, cosine decay."""
    total = max(total, 1)
    warm = max(1, int(LR_WARMUP * total))
    if step < warm:
        return peak * (step + 1) / warm
    progress = min(1.0, (step - warm) / max(1, total - warm))
    return peak * 0.5 * (1.0 + math.cos(math.pi * progress))


def selection_score(val: dict[str, Any], num_modes: int) -> float:
    """Best-checkpoint score over the constant-velocity ADE, ego plus neighbours (lower is better).

    Per agent kind: (minADE_K + confADE) / CV ADE. Both agents count: selecting on the ego alone
    kept an epoch whose neighbours were worse than the baseline; confADE counts because the car
    follows the top mode, and selecting on minADE_K alone kept epochs whose top mode was worse
    than constant velocity. A side without scored agents (NaN) is left out.
    """
    parts = []
    for who in ("ego", "nbr"):
        cv = val[f"{who}_cv"].get("minADE_1", 0)
        terms = [val[who].get(f"minADE_{num_modes}", math.nan), val[who].get("confADE", math.nan)]
        if cv > 0 and all(math.isfinite(t) for t in terms):
            parts.append(sum(terms) / cv)
    return float(sum(parts)) if parts else math.nan


def last_path(out: str | Path) -> Path:
    """Where the last checkpoint of a run writing its best to ``out`` goes."""
    return Path(out).with_suffix(".last.pt")


class _SkipSampler(Sampler[int]):
    """The indices of ``base`` after the first ``skip`` (resuming inside an epoch)."""

    def __init__(self, base: Sampler[int], skip: int) -> None:
        self.base, self.skip = base, skip

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(iter(self.base), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)  # type: ignore[arg-type]


class _Dist:
    """Process group facts; ``enabled`` only under a multi-process launch."""

    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(self.world)))
        self.enabled = self.world > 1
        self.owns_group = False
        if self.enabled and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
            self.owns_group = True

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.owns_group:
            dist.destroy_process_group()


def _device(d: _Dist) -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", d.local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def _set_threads(d: _Dist) -> int:
    # Processes on one host share its cores; oversubscribed intra-op threads make every one slower.
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = max(1, cores // max(1, d.local_world))
    torch.set_num_threads(threads)
    return threads


def clip_gradients(model: PLOP, max_norm: float) -> tuple[float, float]:
    """Clip the mixture-logit rows of every head and all other gradients as two groups, each to ``max_norm``.

    The trajectory NLL's gradients reach norms of 1e3-1e5 (small sigmas), and one global clip
    scaled the weights' few-nats classification gradient down with them: the logits then barely
    learned (validation top mode = best mode on 3 % of neighbours). Returns the two norms before
    clipping (rest, logits).
    """
    logit_grads, rest = [], []
    logit_params = set()
    for head in model.mixture_heads():
        for param in (head.out.weight, head.out.bias):
            logit_params.add(id(param))
            if param.grad is not None:
                logit_grads.append(param.grad[head.logit_rows])
                rest.append(param.grad[: head.logit_rows.start])
    rest += [p.grad for p in model.parameters() if p.grad is not None and id(p) not in logit_params]

    def clip(grads: list[torch.Tensor]) -> float:
        if not grads:
            return 0.0
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale)  # views into .grad: scaled in place
        return float(norm)

    return clip(rest), clip(logit_grads)


@torch.no_grad()
def scale_departures(model: PLOP, gain: float) -> None:
    """Scale, in place, the rows of every head's last layer that output the polynomial coefficients."""
    for head in model.mixture_heads():
        rows = slice(0, head.k * 2 * head.d)  # the coefficients come first in the layer's output
        head.out.weight[rows] *= gain
        head.out.bias[rows] *= gain


# train_step's extra term: (model outputs, model inputs) -> (scalar added to the objective, scalars reported).
ExtraLoss = Callable[[dict[str, torch.Tensor], dict[str, torch.Tensor]], tuple[torch.Tensor, dict[str, torch.Tensor]]]


def train_step(net: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
               config: PLOPConfig, loss_config: LossConfig | None = None,
               activity: ActivityMeter | None = None, extra_loss: ExtraLoss | None = None) -> dict[str, float]:
    """One optimizer step on ``batch`` (tensors already on the model's device); returns the losses.

    ``activity``: also record each fusion input's spread across the batch and the gradient norm that
    reached each encoder before clipping (:mod:`plop_deploy.activity`).
    ``extra_loss(outputs, inputs) -> (term, parts)``: a scalar ``term`` added to the loss's ``total``
    (the sum, ``objective``, is what the step minimises) and the scalars ``parts`` reported beside the
    losses (plop_deploy.compress.distill's distillation term).
    """
    model = net.module if isinstance(net, DistributedDataParallel) else net
    inputs = model_inputs(batch)
    with branch_codes(model) as codes:
        outputs = net(**inputs)
    losses = plop_loss(outputs, batch, config, loss_config)
    objective = losses["total"]
    if extra_loss is not None:
        term, parts = extra_loss(outputs, inputs)
        objective = objective + term
        losses.update(parts, objective=objective)
    optimizer.zero_grad(set_to_none=True)
    objective.backward()
    if activity is not None:
        activity.add(code_spreads(codes, batch.get("nbr_mask")), "spread")
        activity.add(encoder_grad_norms(model), "grad")
    clip_gradients(model, GRAD_CLIP_NORM)
    optimizer.step()
    return {k: float(v.detach()) for k, v in losses.items()}


def train(data_dir: str | Path, config: PLOPConfig | str, *, epochs: int, batch_size: int, lr: float | None = None,
          out: str | Path, resume: bool = False, seed: int = 0, max_steps: int | None = None, num_workers: int = 0,
          progress: bool = True, loss_config: LossConfig | None = None, refit_weights: bool = True,
          augment: str = DEFAULT_AUGMENT, weight_decay: float = 0.0,
          departure_init: float = DEPARTURE_INIT_GAIN, precision: str = DEFAULT_PRECISION) -> dict[str, Any]:
    """Train on the "train" split of ``data_dir``, validating on its "val" split; see :func:`train_on_datasets`.

    config: a PLOPConfig or a preset name ("tiny", "small", "paper"). augment: "mirror" (each
    training sample mirrored about the ego x axis with probability 1/2, plop_deploy.data.augment)
    or "none"; validation is never augmented.
    """
    config = PLOPConfig.preset(config) if isinstance(config, str) else config
    if augment not in AUGMENTATIONS:
        raise PlopError(f"augment must be one of {list(AUGMENTATIONS)}, got {augment!r}")
    train_set = open_split(data_dir, "train", config)
    if augment == "mirror":
        train_set = Mirrored(train_set, config)
    val_set = open_split(data_dir, "val", config)  # may be empty: then the best checkpoint is by train loss
    return train_on_datasets(train_set, val_set, config, epochs=epochs, batch_size=batch_size, lr=lr, out=out,
                             resume=resume, seed=seed, max_steps=max_steps, num_workers=num_workers,
                             progress=progress, loss_config=loss_config, refit_weights=refit_weights,
                             weight_decay=weight_decay, augment=augment, departure_init=departure_init,
                             precision=precision)


def train_on_datasets(train_set: Dataset, val_set: Dataset | None, config: PLOPConfig, *, epochs: int,
                      batch_size: int, lr: float | None = None, out: str | Path, resume: bool = False, seed: int = 0,
                      max_steps: int | None = None, num_workers: int = 0, progress: bool = True,
                      loss_config: LossConfig | None = None, refit_weights: bool = True,
                      weight_decay: float = 0.0, augment: str = "none",
                      departure_init: float = DEPARTURE_INIT_GAIN,
                      precision: str = DEFAULT_PRECISION) -> dict[str, Any]:
    """Train ``PLOP(config)`` on map-style datasets of sample dicts (the batch layout of plop_deploy.loss).

    epochs: total epochs of the run (a resumed run continues up to it); max_steps: stop after this
    many optimizer steps in total (counted across resumes). lr None: :func:`default_lr`.
    loss_config None: :class:`LossConfig` defaults. refit_weights: after training, refit the best
    checkpoint's mixture weights to its final means on the validation split (plop_deploy.calibrate);
    the result's "refit" lists the per-head fits. weight_decay: RAdam's decoupled (AdamW-style)
    weight decay. augment: recorded in the checkpoint only (the caller wraps ``train_set``).
    departure_init: :data:`DEPARTURE_INIT_GAIN` (a fresh model only). precision: one of
    :data:`PRECISIONS` for the training steps (validation is float32).
    Returns {"best", "last", "step", "epoch", "best_score", "best_metric", "history", "parameters",
    "seconds", "lr", "threads", "world_size"}; history holds one entry per epoch (or partial epoch)
    with the mean train losses and the validation losses and metrics.
    """
    if epochs < 1 or batch_size < 1:
        raise PlopError(f"epochs and batch_size must be >= 1, got {epochs} and {batch_size}")
    if not (math.isfinite(weight_decay) and weight_decay >= 0):
        raise PlopError(f"weight_decay must be a finite number >= 0, got {weight_decay}")
    if not (math.isfinite(departure_init) and departure_init > 0):
        raise PlopError(f"departure_init must be a finite number > 0, got {departure_init}")
    if len(train_set) == 0:
        raise DataError("the training split is empty; build samples first (plop-data build)")
    check_precision(precision)
    out = Path(out)
    lr = default_lr(config) if lr is None else float(lr)
    loss_config = LossConfig() if loss_config is None else loss_config
    if loss_config.aux_weight > 0:  # never a silent run without the supervision asked for
        if not config.aux_heads:
            raise ConfigError(f"aux_weight {loss_config.aux_weight} needs a config with aux_heads (the "
                              f"{config.name!r} config has none); set aux_heads or pass aux_weight 0")
        missing = [f for f in SITUATION_FIELDS if f not in train_set[0]]
        if missing:
            raise DataError(f"aux_weight {loss_config.aux_weight} needs the situation ground truth in the samples, "
                            f"and these lack {', '.join(missing)} (built before it existed): rebuild them with "
                            "plop-data build, or pass aux_weight 0")
    d = _Dist()
    try:
        return _run(d, train_set, val_set, config, epochs=epochs, batch_size=batch_size, lr=lr, out=out,
                    resume=resume, seed=seed, max_steps=max_steps, num_workers=num_workers,
                    progress=progress and d.main, loss_config=loss_config, refit_weights=refit_weights,
                    weight_decay=float(weight_decay), augment=augment, departure_init=float(departure_init),
                    precision=precision)
    finally:
        d.close()


def _run(d: _Dist, train_set: Dataset, val_set: Dataset | None, config: PLOPConfig, *, epochs: int,
         batch_size: int, lr: float, out: Path, resume: bool, seed: int, max_steps: int | None, num_workers: int,
         progress: bool, loss_config: LossConfig, refit_weights: bool, weight_decay: float,
         augment: str, departure_init: float, precision: str) -> dict[str, Any]:
    from tqdm import tqdm

    started = time.perf_counter()
    threads = _set_threads(d)
    device = _device(d)
    torch.manual_seed(seed)
    model = PLOP(config).to(device)
    if not resume:
        scale_departures(model, departure_init)
    model.emit_log_pi = True  # the loss takes log-softmax weights: modes near 0 keep their gradient
    model.emit_aux = loss_config.aux_weight > 0  # the situation heads' outputs (config.aux_heads)
    precision = resolve_precision(precision, device)
    optimizer = torch.optim.RAdam(model.parameters(), lr=lr, weight_decay=weight_decay,
                                  decoupled_weight_decay=weight_decay > 0)
    step, epoch, in_epoch = 0, 0, 0
    best_score, history = math.inf, []
    metric_name = (f"val (minADE_{config.num_modes} + confADE) / CV ADE, ego + neighbours" if val_set is not None and len(val_set)
                   else "train loss")

    if resume:
        source = last_path(out)
        if not source.is_file():
            raise PlopError(f"--resume: no last checkpoint at {source}; start without --resume")
        loaded, meta = load_checkpoint(source, with_optimizer=True)
        trained_loss = meta["train"].get("loss_config")
        if trained_loss is not None and trained_loss != loss_config.to_dict():
            raise ConfigMismatchError(f"--resume: {source} was trained with loss {trained_loss}, asked for "
                                      f"{loss_config.to_dict()}; use the same --loss and --mode-weight")
        regime = {"weight_decay": weight_decay, "augment": augment}
        trained_regime = {k: meta["train"].get(k, v) for k, v in (("weight_decay", 0.0), ("augment", "none"))}
        if trained_regime != regime:
            raise ConfigMismatchError(f"--resume: {source} was trained with {trained_regime}, asked for {regime}; "
                                      "use the same --weight-decay and --augment")
        if meta["config"].to_dict() != config.to_dict():
            raise ConfigMismatchError(f"--resume: {source} was trained with config {meta['config'].name!r}, "
                                      f"asked for {config.name!r}; use the same config")
        model.load_state_dict(loaded.state_dict())
        optimizer.load_state_dict(meta["optimizer"])
        for group in optimizer.param_groups:
            group["lr"] = lr
        state = meta["train"]
        step, epoch, in_epoch = meta["step"], meta["epoch"], state["in_epoch"]
        if in_epoch and (state["batch_size"], state["world_size"]) != (batch_size, d.world):
            raise PlopError(f"--resume: {source} stopped inside an epoch with batch size {state['batch_size']} on "
                            f"{state['world_size']} process(es); resume with the same (asked: {batch_size} on "
                            f"{d.world}) so the rest of that epoch is the same samples")
        best_score, history = state["best_score"], list(state["history"])
        torch.set_rng_state(state["rng_torch"])

    model.conv_memory_format_(torch.channels_last)  # NHWC convolutions: faster steps, same values
    net = DistributedDataParallel(model) if d.enabled else model
    sampler = DistributedSampler(train_set, num_replicas=d.world, rank=d.rank, shuffle=True, seed=seed)
    steps_per_epoch = math.ceil(len(sampler) / batch_size)
    total_steps = epochs * steps_per_epoch  # the schedule's length; max_steps only interrupts it

    def checkpoint(path: Path, metrics: dict[str, Any]) -> None:
        train_meta = {"in_epoch": in_epoch, "best_score": best_score, "best_metric": metric_name,
                      "history": history, "rng_torch": torch.get_rng_state(), "lr": lr, "seed": seed,
                      "batch_size": batch_size, "world_size": d.world, "loss_config": loss_config.to_dict(),
                      "weight_decay": weight_decay, "augment": augment, "departure_init": departure_init,
                      "precision": precision}
        save_checkpoint(path, net, step=step, epoch=epoch, metrics=metrics, train_meta=train_meta,
                        optimizer=optimizer)
        if progress:
            tqdm.write(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) at step {step}")

    stopped = max_steps is not None and step >= max_steps
    while epoch < epochs and not stopped:
        sampler.set_epoch(epoch)
        loader = DataLoader(train_set, batch_size=batch_size, sampler=_SkipSampler(sampler, in_epoch * batch_size),
                            num_workers=num_workers, collate_fn=collate)
        sums: dict[str, float] = {}
        seen = 0
        activity = ActivityMeter()
        net.train()
        model.encoder_dtype = encoder_dtype(precision)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", total=steps_per_epoch, initial=in_epoch,
                   disable=not progress, dynamic_ncols=True)
        for batch in bar:
            batch = {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)}
            for group in optimizer.param_groups:
                group["lr"] = scheduled_lr(lr, step, total_steps)
            losses = train_step(net, optimizer, batch, config, loss_config, activity)
            step += 1
            in_epoch += 1
            seen += 1
            for key, value in losses.items():
                sums[key] = sums.get(key, 0.0) + value
            bar.set_postfix({k: f"{v / seen:.3f}" for k, v in sums.items()}, refresh=False)
            if max_steps is not None and step >= max_steps:
                stopped = True
                break
        bar.close()
        model.encoder_dtype = None  # validate (and save) the float32 graph that is exported
        if in_epoch >= steps_per_epoch:
            epoch, in_epoch = epoch + 1, 0
        record: dict[str, Any] = {"epoch": epoch, "step": step, "train": {k: v / max(seen, 1) for k, v in sums.items()},
                                  "activity": activity.means()}
        if d.main:
            score = record["train"].get("total", math.inf)
            if val_set is not None and len(val_set):
                evaluator, val_losses = score_dataset(model, val_set, config, batch_size=batch_size,
                                                      num_workers=num_workers, progress=progress, desc="val",
                                                      loss_config=loss_config)
                summary = evaluator.summary()
                record["val"] = {"loss": val_losses, "ego": summary["ego"]["model"], "nbr": summary["nbr"]["model"],
                                 "ego_cv": summary["ego"]["cv"], "nbr_cv": summary["nbr"]["cv"],
                                 "ego_ca": summary["ego"]["ca"], "nbr_ca": summary["nbr"]["ca"]}
                score = selection_score(record["val"], config.num_modes)
            record["score"] = score
            history.append(record)
            # The epoch line is the run's log: written with or without progress bars.
            if progress:
                tqdm.write(_epoch_line(record, config))
            else:
                print(_epoch_line(record, config), flush=True)
            improved = math.isfinite(score) and score < best_score
            if improved:
                best_score = score
            metrics = {"score": score, "metric": metric_name, **{k: v for k, v in record.items() if k != "score"}}
            if improved:
                checkpoint(out, metrics)
            checkpoint(last_path(out), metrics)
        d.barrier()

    if d.main and not out.is_file() and last_path(out).is_file():
        # A NaN score (a validation split without any scored ego) never improves: keep `out` usable.
        checkpoint(out, {"metric": metric_name})
    refit = None
    if d.main and refit_weights and val_set is not None and len(val_set) and out.is_file():
        refit = _refit_best(out, val_set, config, loss_config, progress)
    d.barrier()
    return {"best": str(out), "last": str(last_path(out)), "step": step, "epoch": epoch, "best_score": best_score,
            "best_metric": metric_name, "history": history, "parameters": model.num_parameters(),
            "seconds": time.perf_counter() - started, "lr": lr, "threads": threads, "world_size": d.world,
            "loss_config": loss_config.to_dict(), "refit": refit, "precision": precision}


def _refit_best(out: Path, val_set: Dataset, config: PLOPConfig, loss_config: LossConfig,
                progress: bool) -> list[dict[str, Any]]:
    """Refit the best checkpoint's mixture weights on the validation split (plop_deploy.calibrate), in place."""
    from .calibrate import refit_mode_weights

    model, meta = load_checkpoint(out)
    fits = [dataclasses.asdict(f) for f in refit_mode_weights(model, val_set, config,
                                                              temperature=loss_config.mode_temperature,
                                                              progress=progress)]
    save_checkpoint(out, model, step=meta["step"], epoch=meta["epoch"],
                    metrics={**meta["metrics"], "refit_weights": {"split": "val", "heads": fits}},
                    train_meta=meta["train"])
    return fits


def _epoch_line(record: dict[str, Any], config: PLOPConfig) -> str:
    k = config.num_modes
    parts = [f"epoch {record['epoch']} step {record['step']}",
             "train " + " ".join(f"{n}={v:.3f}" for n, v in record["train"].items())]
    act = record.get("activity") or {}
    if act:  # is each sensor read: code spread across the batch, gradient norm reaching each encoder
        parts.append("spread " + " ".join(f"{k[7:]}={v:.3g}" for k, v in act.items() if k.startswith("spread_"))
                     + " grad " + " ".join(f"{k[5:]}={v:.3g}" for k, v in act.items() if k.startswith("grad_")))
    if "val" in record:
        for who in ("ego", "nbr"):
            m, cv = record["val"][who], record["val"][f"{who}_cv"]
            ca = record["val"].get(f"{who}_ca")
            parts.append(f"val {who} minADE_{k}={m[f'minADE_{k}']:.3f} confADE={m['confADE']:.3f} "
                         f"minFDE_{k}={m[f'minFDE_{k}']:.3f} MR_{k}={m[f'MR_{k}']:.3f} MR_1={m['MR_1']:.3f} "
                         f"top1=best {m['top1_is_best']:.2f} (CV ADE {cv['minADE_1']:.3f} FDE {cv['minFDE_1']:.3f} "
                         f"MR {cv['MR_1']:.3f}" + (f"; CA ADE {ca['minADE_1']:.3f} FDE {ca['minFDE_1']:.3f} "
                                                  f"MR {ca['MR_1']:.3f}" if ca else "") + ")")
    return " | ".join(parts)
