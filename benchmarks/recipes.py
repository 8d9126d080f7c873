"""The INT8 recipe matrix: recipe x engine x ISA, engine time and the kernels that ran.

    python -m benchmarks.recipes --config paper --variant no-seg [--out JSON] \\
        --markdown benchmarks/RECIPES.md [--checkpoint CKPT] [--calib DATA] [--repeats 3] [--runs 10]

The JSON goes to this machine's folder by default (benchmarks/machines/<kind>/recipes.json, :mod:`benchmarks.cpu_kind`),
where RESULTS.md tables it in that machine's section.

One FP32 graph (the checkpoint pruned to the variant, or a seeded initialisation of the config:
speed does not depend on the weights) is quantised with each recipe of :data:`RECIPES` (the
static QDQ recipe of ``plop_export.quantize`` with the activation type, activation symmetry and
weight granularity varied; heads in float so that only the convolutions differ), then each graph
is timed on ONNX Runtime (this CPU's native ISA) and on OpenVINO with oneDNN capped to each ISA
this CPU has (``ONEDNN_MAX_CPU_ISA``: AMX, AVX-512 VNNI, AVX2 VNNI, AVX2), each engine/ISA in its
own process. Time: median and spread of ``--repeats`` repeats of ``--runs`` inferences each, after
a warm-up, all graphs of one engine/ISA interleaved in one process (same-run ratios), on the same feeds (a procedural drive through the runtime's InputBuilder). Kernels:
:mod:`plop_runtime.tools.engine_kernels` (OpenVINO runtime graph; ONNX Runtime profiler).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# name -> QuantConfig overrides; the first is the default recipe of plop_export.quantize.
RECIPES = {
    "u8-asym-perchannel (default)": {"activation_type": "quint8", "activation_symmetric": False, "per_channel": True},
    "u8-sym-perchannel": {"activation_type": "quint8", "activation_symmetric": True, "per_channel": True},
    "u8-asym-pertensor": {"activation_type": "quint8", "activation_symmetric": False, "per_channel": False},
    "s8-sym-perchannel": {"activation_type": "qint8", "activation_symmetric": True, "per_channel": True},
    "s8-asym-perchannel (previous default)": {"activation_type": "qint8", "activation_symmetric": False,
                                              "per_channel": True},
}
OV_ISAS = {  # label -> (ONEDNN_MAX_CPU_ISA value, cpu flag that must be present)
    "amx": ("AVX512_CORE_AMX", "amx_int8"),
    "avx512_vnni": ("AVX512_CORE_VNNI", "avx512_vnni"),
    "avx2_vnni": ("AVX2_VNNI", "avx_vnni"),
    "avx2": ("AVX2", "avx2"),
}


class _Samples:
    """A SampleSource over prepared feed dicts (what quantize() calibrates on)."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = feeds

    def __len__(self) -> int:
        return len(self.feeds)

    def model_inputs(self, i: int) -> dict[str, np.ndarray]:
        return self.feeds[i]


def _feeds(config, inputs: tuple[str, ...], count: int, data: str | None) -> list[dict[str, np.ndarray]]:
    from plop_runtime.tools.replay import load_frames, procedural_drive
    from plop_runtime.stream import InputBuilder

    frames = load_frames(data, count=count + 20) if data else procedural_drive(count + 20)
    builder = InputBuilder(config, with_neighbours="nbr_past" in inputs)
    out = []
    for k, frame in enumerate(frames):
        builder.push(frame)
        if k >= 19:
            built = builder.build().copy()
            out.append({n: built.feeds[n] for n in inputs})
    return out[:count]


def build_graphs(args, work: Path) -> tuple[dict[str, Path], Path, dict]:
    import torch

    from plop_deploy.checkpoint import load_checkpoint
    from plop_deploy.model import PLOP
    from plop_export.onnx_export import export_onnx
    from plop_export.prune import prune
    from plop_export.quantize import QuantConfig, quantize
    from plop_runtime.config import PLOPConfig

    if args.checkpoint:
        model, _ = load_checkpoint(args.checkpoint)
    else:
        torch.manual_seed(0)
        model = PLOP(PLOPConfig.preset(args.config)).eval()
    pruned = prune(model, args.variant)
    fp32 = work / "fp32.onnx"
    export_onnx(pruned, fp32)
    feeds = _feeds(model.config, pruned.inputs, args.calib_samples, args.calib)
    np.savez(work / "feeds.npz", **feeds[-1])
    graphs = {"fp32": fp32}
    timings = {}
    for name, overrides in RECIPES.items():
        path = work / (name.split(" ")[0] + ".onnx")
        t0 = time.perf_counter()
        quantize(fp32, path, QuantConfig(calib_samples=args.calib_samples, heads="float", **overrides),
                 calib=_Samples(feeds), progress=False)
        timings[name] = time.perf_counter() - t0
        graphs[name] = path
        print(f"quantised {name} in {timings[name]:.0f} s", flush=True)
    macs = pruned.report.flops_after / 2 if pruned.report else None
    return graphs, work / "feeds.npz", {"quantise_s": timings, "macs": macs, "config": model.config.name,
                                        "variant": pruned.variant}


def _runner(engine: str, graph: str, feeds: dict, threads: int, precision: str):
    """(run-once callable, kernel report) for one graph on one engine."""
    from plop_runtime.tools import engine_kernels as kernels

    if engine == "onnxruntime":
        import onnxruntime as ort

        from plop_runtime.engines.onnxruntime import session_options

        sess = ort.InferenceSession(graph, session_options(threads), providers=["CPUExecutionProvider"])
        feed = {i.name: feeds[i.name] for i in sess.get_inputs()}
        report = kernels.ort_report(Path(graph).read_bytes(), feed, precision, threads=threads, runs=2)
        return (lambda: sess.run(None, feed)), report
    import openvino as ov

    core = ov.Core()
    compiled = core.compile_model(core.read_model(graph), "CPU", {
        "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
        "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    feed = {p.get_any_name(): feeds[p.get_any_name()] for p in compiled.inputs}
    return (lambda: request.infer(feed)), kernels.openvino_report(compiled, precision)


def _child(engine: str, plan: list[list[str]], feeds_path: str, runs: int, repeats: int, threads: int) -> dict:
    """Time every graph of ``plan`` ([name, path, precision]) on one engine in this process, interleaved.

    Each repeat times ``runs`` inferences of every graph in turn, so load from other processes falls
    on all recipes alike and the ratios within one engine/ISA are same-run ratios.
    """
    feeds = dict(np.load(feeds_path))
    runners, out = {}, {}
    for name, graph, precision in plan:
        try:
            runners[name] = _runner(engine, graph, feeds, threads, precision)
        except RuntimeError as exc:
            out[name] = {"error": str(exc).strip().splitlines()[-1][:200]}
    for run, _ in runners.values():
        for _ in range(3):
            run()
    medians: dict[str, list[float]] = {n: [] for n in runners}
    for _ in range(repeats):
        for name, (run, _) in runners.items():
            t = []
            for _ in range(runs):
                t0 = time.perf_counter()
                run()
                t.append(time.perf_counter() - t0)
            medians[name].append(1e3 * float(np.median(t)))
    for name, (_, report) in runners.items():
        m = medians[name]
        out[name] = {"ms_median": float(np.median(m)), "ms_repeats": m, "ms_spread": float(max(m) - min(m)),
                     "kernels": report}
    return out


def measure(graphs: dict[str, Path], feeds: Path, args) -> list[dict]:
    from plop_runtime.tools import engine_kernels as kernels
    from plop_runtime.tools.sysinfo import cpu_info

    flags = set(cpu_info()["flags"])
    plans = [("onnxruntime", "native", None)]
    for isa, (cap, flag) in OV_ISAS.items():
        if flag in flags:
            plans.append(("openvino", isa, cap))
    plan = [[name, str(graph), "fp32" if name == "fp32" else "int8"] for name, graph in graphs.items()]
    rows = []
    for engine, isa, cap in plans:
        env = dict(os.environ)
        if cap:
            env["ONEDNN_MAX_CPU_ISA"] = cap
        load = [round(x, 2) for x in os.getloadavg()]
        cmd = [sys.executable, __file__, "--child", engine, json.dumps(plan), str(feeds), str(args.runs),
               str(args.repeats), str(args.threads)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        try:
            results = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            err = (proc.stderr.strip().splitlines() or ["no output"])[-1][:200]
            results = {name: {"error": err} for name in graphs}
        for name in graphs:
            result = results.get(name, {"error": "not run"})
            rows.append({"recipe": name, "engine": engine, "isa": isa, "load_before": load, **result})
            k = result.get("kernels") or {}
            print(f"{name:38s} {engine:11s} {isa:12s} "
                  + (f"{result['ms_median']:8.1f} ms (spread {result['ms_spread']:.1f}) "
                     f"conv int8 {k.get('conv_integer')}/{k.get('conv_layers')} {kernels.main_primitive(k)}"
                     if "ms_median" in result else f"error: {result['error']}"), flush=True)
    return rows


def markdown(report: dict) -> str:
    m = report["meta"]
    lines = [
        f"Recipe matrix: {m['config']} preset, {m['variant']} graph ({m['macs'] / 1e9:.1f} G multiply-adds), batch 1, "
        f"{m['threads']} threads, {m['cpu']}; load before: {m['load_before']}, after: {m['load_after']}. "
        f"Engine time = median of {m['repeats']} repeats x {m['runs']} inferences (spread = max - min of the repeat medians). "
        f"Command: `{m['command']}`.", "",
        "| recipe | engine | ISA | ms (median) | spread ms | x fp32 same engine/ISA | conv int8 | main conv primitive |",
        "|---|---|---|---|---|---|---|---|"]
    fp32 = {(r["engine"], r["isa"]): r.get("ms_median") for r in report["rows"] if r["recipe"] == "fp32"}
    for r in report["rows"]:
        if "ms_median" not in r:
            lines.append(f"| {r['recipe']} | {r['engine']} | {r['isa']} | error: {r.get('error', '?')} | | | | |")
            continue
        k = r.get("kernels") or {}
        convs = [p for p in (k.get("conv_primitives") or k.get("primitives") or {})]
        ref = fp32.get((r["engine"], r["isa"]))
        lines.append(f"| {r['recipe']} | {r['engine']} | {r['isa']} | {r['ms_median']:.1f} | {r['ms_spread']:.1f} | "
                     f"{ref / r['ms_median']:.2f} | {k.get('conv_integer', '-')}/{k.get('conv_layers', '-')} | "
                     f"{convs[0] if convs else '-'} |" if ref else "")
    return "\n".join(lines) + "\n"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        engine, plan, feeds, runs, repeats, threads = sys.argv[2:8]
        print(json.dumps(_child(engine, json.loads(plan), feeds, int(runs), int(repeats), int(threads))))
        return
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="paper")
    p.add_argument("--variant", default="no-seg")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--calib", default=None, help="dataset whose drive logs feed calibration (default: procedural)")
    p.add_argument("--calib-samples", type=int, default=16)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", default=None, help="folder for the graphs (default: a temporary one)")
    p.add_argument("--reuse", action="store_true", help="time the graphs already in --work (no re-quantisation)")
    p.add_argument("--out", default=None, help="the report (default: this machine's folder, recipes.json)")
    p.add_argument("--markdown", default=None)
    args = p.parse_args()
    from plop_runtime.tools.sysinfo import cpu_info

    load_before = os.getloadavg()
    work = Path(args.work or tempfile.mkdtemp(prefix="plop-recipes-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.reuse and (work / "feeds.npz").is_file():
        graphs = {"fp32": work / "fp32.onnx", **{n: work / (n.split(" ")[0] + ".onnx") for n in RECIPES}}
        feeds, meta = work / "feeds.npz", json.loads((work / "meta.json").read_text())
    else:
        graphs, feeds, meta = build_graphs(args, work)
        (work / "meta.json").write_text(json.dumps(meta))
    rows = measure(graphs, feeds, args)
    cpu = cpu_info()
    meta.update(threads=args.threads, runs=args.runs, repeats=args.repeats,
                cpu=f"{cpu['model']} ({', '.join(cpu['flags'])})", load_before=[round(x, 2) for x in load_before],
                load_after=[round(x, 2) for x in os.getloadavg()],
                command="python -m benchmarks.recipes " + " ".join(sys.argv[1:]),
                created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    report = {"meta": meta, "rows": rows}
    from . import cpu_kind  # here, not at the top: the timing children run this file as a script

    out = Path(args.out) if args.out else cpu_kind.folder(cpu) / "recipes.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    if args.markdown:
        Path(args.markdown).write_text(markdown(report))


if __name__ == "__main__":
    main()
