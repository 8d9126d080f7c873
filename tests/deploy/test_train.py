"""Training: the loss falls on a fixed batch, resume continues exactly, a two-process DDP run works."""

from __future__ import annotations

import json
import math
import os
import socket
from pathlib import Path

import pytest
import torch
from torch.utils.data import Dataset

from plop_deploy.checkpoint import load_checkpoint
from plop_deploy.data.dataset import collate, model_inputs
from plop_deploy.loss import LossConfig
from plop_deploy.model import PLOP
from plop_deploy.train import (DEFAULT_LR, default_lr, last_path, scheduled_lr, train, train_on_datasets,
                               train_step)
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError, ConfigMismatchError, DataError, PlopError

TINY = PLOPConfig.preset("tiny")
TINY_AUX = TINY.replace(aux_heads=True)


class SyntheticSet(Dataset):
    """Samples in the training-batch layout: agents keep their velocity; half the samples carry labels.

    Deterministic per index, so two runs see identical data.
    """

    def __init__(self, size: int, config: PLOPConfig = TINY, seed: int = 0, neighbours: int = 3) -> None:
        self.size, self.cfg, self.seed, self.n = size, config, seed, neighbours

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        cfg, n = self.cfg, self.n
        g = torch.Generator().manual_seed(self.seed * 10_000 + i)
        past_t = cfg.dt * torch.arange(-(cfg.ego_past - 1), 1, dtype=torch.float32)  # (P,)
        fut_t = cfg.dt * torch.arange(1, cfg.horizon + 1, dtype=torch.float32)  # (T,)
        v = torch.tensor([5.0, 0.0]) + torch.randn(2, generator=g) * torch.tensor([3.0, 0.5])  # m/s
        nbr_v = torch.randn(n, 2, generator=g) * 3  # (N, 2)
        nbr_pos = torch.randn(n, 2, generator=g) * 10  # (N, 2)
        nbr_t = past_t[-cfg.nbr_past:]
        mask = torch.zeros(n)
        mask[: 1 + i % n] = 1.0
        labels = torch.zeros(cfg.image_height, cfg.image_width, dtype=torch.int64)
        labels[cfg.image_height // 2:] = 5  # road below the horizon: learnable, unlike noise
        return {
            "image": torch.randn(3, cfg.image_height, cfg.image_width, generator=g),
            "bev": torch.rand(*cfg.bev_shape, generator=g),
            "ego_past": past_t[:, None] * v,  # (P, 2)
            "command": torch.tensor(i % cfg.num_commands),
            "nbr_past": (nbr_pos[:, None] + nbr_t[None, :, None] * nbr_v[:, None]) * mask[:, None, None],
            "nbr_mask": mask,
            "ego_future": fut_t[:, None] * v,  # (T, 2)
            "ego_future_mask": torch.ones(cfg.horizon),
            "nbr_future": fut_t[None, :, None] * nbr_v[:, None] * mask[:, None, None],  # (N, T, 2)
            "nbr_future_mask": mask[:, None].expand(n, cfg.horizon).clone(),
            "seg": labels,
            "has_seg": torch.tensor(i % 2 == 0),
            "scene": torch.tensor(0),
        }


def test_default_lr_per_preset() -> None:
    assert default_lr(PLOPConfig.preset("paper")) == 1e-5 == DEFAULT_LR["paper"]
    assert default_lr(TINY) == 3e-3
    assert default_lr(PLOPConfig.preset("small")) == 2e-3 == default_lr(PLOPConfig.preset("edge"))
    assert default_lr(TINY.replace(name="custom")) == 1e-3


def test_lr_schedule_warms_up_and_decays() -> None:
    lrs = [scheduled_lr(1.0, s, 100) for s in range(100)]
    assert lrs[0] == pytest.approx(0.2) and lrs[4] == pytest.approx(1.0)  # 5 warm-up steps
    assert all(a >= b for a, b in zip(lrs[4:], lrs[5:])) and lrs[-1] < 0.01


def test_steps_lower_the_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    model = PLOP(TINY)
    batch = collate([SyntheticSet(2)[i] for i in range(2)])
    opt = torch.optim.RAdam(model.parameters(), lr=1e-3)
    losses = [train_step(model, opt, batch, TINY) for _ in range(8)]
    assert all(math.isfinite(v) for step in losses for v in step.values())
    assert losses[-1]["total"] < 0.9 * losses[0]["total"]
    for part in ("ego_nll", "nbr_nll", "seg_ce"):
        assert losses[-1][part] < losses[0][part], part


def test_logit_gradients_are_clipped_apart_from_the_rest() -> None:
    from plop_deploy.train import clip_gradients

    model = PLOP(TINY)
    for p in model.parameters():
        p.grad = torch.full_like(p, 100.0)  # a huge NLL-like gradient everywhere
    for head in model.mixture_heads():
        head.out.weight.grad[head.logit_rows] = 0.01  # a small classification gradient on the logits
        head.out.bias.grad[head.logit_rows] = 0.01
    rest, logits = clip_gradients(model, 1.0)
    assert rest > 1.0 and logits < 1.0
    head = model.ego_heads[0]
    # The logit rows keep their gradient; everything else is scaled to a total norm of 1.
    assert torch.all(head.out.weight.grad[head.logit_rows] == 0.01)
    others = [p.grad for p in model.parameters() if all(p is not h.out.weight and p is not h.out.bias
                                                         for h in model.mixture_heads())]
    others += [h.out.weight.grad[: h.logit_rows.start] for h in model.mixture_heads()]
    others += [h.out.bias.grad[: h.logit_rows.start] for h in model.mixture_heads()]
    total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in others]))
    assert total.item() == pytest.approx(1.0, rel=1e-4)


def _run(tmp: Path, **kw):
    base = dict(epochs=2, batch_size=2, lr=1e-3, out=tmp / "model.pt", seed=1, progress=False)
    return train_on_datasets(SyntheticSet(4), SyntheticSet(2, seed=9), TINY, **(base | kw))


def test_train_writes_best_and_last_with_metrics(tmp_path: Path) -> None:
    result = _run(tmp_path, epochs=1)
    assert result["step"] == 2 and result["epoch"] == 1 and result["world_size"] == 1
    assert Path(result["best"]).is_file() and Path(result["last"]) == last_path(tmp_path / "model.pt")
    assert last_path(tmp_path / "model.pt").name == "model.last.pt"
    record = result["history"][-1]
    for who in ("ego", "nbr"):
        for metric in (f"minADE_{TINY.num_modes}", f"minFDE_{TINY.num_modes}", f"MR_{TINY.num_modes}"):
            assert metric in record["val"][who]
    key = f"minADE_{TINY.num_modes}"
    expected = sum((record["val"][w][key] + record["val"][w]["confADE"]) / record["val"][f"{w}_cv"]["minADE_1"]
                   for w in ("ego", "nbr"))
    assert record["score"] == pytest.approx(expected) and record["score"] == result["best_score"]
    model, meta = load_checkpoint(result["best"])
    assert meta["step"] == 2
    assert meta["metrics"]["metric"] == f"val (minADE_{TINY.num_modes} + confADE) / CV ADE, ego + neighbours"
    assert result["loss_config"] == LossConfig().to_dict() == meta["train"]["loss_config"]
    assert not model.emit_log_pi  # a loaded model returns exactly the exported outputs
    # The best checkpoint's weights were refitted on the validation split, one fit per head.
    assert [f["head"] for f in result["refit"]] == [f"ego/{c}" for c in TINY.commands] + ["nbr"]
    assert meta["metrics"]["refit_weights"]["split"] == "val"
    fitted = [f for f in result["refit"] if f["agents"]]
    assert fitted and all(f["ce_after"] <= f["ce_before"] + 1e-6 for f in fitted)


class SituationSet(SyntheticSet):
    """SyntheticSet with the simulator's situation truth: a red light 20 m ahead on odd samples, a leader
    15 m ahead on even ones."""

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = super().__getitem__(i)
        lead = [15.0, 4.0, -1.0] if i % 2 == 0 else [float("nan")] * 3
        return sample | {"light_state": torch.tensor(2 if i % 2 else 0), "light_gap": torch.tensor(20.0 if i % 2 else float("nan")),
                         "lead": torch.tensor(lead)}


def test_situation_heads_train_only_with_what_they_need(tmp_path: Path) -> None:
    aux = LossConfig(aux_weight=1.0)
    # A config without the heads, or samples built before the situation fields: a clear error, not a silent
    # run without the supervision asked for.
    with pytest.raises(ConfigError, match="needs a config with aux_heads"):
        _run(tmp_path / "a", epochs=1, loss_config=aux)
    with pytest.raises(DataError, match="lack light_state, light_gap, lead.*plop-data build"):
        train_on_datasets(SyntheticSet(4, config=TINY_AUX), SyntheticSet(2, config=TINY_AUX, seed=9), TINY_AUX,
                          epochs=1, batch_size=2, out=tmp_path / "b" / "m.pt", progress=False, loss_config=aux)
    result = train_on_datasets(SituationSet(4, config=TINY_AUX), SituationSet(2, config=TINY_AUX, seed=9), TINY_AUX,
                               epochs=1, batch_size=2, out=tmp_path / "c" / "m.pt", progress=False, loss_config=aux)
    parts = result["history"][-1]["train"]
    assert parts["aux_light"] > 0 and parts["aux_lead"] > 0
    model, _ = load_checkpoint(result["best"])
    assert not model.emit_aux  # a loaded model returns exactly the exported outputs


def test_resume_refuses_another_loss(tmp_path: Path) -> None:
    _run(tmp_path, epochs=1)
    with pytest.raises(ConfigMismatchError, match="trained with loss .*use the same --loss"):
        _run(tmp_path, epochs=2, resume=True, loss_config=LossConfig(objective="paper"))


def test_weight_decay_and_augment_are_recorded_and_resume_keeps_them(tmp_path: Path) -> None:
    plain = _run(tmp_path / "a", epochs=1, refit_weights=False)
    decayed = _run(tmp_path / "b", epochs=1, refit_weights=False, weight_decay=0.5, augment="mirror")
    _, meta = load_checkpoint(decayed["last"])
    assert (meta["train"]["weight_decay"], meta["train"]["augment"]) == (0.5, "mirror")
    a, _ = load_checkpoint(plain["last"])
    b, _ = load_checkpoint(decayed["last"])
    # Same data and seed: the decay alone shrinks the weights (decoupled: w <- w (1 - lr wd) per step).
    wa = torch.linalg.vector_norm(a.ego_heads[0].second.weight)
    wb = torch.linalg.vector_norm(b.ego_heads[0].second.weight)
    assert wb < wa
    with pytest.raises(ConfigMismatchError, match="use the same --weight-decay and --augment"):
        _run(tmp_path / "b", epochs=2, resume=True, weight_decay=0.1, augment="mirror")
    with pytest.raises(PlopError, match="weight_decay must be"):
        _run(tmp_path / "c", weight_decay=-1.0)


def test_departure_init_scales_the_coefficient_rows_only() -> None:
    from plop_deploy.train import scale_departures

    torch.manual_seed(0)
    model = PLOP(TINY)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    scale_departures(model, 0.1)
    for head, name in zip(model.mixture_heads(), [f"ego_heads.{i}" for i in range(TINY.num_commands)] + ["nbr_head"]):
        coef = slice(0, head.k * 2 * head.d)
        rest = slice(head.k * 2 * head.d, None)
        for part in ("weight", "bias"):
            was, now = before[f"{name}.out.{part}"], getattr(head.out, part)
            torch.testing.assert_close(now[coef], 0.1 * was[coef])
            assert torch.equal(now[rest], was[rest])  # sigmas and logits keep the default init
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed == {f"{n}.out.{p}" for n in [f"ego_heads.{i}" for i in range(TINY.num_commands)] + ["nbr_head"]
                       for p in ("weight", "bias")}
    # The departures from the motion prior are exactly 0.1 x those of the default init.
    x = model.example_inputs(2, 3)
    fresh = PLOP(TINY)
    fresh.load_state_dict({n: before[n] for n in before} | {k: v for k, v in fresh.state_dict().items() if k not in before})
    with torch.no_grad():
        scaled, default = model(**x)["ego_coef"], fresh(**x)["ego_coef"]
        scale_departures(fresh, 0.0)
        prior = fresh(**x)["ego_coef"]
    torch.testing.assert_close(scaled - prior, 0.1 * (default - prior), atol=1e-5, rtol=1e-4)


def test_resume_continues_from_the_saved_step(tmp_path: Path) -> None:
    straight = _run(tmp_path / "a")  # 2 epochs x 2 steps
    assert straight["step"] == 4
    first = _run(tmp_path / "b", max_steps=3)  # stops inside epoch 2
    assert first["step"] == 3 and first["epoch"] == 1
    assert load_checkpoint(last_path(tmp_path / "b" / "model.pt"))[1]["train"]["in_epoch"] == 1
    with pytest.raises(PlopError, match="stopped inside an epoch with batch size 2"):
        _run(tmp_path / "b", resume=True, batch_size=1)
    resumed = _run(tmp_path / "b", resume=True)
    assert resumed["step"] == 4 and resumed["epoch"] == 2
    assert [h["step"] for h in resumed["history"]] == [2, 3, 4]
    a, _ = load_checkpoint(last_path(tmp_path / "a" / "model.pt"))
    b, _ = load_checkpoint(last_path(tmp_path / "b" / "model.pt"))
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name
    with pytest.raises(PlopError, match="no last checkpoint"):
        _run(tmp_path / "c", resume=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_gloo(tmp_path: Path, dataset_dir: Path) -> None:
    """The real plop-train under torchrun: two CPU processes, gloo, in lock step, rank 0 writes."""
    import subprocess
    import sys

    script = Path(sys.executable).with_name("plop-train")
    out = tmp_path / "ddp.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(script), "--data", str(dataset_dir), "--config", "tiny",
           "--epochs", "1", "--batch-size", "2", "--max-steps", "2", "--out", str(out), "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    model, meta = load_checkpoint(out)
    assert meta["step"] == 2 and meta["train"]["world_size"] == 2
    assert last_path(out).is_file()


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from plop_deploy.data.build import build_samples
    from plop_deploy.data.synth import synthesize

    root = tmp_path_factory.mktemp("synth")
    synthesize(root, 3, 0, frames=80, camera_size=(224, 128), progress=False)
    build_samples(root, TINY, progress=False)
    return root


def test_train_and_evaluate_on_a_synthetic_dataset(dataset_dir: Path, tmp_path: Path) -> None:
    from plop_deploy.data.dataset import PLOPDataset
    from plop_deploy.evaluate import evaluate, evaluate_predictions
    from plop_runtime.metrics import means_from_coef

    ckpt = tmp_path / "m.pt"
    result = train(dataset_dir, "tiny", epochs=1, batch_size=4, out=ckpt, max_steps=2, progress=False)
    assert result["step"] == 2 and result["lr"] == 3e-3 and ckpt.is_file()
    report = evaluate(dataset_dir, ckpt, split="test", batch_size=4, json_out=tmp_path / "r.json",
                      plot=tmp_path / "p.png", progress=False)
    assert report["samples"] > 0 and (tmp_path / "p.png").stat().st_size > 10_000
    assert report["reliability_plot"] == str(tmp_path / "p_reliability.png")
    assert (tmp_path / "p_reliability.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["metrics"]["ego"]["model"]["count"] == report["samples"]
    assert "ego PLOP" in report["table"] and "ego CV" in report["table"]

    # The model's own ego predictions, written in the documented predictions layout, score the same.
    model, _ = load_checkpoint(ckpt)
    test_set = PLOPDataset(dataset_dir, "test", TINY.image_size)
    names = json.loads((dataset_dir / "dataset.json").read_text())["splits"]["test"]
    entries = []
    for i in range(len(test_set)):
        batch = collate([test_set[i]])
        with torch.no_grad():
            out = model(**model_inputs(batch))
        means = means_from_coef(out["ego_coef"][0].double().numpy(), TINY.horizon, TINY.dt)  # (K, T, 2)
        entries.append({"scene": names[int(batch["scene"][0])], "frame": int(batch["frame"][0]), "agent": "ego",
                        "probabilities": out["ego_pi"][0].tolist(), "prediction": means.tolist()})
    pred = tmp_path / "pred.json"
    pred.write_text(json.dumps(entries))
    scored = evaluate_predictions(pred, dataset_dir, "test", reliability_plot=tmp_path / "r.png")
    assert scored["entries"] == len(entries) and scored["missing"]["ego"] == 0
    assert (tmp_path / "r.png").stat().st_size > 10_000
    for metric in ("minADE_12", "minFDE_5", "MR_1", "weightFDE", "minADE_12_y"):
        assert scored["metrics"]["ego"]["model"][metric] == pytest.approx(report["metrics"]["ego"]["model"][metric],
                                                                           rel=1e-5, abs=1e-6), metric
    assert scored["metrics"]["ego"]["cv"] == pytest.approx(report["metrics"]["ego"]["cv"], rel=1e-6)
    # No neighbour entries: every neighbour with a future is a failure, scored and missed.
    nbr = scored["metrics"]["nbr"]["model"]
    assert scored["missing"]["nbr"] == nbr["count"] > 0 and nbr["MR_12"] == 1.0 and nbr["top1_is_best"] == 0.0
    # An ego without a prediction still counts, as a miss.
    pred.write_text(json.dumps(entries[1:]))
    dropped = evaluate_predictions(pred, dataset_dir, "test")
    ego = dropped["metrics"]["ego"]["model"]
    assert dropped["missing"]["ego"] == 1 and ego["count"] == report["metrics"]["ego"]["model"]["count"]
    assert ego["MR_12"] >= report["metrics"]["ego"]["model"]["MR_12"]
    entries[0]["frame"] = 10_000
    pred.write_text(json.dumps(entries))
    with pytest.raises(DataError, match="no ground truth for scene"):
        evaluate_predictions(pred, dataset_dir, "test")


def test_clis_report_errors_with_status_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from plop_deploy.cli import data_main, eval_main, train_main

    code = train_main(["--data", str(tmp_path / "nothing"), "--config", "tiny", "--epochs", "1",
                       "--out", str(tmp_path / "m.pt"), "--no-progress"])
    assert code == 2 and capsys.readouterr().err.startswith("error: ")
    assert eval_main(["--data", str(tmp_path), "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "not found" in capsys.readouterr().err
    assert train_main(["--data", str(tmp_path), "--config", "huge", "--epochs", "1", "--out", "m.pt"]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err
    assert data_main(["build", "--data", str(tmp_path), "--config", "tiny", "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_bf16_precision_trains_the_encoders_in_bf16_and_saves_a_float32_model(tmp_path: Path) -> None:
    model = PLOP(TINY).eval()
    inputs = model_inputs(collate([SyntheticSet(2)[i] for i in range(2)]))
    with torch.no_grad():
        plain = model(**inputs)
        model.encoder_dtype = torch.bfloat16
        mixed = model(**inputs)
        model.encoder_dtype = None
        again = model(**inputs)
    for name, value in plain.items():
        assert torch.equal(again[name], value)  # None is the float32 graph, unchanged by the switch
        assert mixed[name].dtype == torch.float32  # every output stays float32
        assert not torch.equal(mixed[name], value)  # the encoders really ran in bf16 ...
        assert torch.allclose(mixed[name], value, rtol=0.1, atol=0.1)  # ... and agree to bf16's precision

    result = _run(tmp_path, epochs=1, refit_weights=False, precision="bf16")
    _, meta = load_checkpoint(result["last"])
    assert result["precision"] == meta["train"]["precision"] == "bf16"
    loaded, _ = load_checkpoint(result["best"])
    assert loaded.encoder_dtype is None and all(p.dtype == torch.float32 for p in loaded.parameters())
    assert math.isfinite(result["history"][-1]["train"]["total"])
    with pytest.raises(PlopError, match="precision must be one of"):
        _run(tmp_path / "x", precision="fp16")


def test_auto_precision_follows_the_cpu_flags(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from plop_deploy import train as train_module

    amx = tmp_path / "amx"
    amx.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\n")
    avx2 = tmp_path / "avx2"
    avx2.write_text("processor\t: 0\nflags\t\t: fpu avx2 fma\n")
    assert train_module.cpu_has_native_bf16(amx) and not train_module.cpu_has_native_bf16(avx2)
    assert not train_module.cpu_has_native_bf16(tmp_path / "missing")
    monkeypatch.setattr(train_module, "cpu_has_native_bf16", lambda: True)
    assert train_module.resolve_precision("auto") == "bf16"
    assert train_module.resolve_precision("auto", "cuda") == "fp32"  # CPU autocast only
    monkeypatch.setattr(train_module, "cpu_has_native_bf16", lambda: False)
    assert train_module.resolve_precision("auto") == "fp32"
    assert train_module.resolve_precision("bf16") == "bf16"


def test_channels_last_training_keeps_the_values_and_saves_the_default_layout(tmp_path: Path) -> None:
    model = PLOP(TINY).eval()
    convs = [m for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    before = {name: p.clone() for name, p in model.named_parameters()}
    inputs = model_inputs(collate([SyntheticSet(2)[i] for i in range(2)]))
    with torch.no_grad():
        plain = model(**inputs)
        model.conv_memory_format_(torch.channels_last)
        assert all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
        assert not all(c.weight.is_contiguous() for c in convs)  # really re-laid (not only 1x1 kernels)
        nhwc = model(**inputs)
    for name, p in model.named_parameters():
        assert torch.equal(p, before[name]), name  # same values, another layout
    for name, value in plain.items():
        assert torch.allclose(nhwc[name], value, rtol=1e-4, atol=1e-4), name  # other summation order only
    model.conv_memory_format_(torch.contiguous_format)
    assert all(c.weight.is_contiguous() for c in convs)

    result = _run(tmp_path, epochs=1, refit_weights=False)  # plop-train trains in channels_last
    loaded, _ = load_checkpoint(result["best"])
    assert all(p.is_contiguous() for p in loaded.parameters())  # the export sees the default layout
