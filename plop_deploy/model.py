"""PLOP in PyTorch (Buhet et al., CoRL 2020), as laid out in DESIGN.md.

Encoders: an image backbone on the front camera (VGG16 as in the paper, or a ResNet-18-style or
MobileNetV2-style encoder: ``config.image_backbone``, table :data:`BACKBONES`), 3D convolutions on the 20-frame BEV stack, an LSTM on the ego
past and one LSTM shared by all neighbours. Heads: per command, a 3-FC stack on [image code, BEV
code, ego code] (4 stacks, the command input selects one); one 3-FC stack shared by all neighbours
on [BEV code, neighbour code]; a U-Net decoder over the image encoder's 5 stages for segmentation.

Each head emits, per mode k, D polynomial coefficients per axis (scaled so a unit raw output
moves the agent ``coef_scale`` metres at the horizon), T positive sigmas per axis
(softplus + ``sigma_min``) and a logit; the weights are the softmax over modes. With the
constant-velocity prior (``config.velocity_prior_steps``), each agent's current velocity, read off
its past track, is added to the linear coefficient of every mode: the heads learn the departure from
constant velocity, and the output is still a polynomial with no constant term.

The forward has no Python control flow on tensor values or on the neighbour count, so torch.fx
and torch.export trace it and the exporter can prune outputs from the traced graph.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from torch import nn

from plop_runtime import poly
from plop_runtime.config import PLOPConfig
from plop_runtime.spec import OUTPUT_NAMES


def _conv_block(cin: int, cout: int, depth: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(depth):
        layers += [nn.Conv2d(cin if i == 0 else cout, cout, 3, padding=1), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


log = logging.getLogger("plop_deploy")

class VGGEncoder(nn.Module):
    """VGG16 feature stages; returns the 5 pooled stage outputs (finest first)."""

    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        widths = (3,) + tuple(cfg.image_widths)
        self.stages = nn.ModuleList(_conv_block(widths[i], widths[i + 1], cfg.image_depths[i]) for i in range(5))
        self.pool = nn.MaxPool2d(2, 2)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for stage in self.stages:
            x = self.pool(stage(x))  # (B, C_i, H / 2^i, W / 2^i)
            feats.append(x)
        return feats


class ConvBN(nn.Sequential):
    """Convolution (no bias), batch norm, then ReLU / ReLU6 / nothing: [0] conv, [1] bn, [2] activation."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1, act: str | None = "relu") -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
                                   nn.BatchNorm2d(cout)]
        if act is not None:
            layers.append(nn.ReLU6(inplace=True) if act == "relu6" else nn.ReLU(inplace=True))
        super().__init__(*layers)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convolutions and a shortcut (1x1 projection where the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = ConvBN(cin, cout, 3, stride)
        self.conv2 = ConvBN(cout, cout, 3, act=None)
        self.shortcut = ConvBN(cin, cout, 1, stride, act=None) if stride != 1 or cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.shortcut is None else self.shortcut(x)
        return F.relu(self.conv2(self.conv1(x)) + skip)


class _StridedStages(nn.Module):
    """An encoder whose ``stages`` each halve the size themselves (stride-2 convolutions, ceil)."""

    stages: nn.ModuleList

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for stage in self.stages:
            x = stage(x)  # (B, C_i, ceil(H / 2^i), ceil(W / 2^i))
            feats.append(x)
        return feats


class ResNetEncoder(_StridedStages):
    """ResNet-18-style encoder: stage 0 a stride-2 3x3 stem (depth 0 convolutions), stages 1-4 basic
    blocks whose first block halves the size (a strided block with a projection, not a max-pool, so
    no identity shortcut crosses a stage boundary). Returns the 5 stage outputs (finest first)."""

    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        w, d = cfg.image_widths, cfg.image_depths
        stem = [ConvBN(3 if i == 0 else w[0], w[0], 3, 2 if i == 0 else 1) for i in range(d[0])]
        stages: list[nn.Module] = [nn.Sequential(*stem)]
        for i in range(1, 5):
            stages.append(nn.Sequential(*(BasicBlock(w[i - 1] if j == 0 else w[i], w[i], 2 if j == 0 else 1)
                                          for j in range(d[i]))))
        self.stages = nn.ModuleList(stages)


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expansion, 3x3 depthwise (the stride), linear 1x1 projection; identity
    shortcut where the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = cin * expansion
        self.expand = ConvBN(cin, hidden, 1, act="relu6")
        self.depthwise = ConvBN(hidden, hidden, 3, stride, groups=hidden, act="relu6")
        self.project = ConvBN(hidden, cout, 1, act=None)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.project(self.depthwise(self.expand(x)))
        return x + y if self.residual else y


class MobileNetV2Encoder(_StridedStages):
    """MobileNetV2 / EfficientNet-lite-style encoder (ReLU6, no squeeze-excitation): stage 0 a stride-2
    3x3 stem then depth 0 - 1 inverted residual blocks, stages 1-4 inverted residual blocks whose first
    halves the size. Returns the 5 stage outputs (finest first)."""

    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        w, d, e = cfg.image_widths, cfg.image_depths, cfg.image_expansion
        stages: list[nn.Module] = [nn.Sequential(ConvBN(3, w[0], 3, 2, act="relu6"),
                                                 *(InvertedResidual(w[0], w[0], 1, e) for _ in range(d[0] - 1)))]
        for i in range(1, 5):
            stages.append(nn.Sequential(*(InvertedResidual(w[i - 1] if j == 0 else w[i], w[i], 2 if j == 0 else 1, e)
                                          for j in range(d[i]))))
        self.stages = nn.ModuleList(stages)


# The image encoders by config.image_backbone (plop_runtime.config.IMAGE_BACKBONES names the same
# keys with their stage-size rule). Each maps (B, 3, H, W) to 5 stage outputs, finest first, of
# config.image_widths channels and config.image_stage_sizes.
BACKBONES: dict[str, type[nn.Module]] = {"vgg16": VGGEncoder, "resnet18": ResNetEncoder,
                                         "mobilenetv2": MobileNetV2Encoder}


class ImageCode(nn.Module):
    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        h, w = cfg.image_stage_sizes[-1]
        self.reduce = nn.Conv2d(cfg.image_widths[-1], cfg.image_code_channels, 1)
        self.fc = nn.Linear(cfg.image_code_channels * h * w, cfg.image_code)

    def forward(self, top: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.reduce(top))  # (B, c, h, w)
        return F.relu(self.fc(x.flatten(1)))  # (B, image_code)


class BEVEncoder(nn.Module):
    """3D convolutions over (C, F, X, Y), then an FC code.

    Each block first halves time and space with a strided 3x3x3 convolution, then refines with a
    3x3x3 convolution at the reduced size: the full-resolution grid (20 x 121 x 21) is touched by
    one convolution only, which keeps the encoder cheap to train on a CPU.
    """

    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = cfg.bev_shape[0]
        f, x, y = cfg.bev_shape[1:]
        for cout in cfg.bev_widths:
            layers += [nn.Conv3d(cin, cout, 3, stride=2, padding=1), nn.ReLU(inplace=True),
                       nn.Conv3d(cout, cout, 3, stride=1, padding=1), nn.ReLU(inplace=True)]
            cin = cout
            f, x, y = (f + 1) // 2, (x + 1) // 2, (y + 1) // 2
        layers += [nn.Conv3d(cin, cfg.bev_code_channels, 1), nn.ReLU(inplace=True)]
        self.convs = nn.Sequential(*layers)
        self.fc = nn.Linear(cfg.bev_code_channels * f * x * y, cfg.bev_code)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = self.convs(bev)  # (B, c, f, x, y)
        return F.relu(self.fc(x.flatten(1)))  # (B, bev_code)


class TrackEncoder(nn.Module):
    """LSTM over a track of positions; the code is the last hidden state."""

    def __init__(self, hidden: int, scale: float) -> None:
        super().__init__()
        self.lstm = nn.LSTM(2, hidden, batch_first=True)
        self.scale = scale

    def forward(self, track: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(track / self.scale)  # (B, P, H)
        return out[:, -1]  # (B, H)


class MixtureHead(nn.Module):
    """3 FC layers to K modes of polynomial means, per-step sigmas and weights.

    The first layer takes the concatenation of its input codes; it is stored as one Linear per
    input so a code shared by many agents (the BEV code for the neighbours) is projected once and
    broadcast, which is the same function as the FC on the concatenation.
    """

    def __init__(self, in_dims: tuple[int, ...], hidden: tuple[int, int], cfg: PLOPConfig) -> None:
        super().__init__()
        self.first = nn.ModuleList(nn.Linear(d, hidden[0], bias=(i == 0)) for i, d in enumerate(in_dims))
        self.second = nn.Linear(hidden[0], hidden[1])
        k, t, d = cfg.num_modes, cfg.horizon, cfg.degree
        self.out = nn.Linear(hidden[1], k * (2 * d + 2 * t + 1))
        self.k, self.t, self.d = k, t, d
        self.sigma_min = cfg.sigma_min
        # coef_j = raw_j * scale / H^p_j (plop_runtime.poly.coef_gain): a unit raw coefficient moves
        # `coef_scale` m at the horizon.
        gain = poly.coef_gain(d, cfg.horizon * cfg.dt, cfg.coef_scale)  # (D,) float64
        self.register_buffer("coef_gain", torch.from_numpy(gain).float(), persistent=False)
        # config.prior_mode: mode 0 departs from the motion prior by nothing.
        departs = torch.ones(k, 1, 1)
        if cfg.prior_mode:
            departs[0] = 0.0
        self.register_buffer("departs", departs, persistent=False)

    @property
    def logit_rows(self) -> slice:
        """Rows of ``out`` (its weight and bias) that produce the mixture logits (the last K)."""
        return slice(self.k * (2 * self.d + 2 * self.t), None)

    def forward(self, *codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Codes -> (coef (..., K, 2, D), sigma (..., K, 2, T), mixture logits (..., K))."""
        h = self.first[0](codes[0])
        for layer, code in zip(self.first[1:], codes[1:]):
            h = h + layer(code)
        h = F.relu(h)  # (..., H0)
        h = F.relu(self.second(h))  # (..., H1)
        raw = self.out(h)  # (..., K*(2D+2T+1))
        lead = raw.shape[:-1]
        k, d, t = self.k, self.d, self.t
        coef_raw, sigma_raw, logits = torch.split(raw, [k * 2 * d, k * 2 * t, k], dim=-1)
        coef = coef_raw.unflatten(-1, (k, 2, d)) * self.coef_gain * self.departs  # (..., K, 2, D)
        sigma = F.softplus(sigma_raw.unflatten(-1, (k, 2, t))) + self.sigma_min  # (..., K, 2, T)
        del lead
        return coef, sigma, logits


class SituationHeads(nn.Module):
    """Training-only heads on the sensor codes (config.aux_heads): the light ahead from the image code
    (logits over :data:`AUX_LIGHT_CLASSES`, then its distance) and the leader from the BEV code (a
    presence logit, then its gap, speed and acceleration). Each code is made to carry what only its
    sensor shows; the trajectory heads read the same codes. Not part of any exported graph."""

    def __init__(self, cfg: PLOPConfig, hidden: int = 64) -> None:
        super().__init__()
        self.light = nn.Sequential(nn.Linear(cfg.image_code, hidden), nn.ReLU(inplace=True),
                                   nn.Linear(hidden, len(AUX_LIGHT_CLASSES) + 1))
        self.lead = nn.Sequential(nn.Linear(cfg.bev_code, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 4))

    def forward(self, img_code: torch.Tensor, bev_code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> aux_light (B, 5) [4 logits, distance / 20 m], aux_lead (B, 4) [presence logit, gap / 20 m,
        speed / 10 m/s, acceleration / 2 m/s^2]."""
        return self.light(img_code), self.lead(bev_code)


# The light-ahead classes of the situation heads, the samples' light_state codes (plop_deploy.data.synth).
AUX_LIGHT_CLASSES = ("none", "green", "yellow", "red")


class SegDecoder(nn.Module):
    """U-Net decoder: from the coarsest image-encoder stage up to the input size, with a skip per stage."""

    def __init__(self, cfg: PLOPConfig) -> None:
        super().__init__()
        enc = tuple(cfg.image_widths)  # finest .. coarsest
        sizes = cfg.image_stage_sizes
        self.sizes = tuple(reversed(sizes[:-1])) + (cfg.image_size,)  # target size of each up step
        blocks = []
        cin = enc[-1]
        skips = tuple(reversed(enc[:-1])) + (0,)
        for cout, skip in zip(cfg.seg_widths, skips):
            blocks.append(nn.Sequential(nn.Conv2d(cin + skip, cout, 3, padding=1), nn.ReLU(inplace=True),
                                        nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU(inplace=True)))
            cin = cout
        self.blocks = nn.ModuleList(blocks)
        self.classify = nn.Conv2d(cin, cfg.num_seg_classes, 1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = feats[-1]
        skips = list(reversed(feats[:-1]))
        for i, block in enumerate(self.blocks):
            x = F.interpolate(x, size=self.sizes[i], mode="bilinear", align_corners=False)
            if i < len(skips):
                x = torch.cat([x, skips[i]], dim=1)
            x = block(x)
        return self.classify(x)  # (B, classes, H, W)


class PLOP(nn.Module):
    """The full network. ``forward`` returns a dict keyed by ``plop_runtime.spec.OUTPUT_NAMES``.

    Inputs (see plop_runtime.spec.INPUTS):
        image (B, 3, H, W) float32 normalised RGB
        bev (B, 5, F, X, Y) float32
        ego_past (B, P, 2) float32, ego frame, last row the current position (0, 0)
        command (B,) int64 index into config.commands
        nbr_past (B, N, Pn, 2) float32 ego frame; N may be 0..max_neighbours
        nbr_mask (B, N) float32, 1 present / 0 absent
    Outputs:
        ego_coef (B, K, 2, D), ego_sigma (B, K, 2, T), ego_pi (B, K)
        nbr_coef (B, N, K, 2, D), nbr_sigma (B, N, K, 2, T), nbr_pi (B, N, K)
        seg_logits (B, classes, H, W)
    Absent neighbours get finite outputs computed from a zero track; callers ignore them.
    """

    output_names = OUTPUT_NAMES
    # The submodules that read the camera image, directly or through its code (image encoder -> image
    # code -> ego heads; encoder -> segmentation decoder). The BEV encoder, the track encoders and the
    # neighbour head never see it: channel pruning (plop_deploy.compress.channels) narrows only this path.
    image_path = ("image_encoder", "image_code", "ego_heads", "seg_decoder")

    def __init__(self, config: PLOPConfig) -> None:
        super().__init__()
        self.config = config
        cfg = config
        self.image_encoder = BACKBONES[cfg.image_backbone](cfg)
        self.image_code = ImageCode(cfg)
        self.bev_encoder = BEVEncoder(cfg)
        self.ego_encoder = TrackEncoder(cfg.ego_hidden, cfg.track_scale)
        self.nbr_encoder = TrackEncoder(cfg.nbr_hidden, cfg.track_scale)
        self.ego_heads = nn.ModuleList(MixtureHead((cfg.image_code, cfg.bev_code, cfg.ego_hidden), cfg.ego_fc, cfg)
                                       for _ in cfg.commands)
        self.nbr_head = MixtureHead((cfg.nbr_hidden, cfg.bev_code), cfg.nbr_fc, cfg)
        self.seg_decoder = SegDecoder(cfg)
        self.situation = SituationHeads(cfg) if cfg.aux_heads else None
        self.emit_aux = False  # training sets it (with config.aux_heads) to get aux_light / aux_lead
        self.register_buffer("command_ids", torch.arange(cfg.num_commands), persistent=False)
        # Adds a velocity to the linear (last) coefficient: v * e_lin, e_lin = (0, ..., 0, 1).
        e_lin = torch.zeros(cfg.degree)
        e_lin[-1] = 1.0
        self.register_buffer("e_lin", e_lin, persistent=False)
        # Training sets this to also get log-softmax weights (ego_log_pi, nbr_log_pi) for the loss;
        # off, forward returns exactly OUTPUT_NAMES, the exported contract.
        self.emit_log_pi = False
        self.prior_steps = cfg.velocity_prior_steps
        self.prior_span_s = cfg.cv_steps * cfg.dt
        self.accel_steps = cfg.accel_prior_steps
        e_quad = torch.zeros(cfg.degree)
        if cfg.degree >= 2:
            e_quad[-2] = 1.0
        self.register_buffer("e_quad", e_quad, persistent=False)
        init_convolutions(self)
        # Training may run the convolutional encoders and the segmentation decoder under CPU autocast
        # (torch.bfloat16: AMX / AVX-512 BF16 kernels, plop_deploy.train --precision); the track
        # encoders, the heads and the motion prior stay float32, and so does every output. None (the
        # default, and always for export and evaluation) is the plain float32 graph.
        self.encoder_dtype: torch.dtype | None = None

    def velocity(self, track: torch.Tensor) -> torch.Tensor:
        """Mean velocity over the last ``velocity_prior_steps`` steps: track (..., P, 2) -> (..., 2) m/s."""
        k = self.prior_steps
        return (track[..., -1, :] - track[..., -1 - k, :]) / self.prior_span_s

    @property
    def has_prior(self) -> bool:
        return bool(self.prior_steps or self.accel_steps)

    def motion_prior(self, track: torch.Tensor) -> torch.Tensor:
        """Coefficients the prior adds to every mode: track (..., P, 2) -> (..., 2, D).

        Constant acceleration (``accel_prior_steps`` w > 0): v t + a t^2 / 2 with v the mean
        velocity over the last w steps and a its change from the w steps before, over w dt.
        Otherwise constant velocity (:meth:`velocity`).
        """
        if self.accel_steps:
            w = self.accel_steps
            span = w * self.config.dt
            recent = track[..., -1, :] - track[..., -1 - w, :]  # (..., 2)
            before = track[..., -1 - w, :] - track[..., -1 - 2 * w, :]  # (..., 2)
            accel = (recent - before) / (span * span)  # (..., 2) m/s^2
            return (recent / span)[..., None] * self.e_lin + (0.5 * accel)[..., None] * self.e_quad
        return self.velocity(track)[..., None] * self.e_lin

    def forward(self, image: torch.Tensor, bev: torch.Tensor, ego_past: torch.Tensor, command: torch.Tensor,
                nbr_past: torch.Tensor, nbr_mask: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.encoder_dtype is None:
            feats = self.image_encoder(image)  # 5 x (B, C_i, H_i, W_i)
            bev_code = self.bev_encoder(bev)  # (B, Cb)
        else:
            with torch.autocast("cpu", dtype=self.encoder_dtype):
                feats = self.image_encoder(image)
                bev_code = self.bev_encoder(bev)
            feats, bev_code = [f.float() for f in feats], bev_code.float()
        img_code = self.image_code(feats[-1])  # (B, Ci)
        ego_code = self.ego_encoder(ego_past)  # (B, He)

        # Every command's stack runs; a one-hot selects the commanded one (no data-dependent branch).
        per_cmd = [head(img_code, bev_code, ego_code) for head in self.ego_heads]
        coef_all = torch.stack([c for c, _, _ in per_cmd], dim=1)  # (B, 4, K, 2, D)
        sigma_all = torch.stack([s for _, s, _ in per_cmd], dim=1)  # (B, 4, K, 2, T)
        logits_all = torch.stack([p for _, _, p in per_cmd], dim=1)  # (B, 4, K)
        onehot = (command[:, None] == self.command_ids[None, :]).to(coef_all.dtype)  # (B, 4)
        ego_coef = torch.einsum("bc,bckad->bkad", onehot, coef_all)  # (B, K, 2, D)
        if self.has_prior:
            ego_coef = ego_coef + self.motion_prior(ego_past)[:, None]  # (B, K, 2, D)
        ego_sigma = torch.einsum("bc,bckat->bkat", onehot, sigma_all)  # (B, K, 2, T)
        ego_logits = torch.einsum("bc,bck->bk", onehot, logits_all)  # (B, K)

        present = nbr_mask[:, :, None, None] > 0.5  # (B, N, 1, 1)
        tracks = torch.where(present, nbr_past, torch.zeros_like(nbr_past))  # (B, N, Pn, 2)
        nbr_code = self.nbr_encoder(tracks.flatten(0, 1)).unflatten(0, tracks.shape[:2])  # (B, N, Hn)
        nbr_coef, nbr_sigma, nbr_logits = self.nbr_head(nbr_code, bev_code[:, None, :])  # (B, N, K, ...)
        if self.has_prior:
            nbr_coef = nbr_coef + self.motion_prior(tracks)[:, :, None]  # (B, N, K, 2, D)

        if self.encoder_dtype is None:
            seg_logits = self.seg_decoder(feats)  # (B, classes, H, W)
        else:
            with torch.autocast("cpu", dtype=self.encoder_dtype):
                seg_logits = self.seg_decoder(feats).float()
        out = {"ego_coef": ego_coef, "ego_sigma": ego_sigma, "ego_pi": torch.softmax(ego_logits, dim=-1),
               "nbr_coef": nbr_coef, "nbr_sigma": nbr_sigma, "nbr_pi": torch.softmax(nbr_logits, dim=-1),
               "seg_logits": seg_logits}
        if self.emit_log_pi:
            out["ego_log_pi"] = torch.log_softmax(ego_logits, dim=-1)  # (B, K)
            out["nbr_log_pi"] = torch.log_softmax(nbr_logits, dim=-1)  # (B, N, K)
        if self.emit_aux and self.situation is not None:
            out["aux_light"], out["aux_lead"] = self.situation(img_code, bev_code)  # (B, 5), (B, 4)
        return out

    def example_inputs(self, batch: int = 1, neighbours: int | None = None, seed: int = 0) -> dict[str, torch.Tensor]:
        """Random inputs of the right shapes (for tracing and tests; real data for anything else)."""
        return example_inputs(self.config, batch=batch, neighbours=neighbours, seed=seed)

    def mixture_heads(self) -> list[MixtureHead]:
        """Every trajectory head (the ego's, one per command, and the neighbours')."""
        return [*self.ego_heads, self.nbr_head]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @torch.no_grad()
    def conv_memory_format_(self, memory_format: torch.memory_format) -> "PLOP":
        """Lay every 2-D convolution weight out in ``memory_format``, in place; the values do not change.

        torch.channels_last for training: oneDNN then runs the 2-D convolutions (forward and
        backward) in NHWC without reordering the activations per call, measured 1.3-1.8x faster per
        training step on 2 CPU cores (edge and small presets, fp32 and bf16; train.py). The 3-D BEV
        convolutions measured no faster and are left as they are. torch.contiguous_format restores
        the default layout; checkpoints load into the default layout either way.
        """
        if memory_format == torch.channels_last and self.nhwc_breaks_onednn():
            log.warning("training this model's 2-D convolutions in the default layout, not NHWC: it has a 1 x 1 "
                        "strided convolution over fewer than 8 channels, whose NHWC weight gradient crashes "
                        "oneDNN's AVX2 kernel (jit_avx2_1x1_convolution_bwd_weights) on this CPU")
            return self
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                module.weight.data = module.weight.data.contiguous(memory_format=memory_format)
        return self

    def nhwc_breaks_onednn(self) -> bool:
        """True where NHWC training would crash: on an x86 CPU without AVX-512 (ISA class avx2 / avx2_vnni, the
        oneDNN cap included), oneDNN's ``jit_avx2_1x1_convolution_bwd_weights`` reads out of bounds for a 1 x 1
        convolution with stride 2 over fewer than 8 input channels in NHWC (segmentation fault on one thread,
        a spinning hang on two: measured on an AMD EPYC Zen 3 with torch 2.13.0, e.g. 2 -> 4 channels at
        6 x 22; 16 -> 32 and up run). Only tiny widths have such a layer (the ResNet / MobileNet downsample
        convolutions of test configurations); VGG16 and the presets do not."""
        from plop_runtime.cpu import cpu_isa

        if cpu_isa() not in ("avx2", "avx2_vnni"):
            return False
        return any(isinstance(m, nn.Conv2d) and m.kernel_size == (1, 1) and m.stride != (1, 1) and m.in_channels < 8
                   for m in self.modules())


@torch.no_grad()
def init_convolutions(module: nn.Module) -> nn.Module:
    """Kaiming-normal (fan-out, ReLU) weights and zero biases for every 2-D and 3-D convolution, in place.

    PyTorch's default (Kaiming-uniform with a = sqrt(5), i.e. a weight variance of 1 / (3 fan-in)) shrinks
    the signal by about 1/3 per ReLU layer in the BN-free VGG and 3-D BEV encoders: at the small preset
    the untrained image code varied across inputs by 1e-5 of its magnitude (the paper VGG16 by 4e-5), the
    BEV code by 3e-3, and training never recovered the camera path (issue 24). With this init (the one
    torchvision gives VGG for the same reason) the same untrained codes vary by 36 % and 74 %. Batch-norm
    layers keep their unit / zero init; fully connected layers keep PyTorch's default.
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    return module


def example_inputs(cfg: PLOPConfig, batch: int = 1, neighbours: int | None = None,
                   seed: int = 0) -> dict[str, torch.Tensor]:
    """Random inputs for a model of config ``cfg`` (no model needed: the pruned graphs use it too)."""
    n = cfg.max_neighbours if neighbours is None else neighbours
    g = torch.Generator().manual_seed(seed)
    return {
        "image": torch.randn(batch, 3, cfg.image_height, cfg.image_width, generator=g),
        "bev": torch.rand(batch, *cfg.bev_shape, generator=g),
        "ego_past": torch.cumsum(torch.randn(batch, cfg.ego_past, 2, generator=g), 1),
        "command": torch.randint(0, cfg.num_commands, (batch,), generator=g),
        "nbr_past": 10 * torch.randn(batch, n, cfg.nbr_past, 2, generator=g),
        "nbr_mask": (torch.rand(batch, n, generator=g) > 0.3).float(),
    }
