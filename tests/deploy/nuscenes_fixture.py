"""A tiny nuScenes release written in the real v1.0 table format and file layout, for tests.

Two scenes ("scene-0001": straight then a 90 deg left turn; "scene-0002": a 90 deg right turn
through yaw = -pi, with a hole in its lidar sweeps), keyframes exactly 0.5 s apart, LIDAR_TOP sweeps
at 20 Hz (a few ms of jitter off the keyframes), CAM_FRONT at 12 Hz, CAM_BACK at the keyframes.
Every sweep holds a point fixed in the sensor frame (intensity 5), a point fixed in the world
(intensity 7) and filler points. CAM_FRONT frame j is a solid RGB image (220, 10 + 2 * (j % 100), 30).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

LIDAR_T = (0.94, 0.0, 1.84)  # m, sensor -> ego
LIDAR_YAW, LIDAR_PITCH = -math.pi / 2, 0.02  # rad
SENSOR_POINT = (10.0, 2.0, -1.5)  # m, in the LIDAR_TOP frame, in every sweep
CAM_W, CAM_H = 64, 36
SPEED = 5.0  # m/s


def token(*parts: Any) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def quat_yaw_pitch(yaw: float, pitch: float = 0.0) -> list[float]:
    """[w, x, y, z] of Rz(yaw) @ Ry(pitch) (Hamilton product qz * qy)."""
    cz, sz, cy, sy = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    return [cz * cy, -sz * sy, cz * sy, sz * cy]


@dataclass
class SceneSpec:
    name: str
    first_us: int
    keyframes: int
    start: tuple[float, float, float]  # world x, y, yaw
    turn: tuple[float, float, float]  # start s, end s, total yaw change rad
    landmark: tuple[float, float, float]  # world point, m
    lidar_hole_s: tuple[float, float] | None = None  # sweeps strictly inside are not recorded
    instances: list[dict[str, Any]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return 0.5 * (self.keyframes - 1)

    def pose(self, t_s: np.ndarray) -> np.ndarray:
        """Ego world [x, y, yaw] (n, 3) at times (n,) s after the first keyframe."""
        dense = np.linspace(-1.0, self.duration_s + 1.0, 20001)  # (D,)
        a, b, total = self.turn
        yaw = self.start[2] + total * np.clip((dense - a) / (b - a), 0.0, 1.0)  # (D,)
        step = dense[1] - dense[0]
        vx, vy = SPEED * np.cos(yaw), SPEED * np.sin(yaw)
        x = np.concatenate([[0.0], np.cumsum((vx[1:] + vx[:-1]) / 2 * step)])
        y = np.concatenate([[0.0], np.cumsum((vy[1:] + vy[:-1]) / 2 * step)])
        zero = np.searchsorted(dense, 0.0)
        x, y = x - x[zero] + self.start[0], y - y[zero] + self.start[1]
        t_s = np.asarray(t_s, np.float64)
        return np.stack([np.interp(t_s, dense, x), np.interp(t_s, dense, y), np.interp(t_s, dense, yaw)], axis=-1)


def default_scenes() -> list[SceneSpec]:
    a = SceneSpec("scene-0001", 1532402927647951, 17, (400.0, 1100.0, 0.3), (2.0, 4.0, math.pi / 2),
                  (430.0, 1120.0, 1.0))
    a.instances = [
        # A moving car whose yaw crosses +-pi between keyframes 1 and 2.
        {"name": "car", "category": "vehicle.car", "size": [1.9, 4.5, 1.6], "keys": list(range(17)),
         "xy": lambda k: (410.0 + 2.0 * k, 1095.0 + 0.7 * k * k), "yaw": lambda k: 2.95 + 0.1 * k,
         "attrs": lambda k: ["vehicle.moving"], "cls": "car"},
        {"name": "bus", "category": "vehicle.bus.rigid", "size": [2.9, 11.0, 3.4], "keys": list(range(17)),
         "xy": lambda k: (450.0, 1080.0), "yaw": lambda k: -0.4, "attrs": lambda k: ["vehicle.parked"], "cls": "truck"},
        # Appears late (keyframe 4), stopped then moving.
        {"name": "moto", "category": "vehicle.motorcycle", "size": [0.8, 2.1, 1.5], "keys": list(range(4, 11)),
         "xy": lambda k: (420.0 + (0.0 if k < 7 else 3.0 * (k - 6)), 1110.0), "yaw": lambda k: 0.0,
         "attrs": lambda k: ["cycle.with_rider", "vehicle.stopped" if k < 7 else "vehicle.moving"], "cls": "two_wheeler"},
        {"name": "walker", "category": "human.pedestrian.adult", "size": [0.6, 0.7, 1.8], "keys": list(range(17)),
         "xy": lambda k: (405.0, 1102.0 + 0.5 * k), "yaw": lambda k: 1.57, "attrs": lambda k: ["pedestrian.moving"],
         "cls": None},
    ]
    b = SceneSpec("scene-0002", 1533151603547590, 13, (-120.0, 650.0, -2.9), (1.5, 3.0, -math.pi / 2),
                  (-140.0, 640.0, 0.5), lidar_hole_s=(2.0, 2.5))
    b.instances = [
        # No attribute: the state comes from the speed (3 m/s -> dynamic).
        {"name": "bike", "category": "vehicle.bicycle", "size": [0.6, 1.8, 1.2], "keys": list(range(13)),
         "xy": lambda k: (-125.0 - 1.5 * k, 652.0), "yaw": lambda k: math.pi, "attrs": lambda k: [],
         "cls": "two_wheeler", "state": "dynamic"},
        {"name": "trailer", "category": "vehicle.trailer", "size": [2.5, 12.0, 3.8], "keys": list(range(13)),
         "xy": lambda k: (-150.0, 660.0), "yaw": lambda k: 0.2, "attrs": lambda k: [], "cls": "truck",
         "state": "stopped"},
        # One lone annotation: seen at exactly one tick.
        {"name": "police", "category": "vehicle.emergency.police", "size": [2.0, 4.9, 1.7], "keys": [3],
         "xy": lambda k: (-130.0, 645.0), "yaw": lambda k: -1.0, "attrs": lambda k: ["vehicle.stopped"], "cls": "car"},
        # Annotated at 0, 1 then 4, 5: 1.5 s hole, longer than the reader bridges.
        {"name": "gapcar", "category": "vehicle.car", "size": [1.8, 4.2, 1.5], "keys": [0, 1, 4, 5],
         "xy": lambda k: (-135.0 + k, 655.0), "yaw": lambda k: 0.1 * k, "attrs": lambda k: ["vehicle.moving"],
         "cls": "car"},
    ]
    return [a, b]


def _rot_lidar() -> np.ndarray:
    cz, sz, cp, sp = math.cos(LIDAR_YAW), math.sin(LIDAR_YAW), math.cos(LIDAR_PITCH), math.sin(LIDAR_PITCH)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return rz @ ry


def lidar_sensor_to_ego(p: np.ndarray) -> np.ndarray:
    """Sensor-frame points (..., 3) -> ego frame, from explicit rotation matrices (not quaternions)."""
    return np.asarray(p, np.float64) @ _rot_lidar().T + np.asarray(LIDAR_T)


def _write_jpg(path: Path, rgb: tuple[int, int, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((CAM_H, CAM_W, 3), np.uint8)
    img[:] = rgb
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def write_nuscenes_fixture(root: str | Path, version: str = "v1.0-mini",
                           specs: list[SceneSpec] | None = None) -> list[SceneSpec]:
    """Write the tables under root/version and the blobs under root/samples, root/sweeps. Returns the specs."""
    root = Path(root)
    specs = default_scenes() if specs is None else specs
    rng = np.random.default_rng(0)
    t: dict[str, list[dict[str, Any]]] = {k: [] for k in (
        "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
        "instance", "category", "attribute", "log", "map", "visibility")}
    for channel, modality in (("LIDAR_TOP", "lidar"), ("CAM_FRONT", "camera"), ("CAM_BACK", "camera")):
        t["sensor"].append({"token": token("sensor", channel), "channel": channel, "modality": modality})
    categories = sorted({i["category"] for s in specs for i in s.instances})
    t["category"] = [{"token": token("cat", c), "name": c, "description": c} for c in categories]
    attributes = sorted({a for s in specs for i in s.instances for k in i["keys"] for a in i["attrs"](k)})
    t["attribute"] = [{"token": token("attr", a), "name": a, "description": a} for a in attributes]
    t["visibility"] = [{"token": str(v), "level": lvl, "description": lvl}
                       for v, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], start=1)]
    rot_lidar = _rot_lidar()

    for s in specs:
        log_tok, scene_tok = token("log", s.name), token("scene", s.name)
        t["log"].append({"token": log_tok, "logfile": f"n015-{s.name}", "vehicle": "n015",
                         "date_captured": "2018-07-24", "location": "singapore-onenorth"})
        t["map"].append({"token": token("map", s.name), "log_tokens": [log_tok], "category": "semantic_prior",
                         "filename": f"maps/{token('mapfile', s.name)}.png"})
        cal = {
            "LIDAR_TOP": {"token": token("cal", s.name, "LIDAR_TOP"), "sensor_token": token("sensor", "LIDAR_TOP"),
                          "translation": list(LIDAR_T), "rotation": quat_yaw_pitch(LIDAR_YAW, LIDAR_PITCH),
                          "camera_intrinsic": []},
            "CAM_FRONT": {"token": token("cal", s.name, "CAM_FRONT"), "sensor_token": token("sensor", "CAM_FRONT"),
                          "translation": [1.7, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5],
                          "camera_intrinsic": [[50.6, 0.0, 32.6], [0.0, 50.6, 19.6], [0.0, 0.0, 1.0]]},
            "CAM_BACK": {"token": token("cal", s.name, "CAM_BACK"), "sensor_token": token("sensor", "CAM_BACK"),
                         "translation": [0.0, 0.0, 1.5], "rotation": [0.5, 0.5, 0.5, 0.5],
                         "camera_intrinsic": [[40.0, 0.0, 32.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]]},
        }
        t["calibrated_sensor"].extend(cal.values())
        key_us = [s.first_us + 500_000 * k for k in range(s.keyframes)]
        sample_toks = [token("sample", s.name, k) for k in range(s.keyframes)]
        for k, (ts, tok) in enumerate(zip(key_us, sample_toks)):
            t["sample"].append({"token": tok, "timestamp": ts, "scene_token": scene_tok,
                                "prev": sample_toks[k - 1] if k else "",
                                "next": sample_toks[k + 1] if k + 1 < s.keyframes else ""})
        t["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": s.keyframes,
                           "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                           "name": s.name, "description": f"fixture {s.name}"})

        def nearest_sample(ts: int) -> str:
            return sample_toks[int(np.argmin(np.abs(np.array(key_us) - ts)))]

        # Sweeps: (timestamp, is key) per channel.
        lidar = []
        for j in range(20 * (s.keyframes - 1) // 2 + 1):
            key = j % 10 == 0
            ts = s.first_us + 50_000 * j + (0 if key else ((j * 37) % 7 - 3) * 1000)
            rel = (ts - s.first_us) / 1e6
            if s.lidar_hole_s and s.lidar_hole_s[0] < rel < s.lidar_hole_s[1]:
                continue
            lidar.append((ts, key))
        cams = [(s.first_us + round(j * 1e6 / 12) + 8000, False) for j in range(int(12 * s.duration_s) + 1)]
        cams = [(ts, any(abs(ts - k) < 42_000 for k in key_us)) for ts, _ in cams]
        backs = [(k + 9000, True) for k in key_us]
        for channel, stream in (("LIDAR_TOP", lidar), ("CAM_FRONT", cams), ("CAM_BACK", backs)):
            toks = [token("sd", s.name, channel, j) for j in range(len(stream))]
            poses = s.pose((np.array([ts for ts, _ in stream]) - s.first_us) / 1e6)  # (S, 3)
            for j, ((ts, key), tok, pose) in enumerate(zip(stream, toks, poses)):
                ego_tok = token("ego", s.name, channel, j)
                t["ego_pose"].append({"token": ego_tok, "timestamp": ts, "translation": [pose[0], pose[1], 0.0],
                                      "rotation": quat_yaw_pitch(pose[2])})
                folder = "samples" if key else "sweeps"
                ext = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
                filename = f"{folder}/{channel}/n015-{s.name}__{channel}__{ts}.{ext}"
                t["sample_data"].append({
                    "token": tok, "sample_token": nearest_sample(ts), "ego_pose_token": ego_tok,
                    "calibrated_sensor_token": cal[channel]["token"], "timestamp": ts,
                    "fileformat": "pcd" if channel == "LIDAR_TOP" else "jpg", "is_key_frame": key,
                    "height": 0 if channel == "LIDAR_TOP" else CAM_H, "width": 0 if channel == "LIDAR_TOP" else CAM_W,
                    "filename": filename, "prev": toks[j - 1] if j else "",
                    "next": toks[j + 1] if j + 1 < len(toks) else ""})
                path = root / filename
                if channel == "LIDAR_TOP":
                    c, sn = math.cos(pose[2]), math.sin(pose[2])
                    d = np.array(s.landmark[:2]) - pose[:2]
                    ego = np.array([c * d[0] + sn * d[1], -sn * d[0] + c * d[1], s.landmark[2]])
                    landmark = rot_lidar.T @ (ego - np.array(LIDAR_T))  # ego -> sensor
                    filler = rng.uniform([-40, -40, -2], [40, 40, 2], size=(30, 3))
                    pts = np.concatenate([
                        np.array([[*SENSOR_POINT, 5.0, 3.0], [*landmark, 7.0, 9.0]]),
                        np.concatenate([filler, np.ones((30, 1)), rng.integers(0, 32, (30, 1))], axis=1)])
                    path.parent.mkdir(parents=True, exist_ok=True)
                    pts.astype(np.float32).tofile(path)
                elif channel == "CAM_FRONT":
                    _write_jpg(path, (220, 10 + 2 * (j % 100), 30))
                else:
                    _write_jpg(path, (20, 20, 220))

        for inst in s.instances:
            inst_tok = token("inst", s.name, inst["name"])
            inst["token"] = inst_tok
            ann_toks = [token("ann", s.name, inst["name"], k) for k in inst["keys"]]
            t["instance"].append({"token": inst_tok, "category_token": token("cat", inst["category"]),
                                  "nbr_annotations": len(ann_toks), "first_annotation_token": ann_toks[0],
                                  "last_annotation_token": ann_toks[-1]})
            for n, (k, tok) in enumerate(zip(inst["keys"], ann_toks)):
                x, y = inst["xy"](k)
                t["sample_annotation"].append({
                    "token": tok, "sample_token": sample_toks[k], "instance_token": inst_tok,
                    "visibility_token": "4", "attribute_tokens": [token("attr", a) for a in inst["attrs"](k)],
                    "translation": [x, y, 1.0], "size": list(inst["size"]),
                    "rotation": quat_yaw_pitch(inst["yaw"](k)),
                    "prev": ann_toks[n - 1] if n else "", "next": ann_toks[n + 1] if n + 1 < len(ann_toks) else "",
                    "num_lidar_pts": 12, "num_radar_pts": 1})

    vdir = root / version
    vdir.mkdir(parents=True, exist_ok=True)
    for name, rows in t.items():
        (vdir / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return specs
