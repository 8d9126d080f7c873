"""Per-layer INT8 error: every quantised layer's output against its float counterpart (``plop-verify --layers``).

The report says *where* a static QDQ graph departs from the float one, so a user can choose which
layers to keep in float (``QuantConfig`` / ``nodes_to_exclude``). For each layer of the bundle's
graph that computes on quantised inputs (a node reading a DequantizeLinear output: convolutions,
fully connected layers, pools, reshapes), its output on calibration-like samples is compared with
the same tensor of the float graph: relative RMS error ``sqrt(sum ||int8 - float||^2 / sum
||float||^2)`` over the samples, the same as SQNR (dB, ``-20 log10`` of it), and its share of the
summed errors; rows come worst first. The error of a layer includes what the layers before it
passed on: the first rows of a chain that breaks are where it breaks.

What is used from ONNX Runtime's quantisation debugging tools
(``onnxruntime.quantization.qdq_loss_debug``), and why:

- ``modify_model_output_intermediate_tensors`` makes both graphs output every float tensor;
- ``create_activation_matching`` pairs the QDQ graph's tensors with the float graph's by the
  quantiser's own naming (a tensor ``X`` quantised as ``X`` -> QuantizeLinear -> DequantizeLinear
  ``X_DequantizeLinear_Output``), so a layer's output is read *after* its quantisation, as the next
  layer sees it. That matters here: the quantiser folds each ReLU into the layer before it (the
  layer outputs the ReLU's tensor name, and the QuantizeLinear range does the clamping), so the
  tensor of the same name *before* the QuantizeLinear is not the float graph's.
- ``collect_activations`` is not used: it keeps every tensor of every sample in memory (hundreds of
  MB a sample at the paper preset); the two augmented sessions are run here one sample at a time
  and only the error sums are kept. Its session settings are kept (no graph optimisation: the QDQ
  nodes are run as written, not fused into integer kernels).

Polygraphy's ``--onnx-outputs mark all`` comparison was the other candidate; it compares tensors of
the same name, i.e. the pre-quantisation tensors, which the ReLU folding makes wrong here.

The float counterpart is the bundle's source pruned to its outputs, exported again with the
bundle's exporter settings and passed through the quantiser's own pre-processing
(``quantize._preprocess``): the very graph that was quantised, with the same tensor names. The
head selection of the shipped graph is undone first (``head_select.restore_all_heads``): tensors
inside ``If`` bodies cannot be graph outputs.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from plop_runtime.bundle import Bundle
from plop_runtime.errors import ExportError

from .head_select import restore_all_heads
from .prune import PrunedModel, _format_table
from .verify import SampleSource, _ensure_neighbours


@dataclass(frozen=True)
class LayerError:
    """One quantised layer: node name, op, the tensor compared, its relative RMS error and SQNR."""

    name: str
    op: str
    tensor: str
    rel_error: float
    share: float  # of the summed relative errors of all layers

    @property
    def sqnr_db(self) -> float:
        return float("inf") if self.rel_error == 0 else float(-20 * np.log10(self.rel_error))

    def to_dict(self) -> dict:
        return {"name": self.name, "op": self.op, "tensor": self.tensor, "rel_error": self.rel_error,
                "sqnr_db": self.sqnr_db, "share": self.share}


@dataclass
class LayerReport:
    """Every quantised layer of a graph, worst first; ``unmatched``: layers with no float counterpart."""

    samples: int
    layers: list[LayerError] = field(default_factory=list)
    unmatched: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"samples": self.samples, "layers": [layer.to_dict() for layer in self.layers],
                "unmatched": self.unmatched, "metric": "relative RMS error of the layer's dequantised output "
                "against the float graph's tensor, over the samples; share: of the summed errors"}

    def table(self, limit: int | None = None) -> str:
        rows = [("#", "layer", "op", "rel. error", "SQNR dB", "share")]
        for i, layer in enumerate(self.layers[:limit], 1):
            rows.append((str(i), layer.name, layer.op, f"{layer.rel_error:.3e}", f"{layer.sqnr_db:.1f}",
                         f"{100 * layer.share:.1f} %"))
        shown = len(rows) - 1
        text = (f"per-layer INT8 error ({len(self.layers)} quantised layers, {self.samples} samples, worst first)\n"
                + _format_table(rows))
        if shown < len(self.layers):
            text += f"\n... {len(self.layers) - shown} more (plop-verify --json has them all)"
        if self.unmatched:
            text += f"\nno float counterpart for {len(self.unmatched)} layer(s): {', '.join(self.unmatched[:5])}"
        return text


def quantised_layers(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """The nodes of a QDQ graph that compute on quantised values: any node other than Quantize /
    DequantizeLinear reading a DequantizeLinear output."""
    dequantised = {n.output[0] for n in model.graph.node if n.op_type == "DequantizeLinear"}
    return [n for n in model.graph.node if n.op_type not in ("QuantizeLinear", "DequantizeLinear")
            and any(i in dequantised for i in n.input)]


def _augment(model: onnx.ModelProto, path: Path) -> dict[str, str]:
    """Write ``model`` with every float tensor as an output (ORT's
    ``modify_model_output_intermediate_tensors``) at ``path``; returns added output -> tensor."""
    from onnxruntime.quantization.qdq_loss_debug import modify_model_output_intermediate_tensors

    source = path.with_suffix(".in.onnx")
    onnx.save_model(model, str(source))
    modify_model_output_intermediate_tensors(str(source), str(path))
    source.unlink()
    augmented = onnx.load(str(path), load_external_data=False)
    original = {o.name for o in model.graph.output}
    producer = {o: n for n in augmented.graph.node for o in n.output}
    added = {}
    for out in augmented.graph.output:  # each added output is a Reshape of the tensor it saves
        if out.name not in original and out.name in producer:
            added[out.name] = producer[out.name].input[0]
    return added


def _session(path: Path, threads: int):
    import onnxruntime as ort

    from plop_runtime.engines.onnxruntime import session_options

    return ort.InferenceSession(str(path), session_options(threads, optimise=False), providers=["CPUExecutionProvider"])


def float_graph(pruned: PrunedModel, work: Path, export_config: dict) -> onnx.ModelProto:
    """The graph the quantiser read: ``pruned`` exported with the bundle's ONNX settings, pre-processed."""
    from .onnx_export import OnnxExportConfig, export_onnx
    from .quantize import _preprocess

    settings = export_config.get("onnx") or {}
    fp32, pre = work / "float.onnx", work / "float.pre.onnx"
    export_onnx(pruned, fp32, OnnxExportConfig(**settings))
    _preprocess(fp32, pre, "static-qdq")
    return onnx.load(str(pre))


def layer_report(bundle: Bundle, pruned: PrunedModel, calib: SampleSource, *, samples: int = 8,
                 export_config: dict | None = None, threads: int = 2) -> LayerReport:
    """The per-layer error of ``bundle``'s static QDQ INT8 graph against its float source ``pruned``
    (see the module docstring), on up to ``samples`` of ``calib`` spread evenly over it.
    export_config: the manifest's ``export_config`` (its ONNX settings re-export the float graph)."""
    from onnxruntime.quantization.qdq_loss_debug import create_activation_matching

    quant = bundle.manifest.get("quantization") or {}
    if bundle.precision != "int8" or quant.get("format") != "QDQ":
        what = bundle.precision if bundle.precision != "int8" else f"INT8 {quant.get('recipe', '?')}"
        raise ExportError(f"the per-layer report compares a static QDQ INT8 graph with its float source; this bundle "
                          f"is {what}: export it with --int8 --calib DATA")
    if not len(calib):
        raise ExportError("the per-layer report needs calibration-like samples; the split given is empty")
    qdq = restore_all_heads(onnx.load_from_string(bundle.model_bytes))
    layers = quantised_layers(qdq)
    idx = np.unique(np.linspace(0, len(calib) - 1, min(samples, len(calib))).round().astype(int))
    feeds = [_ensure_neighbours(calib.model_inputs(int(i))) for i in idx]
    with tempfile.TemporaryDirectory(prefix="plop-layers-") as tmp:
        work = Path(tmp)
        for location, data in bundle.external_data.items():  # a graph over 2 GB keeps its tensors beside it
            (work / location).parent.mkdir(parents=True, exist_ok=True)
            (work / location).write_bytes(data)
        reference = float_graph(pruned, work, export_config or {})
        saved_q = _augment(qdq, work / "qdq.aug.onnx")
        saved_f = _augment(reference, work / "float.aug.onnx")
        sess_q, sess_f = _session(work / "qdq.aug.onnx", threads), _session(work / "float.aug.onnx", threads)
        names = [i.name for i in sess_q.get_inputs()]
        noise: dict[str, float] = {}
        power: dict[str, float] = {}
        for f in feeds:
            f = {n: f[n] for n in names}
            acts_q = {saved_q[o]: [v] for o, v in zip([o.name for o in sess_q.get_outputs()], sess_q.run(None, f))
                      if o in saved_q}
            acts_f = {saved_f[o]: [v] for o, v in zip([o.name for o in sess_f.get_outputs()], sess_f.run(None, f))
                      if o in saved_f}
            matched = create_activation_matching(acts_q, acts_f)
            for node in layers:
                tensor = node.output[0]
                pair = matched.get(tensor, {})
                got = pair.get("post_qdq", acts_q.get(tensor))  # dequantised where a QDQ pair follows
                ref = pair.get("float", acts_f.get(tensor))
                if got is None or ref is None:
                    continue
                a, b = np.asarray(ref[0], np.float64).ravel(), np.asarray(got[0], np.float64).ravel()
                if a.shape != b.shape:
                    continue
                noise[tensor] = noise.get(tensor, 0.0) + float(np.sum((b - a) ** 2))
                power[tensor] = power.get(tensor, 0.0) + float(np.sum(a * a))
            del acts_q, acts_f, matched
    errors = {t: float(np.sqrt(noise[t] / power[t])) if power[t] else (0.0 if not noise[t] else float("inf"))
              for t in noise}
    total = sum(e for e in errors.values() if np.isfinite(e)) or 1.0
    report = LayerReport(samples=len(feeds))
    for node in layers:
        tensor = node.output[0]
        if tensor not in errors:
            report.unmatched.append(node.name)
            continue
        report.layers.append(LayerError(name=node.name, op=node.op_type, tensor=tensor, rel_error=errors[tensor],
                                        share=errors[tensor] / total if np.isfinite(errors[tensor]) else 1.0))
    report.layers.sort(key=lambda layer: -layer.rel_error)
    return report
