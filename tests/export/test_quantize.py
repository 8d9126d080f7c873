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
from plop_runtime.tools.sysinfo import cpu_isa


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


# Recipes, what they are meant to run, and what ran (issue 12) ----------------------------------

def _activation_zero_points(model: onnx.ModelProto) -> list[np.ndarray]:
    """Zero points of the QuantizeLinear nodes that quantise activations (not initialisers)."""
    inits = {i.name: i for i in model.graph.initializer}
    out = []
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear" and node.input[0] not in inits and len(node.input) > 2:
            out.append(onnx.numpy_helper.to_array(inits[node.input[2]]))
    return out


def test_default_recipe_is_unsigned_asymmetric_and_records_intended_kernels(fp32, samples, tmp_path):
    config = QuantConfig(calib_samples=4, heads="float")
    assert (config.activation_type, config.activation_symmetric, config.per_channel) == ("quint8", False, True)
    result = quantize(fp32[1], tmp_path / "u8.onnx", config, calib=samples, progress=False)
    zps = _activation_zero_points(onnx.load(str(result.path)))
    assert zps and all(z.dtype == np.uint8 for z in zps)
    assert any(int(z.max()) > 0 for z in zps)  # asymmetric: zero points follow the ranges
    entry = result.to_dict()
    assert entry["activation_type"] == "quint8" and entry["activation_symmetric"] is False
    kernels = entry["intended_kernels"]
    assert kernels["convolutions"] == "int8"
    assert kernels["openvino"]["amx"] == "brgconv_avx512_amx_I8" and "QLinearConv" in kernels["onnxruntime"]["any"]


def test_symmetric_activations_put_the_zero_point_mid_range(fp32, samples, tmp_path):
    for act, mid in (("quint8", 128), ("qint8", 0)):
        result = quantize(fp32[1], tmp_path / f"{act}.onnx", QuantConfig(calib_samples=3, heads="float",
                          activation_type=act, activation_symmetric=True), calib=samples, progress=False)
        zps = _activation_zero_points(onnx.load(str(result.path)))
        assert zps and all(int(z.min()) == int(z.max()) == mid for z in zps), act


def test_signed_asymmetric_is_the_recorded_float_fallback():
    from plop_export.quantize import intended_kernels

    bad = intended_kernels(QuantConfig(activation_type="qint8", activation_symmetric=False))
    assert "f32" in bad["openvino"]["amx"] and bad["openvino"]["avx512_vnni"] == "brgconv_avx512_I8"
    assert "float (measured)" in bad["convolutions"]
    good = intended_kernels(QuantConfig(activation_type="qint8", activation_symmetric=True))
    assert good["openvino"]["amx"] == "brgconv_avx512_amx_i8"
    assert intended_kernels(QuantConfig(recipe="dynamic"))["convolutions"].startswith("float")


def _openvino_convolutions(fp32, samples, tmp_path, act: str, symmetric: bool) -> tuple[dict, dict]:
    """(OpenVINO's kernel report of the recipe's INT8 graph on this CPU, the recipe's intended kernels)."""
    ov = pytest.importorskip("openvino")
    from plop_export.quantize import intended_kernels
    from plop_runtime.tools import engine_kernels as kernels

    config = QuantConfig(calib_samples=3, heads="float", activation_type=act, activation_symmetric=symmetric)
    result = quantize(fp32[1], tmp_path / "q.onnx", config, calib=samples, progress=False)
    core = ov.Core()
    compiled = core.compile_model(core.read_model(str(result.path)), "CPU",
                                  {"INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32"})
    intended = intended_kernels(config)
    report = kernels.openvino_report(compiled, "int8", intended=intended["openvino"].get(kernels.cpu_isa()))
    assert report["conv_layers"] > 0 and report["isa"] == kernels.cpu_isa()
    return report, intended


@pytest.mark.parametrize("act,symmetric", [("quint8", False), ("qint8", False), ("qint8", True)])
def test_openvino_runs_what_the_recipe_records_for_this_isa(fp32, samples, tmp_path, act, symmetric):
    """The manifest's claim checked on the engine, on the CPU the test runs on: the recipe records per ISA
    which convolution kernel OpenVINO runs (integer, or the measured float fall-back), and the engine runs
    that kind, with the kernel report's warning exactly where it runs float."""
    from plop_runtime.tools import engine_kernels as kernels

    report, intended = _openvino_convolutions(fp32, samples, tmp_path, act, symmetric)
    expected = intended["openvino"].get(report["isa"])
    if expected is None:
        pytest.skip(f"the recipe records no OpenVINO kernel for this CPU's ISA ({report['isa']})")
    assert report["intended"] == expected
    if kernels.primitive_is_integer(expected):
        assert report["conv_integer"] == report["conv_layers"] and report["warning"] is None, report
    else:
        assert report["conv_integer"] == 0 and "float kernels" in report["warning"] and report["float_fallback"]
        assert "foresees it" in report["warning"]


@pytest.mark.skipif(cpu_isa() != "amx", reason=f"the signed-activation float fall-back is an AMX behaviour; "
                                               f"this CPU's ISA is {cpu_isa()}")
def test_signed_asymmetric_activations_fall_back_to_float_on_amx(fp32, samples, tmp_path):
    report, _ = _openvino_convolutions(fp32, samples, tmp_path, "qint8", False)
    assert report["conv_integer"] == 0 and all(p.endswith("f32") for p in report["conv_primitives"])


@pytest.mark.skipif(cpu_isa() != "avx512_vnni", reason=f"measured on AVX-512 VNNI CPUs without AMX (AMD EPYC Zen 4); "
                                                       f"this CPU's ISA is {cpu_isa()}")
def test_signed_asymmetric_activations_run_integer_kernels_on_avx512_vnni(fp32, samples, tmp_path):
    report, _ = _openvino_convolutions(fp32, samples, tmp_path, "qint8", False)
    assert report["conv_integer"] == report["conv_layers"], report
    assert all("avx512" in p and p.endswith("_I8") and "amx" not in p for p in report["conv_primitives"]), report


def test_onnxruntime_runs_integer_convolutions_for_the_default_recipe(fp32, samples, tmp_path):
    from plop_runtime.tools import engine_kernels as kernels

    pruned, path = fp32
    result = quantize(path, tmp_path / "q.onnx", QuantConfig(calib_samples=3, heads="float"), calib=samples,
                      progress=False)
    feeds, _ = parity_feeds(pruned, samples, count=1)
    report = kernels.ort_report(result.path.read_bytes(), feeds[0], "int8", threads=1, runs=1)
    assert report["conv_layers"] > 0 and report["conv_integer"] == report["conv_layers"]
    assert "QLinearConv" in report["conv_primitives"] and report["warning"] is None


def test_quiet_drops_only_the_known_harmless_messages(caplog):
    import logging

    from plop_export.quantize import _quiet

    root = logging.getLogger()
    level = root.level
    with caplog.at_level(logging.INFO):
        with _quiet():
            logging.warning("Please consider to run pre-processing before quantization. See ...")
            logging.warning("Bias of Gemm node 'x' is not constant. Please exclude this node")
            logging.getLogger("onnxruntime.quantization.shape_inference").info("Performing symbolic shape inference...")
            print("Collecting tensor data and making histogram ...")
            print("something the calibrator has not said before")
    text = caplog.text
    assert "pre-processing" not in text and "symbolic shape inference" not in text and "histogram" not in text
    assert "Bias of Gemm node" in text  # a real message passes
    assert "something the calibrator has not said before" in text  # unknown prints are re-logged, not swallowed
    assert root.level == level and not any(type(f).__name__ == "_DropHarmless" for f in root.filters)
    logging.warning("Please consider to run pre-processing before quantization (outside)")
    assert "(outside)" in caplog.text  # the filter is gone after the block
