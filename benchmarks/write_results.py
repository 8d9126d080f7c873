"""Turn plop-bench JSON reports into benchmarks/RESULTS.md: machine, command, targets, every case.

    python -m benchmarks.write_results benchmarks/results.json --out benchmarks/RESULTS.md --command "..." \\
        [--extra more.json ...] [--auto benchmarks/results_auto.json] [--recipes benchmarks/recipes.json] \\
        [--capped benchmarks/results_noamx.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from plop_runtime.tools.bench import format_markdown

from .recipes import markdown as recipes_markdown
from .targets import FPS_TARGETS, PEER_TARGETS

FPS_ROWS = (  # (variant, label) of the FPS targets, in the table's order
    ("no-seg", "no-seg (ego + neighbours), best INT8 engine, end to end"),
    ("full", "full (with segmentation), best INT8 engine, end to end"),
    ("ego-only", "ego-only, best INT8 engine, end to end"),
)
PEER_ROWS = (  # (x_torch_* field, label) of the PyTorch-peer targets
    ("x_torch_eager", "best bundle against PyTorch eager FP32, same run"),
    ("x_torch_compile_bf16", "best bundle against torch.compile BF16 (fair), same run"),
    ("x_torch_pt2e_int8", "best bundle against PT2E INT8 + torch.compile, same run"),
)
DEFAULT_RECIPE = "quint8"


def _default_int8(r: dict) -> bool:
    q = r.get("quantization") or {}
    return r.get("precision") == "int8" and q.get("activation_type", DEFAULT_RECIPE) == DEFAULT_RECIPE


def _best(results: list[dict], variant: str | None = None, int8_default: bool = False) -> dict | None:
    pool = [r for r in results if "end_to_end" in r and not r["engine"].startswith("torch")
            and (variant is None or r["variant"] == variant) and (not int8_default or _default_int8(r))]
    return max(pool, key=lambda r: r["end_to_end"]["fps"], default=None)


def _fps(r: dict, mode: str = "end_to_end") -> str:
    d = r[mode]
    return f"{d['fps']:.1f} FPS (spread {d['fps_min']:.1f}-{d['fps_max']:.1f})" if "fps_min" in d else f"{d['fps']:.1f} FPS"


def targets_table(report: dict) -> str:
    results = report["results"]
    rows = ["| target | goal | measured (median of the windows, spread) | met |", "|---|---|---|---|"]
    for variant, label in FPS_ROWS:
        goal = FPS_TARGETS[variant]
        best = _best(results, variant, int8_default=True)
        if best is None:
            rows.append(f"| {label} | >= {goal:.0f} FPS | not measured | - |")
            continue
        fps = best["end_to_end"]["fps"]
        rows.append(f"| {label} | >= {goal:.0f} FPS | {_fps(best)} ({best['engine']}) | "
                    f"{'yes' if fps >= goal else f'no ({fps / goal:.0%} of goal)'} |")
    for key, label in PEER_ROWS:
        goal = PEER_TARGETS[key]
        best = _best([r for r in results if key in r.get("end_to_end", {})])
        ratio = best["end_to_end"].get(key) if best else None
        if ratio is None:
            rows.append(f"| {label} | >= {goal}x | not measured | - |")
        else:
            rows.append(f"| {label} | >= {goal}x | {ratio:.2f}x ({best['variant']} {best['precision']} "
                        f"{best['engine']}) | {'yes' if ratio >= goal else 'no'} |")
    ours = [r for r in results if "end_to_end" in r and not r["engine"].startswith("torch")]
    if ours:
        ms = [r["end_to_end"]["preprocess_ms"] + r["end_to_end"]["postprocess_ms"] for r in ours]
        shares = [r["end_to_end"]["preprocess_share"] + r["end_to_end"]["postprocess_share"] for r in ours]
        rows.append(f"| preprocessing + post-processing per tick, every case of the runtime | <= 1.5 ms | "
                    f"{min(ms):.2f} - {max(ms):.2f} ms | {'yes' if max(ms) <= 1.5 else 'no'} |")
        deployed = [b for b in (_best(results, v, int8_default=True) for v in ("no-seg", "ego-only", "full")) if b]
        if deployed:
            tick = {b["variant"]: b["end_to_end"]["preprocess_ms"] + b["end_to_end"]["postprocess_ms"] for b in deployed}
            parts = ", ".join(f"{v} {t:.2f}" for v, t in tick.items())
            rows.append(f"| the same, default INT8 bundles on their fastest engine (the full variant's post-processing "
                        f"includes its class map) | <= 1.5 ms | {parts} ms | "
                        f"{'yes' if max(tick.values()) <= 1.5 else 'no (' + ', '.join(v for v, t in tick.items() if t > 1.5) + ')'} |")
        rows.append(f"| preprocessing + post-processing share of end-to-end time | <= 10 % | {100 * min(shares):.1f} - "
                    f"{100 * max(shares):.1f} % | {'yes' if max(shares) <= 0.10 else 'no'} |")
    return "\n".join(rows)


def capped_targets_table(report: dict) -> str:
    """Issue 12's targets for a machine without AMX, read off a run with oneDNN capped below AMX."""
    results = [r for r in report["results"] if "end_to_end" in r]
    rows = ["| target | goal | measured | met |", "|---|---|---|---|"]
    ours = [r for r in results if not r["engine"].startswith("torch") and r.get("precision") == "int8"
            and (r.get("roofline") or {}).get("fraction") is not None]
    best = max(ours, key=lambda r: r["engine_only"]["fps"] if "engine_only" in r else 0.0, default=None)  # best engine
    if best is None:
        rows.append("| best INT8 engine within 1.5x of the INT8 roofline | >= 67 % of peak | not measured | - |")
    else:
        roof = best["roofline"]
        rows.append(f"| best INT8 engine within 1.5x of the INT8 roofline (whole graph's multiply-adds over the "
                    f"engine-only p50) | >= 67 % of {roof['peak_gmacs']:.0f} GMAC/s ({roof['kind']}) | "
                    f"{100 * roof['fraction']:.1f} % = {1 / roof['fraction']:.2f}x the roofline time "
                    f"({best['variant']} {best['engine']}, engine {_fps(best, 'engine_only')}) | "
                    f"{'yes' if roof['fraction'] >= 1 / 1.5 else 'no'} |")
    key, label = PEER_ROWS[1]
    goal = PEER_TARGETS[key]
    peer = _best([r for r in results if key in r["end_to_end"]])
    if peer is None:
        rows.append(f"| {label} | >= {goal}x | not measured | - |")
    else:
        ratio = peer["end_to_end"][key]
        rows.append(f"| {label} | >= {goal}x | {ratio:.2f}x "
                    f"({peer['variant']} {peer['precision']} {peer['engine']}, {_fps(peer)}) | "
                    f"{'yes' if ratio >= goal else 'no'} |")
    return "\n".join(rows)


def kernels_table(report: dict) -> str:
    rows = ["| bundle | engine | conv kernels that ran | integer convs | roofline (engine p50) | basis | warning |",
            "|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        if "error" in r:
            continue
        k = r.get("kernels") or {}
        roof = r.get("roofline") or {}
        prims = ", ".join(f"{p} x{n}" for p, n in (k.get("conv_primitives") or {}).items()) or "-"
        frac = (f"{100 * roof['fraction']:.1f} % of {roof['peak_gmacs']:.0f} GMAC/s ({roof['kind']})"
                if roof.get("fraction") is not None else "-")
        conv = f"{k.get('conv_integer')}/{k.get('conv_layers')}" if k.get("conv_layers") is not None else "-"
        rows.append(f"| {r['variant']} {r['precision']}{_recipe(r)} | {r['engine']} | {prims} | {conv} | {frac} | "
                    f"{roof.get('basis', '-')} | {k.get('warning') or ''} |")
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


def recipes_table(recipes: dict) -> str:
    return recipes_markdown(recipes)


def ceiling_table(ceiling: dict, report: dict) -> str:
    """Each default INT8 bundle's convolutions in the graph against the same convolutions alone
    (benchmarks/conv_ceiling.py), beside the engine time each FPS / PT2E target leaves in this run."""
    goals, pt2e_goal = FPS_TARGETS, PEER_TARGETS["x_torch_pt2e_int8"]
    rows = [f"| bundle | engine p50, this run | engine budget: FPS goal | engine budget: {pt2e_goal}x PT2E | convolutions in "
            "the graph | the same alone | graph / alone | in the graph, G MAC/s (of nominal peak) | fastest alone, "
            "G MAC/s (of nominal peak) | all convolutions at the fastest rate | other layers |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    results = report.get("results", [])
    for c in ceiling.get("reports", []):
        s, peak, variant = c["summary"], c["peak_macs_per_s"], c.get("variant")
        case = next((r for r in results if Path(r.get("bundle", "")).name == Path(c.get("bundle", "?")).name
                     and r["engine"] == "openvino"
                     and "end_to_end" in r), None)
        pt2e = next((r for r in results if r["engine"] == "torch-pt2e-int8" and r.get("variant") == variant
                     and "end_to_end" in r), None)
        engine = budget = budget_pt2e = "-"
        if case is not None:
            e2e = case["end_to_end"]
            tick = e2e["preprocess_ms"] + e2e["postprocess_ms"]
            engine = f"{case['engine_only']['p50_ms']:.2f} ms" if "engine_only" in case else "-"
            if variant in goals:
                budget = f"{1e3 / goals[variant] - tick:.2f} ms ({goals[variant]:.0f} FPS - {tick:.2f} tick)"
            if pt2e is not None:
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
    the real CPU belongs to its own report."""
    if str(cap).upper() == "AVX512_CORE_BF16":
        return "; Zen 4 also issues 512-bit operations on 256-bit units"
    return ""


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("report")
    p.add_argument("--extra", nargs="*", default=[], help="more plop-bench reports of the same run, appended as cases")
    p.add_argument("--out", required=True)
    p.add_argument("--command", required=True, help="the command that produced the report")
    p.add_argument("--auto", default=None, help="plop-bench report of --engine auto")
    p.add_argument("--recipes", default=None, help="benchmarks/recipes.py report (recipe x engine x ISA)")
    p.add_argument("--ceiling", default=None, help="benchmarks/conv_ceiling.py report of the same run's INT8 bundles")
    p.add_argument("--capped", default=None, help="plop-bench report of the same bundles run with --max-isa (a CPU "
                                                  "without AMX, emulated by capping oneDNN on this one)")
    args = p.parse_args()
    report = json.loads(Path(args.report).read_text())
    for extra in args.extra:
        report["results"] += json.loads(Path(extra).read_text())["results"]
    cpu = report["machine"]["cpu"]
    m = report["machine"]
    s = report["settings"]
    loads = [r.get("load_average", {}).get("before", [None])[0] for r in report["results"] if "load_average" in r]
    loads = [x for x in loads if x is not None]
    text = [
        "# Benchmark results",
        "",
        f"Measured {report['created']} by `{args.command}` (raw report: `benchmarks/results.json`, chart: "
        "`benchmarks/fps.png`). Where the time goes and what was tried: `benchmarks/PROFILE.md`.",
        "",
        f"Machine: {cpu['model']}, {cpu['logical_cpus']} logical CPUs, flags: {', '.join(cpu['flags']) or 'none'}; "
        f"clock {m.get('clock_ghz')} GHz ({m.get('clock_source')}); the tick's loops (sweep cells, BEV "
        f"binning, image normalisation, track windows, output checks and ranking, class map) ran "
        f"{m.get('tick_kernels', 'numpy')} (`plop_runtime.tick_loops`). "
        f"Settings: {s['threads']} threads pinned to cores {s['cores']}, warm-up {s['warmup']} s, "
        f"{s['duration']} s measured per case and mode in {s.get('repeats', 1)} alternating windows "
        f"(end to end, engine only, end to end, ...; FPS = median of the windows, spread = min-max), "
        f"inputs replayed from drive logs ({report['results'][0].get('inputs_from', '?') if report['results'] else '?'}). "
        f"Load average (1 min) at the start of the cases: {min(loads):.1f} - {max(loads):.1f} "
        "(a shared machine: compare ratios within this run)." if loads else "",
        "",
        "The timed end-to-end loop is `Predictor.step(frame)` over the preloaded drive; at its end the predictor is "
        "reset and re-primed untimed with 19 frames, so every timed tick has a full 20-frame history (steady "
        "driving). Engine only = `runner.infer` on feeds prepared from every 5th frame of the same drive.",
        "",
        "## Targets (issue 12, AMX machine)",
        "",
        targets_table(report),
        "",
        "## All cases",
        "",
        "e2e = raw frame in (sweep rasterised, image resized, tracks encoded) to ranked, sampled trajectories out; "
        "engine = the inference call alone on prepared feeds. `x eager` / `x compile` / `x pt2e`: end-to-end FPS over "
        "the PyTorch peer of the same variant run through the same Predictor in the same run. `kernel`: the "
        "convolution primitive most layers ran; `roofline`: multiply-adds (counted at export) over the engine-only "
        "p50, as a share of the peak of the kernel kind that ran on the pinned cores at the stated clock. "
        "`compile s`: torch.compile / PT2E compile and warm-up, reported apart from the timed loop.",
        "",
        format_markdown(report),
        "## Kernels that ran and the roofline",
        "",
        "Peaks (MAC per cycle per core): AMX INT8 1024, AMX BF16 512, AVX-512 VNNI INT8 128 (two FMA ports), "
        "AVX-512 BF16 64, AVX-512 FP32 32, AVX2 VNNI INT8 64, AVX2 FP32 16. The torch peers' kinds are assumed from "
        "their precision and this CPU's best ISA (oneDNN), not read.",
        "",
        kernels_table(report),
        "",
        "## torch.compile and PT2E: compile time, kept out of the timed loop",
        "",
        compile_table(report),
        "",
    ]
    if args.auto and Path(args.auto).is_file():
        text += ["## engine=\"auto\"", "", auto_table(json.loads(Path(args.auto).read_text())), ""]
    if args.recipes and Path(args.recipes).is_file():
        text += ["## INT8 recipes: recipe x engine x ISA", "", recipes_table(json.loads(Path(args.recipes).read_text())), ""]
    if args.ceiling and Path(args.ceiling).is_file():
        ceiling = json.loads(Path(args.ceiling).read_text())
        text += ["## Is the engine the limit? Each convolution alone", "",
                 f"Measured {ceiling['created']} by `{ceiling['command']}`, after the cases above: every quantised "
                 "convolution of the default INT8 bundles cut out of the graph with its own weights and "
                 "quantisation parameters and timed alone in OpenVINO (input and weights hot, nothing before or after "
                 "it), in rounds alternating with the whole graph; both sides are OpenVINO's per-layer counters "
                 "(PERF_COUNT, which make small layers slower than in an unprofiled call). Graph / alone near 1: "
                 "the graph costs its convolutions nothing; what is left is the kernel at each shape. The engine "
                 "budgets are what a target leaves for the engine after this run's tick (pre + post) of the same "
                 f"case: 1000 / goal FPS - tick, and for {PEER_TARGETS['x_torch_pt2e_int8']}x PT2E, the PT2E peer's "
                 f"end-to-end time / {PEER_TARGETS['x_torch_pt2e_int8']} - tick.", "",
                 ceiling_table(ceiling, report), ""]
    if args.capped and Path(args.capped).is_file():
        capped = json.loads(Path(args.capped).read_text())
        cap = capped["machine"]["cpu"].get("isa_cap") or "?"
        text += [f"## Without AMX: oneDNN capped to {cap} on this machine (a proxy)", "",
                 f"Measured {capped['created']}: the no-seg INT8 bundle and the torch peers in a run of their own with "
                 f"`plop-bench --max-isa {cap}` "
                 "(ONEDNN_MAX_CPU_ISA and OV_CPU_MAX_ISA, set before any engine loads): OpenVINO and torch then run the "
                 f"kernels of {cap_description(cap)}; ONNX Runtime (MLAS) is not capped and runs the kernels of "
                 "the real CPU. A proxy, not such a CPU: its cores, caches and clocks are this one's"
                 f"{cap_calibration(cap)}. Raw report: `benchmarks/results_noamx.json`.", "",
                 capped_targets_table(capped), "", format_markdown(capped), "", kernels_table(capped), ""]
    Path(args.out).write_text("\n".join(text))


if __name__ == "__main__":
    main()
