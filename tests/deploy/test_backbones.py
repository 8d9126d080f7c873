"""The image backbone as configuration: every encoder gives the same 5-stage contract, the default is VGG16
and configs written before the choice existed still read as VGG16."""

from __future__ import annotations

import json

import pytest
import torch

from plop_deploy.model import BACKBONES, PLOP, VGGEncoder
from plop_runtime.bundle import CONFIG_SCHEMA
from plop_runtime.config import CONFIG_VERSION, IMAGE_BACKBONES, PLOPConfig
from plop_runtime.errors import ConfigError

TINY = PLOPConfig.preset("tiny")


def test_backbone_tables_agree():
    assert set(BACKBONES) == set(IMAGE_BACKBONES)
    assert PLOPConfig().image_backbone == "vgg16" and PLOPConfig.preset("paper").image_backbone == "vgg16"


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
@pytest.mark.parametrize("size", [(64, 112), (65, 113)])
def test_every_backbone_gives_five_stages_of_the_configured_shapes(backbone, size):
    cfg = TINY.replace(image_backbone=backbone, image_height=size[0], image_width=size[1])
    torch.manual_seed(0)
    model = PLOP(cfg).eval()
    feats = model.image_encoder(torch.randn(2, 3, *size))
    assert [tuple(f.shape) for f in feats] == [(2, c, h, w) for c, (h, w) in zip(cfg.image_widths, cfg.image_stage_sizes)]
    out = model(**model.example_inputs(batch=2, neighbours=3))
    assert out["seg_logits"].shape == (2, cfg.num_seg_classes, *size)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_stage_sizes_halve_as_each_backbone_does():
    odd = TINY.replace(image_height=65, image_width=113)
    assert odd.image_stage_sizes[:2] == ((32, 56), (16, 28))  # VGG max-pools: floor
    assert odd.replace(image_backbone="resnet18").image_stage_sizes[:2] == ((33, 57), (17, 29))  # strided conv: ceil


def test_default_backbone_is_the_vgg_graph_of_before():
    model = PLOP(TINY)
    assert isinstance(model.image_encoder, VGGEncoder)
    convs = [m for m in model.image_encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [w for w, d in zip(TINY.image_widths, TINY.image_depths) for _ in range(d)]
    assert "image_encoder.stages.0.0.weight" in model.state_dict()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.image_encoder.modules())


def test_version_1_config_reads_as_vgg16():
    old = json.loads(TINY.to_json())
    for new, legacy in (("image_widths", "vgg_widths"), ("image_depths", "vgg_depths")):
        old[legacy] = old.pop(new)
    del old["image_backbone"], old["image_expansion"]
    old["version"] = 1
    cfg = PLOPConfig.from_dict(old)
    assert cfg.replace(version=CONFIG_VERSION) == TINY
    assert {k: v.shape for k, v in PLOP(cfg).state_dict().items()} == {k: v.shape for k, v in PLOP(TINY).state_dict().items()}
    # Bundles written before these fields existed still pass the manifest schema.
    assert not {"vgg_widths", "image_backbone", "image_widths", "accel_prior_steps"} & set(CONFIG_SCHEMA["required"])


def test_round_trip_and_errors():
    cfg = TINY.replace(image_backbone="mobilenetv2", image_expansion=3)
    assert PLOPConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match=r"image_backbone must be one of \['mobilenetv2', 'resnet18', 'vgg16'\]"):
        TINY.replace(image_backbone="resnet50")
    with pytest.raises(ConfigError, match="image_depths must be >= 1"):
        TINY.replace(image_depths=(0, 1, 1, 1, 1))
    both = dict(json.loads(TINY.to_json()), vgg_widths=list(TINY.image_widths))
    with pytest.raises(ConfigError, match="both 'vgg_widths' .* and 'image_widths'"):
        PLOPConfig.from_dict(both)
