"""The edge speed/accuracy table (issue 11): benchmarks/EDGE.md and benchmarks/edge.png.

Reads what `make edge` and benchmarks/run_edge.sh wrote under WORK/edge: the test-split reports
(eval-NAME.json), the plop-compress records (compress-NAME.json) and the three plop-bench runs
(bench-native.json: ONNX Runtime and OpenVINO as this CPU runs them; bench-avx512vnni.json and
bench-avx2.json: OpenVINO with oneDNN capped to a CPU without AMX / without AVX-512):

    python -m benchmarks.edge_table --work work [--out benchmarks/EDGE.md] [--command "..."]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from .targets import FPS_TARGETS

K = 12
# (name in WORK/edge, label, what made it)
MODELS = (
    ("edge", "**edge** (ResNet-10 x0.5)", "`make edge`"),
    ("edge-p50-none", "edge pruned 50 %, no fine-tuning", "`plop-compress --ratio 0.5 --steps 0`"),
    ("edge-p25-distill", "edge pruned 25 %, distilled", "`plop-compress --ratio 0.25`"),
    ("edge-p50-distill", "edge pruned 50 %, distilled", "`plop-compress --ratio 0.5`"),
    ("edge-p50-plain", "edge pruned 50 %, plain fine-tune", "`plop-compress --ratio 0.5 --no-distill`"),
    ("edge-p75-distill", "edge pruned 75 %, distilled", "`plop-compress --ratio 0.75`"),
    ("edge-p75-plain", "edge pruned 75 %, plain fine-tune", "`plop-compress --ratio 0.75 --no-distill`"),
)
# bundle folder name -> label (speed rows, in this order); backbones/* are random-weight speed-only graphs
BUNDLES = (
    ("vgg16", "paper (VGG16), random weights"),
    ("no-seg-int8", "paper (VGG16), `make bench` checkpoint"),
    ("resnet18", "ResNet-18, random weights"),
    ("resnet18-w0.5", "ResNet-18 x0.5, random weights"),
    ("mobilenetv2", "MobileNetV2, random weights"),
    ("mobilenetv2-lite", "MobileNetV2-lite, random weights"),
    ("edge-noseg-int8", "**edge**, no-seg"),
    ("edge-egoonly-int8", "**edge**, ego-only"),
    ("edge-full-int8", "**edge**, full (with segmentation)"),
    ("edge-p25-noseg-int8", "edge pruned 25 %, no-seg"),
    ("edge-p50-noseg-int8", "edge pruned 50 %, no-seg"),
    ("edge-p75-noseg-int8", "edge pruned 75 %, no-seg"),
)
RUNS = (  # (bench json, engine, column label)
    ("bench-native", "onnxruntime", "ORT (VNNI)"),
    ("bench-native", "openvino", "OpenVINO (AMX)"),
    ("bench-avx512vnni", "openvino", "OpenVINO capped AVX-512 VNNI"),
    ("bench-avx2", "openvino", "OpenVINO capped AVX2"),
)
SEED_RATIO = "50"  # the ratio whose distilled and plain fine-tunes are repeated with more seeds (run_edge.sh SEEDS)


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _f(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def accuracy(report: dict) -> dict[str, float]:
    m = report["metrics"]
    out = {"samples": report.get("samples")}
    for who in ("ego", "nbr"):
        model = m[who]["model"]
        out |= {f"{who}_minADE": model[f"minADE_{K}"], f"{who}_confADE": model["confADE"], f"{who}_MR1": model["MR_1"],
                f"{who}_cv": m[who]["cv"]["minADE_1"], f"{who}_ca": m[who].get("ca", {}).get("minADE_1"),
                f"{who}_count": model.get("count")}
    return out


def accuracy_rows(edge: Path) -> list[dict]:
    rows = []
    source_params = None
    for name, label, how in MODELS:
        report = _load(edge / f"eval-{name}.json")
        if report is None:
            continue
        record = _load(edge / f"compress-{name}.json") or {}
        prune, ft = record.get("prune", {}), record.get("fine_tune", {})
        source_params = source_params or prune.get("params_before")
        rows.append({"name": name, "label": label, "how": how, **accuracy(report),
                     "params": prune.get("params_after"), "steps": ft.get("steps"), "ft_s": ft.get("seconds"),
                     "frozen": ft.get("frozen")})
    for row in rows:
        if row["name"] == "edge":
            row["params"] = source_params
    return rows


def seed_runs(edge: Path, ratio: str = SEED_RATIO) -> dict[str, list[dict]]:
    """Per fine-tuning mode ("distill", "plain"): the test accuracy of every seed at ``ratio`` (seed 0 is the
    main rows' edge-pNN-MODE; seeds s >= 1 are edge-pNN-MODE-sS, `plop-compress --seed S`); empty unless
    every mode was run with more than one seed."""
    out: dict[str, list[dict]] = {}
    for mode in ("distill", "plain"):
        runs = []
        for path in [edge / f"eval-edge-p{ratio}-{mode}.json", *sorted(edge.glob(f"eval-edge-p{ratio}-{mode}-s*.json"))]:
            report = _load(path)
            if report is not None:
                seed = 0 if path.stem.endswith(mode) else int(path.stem.rsplit("-s", 1)[1])
                runs.append({"seed": seed, **accuracy(report)})
        out[mode] = runs
    return out if min(len(runs) for runs in out.values()) > 1 else {}


def _mean(runs: list[dict], key: str) -> float:
    return sum(r[key] for r in runs) / len(runs)


def _spread(runs: list[dict], key: str) -> str:
    values = [r[key] for r in runs]
    return f"{_mean(runs, key):.3f} ({min(values):.3f}-{max(values):.3f})"


def refresh_warning(result: dict) -> dict:
    """The kernel warning of a plop-bench result under the current rule (plop_runtime.tools.engine_kernels): float
    convolutions beyond those the bundle's recipe keeps float on purpose. Reports written before that
    rule warned on every float convolution; the kernels that ran are the same either way."""
    from plop_runtime.tools.engine_kernels import intended_float_convs

    kernels = result.get("kernels")
    if not isinstance(kernels, dict) or "intended_float_convs" in kernels:
        return result
    intended = intended_float_convs(_load(Path(result["bundle"]) / "plop.json"))
    fallback = kernels.get("float_fallback") or []
    warning = kernels.get("warning") if len(fallback) > intended else None
    return {**result, "kernels": {**kernels, "intended_float_convs": intended, "warning": warning}}


def speed_rows(work: Path) -> tuple[list[dict], dict[str, dict]]:
    runs = {name: _load(work / "edge" / f"{name}.json") for name in {r[0] for r in RUNS}}
    rows = []
    for folder, label in BUNDLES:
        row: dict = {"folder": folder, "label": label, "cells": {}}
        for run, engine, column in RUNS:
            report = runs.get(run)
            for r in (report or {}).get("results", []):
                if Path(r["bundle"]).name == folder and r["engine"] == engine and "end_to_end" in r:
                    r = refresh_warning(r)
                    row["cells"][column] = r
                    row.setdefault("macs", r.get("macs"))
                    row.setdefault("variant", r.get("variant"))
        if row["cells"]:
            rows.append(row)
    return rows, {k: v for k, v in runs.items() if v}


def _cell(r: dict | None) -> str:
    if r is None:
        return "-"
    e2e, eng = r["end_to_end"], r.get("engine_only") or {}
    warn = " **float fall-back**" if (r.get("kernels") or {}).get("warning") else ""
    return f"{e2e['fps']:.1f} ({e2e['fps_min']:.1f}-{e2e['fps_max']:.1f}) / {_f(eng.get('fps'), 1)}{warn}"


def _kernel(r: dict | None) -> str:
    if r is None:
        return "-"
    roof = r.get("roofline") or {}
    return f"{roof.get('basis', '?')}"


def build(work: Path, command: str) -> tuple[str, list[dict], list[dict]]:
    edge = work / "edge"
    acc = accuracy_rows(edge)
    speed, runs = speed_rows(work)
    base = next((r for r in acc if r["name"] == "edge"), None)
    seeds = seed_runs(edge)
    lines = ["# Edge models: lighter backbones and channel pruning (issue 11)", ""]
    native = runs.get("bench-native")
    if native:
        cpu = native["machine"]["cpu"]
        lines += [f"**Machine:** {cpu['model']} ({', '.join(cpu['flags'])}), cores {native['settings']['cores']}, "
                  f"{native['settings']['threads']} threads; the run's load average before/after each case is in the "
                  "JSON files. The issue's target CPU has no AMX: the two capped columns run OpenVINO with oneDNN "
                  "limited to AVX-512 VNNI and to AVX2 (`plop-bench --max-isa`, ONEDNN_MAX_CPU_ISA), the kernels "
                  "such a CPU runs, on this CPU's cores and clock (an AMD EPYC's AVX-512 runs at its own width "
                  "and clock; not measured here).", ""]
    from plop_runtime.config import PLOPConfig

    cfg = PLOPConfig.preset("edge")
    lines += ["Command (after `make all` and `make edge`):", "", f"    {command}", "",
              f"All at the paper's geometry: {cfg.image_size[0]} x {cfg.image_size[1]} camera, BEV "
              f"{' x '.join(map(str, cfg.bev_shape))}, {cfg.max_neighbours} neighbours, K = {cfg.num_modes}, batch 1, "
              "static INT8 (the default recipe: u8 activations, per-channel s8 weights).", ""]

    lines += ["## Accuracy: test split of the main job's data (160 scenes), PyTorch checkpoints", ""]
    if acc:
        a0 = acc[0]
        lines += [f"{a0['ego_count']:.0f} ego samples, {a0['nbr_count']:.0f} neighbours. Ratios are to constant "
                  "velocity (CV) on the same samples; deltas to the unpruned edge model.", "",
                  f"| model | parameters | ego minADE_{K} (x CV) | ego confADE (x CV) | ego MR_1 | nbr minADE_{K} | "
                  f"nbr confADE | d ego minADE_{K} | d ego confADE | fine-tune | made by |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
        a = acc[0]
        lines.append(f"| constant velocity | - | {a['ego_cv']:.3f} | {a['ego_cv']:.3f} | - | {a['nbr_cv']:.3f} | "
                     f"{a['nbr_cv']:.3f} | - | - | - | baseline |")
        if a.get("ego_ca") is not None:
            lines.append(f"| constant acceleration | - | {a['ego_ca']:.3f} | {a['ego_ca']:.3f} | - | {a['nbr_ca']:.3f} | "
                         f"{a['nbr_ca']:.3f} | - | - | - | baseline |")
        for r in acc:
            d = lambda key: (f"{100 * (r[key] / base[key] - 1):+.1f} %" if base and r is not base else "-")  # noqa: E731
            ft = "-" if not r.get("steps") else f"{r['steps']} x 16, {r['ft_s']:.0f} s"
            lines.append(f"| {r['label']} | {_f(r['params'] / 1e6 if r.get('params') else None, 2)} M | "
                         f"{r['ego_minADE']:.3f} ({r['ego_minADE'] / r['ego_cv']:.2f}x) | "
                         f"{r['ego_confADE']:.3f} ({r['ego_confADE'] / r['ego_cv']:.2f}x) | {r['ego_MR1']:.3f} | "
                         f"{r['nbr_minADE']:.3f} | {r['nbr_confADE']:.3f} | {d('ego_minADE')} | {d('ego_confADE')} | "
                         f"{ft} | {r['how']} |")
        ablation = _load(edge / "no_image.json")
        if ablation:
            with_img, without = ablation["image"], ablation["zero_image"]
            lines.append(f"| edge, camera image zeroed | - | {without['ego']['minADE_12']:.3f} | "
                         f"{without['ego']['confADE']:.3f} | {without['ego']['MR_1']:.3f} | "
                         f"{without['nbr']['minADE_12']:.3f} | - | "
                         f"{100 * (without['ego']['minADE_12'] / with_img['ego']['minADE_12'] - 1):+.1f} % | "
                         f"{100 * (without['ego']['confADE'] / with_img['ego']['confADE'] - 1):+.1f} % | - | "
                         "`benchmarks/image_ablation.py` |")
            changes = {k: without["ego"][k] / with_img["ego"][k] - 1 for k in ("minADE_12", "confADE")}
            worse = max(changes.values())  # > 0: zeroing the camera costs accuracy
            moves = ", ".join(f"{k} {100 * v:+.1f} %" for k, v in changes.items())
            if worse < 0.01:
                lines += ["", f"**The edge model's trajectories do not use the camera** on this data: with every "
                          f"image zeroed its ego test metrics are no worse ({moves}; row above). The "
                          "trajectories come from the BEV, the tracks and the command; pruning the image path "
                          "therefore cannot cost trajectory accuracy here, and these pruning rows measure the "
                          "fine-tuning's drift, not the image encoder's worth. Real camera data (nuScenes) is "
                          "needed for that."]
            else:
                lines += ["", f"Zeroing the camera image makes the ego test metrics worse ({moves}): the "
                          "trajectories use the image."]
        lines.append("")
        if seeds:
            lines += [f"### Distilled against plain fine-tuning at {SEED_RATIO} %, over seeds", "",
                      "The same pruned model fine-tuned with each seed (`plop-compress --seed S`: the sampled batches "
                      "and the initial order differ); mean (min-max) over the seeds, test split.", "",
                      f"| fine-tune | seeds | ego minADE_{K} | ego confADE | ego MR_1 |", "|---|---|---:|---:|---:|"]
            for mode, runs in seeds.items():
                lines.append(f"| {mode} | {', '.join(str(r['seed']) for r in runs)} | {_spread(runs, 'ego_minADE')} | "
                             f"{_spread(runs, 'ego_confADE')} | {_spread(runs, 'ego_MR1')} |")
            lines.append("")
        frozen = next((r["frozen"] for r in acc if r.get("frozen")), None)
        if frozen:
            lines += [f"Fine-tuning trains the image path only; frozen (the source's weights): {', '.join(frozen)}. "
                      "Mixture weights of the trained heads are refitted on the val split afterwards.", ""]

    lines += ["## Speed: end-to-end FPS on 2 pinned cores (raw frame in, trajectories out)", "",
              "Each cell: e2e FPS median of the repeat windows (min-max) / engine-only FPS.", "",
              "| model (INT8) | G multiply-adds | " + " | ".join(c for _, _, c in RUNS) + " | pre + post ms (OpenVINO) |",
              "|---|---:|" + "---:|" * len(RUNS) + "---:|"]
    for row in speed:
        ov = row["cells"].get("OpenVINO (AMX)") or next(iter(row["cells"].values()))
        e2e = ov["end_to_end"]
        lines.append(f"| {row['label']} | {_f((row.get('macs') or 0) / 1e9, 3)} | "
                     + " | ".join(_cell(row["cells"].get(c)) for _, _, c in RUNS)
                     + f" | {e2e['preprocess_ms']:.1f} + {e2e['postprocess_ms']:.1f} |")
    lines.append("")
    if speed:
        lines += ["Convolution kernels that ran (OpenVINO primitive / ORT op, from `plop-bench`'s kernel report):", ""]
        for _, _, column in RUNS:
            kinds = sorted({_kernel(row["cells"].get(column)) for row in speed if row["cells"].get(column)})
            lines.append(f"- {column}: {', '.join(kinds)}")
        lines.append("")

    lines += targets(acc, speed, base, seeds)
    return "\n".join(lines) + "\n", acc, speed


def targets(acc: list[dict], speed: list[dict], base: dict | None, seeds: dict[str, list[dict]] | None = None
            ) -> list[str]:
    """The issue's targets against the figures above (the capped AVX-512 VNNI column stands in for the CPU
    without AMX)."""
    column = "OpenVINO capped AVX-512 VNNI"
    out = ["## Against the issue's targets", "", "| target | measured | |", "|---|---|---|"]
    for variant, need in FPS_TARGETS.items():
        cands = [(row["cells"][column]["end_to_end"]["fps"], row["label"]) for row in speed
                 if row.get("variant") == variant and column in row["cells"] and "edge" in row["label"]]
        if cands:
            fps, label = max(cands)
            out.append(f"| {variant} >= {need:.0f} FPS without AMX | {fps:.1f} FPS ({label}, {column}) | "
                       f"{'met' if fps >= need else 'missed'} |")
    if base:
        out.append(f"| edge ego minADE_{K} <= 0.40x CV | {base['ego_minADE'] / base['ego_cv']:.2f}x | "
                   f"{'met' if base['ego_minADE'] <= 0.4 * base['ego_cv'] else 'missed'} |")
        out.append(f"| edge ego confADE <= 0.80x CV | {base['ego_confADE'] / base['ego_cv']:.2f}x | "
                   f"{'met' if base['ego_confADE'] <= 0.8 * base['ego_cv'] else 'missed'} |")
        for r in acc:
            if r is base or r["name"].endswith("-none"):
                continue
            dm, dc = r["ego_minADE"] / base["ego_minADE"] - 1, r["ego_confADE"] / base["ego_confADE"] - 1
            ok = dm <= 0.05 and dc <= 0.05
            out.append(f"| {r['label']}: ego minADE_{K} and confADE within 5 % of edge | {100 * dm:+.1f} % / "
                       f"{100 * dc:+.1f} % | {'met' if ok else 'missed'} |")
        by = {r["name"]: r for r in acc}
        for ratio in ("50", "75"):
            dist, plain = by.get(f"edge-p{ratio}-distill"), by.get(f"edge-p{ratio}-plain")
            if dist and plain:
                better = dist["ego_minADE"] < plain["ego_minADE"] and dist["ego_confADE"] < plain["ego_confADE"]
                out.append(f"| {ratio} % pruned: distilled better than plain | ego minADE_{K} {dist['ego_minADE']:.3f} "
                           f"vs {plain['ego_minADE']:.3f}, confADE {dist['ego_confADE']:.3f} vs "
                           f"{plain['ego_confADE']:.3f} | {'better on both' if better else 'not better on both'} |")
        if seeds:
            mean = {mode: {key: _mean(runs, key) for key in ("ego_minADE", "ego_confADE")}
                    for mode, runs in seeds.items()}
            d, p = mean["distill"], mean["plain"]
            # Measurably better: the distilled mean below the plain one on both metrics, and the distilled
            # seeds' worst no worse than the plain seeds' mean (the spread does not swallow the difference).
            worst = {key: max(r[key] for r in seeds["distill"]) for key in d}
            measurable = all(d[k] < p[k] and worst[k] <= p[k] for k in d)
            out.append(f"| {SEED_RATIO} % pruned, {len(seeds['distill'])} / {len(seeds['plain'])} seeds: distilled "
                       f"measurably better than plain | mean ego minADE_{K} {d['ego_minADE']:.3f} vs "
                       f"{p['ego_minADE']:.3f}, confADE {d['ego_confADE']:.3f} vs {p['ego_confADE']:.3f} | "
                       f"{'met' if measurable else 'missed'} |")
    return out + [""]


def plot(acc: list[dict], speed: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for (_, _, column), marker in zip(RUNS, "osD^"):
        xs = [(row["macs"] or 0) / 1e9 for row in speed if column in row["cells"]]
        ys = [row["cells"][column]["end_to_end"]["fps"] for row in speed if column in row["cells"]]
        a.scatter(xs, ys, marker=marker, label=column)
    for row in speed:
        if "edge" in row["label"] or "VGG16" in row["label"]:
            cell = row["cells"].get("OpenVINO capped AVX-512 VNNI") or next(iter(row["cells"].values()))
            a.annotate(row["label"].replace("**", ""), ((row["macs"] or 0) / 1e9, cell["end_to_end"]["fps"]),
                       fontsize=6)
    for need in sorted(set(FPS_TARGETS.values())):
        a.axhline(need, color="grey", lw=0.6, ls="--")
    a.set_xscale("log")
    a.set_xlabel("G multiply-adds")
    a.set_ylabel("end-to-end FPS, 2 cores, INT8")
    a.legend(fontsize=7)
    if acc:
        cv = acc[0]["ego_cv"]
        for r in acc:
            b.scatter(r["ego_confADE"] / cv, r["ego_minADE"] / cv, label=r["label"].replace("**", ""))
        b.axvline(0.8, color="grey", lw=0.6, ls="--")
        b.axhline(0.4, color="grey", lw=0.6, ls="--")
        b.set_xlabel("ego confADE / CV ADE (test)")
        b.set_ylabel(f"ego minADE_{K} / CV ADE (test)")
        b.legend(fontsize=6)
    fig.suptitle("edge models at 224 x 400: speed by ISA (left), accuracy (right)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", default="work")
    p.add_argument("--out", default="benchmarks/EDGE.md")
    p.add_argument("--command", default="benchmarks/run_edge.sh work")
    args = p.parse_args()
    text, acc, speed = build(Path(args.work), args.command)
    out = Path(args.out)
    out.write_text(text)
    png = plot(acc, speed, out.with_name("edge.png"))
    print(text)
    print(f"wrote {out} and {png}")


if __name__ == "__main__":
    main()
