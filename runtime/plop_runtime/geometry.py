"""Planar rigid transforms between world and ego frames (x forward, y left, yaw counter-clockwise)."""

from __future__ import annotations

import numpy as np


def relative_pose(pose_from: np.ndarray, pose_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) taking points of ego frame ``pose_from`` into ``pose_to``.

    Poses are world [x, y, yaw]. ``p_to = R @ p_from + t``.
    """
    xf, yf, af = (float(v) for v in pose_from)
    xt, yt, at = (float(v) for v in pose_to)
    da = af - at
    c, s = np.cos(da), np.sin(da)
    ct, st = np.cos(at), np.sin(at)
    dx, dy = xf - xt, yf - yt
    t = np.array([ct * dx + st * dy, -st * dx + ct * dy])
    return np.array([[c, -s], [s, c]]), t


def world_to_ego(points_xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) into the ego frame at ``pose`` = [x, y, yaw]."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(points_xy, np.float64) - np.asarray(pose[:2], np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ego_to_world(points_xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 2) at ``pose`` into the world frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    p = np.asarray(points_xy, np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[0], s * p[..., 0] + c * p[..., 1] + pose[1]], axis=-1)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def box_points(box: np.ndarray) -> np.ndarray:
    """Four corners and the centre of each box [x, y, yaw, length, width]: (M, 5, 2)."""
    box = np.asarray(box, np.float64).reshape(-1, 5)
    half = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5], [0.0, 0.0]])  # (5, 2)
    local = half[None] * box[:, None, 3:5]  # (M, 5, 2)
    c, s = np.cos(box[:, 2])[:, None], np.sin(box[:, 2])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + box[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + box[:, None, 1]
    return np.stack([x, y], axis=-1)
