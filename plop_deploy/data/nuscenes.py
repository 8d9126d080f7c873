"""nuScenes -> drive logs: one 10 Hz log per scene, written with :class:`plop_runtime.logs.DriveLogWriter`.

Reads a nuScenes release (v1.0-mini, v1.0-trainval, v1.0-test) straight from its documented JSON
tables with ``json`` and numpy. nuscenes-devkit is deliberately not used: it pins numpy < 2, which
cannot share an environment with current onnxruntime and OpenCV wheels. Expected layout::

    DATAROOT/v1.0-mini/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,
                        sample_annotation,instance,category,attribute,log}.json
    DATAROOT/samples/LIDAR_TOP/*.pcd.bin     keyframe sweeps, float32 x 5 (x, y, z, intensity, ring)
    DATAROOT/sweeps/LIDAR_TOP/*.pcd.bin      intermediate sweeps (~20 Hz in all)
    DATAROOT/samples/CAM_FRONT/*.jpg         (and sweeps/CAM_FRONT/*.jpg, ~12 Hz in all)

``map``, ``visibility`` and the map expansion are not read. Conventions of the tables: timestamps in
microseconds, translations in metres, quaternions [w, x, y, z]; ``ego_pose`` maps ego -> global,
``calibrated_sensor`` maps sensor -> ego; box ``size`` is [width, length, height].

What one log holds (one tick every ``1/hz`` s from the first to the last keyframe of the scene):

- ego pose: world [x, y, yaw], interpolated at the tick time (linear in x, y, shortest arc in yaw)
  between the ego poses of the LIDAR_TOP and CAM_FRONT sample_data around it (~32 Hz in all), so
  pose, sweep and boxes all refer to the tick time. A tick that falls exactly on a LIDAR_TOP sweep
  (always the first keyframe) gets that sweep's ego_pose unchanged.
- lidar: the LIDAR_TOP sweep nearest in time, if at most ``LIDAR_MAX_OFFSET_S`` away (else an empty
  sweep, counted). Points go sensor -> ego with calibrated_sensor (full 3D), then from the ego
  frame at the sweep time to the ego frame at the tick (planar: x, y, yaw), so static objects do
  not smear when the sweep is a few ms off the tick. The ego origin is the rear axle centre on the
  ground, so z is height above the road, as ``PLOPConfig.lidar_ground_z`` expects. Columns kept:
  x, y, z, intensity (the ring index is dropped).
- camera: the CAM_FRONT image nearest in time (at most ``CAMERA_MAX_OFFSET_S`` away, else none,
  counted), RGB, native resolution. nuScenes has no camera segmentation labels: no seg images.
- detections: vehicle annotations (categories ``vehicle.*``: bicycle / motorcycle -> two_wheeler,
  car / emergency -> car, bus / truck / trailer / construction -> truck; everything else skipped),
  interpolated per instance from the 2 Hz keyframes to the tick times as the PLOP paper does:
  linear in position and size, shortest arc in yaw, only between two annotations of the same
  instance at most ``ANNOTATION_MAX_GAP_S`` apart (no extrapolation before the first or after the
  last). State from the attributes of the nearer keyframe: vehicle.parked -> parked,
  vehicle.stopped -> stopped, vehicle.moving -> dynamic, cycle.without_rider -> parked; without one
  of those, dynamic above ``DYNAMIC_SPEED_MPS`` (speed between the two keyframes), else stopped.
  Box [x, y, yaw, length, width] in the ego frame of the tick.
- command: from the ego's own future heading (see :func:`heading_commands`): the signed yaw change
  with the largest magnitude between ``COMMAND_WINDOW_S`` = 3 and 4 s ahead (the last frame of the
  scene when that is nearer) is compared with +-``TURN_THRESHOLD_DEG`` = 30 deg: above -> left,
  below -> right, otherwise follow. "straight" (crossing an intersection without turning) needs the
  map and is never derived here.

Beside the log files each scene folder gets ``nuscenes.json``: the scene and log tokens, the track
id -> instance token and category table (for the nuScenes prediction benchmark) and the counts of
empty sweeps and missing camera frames.

Memory: like the devkit, the tables are loaded whole; v1.0-trainval's sample_data and ego_pose
tables take several GB of RAM while indexing.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from plop_runtime.config import AGENT_CLASSES, AGENT_STATES, COMMANDS
from plop_runtime.errors import ConfigError, DataError, DataFileError
from plop_runtime.files import read_regular
from plop_runtime.frames import Detections, Frame
from plop_runtime.geometry import relative_pose, world_to_ego, wrap_angle
from plop_runtime.logs import DriveLogWriter

log = logging.getLogger(__name__)

SOURCE = "nuscenes"
LIDAR_CHANNEL = "LIDAR_TOP"
CAMERA_CHANNEL = "CAM_FRONT"
LIDAR_MAX_OFFSET_S = 0.05  # nearest sweep farther than this from the tick: record an empty sweep
CAMERA_MAX_OFFSET_S = 0.05  # CAM_FRONT runs at ~12 Hz: the nearest frame is normally <= 42 ms away
ANNOTATION_MAX_GAP_S = 1.1  # interpolate across at most one keyframe where the instance was not annotated
DYNAMIC_SPEED_MPS = 0.5
COMMAND_WINDOW_S = (3.0, 4.0)
TURN_THRESHOLD_DEG = 30.0

# Columns each table must have (only the ones this reader uses). The metadata archive holds them all.
TABLE_FIELDS: dict[str, tuple[str, ...]] = {
    "scene": ("token", "name", "log_token", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "filename"),
    "ego_pose": ("token", "timestamp", "translation", "rotation"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "sensor": ("token", "channel"),
    "sample_annotation": ("token", "sample_token", "instance_token", "attribute_tokens", "translation", "size",
                          "rotation"),
    "instance": ("token", "category_token"),
    "category": ("token", "name"),
    "attribute": ("token", "name"),
    "log": ("token", "location"),
}

# Second level of the nuScenes vehicle taxonomy -> index into AGENT_CLASSES.
_VEHICLE_CLASSES = {
    "bicycle": "two_wheeler", "motorcycle": "two_wheeler",
    "car": "car", "emergency": "car",
    "bus": "truck", "truck": "truck", "trailer": "truck", "construction": "truck",
}
_STATE_ATTRIBUTES = {
    "vehicle.parked": "parked", "vehicle.stopped": "stopped", "vehicle.moving": "dynamic",
    "cycle.without_rider": "parked",
}


def vehicle_class(category: str) -> int | None:
    """Index into AGENT_CLASSES for a nuScenes category name, None for everything not a known vehicle."""
    parts = category.split(".")
    if len(parts) < 2 or parts[0] != "vehicle" or parts[1] not in _VEHICLE_CLASSES:
        return None
    return AGENT_CLASSES.index(_VEHICLE_CLASSES[parts[1]])


def state_from_attributes(attributes: list[str]) -> int | None:
    """Index into AGENT_STATES from nuScenes attribute names, None when none of them says it."""
    for name in attributes:
        if name in _STATE_ATTRIBUTES:
            return AGENT_STATES.index(_STATE_ATTRIBUTES[name])
    return None


def quaternion_yaw(q: Any) -> float:
    """Yaw (rad, about +z, counter-clockwise) of a quaternion [w, x, y, z] (Z-Y-X Euler convention)."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_matrix(q: Any) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion [w, x, y, z] (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def heading_commands(yaw: np.ndarray, hz: float = 10.0, window_s: tuple[float, float] = COMMAND_WINDOW_S,
                     threshold_deg: float = TURN_THRESHOLD_DEG) -> list[str]:
    """Navigation command per frame from the ego's future heading.

    yaw: (F,) rad, one per frame at ``hz``. For frame i the signed heading change to each frame in
    ``window_s`` ahead (clipped to the last frame; the last frame itself when the window starts past
    the end) is taken on the unwrapped yaw, and the one of largest magnitude decides:
    > +threshold -> "left", < -threshold -> "right", else "follow". Never "straight" (needs a map).
    """
    yaw = np.unwrap(np.asarray(yaw, np.float64).reshape(-1))  # (F,)
    f = len(yaw)
    lo, hi = int(round(window_s[0] * hz)), int(round(window_s[1] * hz))
    limit = math.radians(threshold_deg)
    out = []
    for i in range(f):
        a, b = min(i + lo, f - 1), min(i + hi, f - 1)
        change = yaw[a:b + 1] - yaw[i]  # (W,)
        d = float(change[np.argmax(np.abs(change))])
        out.append("left" if d > limit else "right" if d < -limit else "follow")
    return out


# ------------------------------------------------------------------------------------------ tables


def _version_dir(dataroot: str | Path, version: str) -> Path:
    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"nuScenes dataroot {root} does not exist; pass the folder that holds {version}/, "
                        f"samples/ and sweeps/")
    vdir = root / version
    if not vdir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DataError(f"{vdir}: no such nuScenes version folder (found {found or 'none'}); pass --version "
                        f"one of those, or extract the {version} metadata archive into {root}")
    return vdir


def _load_table(vdir: Path, name: str) -> list[dict[str, Any]]:
    path = vdir / f"{name}.json"
    if not path.exists() and not path.is_symlink():
        raise DataError(f"{path}: nuScenes table {name}.json is missing; extract the complete {vdir.name} "
                        f"metadata archive (it holds all {len(TABLE_FIELDS)} tables this reader needs) "
                        f"into {vdir.parent}")
    try:
        rows = json.loads(read_regular(path, "nuScenes table", DataFileError, DataError))
    except (ValueError, RecursionError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc}); the file is damaged, extract it again") from None
    if not isinstance(rows, list):
        raise DataError(f"{path}: expected a JSON list of records, found {type(rows).__name__}")
    need = TABLE_FIELDS[name]
    for row in rows[:1]:
        missing = [k for k in need if k not in row]
        if missing:
            raise DataError(f"{path}: records lack the fields {missing} (expected {list(need)}); "
                            f"is this a nuScenes v1.0 table?")
    return rows


@dataclass
class _Tables:
    """The rows this reader needs, indexed by token and grouped by scene."""

    root: Path
    version: str
    scenes: list[dict[str, Any]]
    logs: dict[str, dict[str, Any]]
    samples: dict[str, list[dict[str, Any]]]  # scene token -> samples sorted by time
    sensor_data: dict[tuple[str, str], list[dict[str, Any]]]  # (scene token, channel) -> sample_data by time
    ego_pose: dict[str, dict[str, Any]]
    calibrated: dict[str, dict[str, Any]]
    annotations: dict[str, list[dict[str, Any]]]  # scene token -> sample_annotation rows
    sample_time: dict[str, int]  # sample token -> timestamp, us
    category_of_instance: dict[str, str]
    attribute_name: dict[str, str]

    @classmethod
    def load(cls, dataroot: str | Path, version: str) -> "_Tables":
        vdir = _version_dir(dataroot, version)
        t0 = time.perf_counter()
        # Load every table up front so a missing one fails before any work.
        raw = {name: _load_table(vdir, name) for name in TABLE_FIELDS}
        try:
            return cls._index(Path(dataroot), version, raw, t0)
        except KeyError as exc:
            raise DataError(f"{vdir}: a record lacks the field {exc}; the tables are not nuScenes v1.0 "
                            f"(or are damaged)") from None

    @classmethod
    def _index(cls, root: Path, version: str, raw: dict[str, list[dict[str, Any]]], t0: float) -> "_Tables":
        channel_of_sensor = {r["token"]: r["channel"] for r in raw["sensor"]}
        calibrated = {r["token"]: r for r in raw["calibrated_sensor"]}
        channel_of_cal = {tok: channel_of_sensor.get(r["sensor_token"], "") for tok, r in calibrated.items()}
        scene_of_sample = {r["token"]: r["scene_token"] for r in raw["sample"]}
        sample_time = {r["token"]: int(r["timestamp"]) for r in raw["sample"]}
        samples: dict[str, list[dict[str, Any]]] = {}
        for r in raw["sample"]:
            samples.setdefault(r["scene_token"], []).append(r)
        sensor_data: dict[tuple[str, str], list[dict[str, Any]]] = {}
        wanted = (LIDAR_CHANNEL, CAMERA_CHANNEL)
        for r in raw["sample_data"]:
            channel = channel_of_cal.get(r["calibrated_sensor_token"], "")
            if channel in wanted and r["sample_token"] in scene_of_sample:
                sensor_data.setdefault((scene_of_sample[r["sample_token"]], channel), []).append(r)
        used_poses = {r["ego_pose_token"] for rows in sensor_data.values() for r in rows}
        ego_pose = {r["token"]: r for r in raw["ego_pose"] if r["token"] in used_poses}
        annotations: dict[str, list[dict[str, Any]]] = {}
        for r in raw["sample_annotation"]:
            if r["sample_token"] in scene_of_sample:
                annotations.setdefault(scene_of_sample[r["sample_token"]], []).append(r)
        category_name = {r["token"]: r["name"] for r in raw["category"]}
        category_of_instance = {r["token"]: category_name.get(r["category_token"], "") for r in raw["instance"]}
        for rows in (*samples.values(), *sensor_data.values()):
            rows.sort(key=lambda r: int(r["timestamp"]))
        tables = cls(root=root, version=version, scenes=raw["scene"], logs={r["token"]: r for r in raw["log"]},
                     samples=samples, sensor_data=sensor_data, ego_pose=ego_pose, calibrated=calibrated,
                     annotations=annotations, sample_time=sample_time, category_of_instance=category_of_instance,
                     attribute_name={r["token"]: r["name"] for r in raw["attribute"]})
        log.info("nuScenes %s: %d scenes, %d samples, %d annotations indexed in %.1f s", version, len(raw["scene"]),
                 len(raw["sample"]), len(raw["sample_annotation"]), time.perf_counter() - t0)
        return tables

    def pose_of(self, sample_data: dict[str, Any]) -> np.ndarray:
        """World [x, y, yaw] of the ego at a sample_data row."""
        token = sample_data["ego_pose_token"]
        if token not in self.ego_pose:
            raise DataError(f"{self.root / self.version / 'ego_pose.json'}: no ego_pose {token} "
                            f"(referenced by sample_data {sample_data['token']}); the tables are inconsistent")
        p = self.ego_pose[token]
        return np.array([p["translation"][0], p["translation"][1], quaternion_yaw(p["rotation"])], np.float64)

    def calibration_of(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        token = sample_data["calibrated_sensor_token"]
        if token not in self.calibrated:
            raise DataError(f"{self.root / self.version / 'calibrated_sensor.json'}: no calibrated_sensor {token} "
                            f"(referenced by sample_data {sample_data['token']}); the tables are inconsistent")
        return self.calibrated[token]

    def blob(self, sample_data: dict[str, Any]) -> Path:
        path = self.root / sample_data["filename"]
        if not path.is_file():
            part = "sweeps" if sample_data["filename"].startswith("sweeps") else "samples"
            raise DataError(f"{path}: nuScenes file is missing (sample_data {sample_data['token']}); extract the "
                            f"{part}/ blobs of {self.version} into {self.root} (sweeps are needed for 10 Hz logs)")
        return path


# --------------------------------------------------------------------------------------- sensors


def load_lidar(path: str | Path) -> np.ndarray:
    """A nuScenes LIDAR_TOP ``.pcd.bin``: (M, 5) float32 x, y, z, intensity, ring in the sensor frame."""
    data = np.fromfile(path, dtype=np.float32)
    if data.size % 5:
        raise DataError(f"{path}: {data.size} float32 values is not a multiple of 5; expected a nuScenes "
                        f"LIDAR_TOP .pcd.bin (x, y, z, intensity, ring)")
    return data.reshape(-1, 5)


def _sensor_to_ego(points: np.ndarray, calibration: dict[str, Any]) -> np.ndarray:
    """(M, 5) sensor-frame sweep -> (M, 4) x, y, z, intensity in the ego frame at the sweep time."""
    rot = quaternion_matrix(calibration["rotation"])  # (3, 3)
    xyz = points[:, :3].astype(np.float64) @ rot.T + np.asarray(calibration["translation"], np.float64)  # (M, 3)
    return np.concatenate([xyz, points[:, 3:4].astype(np.float64)], axis=1)  # (M, 4)


def _read_rgb(path: Path) -> np.ndarray:
    data = read_regular(path, "nuScenes camera image", DataFileError, DataError)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: not a readable image; extract that nuScenes blob again")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _nearest(times: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into sorted ``times`` (S,) nearest each tick (F,), and the absolute offsets (F,)."""
    right = np.clip(np.searchsorted(times, ticks), 0, len(times) - 1)  # (F,)
    left = np.clip(right - 1, 0, len(times) - 1)
    pick = np.where(np.abs(times[left] - ticks) <= np.abs(times[right] - ticks), left, right)
    return pick, np.abs(times[pick] - ticks)


def _interpolate_poses(times: np.ndarray, poses: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """World [x, y, yaw] (F, 3) at ``ticks`` from poses (S, 3) at sorted unique ``times`` (S,); held at the ends."""
    if len(times) == 1:
        return np.repeat(poses, len(ticks), axis=0)
    k = np.clip(np.searchsorted(times, ticks, side="right") - 1, 0, len(times) - 2)  # (F,)
    a = np.clip((ticks - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)  # (F,)
    xy = (1 - a)[:, None] * poses[k, :2] + a[:, None] * poses[k + 1, :2]  # (F, 2)
    yaw = wrap_angle(poses[k, 2] + a * wrap_angle(poses[k + 1, 2] - poses[k, 2]))  # (F,)
    return np.concatenate([xy, yaw[:, None]], axis=1)


# ----------------------------------------------------------------------------------- annotations


@dataclass
class _Tracks:
    """Interpolated vehicle boxes, one row per (tick, instance), world frame."""

    tick: list[np.ndarray] = field(default_factory=list)
    track_id: list[np.ndarray] = field(default_factory=list)
    cls: list[np.ndarray] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    box: list[np.ndarray] = field(default_factory=list)  # (n, 5) world x, y, yaw, length, width


def _interpolate_instance(rows: list[dict[str, Any]], times: np.ndarray, ticks: np.ndarray,
                          attribute_name: dict[str, str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One instance's annotations (n rows, times (n,) us sorted) at the ticks inside its annotated span.

    Returns tick indices (m,), world boxes (m, 5) [x, y, yaw, length, width] and states (m,).
    """
    xy = np.array([r["translation"][:2] for r in rows], np.float64)  # (n, 2)
    yaw = np.array([quaternion_yaw(r["rotation"]) for r in rows])  # (n,)
    lw = np.array([[r["size"][1], r["size"][0]] for r in rows], np.float64)  # (n, 2) nuScenes size is w, l, h
    told = [state_from_attributes([attribute_name.get(a, "") for a in r["attribute_tokens"]]) for r in rows]
    told_arr = np.array([-1 if s is None else s for s in told])  # (n,)
    sel = np.nonzero((ticks >= times[0]) & (ticks <= times[-1]))[0]  # (m,)
    n = len(rows)
    if n == 1:
        sel = sel[ticks[sel] == times[0]]
        k0 = k1 = np.zeros(len(sel), np.int64)
        a = np.zeros(len(sel))
    else:
        k0 = np.clip(np.searchsorted(times, ticks[sel], side="right") - 1, 0, n - 2)
        k1 = k0 + 1
        gap = (times[k1] - times[k0]).astype(np.float64)  # (m,) us
        a = (ticks[sel] - times[k0]) / gap
        keep = (gap <= ANNOTATION_MAX_GAP_S * 1e6) | (a == 0.0) | (a == 1.0)
        sel, k0, k1, a = sel[keep], k0[keep], k1[keep], a[keep]
    # (1 - a) * p0 + a * p1 is exact at both keyframes (a = 0 or 1), which the logs must pass through.
    pos = (1 - a)[:, None] * xy[k0] + a[:, None] * xy[k1]  # (m, 2)
    heading = wrap_angle(yaw[k0] + a * wrap_angle(yaw[k1] - yaw[k0]))  # (m,)
    size = (1 - a)[:, None] * lw[k0] + a[:, None] * lw[k1]  # (m, 2)
    state = np.where(a < 0.5, told_arr[k0], told_arr[k1])  # (m,)
    dt_s = np.maximum((times[k1] - times[k0]) / 1e6, 1e-6)
    speed = np.linalg.norm(xy[k1] - xy[k0], axis=1) / dt_s  # (m,) 0 for a lone annotation
    by_speed = np.where(speed > DYNAMIC_SPEED_MPS, AGENT_STATES.index("dynamic"), AGENT_STATES.index("stopped"))
    state = np.where(state < 0, by_speed, state)
    return sel, np.concatenate([pos, heading[:, None], size], axis=1), state


def _vehicle_tracks(tables: _Tables, scene_token: str, ticks: np.ndarray
                    ) -> tuple[_Tracks, dict[int, dict[str, str]], int]:
    """Interpolated vehicle boxes of a scene; the track id -> instance table; the non-vehicle instance count."""
    by_instance: dict[str, list[dict[str, Any]]] = {}
    for r in tables.annotations.get(scene_token, []):
        by_instance.setdefault(r["instance_token"], []).append(r)
    order = []
    skipped = 0
    for token, rows in by_instance.items():
        rows.sort(key=lambda r: tables.sample_time[r["sample_token"]])
        category = tables.category_of_instance.get(token, "")
        if vehicle_class(category) is None:
            skipped += 1
            continue
        order.append((tables.sample_time[rows[0]["sample_token"]], token))
    tracks = _Tracks()
    ids: dict[int, dict[str, str]] = {}
    for track_id, (_, token) in enumerate(sorted(order), start=1):
        rows = by_instance[token]
        category = tables.category_of_instance[token]
        ids[track_id] = {"instance_token": token, "category": category}
        times = np.array([tables.sample_time[r["sample_token"]] for r in rows], np.int64)  # (n,)
        sel, box, state = _interpolate_instance(rows, times, ticks, tables.attribute_name)
        tracks.tick.append(sel)
        tracks.track_id.append(np.full(len(sel), track_id, np.int64))
        tracks.cls.append(np.full(len(sel), vehicle_class(category), np.int64))
        tracks.state.append(state.astype(np.int64))
        tracks.box.append(box)
    return tracks, ids, skipped


def _detections_per_tick(tracks: _Tracks, poses: np.ndarray) -> list[Detections]:
    """Group interpolated world boxes by tick and express each in that tick's ego frame."""
    f = len(poses)
    if not tracks.tick:
        return [Detections.empty() for _ in range(f)]
    tick = np.concatenate(tracks.tick)
    order = np.argsort(tick, kind="stable")
    tick = tick[order]
    tid, cls, state = (np.concatenate(v)[order] for v in (tracks.track_id, tracks.cls, tracks.state))
    box = np.concatenate(tracks.box)[order]  # (D, 5) world
    bounds = np.searchsorted(tick, np.arange(f + 1))
    out = []
    for i in range(f):
        a, b = bounds[i], bounds[i + 1]
        ego = box[a:b].copy()  # (m, 5)
        ego[:, :2] = world_to_ego(box[a:b, :2], poses[i])
        ego[:, 2] = wrap_angle(box[a:b, 2] - poses[i, 2])
        out.append(Detections(tid[a:b], cls[a:b], state[a:b], ego))
    return out


# -------------------------------------------------------------------------------------- convert


def _camera_meta(tables: _Tables, rows: list[dict[str, Any]]) -> dict[str, Any]:
    if not rows:
        return {"channel": CAMERA_CHANNEL, "colour": "RGB"}
    cal = tables.calibration_of(rows[0])
    width, height = int(rows[0].get("width", 0)), int(rows[0].get("height", 0))
    meta: dict[str, Any] = {"channel": CAMERA_CHANNEL, "colour": "RGB", "width": width, "height": height,
                            "intrinsic": cal["camera_intrinsic"], "translation": cal["translation"],
                            "rotation_wxyz": cal["rotation"], "frame": "sensor -> ego"}
    if cal["camera_intrinsic"] and width:
        meta["fov_x_deg"] = math.degrees(2 * math.atan(width / (2 * float(cal["camera_intrinsic"][0][0]))))
    return meta


def _prepare_folder(folder: Path) -> None:
    """Make room for a scene log, replacing an earlier drive log there but nothing else."""
    if not folder.exists():
        return
    ours = {"log.json", "frames.npz", "detections.npz", "nuscenes.json", "lidar", "camera", "seg"}
    foreign = sorted(p.name for p in folder.iterdir() if p.name not in ours)
    if foreign:
        raise DataError(f"{folder} exists and holds files that are not a drive log ({foreign[:5]}); "
                        f"choose another --out or remove them")
    shutil.rmtree(folder)


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _convert_scene(tables: _Tables, scene: dict[str, Any], folder: Path, hz: float) -> dict[str, Any]:
    t_start = time.perf_counter()
    name, token = scene["name"], scene["token"]
    samples = tables.samples.get(token, [])
    lidar_rows = tables.sensor_data.get((token, LIDAR_CHANNEL), [])
    cam_rows = tables.sensor_data.get((token, CAMERA_CHANNEL), [])
    if not samples:
        raise DataError(f"{tables.root / tables.version / 'sample.json'}: scene {name} has no samples")
    if not lidar_rows:
        raise DataError(f"{tables.root / tables.version / 'sample_data.json'}: scene {name} has no "
                        f"{LIDAR_CHANNEL} sample_data; a drive log needs the lidar")
    first, last = int(samples[0]["timestamp"]), int(samples[-1]["timestamp"])
    step = 1e6 / hz
    ticks = first + np.round(np.arange(int(math.floor((last - first) / step + 1e-9)) + 1) * step).astype(np.int64)

    lidar_t = np.array([int(r["timestamp"]) for r in lidar_rows], np.int64)  # (S,)
    lidar_pose = np.stack([tables.pose_of(r) for r in lidar_rows])  # (S, 3)
    cam_t = np.array([int(r["timestamp"]) for r in cam_rows], np.int64)  # (C,)
    pose_t = np.concatenate([lidar_t, cam_t])
    pose_v = np.concatenate([lidar_pose, np.stack([tables.pose_of(r) for r in cam_rows]) if cam_rows
                             else np.zeros((0, 3))])
    pose_t, first_of = np.unique(pose_t, return_index=True)  # lidar first: a keyframe tick gets the lidar pose
    poses = _interpolate_poses(pose_t, pose_v[first_of], ticks)  # (F, 3)

    lidar_pick, lidar_off = _nearest(lidar_t, ticks)
    has_lidar = lidar_off <= LIDAR_MAX_OFFSET_S * 1e6  # (F,)
    if cam_rows:
        cam_pick, cam_off = _nearest(cam_t, ticks)
        has_cam = cam_off <= CAMERA_MAX_OFFSET_S * 1e6
    else:
        cam_pick, has_cam = np.zeros(len(ticks), np.int64), np.zeros(len(ticks), bool)

    tracks, track_table, skipped = _vehicle_tracks(tables, token, ticks)
    detections = _detections_per_tick(tracks, poses)
    commands = heading_commands(poses[:, 2], hz)

    _prepare_folder(folder)
    writer = DriveLogWriter(folder, scene=name, source=SOURCE, camera=_camera_meta(tables, cam_rows), hz=hz,
                            commands=COMMANDS)
    for i, t in enumerate(ticks):
        if has_lidar[i]:
            row = lidar_rows[lidar_pick[i]]
            pts = _sensor_to_ego(load_lidar(tables.blob(row)), tables.calibration_of(row))  # (M, 4) sweep ego frame
            rot, shift = relative_pose(lidar_pose[lidar_pick[i]], poses[i])
            pts[:, :2] = pts[:, :2] @ rot.T + shift
            pts = pts.astype(np.float32)
        else:
            pts = np.zeros((0, 4), np.float32)
        image = _read_rgb(tables.blob(cam_rows[cam_pick[i]])) if has_cam[i] else None
        writer.add(Frame(timestamp=t / 1e6, ego_pose=poses[i], lidar=pts, detections=detections[i],
                         image=image, command=commands[i]))
    writer.close()

    log_row = tables.logs.get(scene["log_token"], {})
    stats = {
        "format": "plop-nuscenes-provenance", "version": tables.version, "scene_token": token, "scene": name,
        "description": scene.get("description", ""), "log_token": scene["log_token"],
        "location": log_row.get("location", ""), "hz": hz, "num_frames": len(ticks),
        "first_timestamp_us": first, "num_keyframes": len(samples),
        "empty_sweeps": int((~has_lidar).sum()), "missing_camera": int((~has_cam).sum()),
        "lidar_max_offset_s": LIDAR_MAX_OFFSET_S, "camera_max_offset_s": CAMERA_MAX_OFFSET_S,
        "skipped_non_vehicle_instances": skipped,
        "command_rule": {"window_s": list(COMMAND_WINDOW_S), "turn_threshold_deg": TURN_THRESHOLD_DEG,
                         "straight": "not derived (needs map data)"},
        "tracks": {str(k): v for k, v in track_table.items()},
    }
    (folder / "nuscenes.json").write_text(json.dumps(stats, indent=2) + "\n")
    level = logging.WARNING if stats["empty_sweeps"] or stats["missing_camera"] else logging.INFO
    log.log(level, "%s: %d frames, %d tracks, %d empty sweeps, %d missing camera frames, %.1f MB in %.1f s", name,
            len(ticks), len(track_table), stats["empty_sweeps"], stats["missing_camera"],
            _folder_bytes(folder) / 1e6, time.perf_counter() - t_start)
    return stats


def convert_nuscenes(dataroot: str | Path, version: str, out: str | Path, *, scenes: list[str] | None = None,
                     hz: float = 10.0, progress: bool = True) -> list[Path]:
    """Convert nuScenes scenes into drive logs under ``out/logs/<scene name>/`` (source "nuscenes").

    dataroot: the folder holding ``<version>/``, ``samples/`` and ``sweeps/``. version: e.g.
    "v1.0-mini" or "v1.0-trainval". scenes: scene names ("scene-0061"), all scenes when None.
    hz: log rate (Hz). Returns the scene folders written, in scene-name order. Does not write
    dataset.json or samples. Raises DataError for a missing folder, table or file (the message says
    which and what to extract), ConfigError for a bad ``hz``.
    """
    if not (isinstance(hz, (int, float)) and 0 < hz <= 20):
        raise ConfigError(f"hz must be in (0, 20] (nuScenes lidar runs at 20 Hz), got {hz!r}")
    tables = _Tables.load(dataroot, version)
    by_name = {s["name"]: s for s in tables.scenes}
    if scenes is None:
        names = sorted(by_name)
    else:
        unknown = [s for s in scenes if s not in by_name]
        if unknown:
            raise DataError(f"{tables.root / version / 'scene.json'}: no scene named {unknown}; "
                            f"{version} has {sorted(by_name)[:10]}{' ...' if len(by_name) > 10 else ''}")
        names = sorted(set(scenes))
    root = Path(out) / "logs"
    written = []
    t0 = time.perf_counter()
    for name in tqdm(names, desc=f"nuScenes {version} -> drive logs", unit="scene", disable=not progress):
        folder = root / name
        _convert_scene(tables, by_name[name], folder, hz)
        written.append(folder)
    log.info("wrote %d drive logs to %s (%.1f MB) in %.1f s", len(written), root,
             sum(_folder_bytes(p) for p in written) / 1e6, time.perf_counter() - t0)
    return written
