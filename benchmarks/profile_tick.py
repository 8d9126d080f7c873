"""Where a tick's pre- and post-processing go, each step against the form it replaced.

    python -m benchmarks.profile_tick [--data DIR] [--config paper] [--reps 60] [--gaps 5,18,90]
    python -m benchmarks.profile_tick --in-loop BUNDLE [--engine openvino] [--data DIR]

On real frames (a drive log, or the procedural drive without --data), in one process with the
implementations interleaved (same load for both): the newest sweep reduced to cells
(``frame_cells``), the 20-frame re-binning (``render_stack``), the camera resize (both
``image_resize`` settings) and normalise, a whole ``InputBuilder.push + build`` (each resize
setting, back to back and after idle gaps), and the post-processing (output checks, ranking and sampling of
the ego and 10 neighbours on engine-shaped outputs). "NumPy form" rows run what an install
without a C compiler runs (``plop_runtime.tick_loops``). The previous implementations are the
references in :mod:`benchmarks.tick_reference` (the tests prove the outputs bit-identical to them). Prints median and minimum ms of each, the cores and the load average.
``--in-loop BUNDLE`` times each step inside ``Predictor.step`` instead, with the bundle's engine
running between the ticks as in ``plop-bench``'s end-to-end loop.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

import numpy as np

from . import tick_reference as reference


def _time(fn, reps: int, gap_s: float = 0.0) -> tuple[float, float]:
    """Median and minimum ms of ``fn``; with ``gap_s``, each call follows an idle (untimed) sleep."""
    t = []
    for _ in range(reps):
        if gap_s:
            time.sleep(gap_s)
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t)), 1e3 * float(min(t))


@contextlib.contextmanager
def numpy_forms():
    """Run the tick's NumPy forms (what an install without a C compiler runs) inside the block."""
    from plop_runtime import tick_loops

    compiled, tick_loops.compiled = tick_loops.compiled, None
    try:
        yield
    finally:
        tick_loops.compiled = compiled


def in_loop(args: argparse.Namespace) -> None:
    """Each step's median ms inside Predictor.step, the engine running between the ticks.

    Back to back a tick finds its code and data in cache; in the timed loop the engine (or, in a car,
    the wait for the next frame) comes between, and every step runs colder. The steps are timed by
    wrapping the functions Predictor.step calls (about a microsecond each): three passes over the
    drive, reset between them as plop-bench does, the first 40 ticks of the whole run dropped.
    """
    import collections

    from plop_runtime import outputs, predictor, stream
    from plop_runtime.health import HealthReport
    from plop_runtime.tools.replay import load_frames, procedural_drive

    timings: dict[str, list[float]] = collections.defaultdict(list)

    def timed(owner, name: str, static: bool = False) -> None:
        fn = getattr(owner, name)

        def wrapper(*a, **k):
            return _timed_call(timings, name, fn, *a, **k)
        setattr(owner, name, staticmethod(wrapper) if static else wrapper)

    for name in ("checked_frame", "clean_detections", "frame_cells", "resize_image", "normalise_image", "render_stack",
                 "encode_ego_past", "encode_nbr_past", "select_neighbours"):
        timed(stream, name)
    timed(stream.TrackFrame, "from_detections", static=True)
    timed(predictor, "check_outputs")
    timed(predictor, "seg_classes")
    timed(outputs.OutputDecoder, "agents")
    build = HealthReport.build.__func__
    HealthReport.build = classmethod(lambda cls, *a, **k: _timed_call(timings, "HealthReport.build", build, cls, *a, **k))
    frames = load_frames(args.data, count=200) if args.data else procedural_drive(200)
    totals: dict[str, list[float]] = collections.defaultdict(list)
    load = os.getloadavg()[0]
    with predictor.Predictor.from_bundle(args.in_loop, engine=args.engine, threads=2) as pred:
        for _ in range(3):
            pred.reset()
            for frame in frames:
                health = pred.step(frame).health
                for key in ("preprocess_ms", "engine_ms", "postprocess_ms"):
                    totals[key].append(getattr(health, key))
    skip = 40
    print(f"{args.in_loop}, engine {args.engine}, {len(frames)} frames x 3 from {args.data or 'procedural drive'}; "
          f"{len(os.sched_getaffinity(0))} cores; load average before {load:.2f}, after {os.getloadavg()[0]:.2f}")
    print("| in the loop | median ms |\n|---|---|")
    for key, values in totals.items():
        print(f"| {key} (health report) | {np.median(values[skip:]):.3f} |")
    for name, values in sorted(timings.items(), key=lambda kv: -np.median(kv[1][skip:])):
        print(f"| {name} | {1e3 * np.median(values[skip:]):.3f} |")


def _timed_call(timings, name, fn, *a, **k):
    t0 = time.perf_counter()
    try:
        return fn(*a, **k)
    finally:
        timings[name].append(time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", default=None)
    p.add_argument("--config", default="paper")
    p.add_argument("--reps", type=int, default=60)
    p.add_argument("--gaps", default="5,18,90", help="ms of idle time before each tick for the 'after a gap' rows "
                                                     "(an engine call takes 15-25 ms; a 10 Hz loop waits about 90)")
    p.add_argument("--in-loop", metavar="BUNDLE", default=None,
                   help="instead: time each step inside Predictor.step over the drive, with BUNDLE's real engine "
                        "between the ticks (as plop-bench's end-to-end loop runs them)")
    p.add_argument("--engine", default="openvino", help="engine of --in-loop")
    args = p.parse_args()
    if args.in_loop:
        in_loop(args)
        return
    import cv2

    from plop_runtime import bev
    from plop_runtime.config import PLOPConfig
    from plop_runtime.image import normalise_image, resize_image
    from plop_runtime.outputs import OutputDecoder, check_outputs
    from plop_runtime.tools.replay import load_frames, procedural_drive
    from plop_runtime.stream import InputBuilder

    cfg = PLOPConfig.preset(args.config)
    frames = load_frames(args.data, count=60) if args.data else procedural_drive(60)
    builder = InputBuilder(cfg)
    for f in frames[:cfg.bev_frames + 1]:
        builder.push(f)
    cells = builder._cells.by_tick()
    tick = builder.tick
    history = [cells.get(tick - cfg.bev_frames + 1 + k) for k in range(cfg.bev_frames)]
    pose = history[-1][1]
    frame = frames[cfg.bev_frames]
    out = np.zeros(cfg.bev_shape, np.float32)
    rows = []
    load = os.getloadavg()[0]
    for _ in range(2):  # interleave the pairs twice
        rows.append(("frame_cells, previous", _time(lambda: reference.frame_cells(frame.lidar, frame.detections, cfg), args.reps)))
        rows.append(("frame_cells, now", _time(lambda: bev.frame_cells(frame.lidar, frame.detections, cfg), args.reps)))
        with numpy_forms():
            rows.append(("frame_cells, now, NumPy form", _time(lambda: bev.frame_cells(frame.lidar, frame.detections, cfg), args.reps)))
        rows.append(("render_stack (20 frames), previous", _time(lambda: reference.render_stack(history, pose, cfg), args.reps)))
        rows.append(("render_stack (20 frames), now", _time(lambda: bev.render_stack(history, pose, cfg, out), args.reps)))
        with numpy_forms():
            rows.append(("render_stack (20 frames), now, NumPy form", _time(lambda: bev.render_stack(history, pose, cfg, out), args.reps)))
    resized = resize_image(frame.image, cfg)
    buf = np.empty((3,) + cfg.image_size, np.float32)
    area, linear = cfg.replace(image_resize="area"), cfg.replace(image_resize="linear")
    rows.append(("resize_image, image_resize='area'", _time(lambda: resize_image(frame.image, area), args.reps)))
    rows.append(("resize_image, image_resize='linear'", _time(lambda: resize_image(frame.image, linear), args.reps)))
    rows.append(("normalise_image, previous (float32 arithmetic)", _time(lambda: reference.normalise(resized, cfg, out=buf), args.reps)))
    rows.append(("normalise_image, now (lookup tables)", _time(lambda: normalise_image(resized, cfg, out=buf), args.reps)))
    with numpy_forms():
        rows.append(("normalise_image, now, NumPy form (cv2.split + cv2.LUT)", _time(lambda: normalise_image(resized, cfg, out=buf), args.reps)))
    rest = frames[cfg.bev_frames + 1:]

    def push_build(config):
        b = InputBuilder(config)
        k = {"i": len(rest)}

        def tick():
            if k["i"] >= len(rest):
                b.reset()
                for f in frames[:config.bev_frames + 1]:
                    b.push(f)
                k["i"] = 0
            b.push(rest[k["i"]])
            b.build()
            k["i"] += 1
        return tick

    for name, config in (("area", area), ("linear", linear)):
        rows.append((f"InputBuilder.push + build, image_resize='{name}'", _time(push_build(config), min(args.reps, 200))))
        with numpy_forms():
            rows.append((f"InputBuilder.push + build, image_resize='{name}', NumPy forms",
                         _time(push_build(config), min(args.reps, 200))))
    # Back to back, each tick finds the last one's code and data in cache; in a real loop an engine
    # call or the wait for the next frame comes between, and the tick starts colder.
    for gap in (float(g) for g in args.gaps.split(",") if g.strip()):
        rows.append((f"InputBuilder.push + build, image_resize='linear', after an idle {gap:g} ms gap",
                     _time(push_build(linear), min(args.reps, 100), gap / 1e3)))
    rng = np.random.default_rng(0)
    k, d, t, n = cfg.num_modes, cfg.degree, cfg.horizon, cfg.max_neighbours
    logits = rng.normal(size=(1 + n, k))
    raw = {"coef": rng.normal(size=(1 + n, k, 2, d)).astype(np.float32),
           "sigma": rng.uniform(0.1, 3.0, (1 + n, k, 2, t)).astype(np.float32),
           "pi": (np.exp(logits) / np.exp(logits).sum(1, keepdims=True)).astype(np.float32)}
    decoder = OutputDecoder(cfg.horizon, cfg.dt, cfg.degree)
    origins = rng.normal(size=(1 + n, 2))
    names = ["ego"] + [str(i) for i in range(n)]

    def post():
        check_outputs(raw["coef"][:1], raw["sigma"][:1], raw["pi"][:1])
        check_outputs(raw["coef"][1:], raw["sigma"][1:], raw["pi"][1:])
        decoder.agents(raw["coef"], raw["sigma"], raw["pi"], origins, names)
    rows.append((f"post: output checks, rank and sample ego + {n} neighbours", _time(post, args.reps)))
    with numpy_forms():
        rows.append((f"post: output checks, rank and sample ego + {n} neighbours, NumPy forms", _time(post, args.reps)))
    cells_n = [len(h[0]) for h in history if h]
    print(f"config {cfg.name}, frames from {args.data or 'procedural drive'}: sweep {len(frame.lidar)} points, "
          f"image {frame.image.shape}, {int(np.mean(cells_n))} cells per frame; {len(os.sched_getaffinity(0))} cores, "
          f"OpenCV threads {cv2.getNumThreads()}; load average before {load:.2f}, "
          f"after {os.getloadavg()[0]:.2f}")
    print("| step | median ms | min ms |\n|---|---|---|")
    for name, (med, mn) in rows:
        print(f"| {name} | {med:.2f} | {mn:.2f} |")


if __name__ == "__main__":
    main()
