"""benchmarks/write_results.py and edge_table.py: one section per CPU kind from that machine's own reports,
targets per ISA class, a capped (``--max-isa``) run an estimate that meets no target."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from benchmarks import cpu_kind, edge_table, targets, write_results

ROOT = Path(__file__).resolve().parents[2]
AMX_FLAGS = ["avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx_vnni", "amx_tile", "amx_int8", "amx_bf16"]
ZEN4_FLAGS = ["avx2", "avx512f", "avx512_vnni", "avx512_bf16"]
AMX = {"model": "Intel(R) Xeon(R) Processor", "machine": "x86_64", "logical_cpus": 2, "usable_cores": [0, 1],
       "flags": AMX_FLAGS}
ZEN4 = {"model": "AMD EPYC 9R14 96-Core Processor", "machine": "x86_64", "logical_cpus": 2, "usable_cores": [0, 1],
        "flags": ZEN4_FLAGS}


def capped(cpu: dict, cap: str, flags: list[str]) -> dict:
    """``cpu`` as cpu_info() gives it under ONEDNN_MAX_CPU_ISA=cap."""
    return {**cpu, "flags": flags, "isa_cap": cap, "native_flags": cpu["flags"]}


def case(bundle: str, engine: str, fps: float, engine_fps: float | None = None, p99: float | None = None,
         variant: str = "no-seg", precision: str = "int8", fraction: float | None = None,
         kind: str = "avx512-vnni-int8", clock: float | None = 3.1, macs: float = 27.9e9, prim: str = "brgconv_avx512_I8",
         activation: str = "quint8", **e2e_extra) -> dict:
    """A plop-bench case with every field the tables read; ``clock`` None: the roofline at the nominal clock."""
    engine_fps = engine_fps or fps * 1.2
    tick = 1e3 / fps
    e2e = {"fps": fps, "fps_min": fps * 0.95, "fps_max": fps * 1.05, "p50_ms": tick, "p90_ms": tick * 1.1,
           "p99_ms": p99 or tick * 1.3, "mean_ms": tick, "tick_ms": tick, "preprocess_ms": 1.5,
           "engine_ms": tick - 2.1, "checks_ms": 0.2, "postprocess_ms": 0.3, "outside_ms": 0.1,
           "preprocess_share": 1.5 / tick, "postprocess_share": 0.3 / tick, **e2e_extra}
    eng = {"fps": engine_fps, "fps_min": engine_fps * 0.95, "fps_max": engine_fps * 1.05, "p50_ms": 1e3 / engine_fps,
           "p90_ms": 1.1e3 / engine_fps, "p99_ms": 1.2e3 / engine_fps}
    r = {"bundle": f"work/x/{bundle}", "engine": engine, "threads": 2, "cores": [0, 1], "variant": variant,
         "precision": precision, "quantization": {"activation_type": activation} if precision == "int8" else None,
         "macs": macs, "end_to_end": e2e, "engine_only": eng, "first_inference_s": 0.02, "peak_rss_mb": 500.0,
         "load_average": {"before": [0.5, 0.5, 0.5], "after": [0.6, 0.6, 0.6]},
         "kernels": {"engine": engine, "conv_layers": 21, "conv_integer": 21 if precision == "int8" else 0,
                     "conv_primitives": {prim: 21}, "warning": None},
         "clock": {"ghz": clock, "per_core": {0: clock, 1: clock}, "method": "spin loop (test)"} if clock else None}
    r["roofline"] = {"kind": kind, "basis": prim, "cores": 2, "peak_gmacs": 666.0,
                     "clock_ghz": clock or 2.6, "clock_source": "measured: spin loop (test)" if clock else "nominal (test)",
                     **({"fraction": fraction, "gmacs": 666.0 * fraction} if fraction is not None else {})}
    return r


def report(cpu: dict, results: list[dict], created: str = "2026-12-20T10:00:00Z") -> dict:
    return {"format": "plop-bench", "version": 2, "created": created, "versions": {"python": "3.11"},
            "machine": {"cpu": cpu, "memory_gib": 128.0, "clock_ghz": 2.6, "clock_source": "nominal (test)",
                        "tick_kernels": "compiled"},
            "settings": {"cores": [0, 1], "threads": 2, "warmup": 3.0, "duration": 6.0, "repeats": 3},
            "results": results}


def sections(text: str) -> dict[str, str]:
    """A document's machine sections by title."""
    return {part.split("\n", 1)[0]: part for part in re.split(r"^## ", text, flags=re.M)[1:]}


def rows_of(table: str) -> dict[str, str]:
    """Table rows by their first cell."""
    return {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines() if line.startswith("| ")}


# --- the CPU kind of a report

def test_a_machine_folder_is_named_by_isa_class_and_model_and_a_cap_stays_in_the_real_machines():
    assert cpu_kind.kind(AMX) == "amx-intel-xeon" and cpu_kind.label(AMX) == "Intel Xeon with AMX"
    assert cpu_kind.kind(ZEN4) == "avx512_vnni-amd-epyc-9r14"
    assert cpu_kind.label(ZEN4) == "AMD EPYC 9R14 with AVX-512 VNNI and BF16, no AMX"
    proxy = capped(AMX, "AVX512_CORE_BF16", ZEN4_FLAGS)
    assert cpu_kind.kind(proxy) == "amx-intel-xeon" and cpu_kind.isa(proxy) == "amx"
    assert cpu_kind.is_capped(report(proxy, [])) and not cpu_kind.is_capped(report(AMX, []))
    assert cpu_kind.model_name({"model": "Intel(R) Core(TM) i7-12700 CPU @ 2.10GHz"}) == "Intel Core i7-12700"


# --- targets per ISA

def test_targets_are_read_per_isa_class():
    amx_case = case("no-seg-int8", "openvino", 65.0, fraction=0.40, kind="amx-int8", prim="brgconv_avx512_amx_I8")
    amx = rows_of(write_results.targets_table(report(AMX, [amx_case])))
    assert amx["no-seg (ego + neighbours), best INT8 engine, end to end"].endswith("| >= 60 FPS | 65.0 FPS (spread "
                                                                                   "61.8-68.2) (openvino) | met |")
    assert not any("roofline" in key or "VGG16-family" in key for key in amx)  # not an AMX target
    zen = write_results.targets_table(report(ZEN4, [case("no-seg-int8", "openvino", 65.0, p99=40.0, fraction=0.85)]))
    rows = rows_of(zen)
    assert "issue 23, AMD EPYC Zen 4" in zen and not any("FPS" in key for key in rows)  # no 60 FPS goal on Zen 4
    roof = next(v for k, v in rows.items() if "roofline" in k)
    assert "85.0 % of 666 GMAC/s (avx512-vnni-int8) at 3.10 GHz (measured" in roof and roof.endswith("| met |")
    family = next(v for k, v in rows.items() if "VGG16-family" in k)
    assert "| <= 50 ms | 40.0 ms (paper no-seg int8, openvino;" in family and family.endswith("| met |")
    assert "accuracy within 5 % of VGG16 is not measured" in family


def test_a_missed_target_is_said_with_its_figure():
    slow = case("no-seg-int8", "openvino", 10.3, p99=111.0, fraction=0.60)
    rows = rows_of(write_results.targets_table(report(ZEN4, [slow])))
    roof = next(v for k, v in rows.items() if "roofline" in k)
    assert "| 60.0 % of 666 GMAC/s (avx512-vnni-int8) at 3.10 GHz" in roof and roof.endswith("| missed (75% of goal) |")
    family = next(v for k, v in rows.items() if "VGG16-family" in k)
    assert "111.0 ms" in family and family.endswith("| missed (2.2x the goal) |")
    # The INT8 roofline is read at the measured clock and on integer kernels only.
    nominal = rows_of(write_results.targets_table(report(ZEN4, [case("b", "openvino", 12.0, fraction=0.9, clock=None)])))
    assert next(v for k, v in nominal.items() if "roofline" in k).endswith("| not read: the clock was not measured "
                                                                          "(the roofline is at the nominal clock) |")
    floats = rows_of(write_results.targets_table(report(ZEN4, [case("b", "openvino", 5.0, fraction=0.95,
                                                                    kind="avx512-fp32", prim="brgconv_avx512_f32")])))
    assert "missed (ran avx512-fp32 kernels, not avx512-vnni-int8)" in next(v for k, v in floats.items() if "roofline" in k)


def test_the_vgg16_family_report_joins_the_p99_target():
    paper = case("no-seg-int8", "openvino", 10.3, p99=120.0)
    family = report(ZEN4, [case("vgg16-p50-no-seg", "openvino", 30.0, p99=45.0),
                           case("vgg16-p75-no-seg", "onnxruntime", 25.0, p99=48.0)])
    row = next(v for k, v in rows_of(write_results.targets_table(report(ZEN4, [paper]), family)).items()
               if "VGG16-family" in k)
    assert "45.0 ms (vgg16-p50-no-seg int8, openvino;" in row and row.endswith("| met |")


def test_a_capped_report_cannot_meet_a_target():
    proxy = report(capped(AMX, "AVX512_CORE_BF16", ZEN4_FLAGS),
                   [case("no-seg-int8", "openvino", 500.0, p99=5.0, fraction=0.99), case("b", "openvino", 500.0,
                                                                                         variant="ego-only")])
    text = write_results.targets_table(proxy, proxy)
    assert "kernel-level estimate" in text and "met" not in text.replace("estimate", "")
    estimate = write_results.estimate_table(proxy)
    assert "99.0 %" in estimate and ">= 80% |" in estimate  # what a real avx512_vnni CPU is held to, beside it
    assert " met" not in estimate and "not claimed" in estimate
    # Nor in EDGE.md: a capped column with any figure leaves the target unmet.
    reports = [("bench-avx2.json", report(capped(ZEN4, "AVX2", ["avx2"]), [case("edge-noseg-int8", "openvino", 900.0)]))]
    cols = edge_table.columns(reports)
    assert cols[0]["capped"] and cols[0]["label"] == "OpenVINO capped to AVX2 (estimate)"
    lines = edge_table.targets_lines("avx512_vnni", [], edge_table.speed_rows(reports, cols), cols, None)
    no_seg = next(line for line in lines if line.startswith("| no-seg"))
    assert no_seg.endswith("| not measured | - |")


# --- one section per machine

def _machine(root: Path, cpu: dict, results: list[dict], **files: dict) -> Path:
    folder = root / cpu_kind.kind(cpu)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(report(cpu, results)))
    for name, content in files.items():
        (folder / f"{name}.json").write_text(json.dumps(content))
    return folder


def test_results_md_keeps_a_section_per_machine_and_a_rerun_replaces_only_its_own(tmp_path):
    _machine(tmp_path, AMX, [case("no-seg-int8", "openvino", 61.0, kind="amx-int8", prim="brgconv_avx512_amx_I8")])
    zen = _machine(tmp_path, ZEN4, [case("no-seg-int8", "openvino", 11.0, p99=130.0, fraction=0.7)])
    write_results.record_command(zen, "benchmarks/run_paper.sh work")
    text = write_results.build(tmp_path)
    assert list(sections(text)) == ["Intel Xeon with AMX", "AMD EPYC 9R14 with AVX-512 VNNI and BF16, no AMX"]
    intel, amd = sections(text).values()
    assert "| 61.0 |" not in amd and "| 11.0 |" in amd and "| 11.0 |" not in intel and "| 61.0 |" in intel
    assert "by `benchmarks/run_paper.sh work`" in amd and "ISA class `avx512_vnni`" in amd
    assert "clock under load 3.10 - 3.10 GHz (measured" in amd and "brgconv_avx512_I8 (1 case)" in amd
    assert "- [Intel Xeon with AMX](#intel-xeon-with-amx) (`amx-intel-xeon`)" in text
    # A second run on the AMD machine replaces its section; the AMX one stays as it was.
    _machine(tmp_path, ZEN4, [case("no-seg-int8", "openvino", 12.5, p99=90.0, fraction=0.7)])
    again = write_results.build(tmp_path)
    assert again.count("## AMD EPYC") == 1 and "12.5" in again and "130.0" not in again
    assert sections(again)["Intel Xeon with AMX"] == intel


def test_every_engine_and_peer_is_shown_with_percentiles_and_the_tick_parts(tmp_path):
    peer = case("no-seg-int8", "torch-compile-bf16", 5.7, precision="bf16-autocast", kind="avx512-bf16")
    folder = _machine(tmp_path, ZEN4, [case("no-seg-int8", "openvino", 11.0), case("no-seg-int8", "onnxruntime", 10.7),
                                       peer])
    section = "\n".join(write_results.machine_section(folder))
    table = section.split("### All cases")[1].split("###")[0]
    assert "| e2e p50 / p90 / p99 ms |" in table and "| engine p50 / p90 / p99 ms |" in table
    assert "| tick ms = pre + engine + checks + post + other |" in table
    for engine in ("| openvino |", "| onnxruntime |", "| torch-compile-bf16 |"):
        assert engine in table
    assert "90.91 = 1.50 + 88.81 + 0.20 + 0.30 + 0.10" in table  # 1000 / 11 ms: the parts add up


def test_a_machine_section_labels_its_capped_run_an_estimate(tmp_path):
    proxy = report(capped(AMX, "AVX512_CORE_BF16", ZEN4_FLAGS), [case("no-seg-int8", "openvino", 18.0, fraction=0.9)])
    folder = _machine(tmp_path, AMX, [case("no-seg-int8", "openvino", 60.0, kind="amx-int8")], results_capped=proxy)
    section = "\n".join(write_results.machine_section(folder))
    estimate = section.split("### A kernel-level estimate, not a measurement: oneDNN capped to AVX512_CORE_BF16")[1]
    assert "No target is read off it" in estimate and "| met |" not in estimate


def test_edge_md_keeps_a_section_per_machine_with_its_isas_targets(tmp_path):
    amx = _machine(tmp_path, AMX, []) / "edge"  # its paper-preset report names the machine
    amx.mkdir()
    (amx / "EDGE-archived.md").write_text("# Old table\n\n## Speed\n\n| a | b |\n")
    zen = tmp_path / cpu_kind.kind(ZEN4) / "edge"
    zen.mkdir(parents=True)
    native = report(ZEN4, [case("edge-noseg-int8", "openvino", 130.0, engine_fps=180.0),
                           case("edge-noseg-int8", "onnxruntime", 70.0),
                           case("edge-egoonly-int8", "openvino", 131.0, engine_fps=225.0, variant="ego-only")])
    (zen / "bench-native.json").write_text(json.dumps(native))
    (zen / "bench-avx2.json").write_text(json.dumps(report(capped(ZEN4, "AVX2", ["avx2"]),
                                                           [case("edge-noseg-int8", "openvino", 90.0)])))
    text = edge_table.build(tmp_path)
    assert list(sections(text)) == ["Intel Xeon with AMX", "AMD EPYC 9R14 with AVX-512 VNNI and BF16, no AMX"]
    intel, amd = sections(text).values()
    assert "| ORT (native) | OpenVINO (native) | OpenVINO capped to AVX2 (estimate) |" in amd
    rows = rows_of(amd.split("### Against the targets (avx512_vnni)")[1])
    assert rows["no-seg >= 120 FPS end to end, best engine"].endswith("| 130.0 FPS (**edge**, no-seg, OpenVINO "
                                                                      "(native)) | met |")
    assert rows["no-seg: its end-to-end time <= 1.5x its engine time"].endswith("| 1.38x (7.69 ms against 5.56 ms) | met |")
    assert rows["ego-only >= 150 FPS end to end, best engine"].endswith("| missed (87% of goal) |")
    assert rows["ego-only: its end-to-end time <= 1.5x its engine time"].endswith("| missed |")
    assert "#### Every case of `bench-native.json`" in amd and "| e2e p50 / p90 / p99 ms |" in amd
    # The archived table keeps its text, below the machine's heading level.
    assert "#### Old table" in intel and "##### Speed" in intel and "| a | b |" in intel


def test_collect_copies_one_runs_reports_and_replaces_the_earlier_ones(tmp_path):
    work, folder = tmp_path / "work", tmp_path / "machines" / cpu_kind.kind(ZEN4)
    (work / "edge").mkdir(parents=True)
    (folder / "edge").mkdir(parents=True)
    (folder / "edge" / "bench-avx512_core_vnni.json").write_text("{}")  # an earlier run's cap, not run this time
    (folder / "edge" / "EDGE-archived.md").write_text("kept")
    for name in ("bench-native.json", "eval-edge.json", "no_image.json"):
        (work / "edge" / name).write_text("{}")
    (work / "edge" / "edge.pt").write_text("not a report")
    copied = edge_table.collect(work, folder, "benchmarks/run_edge.sh work")
    assert sorted(copied) == ["bench-native.json", "eval-edge.json", "no_image.json"]
    assert sorted(p.name for p in (folder / "edge").iterdir()) == ["EDGE-archived.md", *sorted(copied)]
    assert json.loads((folder / "commands.json").read_text()) == {"edge/bench-native.json": "benchmarks/run_edge.sh work"}


# --- the committed documents

@pytest.mark.parametrize("writer, doc", [(write_results, "RESULTS.md"), (edge_table, "EDGE.md")])
def test_the_committed_document_is_what_its_writer_makes_of_the_committed_reports(writer, doc):
    assert (ROOT / "benchmarks" / doc).read_text() == writer.build(), (
        f"benchmarks/{doc} is not what `python -m benchmarks.{writer.__name__.split('.')[-1]}` writes from "
        "benchmarks/machines/: run it and commit the result")


def test_the_amx_sections_say_what_the_amx_reports_say():
    amx = json.loads((ROOT / "benchmarks/machines/amx-intel-xeon/results.json").read_text())
    section = "\n".join(write_results.machine_section(ROOT / "benchmarks/machines/amx-intel-xeon"))
    best = max((r for r in amx["results"] if r["engine"] == "openvino" and r["variant"] == "no-seg"
                and r["precision"] == "int8"), key=lambda r: r["end_to_end"]["fps"])
    assert f"{best['end_to_end']['fps']:.1f} FPS (spread" in section and "rooflines at the nominal 2.6 GHz" in section


# --- the capped proxy's words

def test_capped_section_names_the_cpus_of_its_own_cap():
    w = write_results
    assert "Zen 4" in w.cap_description("AVX512_CORE_BF16") and "Zen 4" in w.cap_calibration("avx512_core_bf16")
    # What a real CPU measured belongs to that CPU's own section, not to text generated for another run.
    assert not re.search(r"\d+(\.\d+)?(-\d+(\.\d+)?)? FPS", w.cap_calibration("AVX512_CORE_BF16"))
    assert "AVX2 only" in w.cap_description("AVX2") and w.cap_calibration("AVX2") == ""
    assert "AVX-512" not in w.cap_description("AVX2_VNNI").split("but")[0]
    assert w.cap_description("SSE41") == "a CPU whose best ISA is SSE41"


# --- the AMX tables (issue 12)

def test_tick_target_is_given_per_deployed_variant_beside_every_case():
    def tick_case(variant, precision, engine, fps, pre, post):
        return {"engine": engine, "variant": variant, "precision": precision, "quantization": {"activation_type": "quint8"},
                "end_to_end": {"fps": fps, "preprocess_ms": pre, "postprocess_ms": post, "preprocess_share": 0.02,
                               "postprocess_share": 0.01}}

    r = report(AMX, [tick_case("no-seg", "int8", "openvino", 60.0, 1.1, 0.2),
                     tick_case("no-seg", "int8", "onnxruntime", 15.0, 1.9, 0.4),
                     tick_case("ego-only", "int8", "openvino", 66.0, 1.0, 0.1),
                     tick_case("full", "int8", "openvino", 38.0, 1.3, 0.5),
                     tick_case("no-seg", "fp32", "openvino", 5.0, 1.8, 0.4)])
    rows = rows_of(write_results.targets_table(r))
    every = rows["preprocessing + post-processing per tick, every case of the runtime"]
    assert "1.10 - 2.30 ms" in every and every.endswith("| missed |")
    deployed = next(line for key, line in rows.items() if key.startswith("the same, default INT8"))
    assert "no-seg 1.30, ego-only 1.10, full 1.80 ms" in deployed and deployed.endswith("| missed (full) |")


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
    rows = w.ceiling_table(ceiling, report(AMX, [ours, pt2e])).splitlines()[2:]
    ego, other = rows
    # 70 FPS leaves 1000 / 70 - 1.5 = 12.79 ms; 1.5x a 40 FPS PT2E leaves 1000 / 60 - 1.5 = 15.17 ms.
    assert "| 14.00 ms | 12.79 ms (70 FPS - 1.50 tick) | 15.17 ms |" in ego
    assert "| 12.00 ms | 12.50 ms | 0.96 |" in ego and "| 2250 (45%) |" in ego and "| 2.50 ms |" in ego
    assert other.startswith("| no-seg (no-seg-int8) | - | - | - |")  # no case of that bundle in the run
    # On an ISA without FPS or PT2E goals the budgets are not invented.
    zen = w.ceiling_table(ceiling, report(ZEN4, [ours, pt2e])).splitlines()[2]
    assert "| 14.00 ms | - | - |" in zen


def test_fps_targets_are_the_ones_of_benchmarks_targets(monkeypatch):
    ego = case("ego-only-int8", "openvino", 50.0, variant="ego-only", kind="amx-int8")
    monkeypatch.setitem(targets.TARGETS["amx"].fps, "ego-only", 40.0)
    row = next(line for line in write_results.targets_table(report(AMX, [ego])).splitlines() if "ego-only" in line)
    assert "| >= 40 FPS | 50.0 FPS (spread 47.5-52.5) (openvino) | met |" in row


def test_the_writers_copy_nothing_of_one_machine_into_another(tmp_path):
    """The committed AMX folder copied beside a synthetic Zen 4 one: the Zen 4 section quotes none of its figures."""
    shutil.copytree(ROOT / "benchmarks/machines/amx-intel-xeon", tmp_path / "amx-intel-xeon")
    _machine(tmp_path, ZEN4, [case("no-seg-int8", "openvino", 11.1, p99=77.7, fraction=0.71)])
    amd = write_results.build(tmp_path).split("## AMD EPYC")[1].split("\n## ")[0]
    for figure in ("60.0 FPS", "Intel", "amx-int8", "16.93x"):
        assert figure not in amd
