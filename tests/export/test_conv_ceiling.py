"""benchmarks/conv_ceiling.py: each quantised convolution is found, cut out with its own weights, and timed alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest

from benchmarks import conv_ceiling
from plop_export.onnx_export import export_onnx
from plop_export.prune import prune
from plop_export.quantize import QuantConfig, quantize
from plop_export.verify import parity_feeds


@pytest.fixture(scope="module")
def int8_graph(tiny_model, samples, tmp_path_factory):
    pruned = prune(tiny_model, "no-seg", measure=False)
    root = tmp_path_factory.mktemp("ceiling")
    fp32 = export_onnx(pruned, root / "fp32.onnx")
    result = quantize(fp32, root / "q.onnx", QuantConfig(calib_samples=3, heads="float"), calib=samples, progress=False)
    feeds, _ = parity_feeds(pruned, samples, count=1)
    return result.path.read_bytes(), feeds[0]


def test_every_quantised_convolution_is_found_with_its_multiply_adds(int8_graph):
    c = conv_ceiling
    model_bytes, feeds = int8_graph
    model = c.static_model(model_bytes, feeds)
    convs = c.quantised_convs(model)
    qdq_convs = [n for n in model.graph.node if n.op_type == "Conv"]
    assert convs and len(convs) == len(qdq_convs)  # the default recipe quantises every convolution
    image = next(cv for cv in convs if cv["input_shape"][1:] == [3, *feeds["image"].shape[2:]])
    (n, co, h, w), (ci, k) = image["output_shape"], (image["channels"][0], image["kernel"])
    assert image["macs"] == n * co * h * w * ci * int(np.prod(k))
    for conv in convs:  # requantised outputs: the cut-out conv writes integers, as it does in the graph
        sub = onnx.load_from_string(c.extract(model, conv))
        assert [x.op_type for x in sub.graph.node].count("Conv") == 1
        assert sub.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8
        assert sub.graph.output[0].type.tensor_type.elem_type in (onnx.TensorProto.UINT8, onnx.TensorProto.FLOAT)


def test_the_cut_out_convolution_computes_what_it_does_in_the_graph(int8_graph):
    """Fed the tensor the whole graph gives it, the extracted convolution writes the graph's own output."""
    ort = pytest.importorskip("onnxruntime")
    c = conv_ceiling
    model_bytes, feeds = int8_graph
    model = c.static_model(model_bytes, feeds)
    conv = c.quantised_convs(model)[-1]
    probe = onnx.load_from_string(model_bytes)
    probe.graph.output.extend([onnx.helper.make_empty_tensor_value_info(conv["input"]),
                               onnx.helper.make_empty_tensor_value_info(conv["output"])])
    sess = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    x, y = sess.run([conv["input"], conv["output"]], feeds)
    alone = ort.InferenceSession(c.extract(model, conv), providers=["CPUExecutionProvider"])
    assert np.array_equal(alone.run(None, {conv["input"]: x})[0], y)


def test_measure_times_each_convolution_in_the_graph_and_alone(int8_graph):
    pytest.importorskip("openvino")
    c = conv_ceiling
    model_bytes, feeds = int8_graph
    report = c.measure_model(model_bytes, feeds, runs=2, threads=1)
    s = report["summary"]
    assert s["timed"] == s["convolutions"] == len(report["convolutions"])
    assert all(cv["graph_ms"] > 0 and cv["alone_ms"] > 0 for cv in report["convolutions"])
    assert s["floor_ms_at_best_rate"] <= s["alone_ms"] + 1e-9  # the best rate bounds every conv's
    table = c.markdown(report)
    assert table.count("\n| /") == s["convolutions"] and "of the nominal peak" in table


def test_a_float_graph_is_refused_by_name(tiny_model, samples, tmp_path):
    pytest.importorskip("openvino")
    c = conv_ceiling
    pruned = prune(tiny_model, "no-seg", measure=False)
    fp32 = export_onnx(pruned, tmp_path / "fp32.onnx")
    feeds, _ = parity_feeds(pruned, samples, count=1)
    with pytest.raises(ValueError, match="no quantised convolutions"):
        c.measure_model(Path(fp32).read_bytes(), feeds[0], runs=1, threads=1)
