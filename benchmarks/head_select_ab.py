"""What running only the commanded ego head saves: the same graph with all four heads and with one.

    python -m benchmarks.head_select_ab BUNDLE [BUNDLE ...] --data DIR [--calls 200] [--threads 2]
                                        [--engine openvino|onnxruntime] [--json OUT.json]

BUNDLE must hold the one-hot form (exported with ``plop-export --all-heads``, or by a release
before head selection); the script applies :func:`plop_export.head_select.select_ego_head` to it
in memory, checks that both graphs give the same outputs for every command on real feeds (a drive
log), then times them in interleaved calls (all heads, one head, all heads, ...) on the same
feeds and reports the medians and the median of the paired differences, so a slow spell of a
shared machine lands on both sides.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnx

from plop_export.head_select import select_ego_head
from plop_runtime.bundle import load_bundle
from plop_runtime.engines.onnxruntime import session_options
from plop_runtime.tools.replay import load_frames
from plop_runtime.tools.sysinfo import cpu_info, load_average

from .profile_engine import drive_feeds


def _runner(engine: str, model_bytes: bytes, threads: int):
    """A callable feeds -> list of outputs (declared order) for one engine."""
    if engine == "openvino":
        import openvino as ov

        core = ov.Core()
        compiled = core.compile_model(core.read_model(io.BytesIO(model_bytes)), "CPU",
                                      {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                                       "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": "f32"})
        request = compiled.create_infer_request()
        # A tensor can carry several names; prefer the graph output's own (no "/" in it).
        names = [next((n for n in sorted(o.get_names()) if "/" not in n), o.get_any_name()) for o in compiled.outputs]

        def run(feeds):
            result = request.infer(feeds, share_inputs=True)
            return {n: np.array(result[o]) for n, o in zip(names, compiled.outputs)}
        return run
    import onnxruntime as ort

    session = ort.InferenceSession(model_bytes, session_options(threads), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return lambda feeds: dict(zip(names, session.run(None, feeds)))


def compare(bundle_path: str | Path, data: str | Path, engine: str = "openvino", calls: int = 200,
            threads: int = 2) -> dict:
    bundle = load_bundle(bundle_path)
    feeds = drive_feeds(bundle, load_frames(data, count=40))
    plain = onnx.load_from_string(bundle.model_bytes)
    selected, info = select_ego_head(plain)
    if not info.applied:
        raise SystemExit(f"{bundle_path}: {info.reason} (a bundle exported with head selection already? re-export "
                         "it with plop-export --all-heads to compare)")
    run_all, run_one = _runner(engine, bundle.model_bytes, threads), _runner(engine, selected.SerializeToString(), threads)
    worst = {}
    for c in range(info.commands):
        f = dict(feeds, command=np.full_like(feeds["command"], c))
        a, b = run_all(f), run_one(f)
        worst[c] = {n: float(np.max(np.abs(a[n] - b[n]))) for n in a}
    for _ in range(10):
        run_all(feeds), run_one(feeds)
    t_all, t_one = [], []
    for _ in range(calls):
        t = time.perf_counter()
        run_all(feeds)
        t_all.append(time.perf_counter() - t)
        t = time.perf_counter()
        run_one(feeds)
        t_one.append(time.perf_counter() - t)
    t_all, t_one = np.array(t_all) * 1e3, np.array(t_one) * 1e3
    return {"bundle": str(bundle_path), "variant": bundle.variant, "precision": bundle.precision, "engine": engine,
            "threads": threads, "calls": calls, "heads": info.commands, "nodes_per_head": info.nodes_per_head,
            "all_heads_ms": float(np.median(t_all)), "one_head_ms": float(np.median(t_one)),
            "paired_saving_ms": float(np.median(t_all - t_one)),
            "paired_saving_p25_p75_ms": [float(np.percentile(t_all - t_one, q)) for q in (25, 75)],
            "max_abs_difference_by_command": worst, "load_average": load_average()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundles", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--engine", choices=("openvino", "onnxruntime"), default="openvino")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = [compare(b, args.data, args.engine, args.calls, args.threads) for b in args.bundles]
    print(f"{cpu_info().get('model')}, {args.engine}, {args.threads} threads, {args.calls} interleaved calls each\n")
    print("| bundle | all four heads, ms | commanded head only, ms | paired saving, ms (p25-p75) | max output difference |")
    print("|---|---|---|---|---|")
    for r in rows:
        diff = max(v for per in r["max_abs_difference_by_command"].values() for v in per.values())
        lo, hi = r["paired_saving_p25_p75_ms"]
        print(f"| {Path(r['bundle']).name} | {r['all_heads_ms']:.2f} | {r['one_head_ms']:.2f} | "
              f"**{r['paired_saving_ms']:.2f}** ({lo:.2f}-{hi:.2f}) | {diff:.1e} |")
    if args.json:
        args.json.write_text(json.dumps({"command": "python -m benchmarks.head_select_ab " + " ".join(sys.argv[1:]),
                                         "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                         "results": rows}, indent=1))


if __name__ == "__main__":
    main()
