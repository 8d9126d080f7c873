"""plop-bench: repeat windows with median and spread, untimed re-priming, kernels, roofline, load."""

from __future__ import annotations

import os
import time

import pytest

import test_bundle as bundles
from plop_runtime.tools import bench
from plop_runtime.errors import ConfigError


def test_timed_loop_records_what_fn_returns_and_calls_on_record():
    calls = {"n": 0, "rec": 0}

    def fn() -> float:
        calls["n"] += 1
        time.sleep(0.002)  # untimed work inside the call (re-priming) stays out
        return 0.001

    times, timed = bench._timed_loop(fn, 0.01, 0.03, on_record=lambda: calls.__setitem__("rec", calls["rec"] + 1))
    assert times and all(t == 0.001 for t in times)
    assert timed == pytest.approx(0.001 * len(times)) and calls["rec"] == len(times) < calls["n"]


@pytest.mark.parametrize("engine,prims,integer,flags,kind", [
    ("openvino", {"brgconv_avx512_amx_I8": 19}, 19, ["avx512f", "avx512_vnni", "amx_int8"], "amx-int8"),
    ("openvino", {"brgconv_avx512_I8": 19}, 19, ["avx512f", "avx512_vnni"], "avx512-vnni-int8"),
    ("openvino", {"brgconv_avx512_f32": 19}, 0, ["avx512f", "amx_int8"], "avx512-fp32"),
    ("openvino", {"jit_avx2_I8": 19}, 19, ["avx2"], "avx2-int8"),
    ("openvino", {"brgconv_avx512_amx_bf16": 3}, 0, ["avx512f", "amx_bf16"], "amx-bf16"),
    ("onnxruntime", {"QLinearConv": 19}, 19, ["avx512f", "avx512_vnni", "amx_int8"], "avx512-vnni-int8"),
    ("onnxruntime", {"FusedConv": 19}, 0, ["avx2"], "avx2-fp32"),
])
def test_kernel_kind_from_what_ran(engine, prims, integer, flags, kind):
    got, basis = bench.kernel_kind(engine, {"conv_primitives": prims, "conv_integer": integer}, flags)
    assert got == kind and basis


def test_torch_peers_kinds_are_stated_assumptions():
    flags = ["avx512f", "avx512_vnni", "avx512_bf16", "amx_int8", "amx_bf16"]
    assert bench.kernel_kind("torch-pt2e-int8", None, flags)[0] == "amx-int8"
    assert bench.kernel_kind("torch-compile-bf16", None, flags)[0] == "amx-bf16"
    kind, basis = bench.kernel_kind("torch-eager", None, flags)
    assert kind == "avx512-fp32" and basis.startswith("assumed")
    assert bench.peak_macs("amx-int8", 2, 2.0) == 1024 * 2 * 2e9


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="repeats"):
        bench.BenchSettings(bundles=("b",), repeats=0)
    with pytest.raises(ConfigError, match="unknown torch peers"):
        bench.BenchSettings(bundles=("b",), torch_engines=("torch-jit",))


@pytest.fixture(scope="module")
def case_result(tmp_path_factory):
    folder = bundles.make_bundle(tmp_path_factory.mktemp("bench"), "no-seg")
    case = {"bundle": str(folder), "engine": "onnxruntime", "threads": 1, "cores": None, "data": None,
            "frames": 22, "duration": 0.6, "warmup": 0.1, "end_to_end": True, "engine_only": True,
            "checkpoint": None, "repeats": 3}
    return bench.measure_case(case)


def test_case_has_windows_kernels_roofline_and_load(case_result):
    r = case_result
    for mode in ("end_to_end", "engine_only"):
        d = r[mode]
        assert d["repeats"] == 3 and len(d["fps_windows"]) == 3
        assert d["fps_min"] <= d["fps"] <= d["fps_max"] and d["count"] >= 3
    e2e = r["end_to_end"]
    assert e2e["preprocess_ms"] > 0 and e2e["postprocess_ms"] > 0 and 0 < e2e["engine_share"] < 1
    # Every millisecond of the tick is accounted for: the parts add up to the mean tick (issue 23).
    assert sum(e2e[k] for k in bench.TICK_PARTS) == pytest.approx(e2e["tick_ms"], rel=1e-9)
    assert e2e["tick_ms"] == pytest.approx(e2e["mean_ms"], rel=1e-6)
    assert e2e["checks_ms"] > 0 and e2e["outside_ms"] > 0 and 0.999 < sum(
        e2e[k.replace("_ms", "_share")] for k in bench.TICK_PARTS) < 1.001
    assert isinstance(r["e2e_above_engine"], bool)
    assert r["kernels"]["engine"] == "onnxruntime" and r["kernels"]["conv_layers"] > 0
    roof = r["roofline"]
    assert roof["kind"].endswith("fp32") and roof["clock_ghz"] > 0 and roof["clock_source"]
    if r["clock"] is not None:  # the clock probe was built: the roofline reads the measured clock
        assert roof["clock_source"].startswith("measured") and roof["clock_ghz"] == r["clock"]["ghz"] > 0
    assert r["macs"] > 0 and 0 < roof["fraction"] < 1 and roof["gmacs"] > 0
    assert len(r["load_average"]["before"]) == 3


def test_table_shows_spread_kernel_roofline_and_warnings(case_result):
    r = dict(case_result)
    r["kernels"] = dict(r["kernels"], warning="onnxruntime: 3 of 3 convolutions ... float kernels", conv_integer=0,
                        conv_layers=3)
    report = {"machine": {"cpu": bench.cpu_info(), "memory_gib": 1.0, "clock_ghz": 2.0, "clock_source": "test"},
              "settings": {"cores": None, "threads": 1, "warmup": 0.1, "duration": 0.6, "repeats": 3},
              "results": [r], "versions": {}}
    text = bench.format_table(report)
    for column in ("e2e spread", "kernel", "roofline", "pre + engine + checks + post + other", "clock GHz", "x pt2e",
                   "load"):
        assert column in text
    assert "WARNING float fall-back: 3/3 convs" in text and "warning: " in text
    md = bench.format_markdown(report)
    assert "| e2e spread |" in md and "GHz (test)" in md


def test_non_default_int8_recipes_are_named_in_the_table():
    q = lambda act, sym: {"activation_type": act, "activation_symmetric": sym}  # noqa: E731
    assert bench._label({"variant": "no-seg", "precision": "int8", "quantization": q("quint8", False)}) == "no-seg int8"
    assert bench._label({"variant": "no-seg", "precision": "int8", "quantization": q("qint8", False)}) == "no-seg int8 s8-asym"
    assert bench._label({"variant": "full", "precision": "int8", "quantization": q("quint8", True)}) == "full int8 u8-sym"
    assert bench._label({"variant": "full", "precision": "fp32", "quantization": None}) == "full fp32"


def test_an_isa_cap_narrows_the_flags_and_is_said_in_every_table(case_result, monkeypatch):
    from plop_runtime.tools import sysinfo

    native = sysinfo.cpu_info()
    assert "isa_cap" not in native and bench.isa_cap_note(native) is None
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx2")
    capped = sysinfo.cpu_info()
    assert capped["isa_cap"] == "AVX2" and capped["native_flags"] == native["flags"]
    assert set(capped["flags"]) <= {"avx2"}  # nothing above the cap is assumed (torch peers' kernel kinds)
    assert bench.kernel_kind("torch-pt2e-int8", None, capped["flags"])[0] == "avx2-int8"
    report = {"machine": {"cpu": capped, "memory_gib": 1.0, "clock_ghz": 2.0, "clock_source": "test"},
              "settings": {"cores": None, "threads": 1, "warmup": 0.1, "duration": 0.6, "repeats": 3},
              "results": [case_result], "versions": {}}
    for text in (bench.format_table(report), bench.format_markdown(report)):
        assert "ISA capped to AVX2 (ONEDNN_MAX_CPU_ISA" in text and "ONNX Runtime (MLAS)" in text


def test_max_isa_refuses_once_an_engine_is_loaded(monkeypatch, capsys):
    import sys
    import types

    from plop_runtime.tools import bench_cli

    monkeypatch.setitem(sys.modules, "openvino", types.ModuleType("openvino"))
    assert bench_cli.main(["b", "--max-isa", "avx512_core_vnni"]) == 2
    err = capsys.readouterr().err
    assert "--max-isa must be set before openvino" in err and "run plop-bench in a fresh process" in err


def test_clock_probe_counts_its_adds_and_reports_each_core():
    """The roofline's clock (issue 23): a chain of dependent adds on every benchmark core at once."""
    from plop_runtime.tools import sysinfo

    try:
        from plop_runtime.tools import _clock
    except ImportError:
        pytest.skip("the clock probe was not built (no C compiler)")
    assert _clock.spin(1000) == 1000 * sysinfo.SPIN_ADDS_PER_ROUND  # the chain ran, every add of it
    with pytest.raises(ValueError, match="rounds must be >= 1"):
        _clock.spin(0)
    core = sorted(os.sched_getaffinity(0))[0]
    measured = sysinfo.measured_clock_ghz([core], seconds=0.01, repeats=1)
    assert set(measured) == {"ghz", "per_core", "method"} and list(measured["per_core"]) == [core]
    assert measured["ghz"] == measured["per_core"][core] > 0 and "dependent-add" in measured["method"]
