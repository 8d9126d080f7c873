"""The model configuration: one frozen, versioned dataclass shared by training, export and runtime.

It lives in the runtime because the runtime must rebuild the exact preprocessing geometry from a
bundle's manifest without torch. ``plop_deploy`` re-exports it as ``PLOPConfig``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError, ConfigFileError
from .files import read_text

MAX_CONFIG_BYTES = 1024 * 1024

CONFIG_VERSION = 2
# Version 1 named the image encoder's stage widths and depths after VGG; from_dict reads those names.
LEGACY_FIELDS = {"vgg_widths": "image_widths", "vgg_depths": "image_depths"}

COMMANDS = ("follow", "left", "straight", "right")
SEG_CLASSES = ("void", "vehicle", "pedestrian", "traffic_sign", "lane_marking", "road", "sidewalk")
AGENT_CLASSES = ("two_wheeler", "car", "truck")
AGENT_STATES = ("parked", "stopped", "dynamic")
BEV_CHANNELS = ("mean_dx", "mean_dy", "state", "class", "lidar_count")
# Image encoders (plop_deploy.model.BACKBONES builds them). Each returns 5 stage outputs, finest
# first; the value is how a stage halves the spatial size: VGG max-pools (floor), the others use
# stride-2 convolutions with padding 1 (ceil).
IMAGE_BACKBONES = {"vgg16": "floor", "resnet18": "ceil", "mobilenetv2": "ceil"}


@dataclass(frozen=True)
class PLOPConfig:
    """Everything that fixes the PLOP graph and the preprocessing around it.

    Geometry follows the paper: ego frame at the current time, x forward, y to the left, metres,
    10 Hz. Widths are free: presets below. Times: the past of length P covers
    t = -(P-1)*dt .. 0 (the last row is the current position); the future covers t = dt .. T*dt.
    """

    name: str = "custom"
    version: int = CONFIG_VERSION
    # Trajectory head geometry.
    num_modes: int = 12  # K
    horizon: int = 40  # T future steps
    dt: float = 0.1  # s
    degree: int = 4  # polynomial degree, no constant term
    ego_past: int = 20  # steps (2 s)
    nbr_past: int = 10  # steps (1 s)
    max_neighbours: int = 10  # N
    commands: tuple[str, ...] = COMMANDS
    seg_classes: tuple[str, ...] = SEG_CLASSES
    # Bird's-eye view: 20 stacked frames of 121 x 21 one-metre cells, 5 channels.
    bev_frames: int = 20
    bev_x_range: tuple[float, float] = (-60.5, 60.5)
    bev_y_range: tuple[float, float] = (-10.5, 10.5)
    bev_cell: float = 1.0
    bev_capture_margin: tuple[float, float] = (30.0, 10.0)  # m kept around the grid for past frames
    lidar_ground_z: float = 0.25  # m above the road in the ego frame; lower points are ground
    # Camera.
    image_height: int = 224
    image_width: int = 400
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # RGB, on 0..1 values
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    # How a camera frame is shrunk to (image_height, image_width) (plop_runtime.image.resize_image):
    # "area" pixel-area averaging; "linear" bilinear for the last < 2x (whole-number shrink steps
    # are still area-averaged), about 7x cheaper at 640x360 -> 400x224. Samples and bundles record it.
    image_resize: str = "area"
    # Image encoder: one of IMAGE_BACKBONES, 5 stages (finest first), each with a width (output
    # channels) and a depth: VGG convolutions per stage; ResNet basic blocks per stage (stage 0: the
    # stem convolutions); MobileNetV2 inverted residual blocks per stage (stage 0: the stem
    # convolution, then depth - 1 blocks), whose hidden width is image_expansion x the block's input.
    image_backbone: str = "vgg16"
    image_widths: tuple[int, ...] = (64, 128, 256, 512, 512)
    image_depths: tuple[int, ...] = (2, 2, 3, 3, 3)
    image_expansion: int = 6
    # Widths.
    image_code: int = 512
    image_code_channels: int = 32  # 1x1 reduction before the image code FC
    bev_widths: tuple[int, ...] = (32, 64, 128)
    bev_code: int = 512
    bev_code_channels: int = 32
    ego_hidden: int = 64  # ego LSTM
    nbr_hidden: int = 64  # neighbour LSTM (shared)
    ego_fc: tuple[int, int] = (512, 512)  # hidden sizes of each ego 3-FC stack
    nbr_fc: tuple[int, int] = (256, 256)
    seg_widths: tuple[int, ...] = (256, 128, 64, 32, 32)  # decoder, coarse to fine
    # Output parameterisation.
    sigma_min: float = 0.03  # m, floor on every sigma
    coef_scale: float = 10.0  # m reached at the horizon by a unit raw coefficient
    track_scale: float = 10.0  # m, tracks are divided by it before the LSTMs
    # Constant-velocity prior: each agent's mean polynomial gets v0 * t added, v0 the mean velocity
    # over the last `velocity_prior_steps` steps of its past track (0 disables). The heads then learn
    # departures from constant velocity; the output is still a degree-D polynomial with no constant.
    velocity_prior_steps: int = 5
    # Constant-acceleration prior (0: off, the velocity prior above applies): with w > 0 the linear
    # coefficient gets v = (p[-1] - p[-1-w]) / (w dt) and the t^2 coefficient a / 2, a the change of
    # that velocity over the previous w steps / (w dt); the heads then learn departures from constant
    # acceleration. Measured on the main job's data: CA with w = 2 is 0.42x the CV baseline's ADE
    # for the ego vehicle, 0.38x for neighbours (test split); see README, accuracy.
    accel_prior_steps: int = 0
    # The prior as a mode of its own: mode 0 of every head has no departure (its mean is the motion prior
    # exactly; its sigmas and weight are learned), so the mixture always holds the physics baseline and the
    # weights can follow it where it is right (issue 24). False: every mode learns a departure.
    prior_mode: bool = False
    # Training-only situation heads (issue 24): the light ahead read off the image code, the leader off the
    # BEV code, supervised by the simulator's truth (LossConfig.aux_weight), so each sensor's code carries
    # what only that sensor shows. Never exported (not a graph output); False: the network has none.
    aux_heads: bool = False
    # Loss.
    alpha_y: float = 3.0
    seg_weight: float = 1.0
    # How a missing past step of a track is filled (the health report flags it).
    gap_fill: str = "linear"  # "linear" interpolation inside, hold the ends

    def __post_init__(self) -> None:
        def need(cond: bool, what: str) -> None:
            if not cond:
                raise ConfigError(f"PLOPConfig {self.name!r}: {what}")

        need(self.version <= CONFIG_VERSION, f"version {self.version} is newer than {CONFIG_VERSION}; upgrade plop-deploy")
        need(self.num_modes >= 1, f"num_modes must be >= 1, got {self.num_modes}")
        need(self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}")
        need(self.dt > 0, f"dt must be > 0, got {self.dt}")
        need(self.degree >= 1, f"degree must be >= 1, got {self.degree}")
        need(self.ego_past >= 2 and self.nbr_past >= 2, "ego_past and nbr_past must be >= 2")
        need(self.max_neighbours >= 1, f"max_neighbours must be >= 1, got {self.max_neighbours}")
        need(len(self.commands) >= 1 and len(set(self.commands)) == len(self.commands), "commands must be unique and non-empty")
        need(len(self.seg_classes) >= 2, "need at least two segmentation classes")
        need(self.bev_frames >= 1, "bev_frames must be >= 1")
        need(self.bev_x_range[1] > self.bev_x_range[0] and self.bev_y_range[1] > self.bev_y_range[0], "empty BEV range")
        need(self.bev_cell > 0, "bev_cell must be > 0")
        need(self.image_backbone in IMAGE_BACKBONES,
             f"image_backbone must be one of {sorted(IMAGE_BACKBONES)}, got {self.image_backbone!r}")
        need(len(self.image_widths) == 5 and len(self.image_depths) == 5,
             "the image encoder has 5 stages: image_widths and image_depths need 5 entries")
        need(all(d >= 1 for d in self.image_depths), f"image_depths must be >= 1, got {self.image_depths}")
        need(self.image_expansion >= 1, f"image_expansion must be >= 1, got {self.image_expansion}")
        need(len(self.seg_widths) == 5, "seg_widths needs 5 entries (one per decoder stage)")
        need(self.image_height >= 32 and self.image_width >= 32, "image must be at least 32x32 (5 poolings)")
        need(len(self.image_mean) == 3 and len(self.image_std) == 3 and min(self.image_std) > 0, "image_mean/std need 3 values, std > 0")
        need(self.sigma_min > 0, "sigma_min must be > 0")
        need(0 <= self.velocity_prior_steps < min(self.ego_past, self.nbr_past),
             f"velocity_prior_steps must be in 0..{min(self.ego_past, self.nbr_past) - 1}, got {self.velocity_prior_steps}")
        need(self.accel_prior_steps >= 0 and 2 * self.accel_prior_steps < min(self.ego_past, self.nbr_past),
             f"accel_prior_steps must be in 0..{(min(self.ego_past, self.nbr_past) - 1) // 2} (two windows of the "
             f"shorter past track), got {self.accel_prior_steps}")
        need(self.accel_prior_steps == 0 or self.degree >= 2,
             "accel_prior_steps needs a polynomial degree >= 2 (accel_prior_steps=0: the constant-velocity prior)")
        need(isinstance(self.prior_mode, bool), f"prior_mode must be true or false, got {self.prior_mode!r}")
        need(isinstance(self.aux_heads, bool), f"aux_heads must be true or false, got {self.aux_heads!r}")
        need(self.gap_fill in ("linear", "hold"), f"gap_fill must be 'linear' or 'hold', got {self.gap_fill!r}")
        need(self.image_resize in ("area", "linear"), f"image_resize must be 'area' or 'linear', got {self.image_resize!r}")
        need(all(w >= 1 for w in self.image_widths + self.bev_widths + self.seg_widths), "widths must be >= 1")

    # Derived geometry.
    @property
    def bev_size(self) -> tuple[int, int]:
        """(X cells, Y cells), e.g. (121, 21)."""
        nx = int(round((self.bev_x_range[1] - self.bev_x_range[0]) / self.bev_cell))
        ny = int(round((self.bev_y_range[1] - self.bev_y_range[0]) / self.bev_cell))
        return nx, ny

    @property
    def bev_shape(self) -> tuple[int, int, int, int]:
        """Model BEV input without batch: (C=5, F=20, X=121, Y=21)."""
        nx, ny = self.bev_size
        return (len(BEV_CHANNELS), self.bev_frames, nx, ny)

    @property
    def cv_steps(self) -> int:
        """Steps of the one velocity rule: the model's prior and the constant-velocity baseline both use
        (past[-1] - past[-1 - n]) / (n dt) with this n (the last step when the prior is disabled)."""
        return max(self.velocity_prior_steps, 1)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.image_height, self.image_width

    @property
    def num_commands(self) -> int:
        return len(self.commands)

    @property
    def num_seg_classes(self) -> int:
        return len(self.seg_classes)

    @property
    def image_stage_sizes(self) -> tuple[tuple[int, int], ...]:
        """Spatial size (h, w) of each of the 5 image-encoder stage outputs, finest first (H/2 .. H/32)."""
        ceil = IMAGE_BACKBONES[self.image_backbone] == "ceil"
        h, w = self.image_height, self.image_width
        sizes = []
        for _ in range(5):
            h, w = ((h + 1) // 2, (w + 1) // 2) if ceil else (h // 2, w // 2)
            sizes.append((h, w))
        return tuple(sizes)

    def command_index(self, command: str) -> int:
        from .errors import CommandError

        try:
            return self.commands.index(command)
        except ValueError:
            raise CommandError(f"unknown command {command!r}; expected one of {list(self.commands)}") from None

    # Serialisation.
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PLOPConfig":
        if not isinstance(data, dict):
            raise ConfigError(f"a config must be a JSON object, got {type(data).__name__}")
        known = {f.name: f for f in dataclasses.fields(cls)}
        both = [k for k in LEGACY_FIELDS if k in data and LEGACY_FIELDS[k] in data]
        if both:
            raise ConfigError(f"config has both {both[0]!r} (version 1) and {LEGACY_FIELDS[both[0]]!r}; keep one")
        data = {LEGACY_FIELDS.get(k, k): v for k, v in data.items()}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"unknown config fields {unknown}; this plop-deploy knows {sorted(known)}")
        kwargs = {}
        for key, value in data.items():
            kwargs[key] = tuple(value) if isinstance(value, list) else value
        try:
            return cls(**kwargs)
        except TypeError as exc:
            # A value of the wrong type (a string where a number goes) fails inside the checks of
            # __post_init__ as a bare TypeError; callers catch ConfigError (checkpoints, bundles).
            raise ConfigError(f"config has a value of the wrong type: {exc}") from None

    @classmethod
    def from_json(cls, text: str) -> "PLOPConfig":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"config is not valid JSON: {exc}") from None
        return cls.from_dict(data)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "PLOPConfig":
        """A config JSON file, opened without blocking (ConfigFileError for a FIFO, device or folder)."""
        return cls.from_json(read_text(path, "config file", ConfigFileError, ConfigError, limit=MAX_CONFIG_BYTES))

    @classmethod
    def preset(cls, name: str) -> "PLOPConfig":
        try:
            return PRESETS[name]
        except KeyError:
            raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None

    def replace(self, **changes: Any) -> "PLOPConfig":
        return dataclasses.replace(self, **changes)


# Every preset uses the constant-acceleration prior (accel_prior_steps = 2, issue 10: measured on the
# main job's data; a config saved without the field keeps the constant-velocity prior).
PRESETS: dict[str, PLOPConfig] = {
    # Full-width VGG16 at 224x400 (16:9 like CAM_FRONT, both sides a multiple of 8). Bilinear for a
    # last shrink step under 2x (issue 12): 0.2 ms a tick where OpenCV's general area path takes 1.1
    # (640 x 360 -> 400 x 224); nuScenes' 1600 x 900 takes the same whole-number area step either way.
    "paper": PLOPConfig(name="paper", accel_prior_steps=2, image_resize="linear"),
    # CPU-trainable in about ten minutes on two cores: same graph, narrow and a small image; the prior
    # as mode 0 and the training-only situation heads (issue 24: the main job's recipe, README "Accuracy").
    "small": PLOPConfig(
        name="small",
        accel_prior_steps=2,
        prior_mode=True,
        aux_heads=True,
        image_height=96,
        image_width=176,
        image_widths=(16, 32, 48, 64, 64),
        image_code=128,
        image_code_channels=16,
        bev_widths=(12, 24, 32),
        bev_code=128,
        bev_code_channels=16,
        ego_hidden=48,
        nbr_hidden=48,
        ego_fc=(192, 192),
        nbr_fc=(128, 128),
        seg_widths=(64, 48, 32, 16, 16),
    ),
    # The paper's resolution, BEV, tracks and heads on a light image encoder, trainable on 2 CPU cores
    # in 30 minutes (`make edge`): a ResNet-10-style encoder at half the ResNet-18 widths (one basic
    # block per stage; 0.85 G multiply-adds no-seg against VGG16's 28, benchmarks/backbones.py) and
    # a narrow segmentation decoder (the paper's runs 4.1 G multiply-adds, mostly at full resolution).
    "edge": PLOPConfig(
        name="edge",
        accel_prior_steps=2,
        image_backbone="resnet18",
        image_widths=(32, 32, 64, 128, 256),
        image_depths=(1, 1, 1, 1, 1),
        seg_widths=(64, 32, 16, 8, 8),
        # As the paper preset, whose camera size it keeps: OpenCV's area path for 640 x 360 -> 400 x 224 cost
        # the edge tick about 2 ms more than linear on Zen 4 (issue 23 item 4; README, edge models).
        image_resize="linear",
    ),
    # For tests: the same graph, as narrow as it goes.
    "tiny": PLOPConfig(
        name="tiny",
        accel_prior_steps=2,
        image_height=64,
        image_width=112,
        image_widths=(4, 8, 8, 16, 16),
        image_code=32,
        image_code_channels=4,
        bev_widths=(4, 8, 8),
        bev_code=32,
        bev_code_channels=4,
        ego_hidden=16,
        nbr_hidden=16,
        ego_fc=(32, 32),
        nbr_fc=(32, 32),
        seg_widths=(16, 8, 8, 8, 8),
    ),
}
