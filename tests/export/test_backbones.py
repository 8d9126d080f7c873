"""Every image backbone goes through the toolchain unchanged: output pruning, ONNX export with FP32
parity, static INT8 with its parity check, the bundle, and the runtime's engines (tiny widths)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy.model import BACKBONES, PLOP
from plop_export.pipeline import export_bundle
from plop_export.prune import prune
from plop_runtime import spec
from plop_runtime.bundle import load_bundle
from plop_runtime.config import PLOPConfig
from plop_runtime.engines import available_engines, create_runner

LIGHT = sorted(set(BACKBONES) - {"vgg16"})  # VGG16 (the tiny preset) goes through the rest of the suite


def tiny_model(backbone: str) -> PLOP:
    torch.manual_seed(0)
    return PLOP(PLOPConfig.preset("tiny").replace(image_backbone=backbone, image_depths=(1, 2, 2, 1, 1))).eval()


@pytest.mark.parametrize("backbone", LIGHT)
@pytest.mark.parametrize("variant", ["no-seg", "ego-only"])
def test_output_pruning_drops_the_decoder_of_every_backbone(backbone, variant):
    model = tiny_model(backbone)
    pruned = prune(model, variant)
    assert not any(name.startswith("seg_decoder") for name, _ in pruned.module.named_parameters())
    assert pruned.report.flops_after < pruned.report.flops_before
    feeds = pruned.example_inputs(batch=2, neighbours=3)
    full = model(**model.example_inputs(batch=2, neighbours=3))
    # The same arithmetic in another graph: oneDNN picks kernels, blocking and summation order per graph,
    # so the two agree to float32 rounding, not bit for bit (an AVX2 Zen 3: 1 ulp, 1.2e-7, on 18 of 192
    # elements). rtol 1e-5 is some 80 ulp; atol is the same fraction of the output's largest value, for the
    # elements near zero that come out of sums of much larger terms. A pruning that changed the computation
    # is far outside it: scaling one image, BEV or head weight tensor by 1 + 1e-3 already fails it.
    for name, value in pruned(feeds).items():
        ref = full[name].detach()
        torch.testing.assert_close(value, ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())


@pytest.mark.parametrize("backbone", LIGHT)
def test_backbone_exports_to_int8_and_runs_in_the_runtime(backbone, make_samples, tmp_path):
    model = tiny_model(backbone)
    samples = make_samples(model.config, count=8)
    out = export_bundle(model, tmp_path / "b", variant="full", precision="int8", recipe="static-qdq",
                        calib_data=samples, calib_samples=8, eval_data=samples, eval_samples=8,
                        max_accuracy_loss=1000.0, min_top_mode_agreement=0.0, progress=False)
    bundle = load_bundle(out)
    reports = bundle.manifest["reports"]
    assert reports["parity"]["fp32"]["passed"], reports["parity"]["fp32"]
    assert reports["parity"]["int8"]["passed"], reports["parity"]["int8"]
    assert bundle.manifest["config"]["image_backbone"] == backbone and bundle.config == model.config
    feeds = samples.model_inputs(0)
    with torch.no_grad():
        ref = model(**{k: torch.from_numpy(v) for k, v in feeds.items()})
    engines = ["onnxruntime"] + (["openvino"] if available_engines()["openvino"] else [])
    for engine in engines:
        with create_runner(engine, bundle, threads=1) as runner:
            got = runner.infer(feeds)
        assert set(got) == set(spec.OUTPUT_NAMES)
        assert np.allclose(got["ego_pi"].sum(-1), 1.0, atol=1e-4)
        # INT8 against the float model: the mixture means stay within a metre at this scale.
        ego_mean_err = np.abs(got["ego_coef"] - ref["ego_coef"].numpy()).max()
        assert ego_mean_err < 1.0, (engine, ego_mean_err)
