"""A verification-only copy of a graph whose branch codes are outputs too (plop-verify, issue 25).

The heads of PLOP read four codes (``plop_runtime.spec.BRANCHES``): the image code, the BEV code and
the ego and neighbour track codes. A bundle's outputs alone cannot say whether one of them broke
(the trajectories of a model that ignores its camera do not move when the image encoder does), so
the verifier compares the codes themselves with the float model's. :func:`probe_model` returns a
copy of the graph with each code added as a graph output named ``verify.<branch>``, through an
Identity node; the shipped model.onnx is not touched, and the engines run the copy exactly as they
run the bundle (:func:`probe_bundle` gives the runtime a Bundle of it).

Why a copy with extra outputs rather than an engine's own intermediate-output facility: it is the
one form every engine takes (ONNX Runtime and OpenVINO read it like any model, with their normal
graph optimisations), while the engines' debugging paths differ (OpenVINO has none for a compiled
model) and would not run what the car runs.

Where the codes are (:func:`find_branches`). The TorchScript exporter names nodes after the leaf
module that made them within the fx-traced graph (``/fc/Gemm``, ``/fc_1/Gemm``, ``/lstm_1/LSTM``),
not after the full module path, so node names cannot say which ``fc`` is the image code's; the
weight initializers keep the full path (``image_code.fc.weight``). The rules, which hold in the
FP32 graph, after static QDQ and dynamic quantisation, and after the ego-head selection:

- image / bev: the node reading the weight ``image_code.fc.weight`` / ``bev_encoder.fc.weight``
  (directly, through a DequantizeLinear, or quantised as ``..._quantized``), then forward through
  the dynamic recipe's rescale (Cast, Mul) and the bias Add to the ReLU; the ReLU's output is the
  code (a static QDQ graph folds the ReLU into the layer, whose output keeps the ReLU's name).
- ego / nbr: the LSTM (or DynamicQuantizeLSTM) whose input depends on ``ego_past`` / ``nbr_past``,
  forward through Squeeze / Transpose to the Gather of the last step; for the neighbours also the
  Reshape that restores (batch, neighbours, hidden).

Where the code is quantised, the copy outputs what the heads read: the DequantizeLinear after it.
"""

from __future__ import annotations

import copy
import dataclasses

import onnx
from onnx import helper

from plop_runtime import selfcheck, spec
from plop_runtime.bundle import Bundle, IOSpec
from plop_runtime.errors import ExportError

OUTPUT_PREFIX = "verify."
_WEIGHTS = {"image": "image_code.fc.weight", "bev": "bev_encoder.fc.weight"}
_TRACKS = {"ego": "ego_past", "nbr": "nbr_past"}
_DENSE = ("Gemm", "MatMul", "MatMulInteger", "QLinearMatMul")
_RESCALE = ("Cast", "Mul", "Add")  # the dynamic recipe's integer-to-float rescale, and the bias


class _Graph:
    """Producer and consumer maps of a graph's main body."""

    def __init__(self, graph: onnx.GraphProto) -> None:
        self.graph = graph
        self.producer = {o: n for n in graph.node for o in n.output if o}
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for n in graph.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.initializers = {i.name for i in graph.initializer}

    def sole_consumer(self, tensor: str) -> onnx.NodeProto | None:
        users = self.consumers.get(tensor, [])
        return users[0] if len(users) == 1 else None

    def dequantized(self, tensor: str) -> str:
        """What the consumers of ``tensor`` read: the DequantizeLinear output where a Quantize /
        DequantizeLinear pair follows it, else ``tensor``."""
        q = self.sole_consumer(tensor)
        if q is not None and q.op_type == "QuantizeLinear":
            dq = next((n for n in self.consumers.get(q.output[0], []) if n.op_type == "DequantizeLinear"), None)
            if dq is not None:
                return dq.output[0]
        return tensor

    def reads_weight(self, node: onnx.NodeProto, weight: str) -> bool:
        for i in node.input:
            source = i
            producer = self.producer.get(i)
            if producer is not None and producer.op_type == "DequantizeLinear":
                source = producer.input[0]
            if source in self.initializers and (source == weight or source.startswith(weight + "_")):
                return True
        return False

    def depends_on(self, tensor: str, graph_input: str) -> bool:
        seen, stack = set(), [tensor]
        while stack:
            t = stack.pop()
            if t == graph_input:
                return True
            node = self.producer.get(t)
            if node is None or id(node) in seen:
                continue
            seen.add(id(node))
            stack.extend(i for i in node.input if i)
        return False

    def follow(self, tensor: str, through: tuple[str, ...], until: tuple[str, ...]) -> str | None:
        """From ``tensor``, along sole consumers of the ops ``through`` (Quantize / DequantizeLinear
        pairs skipped), to the output of the first op in ``until``; None if the chain ends first."""
        for _ in range(16):
            node = self.sole_consumer(self.dequantized(tensor))
            if node is None:
                return None
            if node.op_type in until:
                return node.output[0]
            if node.op_type not in through:
                return None
            tensor = node.output[0]
        return None


def _dense_code(g: _Graph, weight: str) -> str | None:
    readers = [n for n in g.graph.node if n.op_type in _DENSE and g.reads_weight(n, weight)]
    if len(readers) != 1:
        return None
    out = readers[0].output[0]
    relu = g.follow(out, _RESCALE, ("Relu",))
    return relu or out  # static QDQ folds the ReLU into the layer: its output is the ReLU's tensor


def _track_code(g: _Graph, graph_input: str, unflatten: bool) -> str | None:
    lstms = [n for n in g.graph.node if n.op_type in ("LSTM", "DynamicQuantizeLSTM")
             and g.depends_on(n.input[0], graph_input)]
    if len(lstms) != 1:
        return None
    last = g.follow(lstms[0].output[0], ("Squeeze", "Transpose"), ("Gather", "Slice"))
    if last is None or not unflatten:
        return last
    return g.follow(last, (), ("Reshape",))


def find_branches(model: onnx.ModelProto, outputs: tuple[str, ...] | list[str]) -> dict[str, str]:
    """Branch name -> the tensor of ``model``'s main graph the heads read for it (see the module
    docstring), for the branches a graph keeping ``outputs`` has; "seg" is the output itself.

    Raises ExportError naming every branch not found (a graph from another exporter or toolchain).
    """
    g = _Graph(model.graph)
    found, missing = {}, []
    for branch in spec.branches_for(outputs):
        if branch.name == "seg":
            tensor = branch.module
        elif branch.name in _WEIGHTS:
            tensor = _dense_code(g, _WEIGHTS[branch.name])
        else:
            tensor = _track_code(g, _TRACKS[branch.name], unflatten=branch.name == "nbr")
        if tensor is None:
            missing.append(branch.name)
        else:
            found[branch.name] = tensor if branch.name == "seg" else g.dequantized(tensor)
    if missing:
        hints = {"image": f"the layer reading {_WEIGHTS['image']}", "bev": f"the layer reading {_WEIGHTS['bev']}",
                 "ego": "the LSTM over ego_past and its last step", "nbr": "the LSTM over nbr_past and its last step"}
        raise ExportError("cannot find the code of branch(es) " + ", ".join(f"{m} ({hints[m]})" for m in missing)
                          + " in the graph; it was not written by this plop-export's exporter (torchscript), "
                          "re-export the bundle with it to verify its branches")
    return found


def probe_model(model: onnx.ModelProto, branches: dict[str, str]) -> onnx.ModelProto:
    """A copy of ``model`` whose outputs are its own plus ``verify.<branch>`` for each ``branches``
    entry (branch -> tensor) that is not already an output."""
    probe = copy.deepcopy(model)
    existing = {o.name for o in probe.graph.output}
    for name, tensor in branches.items():
        if tensor in existing:
            continue
        out = OUTPUT_PREFIX + name
        probe.graph.node.append(helper.make_node("Identity", [tensor], [out], name=f"verify/{name}"))
        probe.graph.output.append(helper.make_tensor_value_info(out, onnx.TensorProto.FLOAT, None))
    return probe


def output_name(branch: str, branches: dict[str, str]) -> str:
    """The probe's output that carries ``branch`` (seg: its own output name)."""
    return branches[branch] if branch == "seg" else OUTPUT_PREFIX + branch


def probe_bundle(bundle: Bundle) -> tuple[Bundle, dict[str, str]]:
    """(a Bundle of the verification copy of ``bundle``'s graph, branch -> probe output name).

    The copy declares the bundle's outputs plus one per branch code (shape from
    ``plop_runtime.spec.BRANCHES``), so the runtime's runners check its outputs like any bundle's.
    """
    model = onnx.load_from_string(bundle.model_bytes)
    branches = find_branches(model, bundle.output_names)
    probe = probe_model(model, branches)
    extra = tuple(IOSpec(OUTPUT_PREFIX + b, "float32", spec.resolve_shape(spec.branch_spec(b), bundle.config))
                  for b in branches if b != "seg")
    # The copy is not the shipped graph: the load-time self-check's references are not its own.
    manifest = {k: v for k, v in bundle.manifest.items() if k != selfcheck.SELF_CHECK_KEY}
    copy_ = dataclasses.replace(bundle, model_bytes=probe.SerializeToString(), sha256="(verification copy)",
                                outputs=bundle.outputs + extra, manifest=manifest)
    return copy_, {b: output_name(b, branches) for b in branches}
