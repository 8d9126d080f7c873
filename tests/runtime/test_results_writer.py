"""benchmarks/write_results.py: the targets of a capped (no-AMX proxy) run are read off the report, not typed."""

from __future__ import annotations

import re

from benchmarks import targets, write_results


def _case(engine: str, e2e: float, engine_fps: float | None = None, fraction: float | None = None,
          x_compile: float | None = None) -> dict:
    r = {"engine": engine, "variant": "no-seg", "precision": "bf16-autocast" if engine.startswith("torch") else "int8",
         "end_to_end": {"fps": e2e}}
    if engine_fps is not None:
        r["engine_only"] = {"fps": engine_fps}
    if fraction is not None:
        r["roofline"] = {"fraction": fraction, "peak_gmacs": 666.0, "kind": "avx512-vnni-int8"}
    if x_compile is not None:
        r["end_to_end"]["x_torch_compile_bf16"] = x_compile
    return r


def test_capped_targets_take_the_fastest_engine_and_the_same_run_ratio():
    w = write_results
    report = {"results": [_case("onnxruntime", 11.0, 12.0, 0.50, 1.9), _case("openvino", 13.0, 15.0, 0.70, 2.6),
                          _case("torch-compile-bf16", 5.0)]}
    table = w.capped_targets_table(report)
    roof, peer = table.splitlines()[2:4]
    assert "70.0 % = 1.43x the roofline time (no-seg openvino" in roof and roof.endswith("| yes |")
    assert "2.60x (no-seg int8 openvino" in peer and peer.endswith("| yes |")
    report["results"][1]["roofline"]["fraction"] = 0.60  # 1.67x the roofline time: missed
    report["results"][1]["end_to_end"]["x_torch_compile_bf16"] = 2.4
    roof, peer = w.capped_targets_table(report).splitlines()[2:4]
    assert roof.endswith("| no |") and peer.endswith("| no |")
    assert "not measured" in w.capped_targets_table({"results": [_case("torch-compile-bf16", 5.0)]})


def test_capped_section_names_the_cpus_of_its_own_cap():
    w = write_results
    assert "Zen 4" in w.cap_description("AVX512_CORE_BF16") and "Zen 4" in w.cap_calibration("avx512_core_bf16")
    # What a real CPU measured belongs to that CPU's own report, not to text generated for another run.
    assert not re.search(r"\d+(\.\d+)?(-\d+(\.\d+)?)? FPS", w.cap_calibration("AVX512_CORE_BF16"))
    assert "AVX2 only" in w.cap_description("AVX2") and w.cap_calibration("AVX2") == ""
    assert "AVX-512" not in w.cap_description("AVX2_VNNI").split("but")[0]
    assert w.cap_description("SSE41") == "a CPU whose best ISA is SSE41"


def test_tick_target_is_given_per_deployed_variant_beside_every_case():
    w = write_results

    def case(variant, precision, engine, fps, pre, post):
        return {"engine": engine, "variant": variant, "precision": precision, "quantization": {"activation_type": "quint8"},
                "end_to_end": {"fps": fps, "preprocess_ms": pre, "postprocess_ms": post, "preprocess_share": 0.02,
                               "postprocess_share": 0.01}}

    report = {"results": [case("no-seg", "int8", "openvino", 60.0, 1.1, 0.2), case("no-seg", "int8", "onnxruntime", 15.0, 1.9, 0.4),
                          case("ego-only", "int8", "openvino", 66.0, 1.0, 0.1), case("full", "int8", "openvino", 38.0, 1.3, 0.5),
                          case("no-seg", "fp32", "openvino", 5.0, 1.8, 0.4)]}
    rows = {line.split(" | ")[0]: line for line in w.targets_table(report).splitlines()}
    every = rows["| preprocessing + post-processing per tick, every case of the runtime"]
    assert "1.10 - 2.30 ms" in every and every.endswith("| no |")
    deployed = next(line for key, line in rows.items() if key.startswith("| the same, default INT8"))
    assert "no-seg 1.30, ego-only 1.10, full 1.80 ms" in deployed and deployed.endswith("| no (full) |")


def _ceiling_report(bundle: str, variant: str) -> dict:
    return {"bundle": bundle, "variant": variant, "peak_macs_per_s": 5.0e12,
            "summary": {"graph_ms": 12.0, "alone_ms": 12.5, "macs": 27.0e9, "best_alone": "/stages.2.0/Conv",
                        "best_alone_gmacs": 3000.0, "floor_ms_at_best_rate": 9.0, "graph_layers_ms": 14.5}}


def test_ceiling_rows_give_the_engine_budget_each_target_leaves_after_the_same_cases_tick():
    w = write_results
    ours = {"engine": "openvino", "variant": "ego-only", "precision": "int8", "bundle": "/abs/work/paper/bundles/ego-only-int8",
            "end_to_end": {"fps": 62.0, "preprocess_ms": 1.0, "postprocess_ms": 0.5}, "engine_only": {"fps": 70.0, "p50_ms": 14.0}}
    pt2e = {"engine": "torch-pt2e-int8", "variant": "ego-only", "precision": "int8-pt2e", "end_to_end": {"fps": 40.0}}
    ceiling = {"reports": [_ceiling_report("work/paper/bundles/ego-only-int8", "ego-only"),
                           _ceiling_report("elsewhere/no-seg-int8", "no-seg")]}
    rows = w.ceiling_table(ceiling, {"results": [ours, pt2e]}).splitlines()[2:]
    ego, other = rows
    # 70 FPS leaves 1000 / 70 - 1.5 = 12.79 ms; 1.5x a 40 FPS PT2E leaves 1000 / 60 - 1.5 = 15.17 ms.
    assert "| 14.00 ms | 12.79 ms (70 FPS - 1.50 tick) | 15.17 ms |" in ego
    assert "| 12.00 ms | 12.50 ms | 0.96 |" in ego and "| 2250 (45%) |" in ego and "| 2.50 ms |" in ego
    assert other.startswith("| no-seg (no-seg-int8) | - | - | - |")  # no case of that bundle in the run


def test_fps_targets_are_the_ones_of_benchmarks_targets(monkeypatch):
    case = {"engine": "openvino", "variant": "ego-only", "precision": "int8", "quantization": {"activation_type": "quint8"},
            "end_to_end": {"fps": 50.0, "preprocess_ms": 1.0, "postprocess_ms": 0.1, "preprocess_share": 0.02,
                           "postprocess_share": 0.01}}
    monkeypatch.setitem(targets.FPS_TARGETS, "ego-only", 40.0)
    row = next(line for line in write_results.targets_table({"results": [case]}).splitlines() if "ego-only" in line)
    assert "| >= 40 FPS | 50.0 FPS (openvino) | yes |" in row
