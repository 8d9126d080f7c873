"""Stage 3: INT8 quantisation with ONNX Runtime.

Recipes (the table :data:`RECIPES`, keyed by name):

- "static-qdq": static quantisation in QDQ form, per-channel QInt8 symmetric weights, activations
  QUInt8 (default) or QInt8, asymmetric (default) or symmetric, calibrated on real samples read
  through the runtime's own preprocessing (``SampleReader.model_inputs``), range estimation
  minmax | entropy | percentile. The model goes through ``quant_pre_process`` (symbolic shape
  inference, basic optimisation) first.
- "dynamic": ``quantize_dynamic`` for when there is no calibration data: QInt8 weights of the
  fully connected layers (Gemm rewritten as MatMul + Add, which the dynamic quantiser knows) and
  ``DynamicQuantizeLSTM`` for the LSTMs; convolutions stay in float (ONNX Runtime's dynamic
  ConvInteger is slower than float on CPU).

Kept in float, both recipes: the LSTMs (the static quantiser has no QDQ LSTM) and every output's
tail, i.e. each path from a graph output back to its last weighted layer (Gemm / MatMul / Conv),
inclusive: the heads' last FC, their split / reshape / coefficient gain, softplus and softmax, and
the segmentation classifier. With ``heads="measure"`` (the default of the static recipe) the
model is quantised both ways and the heads are quantised only if that costs no more than
:data:`HEAD_ERROR_MARGIN` relative error over keeping them in float; both measurements and the
decision go into the manifest.

Why unsigned activations by default (measured, ``benchmarks/RECIPES.md``): OpenVINO's CPU plugin
runs QUInt8-activation convolutions on integer kernels on every ISA measured (AMX
``brgconv_avx512_amx_I8``, AVX-512 VNNI ``brgconv_avx512_I8``, AVX2 ``jit_avx2_I8``), while QInt8
activations with a zero point (the former default: ONNX Runtime's ``ActivationSymmetric`` is off
by default) made it fall back to FP32 kernels on AMX CPUs (``brgconv_avx512_f32``, 8x slower);
ONNX Runtime runs every variant as U8S8 ``QLinearConv``. One graph is therefore the fastest INT8
on every ISA measured, and the bundle carries one. What each engine is meant to run is recorded in
the manifest (``quantization.intended_kernels``, from :func:`intended_kernels`); ``plop-bench``
reports what ran and warns on a float fall-back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
import onnx
from onnx import helper, numpy_helper

from plop_runtime.errors import ConfigError, ExportError

from .onnx_export import count_ops

CALIB_METHODS = ("minmax", "entropy", "percentile")
ACTIVATION_TYPES = ("qint8", "quint8")
WEIGHT_TYPES = ("qint8", "quint8")
HEAD_POLICIES = ("float", "int8", "measure", "float-all")
HEAD_ERROR_MARGIN = 0.05  # quantised heads must not raise the output error by more than 5 %
WEIGHTED_OPS = ("Gemm", "MatMul", "Conv")
_TAIL_STOPS = ("Shape", "LSTM")  # shape arithmetic and the track encoders are not part of a head's data path


@dataclass(frozen=True)
class QuantConfig:
    """One quantisation run. ``calib_samples`` caps how many calibration samples are read.

    reduce_range: 7-bit weights (ONNX Runtime's ``reduce_range``): on x86 CPUs without VNNI the u8 x s8
    products are summed in pairs into saturating 16-bit integers (``vpmaddubsw``), which 8-bit weights
    can overflow and 7-bit ones cannot. weight_type "quint8": unsigned weights (ONNX Runtime's U8U8
    kernels widen to 16 bits before multiplying: exact on AVX2, slower). float_layers: module paths
    (substrings of a layer's weight name, e.g. ``image_encoder.`` or ``bev_encoder.convs.0``, or of its
    node name) whose weighted layers stay in float.
    """

    recipe: str = "static-qdq"
    calib_method: str = "minmax"
    calib_samples: int = 64
    per_channel: bool = True
    activation_type: str = "quint8"
    activation_symmetric: bool = False
    weight_type: str = "qint8"
    heads: str = "measure"
    percentile: float = 99.999
    reduce_range: bool = False
    float_layers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ConfigError(f"unknown quantisation recipe {self.recipe!r}; choose one of {sorted(RECIPES)}")
        if self.calib_method not in CALIB_METHODS:
            raise ConfigError(f"unknown calibration method {self.calib_method!r}; choose one of {list(CALIB_METHODS)}")
        if self.activation_type not in ACTIVATION_TYPES:
            raise ConfigError(f"activation_type must be one of {list(ACTIVATION_TYPES)}, got {self.activation_type!r}")
        if self.weight_type not in WEIGHT_TYPES:
            raise ConfigError(f"weight_type must be one of {list(WEIGHT_TYPES)} (per-channel symmetric weights), "
                              f"got {self.weight_type!r}")
        if not isinstance(self.float_layers, tuple):
            object.__setattr__(self, "float_layers", tuple(self.float_layers))
        if any(not isinstance(p, str) or not p for p in self.float_layers):
            raise ConfigError(f"float_layers are non-empty node-name substrings, got {list(self.float_layers)}")
        if self.heads not in HEAD_POLICIES:
            raise ConfigError(f"heads must be one of {list(HEAD_POLICIES)}, got {self.heads!r}")
        if self.calib_samples < 1:
            raise ConfigError(f"calib_samples must be >= 1, got {self.calib_samples}")
        if not 90.0 < self.percentile <= 100.0:
            raise ConfigError(f"percentile must be in (90, 100], got {self.percentile}")


@dataclass
class QuantResult:
    """What a recipe did; ``to_dict`` is the manifest's "quantization" entry."""

    path: Path
    config: QuantConfig
    calib_samples: int
    nodes_excluded: list[str]
    ops_quantized: dict[str, int]
    head_decision: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        c = self.config
        entry = {"recipe": c.recipe, "calib_method": c.calib_method if c.recipe == "static-qdq" else None,
                 "calib_samples": self.calib_samples, "per_channel": c.per_channel,
                 "activation_type": c.activation_type if c.recipe == "static-qdq" else "dynamic uint8",
                 "activation_symmetric": c.activation_symmetric if c.recipe == "static-qdq" else False,
                 "weight_type": c.weight_type, "reduce_range": c.reduce_range, "float_layers": list(c.float_layers),
                 "format": "QDQ" if c.recipe == "static-qdq" else "QOperator (integer ops)",
                 "nodes_excluded": self.nodes_excluded, "ops_quantized": self.ops_quantized,
                 "heads": self.head_decision, "intended_kernels": intended_kernels(c)}
        if c.recipe == "static-qdq" and c.calib_method == "percentile":
            entry["percentile"] = c.percentile
        return entry


# What each engine is meant to run -----------------------------------------------------------------

# OpenVINO convolution primitives per ISA class (plop_runtime.tools.sysinfo.cpu_isa) for a QDQ graph with
# unsigned activations (oneDNN names, as the compiled model's rt_info ``primitiveType`` reports them;
# measured on an AMX Xeon natively and with ONEDNN_MAX_CPU_ISA capping the ISA, benchmarks/RECIPES.md;
# avx512_vnni also on a real AMD EPYC Zen 4, where signed asymmetric activations run the same
# integer kernels: tests/export/test_quantize.py checks the entry of the CPU it runs on).
_OV_INT8_CONV = {"amx": "brgconv_avx512_amx_I8", "avx512_vnni": "brgconv_avx512_I8",
                 "avx2_vnni": "brgconv_avx2_I8", "avx2": "jit_avx2_I8"}


def intended_kernels(config: QuantConfig) -> dict:
    """Convolution kernels each engine should run for this recipe, by ISA (the manifest's record).

    ``plop-bench`` compares these with what ran (:mod:`plop_runtime.tools.engine_kernels`); a float primitive on
    an INT8 bundle is a fall-back and is flagged. Signed activations with a zero point (QInt8,
    asymmetric) are the measured fall-back case: OpenVINO on AMX compiles them to float convolutions.
    """
    if config.recipe == "dynamic":
        return {"convolutions": "float (the dynamic recipe keeps convolutions in float)",
                "onnxruntime": {"any": "Conv / FusedConv (float); MatMulInteger, DynamicQuantizeLSTM"},
                "openvino": {"any": "float convolutions"}}
    ort = {"any": "QLinearConv (MLAS U8S8 on VNNI; ONNX Runtime runs S8 activations as U8 on x86)"}
    ov = dict(_OV_INT8_CONV)
    if config.activation_type == "qint8" and not config.activation_symmetric:
        ov["amx"] = "brgconv_avx512_f32 (float fall-back measured on AMX: signed activations with a zero point)"
        return {"convolutions": "int8, except openvino on AMX CPUs: float (measured)", "onnxruntime": ort,
                "openvino": ov}
    if config.activation_type == "qint8":
        ov["amx"] = "brgconv_avx512_amx_i8"
    return {"convolutions": "int8", "onnxruntime": ort, "openvino": ov}


# Graph helpers -----------------------------------------------------------------------------------

def float_tail_nodes(model: onnx.ModelProto) -> list[str]:
    """Nodes from each graph output back to (and including) its last Gemm / MatMul / Conv."""
    producer = {out: node for node in model.graph.node for out in node.output}
    seen: set[str] = set()
    order: list[str] = []
    stack = [o.name for o in model.graph.output]
    while stack:
        tensor = stack.pop()
        node = producer.get(tensor)
        if node is None or node.name in seen:
            continue
        seen.add(node.name)
        order.append(node.name)
        if node.op_type in WEIGHTED_OPS or node.op_type in _TAIL_STOPS:
            continue
        stack.extend(node.input)
    return sorted(order)


def float_layer_nodes(model: onnx.ModelProto, patterns: tuple[str, ...]) -> list[str]:
    """The weighted layers (Gemm / MatMul / Conv) whose names contain any of ``patterns``; ConfigError
    naming a pattern that matches none (a recipe that silently keeps nothing in float would be a lie)."""
    found: list[str] = []
    weighted = [n for n in model.graph.node if n.op_type in WEIGHTED_OPS]
    for pattern in patterns:
        # Node names carry only the leaf module (/stages.0.0/Conv); the weights carry the full module path.
        hits = [n.name for n in weighted if pattern in n.name or (len(n.input) > 1 and pattern in n.input[1])]
        if not hits:
            raise ConfigError(f"float_layers pattern {pattern!r} matches no Conv / Gemm / MatMul of the graph "
                              f"(its weights are named like {[n.input[1] for n in weighted if len(n.input) > 1][:3]})")
        found += hits
    return sorted(set(found))


def head_nodes(model: onnx.ModelProto) -> list[str]:
    """Every node between the branch codes the heads read (:func:`plop_export.probe.find_branches`) and the
    graph's outputs: the whole head stacks (ego heads, neighbour head, their coefficient / sigma / softmax
    tails), not the encoders. A few MFLOPs against the encoders' GFLOPs: ``heads="float-all"`` keeps them in
    float so that the mixture weights (which mode the car follows) see no rounding beyond their inputs'."""
    from .probe import find_branches

    outputs = [o.name for o in model.graph.output]
    codes = {t for b, t in find_branches(model, outputs).items() if b != "seg"}
    producer = {out: node for node in model.graph.node for out in node.output}
    seen: set[str] = set()
    stack = [o for o in outputs if not o.startswith("seg")]
    while stack:
        tensor = stack.pop()
        node = producer.get(tensor)
        if tensor in codes or node is None or node.name in seen:
            continue
        seen.add(node.name)
        if node.op_type in _TAIL_STOPS:
            continue
        stack.extend(node.input)
    return sorted(seen)


def lstm_nodes(model: onnx.ModelProto) -> list[str]:
    return sorted(n.name for n in model.graph.node if n.op_type == "LSTM")


def _name_nodes(model: onnx.ModelProto) -> None:
    """Give every node a unique name (the quantiser's include/exclude lists are by name)."""
    used: set[str] = set()
    for i, node in enumerate(model.graph.node):
        if not node.name or node.name in used:
            node.name = f"{node.op_type}_{i}"
        used.add(node.name)


def gemm_to_matmul(model: onnx.ModelProto) -> int:
    """Rewrite Gemm(A, W, b) with constant W (alpha = beta = 1, transA = 0) as MatMul + Add.

    ONNX Runtime's dynamic quantiser handles MatMul, not Gemm. Returns how many were rewritten.
    """
    inits = {i.name: i for i in model.graph.initializer}
    nodes, rewritten = [], 0
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if (node.op_type != "Gemm" or node.input[1] not in inits or attrs.get("transA", 0)
                or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0):
            nodes.append(node)
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        w_name = node.input[1] + "_matmul"
        model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), w_name))
        has_bias = len(node.input) > 2 and node.input[2]
        mm_out = node.output[0] + "_mm" if has_bias else node.output[0]
        nodes.append(helper.make_node("MatMul", [node.input[0], w_name], [mm_out], name=node.name + "_MatMul"))
        if has_bias:
            nodes.append(helper.make_node("Add", [mm_out, node.input[2]], [node.output[0]], name=node.name + "_Add"))
        rewritten += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {i for n in model.graph.node for i in n.input}
    keep = [i for i in model.graph.initializer if i.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return rewritten


# Calibration -------------------------------------------------------------------------------------

def calibration_reader(feeds: Iterable[dict[str, np.ndarray]], input_names: list[str], total: int | None = None,
                       progress: bool = True):
    """An ONNX Runtime CalibrationDataReader over feed dicts (each a batch-1 sample)."""
    from onnxruntime.quantization import CalibrationDataReader
    from tqdm import tqdm

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it: Iterator = iter(tqdm(feeds, total=total, desc="calibration", disable=not progress, leave=False))

        def get_next(self):
            f = next(self._it, None)
            if f is None:
                return None
            missing = [n for n in input_names if n not in f]
            if missing:
                raise ExportError(f"calibration sample lacks inputs {missing}; the samples must come from SampleReader")
            return {n: np.ascontiguousarray(f[n]) for n in input_names}

    return _Reader()


def sample_feeds(samples, limit: int) -> tuple[list[dict[str, np.ndarray]], int]:
    """Up to ``limit`` batch-1 feeds from a SampleSource, evenly spread over it (never N = 0)."""
    from .verify import _ensure_neighbours

    n = len(samples)
    if n == 0:
        raise ExportError("the calibration data has no samples; point --calib at a dataset with a train split")
    idx = np.unique(np.linspace(0, n - 1, min(limit, n)).round().astype(int))
    return [_ensure_neighbours(samples.model_inputs(int(i))) for i in idx], len(idx)


# Recipes -----------------------------------------------------------------------------------------

def _static(src: Path, dst: Path, config: QuantConfig, feeds: list[dict[str, np.ndarray]], exclude: list[str],
            progress: bool) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[config.calib_method]
    model = onnx.load(str(src))
    inputs = [i.name for i in model.graph.input]
    extra: dict = {"ActivationSymmetric": config.activation_symmetric, "WeightSymmetric": True}
    if config.calib_method == "percentile":
        extra["CalibPercentile"] = config.percentile
    with _quiet():
        quantize_static(str(src), str(dst), calibration_reader(feeds, inputs, len(feeds), progress),
                        quant_format=QuantFormat.QDQ, per_channel=config.per_channel,
                        activation_type=QuantType.QInt8 if config.activation_type == "qint8" else QuantType.QUInt8,
                        weight_type=QuantType.QInt8 if config.weight_type == "qint8" else QuantType.QUInt8,
                        reduce_range=config.reduce_range, nodes_to_exclude=exclude, calibrate_method=method,
                        extra_options=extra)


def _dynamic(src: Path, dst: Path, config: QuantConfig, exclude: list[str]) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with _quiet():
        quantize_dynamic(str(src), str(dst), per_channel=config.per_channel, weight_type=QuantType.QInt8,
                         reduce_range=config.reduce_range, op_types_to_quantize=["MatMul", "LSTM"],
                         nodes_to_exclude=exclude)


RECIPES: dict[str, str] = {
    "static-qdq": "static QDQ, calibrated; per-channel QInt8 weights; LSTMs and output tails in float",
    "dynamic": "dynamic INT8 without calibration: MatMul/Gemm and LSTM (DynamicQuantizeLSTM); convolutions in float",
}


# The recipe search (plop-export, on by default) --------------------------------------------------
# INT8 arithmetic differs between ISA classes (plop_runtime.cpu.cpu_isa), so the recipe that holds the gate on
# one may not on another: the export tries, in order, the variants its CPU's search lists, and keeps the first that
# passes every gate on every engine verified. Each variant derives from the recipe asked for; None is "ship FP32".
SEARCH_VARIANTS: dict[str, Callable[[QuantConfig], QuantConfig | None]] = {
    "as given": lambda q: q,
    "reduce-range": lambda q: dataclasses.replace(q, reduce_range=True),
    "reduce-range, float heads": lambda q: dataclasses.replace(q, reduce_range=True, heads="float-all"),
    "fp32": lambda q: None,
}
# Measured on the main job's no-seg checkpoint on an AMD EPYC Zen 3 (AVX2, no VNNI; benchmarks/RECIPES.md,
# python -m benchmarks.int8_isa): the recipe as given loses +1.85 % (ONNX Runtime) / +2.57 % (OpenVINO) ego
# confADE, reduced-range weights +1.29 / +1.43 %, reduced-range weights with the head stacks in float -1.03 /
# -0.75 % (ego minADE -0.04 / -0.02 %) at 2.36x OpenVINO's FP32 speed. So on AVX2 the search starts there. VNNI
# CPUs (exact int32 sums) lost <= 0.2 % with the recipe as given (Zen 4), which stays their first choice.
# AVX-512 without VNNI (Skylake-X) sums u8 x s8 in saturating 16 bits like AVX2 (vpmaddubsw): given AVX2's order,
# not measured there.
_NO_VNNI = ("reduce-range, float heads", "reduce-range", "as given", "fp32")
SEARCH: dict[str, tuple[str, ...]] = {
    "avx2": _NO_VNNI,
    "avx512": _NO_VNNI,
    "default": ("as given", "reduce-range, float heads", "fp32"),
}


def search_variants(config: QuantConfig, isa: str) -> list[tuple[str, QuantConfig | None]]:
    """(name, recipe) in the order the export tries them on a CPU of ISA class ``isa`` (:data:`SEARCH`);
    the dynamic recipe is tried as given only (it has no calibration to vary)."""
    if config.recipe != "static-qdq":
        return [("as given", config)]
    names = list(SEARCH.get(isa, SEARCH["default"]))
    if config != QuantConfig(calib_method=config.calib_method, calib_samples=config.calib_samples,
                             percentile=config.percentile) and "as given" in names:
        names.remove("as given")  # a recipe the user set by hand is tried first, on any CPU
        names.insert(0, "as given")
    out, seen = [], []
    for name in names:
        variant = SEARCH_VARIANTS[name](config)
        if variant not in seen:  # the same recipe is never calibrated and verified twice
            seen.append(variant)
            out.append((name, variant))
    return out


def quantize(fp32_path: str | Path, out_path: str | Path, config: QuantConfig, *, calib=None,
             score: Callable[[Path], float] | None = None, progress: bool = True) -> QuantResult:
    """Quantise ``fp32_path`` into ``out_path`` with ``config``'s recipe.

    calib: a SampleSource (``__len__``, ``model_inputs(i)``) for "static-qdq"; ignored by "dynamic".
    score: error of a candidate INT8 model (lower is better) used by ``heads="measure"``; without
    it the calibration feeds' output error against the FP32 model is used.
    """
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    if config.recipe == "static-qdq" and calib is None:
        raise ExportError("static INT8 quantisation needs calibration data (--calib DATA); "
                          "without it use the dynamic recipe (--int8-dynamic)")
    with tempfile.TemporaryDirectory(prefix="plop-quant-", dir=out_path.parent) as tmp:
        tmp = Path(tmp)
        pre = tmp / "pre.onnx"
        _preprocess(fp32_path, pre, config.recipe)
        model = onnx.load(str(pre))
        tail = float_tail_nodes(model) + float_layer_nodes(model, config.float_layers)
        lstms = lstm_nodes(model)
        if config.recipe == "dynamic":
            exclude = sorted(set(tail))
            _dynamic(pre, out_path, config, exclude)
            result = QuantResult(out_path, config, 0, exclude, {}, {"policy": "float", "measured": False})
        else:
            feeds, used = sample_feeds(calib, config.calib_samples)
            score = score or output_error(fp32_path, feeds)
            float_heads = sorted(set(tail) | set(lstms))
            decision: dict = {"policy": config.heads, "tail_nodes": len(tail)}
            if config.heads == "float-all":
                float_heads = sorted(set(float_heads) | set(head_nodes(model)))
                decision["head_nodes"] = len(float_heads) - len(lstms)
            if config.heads in ("float", "measure", "float-all"):
                _static(pre, out_path, config, feeds, float_heads, progress)
                exclude = float_heads
            if config.heads == "measure":
                err_float = score(out_path)
                alt = tmp / "heads-int8.onnx"
                _static(pre, alt, config, feeds, lstms, progress)
                err_int8 = score(alt)
                quantise_heads = err_int8 <= err_float * (1 + HEAD_ERROR_MARGIN)
                decision.update(error_heads_float=err_float, error_heads_int8=err_int8,
                                margin=HEAD_ERROR_MARGIN, chosen="int8" if quantise_heads else "float")
                if quantise_heads:
                    alt.replace(out_path)
                    exclude = lstms
            elif config.heads == "int8":
                _static(pre, out_path, config, feeds, lstms, progress)
                exclude = lstms
                decision["chosen"] = "int8"
            if config.heads in ("float", "float-all"):
                decision["chosen"] = config.heads
            result = QuantResult(out_path, config, used, exclude, {}, decision)
    quantized = onnx.load(str(out_path))
    ops = {k: count_ops(quantized, k) for k in ("QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear",
                                                "MatMulInteger", "DynamicQuantizeLSTM", "ConvInteger",
                                                "QLinearMatMul", "QLinearConv")}
    result.ops_quantized = {k: v for k, v in ops.items() if v}
    try:
        onnx.checker.check_model(quantized)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"the {config.recipe} INT8 model fails onnx.checker: {exc}") from None
    return result


def _preprocess(src: Path, dst: Path, recipe: str) -> None:
    """quant_pre_process (shape inference + basic optimisation), names every node; Gemm -> MatMul for dynamic."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with _quiet():
        quant_pre_process(str(src), str(dst), skip_symbolic_shape=False)
    model = onnx.load(str(dst))
    _name_nodes(model)
    if recipe == "dynamic":
        gemm_to_matmul(model)
    onnx.save_model(model, str(dst))


def output_error(fp32_path: Path, feeds: list[dict[str, np.ndarray]]) -> Callable[[Path], float]:
    """Mean over outputs of (mean |int8 - fp32|) / std(fp32), on ``feeds``."""
    import onnxruntime as ort

    from plop_runtime.engines.onnxruntime import session_options

    def session(path: Path):
        return ort.InferenceSession(str(path), session_options(2), providers=["CPUExecutionProvider"])

    ref_sess = session(fp32_path)
    names = [o.name for o in ref_sess.get_outputs()]
    refs = [ref_sess.run(None, f) for f in _for_session(ref_sess, feeds)]

    def score(path: Path) -> float:
        sess = session(path)
        outs = [sess.run(names, f) for f in _for_session(sess, feeds)]
        errors = []
        for j in range(len(names)):
            ref = np.concatenate([r[j].ravel() for r in refs])
            got = np.concatenate([o[j].ravel() for o in outs])
            errors.append(float(np.abs(got - ref).mean() / max(float(ref.std()), 1e-6)))
        return float(np.mean(errors))

    return score


def _for_session(sess, feeds: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    names = [i.name for i in sess.get_inputs()]
    return [{n: f[n] for n in names} for f in feeds]


# Messages of ONNX Runtime's quantiser that say nothing about this pipeline's output (matched at the
# start of the message): pre-processing is always run (``_preprocess``); shape tensors (int64) are
# never quantised; the calibrators' progress prints.
HARMLESS_MESSAGES = (
    "Please consider to run pre-processing before quantization",
    "Please consider pre-processing before quantization",
    "Inference failed or unsupported type to quantize for tensor",
    "Collecting tensor data and making histogram",
    "Finding optimal threshold for each tensor",
    "Number of tensors :", "Number of histogram bins :", "Number of quantized bins :", "Percentile :",
    "Scenario :",
    "Performing symbolic shape inference",
)
log = logging.getLogger(__name__)


class _DropHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).lstrip().startswith(HARMLESS_MESSAGES)


@contextlib.contextmanager
def _quiet():
    """Drop the quantiser's known-harmless messages (:data:`HARMLESS_MESSAGES`); everything else passes.

    The quantiser logs through the root logger (``logging.warning``) and its shape-inference module
    logger, and prints its calibrators' progress: the filter goes on those loggers and on the root
    handlers, and printed lines other than the known ones are re-logged at INFO.
    """
    drop = _DropHarmless()
    loggers = [logging.getLogger(), logging.getLogger("onnxruntime.quantization.shape_inference")]
    handlers = list(logging.getLogger().handlers)
    for target in loggers + handlers:
        target.addFilter(drop)
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer):
            yield
    finally:
        for target in loggers + handlers:
            target.removeFilter(drop)
        for line in buffer.getvalue().splitlines():
            if line.strip() and not line.lstrip().startswith(HARMLESS_MESSAGES):
                log.info("onnxruntime.quantization: %s", line.strip())
