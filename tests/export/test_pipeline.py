"""The whole export: bundle contents, atomic replacement, accuracy gate, errors, CLI, engines."""

from __future__ import annotations

import json
import os

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import numpy_helper

from plop_export import bundle as bundle_stage
from plop_export import quantize as quant_stage
from plop_export.bundle import sha256_file
from plop_export.cli import main
from plop_export.pipeline import export_bundle, open_samples
from plop_runtime import spec
from plop_runtime.bundle import load_bundle
from plop_runtime.errors import AccuracyGateError, CheckpointError, DataError


def read_bundle(folder) -> tuple[dict, dict]:
    """(plop.json, the manifest embedded in model.onnx) of a bundle the runtime verified."""
    manifest = load_bundle(folder).manifest
    model = onnx.load(str(folder / manifest["files"]["model"]["path"]), load_external_data=False)
    return manifest, json.loads({p.key: p.value for p in model.metadata_props}[spec.ONNX_METADATA_KEY])


@pytest.fixture(scope="module")
def fp32_bundle(tiny_checkpoint, dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("b") / "full"
    return export_bundle(tiny_checkpoint, out, eval_data=dataset, progress=False)


def test_manifest_fields(fp32_bundle, tiny_checkpoint, tiny_config):
    manifest, _ = read_bundle(fp32_bundle)
    assert manifest["format"] == spec.MANIFEST_FORMAT and manifest["schema_version"] == spec.MANIFEST_SCHEMA
    assert manifest["variant"] == "full" and manifest["outputs_kept"] == list(spec.OUTPUT_NAMES)
    assert manifest["precision"] == "fp32" and manifest["quantization"] is None
    assert manifest["config"] == json.loads(json.dumps(tiny_config.to_dict()))
    assert manifest["inputs"] == json.loads(json.dumps(spec.io_description(spec.INPUT_NAMES, tiny_config, outputs=False)))
    assert manifest["source_checkpoint"]["sha256"] == sha256_file(tiny_checkpoint)
    assert manifest["source_checkpoint"]["name"] == tiny_checkpoint.name
    reports = manifest["reports"]
    assert reports["parity"]["fp32"]["passed"] and reports["parity"]["fp32"]["cases"][0] == "4 real samples"
    assert reports["accuracy"]["split"] == "test" and reports["accuracy"]["passed"]
    assert reports["prune"]["params_before"] == reports["prune"]["params_after"] > 0
    assert set(manifest["tools"]) >= {"torch", "onnx", "onnxruntime", "polygraphy", "plop_deploy"}
    assert manifest["opset"] == 17 and manifest["created"].endswith("+00:00")
    from plop_export.pipeline import ExportConfig

    assert ExportConfig.from_dict(manifest["export_config"]) == ExportConfig()


def test_embedded_manifest_and_hash(fp32_bundle):
    manifest, embedded = read_bundle(fp32_bundle)
    model_file = fp32_bundle / "model.onnx"
    assert manifest["files"]["model"]["sha256"] == sha256_file(model_file)
    assert manifest["files"]["model"]["bytes"] == model_file.stat().st_size
    expected = json.loads(json.dumps(manifest))
    for entry in expected["files"].values():  # the files are hashed after the manifest is embedded
        del entry["sha256"], entry["bytes"]
    assert embedded == expected
    reference = fp32_bundle / manifest["files"]["reference"]["path"]
    assert manifest["files"]["reference"]["sha256"] == sha256_file(reference)
    assert sorted(os.listdir(fp32_bundle)) == ["model.onnx", "plop.json", "reference.bin"]


def test_bundle_loads_in_runtime_and_onnxruntime(fp32_bundle, tiny_model):
    from plop_runtime.bundle import load_bundle

    b = load_bundle(fp32_bundle)
    assert b.variant == "full" and b.output_names == spec.OUTPUT_NAMES
    session = ort.InferenceSession(b.model_bytes, providers=["CPUExecutionProvider"])
    feeds = {k: v.numpy() for k, v in tiny_model.example_inputs(batch=1, neighbours=1).items()}
    out = session.run(["ego_pi"], feeds)[0]
    assert out.shape == (1, 12) and np.allclose(out.sum(-1), 1.0, atol=1e-5)


def test_bundle_loads_in_openvino(fp32_bundle, tiny_model):
    ov = pytest.importorskip("openvino")
    core = ov.Core()
    compiled = core.compile_model(core.read_model(str(fp32_bundle / "model.onnx")), "CPU")
    feeds = {k: v.numpy() for k, v in tiny_model.example_inputs(batch=1, neighbours=3).items()}
    result = compiled(feeds)
    assert tuple(result[compiled.output("nbr_pi")].shape) == (1, 3, 12)


def test_failed_export_leaves_previous_bundle_intact(fp32_bundle, tiny_checkpoint, monkeypatch):
    before = {p.name: p.read_bytes() for p in fp32_bundle.iterdir()}

    def crash(path, text):
        raise KeyboardInterrupt("simulated crash while writing plop.json")

    monkeypatch.setattr(bundle_stage, "_write_text", crash)
    with pytest.raises(KeyboardInterrupt):
        export_bundle(tiny_checkpoint, fp32_bundle, variant="ego-only", progress=False)
    assert {p.name: p.read_bytes() for p in fp32_bundle.iterdir()} == before
    assert [p.name for p in fp32_bundle.parent.iterdir()] == [fp32_bundle.name]  # no temp folders left


def test_int8_bundle_replaces_atomically_and_records_quantisation(tiny_checkpoint, dataset, tmp_path):
    out = tmp_path / "ego"
    export_bundle(tiny_checkpoint, out, variant="ego-only", progress=False)
    first = sha256_file(out / "model.onnx")
    export_bundle(tiny_checkpoint, out, variant="ego-only", precision="int8", calib_data=dataset,
                  calib_samples=4, max_accuracy_loss=0.5, progress=False)
    manifest, embedded = read_bundle(out)
    assert manifest["precision"] == "int8" and sha256_file(out / "model.onnx") != first
    q = manifest["quantization"]
    assert q["recipe"] == "static-qdq" and q["calib_samples"] == 4 and q["nodes_excluded"]
    assert q["heads"]["chosen"] in ("float", "int8", "float-all")
    assert manifest["reports"]["parity"]["int8"]["outputs"]["ego_coef"]["p99_abs"] >= 0
    assert manifest["reports"]["accuracy"]["split"] == "test"
    assert embedded["quantization"] == q
    assert [i["name"] for i in manifest["inputs"]] == ["image", "bev", "ego_past", "command"]
    # What ran on this CPU at export time, keyed by its ISA class, each engine's report checked against
    # the recipe's record for that ISA (issue 23: the AMX fall-back is not every CPU's behaviour).
    from plop_runtime.tools.engine_kernels import primitive_is_integer
    from plop_runtime.tools.sysinfo import cpu_isa

    observed = manifest["reports"]["kernels_observed"]
    assert list(observed) == [cpu_isa()] and observed[cpu_isa()]["cpu"]
    ort_seen = observed[cpu_isa()]["onnxruntime"]
    assert ort_seen["conv_layers"] > 0 and ort_seen["conv_integer"] == ort_seen["conv_layers"]
    assert ort_seen["intended"] == q["intended_kernels"]["onnxruntime"]["any"] and ort_seen["warning"] is None
    ov_seen = observed[cpu_isa()]["openvino"]
    if "skipped" not in ov_seen and ov_seen["intended"] is not None:
        assert ov_seen["intended"] == q["intended_kernels"]["openvino"][cpu_isa()]
        integer = primitive_is_integer(ov_seen["intended"])
        assert (ov_seen["conv_integer"] == ov_seen["conv_layers"]) is integer and (ov_seen["warning"] is None) is integer


def test_accuracy_gate_fails_a_damaged_int8_model(tiny_model, tiny_config, tmp_path, monkeypatch, make_samples):
    real = quant_stage.quantize

    def damaged(fp32_path, out_path, config, **kw):
        result = real(fp32_path, out_path, config, **kw)
        model = onnx.load(str(out_path))
        producer = next(n for n in model.graph.node if "ego_coef" in n.output)
        producer.output[0] = "ego_coef_undamaged"  # a bad quantisation: every coefficient off by 2
        model.graph.initializer.append(numpy_helper.from_array(np.array(2.0, np.float32), "damage"))
        model.graph.node.append(onnx.helper.make_node("Add", ["ego_coef_undamaged", "damage"], ["ego_coef"]))
        onnx.save(model, str(out_path))
        return result

    monkeypatch.setattr(quant_stage, "quantize", damaged)
    out = tmp_path / "gate"
    with pytest.raises(AccuracyGateError, match=r"ego_minADE rises from .* loss > the allowed 2 %; try --calib-method entropy"):
        export_bundle(tiny_model, out, variant="ego-only", precision="int8", calib_data=make_samples(tiny_config, 4),
                      calib_samples=4, eval_data=make_samples(tiny_config, count=4, seed=7), progress=False,
                      recipe_search=False)  # every recipe is damaged here: the search would ship FP32
    assert not out.exists()


def test_corrupted_checkpoint_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        export_bundle(bad, tmp_path / "out", progress=False)
    assert main([str(bad), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_cli_ego_only_with_tensorrt_skip(tiny_checkpoint, tmp_path, capsys, caplog):
    out = tmp_path / "cli"
    assert main([str(tiny_checkpoint), "--out", str(out), "--ego-only", "--int8-dynamic", "--tensorrt"]) == 0
    manifest, _ = read_bundle(out)
    assert manifest["variant"] == "ego-only" and manifest["quantization"]["recipe"] == "dynamic"
    assert manifest["reports"]["accuracy"]["skipped"].startswith("no held-out data")
    assert "TensorRT skipped" in caplog.text
    assert capsys.readouterr().out.strip() == str(out)


def test_cli_needs_calibration_for_static_int8(tiny_checkpoint, tmp_path, capsys):
    assert main([str(tiny_checkpoint), "--out", str(tmp_path / "x"), "--int8", "--quiet"]) == 2
    assert "--calib DATA" in capsys.readouterr().err


def test_open_samples_takes_typed_sources(dataset, tiny_config, make_samples):
    from plop_runtime.samples import SampleReader

    reader, split = open_samples(dataset, ("val", "test"), tiny_config)  # no val split: test is next
    assert isinstance(reader, SampleReader) and split == "test" and len(reader) == 6
    assert open_samples(reader, "train", tiny_config) == (reader, "test")  # a reader keeps its own split
    fake = make_samples(tiny_config, count=3)
    assert open_samples(fake, ("val", "test"), tiny_config) == (fake, "val")
    assert open_samples(None, "train", tiny_config) == (None, None)
    with pytest.raises(DataError, match=r"FakeSamples.*max_neighbours"):
        open_samples(make_samples(tiny_config.replace(max_neighbours=4)), "test", tiny_config)
    with pytest.raises(DataError, match=r"no usable val split \(.*split 'val' is missing"):
        open_samples(dataset, "val", tiny_config)


def test_cli_verbose_and_quiet_exclude_each_other(capsys):
    from plop_export.cli import build_parser

    assert build_parser().parse_args(["ckpt.pt", "--out", "b", "--verbose"]).verbose
    with pytest.raises(SystemExit):
        build_parser().parse_args(["ckpt.pt", "--out", "b", "--verbose", "--quiet"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_export_config_is_frozen_versioned_and_round_trips():
    import dataclasses

    from plop_export.pipeline import EXPORT_CONFIG_VERSION, ExportConfig
    from plop_runtime.errors import ConfigError, ExportError

    config = ExportConfig.from_options(variant="no-seg", precision="int8", recipe="static-qdq", calib_method="entropy",
                                       max_accuracy_loss=0.05, select_head=False, opset=18)
    assert config.version == EXPORT_CONFIG_VERSION and config.quant.calib_method == "entropy"
    assert config.verify.max_accuracy_loss == 0.05 and config.onnx.opset == 18
    assert ExportConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.precision = "fp32"
    with pytest.raises(ConfigError, match="version 99"):
        ExportConfig.from_dict({**config.to_dict(), "version": 99})
    with pytest.raises(ConfigError, match=r"unknown fields \['colour'\]"):
        ExportConfig.from_dict({**config.to_dict(), "colour": "red"})
    with pytest.raises(ExportError, match="INT8 needs a recipe"):
        ExportConfig(precision="int8")
    with pytest.raises(ExportError, match="given for an fp32 export"):
        ExportConfig(quant=config.quant)
    with pytest.raises(ExportError, match="max_accuracy_loss must be >= 0"):
        ExportConfig.from_options(max_accuracy_loss=-1)
    with pytest.raises(ExportError, match=r"report_only: unknown checks \['branch'\]"):
        ExportConfig.from_options(report_only=["branch"])


def test_export_takes_a_config_or_its_options_not_both(tiny_checkpoint, tmp_path):
    from plop_export.pipeline import ExportConfig
    from plop_runtime.errors import ExportError

    with pytest.raises(ExportError, match="not both"):
        export_bundle(tiny_checkpoint, tmp_path / "b", ExportConfig(), variant="no-seg", progress=False)
