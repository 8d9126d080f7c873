"""Drive logs as ROS 2 bags: ``plop-data to-bag --data DIR --out BAGS [--storage mcap|sqlite3] [--image raw|jpeg]``.

Each scene becomes one rosbag2 folder ``BAGS/<scene>/`` (``metadata.yaml`` and ``<scene>.mcap`` or
``.db3``), written with ``rosbags`` and standard messages on the topics of :class:`BagTopics`
(Autoware's names by default), every message stamped (header and log time) with its frame's
timestamp:

- ``sensor_msgs/Image`` rgb8 (``--image raw``, the log's JPEG decoded) or ``CompressedImage`` (the log's
  JPEG bytes as they are, on ``<camera topic>/compressed``), frame ``camera_front``, and
  ``sensor_msgs/CameraInfo`` from the log's intrinsics on ``<camera namespace>/camera_info``;
- ``sensor_msgs/PointCloud2`` x, y, z, intensity float32 in the vehicle frame;
- ``nav_msgs/Odometry`` (map -> vehicle, twist from the next pose) and the same on ``/tf``; the camera
  mount on ``/tf_static``;
- ``autoware_perception_msgs/TrackedObjects`` in the map frame: UUIDs that carry the log's track ids
  (:func:`plop_runtime.rosbag.decode.uuid_of_track`), labels CAR / TRUCK / MOTORCYCLE for car /
  truck / two-wheeler, bounding boxes, twists from the track's next position, ``is_stationary`` for
  parked and stopped; the exact states on ``plop_msgs/ObjectStates``;
- the command as ``std_msgs/String``, and ``/plop/drive_info`` (JSON: the scene, source, commands).

Read back by :class:`plop_runtime.rosbag.BagReader` with the same topics, the frames are the drive
log's own (``tests/deploy/test_to_bag.py``): the round trip is exact up to float64 rounding.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from plop_runtime.config import AGENT_CLASSES
from plop_runtime.errors import DataError
from plop_runtime.geometry import ego_to_world, wrap_angle
from plop_runtime.logs import DriveLog
from plop_runtime.rosbag import msgs
from plop_runtime.rosbag.decode import uuid_of_track
from plop_runtime.rosbag.reader import DRIVE_INFO_TOPIC
from plop_runtime.rosbag.tf import quaternion_of_matrix
from plop_runtime.rosbag.topics import BagTopics
from plop_runtime.tools.predict_cli import split_scenes

log = logging.getLogger(__name__)

STORAGES = ("mcap", "sqlite3")
IMAGES = ("raw", "jpeg")
CAMERA_FRAME = "camera_front"
HEIGHTS = {"two_wheeler": 1.5, "car": 1.6, "truck": 3.0}  # m, the boxes' heights (the logs have none)
# The camera's optical frame (x right, y down, z forward) in the vehicle frame (x forward, y left, z up).
OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _camera_info_topic(camera_topic: str) -> str:
    return camera_topic.rsplit("/", 1)[0] + "/camera_info"


def _velocities(poses: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Forward-difference velocities (F, 3) of world poses [x, y, yaw] (the last frame repeats the one before)."""
    v = np.zeros_like(poses)
    if len(t) > 1:
        d = np.diff(poses, axis=0)
        d[:, 2] = wrap_angle(d[:, 2])
        v[:-1] = d / np.diff(t)[:, None]
        v[-1] = v[-2]
    return v


class _BagWriter:
    """A rosbag2 written inside a hidden folder beside ``folder`` and renamed into place when complete."""

    def __init__(self, folder: Path, storage: str) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.folder = folder
        self.tmp = folder.parent / f".{folder.name}.partial"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(self.tmp / folder.name, version=9, storage_plugin=plugin)  # files named after the folder
        self.writer.open()
        self.store = msgs.typestore()
        self.conns: dict[str, Any] = {}
        self.count = 0

    def add(self, topic: str, msgtype: str) -> None:
        self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)

    def write(self, topic: str, stamp_ns: int, message: Any) -> None:
        self.writer.write(self.conns[topic], stamp_ns, self.store.serialize_cdr(message, message.__msgtype__))
        self.count += 1

    def commit(self) -> None:
        self.writer.close()
        if self.folder.exists():
            shutil.rmtree(self.folder)
        (self.tmp / self.folder.name).rename(self.folder)
        self.tmp.rmdir()

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def log_to_bag(drive_log: DriveLog, folder: str | Path, topics: BagTopics | None = None, storage: str = "mcap",
               image: str = "raw") -> dict[str, Any]:
    """Write one drive log as the rosbag2 folder ``folder`` (module docstring). Returns {scene, path, messages, bytes}."""
    if storage not in STORAGES:
        raise DataError(f"storage {storage!r}: expected one of {STORAGES}")
    if image not in IMAGES:
        raise DataError(f"image {image!r}: expected one of {IMAGES}")
    topics = topics or BagTopics()
    if not topics.camera or not topics.objects or not topics.command:
        raise DataError("to-bag writes every sensor of the drive log: the topics file must name camera, objects and "
                        "command topics")
    msgs.require_rosbags()
    m = msgs.messages()
    T = m.types
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    camera_topic = topics.camera + ("/compressed" if image == "jpeg" else "")
    bag = _BagWriter(folder, storage)
    try:
        for topic, kind in ((DRIVE_INFO_TOPIC, msgs.STRING), (topics.tf_static or "/tf_static", msgs.TF_MESSAGE),
                            ("/tf", msgs.TF_MESSAGE), (topics.pose, msgs.ODOMETRY),
                            (camera_topic, msgs.IMAGE if image == "raw" else msgs.COMPRESSED_IMAGE),
                            (_camera_info_topic(topics.camera), msgs.CAMERA_INFO), (topics.lidar, msgs.POINT_CLOUD),
                            (topics.objects, msgs.TRACKED_OBJECTS), (topics.object_states, msgs.OBJECT_STATES),
                            (topics.command, msgs.STRING)):
            if topic and topic not in bag.conns:
                bag.add(topic, kind)
        _write_log(bag, drive_log, topics, m, T, camera_topic, image)
        bag.commit()
    except BaseException:
        bag.abort()
        raise
    size = sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
    return {"scene": drive_log.scene, "path": str(folder), "messages": bag.count, "bytes": size}


def _write_log(bag: _BagWriter, drive_log: DriveLog, topics: BagTopics, m: Any, T: Any, camera_topic: str,
               image: str) -> None:
    stamps = [int(round(float(t) * 1e9)) for t in drive_log.timestamp]
    if stamps and min(stamps) < 0:
        raise DataError(f"{drive_log.folder}: negative timestamps cannot be ROS stamps")
    poses = np.asarray(drive_log.ego_pose, np.float64)
    velocity = _velocities(poses, np.asarray(drive_log.timestamp, np.float64))
    base, world = topics.base_frame, topics.map_frame
    first = stamps[0] if stamps else 0
    info = {"scene": drive_log.scene, "source": drive_log.meta.get("source"), "frames": drive_log.num_frames,
            "commands": list(drive_log.commands), "hz": drive_log.meta.get("hz"), "camera": drive_log.meta.get("camera")}
    bag.write(DRIVE_INFO_TOPIC, first, T[msgs.STRING](data=json.dumps(info)))
    cam = drive_log.meta.get("camera") or {}
    mount = m.make("geometry_msgs/msg/TransformStamped", header=m.header(first, base), child_frame_id=CAMERA_FRAME)
    qx, qy, qz, qw = quaternion_of_matrix(OPTICAL)
    mount.transform = T["geometry_msgs/msg/Transform"](translation=m.vector3(0.0, 0.0, float(cam.get("height_m", 1.5))),
                                                       rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
    bag.write(topics.tf_static or "/tf_static", first, T[msgs.TF_MESSAGE](transforms=[mount]))
    tracks = _track_world(drive_log, poses)
    intensity = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
                 for i, n in enumerate(("x", "y", "z", "intensity"))]
    for i, stamp in enumerate(stamps):
        x, y, yaw = poses[i]
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, wz = velocity[i]
        odom = m.make(msgs.ODOMETRY, header=m.header(stamp, world), child_frame_id=base)
        odom.pose.pose = m.pose(x, y, 0.0, yaw)
        odom.twist.twist.linear = m.vector3(c * vx + s * vy, -s * vx + c * vy)
        odom.twist.twist.angular = m.vector3(0.0, 0.0, wz)
        bag.write(topics.pose, stamp, odom)
        tf = m.make("geometry_msgs/msg/TransformStamped", header=m.header(stamp, world), child_frame_id=base)
        p = odom.pose.pose
        tf.transform = T["geometry_msgs/msg/Transform"](translation=m.vector3(p.position.x, p.position.y, p.position.z),
                                                        rotation=p.orientation)
        if topics.pose != "/tf":
            bag.write("/tf", stamp, T[msgs.TF_MESSAGE](transforms=[tf]))
        _write_camera(bag, drive_log, i, stamp, m, T, camera_topic, image, cam, topics)
        points = np.ascontiguousarray(drive_log.lidar(i), np.float32)
        if points.ndim != 2 or points.shape[1] not in (3, 4):
            raise DataError(f"{drive_log.folder}: lidar sweep {i} has shape {points.shape}, expected (M, 3) or (M, 4)")
        if points.shape[1] == 3:
            points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], 1)
        cloud = T[msgs.POINT_CLOUD](header=m.header(stamp, base), height=1, width=len(points), fields=intensity,
                                    is_bigendian=False, point_step=16, row_step=16 * len(points),
                                    data=points.view(np.uint8).reshape(-1), is_dense=False)
        bag.write(topics.lidar, stamp, cloud)
        objects, states = _objects(drive_log, i, stamp, poses[i], tracks, m, T, world)
        bag.write(topics.objects, stamp, objects)
        if topics.object_states:
            bag.write(topics.object_states, stamp, states)
        bag.write(topics.command, stamp, T[msgs.STRING](data=drive_log.commands[int(drive_log.command[i])]))


def _write_camera(bag: _BagWriter, drive_log: DriveLog, i: int, stamp: int, m: Any, T: Any, camera_topic: str,
                  image: str, cam: dict, topics: BagTopics) -> None:
    path = drive_log.folder / "camera" / f"{i:06d}.jpg"
    if not path.is_file():
        return  # the frame was recorded without its image: the bag lacks it too
    header = m.header(stamp, CAMERA_FRAME)
    if image == "jpeg":
        data = np.frombuffer(path.read_bytes(), np.uint8)
        bag.write(camera_topic, stamp, T[msgs.COMPRESSED_IMAGE](header=header, format="jpeg", data=data))
        h = w = None
    else:
        rgb = drive_log.image(i)
        h, w = rgb.shape[:2]
        bag.write(camera_topic, stamp, T[msgs.IMAGE](header=header, height=h, width=w, encoding="rgb8", is_bigendian=0,
                                                     step=3 * w, data=np.ascontiguousarray(rgb).reshape(-1)))
    if {"fx", "fy", "cx", "cy"} <= set(cam):
        if h is None:
            h, w = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8).shape
            h, w = int(cam.get("height", h * 8)), int(cam.get("width", w * 8))
        k = np.array([cam["fx"], 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0])
        p = np.array([cam["fx"], 0.0, cam["cx"], 0.0, 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 0.0, 1.0, 0.0])
        info = m.make(msgs.CAMERA_INFO, header=header, height=int(h), width=int(w), distortion_model="plumb_bob",
                      d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=p)
        bag.write(_camera_info_topic(topics.camera), stamp, info)


def _track_world(drive_log: DriveLog, poses: np.ndarray) -> dict[int, dict[int, tuple[float, float, float]]]:
    """frame -> track id -> world (x, y, yaw) of every detection."""
    out: dict[int, dict[int, tuple[float, float, float]]] = {}
    for i in range(drive_log.num_frames):
        det = drive_log.detections(i)
        if len(det) and int(np.min(det.track_id)) < 0:
            raise DataError(f"{drive_log.folder}: frame {i} has a negative track id; bags carry ids in UUIDs as "
                            "non-negative 63-bit numbers")
        xy = ego_to_world(det.box[:, :2], poses[i]).reshape(-1, 2)
        yaw = wrap_angle(det.box[:, 2] + poses[i][2])
        out[i] = {int(k): (float(a), float(b), float(c)) for k, a, b, c in zip(det.track_id, xy[:, 0], xy[:, 1], yaw)}
    return out


def _objects(drive_log: DriveLog, i: int, stamp: int, pose: np.ndarray, tracks: dict, m: Any, T: Any,
             world_frame: str) -> tuple[Any, Any]:
    det = drive_log.detections(i)
    now, following, previous = tracks[i], tracks.get(i + 1, {}), tracks.get(i - 1, {})
    t = drive_log.timestamp
    objects, uuids = [], []
    for n, track in enumerate(np.asarray(det.track_id).tolist()):
        cls = AGENT_CLASSES[int(det.cls[n])]
        x, y, yaw = now[track]
        if track in following:  # forward difference; backward at a track's last frame; 0 seen once
            (ax, ay, _), (bx, by), dt = following[track], (x, y), float(t[i + 1] - t[i])
        elif track in previous:
            (ax, ay), (bx, by, _), dt = (x, y), previous[track], float(t[i] - t[i - 1])
        else:
            ax = ay = bx = by = 0.0
            dt = 1.0
        v = ((ax - bx) / dt, (ay - by) / dt)
        c, s = math.cos(yaw), math.sin(yaw)
        kin = m.make("autoware_perception_msgs/msg/TrackedObjectKinematics", orientation_availability=2,
                     is_stationary=int(det.state[n]) != 2)
        kin.pose_with_covariance.pose = m.pose(x, y, 0.5 * HEIGHTS[cls], yaw)
        kin.twist_with_covariance.twist.linear = m.vector3(c * v[0] + s * v[1], -s * v[0] + c * v[1])
        uuid = uuid_of_track(track)
        uuids.append(m.uuid(uuid))
        length, width = float(det.box[n, 3]), float(det.box[n, 4])
        objects.append(T["autoware_perception_msgs/msg/TrackedObject"](
            object_id=m.uuid(uuid), existence_probability=1.0,
            classification=[T["autoware_perception_msgs/msg/ObjectClassification"](
                label=msgs.CLASS_TO_LABEL[int(det.cls[n])], probability=1.0)],
            kinematics=kin, shape=m.make("autoware_perception_msgs/msg/Shape", type=0,
                                         dimensions=m.vector3(length, width, HEIGHTS[cls]))))
    header = m.header(stamp, world_frame)
    states = T[msgs.OBJECT_STATES](header=header, object_ids=uuids, states=np.asarray(det.state, np.uint8))
    return T[msgs.TRACKED_OBJECTS](header=header, objects=objects), states


def dataset_to_bags(data: str | Path, out: str | Path, *, split: str | None = None, topics: BagTopics | None = None,
                    storage: str = "mcap", image: str = "raw", progress: bool = True) -> dict[str, Any]:
    """Every drive log of ``split`` (all when None or unknown) as ``out/<scene>/``. Returns a summary."""
    started = time.perf_counter()
    logs, _ = split_scenes(Path(data), split)
    out = Path(out)
    written = []
    for drive_log in tqdm(logs, desc="to-bag", unit="scene", disable=not progress):
        written.append(log_to_bag(drive_log, out / drive_log.scene, topics, storage=storage, image=image))
    seconds = time.perf_counter() - started
    total = sum(w["bytes"] for w in written)
    log.info("to-bag: %d scenes in %.1f s, %.1f MB under %s", len(written), seconds, total / 1e6, out)
    return {"bags": written, "storage": storage, "image": image, "bytes": total, "seconds": round(seconds, 3)}
