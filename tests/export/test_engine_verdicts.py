"""plop-export verifies on every engine the bundle may run on, records each verdict, and searches the INT8
recipes of this CPU's ISA class until one holds (issue 31)."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from plop_export import pipeline, quantize as quant_stage
from plop_export.pipeline import export_bundle
from plop_export.verify import installed_engines
from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle
from plop_runtime.cpu import cpu_isa, engine_isa
from plop_runtime.engines.auto import choose_engine
from plop_runtime.errors import EngineNotVerifiedError, ExportError, VerificationError

HAS_OV = importlib.util.find_spec("openvino") is not None


def test_the_export_verifies_on_every_installed_engine_by_default(tiny_checkpoint, dataset, tmp_path):
    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="no-seg", eval_data=dataset, progress=False)
    m = json.loads((out / "plop.json").read_text())
    assert tuple(m["export_config"]["verify"]["engines"]) == installed_engines()
    assert set(m["engines"]) == set(installed_engines())
    for engine, verdict in m["engines"].items():
        assert verdict["allowed"] and verdict["verified_on"][engine_isa(engine)]["passed"]
        assert engine in m["self_check"]["verified"][engine_isa(engine)]
    checked = {c["engine"] for c in m["reports"]["verification"]["checks"]}
    assert checked == set(installed_engines())


def _skew_openvino(monkeypatch, factor: float = 1.3) -> None:
    """OpenVINO computing differently on this CPU: its ego coefficients come out ``factor`` times too large."""
    from plop_runtime.engines.openvino import OpenVinoRunner

    real = OpenVinoRunner.infer_impl

    def skewed(self, feeds):
        out = real(self, feeds)
        out["ego_coef"] = (out["ego_coef"] * factor).astype(np.float32)
        return out

    monkeypatch.setattr(OpenVinoRunner, "infer_impl", skewed)


@pytest.mark.skipif(not HAS_OV, reason="needs openvino beside onnxruntime")
def test_an_engine_that_fails_fails_the_export_or_is_recorded_as_refused(tiny_checkpoint, dataset, tmp_path,
                                                                          monkeypatch):
    _skew_openvino(monkeypatch)
    with pytest.raises(ExportError, match=r"on openvino.*fails on openvino only: --exclude-failing-engines"):
        export_bundle(tiny_checkpoint, tmp_path / "refused", variant="no-seg", eval_data=dataset, progress=False)
    assert not (tmp_path / "refused").exists()

    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="no-seg", eval_data=dataset, progress=False,
                        exclude_failing_engines=True)
    m = json.loads((out / "plop.json").read_text())
    assert m["engines"]["onnxruntime"]["allowed"]
    refused = m["engines"]["openvino"]
    assert not refused["allowed"] and engine_isa("openvino") in refused["reason"]
    assert {"parity", "accuracy"} <= {f.split()[0] for f in refused["verified_on"][engine_isa("openvino")]["failures"]}
    assert set(m["self_check"]["verified"][engine_isa("onnxruntime")]) == {"cpu", "onnxruntime"}  # passed only
    monkeypatch.undo()
    with pytest.raises(EngineNotVerifiedError, match="openvino"):
        Predictor.from_bundle(out, engine="openvino")
    choice = choose_engine(load_bundle(out), threads=1, runs=2, warmup=1)
    assert choice.engine == "onnxruntime" and "failed the export's verification" in choice.skipped["openvino"]
    choice.runner.deactivate()


@pytest.mark.skipif(not HAS_OV, reason="needs openvino beside onnxruntime")
def test_every_engine_failing_fails_the_export_even_when_exclusion_is_asked(tiny_checkpoint, dataset, tmp_path,
                                                                              monkeypatch):
    _skew_openvino(monkeypatch)
    with pytest.raises(ExportError, match="openvino"):
        export_bundle(tiny_checkpoint, tmp_path / "b", variant="no-seg", eval_data=dataset, progress=False,
                      engines=("openvino",), exclude_failing_engines=True)


def _break_first_conv(path) -> None:
    """The weight scale of the graph's first quantised convolution x4 (its weights' DequantizeLinear)."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    producer = {o: n for n in model.graph.node for o in n.output}
    conv = next(n for n in model.graph.node if n.op_type == "Conv" and n.input[1] in producer
                and producer[n.input[1]].op_type == "DequantizeLinear")
    scale = producer[conv.input[1]].input[1]
    init = next(i for i in model.graph.initializer if i.name == scale)
    init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init) * np.float32(4.0), scale))
    onnx.save_model(model, str(path))


def test_the_recipe_search_moves_on_when_a_recipe_fails_and_records_why(tiny_checkpoint, dataset, tmp_path,
                                                                        monkeypatch):
    """The first recipe of this CPU's search fails a gate (here: its graph is damaged on purpose, as an INT8
    recipe that does not hold on an ISA would be); the export tries the next one and records both."""
    monkeypatch.setitem(quant_stage.SEARCH, cpu_isa(), ("as given", "fp32"))
    real = pipeline._quantise
    calls = []

    def damaged_first(fp32_path, work, attempt, *args, **kwargs):
        final, plain, quantization = real(fp32_path, work, attempt, *args, **kwargs)
        calls.append(attempt.quant)
        _break_first_conv(final)
        return final, plain, quantization

    monkeypatch.setattr(pipeline, "_quantise", damaged_first)
    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="no-seg", precision="int8", calib_data=dataset,
                        progress=False, report_only=("accuracy",))
    m = json.loads((out / "plop.json").read_text())
    search = m["reports"]["recipe_search"]
    assert search["isa"] == cpu_isa() and search["order"] == ["as given", "fp32"]
    assert [t["recipe"] for t in search["tried"]] == ["as given", "fp32"]
    assert not search["tried"][0]["passed"] and "branch" in search["tried"][0]["error"]
    assert search["tried"][1]["passed"] and search["chosen"] == "fp32" and len(calls) == 1
    assert m["precision"] == "fp32" and m["export_config"]["precision"] == "fp32"  # what shipped, said so
    with Predictor.from_bundle(out, engine="onnxruntime") as predictor:
        assert predictor.runner.self_check.passed


def test_without_the_search_a_failing_recipe_fails_the_export(tiny_checkpoint, dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(quant_stage.SEARCH, cpu_isa(), ("as given", "fp32"))
    real = pipeline._quantise

    def damaged(fp32_path, work, attempt, *args, **kwargs):
        final, plain, quantization = real(fp32_path, work, attempt, *args, **kwargs)
        _break_first_conv(final)
        return final, plain, quantization

    monkeypatch.setattr(pipeline, "_quantise", damaged)
    with pytest.raises(VerificationError, match="branch"):
        export_bundle(tiny_checkpoint, tmp_path / "b", variant="no-seg", precision="int8", calib_data=dataset,
                      progress=False, report_only=("accuracy",), recipe_search=False)


def test_search_variants_follow_the_isa_table():
    q = quant_stage.QuantConfig()
    for isa, names in quant_stage.SEARCH.items():
        got = dict(quant_stage.search_variants(q, isa))
        assert list(got) == list(names) and got.get("as given", q) == q and got.get("fp32", None) is None
    avx2 = quant_stage.search_variants(q, "avx2")
    assert avx2[0][0] == "reduce-range, float heads"  # measured on AVX2: the recipe as given loses 1.9-2.6 %
    assert avx2[0][1].reduce_range and avx2[0][1].heads == "float-all" and not q.reduce_range
    assert quant_stage.search_variants(q, "amx")[0] == ("as given", q)  # VNNI / AMX: exact int32 sums
    assert quant_stage.search_variants(quant_stage.QuantConfig(recipe="dynamic"), "avx2") == [
        ("as given", quant_stage.QuantConfig(recipe="dynamic"))]
