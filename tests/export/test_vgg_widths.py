"""benchmarks/vgg_widths.py: the VGG16 family at plop-compress's widths, the BEV encoder cut alike, exported,
timed and tabled (speed only)."""

from __future__ import annotations

import json

import pytest

from benchmarks import cpu_kind, vgg_widths, write_results
from plop_deploy.compress.channels import narrower_config
from plop_runtime.config import PLOPConfig

PAPER = PLOPConfig.preset("paper")


@pytest.mark.parametrize("ratio, image, code, seg, bev, bev_code", [
    (0.0, (64, 128, 256, 512, 512), 32, (256, 128, 64, 32, 32), (32, 64, 128), 32),
    (0.25, (48, 96, 192, 384, 384), 24, (192, 96, 48, 24, 24), (24, 48, 96), 24),
    (0.5, (32, 64, 128, 256, 256), 16, (128, 64, 32, 16, 16), (16, 32, 64), 16),
    (0.75, (16, 32, 64, 128, 128), 8, (64, 32, 16, 8, 8), (8, 16, 32), 8),
])
def test_the_family_has_plop_compress_widths_and_a_bev_encoder_cut_by_the_same_rule(ratio, image, code, seg, bev,
                                                                                    bev_code):
    cfg = vgg_widths.family_config(ratio)
    compress = narrower_config(PAPER, ratio)  # what plop-compress --ratio gives the image path
    assert cfg.image_widths == compress.image_widths == image and cfg.image_code_channels == code
    assert cfg.seg_widths == seg and cfg.bev_widths == bev and cfg.bev_code_channels == bev_code
    assert cfg.image_backbone == "vgg16" and cfg.image_depths == PAPER.image_depths  # still a VGG16, narrower
    assert (cfg.image_size, cfg.bev_shape, cfg.image_resize) == (PAPER.image_size, PAPER.bev_shape, PAPER.image_resize)
    kept = vgg_widths.family_config(ratio, bev=False)
    assert kept.image_widths == image and (kept.bev_widths, kept.bev_code_channels) == (PAPER.bev_widths, 32)
    assert vgg_widths.bundle_name(ratio, "no-seg") == f"vgg16-p{round(100 * ratio)}-no-seg"
    assert vgg_widths.bundle_name(ratio, "ego-only", bev=False) == f"vgg16-p{round(100 * ratio)}-image-ego-only"


@pytest.mark.slow
def test_a_tiny_family_is_exported_timed_and_tabled(tmp_path, samples, tiny_config):
    family = vgg_widths.export_family(samples, tmp_path / "bundles", ratios=(0.0, 0.5), variants=("no-seg",),
                                      base=tiny_config)
    names = [entry["name"] for entry in family.values()]
    assert names == ["vgg16-p0-no-seg", "vgg16-p50-no-seg"]
    manifest = json.loads((tmp_path / "bundles" / "vgg16-p50-no-seg" / "plop.json").read_text())
    assert manifest["precision"] == "int8" and manifest["config"]["bev_widths"] == [2, 4, 4]
    report = vgg_widths.bench_family(family, None, engines=("onnxruntime",), threads=1, cores=None, duration=0.4,
                                     warmup=0.1, repeats=1, progress=False)
    cases = dict(vgg_widths.family_cases(report))
    assert set(cases) == set(names) and cases["vgg16-p50-no-seg"]["macs"] < cases["vgg16-p0-no-seg"]["macs"]
    rows = vgg_widths.family_table(report).splitlines()[2:]
    assert len(rows) == 2 and rows[1].startswith("| vgg16-p50-no-seg (ratio 0.5) | 2-4-4-8-8 | 2-4-4 |")
    assert all(row.rstrip(" |").endswith(("yes", "no")) for row in rows)  # p99 against the goal, each bundle
    # In the machine's section of RESULTS.md, with what was not measured said.
    folder = tmp_path / "machines" / cpu_kind.kind(report["machine"]["cpu"])
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({**report, "results": report["results"][:1]}))
    (folder / "vgg_widths.json").write_text(json.dumps({**report, "command": "python -m benchmarks.vgg_widths"}))
    section = "\n".join(write_results.machine_section(folder))
    assert "### The VGG16 family at reduced widths" in section and "accuracy is not measured" in section
