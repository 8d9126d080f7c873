"""Where a bag's sensors are and what the predictions are published on: :class:`BagTopics`.

The defaults follow Autoware's topic names; a bag recorded otherwise is described by a small
YAML (or JSON) file given as ``--topics topics.yaml``. Every key is optional::

    version: 1
    frames: {map: map, base: base_link}            # the world frame and the vehicle frame
    camera:
      topic: /sensing/camera/front/image_raw       # sensor_msgs/Image or CompressedImage; "" for none
      intrinsics: {fx: 457.0, fy: 457.0, cx: 320.0, cy: 180.0, width: 640, height: 360}   # optional
    lidar: {topic: /sensing/lidar/top/pointcloud}  # sensor_msgs/PointCloud2: one runtime frame per sweep
    pose: {topic: /localization/kinematic_state}   # nav_msgs/Odometry, or tf2_msgs/TFMessage (/tf)
    tf_static: {topic: /tf_static}                 # static transforms (lidar mount, ...); optional
    objects:
      topic: /perception/object_recognition/tracking/objects   # TrackedObjects; "" for none
      states_topic: /plop/tracking/states          # plop_msgs/ObjectStates; optional
    command: {topic: /plop/navigation/command, default: follow}  # std_msgs/String (or UInt8 index)
    predictions: {objects: /plop/prediction/objects, ego: /plop/prediction/ego,
                  markers: /plop/prediction/markers, health: /plop/prediction/health,
                  info: /plop/prediction/info, tf: /tf}
    tolerances: {max_pose_gap_s: 0.25, max_image_age_s: 0.15, max_object_offset_s: 0.05}
    path_step_s: null                               # PredictedPath.time_step; null: the model's dt
    ego_dimensions: [4.5, 1.9, 1.6]                 # m, the ego's Shape in the predictions

The file is read into the frozen dataclass at the edge (:meth:`BagTopics.load`, YAML through
ruamel.yaml's safe loader, which rosbags depends on); the library only ever sees the dataclass, and
the MCAP's info topic records it as JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from ..errors import ConfigFileError
from ..files import read_text
from .errors import TopicsConfigError

TOPICS_VERSION = 1
MAX_TOPICS_BYTES = 256 * 1024


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, the image size it applies to."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (name[0] == "f" and v <= 0):
                raise TopicsConfigError(f"camera.intrinsics.{name} must be a finite number{' > 0' if name[0] == 'f' else ''}, "
                                        f"got {v!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 65535:
                raise TopicsConfigError(f"camera.intrinsics.{name} must be an integer in 1..65535 pixels, got {v!r}")

    @property
    def horizontal_fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan2(0.5 * self.width, self.fx))


# (section, key) of the file -> field name; sections group the fields as the file does.
_LAYOUT: dict[tuple[str, str], str] = {
    ("frames", "map"): "map_frame", ("frames", "base"): "base_frame",
    ("camera", "topic"): "camera", ("camera", "intrinsics"): "intrinsics",
    ("lidar", "topic"): "lidar", ("pose", "topic"): "pose", ("tf_static", "topic"): "tf_static",
    ("objects", "topic"): "objects", ("objects", "states_topic"): "object_states",
    ("command", "topic"): "command", ("command", "default"): "default_command",
    ("predictions", "objects"): "out_objects", ("predictions", "ego"): "out_ego",
    ("predictions", "markers"): "out_markers", ("predictions", "health"): "out_health",
    ("predictions", "info"): "out_info", ("predictions", "tf"): "out_tf",
    ("tolerances", "max_pose_gap_s"): "max_pose_gap_s", ("tolerances", "max_image_age_s"): "max_image_age_s",
    ("tolerances", "max_object_offset_s"): "max_object_offset_s",
}
_TOP_LEVEL = ("version", "path_step_s", "ego_dimensions")


@dataclass(frozen=True)
class BagTopics:
    """Topics, frames and tolerances of one bag replay (the module docstring shows the file form).

    camera / objects / command may be "" (not recorded). Tolerances, in seconds: the ego pose is
    interpolated between two pose messages at most ``max_pose_gap_s`` apart (a sweep outside such a
    pair is skipped and counted); a sweep gets the newest image at most ``max_image_age_s`` old (else
    none: the runtime reuses the last one and flags ``image_missing``); tracked objects come from the
    message nearest the sweep within ``max_object_offset_s``, moved to the sweep's stamp by their
    twist (else none that tick, counted). path_step_s: the PredictedPath time step (None: the model's
    dt, which is what ``plop-eval`` needs to score the MCAP exactly).
    """

    version: int = TOPICS_VERSION
    map_frame: str = "map"
    base_frame: str = "base_link"
    camera: str = "/sensing/camera/front/image_raw"
    intrinsics: CameraIntrinsics | None = None
    lidar: str = "/sensing/lidar/top/pointcloud"
    pose: str = "/localization/kinematic_state"
    tf_static: str = "/tf_static"
    objects: str = "/perception/object_recognition/tracking/objects"
    object_states: str = "/plop/tracking/states"
    command: str = "/plop/navigation/command"
    default_command: str = "follow"
    out_objects: str = "/plop/prediction/objects"
    out_ego: str = "/plop/prediction/ego"
    out_markers: str = "/plop/prediction/markers"
    out_health: str = "/plop/prediction/health"
    out_info: str = "/plop/prediction/info"
    out_tf: str = "/tf"
    max_pose_gap_s: float = 0.25
    max_image_age_s: float = 0.15
    max_object_offset_s: float = 0.05
    path_step_s: float | None = None
    ego_dimensions: tuple[float, float, float] = (4.5, 1.9, 1.6)

    def __post_init__(self) -> None:
        if self.version != TOPICS_VERSION:
            raise TopicsConfigError(f"topics version {self.version!r} is not {TOPICS_VERSION}; this runtime reads "
                                    f"version {TOPICS_VERSION} files")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "str" and not isinstance(value, str):
                raise TopicsConfigError(f"{self._key(f.name)} must be a string, got {value!r}")
        for name in ("map_frame", "base_frame", "lidar", "pose", "default_command", "out_objects", "out_ego",
                     "out_markers", "out_health", "out_info", "out_tf"):
            if not getattr(self, name):
                raise TopicsConfigError(f"{self._key(name)} must not be empty")
        for name in ("camera", "lidar", "pose", "tf_static", "objects", "object_states", "command", "out_objects",
                     "out_ego", "out_markers", "out_health", "out_info", "out_tf"):
            value = getattr(self, name)
            if value and not value.startswith("/"):
                raise TopicsConfigError(f"{self._key(name)} {value!r} must be an absolute topic name (start with '/')")
        inputs = [getattr(self, n) for n in ("camera", "lidar", "pose", "objects", "object_states", "command") if getattr(self, n)]
        if len(set(inputs)) != len(inputs):
            raise TopicsConfigError(f"two inputs share one topic: {sorted(inputs)}; each sensor needs its own")
        outputs = [getattr(self, n) for n in ("out_objects", "out_ego", "out_markers", "out_health", "out_info")]
        if len(set(outputs)) != len(outputs) or set(outputs) & set(inputs):
            raise TopicsConfigError(f"the prediction topics {outputs} must differ from each other and from the inputs")
        if self.intrinsics is not None and not isinstance(self.intrinsics, CameraIntrinsics):
            raise TopicsConfigError(f"camera.intrinsics must be a mapping fx, fy, cx, cy, width, height, got "
                                    f"{self.intrinsics!r}")
        for name in ("max_pose_gap_s", "max_image_age_s", "max_object_offset_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 < v <= 10:
                raise TopicsConfigError(f"{self._key(name)} must be seconds in (0, 10], got {v!r}")
        step = self.path_step_s
        if step is not None and (isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step)
                                 or not 0.01 <= step <= 4.0):
            raise TopicsConfigError(f"path_step_s must be null or seconds in [0.01, 4], got {step!r}")
        dims = self.ego_dimensions
        if (not isinstance(dims, (tuple, list)) or len(dims) != 3
                or not all(isinstance(d, (int, float)) and not isinstance(d, bool) and 0 < d < 100 for d in dims)):
            raise TopicsConfigError(f"ego_dimensions must be [length, width, height] in metres, got {dims!r}")
        object.__setattr__(self, "ego_dimensions", tuple(float(d) for d in dims))

    @staticmethod
    def _key(name: str) -> str:
        for (section, key), f in _LAYOUT.items():
            if f == name:
                return f"{section}.{key}"
        return name

    @classmethod
    def from_dict(cls, data: Any, source: str = "topics") -> "BagTopics":
        """From the file's nested mapping; an unknown section or key is a TopicsConfigError naming it."""
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise TopicsConfigError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
        kwargs: dict[str, Any] = {}
        sections = {s for s, _ in _LAYOUT}
        for key, value in data.items():
            if key in _TOP_LEVEL:
                kwargs[key] = value
            elif key in sections:
                if not isinstance(value, dict):
                    raise TopicsConfigError(f"{source}: section {key!r} must be a mapping, got {value!r}")
                for sub, v in value.items():
                    name = _LAYOUT.get((key, sub))
                    if name is None:
                        known = sorted(k for s, k in _LAYOUT if s == key)
                        raise TopicsConfigError(f"{source}: unknown key {key}.{sub}; {key} takes {known}")
                    kwargs[name] = "" if v is None and name != "intrinsics" else v
            else:
                raise TopicsConfigError(f"{source}: unknown section {key!r}; expected {sorted(sections | set(_TOP_LEVEL))}")
        if isinstance(kwargs.get("intrinsics"), dict):
            intr = kwargs["intrinsics"]
            missing = {"fx", "fy", "cx", "cy", "width", "height"} - set(intr)
            extra = set(intr) - {"fx", "fy", "cx", "cy", "width", "height"}
            if missing or extra:
                raise TopicsConfigError(f"{source}: camera.intrinsics needs fx, fy, cx, cy, width, height"
                                        f"{f'; missing {sorted(missing)}' if missing else ''}"
                                        f"{f'; unknown {sorted(extra)}' if extra else ''}")
            kwargs["intrinsics"] = CameraIntrinsics(**intr)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """The nested form of the file (what :meth:`from_dict` reads back)."""
        out: dict[str, Any] = {"version": self.version}
        for (section, key), name in _LAYOUT.items():
            value = getattr(self, name)
            if isinstance(value, CameraIntrinsics):
                value = asdict(value)
            out.setdefault(section, {})[key] = value
        out["path_step_s"] = self.path_step_s
        out["ego_dimensions"] = list(self.ego_dimensions)
        return out

    @classmethod
    def load(cls, path: str | Path) -> "BagTopics":
        """Read a topics file: YAML (``.yaml`` / ``.yml``) or JSON; a regular file of at most 256 KiB."""
        path = Path(path)
        text = read_text(path, "topics file", ConfigFileError, TopicsConfigError, limit=MAX_TOPICS_BYTES)
        if path.suffix.lower() in (".yaml", ".yml"):
            try:
                from ruamel.yaml import YAML
                from ruamel.yaml.error import YAMLError
            except ImportError:
                from .msgs import require_rosbags

                require_rosbags()  # rosbags brings ruamel.yaml: its install message says what to do
                raise
            try:
                data = YAML(typ="safe", pure=True).load(text)
            except YAMLError as exc:
                raise TopicsConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        else:
            try:
                data = json.loads(text)
            except ValueError as exc:
                raise TopicsConfigError(f"{path}: not valid JSON ({exc}); a .yaml or .yml name is read as YAML") from None
        return cls.from_dict(data, str(path))
