"""What each engine ran: layer kernels from OpenVINO's runtime graph and ONNX Runtime's profiler."""

from __future__ import annotations

import numpy as np
import pytest

import test_bundle as bundles
from plop_runtime.tools import engine_kernels as kernels
from plop_runtime.bundle import load_bundle
from plop_runtime.engines import create_runner
from plop_runtime.errors import EngineError
from plop_runtime.tools.engine_kernels import _ov_integer, _summary, expected_precision, main_primitive


def _layer(name, kind, prim, integer, heavy=True):
    return {"name": name, "type": kind, "precision": "", "primitive": prim, "heavy": heavy, "integer": integer,
            "ms": 1.0}


def test_float_convolutions_of_an_int8_bundle_are_a_warned_fallback():
    layers = [_layer("c1", "Convolution", "brgconv_avx512_f32", False),
              _layer("c2", "Convolution", "brgconv_avx512_amx_I8", True),
              _layer("fc", "FullyConnected", "brgemm_avx512_f32", False),  # heads in float by design: no warning
              _layer("r", "Reorder", "jit_uni_I8", True, heavy=False)]
    report = _summary(layers, "int8", "openvino")
    assert (report["conv_layers"], report["conv_integer"], report["heavy_layers"]) == (2, 1, 3)
    assert report["float_fallback"] == ["c1 (brgconv_avx512_f32)"]
    assert "1 of 2 convolutions" in report["warning"] and "brgconv_avx512_f32" in report["warning"]
    assert report["heavy_ms"] == 3.0
    assert _summary(layers, "fp32", "openvino")["warning"] is None  # an FP32 bundle has nothing to fall back from
    assert main_primitive(report) in ("brgconv_avx512_f32", "brgconv_avx512_amx_I8")
    assert main_primitive(None) == "-"
    # A convolution the recipe keeps float on purpose (the segmentation classifier) is listed, not warned;
    # one float convolution beyond those is.
    intended = _summary(layers, "int8", "openvino", intended_float_convs=1)
    assert intended["float_fallback"] == ["c1 (brgconv_avx512_f32)"] and intended["warning"] is None
    two = layers + [_layer("c3", "Convolution", "brgconv_avx512_1x1_f32", False)]
    assert "2 of 3 convolutions" in _summary(two, "int8", "openvino", intended_float_convs=1)["warning"]


def test_intended_float_convolutions_come_from_the_recipe_exclusions():
    from plop_runtime.tools.engine_kernels import intended_float_convs

    manifest = {"quantization": {"nodes_excluded": [
        "/classify/Conv", "/lstm/LSTM", "/out/Gemm", "/Concat_10", "/head/Conv_3"]}}
    assert intended_float_convs(manifest) == 2
    assert intended_float_convs({}) == 0 and intended_float_convs(None) == 0


@pytest.mark.parametrize("precision,primitive,integer", [
    ("u8", "brgconv_avx512_amx_I8", True), ("i8", "brgconv_avx512_amx_i8", True),
    ("i8", "brgconv_avx512_f32", False),  # the primitive's type wins over the declared precision
    ("f32", "brgconv_avx512_f32", False), ("bf16", "brgconv_avx512_amx_bf16", False),
    ("u8", "unknown", True), ("f32", "gemm_mlas_f32", False)])
def test_openvino_integer_rule(precision, primitive, integer):
    assert _ov_integer(precision, primitive) is integer


def test_dynamic_int8_bundles_keep_float_convolutions_by_design(tmp_path):
    bundle = load_bundle(bundles.make_bundle(tmp_path, "no-seg", precision="int8"))
    assert bundle.precision == "int8" and expected_precision(bundle) == "fp32"


def _feeds(bundle):
    from plop_runtime.engines.auto import trial_feeds

    return trial_feeds(bundle)


def test_onnxruntime_report_profiles_the_optimised_graph(tmp_path):
    bundle = load_bundle(bundles.make_bundle(tmp_path, "no-seg"))
    with create_runner("onnxruntime", bundle, threads=1) as runner:
        with pytest.raises(EngineError, match="pass feeds"):
            runner.kernel_report()
        report = runner.kernel_report(_feeds(bundle))
    assert report["engine"] == "onnxruntime" and report["conv_layers"] > 0
    assert report["conv_integer"] == 0 and report["warning"] is None  # FP32 bundle
    assert set(report["conv_primitives"]) <= set(kernels.ORT_FLOAT) and report["heavy_ms"] > 0


def test_openvino_report_reads_the_runtime_graph(tmp_path):
    pytest.importorskip("openvino")
    bundle = load_bundle(bundles.make_bundle(tmp_path, "no-seg"))
    runner = create_runner("openvino", bundle, threads=1)
    with pytest.raises(EngineError, match="active openvino runner"):
        runner.kernel_report()
    with runner:
        report = runner.kernel_report()
    assert report["engine"] == "openvino" and report["conv_layers"] > 0 and report["precision_hint"] == "f32"
    assert all(not p.lower().endswith("_i8") for p in report["conv_primitives"])


def test_engines_without_a_report_give_none(tmp_path):
    from plop_runtime.engines.base import Runner

    class Other(Runner):
        name = "other"

        def activate_impl(self):
            pass

        def infer_impl(self, feeds):
            return {}

    assert Other(load_bundle(bundles.make_bundle(tmp_path, "no-seg"))).kernel_report({"x": np.zeros(1)}) is None


@pytest.mark.parametrize("flags,isa", [
    ({"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16"}, "amx"),
    ({"avx2", "avx512f", "avx512_vnni", "avx512_bf16"}, "avx512_vnni"),  # AMD EPYC Zen 4
    ({"avx2", "avx512f"}, "avx512"), ({"avx2", "avx_vnni"}, "avx2_vnni"), ({"avx2"}, "avx2"), (set(), "generic")])
def test_isa_classes_from_cpu_flags(flags, isa):
    from plop_runtime.tools.sysinfo import cpu_isa

    assert cpu_isa(flags) == isa


def test_isa_follows_the_onednn_cap(monkeypatch):
    from plop_runtime import cpu
    from plop_runtime.tools import sysinfo

    monkeypatch.setattr(cpu, "read_cpuinfo", lambda path="/proc/cpuinfo": (
        "Xeon", {"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16"}))
    assert sysinfo.cpu_isa() == "amx"
    monkeypatch.setenv(sysinfo.ISA_CAP_ENV, "AVX512_CORE_VNNI")
    assert sysinfo.cpu_isa() == "avx512_vnni"
    assert cpu.engine_isa("openvino") == "avx512_vnni"  # oneDNN obeys the cap
    assert cpu.engine_isa("onnxruntime") == "amx"  # MLAS has no cap: it runs the CPU's own kernels
    monkeypatch.setenv(sysinfo.ISA_CAP_ENV, "AVX2")
    assert sysinfo.cpu_isa() == "avx2"


def test_the_intended_kernel_is_read_for_the_isa():
    from plop_runtime.tools.engine_kernels import intended_primitive

    manifest = {"quantization": {"intended_kernels": {
        "openvino": {"amx": "brgconv_avx512_f32 (float fall-back)", "avx512_vnni": "brgconv_avx512_I8"},
        "onnxruntime": {"any": "QLinearConv"}}}}
    assert intended_primitive(manifest, "openvino", "amx").startswith("brgconv_avx512_f32")
    assert intended_primitive(manifest, "openvino", "avx512_vnni") == "brgconv_avx512_I8"
    assert intended_primitive(manifest, "openvino", "avx2") is None
    assert intended_primitive(manifest, "onnxruntime", "avx2") == "QLinearConv"
    assert intended_primitive({}, "openvino") is None
    assert kernels.primitive_is_integer("brgconv_avx512_amx_I8") and kernels.primitive_is_integer("jit_avx2_I8")
    assert not kernels.primitive_is_integer("brgconv_avx512_f32 (float fall-back measured on AMX)")


def test_a_foreseen_fallback_says_so():
    layers = [_layer("c1", "Convolution", "brgconv_avx512_f32", False)]
    report = _summary(layers, "int8", "openvino", intended="brgconv_avx512_f32 (float fall-back measured on AMX)")
    assert "foresees it" in report["warning"] and report["isa"] and report["intended"].startswith("brgconv")
    assert "foresees" not in _summary(layers, "int8", "openvino", intended="brgconv_avx512_I8")["warning"]
