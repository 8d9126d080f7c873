"""plop_export.head_select: only the commanded ego head runs, and the graph's answer does not change."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from plop_export.head_select import restore_all_heads, select_ego_head
from plop_export.onnx_export import export_onnx
from plop_export.prune import prune

ort = pytest.importorskip("onnxruntime")


def _session(model: onnx.ModelProto):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module", params=["no-seg", "ego-only", "full"])
def plain(request, tiny_model, tmp_path_factory):
    pruned = prune(tiny_model, request.param, measure=False)
    path = export_onnx(pruned, tmp_path_factory.mktemp("heads") / f"{request.param}.onnx")
    return pruned, onnx.load(str(path))


def _feeds(pruned, batch: int, commands: list[int], seed: int = 0) -> dict[str, np.ndarray]:
    inputs = pruned.example_inputs(batch=batch, neighbours=3, seed=seed)
    feeds = {k: v.numpy() for k, v in inputs.items() if k in pruned.inputs}
    feeds["command"] = np.asarray(commands, np.int64)
    return feeds


def _ifs(graph: onnx.GraphProto) -> int:
    n = 0
    for node in graph.node:
        if node.op_type == "If":
            n += 1
            n += sum(_ifs(a.g) for a in node.attribute if a.type == onnx.AttributeProto.GRAPH)
    return n


def test_the_rewrite_finds_one_stack_per_command(plain, tiny_config):
    _, model = plain
    selected, info = select_ego_head(model)
    assert info.applied and info.commands == tiny_config.num_commands == 4
    assert len(set(info.nodes_per_head)) == 1 and info.nodes_per_head[0] > 3  # every head its own FC stack
    assert _ifs(selected.graph) == 4  # command 0, 1, 2, 3, then the one-hot path
    assert not any(n.op_type == "Einsum" for n in selected.graph.node)  # moved into the last branch
    onnx.checker.check_model(selected)
    assert any(n.op_type == "Einsum" for n in model.graph.node)  # the input model is left as it was


def test_restoring_all_heads_gives_back_the_plain_graph(plain):
    """The per-layer INT8 report undoes the selection: the same nodes under the same names, no If left."""
    pruned, model = plain
    restored = restore_all_heads(select_ego_head(model)[0])
    onnx.checker.check_model(restored)
    key = lambda n: (n.name, n.op_type, tuple(n.input), tuple(n.output))  # noqa: E731
    assert sorted(map(key, restored.graph.node)) == sorted(map(key, model.graph.node))
    feeds = _feeds(pruned, 2, [1, 3])
    for a, b in zip(_session(model).run(None, feeds), _session(restored).run(None, feeds)):
        np.testing.assert_array_equal(a, b)
    assert restore_all_heads(model) is model  # nothing selected: unchanged


@pytest.mark.parametrize("commands", [[0], [1], [2], [3], [2, 2], [0, 3], [3, 1], [7], [-1], [1, 9]])
def test_every_command_and_batch_gives_the_plain_graphs_answer(plain, commands):
    """Batch 1 and uniform batches take a selected head; mixed batches and unknown commands the
    original one-hot path (an unknown command selects nothing: all-zero heads, as before)."""
    pruned, model = plain
    selected, _ = select_ego_head(model)
    feeds = _feeds(pruned, len(commands), commands)
    want = _session(model).run(None, feeds)
    got = _session(selected).run(None, feeds)
    for name, a, b in zip(pruned.outputs, want, got):
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6, err_msg=name)


def test_the_other_heads_are_not_computed(plain):
    """NaN weights in head 2 poison command 0's answer in the one-hot graph (0 * NaN) but not in the
    selected one, which never runs head 2; command 2 itself is NaN in both."""
    pruned, model = plain
    poisoned = onnx.ModelProto()
    poisoned.CopyFrom(model)
    for init in poisoned.graph.initializer:
        if init.name == "ego_heads.2.out.weight":
            init.CopyFrom(numpy_helper.from_array(np.full_like(numpy_helper.to_array(init), np.nan), init.name))
            break
    else:
        pytest.fail("no ego_heads.2.out.weight initializer in the exported graph")
    selected, info = select_ego_head(poisoned)
    assert info.applied
    feeds = _feeds(pruned, 1, [0])
    assert np.isnan(_session(poisoned).run(["ego_coef"], feeds)[0]).any()
    assert np.isfinite(_session(selected).run(["ego_coef"], feeds)[0]).all()
    feeds["command"] = np.array([2], np.int64)
    assert np.isnan(_session(selected).run(["ego_coef"], feeds)[0]).all()


def test_a_graph_without_per_command_heads_is_returned_unchanged():
    x = helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 4])
    y = helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4])
    model = helper.make_model(helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y]))
    same, info = select_ego_head(model)
    assert same is model and not info.applied and "no one-hot command selection" in info.reason


def test_openvino_runs_the_selected_graph_to_the_same_answer(plain):
    ov = pytest.importorskip("openvino")
    pruned, model = plain
    selected, _ = select_ego_head(model)
    core = ov.Core()
    compiled = {k: core.compile_model(core.read_model(m.SerializeToString(), b""), "CPU",
                                      {"INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32"})
                for k, m in (("plain", model), ("selected", selected))}
    for c in range(4):
        feeds = _feeds(pruned, 1, [c], seed=c)
        want = compiled["plain"](feeds)
        got = compiled["selected"](feeds)
        for out in compiled["plain"].outputs:
            name = out.get_any_name()
            other = next(o for o in compiled["selected"].outputs if o.get_any_name() == name)
            np.testing.assert_allclose(got[other], want[out], rtol=1e-5, atol=1e-5, err_msg=f"{name}, command {c}")


def test_the_exported_bundle_ships_the_selected_graph_and_says_so(tiny_model, tmp_path):
    from plop_export.pipeline import export_bundle

    on = export_bundle(tiny_model, tmp_path / "on", variant="no-seg", progress=False)
    off = export_bundle(tiny_model, tmp_path / "off", variant="no-seg", progress=False, select_head=False)
    report_on = json.loads((on / "plop.json").read_text())["reports"]["ego_head_selection"]
    report_off = json.loads((off / "plop.json").read_text())["reports"]["ego_head_selection"]
    assert report_on["applied"] and report_on["commands"] == 4
    assert not report_off["applied"] and "disabled" in report_off["reason"]
    assert _ifs(onnx.load(str(on / "model.onnx")).graph) == 4
    assert _ifs(onnx.load(str(off / "model.onnx")).graph) == 0


def test_the_node_list_is_sorted_on_what_each_node_reads():
    """The If reads outer-scope tensors its own inputs do not name; the sort honours them and keeps the
    original order where it can."""
    from plop_export.head_select import _toposort

    a = helper.make_node("Relu", ["x"], ["a"], name="a")
    b = helper.make_node("Relu", ["a"], ["b"], name="b")
    c = helper.make_node("Relu", ["x"], ["c"], name="c")
    sel = helper.make_node("Identity", ["x"], ["s"], name="sel")  # reads "b" from the outer scope
    use = helper.make_node("Relu", ["s"], ["y"], name="use")
    nodes = [use, a, sel, c, b]
    needs = {id(n): set(n.input) for n in nodes}
    needs[id(sel)] |= {"b"}
    rank = {id(n): i for i, n in enumerate([a, sel, b, c, use])}
    assert [n.name for n in _toposort(nodes, needs, rank)] == ["a", "b", "sel", "c", "use"]
    needs[id(a)] |= {"y"}  # a cycle: a -> b -> sel -> use -> a
    with pytest.raises(ValueError, match="cycle"):
        _toposort(nodes, needs, rank)
