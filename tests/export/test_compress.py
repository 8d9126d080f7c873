"""plop-compress end to end at tiny widths: prune + fine-tune a checkpoint, export it as usual, and find the
before/after record in the checkpoint meta and in the bundle manifest."""

from __future__ import annotations

import json

import pytest
import torch

from plop_deploy.checkpoint import load_checkpoint, save_checkpoint
from plop_deploy.compress.cli import main as compress_main
from plop_deploy.model import PLOP
from plop_export.pipeline import export_bundle
from plop_runtime.bundle import load_bundle
from plop_runtime.config import PLOPConfig

CFG = PLOPConfig.preset("tiny").replace(image_backbone="resnet18", image_depths=(1, 1, 2, 1, 1),
                                        image_widths=(8, 8, 16, 16, 16))


@pytest.fixture(scope="module")
def source(tmp_path_factory, make_dataset):
    root = tmp_path_factory.mktemp("compress")
    make_dataset(root / "data", CFG, {"train": 8, "val": 4, "test": 4})
    torch.manual_seed(0)
    path = save_checkpoint(root / "teacher.pt", PLOP(CFG), step=1, epoch=0)
    return root, path


@pytest.mark.parametrize("distill", [True, False])
def test_compress_writes_an_ordinary_checkpoint_that_exports(source, distill, capsys):
    root, teacher = source
    out = root / f"student-{distill}.pt"
    args = [str(teacher), "--data", str(root / "data"), "--ratio", "0.5", "--multiple", "1", "--out", str(out),
            "--steps", "2", "--batch-size", "2", "--no-progress"] + ([] if distill else ["--no-distill", "--precision",
                                                                                          "bf16"])
    assert compress_main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    model, meta = load_checkpoint(out)
    record = meta["metrics"]["compress"]
    assert record == {k: v for k, v in printed.items() if k != "out"}
    assert model.config.image_widths == (4, 4, 8, 8, 8) and model.config.image_backbone == "resnet18"
    assert record["prune"]["params_after"] == model.num_parameters() < record["prune"]["params_before"]
    assert record["prune"]["macs_after"] < record["prune"]["macs_before"]
    assert record["fine_tune"]["steps"] == 2 and record["fine_tune"]["teacher"] is distill
    assert ("distill" in record["fine_tune"]["last_tenth"]) is distill
    # The plain run fine-tuned under bf16 autocast; either way the saved student is the float32 graph.
    assert record["fine_tune"]["precision_used"] == ("fp32" if distill else "bf16")
    assert model.encoder_dtype is None
    # Only what pruning touched trained: the BEV encoder and the neighbour path are the source's, exactly.
    frozen = record["fine_tune"]["frozen"]
    assert {"bev_encoder", "nbr_encoder", "nbr_head", "ego_encoder"} <= set(frozen)
    assert not {"image_encoder", "image_code", "ego_heads"} & set(frozen)
    source_model, _ = load_checkpoint(teacher)
    for name in frozen:
        for key, value in getattr(source_model, name).state_dict().items():
            assert torch.equal(getattr(model, name).state_dict()[key], value), (name, key)
    assert set(record["accuracy"]) == {"split", "teacher", "pruned", "fine_tuned"}
    if not distill:
        return
    bundle = export_bundle(out, root / "bundle", variant="no-seg", eval_data=root / "data", progress=False)
    manifest = load_bundle(bundle).manifest
    assert manifest["reports"]["parity"]["fp32"]["passed"]
    assert manifest["source_checkpoint"]["compress"]["prune"] == record["prune"]
    assert manifest["config"]["image_widths"] == [4, 4, 8, 8, 8]


def test_compress_errors_say_what_to_do(source, capsys):
    root, teacher = source
    assert compress_main([str(teacher), "--data", str(root / "data"), "--ratio", "1.5", "--out", str(root / "x.pt"),
                          "--steps", "0"]) == 2
    assert "the pruning ratio must be in [0, 1), got 1.5" in capsys.readouterr().err
    assert compress_main([str(root / "missing.pt"), "--data", str(root / "data"), "--ratio", "0.5",
                          "--out", str(root / "x.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
