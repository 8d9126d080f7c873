"""Rigid transforms as ROS records them: quaternions, the tf tree, the ego pose over time.

A ``geometry_msgs/Transform`` from frame ``parent`` (``header.frame_id``) to ``child``
(``child_frame_id``) gives the child's pose in the parent: ``p_parent = R p_child + t``. The
:class:`TransformTree` holds the static edges (``/tf_static``) and the time-stamped ones (``/tf``)
and composes chains; :class:`PoseTrack` is the ego's map pose over time, interpolated between
samples (position linearly, yaw along the shorter arc) at most a tolerance apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import BagError


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """The heading (rotation about z, ZYX convention) of a quaternion, rad."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quaternion_of_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a quaternion (x, y, z, w), normalised first."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def quaternion_of_matrix(r: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a (3, 3) rotation (w >= 0)."""
    m = np.asarray(r, np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i], q[j], q[k] = 0.25 * s, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
    q = np.array(q)
    return q if q[3] >= 0 else -q


@dataclass(frozen=True)
class Transform:
    """``p_parent = rotation @ p_child + translation``; rotation (3, 3), translation (3,) m."""

    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def identity() -> "Transform":
        return Transform(np.eye(3), np.zeros(3))

    @staticmethod
    def from_msg(translation: object, rotation: object) -> "Transform":
        """From a geometry_msgs Vector3 / Point and Quaternion."""
        q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], np.float64)
        return Transform(rotation_matrix(q), np.array([translation.x, translation.y, translation.z], np.float64))

    def __matmul__(self, other: "Transform") -> "Transform":
        """``self`` after ``other``: T_a_c = T_a_b @ T_b_c."""
        return Transform(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def inverse(self) -> "Transform":
        rt = self.rotation.T
        return Transform(rt, -rt @ self.translation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points (M, 3) of the child frame in the parent frame."""
        return points @ self.rotation.T + self.translation

    @property
    def yaw(self) -> float:
        return math.atan2(self.rotation[1, 0], self.rotation[0, 0])


def _interpolate(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], w: float) -> Transform:
    """Translation linearly, rotation by normalised quaternion interpolation (the shorter way)."""
    (ta, qa), (tb, qb) = a, b
    if float(qa @ qb) < 0:
        qb = -qb
    q = (1 - w) * qa + w * qb
    return Transform(rotation_matrix(q), (1 - w) * ta + w * tb)


@dataclass
class _Edge:
    parent: str
    static: Transform | None = None
    stamps: list[int] = field(default_factory=list)  # ns, increasing
    samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (translation, quaternion)


class TransformTree:
    """The tf tree of one bag: static edges and time-stamped edges, child -> parent."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, transform: object, stamp_ns: int | None, where: str) -> bool:
        """Record one ``geometry_msgs/TransformStamped``-like edge; ``stamp_ns`` None for a static one.

        Returns False for a repeated sample (a stamp equal to the edge's last one: skipped). Raises
        BagError for a child given two parents or a stamp older than the edge's last one (``where``
        names the message).
        """
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if not parent or not child or parent == child:
            raise BagError(f"{where}: transform from {parent!r} to {child!r} is not an edge of a tf tree")
        edge = self._edges.get(child)
        if edge is None:
            edge = self._edges[child] = _Edge(parent)
        elif edge.parent != parent:
            raise BagError(f"{where}: frame {child!r} has two parents ({edge.parent!r} and {parent!r}); a tf tree "
                           f"gives each frame one parent")
        if stamp_ns is None:
            edge.static = Transform.from_msg(transform.translation, transform.rotation)
            return True
        if edge.stamps and stamp_ns <= edge.stamps[-1]:
            if stamp_ns == edge.stamps[-1]:
                return False
            raise BagError(f"{where}: the transform {parent!r} -> {child!r} at {stamp_ns} ns is older than the one "
                           f"before it ({edge.stamps[-1]} ns): stamps go backwards; re-record or sort the bag")
        r = transform.rotation
        edge.stamps.append(int(stamp_ns))
        edge.samples.append((np.array([transform.translation.x, transform.translation.y, transform.translation.z]),
                             np.array([r.x, r.y, r.z, r.w], np.float64)))
        return True

    @property
    def frames(self) -> list[str]:
        return sorted(set(self._edges) | {e.parent for e in self._edges.values()})

    def _to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
            if len(chain) > len(self._edges) + 1:
                raise BagError(f"the tf tree has a cycle through {chain[-1]!r}")
        return chain

    def chain(self, target: str, source: str, what: str) -> tuple[list[str], list[str]]:
        """Frames from ``source`` up to the common ancestor, and from ``target`` up to it. BagError when the
        two frames are not connected, naming the frames the tree has."""
        target, source = target.lstrip("/"), source.lstrip("/")
        up_s, up_t = self._to_root(source), self._to_root(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise BagError(f"{what}: the tf tree has no transform between {target!r} and {source!r} (frames in the "
                           f"bag's tf: {self.frames or 'none'}); record /tf and /tf_static, or set frames.map / "
                           f"frames.base in the topics file")
        return up_s[: up_s.index(common) + 1], up_t[: up_t.index(common) + 1]

    def lookup(self, target: str, source: str, what: str, stamp_ns: int | None = None,
               max_gap_ns: int | None = None) -> Transform | None:
        """T_target_source: static edges, and time-stamped ones interpolated at ``stamp_ns`` between two samples
        at most ``max_gap_ns`` apart (None when ``stamp_ns`` falls outside such a pair). Without ``stamp_ns``
        every edge of the chain must be static (BagError otherwise)."""
        up_s, up_t = self.chain(target, source, what)
        result = Transform.identity()
        for ups, invert in ((up_s, False), (up_t, True)):
            total = Transform.identity()
            for child in ups[:-1]:
                t = self._edge_at(child, what, stamp_ns, max_gap_ns)
                if t is None:
                    return None
                total = t @ total  # T_parent_source = T_parent_child @ T_child_source
            result = total.inverse() @ result if invert else total @ result
        return result

    def moving_edges(self, target: str, source: str, what: str) -> list[str]:
        """Children of the time-stamped edges on the chain between the two frames, nearest ``source`` first."""
        up_s, up_t = self.chain(target, source, what)
        return [c for c in up_s[:-1] + up_t[:-1] if self._edges[c].static is None]

    def stamps(self, child: str) -> list[int]:
        return self._edges[child].stamps

    def _edge_at(self, child: str, what: str, stamp_ns: int | None, max_gap_ns: int | None) -> Transform | None:
        edge = self._edges[child]
        if edge.static is not None:
            return edge.static
        if stamp_ns is None:
            raise BagError(f"{what}: the transform {edge.parent!r} -> {child!r} is on /tf (it moves), not on /tf_static; "
                           f"a sensor mount must be static")
        stamps = edge.stamps
        i = int(np.searchsorted(stamps, stamp_ns))
        if i < len(stamps) and stamps[i] == stamp_ns:
            return _interpolate(edge.samples[i], edge.samples[i], 0.0)
        if i == 0 or i == len(stamps) or (max_gap_ns is not None and stamps[i] - stamps[i - 1] > max_gap_ns):
            return None
        w = (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
        return _interpolate(edge.samples[i - 1], edge.samples[i], w)


class PoseTrack:
    """The ego's map pose sampled over time: stamps (N,) int64 ns, x, y, z (N,) m, yaw (N,) rad."""

    def __init__(self) -> None:
        self._t: list[int] = []
        self._p: list[tuple[float, float, float, float]] = []
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, stamp_ns: int, transform: Transform) -> None:
        """Append a sample (stamps increasing: the caller checks)."""
        x, y, z = transform.translation
        self._t.append(int(stamp_ns))
        self._p.append((float(x), float(y), float(z), transform.yaw))
        self._arrays = None

    def __len__(self) -> int:
        return len(self._t)

    @property
    def span(self) -> tuple[int, int] | None:
        return (self._t[0], self._t[-1]) if self._t else None

    def at(self, stamp_ns: int, max_gap_ns: int) -> tuple[np.ndarray, float] | None:
        """([x, y, yaw], z) at ``stamp_ns``: a sample's own, or interpolated between the two around it when they
        are at most ``max_gap_ns`` apart; None outside the samples or across a longer gap."""
        if self._arrays is None:
            self._arrays = (np.asarray(self._t, np.int64), np.asarray(self._p, np.float64).reshape(-1, 4))
        t, p = self._arrays
        i = int(np.searchsorted(t, stamp_ns))
        if i < len(t) and t[i] == stamp_ns:
            x, y, z, yaw = p[i]
            return np.array([x, y, yaw]), float(z)
        if i == 0 or i == len(t) or t[i] - t[i - 1] > max_gap_ns:
            return None
        w = (stamp_ns - t[i - 1]) / (t[i] - t[i - 1])
        a, b = p[i - 1], p[i]
        dyaw = math.atan2(math.sin(b[3] - a[3]), math.cos(b[3] - a[3]))
        yaw = math.atan2(math.sin(a[3] + w * dyaw), math.cos(a[3] + w * dyaw))
        return np.array([a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), yaw]), float(a[2] + w * (b[2] - a[2]))
