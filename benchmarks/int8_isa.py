"""INT8 recipes measured on this CPU's ISA class: accuracy on every engine, and speed against FP32.

    python -m benchmarks.int8_isa --checkpoint work/small.pt --data work/data --variant no-seg \\
        --json benchmarks/machines/<kind>/int8_recipes.json

Each candidate recipe (:data:`CANDIDATES`, or ``--candidates``) is exported with ``plop-export``'s own
pipeline, verified on every installed engine with the gates recorded rather than enforced, and the
figures the gate reads are tabled per engine: ego / neighbour minADE and confADE loss against the
float model, the followed-trajectory agreement, the worst branch code, the self-check figure. Each
bundle's engine-only latency is timed beside the FP32 bundle's on the same engine, in the same run
(median of ``--runs`` inferences after a warm-up, repeated ``--repeats`` times, the spread given), so
the INT8 speed-up on this ISA is measured, not assumed. What the export's recipe search does per ISA
class (``plop_export.quantize.SEARCH``) is decided from these tables (benchmarks/RECIPES.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# name -> plop-export options (beside --int8 --calib DATA)
CANDIDATES: dict[str, dict] = {
    "minmax": {},
    "reduce-range": {"reduce_range": True},
    "u8-weights": {"weight_type": "quint8"},
    "reduce-range-percentile": {"reduce_range": True, "calib_method": "percentile"},
    "reduce-range-float-heads": {"reduce_range": True, "heads": "float-all"},
    "u8-weights-float-heads": {"weight_type": "quint8", "heads": "float-all"},
    "reduce-range-float-heads-bev": {"reduce_range": True, "heads": "float-all", "float_layers": ("bev_encoder.",)},
    "reduce-range-image-float": {"reduce_range": True, "float_layers": ("image_encoder.",)},
    "reduce-range-bev-float": {"reduce_range": True, "float_layers": ("bev_encoder.",)},
}
GATED = ("ego_minADE", "ego_confADE", "nbr_minADE", "nbr_confADE")


def _time(bundle_path: Path, engine: str, runs: int, repeats: int) -> dict:
    from plop_runtime.bundle import load_bundle
    from plop_runtime.engines import create_runner
    from plop_runtime.engines.auto import trial_feeds

    bundle = load_bundle(bundle_path)
    feeds = trial_feeds(bundle)
    medians = []
    with create_runner(engine, bundle, threads=2) as runner:
        for _ in range(3):
            runner.infer(feeds, check=False)
        for _ in range(repeats):
            times = []
            for _ in range(runs):
                runner.infer(feeds, check=False)
                times.append(runner.last_inference_time())
            medians.append(1e3 * float(np.median(times)))
        kernels = runner.kernel_report(feeds)
    return {"ms": round(float(np.median(medians)), 3), "ms_spread": [round(min(medians), 3), round(max(medians), 3)],
            "kernels": {k: kernels.get(k) for k in ("isa", "conv_layers", "conv_integer", "conv_primitives")}
            if kernels else None}


def _figures(manifest: dict, engine: str) -> dict:
    per = manifest["reports"]["verification"].get("per_engine", {}).get(engine) or {}
    acc = per.get("accuracy") or manifest["reports"].get("accuracy", {})
    losses = {m: acc.get("relative_loss", {}).get(m) for m in GATED}
    branches = per.get("branches", {})
    worst = max(branches.items(), key=lambda kv: kv[1].get("max_rel_error", 0), default=(None, {}))
    checks = [c for c in manifest["reports"]["verification"]["checks"] if c["engine"] == engine]
    agreement = acc.get("top_mode_agreement", {})
    return {"loss": losses, "torch": acc.get("torch"), "engine": acc.get("onnx"),
            "agreement": {k: agreement.get(k) for k in ("ego_top_mode_agreement", "nbr_top_mode_agreement")},
            "worst_branch": {"name": worst[0], **{k: worst[1].get(k) for k in ("max_rel_error", "mean_rel_error",
                                                                                "min_cosine")}},
            "failed": [f"{c['check']} {c['item']}: {c['detail']}"[:200] for c in checks if not c["passed"]],
            "self_check": (manifest.get("self_check", {}).get("verified", {}) or {})}


def run(checkpoint: str, data: str, variant: str, candidates: list[str], runs: int, repeats: int,
        json_path: Path | None = None) -> dict:
    from plop_export.pipeline import export_bundle
    from plop_export.verify import installed_engines
    from plop_runtime.cpu import cpu_isa, cpu_model

    engines = installed_engines()
    out = {"command": " ".join(sys.argv), "cpu": cpu_model(), "isa": cpu_isa(), "variant": variant,
           "checkpoint": checkpoint, "engines": list(engines), "candidates": {}}
    with tempfile.TemporaryDirectory(prefix="int8-isa-") as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        fp32 = export_bundle(checkpoint, tmp / "fp32", variant=variant, eval_data=data, progress=False,
                             report_only=("accuracy", "branches", "sensitivity"))
        out["fp32"] = {e: _time(fp32, e, runs, repeats) for e in engines}
        out["fp32"]["export_s"] = round(time.perf_counter() - start, 1)
        for name in candidates:
            options = CANDIDATES[name]
            start = time.perf_counter()
            # the recipe as named: the export's own search would replace it by its ISA class's first choice
            path = export_bundle(checkpoint, tmp / name, variant=variant, precision="int8", calib_data=data,
                                 eval_data=data, progress=False, report_only=("accuracy", "branches", "sensitivity"),
                                 recipe_search=False, **options)
            manifest = json.loads((path / "plop.json").read_text())
            q = manifest["quantization"]
            for key, value in options.items():
                shipped = q.get(key) if key != "heads" else q["heads"]["policy"]
                if (list(value) if isinstance(value, tuple) else value) != shipped:
                    raise RuntimeError(f"candidate {name}: the bundle was quantised with {key}={shipped!r}, not {value!r}")
            entry = {"options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
                     "export_s": round(time.perf_counter() - start, 1)}
            for engine in engines:
                entry[engine] = _figures(manifest, engine) | {"speed": _time(path, engine, runs, repeats)}
                entry[engine]["speedup_vs_fp32"] = round(out["fp32"][engine]["ms"] / entry[engine]["speed"]["ms"], 2)
            out["candidates"][name] = entry
            print(table({**out, "candidates": {name: entry}}), flush=True)
            if json_path is not None:  # after every candidate: a long run that stops keeps what it measured
                json_path.parent.mkdir(parents=True, exist_ok=True)
                json_path.write_text(json.dumps(out, indent=1) + "\n")
    return out


def table(result: dict) -> str:
    rows = ["| recipe | engine | ego minADE | ego confADE | nbr minADE | nbr confADE | ego agree | worst branch | "
            "ms (FP32 ms) | x FP32 | failed |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, entry in result["candidates"].items():
        for engine in result["engines"]:
            e = entry[engine]
            loss = e["loss"]
            pct = [("-" if loss.get(m) is None else f"{100 * loss[m]:+.2f} %") for m in GATED]
            wb = e["worst_branch"]
            rows.append(f"| {name} | {engine} | {' | '.join(pct)} | {e['agreement'].get('ego_top_mode_agreement')} | "
                        f"{wb['name']} {wb.get('max_rel_error') or 0:.3f} | {e['speed']['ms']:.2f} "
                        f"({result['fp32'][engine]['ms']:.2f}) | {e['speedup_vs_fp32']} | {len(e['failed'])} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.int8_isa", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--variant", default="no-seg")
    p.add_argument("--candidates", default=",".join(CANDIDATES))
    p.add_argument("--runs", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    names = [c.strip() for c in args.candidates.split(",") if c.strip()]
    unknown = [c for c in names if c not in CANDIDATES]
    if unknown:
        p.error(f"unknown candidates {unknown}; choose from {list(CANDIDATES)}")
    result = run(args.checkpoint, args.data, args.variant, names, args.runs, args.repeats, Path(args.json))
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
