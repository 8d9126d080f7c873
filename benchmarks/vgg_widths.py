"""The paper architecture at reduced widths (issue 23 item 3): can a VGG16-family model meet its 10 Hz deadline
on 2 cores (p99 <= 50 ms end to end on Zen 4)?

For each ratio (default 0, 0.25, 0.5, 0.75) a paper-preset model is built with the channel widths
``plop-compress --ratio R`` gives the image encoder, its code and the segmentation decoder
(:func:`plop_deploy.compress.channels.narrower_config`), and the 3-D BEV encoder's widths and code channels
cut by the same rule (:func:`family_config`); ratio 0 is the paper VGG16 itself, the reference of the
same run. Each is exported with random weights (a dense graph's speed does not depend on its weights) as
INT8 bundles with the default recipe (static QDQ, u8 activations, per-channel s8 weights; calibrated on a
few real samples), then timed by plop-bench (ONNX Runtime and OpenVINO, 2 threads on pinned cores, end to
end and engine only, the kernels that ran, the roofline at the measured clock).

Accuracy is not measured, and cannot be here: the unpruned paper VGG16 it would be compared with (within
5 %, overall and per situation stratum) can only be trained on a GPU, and plop-compress prunes the image
path only (the BEV encoder's narrower widths have no pruned weights to start from). These rows are speed.

    python -m benchmarks.vgg_widths --data WORK/paper/data --work WORK/vgg-widths \\
        [--ratios 0 0.25 0.5 0.75] [--variants no-seg ego-only] [--image-only] [--export-only] \\
        [--engines onnxruntime,openvino] [--threads 2] [--cores 0,1] [--duration 6] [--warmup 3] [--repeats 3] \\
        [--json benchmarks/machines/<this machine>/vgg_widths.json]

Export runs on whatever cores the process has; the timed phase wants 2 quiet ones. The JSON is a plop-bench
report plus ``family`` (each bundle's ratio and widths), ``command`` and ``about``; RESULTS.md tables it in
the machine's section (:func:`family_table`, by ``benchmarks/write_results.py``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from plop_runtime.config import PLOPConfig

from . import cpu_kind, targets

PAPER = PLOPConfig.preset("paper")
RATIOS = (0.0, 0.25, 0.5, 0.75)
VARIANTS = ("no-seg", "ego-only")
ABOUT = ("Random weights (speed does not depend on them); accuracy is not measured: the unpruned paper VGG16 it "
         "would be held to (within 5 %, per situation stratum too) trains on a GPU only, and plop-compress prunes "
         "the image path only (the narrower BEV encoder has no pruned weights to start from).")


def family_config(ratio: float, base: PLOPConfig = PAPER, bev: bool = True) -> PLOPConfig:
    """``base`` at the widths ``plop-compress --ratio ratio`` gives its image encoder, image code and
    segmentation decoder; with ``bev``, the BEV encoder's widths and code channels cut by the same rule."""
    from plop_deploy.compress.channels import narrower_config, shrink_width

    cfg = narrower_config(base, ratio)
    if bev:
        cfg = cfg.replace(bev_widths=tuple(shrink_width(w, ratio) for w in base.bev_widths),
                          bev_code_channels=shrink_width(base.bev_code_channels, ratio))
    return cfg.replace(name=f"{base.name}-w{round(100 * (1 - ratio))}{'' if bev else '-image-only'}")


def bundle_name(ratio: float, variant: str, bev: bool = True) -> str:
    """The bundle folder of one ratio and variant, e.g. ``vgg16-p50-no-seg``."""
    return f"vgg16-p{round(100 * ratio)}{'' if bev else '-image'}-{variant}"


def widths(cfg: PLOPConfig) -> dict[str, Any]:
    """The channel widths a family member differs by (what its table row and the report record)."""
    return {"image_widths": list(cfg.image_widths), "image_code_channels": cfg.image_code_channels,
            "seg_widths": list(cfg.seg_widths), "bev_widths": list(cfg.bev_widths),
            "bev_code_channels": cfg.bev_code_channels}


def export_family(data, work: Path, ratios=RATIOS, variants=VARIANTS, bev: bool = True,
                  base: PLOPConfig = PAPER) -> dict[str, dict]:
    """Export every (ratio, variant) bundle not yet in ``work``, calibrated on ``data`` (a dataset folder or a
    SampleSource); returns {bundle folder: its name, ratio, variant and widths}."""
    from .backbones import export

    family = {}
    for ratio in ratios:
        cfg = family_config(ratio, base, bev)
        for variant in variants:
            name = bundle_name(ratio, variant, bev)
            out = work / name
            t0 = time.perf_counter()
            if not (out / "plop.json").is_file():
                export(cfg, data, out, variant)
                print(f"{name}: exported in {time.perf_counter() - t0:.0f} s", flush=True)
            family[str(out)] = {"name": name, "ratio": ratio, "variant": variant, "bev_narrowed": bev, **widths(cfg)}
    return family


def bench_family(family: dict[str, dict], data: str | None, engines=("onnxruntime", "openvino"), threads: int = 2,
                 cores: tuple[int, ...] | None = (0, 1), duration: float = 6.0, warmup: float = 3.0,
                 repeats: int = 3, progress: bool = True) -> dict[str, Any]:
    """plop-bench over the family's bundles (:func:`plop_runtime.tools.bench.run_bench`); the report with
    ``family`` added, keyed by bundle folder name."""
    from plop_runtime.tools.bench import BenchSettings, run_bench

    settings = BenchSettings(bundles=tuple(family), engines=tuple(engines), threads=threads, cores=cores, data=data,
                             duration=duration, warmup=warmup, repeats=repeats)
    report = run_bench(settings, progress=progress)
    report["family"] = {Path(folder).name: entry for folder, entry in family.items()}
    report["about"] = ABOUT
    return report


def family_cases(report: dict[str, Any]) -> list[tuple[str, dict]]:
    """(bundle name, case) of every measured bundle case of a vgg_widths report."""
    return [(Path(r["bundle"]).name, r) for r in report.get("results", [])
            if "end_to_end" in r and not r["engine"].startswith("torch")]


def _goal(report: dict[str, Any]) -> float:
    """The p99 goal of the report's ISA, else the one issue 23 set for Zen 4 (the 10 Hz deadline with room)."""
    own = targets.for_isa(cpu_kind.isa(report["machine"]["cpu"]))
    return (own.family_p99_ms if own and own.family_p99_ms else targets.TARGETS["avx512_vnni"].family_p99_ms)


def family_table(report: dict[str, Any]) -> str:
    """G multiply-adds, e2e FPS, engine ms, p50 / p99, kernels, roofline at the clock, p99 against the goal."""
    goal = _goal(report)
    capped = cpu_kind.is_capped(report)
    meta = report.get("family") or {}
    rows = [f"| bundle | image encoder widths | BEV widths | G multiply-adds | engine | e2e FPS (spread) | engine ms "
            f"(p50) | e2e p50 / p99 ms | convolution kernels (integer / all) | roofline (clock) | p99 <= {goal:.0f} ms |",
            "|---|---|---|---:|---|---|---:|---|---|---|---|"]
    for name, r in family_cases(report):
        m = meta.get(name, {})
        e2e, eng = r["end_to_end"], r.get("engine_only") or {}
        k = r.get("kernels") if isinstance(r.get("kernels"), dict) else {}
        prims = ", ".join(f"{p} x{n}" for p, n in (k.get("conv_primitives") or {}).items()) or "-"
        conv = f" ({k['conv_integer']}/{k['conv_layers']})" if k.get("conv_layers") is not None else ""
        roof = r.get("roofline") or {}
        frac = (f"{100 * roof['fraction']:.1f} % {roof['kind']} at {roof['clock_ghz']:.2f} GHz "
                f"{'measured' if str(roof.get('clock_source', '')).startswith('measured') else 'nominal'}"
                if roof.get("fraction") is not None else "-")
        p99 = e2e.get("p99_ms")
        ok = "-" if p99 is None else ("estimate" if capped else ("yes" if p99 <= goal else "no"))
        spread = f" ({e2e['fps_min']:.1f}-{e2e['fps_max']:.1f})" if "fps_min" in e2e else ""
        rows.append(f"| {name} (ratio {m.get('ratio', '?')}) | {'-'.join(map(str, m.get('image_widths', [])))} | "
                    f"{'-'.join(map(str, m.get('bev_widths', [])))} | {(r.get('macs') or 0) / 1e9:.3g} | {r['engine']} | "
                    f"{e2e['fps']:.1f}{spread} | {eng.get('p50_ms', float('nan')):.2f} | "
                    f"{e2e.get('p50_ms', float('nan')):.1f} / {p99 if p99 is None else f'{p99:.1f}'} | {prims}{conv} | "
                    f"{frac} | {ok} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset folder: 224x400 samples (calibration) and drive logs (replay)")
    p.add_argument("--work", required=True, help="where the bundles go")
    p.add_argument("--ratios", type=float, nargs="+", default=list(RATIOS))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=("no-seg", "ego-only", "full"))
    p.add_argument("--image-only", action="store_true", help="keep the BEV encoder's widths (narrow the image path only)")
    p.add_argument("--export-only", action="store_true", help="stop once the bundles are exported (time them later)")
    p.add_argument("--engines", default="onnxruntime,openvino")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cores", default="0,1", help="CPU ids to pin to, e.g. 0,1 ('' leaves the affinity alone)")
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=None, help="the report (default: this machine's folder, vgg_widths.json)")
    p.add_argument("--markdown", default=None, help="also write the table here")
    args = p.parse_args(argv)
    import json

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    family = export_family(args.data, work, args.ratios, args.variants, bev=not args.image_only)
    if args.export_only:
        print(f"bundles ready in {work} (--export-only)")
        return
    cores = tuple(int(c) for c in args.cores.split(",") if c.strip()) or None
    report = bench_family(family, args.data, tuple(e for e in args.engines.split(",") if e), args.threads, cores,
                          args.duration, args.warmup, args.repeats)
    report["command"] = "python -m benchmarks.vgg_widths " + shlex.join(sys.argv[1:] if argv is None else argv)
    out = Path(args.json) if args.json else cpu_kind.folder() / "vgg_widths.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    table = family_table(report)
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    print(table)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
