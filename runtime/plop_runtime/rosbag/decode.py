"""Sensor messages to numpy: PointCloud2 sweeps, camera images, tracked-object lists.

Each decoder takes a deserialised rosbags message and ``where`` = (topic, index, msgtype), and
raises :class:`BagMessageError` naming them when the message cannot be what it claims to be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import message_error
from .msgs import LABEL_TO_CLASS

Where = tuple[str, int, str]

# sensor_msgs/PointField datatypes -> numpy kinds.
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
# Image encodings read: channels and how to reach RGB.
IMAGE_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
                   "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB)}
COMPRESSED_FORMATS = ("jpeg", "jpg", "png")


def stamp_ns(header: object) -> int:
    """A std_msgs/Header's stamp in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pointcloud(msg: object, where: Where) -> np.ndarray:
    """(M, 4) float32 x, y, z, intensity (0 without an intensity field) of a sensor_msgs/PointCloud2.

    Any field layout and point step; fields x, y, z must exist (intensity is optional), each a single
    number of a PointField type, inside the point; the data must hold height x row_step bytes with
    row_step >= width x point_step (row padding is skipped); big-endian clouds are read as such.
    """
    names = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise message_error(*where, f"the cloud has no field {', '.join(missing)} (fields: {sorted(names) or 'none'}); "
                                    "a sweep needs x, y and z")
    step, width, height, row_step = int(msg.point_step), int(msg.width), int(msg.height), int(msg.row_step)
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if width * height == 0:
        return np.zeros((0, 4), np.float32)
    if step <= 0 or row_step < width * step or data.size != row_step * height:
        raise message_error(*where, f"sizes disagree: {data.size} data bytes for height {height} x row_step {row_step} "
                                    f"(width {width} x point_step {step} = {width * step} bytes a row); the cloud is "
                                    "truncated or its header is wrong")
    order = ">" if msg.is_bigendian else "<"
    wanted = [n for n in ("x", "y", "z", "intensity") if n in names]
    formats, offsets = [], []
    for n in wanted:
        f = names[n]
        kind = POINT_FIELD_TYPES.get(int(f.datatype))
        if kind is None or int(f.count) != 1:
            raise message_error(*where, f"field {n!r} has datatype {f.datatype} count {f.count}; expected one value of "
                                        f"a PointField type 1..8")
        size = int(kind[1])
        if int(f.offset) < 0 or int(f.offset) + size > step:
            raise message_error(*where, f"field {n!r} at offset {f.offset} ({size} bytes) lies outside the "
                                        f"{step}-byte point")
        formats.append(order + kind)
        offsets.append(int(f.offset))
    rows = data.reshape(height, row_step)[:, : width * step]
    rows = rows if row_step == width * step else np.ascontiguousarray(rows)
    points = rows.reshape(-1).view(np.dtype({"names": wanted, "formats": formats, "offsets": offsets, "itemsize": step}))
    out = np.zeros((width * height, 4), np.float32)
    for j, n in enumerate(wanted):
        out[:, j] = points[n]
    return out


def image(msg: object, where: Where) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a sensor_msgs/Image in rgb8, bgr8, rgba8, bgra8 or mono8."""
    encoding = str(msg.encoding).lower()
    if encoding not in IMAGE_ENCODINGS:
        raise message_error(*where, f"encoding {msg.encoding!r} is not supported; expected one of "
                                    f"{sorted(IMAGE_ENCODINGS)} (convert the camera stream, or record it compressed)")
    channels, conversion = IMAGE_ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or step < w * channels or data.size != step * h:
        raise message_error(*where, f"step and size disagree: {data.size} data bytes for height {h} x step {step} "
                                    f"(width {w} x {channels} channel(s) = {w * channels} bytes a row)")
    rows = data.reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if conversion is None:
        return np.ascontiguousarray(rows)
    return cv2.cvtColor(np.ascontiguousarray(rows), conversion)


def compressed_image(msg: object, where: Where) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a sensor_msgs/CompressedImage holding a JPEG or PNG."""
    fmt = str(msg.format).lower()
    if not any(k in fmt for k in COMPRESSED_FORMATS):
        raise message_error(*where, f"format {msg.format!r} is not supported; expected a JPEG or PNG image")
    bgr = cv2.imdecode(np.asarray(msg.data, np.uint8).reshape(-1), cv2.IMREAD_COLOR)
    if bgr is None:
        raise message_error(*where, f"the {fmt} data ({len(msg.data)} bytes) does not decode to an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@dataclass
class ObjectTable:
    """One TrackedObjects message as arrays (n objects), in the message's frame.

    uuid (n, 16) uint8; label (n,) int (the most probable classification; -1 for none); labels: each
    object's (label, probability) pairs as recorded; existence (n,); x, y, z, yaw (n,) m / rad;
    vx, vy, wz (n,) m/s, rad/s in that frame (the twist rotated out of the object's own frame);
    length, width, height (n,) m; shape (n,) int; stationary (n,) bool.
    """

    uuid: np.ndarray
    label: np.ndarray
    labels: list[tuple[tuple[int, float], ...]]
    existence: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    wz: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    shape: np.ndarray
    stationary: np.ndarray

    def __len__(self) -> int:
        return len(self.label)

    @property
    def vehicle(self) -> np.ndarray:
        """(n,) bool: a label the runtime takes (car, truck, bus, trailer, motorcycle, bicycle)."""
        return np.array([int(lb) in LABEL_TO_CLASS for lb in self.label], bool)


def object_rows(msg: object) -> list[tuple]:
    """A deserialised TrackedObjects' objects as :func:`plop_runtime.rosbag.cdr.tracked_objects` reads them from
    the bytes: (uuid, existence, labels, pose (7,), twist (6,), is_stationary, shape type, footprint, dimensions)."""
    rows = []
    for obj in msg.objects:
        kin = obj.kinematics
        p, tw = kin.pose_with_covariance.pose, kin.twist_with_covariance.twist
        d = obj.shape.dimensions
        rows.append((bytes(np.asarray(obj.object_id.uuid, np.uint8).reshape(-1)), float(obj.existence_probability),
                     tuple((int(c.label), float(c.probability)) for c in obj.classification),
                     (p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z,
                      p.orientation.w),
                     (tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z),
                     bool(kin.is_stationary), int(obj.shape.type), [(q.x, q.y, q.z) for q in obj.shape.footprint.points],
                     (d.x, d.y, d.z)))
    return rows


def object_table(rows: list[tuple], where: Where) -> ObjectTable:
    """An :class:`ObjectTable` of one message's objects (:func:`object_rows`)."""
    n = len(rows)
    cols = {k: np.zeros(n) for k in ("existence", "x", "y", "z", "yaw", "vx", "vy", "wz", "length", "width", "height")}
    uuid = np.zeros((n, 16), np.uint8)
    label = np.full(n, -1, np.int64)
    shape = np.zeros(n, np.int64)
    stationary = np.zeros(n, bool)
    labels: list[tuple[tuple[int, float], ...]] = []
    for i, (raw, existence, pairs, pose, twist, still, kind, footprint, dims) in enumerate(rows):
        if len(raw) != 16:
            raise message_error(*where, f"object {i}: object_id holds {len(raw)} bytes, a UUID 16")
        uuid[i] = np.frombuffer(raw, np.uint8)
        labels.append(pairs)
        if pairs:
            label[i] = max(pairs, key=lambda p: p[1])[0]
        _, _, _, qx, qy, qz, qw = pose
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        c, s = math.cos(yaw), math.sin(yaw)
        if kind == 2 and footprint:  # POLYGON: the footprint's extent
            fp = np.asarray(footprint, np.float64)
            length, width = float(np.ptp(fp[:, 0])), float(np.ptp(fp[:, 1]))
        elif kind == 1:  # CYLINDER: x is the diameter
            length = width = float(dims[0])
        else:
            length, width = float(dims[0]), float(dims[1])
        for k, v in (("existence", existence), ("x", pose[0]), ("y", pose[1]), ("z", pose[2]), ("yaw", yaw),
                     ("vx", c * twist[0] - s * twist[1]), ("vy", s * twist[0] + c * twist[1]), ("wz", twist[5]),
                     ("length", length), ("width", width), ("height", float(dims[2]))):
            cols[k][i] = v
        shape[i] = kind
        stationary[i] = still
    finite = np.isfinite(np.stack([cols[k] for k in ("x", "y", "yaw", "vx", "vy", "wz")])) if n else np.ones((6, 0), bool)
    if not finite.all():
        bad = int(np.flatnonzero(~finite.all(axis=0))[0])
        raise message_error(*where, f"object {bad}: non-finite pose or twist")
    return ObjectTable(uuid=uuid, label=label, labels=labels, shape=shape, stationary=stationary, **cols)


def tracked_objects(msg: object, where: Where) -> ObjectTable:
    """An autoware_perception_msgs/TrackedObjects message (deserialised) as an :class:`ObjectTable`."""
    return object_table(object_rows(msg), where)


TRACK_ID_MASK = (1 << 63) - 1


def track_id_of(uuid: np.ndarray | bytes) -> int:
    """The runtime track id of a UUID: the low 63 bits of its last 8 bytes, big-endian (stable for a UUID in
    every bag and process; ``plop-data to-bag`` writes UUIDs whose last 8 bytes are the drive log's id)."""
    raw = bytes(uuid) if isinstance(uuid, (bytes, bytearray)) else np.asarray(uuid, np.uint8).reshape(-1).tobytes()
    return int.from_bytes(raw[8:16], "big") & TRACK_ID_MASK


TO_BAG_UUID_PREFIX = b"plop-trk"


def uuid_of_track(track_id: int) -> bytes:
    """The UUID ``plop-data to-bag`` gives a drive log's track id (the inverse of :func:`track_id_of`)."""
    return TO_BAG_UUID_PREFIX + (int(track_id) & TRACK_ID_MASK).to_bytes(8, "big")
