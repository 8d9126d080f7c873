"""A 10 Hz vehicle loop around the lean runtime (no torch): replay a recorded drive through step().

    python examples/vehicle_loop.py BUNDLE --log DATA/logs/<scene>      # one recorded drive
    python examples/vehicle_loop.py BUNDLE --data DATA [--scene NAME]   # a scene of a dataset
    python examples/vehicle_loop.py BUNDLE                              # a procedural drive
    ... [--engine onnxruntime|openvino] [--threads 2] [--frames 100] [--fast]

Every tick it reads the newest frame (the "sensors"), calls ``Predictor.step``, and prints the
control point the paper's controller tracks (1 s ahead on the most likely ego mode, ego frame,
metres) with the tick's timings and any degradation. ``--realtime`` (default) sleeps to keep the
10 Hz period, as the car would; ``--fast`` runs back to back. A tick over the 100 ms budget is
reported as an overrun; the loop then starts the next tick at once instead of trying to catch up.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from plop_runtime import Frame, Predictor
from plop_runtime.logs import DriveLog, list_logs
from plop_runtime.tools.replay import procedural_drive

PERIOD_S = 0.1


def frame_source(log: str | None, data: str | None, scene: str | None, count: int | None) -> Iterator[Frame]:
    """Frames one at a time (a recorded drive is read lazily, like a sensor stream)."""
    if log is None and data is not None:
        logs = list_logs(data)
        chosen = [p for p in logs if scene is None or p.name == scene or DriveLog.open(p).scene == scene]
        if not chosen:
            raise SystemExit(f"no drive log {scene!r} under {data}/logs (have {[p.name for p in logs]})")
        log = str(chosen[0])
    if log is None:
        yield from procedural_drive(count or 100)
        return
    drive = DriveLog.open(Path(log))
    stop = drive.num_frames if count is None else min(count, drive.num_frames)
    for i in range(stop):
        yield drive.frame(i)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle")
    parser.add_argument("--log", help="one drive-log folder (DATA/logs/<scene>)")
    parser.add_argument("--data", help="a dataset folder; --scene picks the log (default: the first)")
    parser.add_argument("--scene")
    parser.add_argument("--engine", default="onnxruntime")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=None, help="stop after this many ticks")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--realtime", dest="realtime", action="store_true", default=True, help="keep 10 Hz (default)")
    pace.add_argument("--fast", dest="realtime", action="store_false", help="no sleeping between ticks")
    args = parser.parse_args(argv)

    totals, engines, overruns = [], [], 0
    with Predictor.from_bundle(args.bundle, engine=args.engine, threads=args.threads,
                               deadline_ms=1e3 * PERIOD_S) as predictor:
        print(f"bundle {predictor.bundle.variant}/{predictor.bundle.precision} sha {predictor.bundle.sha256[:12]} "
              f"on {predictor.engine}, {args.threads} threads, {'10 Hz' if args.realtime else 'fast'}")
        next_tick = time.perf_counter()
        for i, frame in enumerate(frame_source(args.log, args.data, args.scene, args.frames)):
            pred = predictor.step(frame)
            target = pred.target_point(1.0)  # (2,) m, ego frame: steer and speed towards it
            h = pred.health
            totals.append(h.total_ms)
            engines.append(h.engine_ms)
            overruns += h.overrun
            flags = ",".join(h.degraded) or "ok"
            print(f"{i:5d} t={pred.timestamp:8.2f}s cmd={pred.command:8s} target=({target[0]:6.2f}, {target[1]:6.2f}) m "
                  f"pi={pred.ego.pi[0]:.2f} nbrs={len(pred.neighbours):2d} pre={h.preprocess_ms:5.1f} "
                  f"engine={h.engine_ms:6.1f} post={h.postprocess_ms:4.1f} total={h.total_ms:6.1f} ms "
                  f"{'OVERRUN ' if h.overrun else ''}[{flags}]")
            if args.realtime:
                next_tick += PERIOD_S
                delay = next_tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_tick = time.perf_counter()
    if totals:
        t = np.asarray(totals)
        print(f"{len(t)} ticks: total p50 {np.percentile(t, 50):.1f} ms, p90 {np.percentile(t, 90):.1f} ms, "
              f"p99 {np.percentile(t, 99):.1f} ms; engine p50 {np.percentile(engines, 50):.1f} ms; "
              f"{overruns} over the {1e3 * PERIOD_S:.0f} ms budget")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
