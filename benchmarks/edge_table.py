"""The edge speed/accuracy table (issue 11): benchmarks/EDGE.md and benchmarks/edge.png.

Reads what `make edge` and the measurement commands of EDGE.md wrote under WORK/edge (plop-eval test
reports eval-*.json, the engine timings engine_1thread.json) and WORK/backbones/backbones.json
(benchmarks/backbones.py):

    python benchmarks/edge_table.py --work work
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _accuracy(report: dict | None, k: int = 12) -> dict[str, float]:
    if report is None:
        return {}
    m = report["metrics"]
    return {"ego_minADE": m["ego"]["model"][f"minADE_{k}"], "ego_confADE": m["ego"]["model"]["confADE"],
            "nbr_minADE": m["nbr"]["model"][f"minADE_{k}"], "ego_cv": m["ego"]["cv"]["minADE_1"],
            "nbr_cv": m["nbr"]["cv"]["minADE_1"]}


def _noseg_gmacs(checkpoint: Path) -> float | None:
    """Multiply-adds of the no-seg graph of a checkpoint's config (batch 1, N = max_neighbours)."""
    if not checkpoint.is_file():
        return None
    import torch

    from plop_deploy.checkpoint import read_checkpoint_config
    from plop_deploy.model import PLOP
    from plop_export.prune import prune

    torch.manual_seed(0)
    return prune(PLOP(read_checkpoint_config(checkpoint)), "no-seg").report.flops_after / 2e9


def _f(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def build(work: Path) -> tuple[str, list[dict]]:
    """The table rows: engine-only INT8 latency at 1 thread (engine_1thread.json) and test-split accuracy."""
    edge = work / "edge"
    timing = _load(edge / "engine_1thread.json") or {}
    backbones = _load(work / "backbones" / "backbones.json") or {}
    rows: list[dict] = []

    def add(name: str, bundle: str, eval_name: str | None, note: str, gmacs: float | None) -> None:
        ms = timing.get(bundle, {})
        acc = _accuracy(_load(edge / f"eval-{eval_name}.json")) if eval_name else {}
        rows.append({"name": name, "note": note, "gmacs": gmacs, "ort_ms": ms.get("onnxruntime", {}).get("ms"),
                     "ov_ms": ms.get("openvino", {}).get("ms"), **acc})

    for cand, label in (("vgg16", "paper (VGG16)"), ("resnet18", "ResNet-18"), ("resnet18-w0.5", "ResNet-18 x0.5"),
                        ("mobilenetv2", "MobileNetV2"), ("mobilenetv2-lite", "MobileNetV2-lite")):
        add(label, cand, None, "random weights: speed only", backbones.get(cand, {}).get("gmacs_noseg"))
    add("**edge** (ResNet-10 x0.5), trained", "edge-noseg-int8", "edge", "`make edge` (27.7 min)",
        _noseg_gmacs(edge / "edge.pt"))
    p50 = _noseg_gmacs(edge / "edge-p50-none.pt")
    add("edge pruned 50 %, no fine-tuning", "-", "edge-p50-none", "`plop-compress --steps 0`", p50)
    add("edge pruned 50 %, distilled fine-tune + refit", "edge-p50-noseg-int8", "edge-p50-distill",
        "`plop-compress` (60 x 8 samples)", p50)
    add("edge pruned 50 %, plain fine-tune + refit", "-", "edge-p50-plain", "`plop-compress --no-distill`", p50)
    add("edge pruned 50 %, distilled, no refit", "-", "edge-p50-distill-norefit", "`--no-refit`", p50)
    add("edge pruned 50 %, plain, no refit", "-", "edge-p50-plain-norefit", "`--no-distill --no-refit`", p50)
    lines = ["| model (no-seg, INT8) | G multiply-adds | ORT engine ms (1 thread) | OpenVINO engine ms (1 thread) | "
             "ego minADE_12 (m) | ego confADE (m) | nbr minADE_12 (m) | CV ADE ego / nbr (m) | weights / command |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        cv = f"{_f(r.get('ego_cv'))} / {_f(r.get('nbr_cv'))}" if "ego_cv" in r else "-"
        lines.append(f"| {r['name']} | {_f(r.get('gmacs'), 3)} | {_f(r.get('ort_ms'), 1)} | {_f(r.get('ov_ms'), 1)} | "
                     f"{_f(r.get('ego_minADE'), 3)} | {_f(r.get('ego_confADE'), 3)} | {_f(r.get('nbr_minADE'), 3)} | {cv} | "
                     f"{r['note']} |")
    for variant in ("edge-full-int8", "edge-egoonly-int8"):
        ms = timing.get(variant, {})
        if ms:
            lines.append(f"| edge, {variant.split('-')[1]} variant | - | {_f(ms['onnxruntime']['ms'], 1)} | "
                         f"{_f(ms['openvino']['ms'], 1)} | - | - | - | - | same checkpoint |")
    return "\n".join(lines), rows


def plot(rows: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for r in rows:
        g = r.get("gmacs")
        for engine, marker in (("ort_ms", "o"), ("ov_ms", "s")):
            if g and r.get(engine):
                a.scatter(g, r[engine], marker=marker, label=f"{r['name']} ({'ORT' if engine == 'ort_ms' else 'OpenVINO'})")
        if r.get("ego_minADE") is not None:
            b.scatter(r.get("gmacs") or 0, r["ego_minADE"], label=r["name"])
    a.set_xscale("log")
    a.set_xlabel("G multiply-adds (no-seg graph)")
    a.set_yscale("log")
    a.set_ylabel("engine ms, INT8, 1 thread")
    a.legend(fontsize=6)
    b.set_xlabel("G multiply-adds (no-seg graph)")
    b.set_ylabel("ego minADE_12 on the test split (m)")
    b.legend(fontsize=7)
    fig.suptitle("edge models, Intel Xeon with AMX (not the issue's target CPU)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", default="work")
    p.add_argument("--out", default="benchmarks/EDGE.md")
    args = p.parse_args()
    table, rows = build(Path(args.work))
    png = plot(rows, Path(args.out).with_name("edge.png"))
    print(table)
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
