"""Console scripts plop-data, plop-train and plop-eval: parse arguments, call one library function.

Every PlopError becomes ``error: <message>`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

from plop_runtime.config import PRESETS, PLOPConfig
from plop_runtime.errors import InputError, PlopError
from plop_runtime.spec import ABLATIONS


def _config(value: str) -> PLOPConfig:
    """A preset name or the path of a config JSON."""
    if value in PRESETS or not Path(value).suffix:
        return PLOPConfig.preset(value)
    return PLOPConfig.load(value)


def _guard(run: Callable[[argparse.Namespace], None], parser: argparse.ArgumentParser,
           argv: Sequence[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        run(args)
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _train_parser() -> argparse.ArgumentParser:
    from .data.augment import AUGMENTATIONS
    from .train import PRECISIONS
    from .loss import MEAN_SOURCES, OBJECTIVES, PI_SOURCES, LossConfig

    p = argparse.ArgumentParser(prog="plop-train", description="Train PLOP on a dataset directory's samples.")
    p.add_argument("--data", required=True, help="dataset directory (with samples/ built for the config)")
    p.add_argument("--config", required=True, help=f"preset ({', '.join(PRESETS)}) or a config JSON file")
    p.add_argument("--epochs", type=int, required=True)
    p.add_argument("--out", required=True, help="best checkpoint path; the last goes beside it as *.last.pt")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint beside --out")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=None,
                   help="default: per preset (plop_deploy.train.DEFAULT_LR: paper 1e-5, small and edge 2e-3, tiny "
                        "3e-3; custom 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps in total")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--loss", default=LossConfig.objective, choices=sorted(OBJECTIVES),
                   help="trajectory objective: 'paper' (Eq. 1: per-step, per-axis mixtures) or 'trajectory' (one "
                        "mixture over whole trajectories, the default)")
    p.add_argument("--mode-weight", type=float, default=LossConfig.mode_weight,
                   help="weight of the best-mode cross-entropy on the mixture weights (0 disables it)")
    p.add_argument("--top-weight", type=float, default=LossConfig.top_weight,
                   help="weight of the top mode's own trajectory NLL (0 disables it)")
    p.add_argument("--mode-temperature", type=float, default=LossConfig.mode_temperature, metavar="M",
                   help="metres: 0 trains pi on the min-ADE mode, > 0 on softmax(-ADE / M) over the modes")
    p.add_argument("--anchor-weight", type=float, default=LossConfig.anchor_weight,
                   help="weight of mode 0's own trajectory NLL on every agent (a point-estimate mode; mode 1 where the "
                        "config's prior_mode makes mode 0 the prior; 0 disables)")
    p.add_argument("--means", default=LossConfig.means, choices=MEAN_SOURCES,
                   help="what trains the mode means: 'mixture' (the trajectory objective) or 'wta' (winner takes "
                        "all: each agent's closest mode regressed onto its future; the objective then trains the "
                        "sigmas, and --anchor-weight regresses the anchor mode onto every future)")
    p.add_argument("--nll-weight", type=float, default=LossConfig.nll_weight,
                   help="weight of the trajectory objective (default 1; with --means wta it trains the sigmas "
                        "only, and 0.01 keeps its large gradients from swamping the shared layers)")
    p.add_argument("--aux-weight", type=float, default=LossConfig.aux_weight,
                   help="weight of the situation heads' losses (the light ahead from the camera, the leader from "
                        "the BEV; needs a config with aux_heads and samples with ground truth; 0 disables)")
    p.add_argument("--pi-from", default=LossConfig.pi_from, choices=PI_SOURCES,
                   help="what trains the mixture weights: 'mixture' (the objective, plus the best-mode term) or "
                        "'best_mode' (the best-mode term only; the objective sees them detached)")
    p.add_argument("--augment", default=None, choices=AUGMENTATIONS,
                   help="training-sample augmentation: 'mirror' (each sample mirrored about the ego x axis with "
                        "probability 1/2, left and right commands swapped) or 'none' (default: plop_deploy.train."
                        "DEFAULT_AUGMENT)")
    p.add_argument("--weight-decay", type=float, default=0.0,
                   help="RAdam's decoupled (AdamW-style) weight decay (default 0)")
    p.add_argument("--departure-init", type=float, default=None,
                   help="a fresh model's coefficient rows start at this fraction of the default init, so every "
                        "mode starts near the motion prior (default: plop_deploy.train.DEPARTURE_INIT_GAIN)")
    p.add_argument("--no-refit", action="store_true",
                   help="keep the mixture weights as trained (default: refit them to the best checkpoint's final "
                        "means on the validation split)")
    p.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="training steps' precision: 'bf16' runs the convolutional encoders under autocast (heads, "
                        "loss and validation stay float32), 'auto' picks bf16 on CPUs with AMX / AVX-512 BF16 "
                        "(default: plop_deploy.train.DEFAULT_PRECISION, fp32)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _run_train(args: argparse.Namespace) -> None:
    from .loss import LossConfig
    from .train import DEFAULT_AUGMENT, DEFAULT_PRECISION, DEPARTURE_INIT_GAIN, train

    result = train(args.data, _config(args.config), epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                   augment=DEFAULT_AUGMENT if args.augment is None else args.augment, weight_decay=args.weight_decay,
                   departure_init=DEPARTURE_INIT_GAIN if args.departure_init is None else args.departure_init,
                   out=args.out, resume=args.resume, seed=args.seed, max_steps=args.max_steps,
                   num_workers=args.workers, progress=not args.no_progress,
                   refit_weights=not args.no_refit,
                   precision=DEFAULT_PRECISION if args.precision is None else args.precision,
                   loss_config=LossConfig(objective=args.loss, mode_weight=args.mode_weight,
                                          pi_from=args.pi_from, top_weight=args.top_weight,
                                          mode_temperature=args.mode_temperature,
                                          anchor_weight=args.anchor_weight, means=args.means,
                                          aux_weight=args.aux_weight, nll_weight=args.nll_weight))
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun every rank returns; one prints
        print(f"trained {result['step']} steps ({result['epoch']} epoch(s), {result['precision']}) in "
              f"{result['seconds']:.1f} s; "
              f"best {result['best_metric']} = {result['best_score']:.4f} -> {result['best']}")


def train_main(argv: Sequence[str] | None = None) -> int:
    return _guard(_run_train, _train_parser(), argv)


def _eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-eval", description="Score a checkpoint or a predictions file, beside "
                                                                "the constant-velocity baseline.")
    p.add_argument("--data", required=True, help="dataset directory")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a checkpoint written by plop-train")
    src.add_argument("--predictions", help="a predictions JSON written by plop-predict, or its MCAP (plop-predict "
                                           "--bag; a folder of them)")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--json", default=None, help="write the full report here")
    p.add_argument("--plot", default=None, help="write a PNG of predictions here (with --checkpoint) and the "
                                                "reliability diagram of the mode weights beside it "
                                                "(<stem>_reliability.png; with --predictions, only that)")
    p.add_argument("--ablate", default="", help="comma-separated inputs to replace by their neutral value, each "
                                                "scored on the same samples: " + ", ".join(ABLATIONS) +
                                                " (with --checkpoint)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    return p


def _run_eval(args: argparse.Namespace) -> None:
    from .evaluate import evaluate, evaluate_predictions, write_report

    ablate = [a for a in args.ablate.split(",") if a.strip()] if args.ablate else []
    unknown = [a for a in ablate if a not in ABLATIONS]
    if unknown:
        raise InputError(f"--ablate: unknown input(s) {unknown}; choose from {', '.join(ABLATIONS)}")
    if args.predictions:
        from .plots import reliability_path

        if ablate:
            raise InputError("--ablate re-runs the model: give --checkpoint, not --predictions")

        report = evaluate_predictions(args.predictions, args.data, args.split,
                                      reliability_plot=reliability_path(args.plot) if args.plot else None)
        if args.json:
            write_report(args.json, report)
    else:
        report = evaluate(args.data, args.checkpoint, split=args.split, batch_size=args.batch_size,
                          json_out=args.json, plot=args.plot, num_workers=args.workers,
                          progress=not args.no_progress, ablate=ablate)
    print(report["table"])
    for key in ("json", "plot", "reliability_plot", "strata_plot"):
        written = report.get(key) if key != "json" else args.json
        if written:
            print(f"wrote {written}")


def eval_main(argv: Sequence[str] | None = None) -> int:
    return _guard(_run_eval, _eval_parser(), argv)


def _data_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-data", description="Make a dataset directory: drive logs, then samples.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("synth", help="synthesise drive logs")
    s.add_argument("--out", required=True, help="dataset directory to write")
    s.add_argument("--scenes", type=int, required=True)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--frames", type=int, default=None, help="frames per scene (default: the generator's)")
    s.add_argument("--workers", type=int, default=1, help="processes; the output is identical for any count")
    s.add_argument("--no-progress", action="store_true")
    n = sub.add_parser("nuscenes", help="convert a nuScenes release to drive logs")
    n.add_argument("--dataroot", required=True)
    n.add_argument("--version", default="v1.0-mini")
    n.add_argument("--out", required=True, help="dataset directory to write")
    r = sub.add_parser("to-bag", help="write the drive logs as ROS 2 bags (standard and Autoware messages)")
    r.add_argument("--data", required=True, help="dataset directory with logs/")
    r.add_argument("--out", required=True, help="folder to write one rosbag2 folder per scene into")
    r.add_argument("--split", default=None, help="only this split's scenes (dataset.json; default: every log)")
    r.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    r.add_argument("--image", default="raw", choices=("raw", "jpeg"),
                   help="camera as sensor_msgs/Image rgb8 (raw) or the log's JPEG as CompressedImage on <topic>/compressed")
    r.add_argument("--topics", default=None, help="topics file (YAML or JSON; default: Autoware's topic names)")
    r.add_argument("--no-progress", action="store_true")
    b = sub.add_parser("build", help="build training samples from the drive logs")
    b.add_argument("--data", required=True, help="dataset directory with logs/")
    b.add_argument("--config", required=True, help=f"preset ({', '.join(PRESETS)}) or a config JSON file")
    b.add_argument("--stride", type=int, default=None, help="frames between samples (default: the builder's)")
    b.add_argument("--seed", type=int, default=None, help="scene split seed (default: the builder's)")
    b.add_argument("--no-progress", action="store_true")
    return p


def _run_data(args: argparse.Namespace) -> None:
    if args.command == "synth":
        from .data.synth import synthesize

        extra = {} if args.frames is None else {"frames": args.frames}
        result = synthesize(args.out, args.scenes, args.seed, progress=not args.no_progress, workers=args.workers,
                            **extra)
    elif args.command == "nuscenes":
        from .data.nuscenes import convert_nuscenes

        result = convert_nuscenes(args.dataroot, args.version, args.out)
    elif args.command == "to-bag":
        from plop_runtime.rosbag.topics import BagTopics

        from .data.to_bag import dataset_to_bags

        topics = BagTopics.load(args.topics) if args.topics else None
        result = dataset_to_bags(args.data, args.out, split=args.split, topics=topics, storage=args.storage,
                                 image=args.image, progress=not args.no_progress)
    else:
        from .data.build import build_samples

        extra = {k: v for k, v in (("stride", args.stride), ("seed", args.seed)) if v is not None}
        result = build_samples(args.data, _config(args.config), progress=not args.no_progress, **extra)
    if result is not None:
        print(json.dumps(result, indent=2, default=str))


def data_main(argv: Sequence[str] | None = None) -> int:
    return _guard(_run_data, _data_parser(), argv)
