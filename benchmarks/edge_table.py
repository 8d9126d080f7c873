"""benchmarks/EDGE.md: the edge models' speed and accuracy (issue 11), one section per CPU kind measured.

Each machine folder (:mod:`benchmarks.cpu_kind`) keeps in ``edge/`` what ``make edge-table`` measured on that
machine (``benchmarks/run_edge.sh`` copies it there from WORK/edge with ``--collect``): the test-split reports
(eval-NAME.json), the plop-compress records (compress-NAME.json), the image ablation (no_image.json) and the
plop-bench reports: bench-native.json (ONNX Runtime and OpenVINO as the CPU runs them) and bench-CAP.json
(OpenVINO with the ISA capped, ``--max-isa``: a kernel-level estimate, read against no target). Any other
plop-bench report there joins the section (every engine and bundle that ran is shown). ``EDGE-archived.md``:
an earlier run's table whose raw reports were not kept, included as it was written.

    python -m benchmarks.edge_table [--root benchmarks/machines] [--out benchmarks/EDGE.md] \\
        [--collect WORK --machine DIR --command "benchmarks/run_edge.sh work"]

The edge targets are those of the machine's ISA class (:mod:`benchmarks.targets`).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
from pathlib import Path

from plop_runtime.tools.bench import format_markdown

from . import cpu_kind, targets
from .write_results import COMMANDS, clock_text, kernels_text, record_command, repo_path, verdict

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
# bundle folder name -> label (speed rows, in this order; a bundle not listed follows under its folder name);
# backbones/* are random-weight speed-only graphs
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
ENGINE_LABELS = {"onnxruntime": "ORT", "openvino": "OpenVINO"}
SEED_RATIO = "50"  # the ratio whose distilled and plain fine-tunes are repeated with more seeds (run_edge.sh SEEDS)
ARCHIVE = "EDGE-archived.md"
COLLECTED = ("eval-*.json", "compress-*.json", "no_image.json", "bench-*.json")  # what --collect copies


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


def bench_reports(edge: Path) -> list[tuple[str, dict]]:
    """(file name, report) of every plop-bench report in ``edge``: the native runs first, then the capped ones."""
    found = []
    for path in sorted(edge.glob("*.json")):
        report = _load(path)
        if isinstance(report, dict) and report.get("format") == "plop-bench":
            found.append((path.name, report))
    return sorted(found, key=lambda kv: (cpu_kind.is_capped(kv[1]), kv[0] != "bench-native.json", kv[0]))


def columns(reports: list[tuple[str, dict]]) -> list[dict]:
    """One speed column per (report, engine) that ran: "ORT (native)" (the kernels of the machine's own CPU:
    its section's ISA), and a capped run's column says its cap and that it is an estimate."""
    out, seen = [], set()
    for name, report in reports:
        cpu = report["machine"]["cpu"]
        capped = cpu_kind.is_capped(report)
        for r in sorted(report["results"], key=lambda r: r["engine"]):
            if (name, r["engine"]) in seen or "end_to_end" not in r:
                continue
            seen.add((name, r["engine"]))
            engine = ENGINE_LABELS.get(r["engine"], r["engine"])
            label = (f"{engine} capped to {cpu['isa_cap']} (estimate)" if capped
                     else f"{engine} (native)")
            if any(c["label"] == label for c in out):  # a second native report of the same engine
                label += f", {name}"
            out.append({"report": name, "engine": r["engine"], "label": label, "capped": capped})
    return out


def speed_rows(reports: list[tuple[str, dict]], cols: list[dict]) -> list[dict]:
    """One row per bundle that ran (BUNDLES' order, then the others), its cell per column."""
    by_name = dict(reports)
    names = [folder for folder, _ in BUNDLES]
    for _, report in reports:
        names += [Path(r["bundle"]).name for r in report["results"] if Path(r["bundle"]).name not in names]
    labels = dict(BUNDLES)
    rows = []
    for folder in names:
        row: dict = {"folder": folder, "label": labels.get(folder, f"`{folder}`"), "cells": {}}
        for col in cols:
            for r in by_name[col["report"]]["results"]:
                if Path(r["bundle"]).name == folder and r["engine"] == col["engine"] and "end_to_end" in r:
                    r = refresh_warning(r)
                    row["cells"][col["label"]] = r
                    row.setdefault("macs", r.get("macs"))
                    row.setdefault("variant", r.get("variant"))
        if row["cells"]:
            rows.append(row)
    return rows


def _cell(r: dict | None) -> str:
    if r is None:
        return "-"
    e2e, eng = r["end_to_end"], r.get("engine_only") or {}
    warn = " **float fall-back**" if (r.get("kernels") or {}).get("warning") else ""
    spread = f" ({e2e['fps_min']:.1f}-{e2e['fps_max']:.1f})" if "fps_min" in e2e else ""
    return f"{e2e['fps']:.1f}{spread} / {_f(eng.get('fps'), 1)}{warn}"


def _kernel(r: dict | None) -> str:
    return "-" if r is None else f"{(r.get('roofline') or {}).get('basis', '?')}"


def accuracy_lines(edge: Path, acc: list[dict], base: dict | None, seeds: dict) -> list[str]:
    lines = ["### Accuracy: test split of the main job's data, PyTorch checkpoints", ""]
    a0 = acc[0]
    lines += [f"{a0['ego_count']:.0f} ego samples, {a0['nbr_count']:.0f} neighbours. Ratios are to constant "
              "velocity (CV) on the same samples; deltas to the unpruned edge model.", "",
              f"| model | parameters | ego minADE_{K} (x CV) | ego confADE (x CV) | ego MR_1 | nbr minADE_{K} | "
              f"nbr confADE | d ego minADE_{K} | d ego confADE | fine-tune | made by |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    lines.append(f"| constant velocity | - | {a0['ego_cv']:.3f} | {a0['ego_cv']:.3f} | - | {a0['nbr_cv']:.3f} | "
                 f"{a0['nbr_cv']:.3f} | - | - | - | baseline |")
    if a0.get("ego_ca") is not None:
        lines.append(f"| constant acceleration | - | {a0['ego_ca']:.3f} | {a0['ego_ca']:.3f} | - | {a0['nbr_ca']:.3f} | "
                     f"{a0['nbr_ca']:.3f} | - | - | - | baseline |")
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
        lines += [f"#### Distilled against plain fine-tuning at {SEED_RATIO} %, over seeds", "",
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
    return lines


def speed_lines(speed: list[dict], cols: list[dict], reports: list[tuple[str, dict]]) -> list[str]:
    labels = [c["label"] for c in cols]
    lines = ["### Speed: end-to-end FPS on 2 pinned cores (raw frame in, trajectories out)", "",
             "Each cell: e2e FPS median of the repeat windows (min-max) / engine-only FPS. A column named \"capped "
             "... (estimate)\" ran OpenVINO with oneDNN capped to a lower ISA on this machine: the kernels of such a "
             "CPU on this one's cores, caches and clock, a kernel-level estimate and no measurement of such a CPU; "
             "no target is read off it.", "",
             "| model (INT8) | G multiply-adds | " + " | ".join(labels) + " | pre + post ms (fastest native engine) |",
             "|---|---:|" + "---:|" * len(labels) + "---:|"]
    native = [c["label"] for c in cols if not c["capped"]]
    for row in speed:
        own = [row["cells"][c] for c in native if c in row["cells"]] or list(row["cells"].values())
        e2e = max(own, key=lambda r: r["end_to_end"]["fps"])["end_to_end"]
        lines.append(f"| {row['label']} | {_f((row.get('macs') or 0) / 1e9, 3)} | "
                     + " | ".join(_cell(row["cells"].get(c)) for c in labels)
                     + f" | {e2e['preprocess_ms']:.1f} + {e2e['postprocess_ms']:.1f} |")
    lines += ["", "Convolution kernels that ran (OpenVINO primitive / ORT op, from `plop-bench`'s kernel report):", ""]
    for c in labels:
        kinds = sorted({_kernel(row["cells"].get(c)) for row in speed if row["cells"].get(c)})
        lines.append(f"- {c}: {', '.join(kinds)}")
    lines.append("")
    for name, report in reports:
        what = "A kernel-level estimate (no target is read off it)" if cpu_kind.is_capped(report) else "Measured"
        lines += [f"#### Every case of `{name}`", "",
                  f"{what}, {report['created']}: end to end and engine only, p50 / p90 / p99, the tick's parts.", "",
                  format_markdown(report)]
    return lines


def targets_lines(isa: str, acc: list[dict], speed: list[dict], cols: list[dict], base: dict | None,
                  seeds: dict[str, list[dict]] | None = None) -> list[str]:
    """The ISA's edge targets against the native columns (a capped column is an estimate: never read), then the
    accuracy targets (the same on every machine) where the test-split reports are there."""
    t = targets.for_isa(isa)
    native = [c["label"] for c in cols if not c["capped"]]
    out = [f"### Against the targets ({isa})", ""]
    out += ([f"The targets of {isa} ({t.source}; `benchmarks/targets.py`); read off the native columns only."]
            if t and t.edge_fps else [f"No edge speed targets are set for {isa} (`benchmarks/targets.py`)."])
    out += ["", "| target | measured | |", "|---|---|---|"]
    for variant, need in (t.edge_fps if t else {}).items():
        cands = [(row["cells"][c]["end_to_end"]["fps"], row["label"], c, row["cells"][c]) for row in speed
                 if row.get("variant") == variant and "edge" in row["folder"] for c in native if c in row["cells"]]
        if not cands:
            out.append(f"| {variant} >= {need:.0f} FPS end to end | not measured | - |")
            continue
        fps, label, column, case = max(cands, key=lambda c: c[0])
        out.append(f"| {variant} >= {need:.0f} FPS end to end, best engine | {fps:.1f} FPS ({label}, {column}) | "
                   f"{verdict(fps >= need, f'{fps / need:.0%} of goal')} |")
        if t.edge_e2e_over_engine is not None:
            eng = (case.get("engine_only") or {}).get("fps")
            if eng:
                ratio = eng / fps  # e2e time over engine time, the same case's windows
                out.append(f"| {variant}: its end-to-end time <= {t.edge_e2e_over_engine}x its engine time | "
                           f"{ratio:.2f}x ({1e3 / fps:.2f} ms against {1e3 / eng:.2f} ms) | "
                           f"{verdict(ratio <= t.edge_e2e_over_engine)} |")
    if base:
        out.append(f"| edge ego minADE_{K} <= 0.40x CV | {base['ego_minADE'] / base['ego_cv']:.2f}x | "
                   f"{verdict(base['ego_minADE'] <= 0.4 * base['ego_cv'])} |")
        out.append(f"| edge ego confADE <= 0.80x CV | {base['ego_confADE'] / base['ego_cv']:.2f}x | "
                   f"{verdict(base['ego_confADE'] <= 0.8 * base['ego_cv'])} |")
        for r in acc:
            if r is base or r["name"].endswith("-none"):
                continue
            dm, dc = r["ego_minADE"] / base["ego_minADE"] - 1, r["ego_confADE"] / base["ego_confADE"] - 1
            out.append(f"| {r['label']}: ego minADE_{K} and confADE within 5 % of edge | {100 * dm:+.1f} % / "
                       f"{100 * dc:+.1f} % | {verdict(dm <= 0.05 and dc <= 0.05)} |")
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
                       f"{verdict(measurable)} |")
    return out + [""]


def archived_lines(path: Path) -> list[str]:
    """An earlier run's EDGE.md, its headings moved below the machine's; what it read off capped columns said."""
    text = path.read_text()
    demoted = re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 3) + " ", text, flags=re.M)
    return ["### An earlier run of this machine kind, as it was written (its raw reports were not kept)", "",
            "Its target rows \"... without AMX\" were read off the column capped to AVX-512 VNNI: a kernel-level "
            "estimate, so they are no claim under this file's rules (the figures stay, as estimates). Its native "
            "columns (ORT, OpenVINO with AMX) and its accuracy rows are measurements.", "", demoted.rstrip("\n"), ""]


def machine_section(folder: Path) -> list[str]:
    """One CPU kind's section of EDGE.md from ``folder``/edge (empty where it holds nothing)."""
    edge = folder / "edge"
    reports = bench_reports(edge) if edge.is_dir() else []
    archive = edge / ARCHIVE
    acc = accuracy_rows(edge) if edge.is_dir() else []
    if not reports and not acc and not archive.is_file():
        return []
    commands = _load(folder / COMMANDS) or {}
    cpu = next((r["machine"]["cpu"] for _, r in reports), None) or \
        ((_load(folder / "results.json") or {}).get("machine") or {}).get("cpu")
    title = cpu_kind.label(cpu) if cpu else folder.name
    lines = [f"## {title}", ""]
    if reports:
        native = next((r for _, r in reports if not cpu_kind.is_capped(r)), reports[0][1])
        s = native["settings"]
        lines += [f"**{title}**: ISA class `{cpu_kind.isa(cpu)}`, model {cpu['model']}, flags "
                  f"{', '.join(cpu_kind.native_flags(cpu))}; {clock_text(native)}; convolution kernels that ran: "
                  f"{kernels_text(native)}. Cores {s['cores']}, {s['threads']} threads; the load average before and "
                  f"after each case is in the reports (`{repo_path(edge)}/`)."]
        lines += [""] + [f"- `{name}`: measured {r['created']} by `{commands.get('edge/' + name, '?')}`"
                         for name, r in reports] + [""]
    base = next((r for r in acc if r["name"] == "edge"), None)
    seeds = seed_runs(edge) if acc else {}
    if acc:
        lines += accuracy_lines(edge, acc, base, seeds)
    cols = columns(reports)
    speed = speed_rows(reports, cols)
    if speed:
        lines += speed_lines(speed, cols, reports)
    if reports or acc:
        isa = cpu_kind.isa(cpu) if cpu else folder.name.split("-", 1)[0]
        lines += targets_lines(isa, acc, speed, cols, base, seeds)
    if archive.is_file():
        lines += archived_lines(archive)
    return lines


def build(root: Path = cpu_kind.ROOT) -> str:
    """EDGE.md: the rules, the list of machines, one section per machine folder under ``root``."""
    from plop_runtime.config import PLOPConfig

    cfg = PLOPConfig.preset("edge")
    intro = ["# Edge models: lighter backbones and channel pruning (issue 11)", "",
             "One section per CPU kind measured, each from that machine's own reports (`benchmarks/machines/<ISA "
             "class>-<CPU model>/edge/`, copied there by `make edge-table` on it: `benchmarks/run_edge.sh`, which "
             "adds or replaces that machine's section and keeps the others). Targets are read per ISA class "
             "(`benchmarks/targets.py`); a run with the ISA capped (`plop-bench --max-isa`) is a kernel-level "
             "estimate and never read against a target.", "",
             f"All at the paper's geometry: {cfg.image_size[0]} x {cfg.image_size[1]} camera, BEV "
             f"{' x '.join(map(str, cfg.bev_shape))}, {cfg.max_neighbours} neighbours, K = {cfg.num_modes}, batch 1, "
             "static INT8 (the default recipe: u8 activations, per-channel s8 weights). Made by `make all`, `make "
             "edge`, then `make edge-table`.", ""]
    return cpu_kind.document(intro, machine_section, root)


def plot(folder: Path, out: Path) -> Path | None:
    """Speed by column against G multiply-adds (left) and accuracy (right) of one machine; None without speed."""
    edge = folder / "edge"
    reports = bench_reports(edge)
    cols = columns(reports)
    speed = speed_rows(reports, cols)
    if not speed:
        return None
    acc = accuracy_rows(edge)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for col, marker in zip(cols, "osD^v<>p"):
        xs = [(row["macs"] or 0) / 1e9 for row in speed if col["label"] in row["cells"]]
        ys = [row["cells"][col["label"]]["end_to_end"]["fps"] for row in speed if col["label"] in row["cells"]]
        a.scatter(xs, ys, marker=marker, label=col["label"])
    for row in speed:
        cell = next(iter(row["cells"].values()))
        a.annotate(row["label"].replace("**", ""), ((row["macs"] or 0) / 1e9, cell["end_to_end"]["fps"]), fontsize=6)
    t = targets.for_isa(cpu_kind.isa(reports[0][1]["machine"]["cpu"]))
    for need in sorted(set((t.edge_fps if t else {}).values())):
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
    fig.suptitle(f"edge models at 224 x 400 on {cpu_kind.label(reports[0][1]['machine']['cpu'])}: speed (left), "
                 "accuracy (right)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def collect(work: Path, folder: Path, command: str) -> list[str]:
    """Copy one run's reports (WORK/edge: :data:`COLLECTED`) into ``folder``/edge, replacing that run's files of
    an earlier run there, and record ``command`` for its plop-bench reports; returns the names copied."""
    edge = folder / "edge"
    edge.mkdir(parents=True, exist_ok=True)
    for pattern in COLLECTED:
        for old in edge.glob(pattern):
            old.unlink()
    copied = []
    for pattern in COLLECTED:
        for path in sorted((work / "edge").glob(pattern)):
            shutil.copy2(path, edge / path.name)
            copied.append(path.name)
    record_command(folder, command, tuple(f"edge/{n}" for n in copied if n.startswith("bench-")))
    return copied


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=str(cpu_kind.ROOT), help="the folder of machine folders")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "EDGE.md"))
    p.add_argument("--collect", metavar="WORK", default=None, help="first copy WORK/edge's reports into --machine")
    p.add_argument("--machine", default=None, help="this machine's folder (python -m benchmarks.cpu_kind folder)")
    p.add_argument("--command", default="benchmarks/run_edge.sh work", help="the command that made --collect's reports")
    args = p.parse_args(argv)
    if args.collect:
        if not args.machine:
            p.error("--collect needs --machine")
        folder = Path(args.machine)
        copied = collect(Path(args.collect), folder, args.command)
        png = plot(folder, folder / "edge" / "edge.png")
        print(f"copied {len(copied)} reports into {folder / 'edge'}" + (f"; wrote {png}" if png else ""))
    Path(args.out).write_text(build(Path(args.root)))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
