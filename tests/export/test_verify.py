"""plop-verify: every branch the heads read, the response to each ablated input, the per-layer INT8
error, and a gate that refuses a bundle whose camera, BEV or neighbour path is broken (issue 25)."""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from bundle_factory import rewrite_graph
from plop_export import quantize as quant_stage
from plop_export.layers import layer_report, quantised_layers
from plop_export.pipeline import export_bundle
from plop_export.probe import find_branches, probe_bundle
from plop_export.prune import prune
from plop_export.verify import verify_bundle
from plop_export.verify_cli import main
from plop_runtime import spec
from plop_runtime.bundle import load_bundle
from plop_runtime.errors import AccuracyGateError, ConfigError, ExportError, SourceMismatchError, VerificationError

# Both engines where OpenVINO is installed (the dev extra has it), ONNX Runtime alone elsewhere.
ENGINES = ("onnxruntime", "openvino") if importlib.util.find_spec("openvino") else ("onnxruntime",)


@pytest.fixture(scope="module")
def data(tmp_path_factory, tiny_config, make_dataset):
    root = tmp_path_factory.mktemp("verify-data")
    make_dataset(root, tiny_config, {"train": 8, "val": 8, "test": 4})
    return root


@pytest.fixture(scope="module")
def int8_bundle(tiny_checkpoint, data, tmp_path_factory):
    """A tiny no-seg static QDQ INT8 bundle, exported (and so verified) by plop-export."""
    return export_bundle(tiny_checkpoint, tmp_path_factory.mktemp("verify") / "int8", variant="no-seg",
                         precision="int8", calib_data=data, progress=False)


def _scale(model: onnx.ModelProto, name: str, factor: float) -> None:
    for init in model.graph.initializer:
        if init.name == name:
            value = numpy_helper.to_array(init)
            init.CopyFrom(numpy_helper.from_array((value * factor).astype(value.dtype), name))
            return
    raise KeyError(name)


def break_conv(model: onnx.ModelProto, weight: str) -> None:
    """The weight scale of one quantised convolution multiplied by 4 (its DequantizeLinear's scale)."""
    dq = next(n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.input[0].startswith(weight))
    _scale(model, dq.input[1], 4.0)


def break_lstm(model: onnx.ModelProto, track: str) -> None:
    """The input weights of the LSTM over ``track`` multiplied by 4 (the LSTMs stay float under static QDQ)."""
    producer = {o: n for n in model.graph.node for o in n.output}

    def reads(tensor: str) -> bool:
        seen, stack = set(), [tensor]
        while stack:
            t = stack.pop()
            if t == track:
                return True
            node = producer.get(t)
            if node is not None and id(node) not in seen:
                seen.add(id(node))
                stack.extend(node.input)
        return False

    lstm = next(n for n in model.graph.node if n.op_type == "LSTM" and reads(n.input[0]))
    _scale(model, lstm.input[1], 4.0)


DAMAGE = {
    "image": lambda m: break_conv(m, "image_encoder.stages.0.0.weight"),  # the camera's first convolution
    "bev": lambda m: break_conv(m, "bev_encoder.convs.0.weight"),
    "nbr": lambda m: break_lstm(m, "nbr_past"),
}


def damaged(bundle, tmp_path, branch: str):
    copy = tmp_path / f"broken-{branch}"
    shutil.copytree(bundle, copy)
    rewrite_graph(copy, DAMAGE[branch])  # re-embedded and re-hashed: only the numbers are wrong
    return copy


def run_cli(bundle, checkpoint, data, tmp_path, *extra: str, engines: tuple[str, ...] = ENGINES) -> tuple[int, dict]:
    out = tmp_path / "report.json"
    rc = main([str(bundle), "--checkpoint", str(checkpoint), "--data", str(data), "--engine", ",".join(engines),
               "--json", str(out), "--quiet", *extra])
    return rc, json.loads(out.read_text()) if out.exists() else {}


def test_the_untouched_bundle_passes_every_check_on_every_engine(int8_bundle, tiny_checkpoint, data, tmp_path, capsys):
    rc, report = run_cli(int8_bundle, tiny_checkpoint, data, tmp_path)
    assert rc == 0 and report["passed"], capsys.readouterr().out
    for engine in ENGINES:
        checks = {(c["check"], c["item"]) for c in report["checks"] if c["engine"] == engine}
        assert checks >= {("parity", "outputs"), ("accuracy", "val"), ("branch", "image"), ("branch", "bev"),
                          ("branch", "ego"), ("branch", "nbr"), ("sensitivity", "camera"), ("sensitivity", "bev"),
                          ("sensitivity", "neighbours")}
        section = report["engines"][engine]
        assert section["branches"]["image"]["samples"] == 8
        # Under the Kaiming init the float model's trajectories respond to the camera: that response is checked.
        assert section["sensitivity"]["camera"]["checked"] and section["sensitivity"]["camera"]["passed"]
    table = capsys.readouterr().out
    assert "FAILED" not in table and "branch" in table


@pytest.mark.parametrize("branch", ["image", "bev", "nbr"])
def test_a_broken_branch_is_refused_and_named(int8_bundle, tiny_checkpoint, data, tmp_path, capsys, branch):
    broken = damaged(int8_bundle, tmp_path, branch)
    rc, report = run_cli(broken, tiny_checkpoint, data, tmp_path)
    assert rc == 1 and not report["passed"]
    for engine in ENGINES:
        failed = {c["item"] for c in report["checks"] if c["check"] == "branch" and c["engine"] == engine
                  and not c["passed"]}
        assert failed == {branch}, (engine, failed)
    out = capsys.readouterr().out
    assert f"branch {branch} on {ENGINES[0]}:" in out.split("FAILED")[1]


def test_export_refuses_a_broken_camera_path(tiny_checkpoint, data, tmp_path, monkeypatch):
    """plop-export runs the same verifier: an INT8 graph whose image encoder is broken is not bundled."""
    real = quant_stage.quantize

    def broken(fp32_path, out_path, config, **kw):
        result = real(fp32_path, out_path, config, **kw)
        model = onnx.load(str(out_path))
        DAMAGE["image"](model)
        onnx.save(model, str(out_path))
        return result

    monkeypatch.setattr(quant_stage, "quantize", broken)
    out = tmp_path / "refused"
    with pytest.raises((VerificationError, AccuracyGateError), match=r"branch image on onnxruntime: relative error"):
        export_bundle(tiny_checkpoint, out, variant="no-seg", precision="int8", calib_data=data, calib_samples=4,
                      heads="float", progress=False, recipe_search=False)  # the search would move on to FP32
    assert not out.exists()
    # Reported, not gated (plop-export --report-only, for a checkpoint not trained yet): bundled, and it says so.
    kept = export_bundle(tiny_checkpoint, out, variant="no-seg", precision="int8", calib_data=data, calib_samples=4,
                         heads="float", report_only=("accuracy", "branches", "sensitivity"), progress=False,
                         recipe_search=False)
    reports = load_bundle(kept).manifest["reports"]
    assert not reports["branches"]["image"]["passed"] and reports["branches"]["bev"]["passed"]
    assert not reports["verification"]["passed"]


def test_the_manifest_records_every_branch_and_ablation(int8_bundle):
    reports = load_bundle(int8_bundle).manifest["reports"]
    assert set(reports["branches"]) == {"image", "bev", "ego", "nbr"}
    assert all(b["passed"] for b in reports["branches"].values())
    assert set(reports["sensitivity"]) == set(spec.ABLATIONS)
    assert reports["verification"]["passed"] and reports["verification"]["engines"] == list(ENGINES)


def test_another_checkpoint_is_a_clear_error(int8_bundle, tiny_config, data, tmp_path, capsys):
    from plop_deploy.checkpoint import save_checkpoint
    from plop_deploy.model import PLOP

    torch.manual_seed(1)
    other = tmp_path / "other.pt"
    save_checkpoint(other, PLOP(tiny_config).eval(), step=1, epoch=0, metrics={}, train_meta={})
    with pytest.raises(SourceMismatchError, match=r"exported from checkpoint 'tiny.pt' .* 'other.pt' is another file"):
        verify_bundle(int8_bundle, other, data)
    rc, _ = run_cli(int8_bundle, other, data, tmp_path)
    assert rc == 2 and "pass the bundle's source checkpoint" in capsys.readouterr().err


def test_an_in_memory_export_is_matched_by_its_weights(make_exported_bundle, tiny_config, data, tmp_path):
    """The factory's bundles come from in-memory models: the manifest holds the weights' hash, and a
    checkpoint of the same model verifies; an FP32 full bundle has every branch, seg included."""
    from plop_deploy.checkpoint import save_checkpoint
    from plop_deploy.model import PLOP

    bundle, model = make_exported_bundle(tmp_path, variant="full", with_model=True)
    ckpt = tmp_path / "full.pt"
    save_checkpoint(ckpt, model, step=1, epoch=0, metrics={}, train_meta={})
    report = verify_bundle(bundle, ckpt, data)
    assert report.passed, report.table()
    assert [c.item for c in report.checks if c.check == "branch"] == ["image", "bev", "ego", "nbr", "seg"]
    assert all(c.detail.startswith("relative error max") for c in report.checks if c.check == "branch")
    torch.manual_seed(5)
    stranger = tmp_path / "stranger.pt"
    save_checkpoint(stranger, PLOP(tiny_config).eval(), step=1, epoch=0, metrics={}, train_meta={})
    with pytest.raises(SourceMismatchError, match="holds other weights"):
        verify_bundle(bundle, stranger, data)


def test_branches_are_found_in_every_graph_form(make_exported_bundle, tiny_checkpoint, data, tmp_path):
    """FP32 (head selection applied), static QDQ (ReLUs folded, codes read after their DequantizeLinear: the
    recipe as given, whose heads read quantised codes; the AVX2 search keeps the heads float), dynamic INT8
    (integer MatMuls with a float rescale, DynamicQuantizeLSTM), ego-only."""
    qdq = export_bundle(tiny_checkpoint, tmp_path / "qdq", variant="no-seg", precision="int8", calib_data=data,
                        calib_samples=4, heads="measure", recipe_search=False, progress=False,
                        report_only=("accuracy", "branches", "sensitivity"))
    forms = {"qdq": load_bundle(qdq),
             "fp32": load_bundle(make_exported_bundle(tmp_path, variant="no-seg")),
             "dynamic": load_bundle(make_exported_bundle(tmp_path, variant="no-seg", precision="int8")),
             "ego-only": load_bundle(make_exported_bundle(tmp_path, variant="ego-only"))}
    for form, bundle in forms.items():
        found = find_branches(onnx.load_from_string(bundle.model_bytes), bundle.output_names)
        assert set(found) == ({"image", "bev", "ego"} if form == "ego-only" else {"image", "bev", "ego", "nbr"}), form
        assert all(t.endswith("_DequantizeLinear_Output") for t in found.values()) is (form == "qdq"), form
        probe, outputs = probe_bundle(bundle)
        assert probe.model_bytes != bundle.model_bytes and bundle.output_names == probe.output_names[:len(bundle.outputs)]
        assert set(outputs.values()) <= set(probe.output_names)
    plain = onnx.load_from_string(forms["fp32"].model_bytes)
    del plain.graph.initializer[:]  # no weights named after their module: a graph this exporter did not write
    with pytest.raises(ExportError, match=r"cannot find the code of branch\(es\) image .*, bev .*re-export"):
        find_branches(plain, forms["fp32"].output_names)


def test_ablations_are_declared_once_and_copy_the_feeds():
    feeds = {"image": np.ones((1, 3, 2, 2), np.float32), "bev": np.ones((1, 5, 1, 2, 2), np.float32),
             "nbr_past": np.ones((1, 2, 3, 2), np.float32), "nbr_mask": np.ones((1, 2), np.float32),
             "command": np.array([1])}
    camera = spec.ablate(feeds, "camera")
    assert not camera["image"].any() and camera["image"].dtype == np.float32 and feeds["image"].all()
    assert camera["bev"] is feeds["bev"]  # the other inputs are shared, not copied
    alone = spec.ablate(feeds, "neighbours")
    assert not alone["nbr_mask"].any() and not alone["nbr_past"].any()
    tensors = spec.ablate({k: torch.from_numpy(v) for k, v in feeds.items()}, "bev")
    assert isinstance(tensors["bev"], torch.Tensor) and not tensors["bev"].any()
    with pytest.raises(ConfigError, match=r"unknown ablation 'lidar'; choose one of \['bev', 'camera', 'neighbours'\]"):
        spec.ablate(feeds, "lidar")
    with pytest.raises(ConfigError, match=r"feeds lack \['nbr_mask', 'nbr_past'\]"):
        spec.ablate({"image": feeds["image"]}, "neighbours")
    ego_only = spec.get_variant("ego-only")
    assert [a.name for a in spec.ablations_for(ego_only.inputs)] == ["camera", "bev"]
    assert [b.name for b in spec.branches_for(ego_only.outputs)] == ["image", "bev", "ego"]
    assert [b.name for b in spec.branches_for(spec.OUTPUT_NAMES)] == list(spec.BRANCH_NAMES)
    assert all({"fp32", "int8"} <= set(b.tolerance) for b in spec.BRANCHES)


def test_the_layer_report_lists_every_quantised_layer_worst_first(int8_bundle, tiny_checkpoint, data, tmp_path,
                                                                  capsys):
    rc, report = run_cli(damaged(int8_bundle, tmp_path, "image"), tiny_checkpoint, data, tmp_path, "--layers",
                         engines=("onnxruntime",))
    assert rc == 1
    layers = report["layers"]["layers"]
    qdq = onnx.load(str(int8_bundle / "model.onnx"))
    from plop_export.head_select import restore_all_heads

    expected = {n.name for n in quantised_layers(restore_all_heads(qdq))}
    assert {row["name"] for row in layers} == expected and not report["layers"]["unmatched"]
    errors = [row["rel_error"] for row in layers]
    assert errors == sorted(errors, reverse=True) and sum(row["share"] for row in layers) == pytest.approx(1.0)
    assert layers[0]["name"] == "/stages.0.0/Conv" and layers[0]["op"] == "Conv"  # the broken layer comes first
    assert "per-layer INT8 error" in capsys.readouterr().out


def test_the_layer_report_needs_a_static_qdq_bundle(make_exported_bundle, tiny_config, tmp_path, make_samples):
    bundle, model = make_exported_bundle(tmp_path, variant="no-seg", with_model=True)
    pruned = prune(model, "no-seg", measure=False)
    with pytest.raises(ExportError, match="static QDQ INT8 graph .* this bundle is fp32"):
        layer_report(load_bundle(bundle), pruned, make_samples(tiny_config, 2))


@pytest.mark.slow
def test_paper_preset_layer_report_lists_every_quantised_convolution(tmp_path, make_samples):
    """Paper preset (VGG16 at 224 x 400), random weights, two calibration samples."""
    from plop_deploy.model import PLOP
    from plop_runtime.config import PLOPConfig

    config = PLOPConfig.preset("paper")
    torch.manual_seed(0)
    model = PLOP(config).eval()
    calib = make_samples(config, count=2)
    out = export_bundle(model, tmp_path / "paper", variant="no-seg", precision="int8", calib_data=calib,
                        calib_samples=2, heads="float", parity_samples=1, progress=False)
    bundle = load_bundle(out)
    report = layer_report(bundle, prune(model, "no-seg", measure=False), calib, samples=2)
    qdq = onnx.load_from_string(bundle.model_bytes)
    dequantised = {n.output[0] for n in qdq.graph.node if n.op_type == "DequantizeLinear"}
    convs = {n.name for n in qdq.graph.node if n.op_type == "Conv" and n.input[1] in dequantised}
    assert len(convs) == sum(config.image_depths) + 1 + 2 * len(config.bev_widths) + 1  # VGG, reduce, BEV
    assert convs <= {row.name for row in report.layers if row.op == "Conv"} and not report.unmatched
