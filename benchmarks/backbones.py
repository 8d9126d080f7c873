"""Choose the lighter image backbones' widths by measured INT8 engine speed (issue 11).

For each candidate image encoder at the paper's geometry (224 x 400 camera, paper BEV, tracks and
heads), a randomly initialised model is exported as a no-seg static-INT8 bundle (quint8 activations,
calibrated on a few real samples), then timed engine-only at batch 1 with 10 neighbours on
ONNX Runtime and OpenVINO with 2 threads (median of interleaved windows). Weights do not change the
speed of a dense graph, so random weights suffice for this choice.

    python -m benchmarks.backbones --data work/paper/data --out work/backbones [--only NAME ...]

Export runs on whatever cores the process has (pin it to one under the CPU lock); the timing phase
needs 2 free cores. Writes OUT/backbones.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from pathlib import Path

import numpy as np

from plop_runtime.config import PLOPConfig

PAPER = PLOPConfig.preset("paper")

# name -> config changes on the paper preset (the image encoder only).
CANDIDATES: dict[str, dict] = {
    "vgg16": {},
    "resnet18": dict(image_backbone="resnet18", image_widths=(64, 64, 128, 256, 512), image_depths=(1, 2, 2, 2, 2)),
    "resnet18-w0.5": dict(image_backbone="resnet18", image_widths=(32, 32, 64, 128, 256), image_depths=(1, 2, 2, 2, 2)),
    "resnet10-w0.5": dict(image_backbone="resnet18", image_widths=(32, 32, 64, 128, 256), image_depths=(1, 1, 1, 1, 1)),
    "mobilenetv2": dict(image_backbone="mobilenetv2", image_widths=(16, 24, 32, 96, 320), image_depths=(2, 2, 3, 7, 4),
                        image_expansion=6),
    "mobilenetv2-lite": dict(image_backbone="mobilenetv2", image_widths=(16, 24, 32, 64, 128),
                             image_depths=(1, 2, 2, 3, 2), image_expansion=4),
}


def candidate_config(name: str) -> PLOPConfig:
    return PAPER.replace(name=f"bench-{name}", **CANDIDATES[name])


def macs(config: PLOPConfig, variant: str = "no-seg") -> int:
    """Multiply-adds of one forward of the pruned graph at batch 1, N = max_neighbours."""
    import torch

    from plop_deploy.model import PLOP
    from plop_export.prune import prune

    torch.manual_seed(0)
    report = prune(PLOP(config), variant).report
    return report.flops_after // 2


def export(config: PLOPConfig, data, out: Path, variant: str = "no-seg") -> Path:
    """A random-weight model of ``config`` as a static INT8 bundle (the default recipe), calibrated on ``data``
    (a dataset folder or a SampleSource), its accuracy gate relaxed (speed only)."""
    import torch

    from plop_deploy.model import PLOP
    from plop_export.pipeline import export_bundle

    torch.manual_seed(0)
    model = PLOP(config).eval()
    data = str(data) if isinstance(data, (str, Path)) else data
    return export_bundle(model, out, variant=variant, precision="int8", recipe="static-qdq", calib_data=data,
                         calib_samples=16, eval_data=data, eval_samples=8, max_accuracy_loss=1000.0,
                         min_top_mode_agreement=0.0, progress=False)


def time_engines(bundle_dir: Path, engines: tuple[str, ...] = ("onnxruntime", "openvino"), threads: int = 2,
                 windows: int = 3, window_s: float = 3.0) -> dict[str, dict]:
    """Engine-only latency (ms) per engine: median over interleaved windows of the per-window median."""
    from plop_runtime.bundle import load_bundle
    from plop_runtime.engines import create_runner

    bundle = load_bundle(bundle_dir)
    cfg = bundle.config
    rng = np.random.default_rng(0)
    n = cfg.max_neighbours
    all_feeds = {
        "image": rng.standard_normal((1, 3, cfg.image_height, cfg.image_width), dtype=np.float32),
        "bev": rng.random((1, *cfg.bev_shape), dtype=np.float32),
        "ego_past": np.cumsum(rng.standard_normal((1, cfg.ego_past, 2), dtype=np.float32), 1),
        "command": np.zeros((1,), np.int64),
        "nbr_past": rng.standard_normal((1, n, cfg.nbr_past, 2), dtype=np.float32),
        "nbr_mask": np.ones((1, n), np.float32),
    }
    feeds = {k: all_feeds[k] for k in bundle.input_names}
    runners = {}
    for name in engines:
        runner = create_runner(name, bundle, threads=threads)
        runner.activate()
        for _ in range(5):
            runner.infer(feeds)
        runners[name] = runner
    per: dict[str, list[float]] = {name: [] for name in engines}
    for _ in range(windows):
        for name, runner in runners.items():
            lat = []
            end = time.perf_counter() + window_s
            while time.perf_counter() < end:
                t0 = time.perf_counter()
                runner.infer(feeds)
                lat.append(1e3 * (time.perf_counter() - t0))
            per[name].append(statistics.median(lat))
    for runner in runners.values():
        runner.deactivate()
    return {name: {"ms": round(statistics.median(v), 2), "windows_ms": [round(x, 2) for x in v]}
            for name, v in per.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset folder with 224x400 samples (calibration)")
    p.add_argument("--out", required=True)
    p.add_argument("--only", nargs="*", default=None, help=f"candidates, from {list(CANDIDATES)}")
    p.add_argument("--phase", choices=("export", "time", "both"), default="both")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "backbones.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for name in args.only or list(CANDIDATES):
        cfg = candidate_config(name)
        bundle = out / name
        entry = results.setdefault(name, {})
        entry["config"] = CANDIDATES[name]
        if args.phase in ("export", "both"):
            t0 = time.perf_counter()
            entry["gmacs_noseg"] = round(macs(cfg) / 1e9, 3)
            entry["gmacs_full"] = round(macs(cfg, "full") / 1e9, 3)
            if not (bundle / "plop.json").is_file():
                export(cfg, Path(args.data), bundle)
            print(f"{name}: exported in {time.perf_counter() - t0:.0f} s, {entry['gmacs_noseg']} GMAC no-seg", flush=True)
        if args.phase in ("time", "both"):
            entry["engine_ms"] = time_engines(bundle)
            print(f"{name}: {entry['engine_ms']}", flush=True)
        results_path.write_text(json.dumps(results, indent=2) + "\n")
    print("| backbone | GMAC no-seg | GMAC full | ORT INT8 ms | OpenVINO INT8 ms |")
    print("|---|---:|---:|---:|---:|")
    for name, e in results.items():
        ms = e.get("engine_ms", {})
        print(f"| {name} | {e.get('gmacs_noseg', '')} | {e.get('gmacs_full', '')} | "
              f"{ms.get('onnxruntime', {}).get('ms', '')} | {ms.get('openvino', {}).get('ms', '')} |")


if __name__ == "__main__":
    main()
