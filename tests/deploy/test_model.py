"""The PLOP network: shapes, neighbour independence, the paper preset, fx and torch.export tracing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy.model import PLOP
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError
from plop_runtime.spec import OUTPUT_NAMES, OUTPUTS, resolve_shape

TINY = PLOPConfig.preset("tiny")


@pytest.fixture(scope="module")
def model() -> PLOP:
    torch.manual_seed(0)
    return PLOP(TINY).eval()


def _expected_shape(name: str, batch: int, neighbours: int, config: PLOPConfig) -> tuple[int, ...]:
    spec = next(s for s in OUTPUTS if s.name == name)
    dims = {"batch": batch, "neighbours": neighbours}
    return tuple(dims.get(d, d) for d in resolve_shape(spec, config))


@pytest.mark.parametrize("neighbours", [0, 1, TINY.max_neighbours])
def test_output_shapes(model: PLOP, neighbours: int) -> None:
    inputs = model.example_inputs(batch=2, neighbours=neighbours)
    with torch.no_grad():
        out = model(**inputs)
    assert tuple(out) == OUTPUT_NAMES
    for name, value in out.items():
        assert tuple(value.shape) == _expected_shape(name, 2, neighbours, TINY), name
        assert torch.isfinite(value).all(), name
    assert (out["ego_sigma"] >= TINY.sigma_min).all()
    torch.testing.assert_close(out["ego_pi"].sum(-1), torch.ones(2))
    if neighbours:
        torch.testing.assert_close(out["nbr_pi"].sum(-1), torch.ones(2, neighbours))


# Neighbour rows go through the LSTM and the head as rows of one (B*N, ...) matrix product; the
# BLAS kernels block the rows differently for a different row count, so the sums round differently
# (about 1e-8 observed). The outputs are equal to float rounding, not bitwise: compared within 1e-6.
NBR_TOL = dict(atol=1e-6, rtol=1e-6)


def test_present_neighbours_ignore_absent_rows_and_order(model: PLOP) -> None:
    base = model.example_inputs(batch=2, neighbours=3, seed=1)
    base["nbr_mask"] = torch.ones(2, 3)
    g = torch.Generator().manual_seed(5)
    junk = 50 * torch.randn(2, 4, TINY.nbr_past, 2, generator=g)
    padded = dict(base, nbr_past=torch.cat([base["nbr_past"], junk], 1),
                  nbr_mask=torch.cat([base["nbr_mask"], torch.zeros(2, 4)], 1))
    perm = torch.tensor([6, 2, 4, 0, 3, 1, 5])
    shuffled = dict(padded, nbr_past=padded["nbr_past"][:, perm], nbr_mask=padded["nbr_mask"][:, perm])
    where = torch.argsort(perm)[:3]  # the rows of the three present neighbours after shuffling
    with torch.no_grad():
        ref, out_pad, out_shuf = model(**base), model(**padded), model(**shuffled)
    for name in ("nbr_coef", "nbr_sigma", "nbr_pi"):
        torch.testing.assert_close(out_pad[name][:, :3], ref[name], **NBR_TOL)
        torch.testing.assert_close(out_shuf[name][:, where], ref[name], **NBR_TOL)
    for name in ("ego_coef", "ego_sigma", "ego_pi", "seg_logits"):
        assert torch.equal(out_pad[name], ref[name]) and torch.equal(out_shuf[name], ref[name]), name


def test_absent_neighbour_track_is_ignored(model: PLOP) -> None:
    inputs = model.example_inputs(batch=1, neighbours=2, seed=2)
    inputs["nbr_mask"] = torch.tensor([[1.0, 0.0]])
    other = dict(inputs, nbr_past=inputs["nbr_past"].clone())
    other["nbr_past"][0, 1] = 1e3  # the absent row's content must not matter
    with torch.no_grad():
        a, b = model(**inputs), model(**other)
    for name in OUTPUT_NAMES:
        assert torch.equal(a[name], b[name]), name


def test_command_selects_its_head(model: PLOP) -> None:
    inputs = model.example_inputs(batch=1, neighbours=1, seed=3)
    outs = []
    with torch.no_grad():
        for c in range(TINY.num_commands):
            outs.append(model(**dict(inputs, command=torch.tensor([c])))["ego_coef"])
    assert not torch.allclose(outs[0], outs[1])
    head = model.ego_heads[2]
    with torch.no_grad():
        img = model.image_code(model.image_encoder(inputs["image"])[-1])
        coef, _, _ = head(img, model.bev_encoder(inputs["bev"]), model.ego_encoder(inputs["ego_past"]))
        coef = coef + model.motion_prior(inputs["ego_past"])[:, None]  # the motion prior
    torch.testing.assert_close(outs[2], coef)


def test_paper_preset_forward() -> None:
    cfg = PLOPConfig.preset("paper")
    net = PLOP(cfg).eval()
    # The size a reviewer checks against the README: the paper preset's parameter count.
    assert net.num_parameters() == 29_265_379
    with torch.no_grad():
        out = net(**net.example_inputs(batch=1))
    for name, value in out.items():
        assert tuple(value.shape) == _expected_shape(name, 1, cfg.max_neighbours, cfg), name
        assert torch.isfinite(value).all(), name


def test_fx_symbolic_trace(model: PLOP) -> None:
    traced = torch.fx.symbolic_trace(model)
    inputs = model.example_inputs(batch=2, neighbours=3, seed=4)
    with torch.no_grad():
        ref, out = model(**inputs), traced(**inputs)
    assert set(out) == set(OUTPUT_NAMES)
    for name in OUTPUT_NAMES:
        assert torch.equal(out[name], ref[name]), name


# torch's own LSTM assigns _flat_weights while exporting; the warning is about torch internals.
@pytest.mark.filterwarnings("ignore:The tensor attributes.*were assigned during export")
def test_torch_export_dynamic_batch_and_neighbours(model: PLOP) -> None:
    from torch.export import Dim, export

    batch = Dim("batch", min=1, max=64)
    nbr = Dim("neighbours", min=1, max=TINY.max_neighbours)
    dynamic = {"image": {0: batch}, "bev": {0: batch}, "ego_past": {0: batch}, "command": {0: batch},
               "nbr_past": {0: batch, 1: nbr}, "nbr_mask": {0: batch, 1: nbr}}
    program = export(model, (), kwargs=model.example_inputs(batch=2, neighbours=3), dynamic_shapes=dynamic)
    exported = program.module()
    for b, n in [(1, 1), (3, 5), (2, TINY.max_neighbours)]:
        inputs = model.example_inputs(batch=b, neighbours=n, seed=b + n)
        with torch.no_grad():
            ref, out = model(**inputs), exported(**inputs)
        for name in OUTPUT_NAMES:
            assert out[name].shape == ref[name].shape, name
            torch.testing.assert_close(out[name], ref[name], atol=1e-6, rtol=1e-6)


@torch.no_grad()
def _zero_heads(model: PLOP) -> None:
    """Zero every head's last layer: each mode is then the motion prior exactly."""
    for head in model.mixture_heads():
        head.out.weight.zero_()
        head.out.bias.zero_()


def test_velocity_prior_makes_zero_heads_constant_velocity() -> None:
    """With the heads' last layers zeroed, every mode is the constant-velocity extrapolation exactly."""
    cfg = PLOPConfig.preset("tiny").replace(accel_prior_steps=0)
    model = PLOP(cfg).eval()
    _zero_heads(model)
    x = model.example_inputs(2, 3)
    with torch.no_grad():
        out = model(**x)
    k = cfg.velocity_prior_steps
    v_ego = (x["ego_past"][:, -1] - x["ego_past"][:, -1 - k]) / (k * cfg.dt)  # (B, 2)
    expected = torch.zeros(2, cfg.num_modes, 2, cfg.degree)
    expected[..., -1] = v_ego[:, None, :]
    torch.testing.assert_close(out["ego_coef"], expected)
    present = x["nbr_mask"] > 0.5  # (B, N)
    v_nbr = (x["nbr_past"][:, :, -1] - x["nbr_past"][:, :, -1 - k]) / (k * cfg.dt) * present[..., None]
    torch.testing.assert_close(out["nbr_coef"][..., -1], v_nbr[:, :, None, :].expand(-1, -1, cfg.num_modes, -1))
    torch.testing.assert_close(out["nbr_coef"][..., :-1], torch.zeros_like(out["nbr_coef"][..., :-1]))


def test_acceleration_prior_makes_zero_heads_constant_acceleration() -> None:
    """accel_prior_steps = w: zeroed heads give x(t) = v t + a t^2 / 2 from the last 2 w steps of each track."""
    from plop_runtime.poly import evaluate

    cfg = PLOPConfig.preset("tiny").replace(accel_prior_steps=2)
    model = PLOP(cfg).eval()
    _zero_heads(model)
    # A track under constant acceleration: p(s) = v0 s + a s^2 / 2 for the past times s <= 0.
    s = -cfg.dt * torch.arange(cfg.ego_past - 1, -1, -1, dtype=torch.float32)  # (P,)
    v0, a = torch.tensor([8.0, -0.5]), torch.tensor([-1.5, 0.25])
    track = v0 * s[:, None] + 0.5 * a * s[:, None] ** 2  # (P, 2)
    x = model.example_inputs(1, 2)
    x["ego_past"] = track[None]
    with torch.no_grad():
        out = model(**x)
    w = cfg.accel_prior_steps
    mean_v = (track[-1] - track[-1 - w]) / (w * cfg.dt)  # the mean velocity over the last w steps
    coef = out["ego_coef"][0, 0]  # (2, D), highest power first
    torch.testing.assert_close(coef[:, -2], 0.5 * a, atol=1e-3, rtol=0)  # the acceleration is recovered
    torch.testing.assert_close(coef[:, -1], mean_v)
    torch.testing.assert_close(coef[:, :-2], torch.zeros(2, cfg.degree - 2))
    t = np.arange(1, cfg.horizon + 1) * cfg.dt
    got = evaluate(coef.double().numpy(), t)  # (2, T)
    want = mean_v.double().numpy()[:, None] * t + 0.5 * a.double().numpy()[:, None] * t ** 2
    np.testing.assert_allclose(got, want, atol=5e-3)
    # Old configs (no field) keep the constant-velocity prior.
    assert PLOPConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "accel_prior_steps"}).accel_prior_steps == 0
    with pytest.raises(ConfigError, match="accel_prior_steps must be in 0..4"):
        PLOPConfig.preset("tiny").replace(accel_prior_steps=5)


def test_prior_mode_is_the_motion_prior_exactly() -> None:
    """config.prior_mode: mode 0 of every head is the motion prior whatever the heads' weights; the other
    modes depart from it, and its sigmas and weight are still the network's."""
    cfg = PLOPConfig.preset("tiny").replace(prior_mode=True)
    torch.manual_seed(0)
    model = PLOP(cfg).eval()
    x = model.example_inputs(3, 4, seed=2)
    with torch.no_grad():
        out = model(**x)
        prior_ego = model.motion_prior(x["ego_past"])  # (B, 2, D)
        tracks = torch.where(x["nbr_mask"][:, :, None, None] > 0.5, x["nbr_past"], torch.zeros_like(x["nbr_past"]))
        prior_nbr = model.motion_prior(tracks)  # (B, N, 2, D)
    torch.testing.assert_close(out["ego_coef"][:, 0], prior_ego)
    torch.testing.assert_close(out["nbr_coef"][:, :, 0], prior_nbr)
    assert (out["ego_coef"][:, 1:] - prior_ego[:, None]).abs().amax() > 1e-3  # the others depart
    assert out["ego_pi"][:, 0].std() > 0 and out["ego_sigma"][:, 0].std() > 0
    assert not PLOPConfig.preset("tiny").prior_mode  # old configs (no field) keep every mode learned
    with pytest.raises(ConfigError, match="prior_mode must be true or false"):
        PLOPConfig.preset("tiny").replace(prior_mode=1)


def test_only_the_image_path_sees_the_image(model: PLOP) -> None:
    """PLOP.image_path (what channel pruning narrows and its fine-tuning trains) is exactly what the image
    reaches: another image changes the ego and segmentation outputs, not the neighbours'."""
    inputs = model.example_inputs(batch=2, neighbours=3)
    other = dict(inputs, image=torch.randn_like(inputs["image"]))
    with torch.no_grad():
        a, b = model(**inputs), model(**other)
    for name in ("nbr_coef", "nbr_sigma", "nbr_pi"):
        assert torch.equal(a[name], b[name])
    for name in ("ego_coef", "ego_pi", "seg_logits"):
        assert not torch.equal(a[name], b[name])
    children = {name for name, _ in model.named_children()}
    assert set(PLOP.image_path) <= children
    seen = set()
    handles = [module.register_forward_hook(lambda m, i, o, n=name: seen.add(n))
               for name in children for module in getattr(model, name).modules()]
    try:
        with torch.no_grad():
            model(**inputs)
    finally:
        for h in handles:
            h.remove()
    assert set(PLOP.image_path) <= seen  # every listed submodule runs (a stale name would not)


def test_nhwc_training_is_skipped_where_onednn_avx2_would_crash(monkeypatch):
    """oneDNN's AVX2 1 x 1 weight-gradient kernel crashes in NHWC for a strided 1 x 1 convolution over fewer than
    8 channels (measured on Zen 3): such a model keeps the default layout there, and only there."""
    from plop_runtime import cpu

    tiny_resnet = PLOP(PLOPConfig.preset("tiny").replace(image_backbone="resnet18", image_depths=(1, 1, 2, 1, 1),
                                                          image_widths=(4, 4, 8, 8, 8)))
    vgg = PLOP(PLOPConfig.preset("tiny"))
    monkeypatch.setattr(cpu, "cpu_isa", lambda flags=None: "avx2")
    assert tiny_resnet.nhwc_breaks_onednn() and not vgg.nhwc_breaks_onednn()
    tiny_resnet.conv_memory_format_(torch.channels_last)
    assert all(m.weight.is_contiguous() for m in tiny_resnet.modules() if isinstance(m, torch.nn.Conv2d))
    vgg.conv_memory_format_(torch.channels_last)
    assert any(m.weight.is_contiguous(memory_format=torch.channels_last) and not m.weight.is_contiguous()
               for m in vgg.modules() if isinstance(m, torch.nn.Conv2d))
    monkeypatch.setattr(cpu, "cpu_isa", lambda flags=None: "avx512_vnni")
    assert not tiny_resnet.nhwc_breaks_onednn()
