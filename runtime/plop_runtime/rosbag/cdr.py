"""CDR encoders for the two large messages of every predicted tick, from numpy arrays.

A tick's ``PredictedObjects`` holds (1 + N) x K paths of 41 poses and its ``MarkerArray`` as many
lines: built as rosbags message objects and serialised by its generic serialiser, they cost about
80 ms a tick (a Python object per pose), more than the model. These encoders write the same bytes
(little-endian CDR, the encapsulation ROS 2 records: alignment of each value to its size, counted
from after the 4-byte header) with the pose blocks copied from arrays, in 1-2 ms.
``tests/runtime/test_rosbag.py`` checks them byte for byte against rosbags' serialiser on the
definitions of :mod:`plop_runtime.rosbag.msgs`.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, field

import numpy as np

_HEADER = b"\x00\x01\x00\x00"  # CDR_LE
_ZERO36 = bytes(36 * 8)


class CdrBuffer:
    """Appends CDR values with their alignment."""

    def __init__(self) -> None:
        self.buf = bytearray(_HEADER)

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += bytes(pad)

    def u8(self, v: int) -> None:
        self.buf.append(v & 0xFF)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", v)

    def f32(self, v: float) -> None:
        self.align(4)
        self.buf += struct.pack("<f", v)

    def f64s(self, values: np.ndarray | bytes) -> None:
        """float64 values (any shape, C order), or their bytes."""
        self.align(8)
        self.buf += values if isinstance(values, bytes) else np.ascontiguousarray(values, "<f8").tobytes()

    def string(self, s: str) -> None:
        data = s.encode()
        self.u32(len(data) + 1)
        self.buf += data + b"\x00"

    def time(self, stamp_ns: int) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.i32(sec)
        self.u32(nanosec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.time(stamp_ns)
        self.string(frame_id)

    def bytes(self) -> bytes:
        return bytes(self.buf)


@dataclass
class ObjectRecord:
    """One ``PredictedObject``: uuid (16 bytes), existence probability, classification (label, probability)
    pairs, initial pose (7,) [x, y, z, qx, qy, qz, qw], twist (6,) and acceleration (6,) [linear, angular]
    (covariances zero), paths (K, n, 7) poses, the paths' time step (ns) and confidences (K,), shape type,
    footprint (m, 3) float32 and dimensions (3,)."""

    uuid: bytes
    existence: float
    labels: tuple[tuple[int, float], ...]
    pose: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    paths: np.ndarray
    step_ns: int
    confidences: np.ndarray
    shape_type: int = 0
    dimensions: tuple[float, float, float] = (0.0, 0.0, 0.0)
    footprint: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


def predicted_objects(stamp_ns: int, frame_id: str, objects: list[ObjectRecord]) -> bytes:
    """CDR of ``autoware_perception_msgs/PredictedObjects``."""
    b = CdrBuffer()
    b.header(stamp_ns, frame_id)
    b.u32(len(objects))
    for o in objects:
        b.buf += o.uuid  # uint8[16]: no alignment
        b.f32(o.existence)
        b.u32(len(o.labels))
        for label, probability in o.labels:
            b.u8(label)
            b.f32(probability)
        b.f64s(o.pose)
        b.buf += _ZERO36
        b.f64s(o.twist)
        b.buf += _ZERO36
        b.f64s(o.accel)
        b.buf += _ZERO36
        paths = np.ascontiguousarray(o.paths, "<f8")  # (K, n, 7)
        b.u32(len(paths))
        if len(paths):
            sec, nanosec = divmod(int(o.step_ns), 1_000_000_000)
            b.u32(paths.shape[1])
            b.f64s(paths[0].tobytes())
            b.buf += struct.pack("<iIf", sec, nanosec, float(o.confidences[0]))
            b.buf += _path_block(paths[1:], sec, nanosec, o.confidences[1:])
        b.u8(o.shape_type)
        b.u32(len(o.footprint))
        b.buf += np.ascontiguousarray(o.footprint, "<f4").tobytes()
        b.f64s(np.asarray(o.dimensions, np.float64))
    return b.bytes()


def _path_block(paths: np.ndarray, sec: int, nanosec: int, confidences: np.ndarray) -> bytes:
    """PredictedPaths 2.. of an object in one copy: each starts 4 bytes past an 8-byte boundary (the path
    before it ends so), so its count, poses, time step and confidence lie at fixed offsets, no padding."""
    k, n = paths.shape[:2]
    if k == 0:
        return b""
    row = np.dtype({"names": ["n", "poses", "sec", "nanosec", "confidence"],
                    "formats": ["<u4", ("<f8", (n, 7)), "<i4", "<u4", "<f4"],
                    "offsets": [0, 4, 4 + 56 * n, 8 + 56 * n, 12 + 56 * n], "itemsize": 16 + 56 * n})
    block = np.zeros(k, row)
    block["n"], block["poses"], block["sec"], block["nanosec"] = n, paths, sec, nanosec
    block["confidence"] = confidences
    return block.tobytes()


@dataclass
class LineStrip:
    """One ``visualization_msgs/Marker`` LINE_STRIP: namespace, id, points (n, 3) m, width m, colour RGBA."""

    ns: str
    id: int
    points: np.ndarray
    width: float
    rgba: tuple[float, float, float, float]


_IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).tobytes()
LINE_STRIP, ADD, DELETEALL = 4, 0, 3


def _marker_head(b: CdrBuffer, stamp_ns: int, frame_id: str, ns: str, mid: int, kind: int, action: int,
                 width: float, rgba: tuple[float, float, float, float], n: int) -> None:
    """A Marker up to and including its points' count (and the alignment of the points)."""
    b.header(stamp_ns, frame_id)
    b.string(ns)
    b.i32(mid)
    b.buf += struct.pack("<ii", kind, action)
    b.f64s(_IDENTITY_POSE)
    b.buf += struct.pack("<3d4f", width, 0.0, 0.0, *rgba)  # scale, color: 8-aligned after the pose
    b.buf += struct.pack("<iIB", 0, 0, 0)  # lifetime (forever: each tick's DELETEALL clears the last), frame_locked
    b.u32(n)
    if n:
        b.align(8)


def _marker_tail(b: CdrBuffer) -> None:
    """Everything after a Marker's points, all empty: colors, texture_resource, texture (an empty
    CompressedImage), uv_coordinates, text, mesh_resource, mesh_file, mesh_use_embedded_materials."""
    b.u32(0)
    b.string("")
    b.header(0, "")
    b.string("")
    b.u32(0)
    b.u32(0)
    b.string("")
    b.string("")
    b.string("")
    b.u32(0)
    b.u8(0)


def _tail_bytes() -> bytes:
    """The tail as written after points ending 8-aligned (always: 24-byte points from an 8-aligned start)."""
    b = CdrBuffer()
    _marker_tail(b)
    return b.bytes()[4:]


_TAIL = _tail_bytes()


@functools.lru_cache(maxsize=4096)
def _line_head(start: int, frame: int, ns: int, n: int) -> struct.Struct:
    """The packing of a LINE_STRIP Marker's fields before its points, for a start offset (mod 8) and the
    frame id's and namespace's lengths: the padding of each field computed once."""
    o, fmt = start, ["<"]

    def pad(a: int) -> None:
        nonlocal o
        p = -o % a
        if p:
            fmt.append(f"{p}x")
        o += p

    for align, code, size in ((4, "iI", 8), (4, f"I{frame + 1}s", 4 + frame + 1), (4, f"I{ns + 1}s", 4 + ns + 1),
                              (4, "iii", 12), (8, "7d3d4fiIB", 56 + 24 + 16 + 8 + 1), (4, "I", 4)):
        pad(align)
        fmt.append(code)
        o += size
    if n:
        pad(8)
    return struct.Struct("".join(fmt))


def marker_array(stamp_ns: int, frame_id: str, lines: list[LineStrip]) -> bytes:
    """CDR of a ``visualization_msgs/MarkerArray`` (ROS 2 Humble's Marker): a DELETEALL, then the lines."""
    b = CdrBuffer()
    b.u32(1 + len(lines))
    _marker_head(b, stamp_ns, frame_id, "", 0, 0, DELETEALL, 0.0, (0.0, 0.0, 0.0, 0.0), 0)
    _marker_tail(b)
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    frame = frame_id.encode()
    buf = b.buf
    for line in lines:
        points = np.ascontiguousarray(line.points, "<f8")
        n = len(points)
        ns = line.ns.encode()
        head = _line_head((len(buf) - 4) % 8, len(frame), len(ns), n)
        buf += head.pack(sec, nanosec, len(frame) + 1, frame + b"\x00", len(ns) + 1, ns + b"\x00", line.id, LINE_STRIP,
                         ADD, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, line.width, 0.0, 0.0, *line.rgba, 0, 0, 0, n)
        if n:
            buf += points.tobytes()
            buf += _TAIL
        else:
            _marker_tail(b)
    return b.bytes()


class CdrReader:
    """Reads little-endian CDR values with their alignment (counted from after the 4-byte header)."""

    def __init__(self, raw: bytes | memoryview) -> None:
        self.raw = memoryview(raw)
        self.pos = 4

    def align(self, n: int) -> None:
        self.pos += -(self.pos - 4) % n

    def unpack(self, layout: struct.Struct, align: int) -> tuple:
        self.align(align)
        values = layout.unpack_from(self.raw, self.pos)
        self.pos += layout.size
        return values

    def u32(self) -> int:
        return self.unpack(_U32, 4)[0]

    def string(self) -> str:
        n = self.u32()
        text = bytes(self.raw[self.pos: self.pos + n - 1]).decode()
        self.pos += n
        return text


_U32, _F32, _F64X7, _F64X6, _U8, _TIME, _BBB, _F32X3, _F64X3 = (
    struct.Struct(f) for f in ("<I", "<f", "<7d", "<6d", "<B", "<iI", "<BBB", "<3f", "<3d"))
_COV = 36 * 8


def tracked_objects(raw: bytes | memoryview) -> tuple[int, str, list[tuple]] | None:
    """The stamp (ns), frame id and objects of a CDR ``autoware_perception_msgs/TrackedObjects``, read in place:
    per object (uuid bytes, existence, ((label, probability), ...), pose (7,), twist (6,), is_stationary,
    shape type, footprint [(x, y, z)], dimensions (3,)). None for a big-endian message (rosbags reads it);
    struct.error or ValueError when the bytes end early or disagree."""
    r = CdrReader(raw)
    if len(r.raw) < 4 or r.raw[1] != 1:
        return None
    sec, nanosec = r.unpack(_TIME, 4)
    frame = r.string()
    objects = []
    for _ in range(r.u32()):
        uuid = bytes(r.raw[r.pos: r.pos + 16])
        if len(uuid) != 16:
            raise ValueError("the message ends inside an object_id")
        r.pos += 16
        (existence,) = r.unpack(_F32, 4)
        labels = []
        for _ in range(r.u32()):
            (label,) = r.unpack(_U8, 1)
            (probability,) = r.unpack(_F32, 4)
            labels.append((label, probability))
        pose = r.unpack(_F64X7, 8)
        r.pos += _COV
        twist = r.unpack(_F64X6, 8)
        r.pos += _COV
        r.unpack(_F64X6, 8)  # the acceleration, not used
        r.pos += _COV
        _availability, stationary, shape = r.unpack(_BBB, 1)
        footprint = [r.unpack(_F32X3, 4) for _ in range(r.u32())]
        dims = r.unpack(_F64X3, 8)
        objects.append((uuid, existence, tuple(labels), pose, twist, bool(stationary), shape, footprint, dims))
    if r.pos > len(r.raw):
        raise ValueError("the message ends early")
    return sec * 1_000_000_000 + nanosec, frame, objects
