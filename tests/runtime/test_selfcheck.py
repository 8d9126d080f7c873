"""The load-time self-check and the export's per-engine verdicts (issue 31): a bundle moved to a CPU or engine
that computes differently is refused at load, and engine="auto" only picks what the verification passed."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

import test_bundle as bundles
from bundle_factory import append_to_output, manifest, reembed, rehash, rewrite_graph
from plop_runtime import Predictor, selfcheck
from plop_runtime.bundle import load_bundle
from plop_runtime.cpu import engine_isa
from plop_runtime.engines import create_runner
from plop_runtime.engines.auto import choose_engine
from plop_runtime.errors import (EngineNotVerifiedError, EngineUnavailableError, IntegrityError, ManifestError,
                                 SelfCheckError)

HAS_OV = importlib.util.find_spec("openvino") is not None
ENGINES = ("onnxruntime", "openvino") if HAS_OV else ("onnxruntime",)


def _scale_reference_output(folder, name: str, factor: float) -> None:
    """Multiply one stored float output of every reference sample by ``factor`` (what a CPU computing
    differently would look like from the other side), then re-hash plop.json."""
    m = manifest(folder)
    path = folder / m["files"]["reference"]["path"]
    data = bytearray(path.read_bytes())
    for t in m["self_check"]["tensors"]:
        if t["role"] == "output" and t["name"] == name:
            view = np.frombuffer(data, dtype="<f4", count=int(np.prod(t["shape"])), offset=t["offset"]).copy()
            data[t["offset"]:t["offset"] + t["bytes"]] = (view * factor).astype("<f4").tobytes()
    path.write_bytes(bytes(data))
    rehash(folder, "reference")


@pytest.mark.parametrize("engine", ENGINES)
def test_an_exported_bundle_checks_itself_at_load_and_passes(tmp_path, engine):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    entry = m["self_check"]
    assert m["files"]["reference"]["path"] == selfcheck.FILE_NAME  # hashed (and signed) like model.onnx
    assert entry["samples"] >= 1 and set(entry["tolerance"]) == set(m["outputs_kept"])
    assert all(v >= entry["floor"] for v in entry["tolerance"].values())
    isa = engine_isa(engine)
    assert engine in entry["verified"][isa]  # the exporting CPU's figure, per engine
    with create_runner(engine, load_bundle(folder)) as runner:
        result = runner.self_check
    assert result.checked and result.passed and result.seen_at_export and result.isa == isa
    assert all(result.figures[k] <= result.tolerance[k] for k in result.figures)
    # the same CPU and engine compute what the export measured: FP32 within float noise of torch
    assert max(result.figures.values()) < 1e-4


@pytest.mark.parametrize("engine", ENGINES)
def test_reference_outputs_that_no_longer_match_are_refused_at_load(tmp_path, engine):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    _scale_reference_output(folder, "ego_coef", 1.2)
    with pytest.raises(SelfCheckError, match=rf"{engine} on this {engine_isa(engine)} CPU .*ego_coef 0\.1\d* > "
                                             r"0\.001") as info:
        Predictor.from_bundle(folder, engine=engine)
    assert info.value.engine == engine and info.value.isa == engine_isa(engine)
    assert set(info.value.figures) == {"ego_coef"} and info.value.tolerance["ego_coef"] == pytest.approx(1e-3)


def test_a_graph_that_computes_differently_is_refused_at_load(tmp_path):
    """A consistent forgery of the graph (re-embedded, re-hashed) whose neighbour sigmas come out 3 % off:
    the probe's contract checks pass (shapes, finite, positive), the self-check does not."""
    folder = bundles.make_bundle(tmp_path, "no-seg")
    rewrite_graph(folder, lambda proto: append_to_output(proto, "nbr_sigma", "Mul", np.float32(1.03)))
    with pytest.raises(SelfCheckError, match=r"nbr_sigma 0\.03"):
        Predictor.from_bundle(folder, engine="onnxruntime")
    # engine="auto" tries every engine, each fails its self-check, and the error says so
    with pytest.raises(EngineUnavailableError, match="failed the load-time self-check"):
        Predictor.from_bundle(folder, engine="auto")


def test_a_reference_file_changed_after_signing_or_hashing_is_an_integrity_error(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    path = folder / selfcheck.FILE_NAME
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match="reference"):
        Predictor.from_bundle(folder, engine="onnxruntime")


def test_a_bundle_without_references_loads_and_says_it_was_not_checked(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    del m["self_check"]
    del m["files"]["reference"]
    (folder / selfcheck.FILE_NAME).unlink()
    reembed(folder, m)
    with Predictor.from_bundle(folder, engine="onnxruntime") as predictor:
        result = predictor.runner.self_check
    assert not result.checked and "re-export" in result.reason


@pytest.mark.parametrize("edit,match", [
    (lambda t: t.update(offset=t["offset"] + 10**9), "do not hold shape"),
    (lambda t: t.update(dtype="int64"), "does not fit the declared"),
    (lambda t: t.update(name="ego_mystery"), "declares no"),
    (lambda t: t.update(shape=[1, 99]), "does not fit the declared"),
])
def test_a_malformed_reference_entry_is_a_manifest_error_naming_the_tensor(tmp_path, edit, match):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    edit(next(t for t in m["self_check"]["tensors"] if t["role"] == "output"))
    reembed(folder, m)
    with pytest.raises(ManifestError, match=rf"self_check: sample 0 output .*{match}"):
        Predictor.from_bundle(folder, engine="onnxruntime")


def test_a_self_check_naming_a_missing_file_is_refused_before_any_engine(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    del m["files"]["reference"]
    reembed(folder, m)
    with pytest.raises(ManifestError, match="self_check names files.reference"):
        load_bundle(folder)


def test_the_self_check_schema_bounds_the_entry(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    m["self_check"]["samples"] = 10**6
    reembed(folder, m)
    with pytest.raises(ManifestError, match="self_check.samples"):
        load_bundle(folder)


def _verdict(allowed: bool, reason: str = "") -> dict:
    entry = {"allowed": allowed, "verified_on": {"avx2": {"cpu": "AMD EPYC", "passed": allowed}}}
    return entry | ({"reason": reason} if reason else {})


@pytest.mark.skipif(not HAS_OV, reason="needs a second engine (openvino)")
def test_auto_and_the_predictor_follow_the_exports_verdicts(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    # exported without held-out data: every engine verified for output parity only, and allowed
    assert all(v["allowed"] for v in m["engines"].values()) and set(m["engines"]) == set(ENGINES)
    m["engines"] = {"onnxruntime": _verdict(True),
                    "openvino": _verdict(False, "on avx2: accuracy val: ego_confADE +2.57 % > 2 %")}
    reembed(folder, m)
    bundle = load_bundle(folder)
    choice = choose_engine(bundle, threads=1, runs=2, warmup=1)
    assert choice.engine == "onnxruntime" and set(choice.timings_ms) == {"onnxruntime"}
    assert "failed the export's verification" in choice.skipped["openvino"] and "+2.57 %" in choice.skipped["openvino"]
    choice.runner.deactivate()
    with pytest.raises(EngineNotVerifiedError, match=r"failed its verification on engine 'openvino' .*\+2\.57 %.*"
                                                     r"allowed on \['onnxruntime'\]"):
        Predictor.from_bundle(folder, engine="openvino")
    with Predictor.from_bundle(folder, engine="onnxruntime"):
        pass


@pytest.mark.skipif(not HAS_OV, reason="needs a second engine (openvino)")
def test_auto_never_picks_an_engine_the_export_did_not_verify(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    m["engines"] = {"onnxruntime": _verdict(True)}
    reembed(folder, m)
    choice = choose_engine(load_bundle(folder), threads=1, runs=2, warmup=1)
    assert choice.engine == "onnxruntime" and choice.skipped["openvino"] == "not verified at export"
    choice.runner.deactivate()
    with Predictor.from_bundle(folder, engine="openvino") as predictor:  # named: allowed, and checked at load
        assert predictor.runner.self_check.passed


def test_tolerances_take_the_worst_verified_figure_with_the_margin_and_a_floor():
    verified = {"avx2": {"cpu": "x", "onnxruntime": {"a": 0.02, "b": 1e-7}, "openvino": {"a": 0.03}},
                "amx": {"cpu": "y", "openvino": {"a": 0.01, "b": 0.004}}}
    assert selfcheck.tolerances(verified, margin=1.5, floor=1e-3) == pytest.approx({"a": 0.045, "b": 0.006})


def test_figures_compare_present_neighbours_only_and_call_non_finite_infinite():
    feeds = [{"nbr_mask": np.array([[1.0, 0.0]], np.float32)}]
    ref = [{"nbr_coef": np.array([[[1.0, 1.0], [5.0, 5.0]]]), "ego_pi": np.array([[0.5, 0.5]])}]
    got = [{"nbr_coef": np.array([[[1.0, 1.0], [-9.0, 7.0]]]), "ego_pi": np.array([[np.nan, 0.5]])}]
    figures = selfcheck.output_figures(ref, got, feeds)
    assert figures["nbr_coef"] == 0.0 and figures["ego_pi"] == float("inf")


def test_the_reference_file_round_trips_without_numpy_specific_framing(tmp_path):
    inputs = {"ego_past": np.arange(6, dtype=np.float32).reshape(1, 3, 2), "command": np.array([2], np.int64)}
    outputs = {"ego_pi": np.array([[0.25, 0.75]], np.float32)}
    path = tmp_path / "reference.bin"
    tensors = selfcheck.write_reference(path, [(inputs, outputs)])
    raw = path.read_bytes()
    assert all(t["offset"] % selfcheck.ALIGN == 0 for t in tensors)
    command = next(t for t in tensors if t["name"] == "command")
    assert raw[command["offset"]:command["offset"] + 8] == (2).to_bytes(8, "little")  # plain little-endian
    assert json.loads(json.dumps(tensors)) == tensors


def test_a_forged_reference_with_no_neighbour_row_is_refused_before_any_inference(tmp_path):
    """N = 0 aborts ONNX Runtime's process: a reference sample must be what a tick feeds (batch 1, 1..N rows)."""
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    for t in m["self_check"]["tensors"]:
        if t["sample"] == 0 and t["name"] in ("nbr_past", "nbr_mask"):
            t["shape"][1] = 0
            t["bytes"] = 0
    reembed(folder, m)
    with pytest.raises(ManifestError, match=r"sample 0 input 'nbr_past': axis 'neighbours' is 0, a reference holds 1\.\."):
        Predictor.from_bundle(folder, engine="onnxruntime")


def test_a_reference_whose_axes_disagree_or_whose_offset_is_unaligned_is_refused(tmp_path):
    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    out = max((t for t in m["self_check"]["tensors"] if t["name"] == "nbr_coef"), key=lambda t: t["shape"][1])
    rows = out["shape"][1]
    assert rows > 1
    out["shape"][1] = rows - 1
    out["bytes"] = out["bytes"] // rows * (rows - 1)
    reembed(folder, m)
    with pytest.raises(ManifestError, match=r"output 'nbr_coef': axis 'neighbours' is \d+ but 'nbr_past' has"):
        Predictor.from_bundle(folder, engine="onnxruntime")
    m = manifest(folder)
    out = next(t for t in m["self_check"]["tensors"] if t["name"] == "nbr_coef")
    out["offset"] += 4
    reembed(folder, m)
    with pytest.raises(ManifestError, match="not 64-byte aligned"):
        Predictor.from_bundle(folder, engine="onnxruntime")


def test_a_newer_self_check_version_is_a_schema_error(tmp_path):
    from plop_runtime.errors import SchemaVersionError

    folder = bundles.make_bundle(tmp_path, "no-seg")
    m = manifest(folder)
    m["self_check"]["version"] = selfcheck.VERSION + 1
    reembed(folder, m)
    with pytest.raises(SchemaVersionError, match="upgrade plop-runtime"):
        Predictor.from_bundle(folder, engine="onnxruntime")


def test_the_self_check_error_crosses_processes_with_its_fields():
    """plop-bench measures each case in a worker process: the error must unpickle, fields and all."""
    import pickle

    error = SelfCheckError("openvino on this avx2 CPU ...", engine="openvino", isa="avx2", figures={"ego_pi": 0.2},
                           tolerance={"ego_pi": 0.01})
    back = pickle.loads(pickle.dumps(error))
    assert isinstance(back, SelfCheckError) and str(back) == str(error)
    assert (back.engine, back.isa, back.figures, back.tolerance) == ("openvino", "avx2", {"ego_pi": 0.2}, {"ego_pi": 0.01})


@pytest.mark.skipif(not HAS_OV, reason="needs openvino")
def test_an_engine_asked_for_another_precision_reports_its_figure_instead_of_refusing(tmp_path):
    """OpenVINO's bf16 hint computes otherwise than the FP32 graph the export verified: measured and said, not held
    to the FP32 tolerance (a documented degradation); the same engine at f32 is held to it."""
    folder = bundles.make_bundle(tmp_path, "no-seg")
    _scale_reference_output(folder, "ego_coef", 1.2)  # far outside the tolerance
    with pytest.raises(SelfCheckError):
        Predictor.from_bundle(folder, engine="openvino")
    with Predictor.from_bundle(folder, engine="openvino", precision_hint="bf16") as predictor:
        result = predictor.runner.self_check
    assert result.checked and not result.passed and "computes in bf16" in result.reason


def test_the_torch_reference_is_never_held_to_the_bundles_references():
    from plop_export.torch_runner import TorchRunner

    assert TorchRunner.__init__.__code__.co_filename  # the toolchain is installed in the dev environment
    from plop_deploy.model import PLOP
    from plop_export.prune import prune
    from plop_runtime.config import PLOPConfig

    runner = TorchRunner(prune(PLOP(PLOPConfig.preset("tiny")).eval(), "no-seg", measure=False), mode="eager", threads=1)
    assert runner.self_check_policy == "off"
