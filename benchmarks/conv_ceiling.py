"""How close the bundle's convolutions run to what this machine's engine reaches at all.

    python -m benchmarks.conv_ceiling BUNDLE [BUNDLE ...] --data DIR [--runs 20] [--threads 2]
                                      [--json OUT.json] [--markdown OUT.md]

The roofline column of ``plop-bench`` compares an engine's time with the CPU's nominal peak (for
AMX INT8, 1024 multiply-adds per cycle per core at the /proc/cpuinfo clock). No real kernel reaches
that, so a low fraction alone does not say whether the graph, the engine or the hardware is the
limit. This script asks the engine itself: every quantised convolution of an INT8 bundle is cut out
of the graph with its real weights and quantisation parameters (``onnx.utils.Extractor``: its
quantised input -> convolution -> activation -> requantised output) and timed alone in OpenVINO,
input and weights hot in cache, nothing before or after it. Beside it: the same convolution's time
inside the whole graph (OpenVINO's per-layer counters over real feeds from a drive log). Both are
``PERF_COUNT`` times of the Convolution primitive, so they compare like with like.

- in-graph / alone near 1: the graph costs the convolution nothing extra (no reorders, no cache
  damage from its neighbours); what is left is the kernel at this shape on this machine.
- the fastest rate alone is the best this engine does for any convolution shape in the model; the
  sum of the convolutions at that rate is a floor for this model on this engine.

Prints one Markdown table per bundle (per convolution: shape, multiply-adds, ms in the graph, ms
alone, G MAC/s, share of the nominal peak) and a summary; ``--json`` keeps the raw figures
(``{"created", "command", "reports": [...]}``; ``benchmarks/write_results.py --ceiling`` reads it).
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnx.utils
from onnx import numpy_helper, shape_inference

from plop_runtime.bundle import load_bundle
from plop_runtime.tools.bench import PEAK_MACS_PER_CYCLE, kernel_kind, peak_macs
from plop_runtime.tools.replay import load_frames
from plop_runtime.tools.sysinfo import cpu_clock_ghz, cpu_info, load_average

from .profile_engine import drive_feeds

PASS_THROUGH = ("Relu", "Clip", "LeakyRelu")  # ops between a convolution and its requantisation


def static_model(model_bytes: bytes, feeds: dict[str, np.ndarray]) -> onnx.ModelProto:
    """The graph with every input's dynamic axes fixed to the feeds' sizes, shapes inferred."""
    model = onnx.load_from_string(model_bytes)
    for value in model.graph.input:
        if value.name in feeds:
            dims = value.type.tensor_type.shape.dim
            for dim, size in zip(dims, feeds[value.name].shape):
                dim.Clear()
                dim.dim_value = int(size)
    return shape_inference.infer_shapes(model, data_prop=True)


def _shape(model: onnx.ModelProto, name: str) -> list[int] | None:
    for value in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
        if value.name == name:
            dims = value.type.tensor_type.shape.dim
            if all(d.HasField("dim_value") for d in dims):
                return [d.dim_value for d in dims]
    return None


def _elem_type(model: onnx.ModelProto, name: str) -> int | None:
    for value in list(model.graph.value_info) + list(model.graph.input):
        if value.name == name:
            return value.type.tensor_type.elem_type
    return None


def quantised_convs(model: onnx.ModelProto) -> list[dict[str, Any]]:
    """Each QDQ convolution: node name, quantised input and output tensor names, shapes, multiply-adds.

    A convolution whose input does not come from a DequantizeLinear (a float one) is left out.
    The output is the first QuantizeLinear after the convolution (through activations); without
    one, the convolution's own output.
    """
    producer = {out: node for node in model.graph.node for out in node.output}
    consumers: dict[str, list] = collections.defaultdict(list)
    for node in model.graph.node:
        for name in node.input:
            consumers[name].append(node)
    inits = {init.name: init for init in model.graph.initializer}
    convs = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        dq = producer.get(node.input[0])
        if dq is None or dq.op_type != "DequantizeLinear":
            continue
        out = node.output[0]
        while True:
            nxt = consumers.get(out, [])
            if len(nxt) != 1:
                break
            if nxt[0].op_type == "QuantizeLinear":
                out = nxt[0].output[0]
                break
            if nxt[0].op_type not in PASS_THROUGH:
                break
            out = nxt[0].output[0]
        in_shape, out_shape = _shape(model, dq.input[0]), _shape(model, node.output[0])
        weight = producer.get(node.input[1])
        w_name = weight.input[0] if weight is not None and weight.op_type == "DequantizeLinear" else node.input[1]
        w_shape = list(numpy_helper.to_array(inits[w_name]).shape) if w_name in inits else None
        if in_shape is None or out_shape is None or w_shape is None:
            continue
        group = next((a.i for a in node.attribute if a.name == "group"), 1)
        # Per output element: in_channels / group * prod(kernel) multiply-adds (w_shape = [O, I/g, k...]).
        macs = int(np.prod(out_shape) * np.prod(w_shape[1:]))
        convs.append({"name": node.name, "input": dq.input[0], "output": out, "input_shape": in_shape,
                      "output_shape": out_shape, "kernel": w_shape[2:], "channels": [w_shape[1] * group, w_shape[0]],
                      "group": group, "macs": macs, "input_type": _elem_type(model, dq.input[0])})
    return convs


def extract(model: onnx.ModelProto, conv: dict[str, Any]) -> bytes:
    """The convolution alone: its quantised input to its requantised output, real weights and scales."""
    sub = onnx.utils.Extractor(model).extract_model([conv["input"]], [conv["output"]])
    return sub.SerializeToString()


def _compile(core, model_bytes: bytes, threads: int):
    model = core.read_model(io.BytesIO(model_bytes))
    return core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                                             "NUM_STREAMS": 1, "PERF_COUNT": True})


class _Timer:
    """One compiled model's PERF_COUNT samples, collected over several rounds."""

    def __init__(self, compiled, feeds) -> None:
        self.request, self.feeds = compiled.create_infer_request(), feeds
        self.samples: dict[str, list[float]] = collections.defaultdict(list)
        self.primitive: dict[str, str] = {}
        self.totals: list[float] = []
        for _ in range(3):  # warm-up
            self.request.infer(feeds)

    def run(self, calls: int) -> None:
        for _ in range(calls):
            self.request.infer(self.feeds)
            total = 0.0
            for info in self.request.profiling_info:
                ms = info.real_time.total_seconds() * 1e3
                total += ms
                if info.node_type == "Convolution":
                    self.samples[info.node_name].append(ms)
                    self.primitive[info.node_name] = info.exec_type
            self.totals.append(total)

    def convolutions(self) -> dict[str, tuple[float, str]]:
        """Median time (ms) and primitive of every Convolution node."""
        return {name: (float(np.median(v)), self.primitive[name]) for name, v in self.samples.items()}


def _match(ov_times: dict[str, tuple[float, str]], onnx_name: str) -> tuple[float, str] | None:
    """OpenVINO names a fused convolution after the ONNX node ("/a/Conv" -> "/a/Conv/WithoutBiases")."""
    for name, value in ov_times.items():
        if name == onnx_name or name.startswith(onnx_name + "/"):
            return value
    return None


def measure_model(model_bytes: bytes, feeds: dict[str, np.ndarray], runs: int = 20, threads: int = 2,
                  progress=None, rounds: int = 5) -> dict[str, Any]:
    """Every quantised convolution of a QDQ ONNX graph, in the graph (over ``feeds``) and alone."""
    import openvino as ov

    model = static_model(model_bytes, feeds)
    convs = quantised_convs(model)
    if not convs:
        raise ValueError("no quantised convolutions in this graph (FP32, or the dynamic recipe's float "
                         "convolutions); the comparison is of INT8 kernels")
    core = ov.Core()
    whole = _Timer(_compile(core, model_bytes, threads), feeds)
    rng = np.random.default_rng(0)
    alone = []
    for i, conv in enumerate(convs):
        if progress:
            progress(i, len(convs), f"compile {conv['name']}")
        dtype = np.uint8 if conv["input_type"] == onnx.TensorProto.UINT8 else np.int8
        info = np.iinfo(dtype)
        x = rng.integers(info.min, info.max, size=conv["input_shape"], endpoint=True, dtype=dtype)
        alone.append(_Timer(_compile(core, extract(model, conv), threads), {0: x}))
    # Rounds alternate the whole graph and every convolution alone, so a slow spell of this shared
    # machine lands on both sides rather than on one.
    per_round = max(1, -(-runs // rounds))
    for r in range(rounds):
        if progress:
            progress(r, rounds, "timing round")
        whole.run(per_round)
        for timer in alone:
            timer.run(per_round)
    in_graph = whole.convolutions()
    for conv, timer in zip(convs, alone):
        conv["graph_ms"], conv["graph_primitive"] = _match(in_graph, conv["name"]) or (None, None)
        times = timer.convolutions()
        conv["alone_ms"], conv["alone_primitive"] = next(iter(times.values())) if times else (None, None)
    layers_ms = float(np.median(whole.totals))
    clock, clock_basis = cpu_clock_ghz()
    cpu = cpu_info()
    flags = sorted(cpu.get("flags", []))
    prim = next((c["graph_primitive"] for c in convs if c["graph_primitive"]), "")
    kind, basis = kernel_kind("openvino", {"conv_primitives": {prim: 1}} if prim else None, flags)
    peak = peak_macs(kind, threads, clock)
    timed = [c for c in convs if c["graph_ms"] and c["alone_ms"]]
    if not timed:
        raise ValueError("OpenVINO reported no time for any of the graph's convolutions")
    best = max(timed, key=lambda c: c["macs"] / c["alone_ms"])
    best_rate = best["macs"] / best["alone_ms"] * 1e3  # MAC/s
    macs = sum(c["macs"] for c in timed)
    return {
        "threads": threads, "runs": per_round * rounds, "rounds": rounds, "openvino": ov.__version__, "cpu": cpu.get("model"), "flags": flags,
        "clock_ghz": clock, "clock_basis": clock_basis, "kind": kind, "kind_basis": basis,
        "peak_macs_per_s": peak, "peak_per_cycle_per_core": PEAK_MACS_PER_CYCLE[kind],
        "load_average": load_average(), "convolutions": convs,
        "summary": {
            "convolutions": len(convs), "timed": len(timed), "macs": macs,
            "graph_ms": sum(c["graph_ms"] for c in timed), "alone_ms": sum(c["alone_ms"] for c in timed),
            "graph_layers_ms": layers_ms,  # every layer of the graph, convolutions included (PERF_COUNT)
            "best_alone": best["name"], "best_alone_gmacs": best_rate / 1e9,
            "floor_ms_at_best_rate": macs / best_rate * 1e3,
        },
    }


def measure(bundle_path: str | Path, data: str | Path, runs: int = 20, threads: int = 2,
            progress=None, rounds: int = 5) -> dict[str, Any]:
    """:func:`measure_model` on a bundle's graph, fed from a drive log; see the module docstring."""
    bundle = load_bundle(bundle_path)
    report = measure_model(bundle.model_bytes, drive_feeds(bundle, load_frames(data, count=40)), runs, threads, progress, rounds)
    return {"bundle": str(bundle_path), "variant": bundle.variant} | report


def markdown(report: dict[str, Any]) -> str:
    s, peak = report["summary"], report["peak_macs_per_s"]
    lines = [
        f"`{report.get('bundle', 'graph')}` ({report.get('variant', '-')}), OpenVINO {report['openvino']}, {report['threads']} threads, "
        f"{report['cpu']}; median of {report['runs']} calls per figure in {report['rounds']} rounds alternating the "
        f"graph and each convolution alone (PERF_COUNT); nominal peak "
        f"{peak / 1e9:.0f} G MAC/s ({report['kind']}: {report['peak_per_cycle_per_core']} MAC/cycle/core x "
        f"{report['threads']} cores x {report['clock_ghz']} GHz, {report['clock_basis']}); load average "
        f"{report['load_average']}.",
        "",
        "| convolution | in -> out channels | kernel | output | M MAC | ms in graph | ms alone | graph / alone "
        "| G MAC/s in graph | of nominal peak | G MAC/s alone | primitive |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for c in report["convolutions"]:
        g, a = c.get("graph_ms"), c.get("alone_ms")
        rate_g = c["macs"] / g / 1e6 if g else None
        rate_a = c["macs"] / a / 1e6 if a else None
        lines.append(
            f"| {c['name']} | {c['channels'][0]} -> {c['channels'][1]} | {'x'.join(map(str, c['kernel']))} "
            f"| {'x'.join(map(str, c['output_shape'][2:]))} | {c['macs'] / 1e6:.0f} "
            f"| {g:.3f} | {a:.3f} | {g / a:.2f} | {rate_g:.0f} | {rate_g * 1e9 / peak:.0%} | {rate_a:.0f} "
            f"| {c['graph_primitive']} |" if g and a else
            f"| {c['name']} | {c['channels'][0]} -> {c['channels'][1]} | - | - | {c['macs'] / 1e6:.0f} | "
            f"{g if g else '-'} | {a if a else '-'} | - | - | - | - | {c.get('graph_primitive')} |")
    lines += [
        "",
        f"Convolutions timed: {s['timed']} of {s['convolutions']}, {s['macs'] / 1e9:.2f} G MAC: **{s['graph_ms']:.2f} ms "
        f"in the graph, {s['alone_ms']:.2f} ms alone** ({s['graph_ms'] / s['alone_ms']:.2f}x), "
        f"{s['macs'] / s['graph_ms'] / 1e6:.0f} G MAC/s in the graph = {s['macs'] / s['graph_ms'] * 1e3 / peak:.0%} "
        f"of the nominal peak. Fastest alone: {s['best_alone']} at {s['best_alone_gmacs']:.0f} G MAC/s "
        f"({s['best_alone_gmacs'] * 1e9 / peak:.0%} of the nominal peak); every convolution at that rate would take "
        f"{s['floor_ms_at_best_rate']:.2f} ms. Every layer of the graph: {s['graph_layers_ms']:.2f} ms "
        f"({s['graph_layers_ms'] - s['graph_ms']:.2f} ms besides the convolutions).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+")
    ap.add_argument("--data", required=True, help="a drive log folder (the feeds of the in-graph run)")
    ap.add_argument("--runs", type=int, default=30, help="calls per figure, spread over --rounds")
    ap.add_argument("--rounds", type=int, default=5, help="rounds alternating the graph and each convolution alone")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--markdown", type=Path)
    args = ap.parse_args(argv)
    start = time.perf_counter()
    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    reports, texts = [], []
    for path in args.bundles:
        def progress(i: int, n: int, name: str) -> None:
            print(f"\r{Path(path).name}: [{i + 1}/{n}] {name[:50]:50s}", end="", file=sys.stderr, flush=True)

        try:
            report = measure(path, args.data, args.runs, args.threads, progress, args.rounds)
        except ValueError as exc:
            raise SystemExit(f"{path}: {exc}") from None
        print(f"\r{' ' * 80}\r", end="", file=sys.stderr)
        reports.append(report)
        texts.append(markdown(report))
        print(texts[-1])
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    command = "python -m benchmarks.conv_ceiling " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.json:
        args.json.write_text(json.dumps({"created": created, "command": command, "reports": reports}, indent=1))
    if args.markdown:
        args.markdown.write_text("\n".join(texts))


if __name__ == "__main__":
    main()
