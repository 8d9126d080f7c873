"""Where the engine time goes: ONNX Runtime's profiler and OpenVINO's per-layer counters, by op type.

    python -m benchmarks.profile_engine BUNDLE [BUNDLE ...] --data DIR [--runs 10] [--threads 2]

Feeds are real (the runtime's InputBuilder over a drive log). Prints one Markdown table per bundle
and engine: op type, share of the engine time, ms per inference; then the runtime's own
preprocessing and post-processing split for the same frames.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from plop_runtime.bundle import load_bundle
from plop_runtime.engines.onnxruntime import session_options
from plop_runtime.predictor import Predictor
from plop_runtime.tools.replay import load_frames
from plop_runtime.stream import InputBuilder


def drive_feeds(bundle, frames):
    """The feeds the runtime's InputBuilder makes after pushing ``frames`` (its own copies)."""
    builder = InputBuilder(bundle.config, with_neighbours=bundle.has_neighbours)
    for frame in frames:
        builder.push(frame)
    inputs = builder.build().copy()
    return {k: inputs.feeds[k] for k in bundle.input_names}


def profile_ort(bundle, feeds, runs: int, threads: int) -> dict[str, float]:
    import onnxruntime as ort

    so = session_options(threads, profile_prefix=os.path.join(tempfile.mkdtemp(), "ort"))
    sess = ort.InferenceSession(bundle.model_bytes, so, providers=["CPUExecutionProvider"])
    for _ in range(3):
        sess.run(None, feeds)
    path = sess.end_profiling()  # drop warm-up events
    so2 = so
    sess = ort.InferenceSession(bundle.model_bytes, so2, providers=["CPUExecutionProvider"])
    for _ in range(runs):
        sess.run(None, feeds)
    path = sess.end_profiling()
    by_op: dict[str, float] = collections.defaultdict(float)
    for ev in json.loads(Path(path).read_text()):
        if ev.get("cat") == "Node" and ev.get("name", "").endswith("_kernel_time"):
            by_op[ev["args"].get("op_name", "?")] += ev["dur"] / 1e3 / runs
    return dict(by_op)


def profile_ov(bundle, feeds, runs: int, threads: int) -> dict[str, float]:
    import openvino as ov

    core = ov.Core()
    model = core.read_model(model=bundle.model_bytes, weights=b"") if hasattr(core, "read_model") else None
    compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                                                  "PERF_COUNT": True, "INFERENCE_PRECISION_HINT": "f32"})
    req = compiled.create_infer_request()
    for _ in range(3):
        req.infer(feeds)
    by_type: dict[str, float] = collections.defaultdict(float)
    for _ in range(runs):
        req.infer(feeds)
        for info in req.profiling_info:
            by_type[f"{info.node_type} ({info.exec_type})"] += info.real_time.total_seconds() * 1e3 / runs
    return dict(by_type)


def table(title: str, by_op: dict[str, float]) -> str:
    total = sum(by_op.values()) or 1.0
    rows = sorted(by_op.items(), key=lambda kv: -kv[1])[:12]
    lines = [f"**{title}** (sum of kernel times {total:.1f} ms per inference)", "", "| op | ms | share |", "|---|---|---|"]
    lines += [f"| {op} | {ms:.2f} | {100 * ms / total:.1f} % |" for op, ms in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("bundles", nargs="+")
    p.add_argument("--data", required=True)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    frames = load_frames(args.data, count=40)
    for path in args.bundles:
        bundle = load_bundle(path)
        feeds = drive_feeds(bundle, frames[:25])
        name = f"{bundle.config.name} {bundle.variant} {bundle.precision}"
        print(table(f"{name}, ONNX Runtime", profile_ort(bundle, feeds, args.runs, args.threads)))
        try:
            print(table(f"{name}, OpenVINO", profile_ov(bundle, feeds, args.runs, args.threads)))
        except Exception as exc:  # noqa: BLE001 - a profiling aid: report and go on
            print(f"OpenVINO profiling failed: {exc}\n")
        with Predictor.from_bundle(bundle, threads=args.threads) as pred:
            parts = collections.defaultdict(list)
            for frame in frames:
                h = pred.step(frame).health
                for k in ("preprocess_ms", "engine_ms", "postprocess_ms", "total_ms"):
                    parts[k].append(getattr(h, k))
        med = {k: float(np.median(v[10:])) for k, v in parts.items()}
        print(f"runtime tick (median of {len(frames) - 10}, ORT): preprocess {med['preprocess_ms']:.2f} ms, engine "
              f"{med['engine_ms']:.2f} ms, post-process {med['postprocess_ms']:.2f} ms, total {med['total_ms']:.2f} ms\n")


if __name__ == "__main__":
    main()
