"""``plop-predict``: replay a dataset's drive logs (or ROS 2 bags) through a bundle and write the predictions.

    plop-predict BUNDLE --data DIR [--split test] [--engine onnxruntime] [--threads 2] --out PRED.json
    plop-predict BUNDLE --bag BAG [BAG ...] [--topics topics.yaml] --out OUT.mcap   (several bags: --out DIR)
    ... [--workers N | --dask tcp://SCHEDULER:8786]     (fleet replay: plop_runtime.tools.fleet)

With ``--bag`` each bag (a rosbag2 folder, an .mcap or a .db3) is replayed sweep by sweep and the
predictions are written as Autoware messages into an MCAP that also carries the bag's own topics
(:mod:`plop_runtime.rosbag`). With ``--workers`` or ``--dask`` the drives (or bags) are mapped over
a Dask cluster, one bundle load per worker, with the same results as this serial run.

Each scene of the split (``dataset.json`` "splits"; every log when there is no dataset.json or
the split is absent) is replayed from its first frame through :meth:`Predictor.step`, exactly as
a car would run it. Predictions are written at the frames the dataset's samples use when a
sample set for the split exists (sample fields ``scene`` / ``frame``), else at every 5th frame
once the history is full (no "warmup" in the health report). ``plop-eval`` scores the file.

The file, modelled on the nuScenes prediction submission (instance/sample -> agent/frame)::

    {"format": "plop-predictions", "version": 1,
     "bundle": {"sha256": str, "variant": str, "precision": str, "config": str},
     "engine": str, "horizon_s": float, "dt": float,
     "predictions": [
        {"scene": str, "frame": int (index in the scene's drive log), "timestamp": float (s),
         "agent": "ego" | str(track_id),
         "probabilities": [K] (descending, summing to 1),
         "prediction": [K][T][2] (mode means, absolute positions in the ego frame of that frame, m,
                                  at t = dt .. T*dt)},
        ...]}

Positions are rounded to 0.1 mm and probabilities to 1e-6.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..bundle import Bundle
from ..config import PLOPConfig
from ..errors import DataError, PlopError
from ..logs import DriveLog, list_logs
from ..predictor import Predictor
from ..samples import SampleReader, config_sample_key, read_json

PREDICTIONS_FORMAT = "plop-predictions"
PREDICTIONS_VERSION = 1
DEFAULT_STRIDE = 5


def _progress(items: list, desc: str, enabled: bool) -> Iterable:
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is not a runtime dependency
        return items
    return tqdm(items, desc=desc, unit="scene", file=sys.stderr)


def split_scenes(data: Path, split: str | None) -> tuple[list[DriveLog], dict[str, list[str]]]:
    """The drive logs of ``split`` (all when unknown) and the dataset's split table."""
    logs = [DriveLog.open(p) for p in list_logs(data)]
    if not logs:
        raise DataError(f"{data}/logs holds no drive log")
    splits: dict[str, list[str]] = {}
    meta_path = data / "dataset.json"
    if meta_path.exists() or meta_path.is_symlink():
        meta = read_json(meta_path, "dataset.json")  # DataError: not a regular file, or not JSON
        splits = (meta.get("splits", {}) if isinstance(meta, dict) else {}) or {}
    if split and split in splits:
        wanted = set(splits[split])
        logs = [lg for lg in logs if lg.scene in wanted]
        if not logs:
            raise DataError(f"{data}: split {split!r} lists scenes {sorted(wanted)[:5]}... but none of their logs "
                            f"is under logs/")
    return logs, splits


def sample_frames(data: Path, split: str, scenes: list[str], config: PLOPConfig) -> dict[str, set[int]] | None:
    """Scene -> frame indices the split's samples were made at, or None when no sample set is usable."""
    root = data / "samples"
    if not root.is_dir() or not scenes:
        return None
    keys = sorted(p.name for p in root.iterdir() if p.is_dir())
    own = config_sample_key(config)
    key = own if own in keys else (keys[0] if len(keys) == 1 else None)
    if key is None:
        return None
    try:
        reader = SampleReader(data, split, key)
        if len(reader) == 0:
            return None
        table = reader.batch(0, len(reader), names=["scene", "frame"])
    except (DataError, PlopError, OSError, KeyError):
        return None
    out: dict[str, set[int]] = {}
    for s, f in zip(table["scene"].tolist(), table["frame"].tolist()):
        if 0 <= s < len(scenes):
            out.setdefault(scenes[s], set()).add(int(f))
    return out


def _entries(scene: str, frame: int, prediction, decimals: int = 4) -> list[dict[str, Any]]:
    rows = []
    for agent in prediction.agents():
        rows.append({"scene": scene, "frame": int(frame), "timestamp": float(prediction.timestamp),
                     "agent": agent.agent, "probabilities": np.round(agent.pi, 6).tolist(),
                     "prediction": np.round(agent.means, decimals).tolist()})
    return rows


def predict_dataset(bundle: str | Path, data: str | Path, split: str | None = "test", engine: str = "onnxruntime",
                    threads: int = 2, out: str | Path | None = None, stride: int = DEFAULT_STRIDE,
                    progress: bool = True, **engine_options: Any) -> dict[str, Any]:
    """Replay the split's logs through ``bundle`` and return (and write to ``out``) the predictions document."""
    data = Path(data)
    predictor = Predictor.from_bundle(bundle, engine=engine, threads=threads, **engine_options)
    logs, splits = split_scenes(data, split)
    wanted = sample_frames(data, split, list(splits.get(split, [])), predictor.config) if split else None
    predictions: list[dict[str, Any]] = []
    with predictor:
        for log in _progress(logs, f"predict {split or 'all'}", progress):
            frames = wanted.get(log.scene, set()) if wanted is not None else None
            predictions.extend(predict_log(predictor, log, frames, stride))
    document = predictions_document(predictor.bundle, engine, predictions)
    if out is not None:
        write_document(out, document)
    return document


def predict_log(predictor: Predictor, log: DriveLog, frames: set[int] | None, stride: int = DEFAULT_STRIDE
                ) -> list[dict[str, Any]]:
    """One scene replayed from its first frame (the predictor reset first): the entries at ``frames`` (the
    sample frames), or without them at every ``stride``-th frame once warm."""
    predictor.reset()
    rows: list[dict[str, Any]] = []
    first_warm = None
    for i in range(log.num_frames):
        pred = predictor.step(log.frame(i))
        if frames is not None:
            keep = i in frames
        else:
            if first_warm is None and "warmup" not in pred.health.degraded:
                first_warm = i
            keep = first_warm is not None and (i - first_warm) % stride == 0
        if keep:
            rows.extend(_entries(log.scene, i, pred))
    return rows


def predictions_document(bundle: Bundle, engine: str, predictions: list[dict[str, Any]]) -> dict[str, Any]:
    """The plop-predictions JSON document (module docstring) around ``predictions``."""
    cfg = bundle.config
    return {"format": PREDICTIONS_FORMAT, "version": PREDICTIONS_VERSION,
            "bundle": {"sha256": bundle.sha256, "variant": bundle.variant,
                       "precision": bundle.precision, "config": cfg.name},
            "engine": engine, "horizon_s": round(cfg.horizon * cfg.dt, 9), "dt": cfg.dt,
            "predictions": predictions}


def write_document(out: str | Path, document: dict[str, Any]) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, separators=(",", ":")) + "\n")
    return out


def predict_bags(bundle: str | Path, bags: list[str | Path], out: str | Path, topics: Any = None,
                 engine: str = "onnxruntime", threads: int = 2, progress: bool = False,
                 **engine_options: Any) -> list[dict[str, Any]]:
    """Load ``bundle`` once and replay each bag (:func:`plop_runtime.rosbag.replay.replay_bag`): one bag writes
    the file ``out``; several write ``out/<bag name>.predictions.mcap``. Returns one summary per bag."""
    from ..rosbag.replay import output_paths, replay_bag

    bags = [Path(b) for b in bags]
    targets = output_paths(bags, out)
    summaries = []
    with Predictor.from_bundle(bundle, engine=engine, threads=threads, **engine_options) as predictor:
        for bag, target in _progress(list(zip(bags, targets)), "predict bags", progress):
            summaries.append(replay_bag(predictor, bag, target, topics))
    return summaries


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="plop-predict", description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", help="bundle folder (plop.json + model.onnx)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", help="dataset folder with logs/ (and dataset.json)")
    source.add_argument("--bag", nargs="+", help="ROS 2 bag(s): rosbag2 folders, .mcap or .db3 files")
    parser.add_argument("--topics", default=None, help="with --bag: topics file (YAML or JSON; plop_runtime.rosbag."
                                                       "topics); default: Autoware's topic names")
    parser.add_argument("--split", default="test", help="split in dataset.json (all logs when absent)")
    parser.add_argument("--engine", default="onnxruntime", help="onnxruntime, openvino or tensorrt")
    parser.add_argument("--threads", type=int, default=None, help="engine threads (default 2; 1 per worker with "
                                                                  "--workers / --dask)")
    parser.add_argument("--stride", type=int, default=DEFAULT_STRIDE,
                        help="without a sample set: predict every STRIDE-th frame once warm")
    parser.add_argument("--out", required=True, help="predictions JSON (--data), MCAP (one --bag) or folder (bags)")
    fleet = parser.add_mutually_exclusive_group()
    fleet.add_argument("--workers", type=int, default=None, help="replay on a local Dask cluster of N workers")
    fleet.add_argument("--dask", default=None, metavar="SCHEDULER", help="replay on this Dask scheduler "
                                                                          "(e.g. tcp://scheduler.example:8786)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.workers is not None or args.dask is not None:
            from .fleet import replay_fleet

            result = replay_fleet(args.bundle, data=args.data, bags=args.bag, topics=args.topics, out=args.out,
                                  split=args.split, stride=args.stride, engine=args.engine,
                                  threads=args.threads or 1, workers=args.workers, scheduler=args.dask,
                                  progress=not args.no_progress)
            print(result.summary())
            return 0 if not result.failed else 1
        if args.bag:
            from ..rosbag.topics import BagTopics

            topics = BagTopics.load(args.topics) if args.topics else BagTopics()
            for s in predict_bags(args.bundle, args.bag, args.out, topics, engine=args.engine,
                                  threads=args.threads or 2, progress=not args.no_progress):
                print(f"wrote {s['frames']} predicted sweeps of {s['bag']} ({s['scene']}) to {s['out']} "
                      f"({s['bytes'] / 1e6:.1f} MB, {s['seconds']:.1f} s)")
            return 0
        doc = predict_dataset(args.bundle, args.data, split=args.split, engine=args.engine,
                              threads=args.threads or 2, out=args.out, stride=args.stride,
                              progress=not args.no_progress)
    except PlopError as exc:
        print(f"plop-predict: error: {exc}", file=sys.stderr)
        return 2
    frames = {(p["scene"], p["frame"]) for p in doc["predictions"]}
    print(f"wrote {len(doc['predictions'])} agent predictions at {len(frames)} frames to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
