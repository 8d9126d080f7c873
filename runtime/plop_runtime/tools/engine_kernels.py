"""What an engine actually ran: the kernel (primitive) and precision of every heavy layer.

An INT8 bundle is only fast if the engine runs integer kernels for its convolutions; engines fall
back to float kernels silently (OpenVINO compiles signed-activation QDQ convolutions to
``brgconv_avx512_f32`` on AMX CPUs, for instance). Each runner's ``kernel_report`` reads what ran:

- OpenVINO: the compiled model's runtime graph (``get_runtime_model()``); each op's rt_info holds
  ``layerType``, ``runtimePrecision`` and ``primitiveType`` (e.g. ``brgconv_avx512_amx_I8``).
  Nothing is run: the runtime graph is known once compiled.
- ONNX Runtime: a profiling session on the bundle's bytes (same options as the runner), a few
  inferences on the given feeds, and the kernel events of the trace (``op_name`` per node after
  graph optimisation: ``QLinearConv`` is integer, a ``Conv`` / ``FusedConv`` is float).

The report counts the heavy layers (convolutions and matrix products) by kind (integer or float)
and primitive, names the CPU's ISA class (:func:`plop_runtime.tools.sysinfo.cpu_isa`: what ran depends on
it, e.g. signed-activation convolutions run integer kernels on AVX-512 VNNI and float ones on AMX)
and the kernel the bundle's recipe records for that ISA, and carries a ``warning`` when an INT8
bundle runs more of its convolutions in float than the recipe keeps float. Each runner reports its
own (``runner.kernel_report(feeds)``).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import Counter
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import EngineError
from ..cpu import cpu_isa, engine_isa

OV_HEAVY = ("Convolution", "GroupConvolution", "Deconvolution", "FullyConnected", "MatMul")
ORT_INTEGER = ("QLinearConv", "ConvInteger", "QLinearMatMul", "MatMulInteger", "MatMulIntegerToFloat", "QGemm",
               "DynamicQuantizeMatMul", "DynamicQuantizeLSTM", "QAttention")
ORT_FLOAT = ("Conv", "FusedConv", "NhwcFusedConv", "ConvTranspose", "Gemm", "FusedGemm", "MatMul", "FusedMatMul")
INTEGER_PRECISIONS = ("u8", "i8", "u4", "i4")


def _summary(layers: list[dict[str, Any]], precision: str, engine: str, intended_float_convs: int = 0,
             intended: str | None = None) -> dict[str, Any]:
    """Counts over heavy layers; ``float_fallback`` lists the float convolutions of an INT8 bundle. The
    warning fires when more convolutions run float kernels than the recipe keeps float on purpose
    (``intended_float_convs``, e.g. the segmentation classifier among the float output layers).
    ``intended``: the convolution primitive the bundle's recipe records for this engine on this CPU's
    ISA (``isa``, :func:`plop_runtime.tools.sysinfo.cpu_isa`), when it records one."""
    heavy = [l for l in layers if l["heavy"]]
    integer = [l for l in heavy if l["integer"]]
    floats = [l for l in heavy if not l["integer"]]
    convs = [l for l in heavy if "conv" in l["type"].lower()]
    conv_int = [l for l in convs if l["integer"]]
    report: dict[str, Any] = {
        "engine": engine, "isa": engine_isa(engine),
        "heavy_layers": len(heavy), "integer_layers": len(integer), "float_layers": len(floats),
        "conv_layers": len(convs), "conv_integer": len(conv_int),
        "primitives": dict(Counter(l["primitive"] for l in heavy).most_common()),
        "conv_primitives": dict(Counter(l["primitive"] for l in convs).most_common()),
        "float_fallback": [],
        "intended_float_convs": intended_float_convs,
        "intended": intended,
        "warning": None,
    }
    if precision == "int8" and convs:
        fallback = [l for l in convs if not l["integer"]]
        report["float_fallback"] = [f"{l['name']} ({l['primitive']})" for l in fallback][:20]
        if len(fallback) > intended_float_convs:
            foreseen = (f"; the recipe's record for {report['isa']} foresees it ({intended})"
                        if intended and not primitive_is_integer(intended) else "")
            report["warning"] = (f"{engine}: {len(fallback)} of {len(convs)} convolutions of this INT8 bundle run float "
                                 f"kernels ({Counter(l['primitive'] for l in fallback).most_common(1)[0][0]}) on "
                                 f"{report['isa']}; the INT8 speed-up is lost there{foreseen}")
    timed = [l for l in heavy if l.get("ms") is not None]
    if timed:
        report["heavy_ms"] = float(sum(l["ms"] for l in timed))
    return report


def main_primitive(report: Mapping[str, Any] | None) -> str:
    """The primitive most convolutions ran (else most heavy layers; ``-`` when unknown), for a table column."""
    if not report:
        return "-"
    table = report.get("conv_primitives") or report.get("primitives")
    return next(iter(table)) if table else "-"


def primitive_is_integer(primitive: str) -> bool:
    """Whether an OpenVINO / oneDNN primitive name (``brgconv_avx512_amx_I8``, ``brgconv_avx512_f32``, a
    recipe's record such as ``brgconv_avx512_f32 (float fall-back ...)``) names an integer kernel."""
    head = str(primitive).split(" ", 1)[0]
    return "_" in head and head.rsplit("_", 1)[-1].lower() in INTEGER_PRECISIONS


def _ov_integer(precision: str, primitive: str) -> bool:
    """An OpenVINO layer ran an integer kernel: the primitive's type suffix, else the runtime precision."""
    suffix = primitive.rsplit("_", 1)[-1].lower() if "_" in primitive else ""
    if suffix in ("f32", "bf16", "f16", "fp32", "fp16"):
        return False
    if suffix in INTEGER_PRECISIONS:
        return True
    return precision.lower() in INTEGER_PRECISIONS


def openvino_layers(compiled) -> list[dict[str, Any]]:
    """One dict per runtime op of an OpenVINO CompiledModel: name, type, precision, primitive, heavy, integer."""
    layers = []
    for op in compiled.get_runtime_model().get_ordered_ops():
        rt = op.get_rt_info()

        def get(key: str) -> str:
            return rt[key].astype(str) if key in rt else ""

        kind, prec, prim = get("layerType"), get("runtimePrecision"), get("primitiveType")
        ms = None
        if "execTimeMcs" in rt:
            try:
                ms = float(rt["execTimeMcs"].astype(str)) / 1e3
            except ValueError:
                ms = None
        layers.append({"name": op.get_friendly_name(), "type": kind, "precision": prec, "primitive": prim,
                       "heavy": kind in OV_HEAVY, "integer": _ov_integer(prec, prim),
                       "ms": ms})
    return layers


def openvino_report(compiled, precision: str = "int8", intended_float_convs: int = 0,
                    intended: str | None = None) -> dict[str, Any]:
    """:func:`_summary` of an OpenVINO CompiledModel's runtime graph (nothing is run)."""
    return _summary(openvino_layers(compiled), precision, "openvino", intended_float_convs, intended)


def ort_layers(model_bytes: bytes, feeds: Mapping[str, np.ndarray], threads: int = 2, runs: int = 3,
               external_data: Mapping[str, bytes] | None = None,
               options: Callable[[str], Any] | None = None) -> list[dict[str, Any]]:
    """Profile ``runs`` inferences in a fresh ONNX Runtime session; one dict per optimised-graph node.

    ``ms`` is the mean kernel time per inference of that node. ``options(profile_prefix)`` builds the
    session options (a runner passes its own); by default
    :func:`plop_runtime.engines.onnxruntime.session_options` with ``threads`` and ``external_data``.
    """
    import onnxruntime as ort

    from ..engines.onnxruntime import session_options

    if options is None:
        def options(prefix: str):
            return session_options(threads, external_data=external_data, profile_prefix=prefix)

    with tempfile.TemporaryDirectory(prefix="plop-ort-prof-") as tmp:
        try:
            sess = ort.InferenceSession(model_bytes, options(os.path.join(tmp, "ort")), providers=["CPUExecutionProvider"])
            names = [i.name for i in sess.get_inputs()]
            feed = {n: np.ascontiguousarray(feeds[n]) for n in names}
            for _ in range(runs):
                sess.run(None, feed)
            trace = json.loads(open(sess.end_profiling()).read())
        except Exception as exc:
            raise EngineError(f"onnxruntime profiling failed: {exc}") from exc
    nodes: dict[str, dict[str, Any]] = {}
    for event in trace:
        if event.get("cat") != "Node" or not str(event.get("name", "")).endswith("_kernel_time"):
            continue
        args = event.get("args", {})
        name = event["name"][: -len("_kernel_time")]
        op = str(args.get("op_name", "?"))
        entry = nodes.setdefault(name, {"name": name, "type": op, "precision": "", "primitive": op,
                                        "provider": args.get("provider", ""), "heavy": op in ORT_INTEGER + ORT_FLOAT,
                                        "integer": op in ORT_INTEGER, "us": 0.0})
        entry["us"] += float(event.get("dur", 0))
    layers = []
    for entry in nodes.values():
        entry["ms"] = entry.pop("us") / 1e3 / runs
        entry["precision"] = "int8" if entry["integer"] else ("f32" if entry["heavy"] else "")
        layers.append(entry)
    return layers


def ort_report(model_bytes: bytes, feeds: Mapping[str, np.ndarray], precision: str = "int8", threads: int = 2,
               runs: int = 3, external_data: Mapping[str, bytes] | None = None,
               intended_float_convs: int = 0, intended: str | None = None,
               options: Callable[[str], Any] | None = None) -> dict[str, Any]:
    """:func:`_summary` of an ONNX Runtime profile of ``model_bytes`` (:func:`ort_layers`)."""
    return _summary(ort_layers(model_bytes, feeds, threads, runs, external_data, options), precision, "onnxruntime",
                    intended_float_convs, intended)


def expected_precision(bundle) -> str:
    """"int8" when the bundle's convolutions are meant to run integer kernels, else "fp32".

    The dynamic recipe keeps convolutions in float by design (its manifest's
    ``quantization.intended_kernels`` says so): float convolutions are then no fall-back.
    """
    if bundle.precision != "int8":
        return "fp32"
    q = (getattr(bundle, "manifest", None) or {}).get("quantization") or {}
    if q.get("recipe") == "dynamic":
        return "fp32"
    intended = str((q.get("intended_kernels") or {}).get("convolutions", "int8"))
    return "fp32" if intended.startswith("float") else "int8"


def intended_float_convs(manifest: Mapping[str, Any] | None) -> int:
    """Convolutions a bundle's INT8 recipe left in float on purpose: the excluded nodes of its manifest
    (``quantization.nodes_excluded``, names as the exporter wrote them) whose op is a Conv."""
    q = (manifest or {}).get("quantization") or {}
    return sum(1 for name in q.get("nodes_excluded") or () if str(name).rsplit("/", 1)[-1].split("_")[0] == "Conv")


def intended_primitive(manifest: Mapping[str, Any] | None, engine: str, isa: str | None = None) -> str | None:
    """The convolution kernel a bundle's recipe records for ``engine`` on ``isa`` (default: this CPU's),
    from ``quantization.intended_kernels``; an ``any`` entry serves every ISA; None where none is recorded."""
    q = (manifest or {}).get("quantization") or {}
    table = ((q.get("intended_kernels") or {}).get(engine)) or {}
    if not isinstance(table, Mapping):
        return None
    isa = cpu_isa() if isa is None else isa
    found = table.get(isa, table.get("any"))
    return None if found is None else str(found)


def bundle_expectations(bundle, engine: str) -> dict[str, Any]:
    """The keyword arguments of :func:`openvino_report` / :func:`ort_report` that a bundle's manifest fixes:
    the precision its convolutions should run at, the convolutions its recipe keeps float, and the kernel
    it records for ``engine`` on this CPU's ISA."""
    manifest = getattr(bundle, "manifest", None)
    return {"precision": expected_precision(bundle), "intended_float_convs": intended_float_convs(manifest),
            "intended": intended_primitive(manifest, engine) if bundle.precision == "int8" else None}
