"""INT8: the static QDQ and dynamic recipes run, keep the LSTMs and heads in float, report errors."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from plop_export.onnx_export import count_ops, export_onnx
from plop_export.prune import prune
from plop_export.quantize import RECIPES, QuantConfig, float_tail_nodes, quantize
from plop_export.verify import check_parity, parity_feeds
from plop_runtime.errors import ConfigError, ExportError


@pytest.fixture(scope="module")
def fp32(tiny_model, tmp_path_factory):
    pruned = prune(tiny_model, "no-seg", measure=False)
    return pruned, export_onnx(pruned, tmp_path_factory.mktemp("q") / "fp32.onnx")


def test_recipe_table():
    assert set(RECIPES) == {"static-qdq", "dynamic"}
    with pytest.raises(ConfigError, match="unknown quantisation recipe"):
        QuantConfig(recipe="fp8")
    with pytest.raises(ConfigError, match="calibration method"):
        QuantConfig(calib_method="mse")


def test_output_tails_stop_at_the_last_weighted_layer(fp32):
    model = onnx.load(str(fp32[1]))
    by_name = {n.name: n.op_type for n in model.graph.node}
    tail = float_tail_nodes(model)
    ops = {by_name[n] for n in tail}
    assert {"Softmax", "Softplus"} <= ops and ops & {"Gemm", "MatMul"}
    assert "Conv" not in ops and "LSTM" not in ops


def test_static_qdq_runs_and_reports_errors(fp32, samples, tmp_path):
    pruned, path = fp32
    result = quantize(path, tmp_path / "int8.onnx", QuantConfig(calib_samples=6), calib=samples, progress=False)
    model = onnx.load(str(result.path))
    assert count_ops(model, "LSTM") == 2  # left in float
    assert count_ops(model, "QuantizeLinear") > 0 and count_ops(model, "DequantizeLinear") > 0
    entry = result.to_dict()
    assert entry["calib_samples"] == 6 and entry["per_channel"] and entry["format"] == "QDQ"
    lstm_names = {n.name for n in model.graph.node if n.op_type == "LSTM"}
    assert lstm_names <= set(entry["nodes_excluded"])
    heads = entry["heads"]
    assert heads["chosen"] in ("float", "int8") and heads["error_heads_float"] > 0 and heads["error_heads_int8"] > 0
    feeds, cases = parity_feeds(pruned, samples, count=2)
    report = check_parity(pruned, result.path, feeds, precision="int8", cases=cases)
    for out in report.outputs:
        assert np.isfinite(out.max_abs) and 0 < out.mean_abs <= out.p99_abs <= out.max_abs
    assert "p99 abs" in report.table()


def test_dynamic_recipe_quantises_lstm_and_fc(fp32, tmp_path):
    result = quantize(fp32[1], tmp_path / "dyn.onnx", QuantConfig(recipe="dynamic"))
    model = onnx.load(str(result.path))
    assert count_ops(model, "DynamicQuantizeLSTM") == 2
    assert count_ops(model, "MatMulInteger") > 0 and count_ops(model, "ConvInteger") == 0


def test_static_needs_calibration_data(fp32, tmp_path):
    with pytest.raises(ExportError, match="needs calibration data"):
        quantize(fp32[1], tmp_path / "x.onnx", QuantConfig())
