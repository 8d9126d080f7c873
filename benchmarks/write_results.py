"""benchmarks/RESULTS.md: one section per CPU kind measured, each from that machine's own reports.

    python -m benchmarks.write_results [--root benchmarks/machines] [--out benchmarks/RESULTS.md] \\
        [--machine DIR --command "benchmarks/run_paper.sh work"]

Every folder under ``--root`` (:mod:`benchmarks.cpu_kind`: one per ISA class and CPU model) is a section.
``--machine DIR --command CMD`` first records CMD as the command that wrote DIR's plop-bench reports (in
DIR/commands.json), as ``benchmarks/run_paper.sh`` does after a run. A folder holds what one machine
measured (each file optional but the first):

- results.json: the paper-preset matrix (plop-bench, ``make bench``); results_auto.json: engine=auto;
- results_capped.json: the same bundles with the ISA capped (``--max-isa``): a kernel-level estimate of
  another CPU on this one, labelled so and read against no target;
- ceiling.json (conv_ceiling.py), recipes.json (recipes.py), vgg_widths.json (vgg_widths.py: the VGG16
  family at reduced widths), commands.json (report file -> the command that wrote it).

Targets are those of the machine's ISA class (:mod:`benchmarks.targets`); a missed one is said with its figure.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from plop_runtime.tools.bench import format_markdown
from plop_runtime.tools.engine_kernels import main_primitive
from plop_runtime.tools.sysinfo import cpu_isa

from . import cpu_kind, targets
from .recipes import markdown as recipes_markdown
from .vgg_widths import family_cases, family_table

REPO = Path(__file__).resolve().parents[1]
PAPER, AUTO, CAPPED, CEILING, RECIPES, FAMILY, COMMANDS = (
    "results.json", "results_auto.json", "results_capped.json", "ceiling.json", "recipes.json", "vgg_widths.json",
    "commands.json")
VARIANT_LABELS = {  # the FPS targets' rows
    "no-seg": "no-seg (ego + neighbours), best INT8 engine, end to end",
    "full": "full (with segmentation), best INT8 engine, end to end",
    "ego-only": "ego-only, best INT8 engine, end to end",
}
PEER_LABELS = {  # the PyTorch-peer targets' rows, by x_torch_* field
    "x_torch_eager": "best bundle against PyTorch eager FP32, same run",
    "x_torch_compile_bf16": "best bundle against torch.compile BF16 (fair), same run",
    "x_torch_pt2e_int8": "best bundle against PT2E INT8 + torch.compile, same run",
}
DEFAULT_RECIPE = "quint8"


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def repo_path(path: Path) -> str:
    """``path`` as the documents cite it: from the repository root where it lies inside."""
    try:
        return Path(path).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def _default_int8(r: dict) -> bool:
    q = r.get("quantization") or {}
    return r.get("precision") == "int8" and q.get("activation_type", DEFAULT_RECIPE) == DEFAULT_RECIPE


def _ours(r: dict) -> bool:
    """A measured case of a bundle (not a torch peer, not an error)."""
    return "end_to_end" in r and not r["engine"].startswith("torch")


def _best(results: list[dict], variant: str | None = None, int8_default: bool = False) -> dict | None:
    pool = [r for r in results if _ours(r) and (variant is None or r["variant"] == variant)
            and (not int8_default or _default_int8(r))]
    return max(pool, key=lambda r: r["end_to_end"]["fps"], default=None)


def _fps(r: dict, mode: str = "end_to_end") -> str:
    d = r[mode]
    return f"{d['fps']:.1f} FPS (spread {d['fps_min']:.1f}-{d['fps_max']:.1f})" if "fps_min" in d else f"{d['fps']:.1f} FPS"


def verdict(ok: bool, missed: str = "") -> str:
    """The last column of a target row: "met", or "missed" with how far."""
    return "met" if ok else "missed" + (f" ({missed})" if missed else "")


def _clock_measured(roof: dict) -> bool:
    return str(roof.get("clock_source", "")).startswith("measured")


def _roofline_row(results: list[dict], t: targets.IsaTargets) -> str:
    """The paper VGG16's INT8 engine against the ISA's INT8 roofline at the measured clock: the no-seg
    default INT8 bundle (else any variant's) on its fastest engine (engine only)."""
    goal = t.paper_int8_roofline
    label = f"paper VGG16 INT8 engine time against the {t.int8_kind} roofline at the measured clock"
    pool = [r for r in results if _ours(r) and _default_int8(r) and (r.get("roofline") or {}).get("fraction") is not None
            and "engine_only" in r]
    pool = [r for r in pool if r["variant"] == "no-seg"] or pool
    best = max(pool, key=lambda r: r["engine_only"]["fps"], default=None)
    if best is None:
        return f"| {label} | >= {goal:.0%} | not measured | - |"
    roof = best["roofline"]
    figure = (f"{100 * roof['fraction']:.1f} % of {roof['peak_gmacs']:.0f} GMAC/s ({roof['kind']}) at "
              f"{roof['clock_ghz']:.2f} GHz ({roof['clock_source']}); {best['variant']} {best['engine']}, engine p50 "
              f"{best['engine_only']['p50_ms']:.2f} ms")
    if roof["kind"] != t.int8_kind:
        state = f"missed (ran {roof['kind']} kernels, not {t.int8_kind})"
    elif not _clock_measured(roof):
        state = "not read: the clock was not measured (the roofline is at the nominal clock)"
    else:
        state = verdict(roof["fraction"] >= goal, f"{roof['fraction'] / goal:.0%} of goal")
    return f"| {label} | >= {goal:.0%} | {figure} | {state} |"


def _family_row(report: dict, family: dict | None, t: targets.IsaTargets) -> str:
    """The VGG16-family bundle with the lowest end-to-end p99 (the paper preset's bundles and vgg_widths.py's
    narrower ones), against the ISA's p99 goal; speed only."""
    goal = t.family_p99_ms
    label = ("a VGG16-family bundle, end-to-end p99 (speed only: accuracy within 5 % of VGG16 is not measured, "
             "the paper VGG16 trains on a GPU only)")
    pool = [("paper " + r["variant"], r) for r in report["results"] if _ours(r) and r["end_to_end"].get("p99_ms")]
    if family is not None and not cpu_kind.is_capped(family):
        pool += family_cases(family)
    if not pool:
        return f"| {label} | <= {goal:.0f} ms | not measured | - |"
    name, best = min(pool, key=lambda c: c[1]["end_to_end"]["p99_ms"])
    p99 = best["end_to_end"]["p99_ms"]
    return (f"| {label} | <= {goal:.0f} ms | {p99:.1f} ms ({name} {best['precision']}, {best['engine']}; "
            f"{_fps(best)}) | {verdict(p99 <= goal, f'{p99 / goal:.1f}x the goal')} |")


def targets_table(report: dict, family: dict | None = None) -> str:
    """The targets of the report's ISA class against its figures; none for a capped report (an estimate)."""
    cpu = report["machine"]["cpu"]
    if cpu_kind.is_capped(report):
        return (f"A kernel-level estimate (oneDNN capped to {cpu['isa_cap']} on this machine's cores): no target is "
                "read off it.")
    isa = cpu_kind.isa(cpu)
    t = targets.for_isa(isa)
    if t is None:
        return f"No targets are set for the ISA class {isa} (`benchmarks/targets.py`): the figures below are the record."
    results = report["results"]
    rows = [f"The targets of {isa} ({t.source}; `benchmarks/targets.py`).", "",
            "| target | goal | measured (median of the windows, spread) | |", "|---|---|---|---|"]
    for variant, goal in t.fps.items():
        label = VARIANT_LABELS.get(variant, f"{variant}, best INT8 engine, end to end")
        best = _best(results, variant, int8_default=True)
        if best is None:
            rows.append(f"| {label} | >= {goal:.0f} FPS | not measured | - |")
            continue
        fps = best["end_to_end"]["fps"]
        rows.append(f"| {label} | >= {goal:.0f} FPS | {_fps(best)} ({best['engine']}) | "
                    f"{verdict(fps >= goal, f'{fps / goal:.0%} of goal')} |")
    for key, goal in t.peers.items():
        label = PEER_LABELS.get(key, key)
        best = _best([r for r in results if key in r.get("end_to_end", {})])
        ratio = best["end_to_end"].get(key) if best else None
        if ratio is None:
            rows.append(f"| {label} | >= {goal}x | not measured | - |")
        else:
            rows.append(f"| {label} | >= {goal}x | {ratio:.2f}x ({best['variant']} {best['precision']} "
                        f"{best['engine']}) | {verdict(ratio >= goal)} |")
    ours = [r for r in results if _ours(r)]
    if ours and t.tick_ms is not None:
        ms = [r["end_to_end"]["preprocess_ms"] + r["end_to_end"]["postprocess_ms"] for r in ours]
        rows.append(f"| preprocessing + post-processing per tick, every case of the runtime | <= {t.tick_ms} ms | "
                    f"{min(ms):.2f} - {max(ms):.2f} ms | {verdict(max(ms) <= t.tick_ms)} |")
        deployed = [b for b in (_best(results, v, int8_default=True) for v in ("no-seg", "ego-only", "full")) if b]
        if deployed:
            tick = {b["variant"]: b["end_to_end"]["preprocess_ms"] + b["end_to_end"]["postprocess_ms"] for b in deployed}
            parts = ", ".join(f"{v} {x:.2f}" for v, x in tick.items())
            over = ", ".join(v for v, x in tick.items() if x > t.tick_ms)
            rows.append(f"| the same, default INT8 bundles on their fastest engine (the full variant's post-processing "
                        f"includes its class map) | <= {t.tick_ms} ms | {parts} ms | {verdict(not over, over)} |")
    if ours and t.tick_share is not None:
        shares = [r["end_to_end"]["preprocess_share"] + r["end_to_end"]["postprocess_share"] for r in ours]
        rows.append(f"| preprocessing + post-processing share of end-to-end time | <= {t.tick_share:.0%} | "
                    f"{100 * min(shares):.1f} - {100 * max(shares):.1f} % | {verdict(max(shares) <= t.tick_share)} |")
    if t.paper_int8_roofline is not None:
        rows.append(_roofline_row(results, t))
    if t.family_p99_ms is not None:
        rows.append(_family_row(report, family, t))
    if len(rows) == 4:
        rows.append("| none for the paper preset (the edge models' targets: EDGE.md) | | | |")
    return "\n".join(rows)


def estimate_table(capped: dict) -> str:
    """A capped run's figures beside the targets a real CPU of the capped ISA has: an estimate, no verdict."""
    cpu = capped["machine"]["cpu"]
    isa = cpu_isa(cpu["flags"])  # the flags under the cap: the ISA the run stands for
    t = targets.for_isa(isa)
    results = [r for r in capped["results"] if "end_to_end" in r]
    rows = [f"| figure (an estimate of {isa}, not a measurement of such a CPU) | estimate | that ISA's target "
            "(not claimed) |", "|---|---|---|"]
    ours = [r for r in results if not r["engine"].startswith("torch") and r.get("precision") == "int8"
            and (r.get("roofline") or {}).get("fraction") is not None]
    best = max(ours, key=lambda r: r["engine_only"]["fps"] if "engine_only" in r else 0.0, default=None)
    goal = f">= {t.paper_int8_roofline:.0%}" if t and t.paper_int8_roofline else "none set"
    if best is None:
        rows.append(f"| best INT8 engine against the INT8 roofline | not measured | {goal} |")
    else:
        roof = best["roofline"]
        rows.append(f"| best INT8 engine against the INT8 roofline (whole graph's multiply-adds over the engine-only "
                    f"p50) | {100 * roof['fraction']:.1f} % of {roof['peak_gmacs']:.0f} GMAC/s ({roof['kind']}) "
                    f"({best['variant']} {best['engine']}, engine {_fps(best, 'engine_only')}) | {goal} |")
    key = "x_torch_compile_bf16"
    goal = f">= {t.peers[key]}x" if t and key in t.peers else "none set"
    peer = _best([r for r in results if key in r["end_to_end"]])
    if peer is None:
        rows.append(f"| {PEER_LABELS[key]} | not measured | {goal} |")
    else:
        rows.append(f"| {PEER_LABELS[key]} | {peer['end_to_end'][key]:.2f}x ({peer['variant']} {peer['precision']} "
                    f"{peer['engine']}, {_fps(peer)}) | {goal} |")
    return "\n".join(rows)


def kernels_table(report: dict) -> str:
    rows = ["| bundle | engine | conv kernels that ran | integer convs | ISA | roofline (engine p50) | clock | basis | "
            "warning |", "|---|---|---|---|---|---|---|---|---|"]
    isa = cpu_isa(report["machine"]["cpu"]["flags"])
    for r in report["results"]:
        if "error" in r:
            continue
        k = r.get("kernels") or {}
        roof = r.get("roofline") or {}
        prims = ", ".join(f"{p} x{n}" for p, n in (k.get("conv_primitives") or {}).items()) or "-"
        frac = (f"{100 * roof['fraction']:.1f} % of {roof['peak_gmacs']:.0f} GMAC/s ({roof['kind']})"
                if roof.get("fraction") is not None else "-")
        clock = (f"{roof['clock_ghz']:.2f} GHz {'measured' if _clock_measured(roof) else 'nominal'}"
                 if roof.get("clock_ghz") else "-")
        conv = f"{k.get('conv_integer')}/{k.get('conv_layers')}" if k.get("conv_layers") is not None else "-"
        rows.append(f"| {r['variant']} {r['precision']}{_recipe(r)} | {r['engine']} | {prims} | {conv} | "
                    f"{k.get('isa', isa)} | {frac} | {clock} | {roof.get('basis', '-')} | {k.get('warning') or ''} |")
    return "\n".join(rows)


def _recipe(r: dict) -> str:
    q = r.get("quantization") or {}
    if r.get("precision") != "int8" or not q:
        return ""
    return f" ({q.get('activation_type')}{', sym' if q.get('activation_symmetric') else ''})"


def compile_table(report: dict) -> str:
    rows = ["| torch peer | variant | compile + warm-up s | graphs compiled | warm-up passes | stable | PT2E quantise s |",
            "|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        c = (r.get("engine_settings") or {}).get("compile")
        if not c:
            continue
        rows.append(f"| {r['engine']} | {r['variant']} | {c['compile_s']:.1f} | {c['graphs_compiled']} | "
                    f"{c['warm_up_passes']} | {c['stable']} | {c.get('quantise_s', 0):.1f} |")
    return "\n".join(rows)


def auto_table(auto: dict) -> str:
    rows = ["| bundle | picked | trial (median ms per inference) | end-to-end FPS |", "|---|---|---|---|"]
    for r in auto["results"]:
        if "error" in r:
            rows.append(f"| {Path(r['bundle']).name} | error: {r['error'][:80]} | | |")
            continue
        a = r.get("auto") or {}
        trial = ", ".join(f"{k} {v:.1f}" for k, v in sorted((a.get("timings_ms") or {}).items(), key=lambda kv: kv[1]))
        rows.append(f"| {Path(r['bundle']).name} | {a.get('engine', '?')} | {trial} | {_fps(r)} |")
    return "\n".join(rows)


def ceiling_table(ceiling: dict, report: dict) -> str:
    """Each default INT8 bundle's convolutions in the graph against the same convolutions alone
    (benchmarks/conv_ceiling.py), beside the engine time each FPS / PT2E target of the ISA leaves in this run."""
    t = targets.for_isa(cpu_kind.isa(report["machine"]["cpu"]))
    goals = t.fps if t else {}
    pt2e_goal = (t.peers if t else {}).get("x_torch_pt2e_int8")
    rows = [f"| bundle | engine p50, this run | engine budget: FPS goal | engine budget: {pt2e_goal or '-'}x PT2E | "
            "convolutions in the graph | the same alone | graph / alone | in the graph, G MAC/s (of nominal peak) | "
            "fastest alone, G MAC/s (of nominal peak) | all convolutions at the fastest rate | other layers |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    results = report.get("results", [])
    for c in ceiling.get("reports", []):
        s, peak, variant = c["summary"], c["peak_macs_per_s"], c.get("variant")
        case = next((r for r in results if Path(r.get("bundle", "")).name == Path(c.get("bundle", "?")).name
                     and r["engine"] == "openvino" and "end_to_end" in r), None)
        pt2e = next((r for r in results if r["engine"] == "torch-pt2e-int8" and r.get("variant") == variant
                     and "end_to_end" in r), None)
        engine = budget = budget_pt2e = "-"
        if case is not None:
            e2e = case["end_to_end"]
            tick = e2e["preprocess_ms"] + e2e["postprocess_ms"]
            engine = f"{case['engine_only']['p50_ms']:.2f} ms" if "engine_only" in case else "-"
            if variant in goals:
                budget = f"{1e3 / goals[variant] - tick:.2f} ms ({goals[variant]:.0f} FPS - {tick:.2f} tick)"
            if pt2e is not None and pt2e_goal:
                budget_pt2e = f"{1e3 / (pt2e_goal * pt2e['end_to_end']['fps']) - tick:.2f} ms"
        rows.append(
            f"| {variant} ({Path(c.get('bundle', '?')).name}) | {engine} | {budget} | {budget_pt2e} "
            f"| {s['graph_ms']:.2f} ms | {s['alone_ms']:.2f} ms | {s['graph_ms'] / s['alone_ms']:.2f} "
            f"| {s['macs'] / s['graph_ms'] / 1e6:.0f} ({s['macs'] / s['graph_ms'] * 1e3 / peak:.0%}) "
            f"| {s['best_alone_gmacs']:.0f} ({s['best_alone_gmacs'] * 1e9 / peak:.0%}, {s['best_alone']}) "
            f"| {s['floor_ms_at_best_rate']:.2f} ms | {s['graph_layers_ms'] - s['graph_ms']:.2f} ms |")
    return "\n".join(rows)


# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA names) -> the CPUs whose kernels a capped run stands for.
CAP_CPUS = {
    "AVX512_CORE_BF16": "a CPU with AVX-512 VNNI and BF16 but no AMX, such as an AMD EPYC (Zen 4)",
    "AVX512_CORE_VNNI": "a CPU with AVX-512 VNNI but no BF16 or AMX, such as an Intel Xeon of the Cascade Lake or Ice Lake generation",
    "AVX512_CORE": "a CPU with AVX-512 but no VNNI, such as an Intel Xeon of the Skylake generation",
    "AVX2_VNNI": "a CPU with AVX2 and AVX-VNNI but no AVX-512, such as an Intel Core of the Alder Lake generation",
    "AVX2": "a CPU with AVX2 only, such as an AMD EPYC of the Zen 2 or Zen 3 generation",
}


def cap_description(cap: str) -> str:
    """Which CPUs a run with oneDNN capped to ``cap`` stands for."""
    return CAP_CPUS.get(str(cap).upper(), f"a CPU whose best ISA is {cap}")


def cap_calibration(cap: str) -> str:
    """What is known of the proxy's bias for ``cap`` (appended to a sentence); no figure: a measurement on
    the real CPU belongs to its own section."""
    if str(cap).upper() == "AVX512_CORE_BF16":
        return "; Zen 4 also issues 512-bit operations on 256-bit units (a real Zen 4's own section, where there is one, is the measurement)"
    return ""


def clock_text(report: dict) -> str:
    """The clock the cases' cores ran at under load (plop-bench's spin-loop probe after each case), or the
    nominal clock the report's rooflines were read at where it has no measurement."""
    m = report["machine"]
    ghz = [r["clock"]["ghz"] for r in report["results"] if isinstance(r.get("clock"), dict) and r["clock"].get("ghz")]
    if ghz:
        return (f"clock under load {min(ghz):.2f} - {max(ghz):.2f} GHz (measured after each case: "
                f"{next(r['clock']['method'] for r in report['results'] if isinstance(r.get('clock'), dict))})")
    return (f"clock under load not measured (a report from before the clock probe): rooflines at the nominal "
            f"{m.get('clock_ghz')} GHz ({m.get('clock_source')})")


def kernels_text(report: dict) -> str:
    """The convolution kernel most layers of each case ran, counted by engine."""
    by: dict[str, dict[str, int]] = {}
    for r in report["results"]:
        k = r.get("kernels")
        if "error" in r or not isinstance(k, dict) or "error" in k:
            continue
        table = by.setdefault(r["engine"], {})
        prim = main_primitive(k)
        table[prim] = table.get(prim, 0) + 1
    return "; ".join(f"{engine} " + ", ".join(f"{p} ({n} case{'s' if n > 1 else ''})" for p, n in table.items())
                     for engine, table in by.items()) or "not reported"


def machine_line(report: dict) -> str:
    """ISA class, model, flags, clock under load and the kernels that ran, as a section's first line says them."""
    cpu = report["machine"]["cpu"]
    return (f"**{cpu_kind.label(cpu)}**: ISA class `{cpu_kind.isa(cpu)}`, model {cpu['model']}, "
            f"{cpu['logical_cpus']} logical CPUs, flags {', '.join(cpu_kind.native_flags(cpu)) or 'none'}; "
            f"{clock_text(report)}; convolution kernels that ran: {kernels_text(report)}.")


def settings_text(report: dict) -> str:
    s, m = report["settings"], report["machine"]
    loads = [r["load_average"]["before"][0] for r in report["results"] if (r.get("load_average") or {}).get("before")]
    inputs = report["results"][0].get("inputs_from", "?") if report["results"] else "?"
    text = (f"Settings: {s['threads']} threads pinned to cores {s['cores']}, warm-up {s['warmup']} s, {s['duration']} s "
            f"measured per case and mode in {s.get('repeats', 1)} alternating windows (end to end, engine only, end "
            f"to end, ...; FPS = median of the windows, spread = min-max), inputs replayed from drive logs ({inputs}); "
            f"the tick's loops ran {m.get('tick_kernels', 'numpy')} (`plop_runtime.tick_loops`).")
    if loads:
        text += (f" Load average (1 min) at the start of the cases: {min(loads):.1f} - {max(loads):.1f} (a shared "
                 "machine: compare ratios within this run).")
    return text


def machine_section(folder: Path) -> list[str]:
    """One CPU kind's section of RESULTS.md, from the reports in ``folder`` (empty if it has no results.json)."""
    report = _load(folder / PAPER)
    if report is None:
        return []
    commands = _load(folder / COMMANDS) or {}
    family = _load(folder / FAMILY)
    title = cpu_kind.label(report["machine"]["cpu"])
    text = [f"## {title}", "",
            machine_line(report), "",
            f"Measured {report['created']} by `{commands.get(PAPER, '?')}`; raw reports in `{repo_path(folder)}/`"
            + (f" (chart: `{repo_path(folder / 'fps.png')}`)" if (folder / "fps.png").is_file() else "") + ". "
            + settings_text(report), "",
            f"### Targets ({cpu_kind.isa(report['machine']['cpu'])})", "",
            targets_table(report, family), "",
            "### All cases", "",
            "e2e = raw frame in (sweep rasterised, image resized, tracks encoded) to ranked, sampled trajectories "
            "out; engine = the inference call alone on prepared feeds; the tick = pre + engine + checks + post + "
            "other (`plop-bench`'s parts of the mean end-to-end tick). `x eager` / `x compile` / `x pt2e`: "
            "end-to-end FPS over the PyTorch peer of the same variant run through the same Predictor in the same "
            "run. `kernel`: the convolution primitive most layers ran; `roofline`: multiply-adds (counted at "
            "export) over the engine-only p50, as a share of the peak of the kernel kind that ran on the pinned "
            "cores at the clock given (measured under load, else nominal). `compile s`: torch.compile / PT2E "
            "compile and warm-up, reported apart from the timed loop.", "",
            format_markdown(report),
            "### Kernels that ran and the roofline", "",
            "Peaks (MAC per cycle per core): AMX INT8 1024, AMX BF16 512, AVX-512 VNNI INT8 128 (two FMA ports), "
            "AVX-512 BF16 64, AVX-512 FP32 32, AVX2 VNNI INT8 64, AVX2 FP32 16. The torch peers' kinds are assumed "
            "from their precision and this CPU's best ISA (oneDNN), not read.", "",
            kernels_table(report), ""]
    if compile_table(report).count("\n") > 1:
        text += ["### torch.compile and PT2E: compile time, kept out of the timed loop", "", compile_table(report), ""]
    auto = _load(folder / AUTO)
    if auto:
        text += ["### engine=\"auto\"", "", f"Measured {auto['created']} by `{commands.get(AUTO, '?')}`.", "",
                 auto_table(auto), ""]
    recipes = _load(folder / RECIPES)
    if recipes:
        text += ["### INT8 recipes: recipe x engine x ISA", "", recipes_markdown(recipes), ""]
    ceiling = _load(folder / CEILING)
    if ceiling:
        text += ["### Is the engine the limit? Each convolution alone", "",
                 f"Measured {ceiling['created']} by `{ceiling['command']}`, after the cases above: every quantised "
                 "convolution of the default INT8 bundles cut out of the graph with its own weights and "
                 "quantisation parameters and timed alone in OpenVINO (input and weights hot, nothing before or after "
                 "it), in rounds alternating with the whole graph; both sides are OpenVINO's per-layer counters "
                 "(PERF_COUNT, which make small layers slower than in an unprofiled call). Graph / alone near 1: "
                 "the graph costs its convolutions nothing; what is left is the kernel at each shape. The engine "
                 "budgets are what a target of this ISA leaves for the engine after this run's tick (pre + post) of "
                 "the same case: 1000 / goal FPS - tick, and for the PT2E target, the PT2E peer's end-to-end time / "
                 "the goal - tick.", "",
                 ceiling_table(ceiling, report), ""]
    if family:
        text += ["### The VGG16 family at reduced widths (`benchmarks/vgg_widths.py`)", "",
                 f"Measured {family['created']} by `{family.get('command', '?')}`. " + family.get("about", ""), "",
                 family_table(family), ""]
    capped = _load(folder / CAPPED)
    if capped:
        cap = capped["machine"]["cpu"].get("isa_cap") or "?"
        text += [f"### A kernel-level estimate, not a measurement: oneDNN capped to {cap} on this machine", "",
                 f"Measured {capped['created']} by `{commands.get(CAPPED, '?')}`: the bundles and torch peers in a run "
                 f"of their own with `plop-bench --max-isa {cap}` (ONEDNN_MAX_CPU_ISA and OV_CPU_MAX_ISA, set before "
                 f"any engine loads): OpenVINO and torch then run the kernels of {cap_description(cap)}; ONNX Runtime "
                 "(MLAS) is not capped and runs the kernels of the real CPU. An estimate of the kernels alone: its "
                 f"cores, caches and clocks are this machine's{cap_calibration(cap)}. No target is read off it: "
                 "the targets column gives what a real CPU of that ISA is held to. Raw report: "
                 f"`{repo_path(folder / CAPPED)}`.", "",
                 estimate_table(capped), "", format_markdown(capped), "", kernels_table(capped), ""]
    others = sorted(p.name for p in folder.glob("*.json") if p.name not in (PAPER, AUTO, CAPPED, CEILING, RECIPES,
                                                                            FAMILY, COMMANDS))
    if others:
        text += [f"Other reports of this machine in the folder (earlier single runs, not tabled here): "
                 f"{', '.join(f'`{n}`' for n in others)}.", ""]
    return text


def build(root: Path = cpu_kind.ROOT) -> str:
    """RESULTS.md: the rules, the list of machines, one section per machine folder under ``root``."""
    intro = ["# Benchmark results", "",
             "One section per CPU kind measured, each from that machine's own reports (`benchmarks/machines/<ISA "
             "class>-<CPU model>/`, written by `make bench` on it: `benchmarks/run_paper.sh`, which adds or replaces "
             "that machine's section and keeps the others). Targets are read per ISA class (`benchmarks/targets.py`); "
             "a run with the ISA capped (`plop-bench --max-isa`) is labelled a kernel-level estimate and never read "
             "against a target. Where the time goes and what was tried: `benchmarks/PROFILE.md`. The edge models: "
             "`benchmarks/EDGE.md`.", "",
             "The timed end-to-end loop is `Predictor.step(frame)` over the preloaded drive; at its end the predictor "
             "is reset and re-primed untimed with 19 frames, so every timed tick has a full 20-frame history (steady "
             "driving). Engine only = `runner.infer` on feeds prepared from every 5th frame of the same drive.", ""]
    return cpu_kind.document(intro, machine_section, root)


def record_command(folder: Path, command: str, names: tuple[str, ...] = (PAPER, AUTO, CAPPED)) -> None:
    """Write ``command`` into ``folder``/commands.json as the command of each of ``names`` present there."""
    path = folder / COMMANDS
    commands = _load(path) or {}
    commands.update({name: command for name in names if (folder / name).is_file()})
    path.write_text(json.dumps(dict(sorted(commands.items())), indent=2) + "\n")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=str(cpu_kind.ROOT), help="the folder of machine folders")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "RESULTS.md"))
    p.add_argument("--machine", default=None, help="a machine folder whose plop-bench reports --command wrote")
    p.add_argument("--command", default=None, help="the command that wrote --machine's reports")
    args = p.parse_args(argv)
    if (args.machine is None) != (args.command is None):
        p.error("--machine and --command go together")
    if args.machine:
        record_command(Path(args.machine), args.command)
    Path(args.out).write_text(build(Path(args.root)))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
