"""``plop-soak``: run the streaming runtime flat out for many ticks and watch for leaks and drift.

The vehicle calls ``Predictor.step(frame)`` at 10 Hz for hours; a leak of a few kilobytes per
tick, a file descriptor or a thread left behind per call, or a latency that creeps up would only
show after thousands of ticks. :func:`run_soak` replays a short drive (a dataset's drive log with
``data``, else :func:`plop_runtime.tools.replay.procedural_drive` at camera and lidar sizes) lap
after lap as one continuous drive (:func:`cycled`: poses carried on, no teleport at the wraps),
through one Predictor as fast as it goes, and every
``report_every`` steps records the process's resident memory (RSS), open file descriptors, OS
threads and the latency percentiles of that interval.

Memory must stay flat after warm-up: the baseline is taken once ``warmup`` steps have run (the
engine's arenas, the BEV ring buffer and the track histories are full by then), and the run is
``flat`` when RSS grew by at most ``max_rss_growth_mb`` from it and neither descriptors nor
threads grew. Latency drift is reported (last interval against the first after warm-up), never
judged: these machines are shared.

    plop-soak bundle/ --steps 20000 --report-every 1000 --json soak.json

Nothing here needs more than the runtime itself (``/proc`` is read directly; psutil and tqdm are
used only if installed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import resource
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..errors import ConfigError, PlopError
from ..frames import Detections, Frame
from .bench import latency_stats


@dataclass(frozen=True)
class SoakSettings:
    """What to run. ``cycle``: distinct frames preloaded and replayed in a loop (> the BEV's 20
    frames, so the history is a real drive); ``warmup``: steps before the memory baseline."""

    bundle: str
    data: str | None = None
    steps: int = 20000
    engine: str = "onnxruntime"
    threads: int = 2
    report_every: int = 1000
    warmup: int = 200
    cycle: int = 40
    max_rss_growth_mb: float = 16.0
    version: int = 1

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"steps must be >= 1, got {self.steps}")
        if self.report_every < 1:
            raise ConfigError(f"report_every must be >= 1, got {self.report_every}")
        if not 0 <= self.warmup < self.steps:
            raise ConfigError(f"warmup must be in 0..steps-1 ({self.steps - 1}), got {self.warmup}")
        if self.cycle < 2:
            raise ConfigError(f"cycle must be >= 2 frames, got {self.cycle}")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if self.max_rss_growth_mb < 0:
            raise ConfigError(f"max_rss_growth_mb must be >= 0, got {self.max_rss_growth_mb}")


def process_stats() -> dict[str, float | int | None]:
    """This process's resident memory (MiB), open file descriptors and OS threads, now.

    RSS comes from /proc/self/statm (current, not the peak); where /proc is missing, from
    psutil if installed, else the peak RSS getrusage reports. fds is None where it cannot be read.
    """
    rss_mb = fds = None
    threads = None
    try:
        with open("/proc/self/statm") as f:
            rss_mb = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        fds = len(os.listdir("/proc/self/fd"))
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Threads:"):
                    threads = int(line.split()[1])
                    break
    except (OSError, ValueError, IndexError):
        try:
            import psutil

            proc = psutil.Process()
            rss_mb, threads = proc.memory_info().rss / 2**20, proc.num_threads()
            fds = proc.num_fds() if hasattr(proc, "num_fds") else None
        except ImportError:
            rss_mb = rss_mb or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if threads is None:
        threads = threading.active_count()
    return {"rss_mb": rss_mb, "fds": fds, "threads": threads}


BRIDGE_ACCEL = 3.0  # m/s^2: the largest change of the ego's motion where one lap joins the next


def _delta(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` in the body frame of pose ``a``: [forward, left, turn] (3,)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, math.atan2(math.sin(b[2] - a[2]), math.cos(b[2] - a[2]))])


def _compose(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Pose ``a`` moved by ``d`` = [forward, left, turn] in its own body frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    yaw = a[2] + d[2]
    return np.array([a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1], math.atan2(math.sin(yaw), math.cos(yaw))])


def cycled(frames: Sequence[Frame], steps: int) -> Iterator[Frame]:
    """``steps`` frames replaying ``frames`` lap after lap as one continuous drive.

    The runtime must see a drive, not a car teleported back to its start at every wrap (that is a
    ``pose_glitch`` and a reset history each lap): each lap is moved rigidly in the world so that it
    starts where the previous one ended, and timestamps keep increasing at the drive's frame
    interval. Where the ego's motion per frame at the drive's end differs from that at its start,
    bridging frames (the last frame's sensor data again, the ego's motion blended from the one to
    the other by at most BRIDGE_ACCEL) join the laps. Track ids are offset by lap, so the vehicles
    of the new lap are new tracks rather than the old ones jumping.
    """
    if len(frames) < 2:
        raise ConfigError(f"a soak needs at least 2 frames to cycle, got {len(frames)}")
    n = len(frames)
    t0 = float(frames[0].timestamp)
    step_dt = (float(frames[-1].timestamp) - t0) / (n - 1)
    poses = [np.asarray(f.ego_pose, np.float64) for f in frames]
    first, last = _delta(poses[0], poses[1]), _delta(poses[-2], poses[-1])  # (3,) motion per frame
    change = float(np.hypot(*(first[:2] - last[:2])))  # m per frame
    joins = max(1, math.ceil(change / (BRIDGE_ACCEL * step_dt * step_dt)))  # transitions from lap end to lap start
    id_stride = 1 + max((int(np.max(f.detections.track_id)) for f in frames if len(f.detections)), default=0)

    def relabel(frame: Frame, lap: int, timestamp: float, pose: np.ndarray) -> Frame:
        det = frame.detections
        if lap and len(det):
            det = Detections(np.asarray(det.track_id, np.int64) + lap * id_stride, det.cls, det.state, det.box)
        return dataclasses.replace(frame, timestamp=timestamp, ego_pose=pose, detections=det)

    emitted, lap, offset = 0, 0, 0.0
    start = poses[0]  # where lap 0 starts: as recorded
    while emitted < steps:
        pose = start
        for k, frame in enumerate(frames):
            if emitted == steps:
                return
            pose = start if k == 0 else _compose(start, _delta(poses[0], poses[k]))
            yield relabel(frame, lap, offset + float(frame.timestamp) - t0, pose)
            emitted += 1
        timestamp = offset + float(frames[-1].timestamp) - t0
        for j in range(1, joins + 1):  # the last transition leads into the next lap's first frame
            pose = _compose(pose, last + (first - last) * (j / joins))
            timestamp += step_dt
            if j < joins:
                if emitted == steps:
                    return
                yield relabel(frames[-1], lap, timestamp, pose)
                emitted += 1
        lap, offset, start = lap + 1, timestamp, pose


def _load(settings: SoakSettings) -> list[Frame]:
    from .replay import load_frames, procedural_drive

    if settings.data is not None:
        frames = load_frames(settings.data, count=settings.cycle)
        if len(frames) < 2:
            raise ConfigError(f"{settings.data}: its first drive log has {len(frames)} frame(s); a soak needs >= 2")
        return frames
    return procedural_drive(settings.cycle, seed=0)


def _percentiles(seconds: np.ndarray) -> dict[str, float]:
    stats = latency_stats(seconds)
    return {k: stats[k] for k in ("p50_ms", "p99_ms", "max_ms")}


def run_soak(settings: SoakSettings, progress: bool = True,
             on_report: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the soak; returns {"settings", "intervals": [...], "summary": {...}}.

    Each interval record: step (steps done), rss_mb, fds, threads (measured at its end), and the
    p50 / p99 / max latency of ``Predictor.step`` over the interval (ms). The summary compares the
    baseline after warm-up with the end: rss_start_mb / rss_end_mb / rss_growth_mb / rss_max_mb,
    fds_start / fds_end, threads_start / threads_end, p50 / p99 of the first interval after
    warm-up and of the last, p50_drift (ratio end / start), degraded_ticks (ticks after warm-up
    whose health report flagged an input degradation) and degraded_flags (flag -> ticks), and
    ``flat``.
    """
    from ..predictor import Predictor

    frames = _load(settings)
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=settings.steps, desc="plop-soak", unit="step", mininterval=1.0)
        except ImportError:
            bar = None
    latencies = np.empty(settings.steps, np.float64)
    intervals: list[dict[str, Any]] = []
    baseline: dict[str, Any] | None = None
    degraded = 0
    flags: dict[str, int] = {}
    started = time.perf_counter()
    last_report = 0
    with Predictor.from_bundle(settings.bundle, engine=settings.engine, threads=settings.threads) as predictor:
        if settings.warmup == 0:
            baseline = process_stats()
        for i, frame in enumerate(cycled(frames, settings.steps)):
            t0 = time.perf_counter()
            prediction = predictor.step(frame)
            latencies[i] = time.perf_counter() - t0
            done = i + 1
            if done > settings.warmup and prediction.health.degraded:
                degraded += 1
                for name in prediction.health.degraded:
                    flags[name] = flags.get(name, 0) + 1
            if done == settings.warmup:
                baseline = process_stats()
                baseline["step"] = done
            if done % settings.report_every == 0 or done == settings.steps:
                record = {"step": done, **process_stats(), **_percentiles(latencies[last_report:done])}
                intervals.append(record)
                last_report = done
                if on_report is not None:
                    on_report(record)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - started
    if baseline is None:  # pragma: no cover - warmup < steps is validated
        baseline = intervals[0]
    baseline.setdefault("step", 0)
    after = [r for r in intervals if r["step"] > baseline["step"]] or intervals[-1:]
    end = intervals[-1]
    growth = end["rss_mb"] - baseline["rss_mb"]
    first_lat = _percentiles(latencies[baseline["step"]:after[0]["step"]])
    summary = {
        "steps": settings.steps, "wall_s": round(wall, 2), "steps_per_s": round(settings.steps / wall, 1),
        "frames_cycled": len(frames), "warmup_steps": baseline["step"],
        "rss_start_mb": round(baseline["rss_mb"], 1), "rss_end_mb": round(end["rss_mb"], 1),
        "rss_growth_mb": round(growth, 2), "rss_max_mb": round(max(r["rss_mb"] for r in intervals), 1),
        "fds_start": baseline["fds"], "fds_end": end["fds"],
        "threads_start": baseline["threads"], "threads_end": end["threads"],
        "p50_start_ms": round(first_lat["p50_ms"], 3), "p99_start_ms": round(first_lat["p99_ms"], 3),
        "p50_end_ms": round(end["p50_ms"], 3), "p99_end_ms": round(end["p99_ms"], 3),
        "p50_drift": round(end["p50_ms"] / first_lat["p50_ms"], 3) if first_lat["p50_ms"] > 0 else None,
        "degraded_ticks": degraded, "degraded_flags": flags, "max_rss_growth_mb": settings.max_rss_growth_mb,
    }
    fds_ok = baseline["fds"] is None or end["fds"] is None or end["fds"] <= baseline["fds"]
    summary["flat"] = bool(growth <= settings.max_rss_growth_mb and fds_ok and end["threads"] <= baseline["threads"])
    return {"settings": dataclasses.asdict(settings), "intervals": intervals, "summary": summary}


def format_record(record: dict[str, Any]) -> str:
    fds = "?" if record["fds"] is None else record["fds"]
    return (f"step {record['step']:>7}  rss {record['rss_mb']:8.1f} MiB  fds {fds:>4}  threads {record['threads']:>3}  "
            f"p50 {record['p50_ms']:7.2f} ms  p99 {record['p99_ms']:7.2f} ms")


def format_summary(summary: dict[str, Any]) -> str:
    s = summary
    return (f"{s['steps']} steps in {s['wall_s']} s ({s['steps_per_s']} steps/s); after {s['warmup_steps']} warm-up "
            f"steps RSS {s['rss_start_mb']} -> {s['rss_end_mb']} MiB ({s['rss_growth_mb']:+.2f}, allowed "
            f"{s['max_rss_growth_mb']}), fds {s['fds_start']} -> {s['fds_end']}, threads {s['threads_start']} -> "
            f"{s['threads_end']}, p50 {s['p50_start_ms']} -> {s['p50_end_ms']} ms, p99 {s['p99_start_ms']} -> "
            f"{s['p99_end_ms']} ms; {'flat' if s['flat'] else 'NOT FLAT'}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-soak", description="Run the streaming runtime for many ticks; report "
                                "memory, file descriptors, threads and latency drift.")
    p.add_argument("bundle", help="bundle folder made by plop-export")
    p.add_argument("--data", default=None, help="dataset directory whose first drive log is replayed "
                   "(default: a procedural drive at camera and lidar sizes)")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--engine", default="onnxruntime")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--report-every", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=200, help="steps before the memory baseline")
    p.add_argument("--cycle", type=int, default=40, help="distinct frames replayed in a loop")
    p.add_argument("--max-rss-growth-mb", type=float, default=16.0, help="RSS growth after warm-up allowed")
    p.add_argument("--json", dest="json_out", default=None, help="write the full report here")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """0: memory flat; 1: RSS, descriptors or threads grew; 2: bad arguments or a PlopError."""
    args = build_parser().parse_args(argv)
    try:
        settings = SoakSettings(bundle=args.bundle, data=args.data, steps=args.steps, engine=args.engine,
                                threads=args.threads, report_every=args.report_every, warmup=args.warmup,
                                cycle=args.cycle, max_rss_growth_mb=args.max_rss_growth_mb)
        report = run_soak(settings, progress=not args.no_progress, on_report=lambda r: print(format_record(r), flush=True))
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(report["summary"]))
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["summary"]["flat"] else 1


if __name__ == "__main__":
    sys.exit(main())
