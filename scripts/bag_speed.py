"""The bag path's cost and fidelity on real drives (issue 34 item 6): ``python scripts/bag_speed.py BUNDLE --data DIR``.

1. The split's drive logs are written as ROS 2 bags (``plop-data to-bag``, MCAP, raw images by default).
2. Each drive is replayed through one Predictor twice in the same run, alternating which goes first:
   from its drive log (``plop-predict --data``'s loop: the entries at the sample frames) and from its bag
   (``plop-predict --bag``: reading, the runtime's streaming path, the Autoware MCAP written). The ratio
   bag / drive log is the cost of bag reading and conversion on top of the replay.
3. Both outputs are scored by ``plop-eval`` (the round trip's accuracy: the same scores within the README's
   tolerance) and their entries compared mode for mode.
4. With ``--scaling``: the bags replayed by ``plop-predict --workers 1`` and ``--workers 2`` (one engine
   thread per worker), the drives per minute of each.

Prints a markdown summary and writes every figure to ``WORK/bag_speed.json``. Timings on a shared machine
are only comparable within one run: the ratios are the figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--scenes", type=int, default=None, help="only the first N drives of the split")
    p.add_argument("--work", default="work/bag_speed", help="bags, MCAPs and the JSON go here")
    p.add_argument("--image", default="raw", choices=("raw", "jpeg"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--engine", default="onnxruntime")
    p.add_argument("--scaling", action="store_true", help="also time the fleet replay on 1 and 2 local workers")
    args = p.parse_args(argv)

    from plop_deploy.data.to_bag import log_to_bag
    from plop_deploy.evaluate import _bag_entries, _ground_truth, evaluate_predictions
    from plop_runtime import Predictor
    from plop_runtime.rosbag.replay import replay_bag
    from plop_runtime.rosbag.topics import BagTopics
    from plop_runtime.tools.predict_cli import (predict_log, predictions_document, sample_frames, split_scenes,
                                                write_document)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = Path(args.data)
    logs, splits = split_scenes(data, args.split)
    logs = logs[: args.scenes] if args.scenes else logs
    topics = BagTopics(camera=BagTopics().camera + ("/compressed" if args.image == "jpeg" else ""))
    bags = []
    started = time.perf_counter()
    for log in logs:
        folder = work / "bags" / log.scene
        if not (folder / "metadata.yaml").is_file():
            log_to_bag(log, folder, topics, image=args.image)
        bags.append(folder)
    to_bag_s = time.perf_counter() - started

    rows: list[dict] = []
    log_s = bag_s = 0.0
    frames = 0
    mcaps = work / "mcaps"
    mcaps.mkdir(exist_ok=True)
    with Predictor.from_bundle(args.bundle, engine=args.engine, threads=args.threads) as predictor:
        wanted = sample_frames(data, args.split, list(splits.get(args.split, [])), predictor.config)
        for n, (log, bag) in enumerate(zip(logs, bags)):
            order = ("log", "bag") if n % 2 == 0 else ("bag", "log")
            for kind in order:
                t = time.perf_counter()
                if kind == "log":
                    rows.extend(predict_log(predictor, log, wanted.get(log.scene, set()) if wanted else None))
                    log_s += time.perf_counter() - t
                else:
                    replay_bag(predictor, bag, mcaps / f"{log.scene}.mcap", topics)
                    bag_s += time.perf_counter() - t
            frames += log.num_frames
            print(f"{log.scene}: drive logs {log_s:.1f} s, bags {bag_s:.1f} s so far", flush=True)
        write_document(work / "pred.json", predictions_document(predictor.bundle, args.engine, rows))

    scores = {name: evaluate_predictions(source, data, args.split)
              for name, source in (("drive logs", work / "pred.json"), ("bags", mcaps))}
    config, truth, _ = _ground_truth(data, args.split)
    from_bags, unscored = _bag_entries(mcaps, data, truth, config)
    by_key = {(e["scene"], e["frame"], e["agent"]): e for e in from_bags}
    matched, pi_diff = [], []
    for e in rows:
        other = by_key.get((e["scene"], e["frame"], e["agent"]))
        if other is None:
            continue
        a, b = np.asarray(e["prediction"]), np.asarray(other["prediction"])
        matched.append(float(np.abs(a[:, None] - b[None]).max(axis=(2, 3)).min(axis=1).max()))
        pi_diff.append(float(np.abs(np.sort(e["probabilities"]) - np.sort(other["probabilities"])).max()))

    result = {"bundle": args.bundle, "scenes": len(logs), "frames": frames, "image": args.image, "threads": args.threads,
              "to_bag_s": round(to_bag_s, 2), "replay_drive_logs_s": round(log_s, 2), "replay_bags_s": round(bag_s, 2),
              "ratio_bags_over_logs": round(bag_s / log_s, 3),
              "overhead_ms_per_frame": round(1e3 * (bag_s - log_s) / max(frames, 1), 2),
              "entries": len(rows), "entries_from_bags": len(from_bags), "unscored": unscored,
              "matched_mode_max_m": {"p50": float(np.median(matched)), "p99": float(np.percentile(matched, 99)),
                                     "max": float(np.max(matched))} if matched else None,
              "pi_max_diff": float(np.max(pi_diff)) if pi_diff else None,
              "scores": {name: {who: {k: r["metrics"][who]["model"][k] for k in
                                      ("count", "minADE_12", "minFDE_12", "confADE", "confFDE", "MR_12")}
                                for who in ("ego", "nbr")} for name, r in scores.items()}}
    if args.scaling:
        from plop_runtime.tools.fleet import replay_fleet

        for workers in (1, 2):
            fleet = replay_fleet(args.bundle, bags=bags, out=work / f"fleet{workers}", topics=topics, threads=1,
                                 workers=workers, engine=args.engine, progress=False)
            busy = sum(d.seconds for d in fleet.drives)
            result[f"fleet_{workers}_workers"] = {"seconds": fleet.seconds, "drive_seconds": round(busy, 2),
                                                  "drives_per_min": round(60 * len(bags) / fleet.seconds, 2),
                                                  "failed": [d.name for d in fleet.failed]}
        result["scaling_1_to_2"] = round(result["fleet_1_workers"]["seconds"] / result["fleet_2_workers"]["seconds"], 3)
    (work / "bag_speed.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
