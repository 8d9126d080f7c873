"""Bird's-eye-view rasterisation, the one implementation training and the vehicle share.

Each frame is first reduced, in its own ego frame, to a sparse set of *cells* over a capture area
(the BEV grid plus ``config.bev_capture_margin`` on each side): per occupied 1 m cell, the mean
position of what fell in it (lidar points, and the four corners and centre of each detected
vehicle), the point count, the lidar count, and the highest vehicle class and state codes. To build
the model's stack, every kept frame's cells are moved rigidly into the current ego frame and binned
into the 121 x 21 grid. Means merge exactly under a rigid motion, so re-expressing a past frame
costs a few thousand cells, not a new pass over its sweep: the streaming runtime rasterises only
the newest sweep per tick.

Channels of the model's BEV (C, F, X, Y), float32:
    0 mean_dx: mean x of the cell's content minus the cell centre, in cells (-0.5 .. 0.5)
    1 mean_dy: same along y
    2 state: 1 + highest AGENT_STATES index of a vehicle point in the cell (parked 1, stopped 2,
       dynamic 3), 0 if none
    3 class: 1 + highest AGENT_CLASSES index (two_wheeler 1, car 2, truck 3), 0 if none
    4 lidar_count: log(1 + number of lidar points)
Frame index F-1 is the current time, F-2 is 0.1 s earlier, and so on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import PLOPConfig
from .errors import InputError
from .frames import Detections
from .geometry import box_points, relative_pose


@dataclass(frozen=True)
class FrameCells:
    """One frame reduced to occupied capture cells, in that frame's ego frame. All arrays (M,)."""

    x: np.ndarray  # mean x, m
    y: np.ndarray  # mean y, m
    n: np.ndarray  # number of points (lidar + box points), weight of the mean
    lidar: np.ndarray  # lidar point count
    cls: np.ndarray  # class code 0..3
    state: np.ndarray  # state code 0..3

    @staticmethod
    def empty() -> "FrameCells":
        z = np.zeros(0)
        return FrameCells(z, z, z, z, z.astype(np.int8), z.astype(np.int8))

    def __len__(self) -> int:
        return len(self.x)


@dataclass
class SweepStats:
    """What the rasteriser dropped from one sweep (goes into the health report)."""

    points_in: int = 0
    non_finite: int = 0
    ground: int = 0
    out_of_range: int = 0
    detections_invalid: int = 0

    @property
    def points_kept(self) -> int:
        return self.points_in - self.non_finite - self.ground - self.out_of_range


def _capture_grid(config: PLOPConfig) -> tuple[float, float, int, int]:
    mx, my = config.bev_capture_margin
    x0 = config.bev_x_range[0] - mx
    y0 = config.bev_y_range[0] - my
    nx = int(round((config.bev_x_range[1] + mx - x0) / config.bev_cell))
    ny = int(round((config.bev_y_range[1] + my - y0) / config.bev_cell))
    return x0, y0, nx, ny


def check_sweep(lidar: np.ndarray) -> np.ndarray:
    """Validate a lidar sweep's type and shape; returns it as float64 (M, >=3)."""
    pts = np.asarray(lidar)
    if pts.dtype.kind not in "fiu":
        raise InputError(f"lidar sweep must be numeric, got dtype {pts.dtype}")
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise InputError(f"lidar sweep must have shape (M, 3) or (M, 4) [x, y, z(, intensity)], got {pts.shape}")
    return pts.astype(np.float64, copy=False)


def frame_cells(lidar: np.ndarray, detections: Detections, config: PLOPConfig) -> tuple[FrameCells, SweepStats]:
    """Reduce one sweep and its detections (both in the frame's own ego frame) to capture cells.

    Non-finite points are dropped and counted, ground points (z below config.lidar_ground_z) and
    points outside the capture area are dropped and counted. An empty sweep is valid.
    Detections with a non-finite or non-positive box are skipped and counted.
    """
    pts = check_sweep(lidar)
    stats = SweepStats(points_in=len(pts))
    finite = np.isfinite(pts[:, :3]).all(axis=1)
    stats.non_finite = int(len(pts) - finite.sum())
    pts = pts[finite]
    above = pts[:, 2] >= config.lidar_ground_z
    stats.ground = int(len(pts) - above.sum())
    pts = pts[above]

    box = np.asarray(detections.box, np.float64).reshape(-1, 5)
    ok = np.isfinite(box).all(axis=1) & (box[:, 3] > 0) & (box[:, 4] > 0) & (np.abs(box[:, :2]) < 1e4).all(axis=1)
    stats.detections_invalid = int(len(box) - ok.sum())
    corners = box_points(box[ok]).reshape(-1, 2)  # (M*5, 2)
    det_cls = np.repeat(np.asarray(detections.cls)[ok] + 1, 5)
    det_state = np.repeat(np.asarray(detections.state)[ok] + 1, 5)

    x0, y0, nx, ny = _capture_grid(config)
    xy = np.concatenate([pts[:, :2], corners], axis=0)  # (P, 2)
    is_lidar = np.zeros(len(xy), bool)
    is_lidar[: len(pts)] = True
    code_cls = np.concatenate([np.zeros(len(pts), np.int64), det_cls])
    code_state = np.concatenate([np.zeros(len(pts), np.int64), det_state])

    ix = np.floor((xy[:, 0] - x0) / config.bev_cell)
    iy = np.floor((xy[:, 1] - y0) / config.bev_cell)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    stats.out_of_range = int((~inside[: len(pts)]).sum())
    if not inside.any():
        return FrameCells.empty(), stats
    flat = (ix[inside] * ny + iy[inside]).astype(np.int64)
    xy, is_lidar, code_cls, code_state = xy[inside], is_lidar[inside], code_cls[inside], code_state[inside]
    cells, inverse = np.unique(flat, return_inverse=True)
    m = len(cells)
    n = np.bincount(inverse, minlength=m).astype(np.float64)
    sx = np.bincount(inverse, weights=xy[:, 0], minlength=m)
    sy = np.bincount(inverse, weights=xy[:, 1], minlength=m)
    lid = np.bincount(inverse, weights=is_lidar.astype(np.float64), minlength=m)
    cls = np.zeros(m, np.int64)
    st = np.zeros(m, np.int64)
    np.maximum.at(cls, inverse, code_cls)
    np.maximum.at(st, inverse, code_state)
    return FrameCells(sx / n, sy / n, n, lid, cls.astype(np.int8), st.astype(np.int8)), stats


def transform_cells(cells: FrameCells, pose_from: np.ndarray, pose_to: np.ndarray) -> FrameCells:
    """Move a frame's cells from the ego frame at ``pose_from`` into the one at ``pose_to`` (world poses)."""
    if len(cells) == 0:
        return cells
    rot, t = relative_pose(pose_from, pose_to)
    x = rot[0, 0] * cells.x + rot[0, 1] * cells.y + t[0]
    y = rot[1, 0] * cells.x + rot[1, 1] * cells.y + t[1]
    return FrameCells(x, y, cells.n, cells.lidar, cells.cls, cells.state)


def render_frame(cells: FrameCells, config: PLOPConfig, out: np.ndarray) -> None:
    """Bin cells (already in the current ego frame) into ``out`` of shape (5, X, Y), zeroed by the caller."""
    if len(cells) == 0:
        return
    nx, ny = config.bev_size
    x0, y0, c = config.bev_x_range[0], config.bev_y_range[0], config.bev_cell
    ix = np.floor((cells.x - x0) / c)
    iy = np.floor((cells.y - y0) / c)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    if not inside.any():
        return
    flat = (ix[inside] * ny + iy[inside]).astype(np.int64)
    n = cells.n[inside]
    size = nx * ny
    w = np.bincount(flat, weights=n, minlength=size)
    sx = np.bincount(flat, weights=n * cells.x[inside], minlength=size)
    sy = np.bincount(flat, weights=n * cells.y[inside], minlength=size)
    lid = np.bincount(flat, weights=cells.lidar[inside], minlength=size)
    cls = np.zeros(size, np.int64)
    st = np.zeros(size, np.int64)
    np.maximum.at(cls, flat, cells.cls[inside].astype(np.int64))
    np.maximum.at(st, flat, cells.state[inside].astype(np.int64))
    occ = w > 0
    centre_x = x0 + (np.arange(size) // ny + 0.5) * c
    centre_y = y0 + (np.arange(size) % ny + 0.5) * c
    dx = np.zeros(size)
    dy = np.zeros(size)
    dx[occ] = (sx[occ] / w[occ] - centre_x[occ]) / c
    dy[occ] = (sy[occ] / w[occ] - centre_y[occ]) / c
    out[0] = dx.reshape(nx, ny)
    out[1] = dy.reshape(nx, ny)
    out[2] = st.reshape(nx, ny)
    out[3] = cls.reshape(nx, ny)
    out[4] = np.log1p(lid).reshape(nx, ny)


def render_stack(history: list[tuple[FrameCells, np.ndarray] | None], current_pose: np.ndarray,
                 config: PLOPConfig, out: np.ndarray | None = None) -> np.ndarray:
    """The model's BEV (5, F, X, Y) from the last F frames' cells, oldest first.

    history: F entries, each (cells, world pose of that frame) or None for a missing frame (left
    empty). The last entry is the current frame. ``out`` is reused when given.
    """
    f = config.bev_frames
    if len(history) != f:
        raise InputError(f"BEV history needs {f} entries (oldest first), got {len(history)}")
    nx, ny = config.bev_size
    if out is None:
        out = np.zeros((5, f, nx, ny), np.float32)
    else:
        out.fill(0.0)
    plane = np.zeros((5, nx, ny), np.float64)
    for k, entry in enumerate(history):
        if entry is None:
            continue
        cells, pose = entry
        moved = transform_cells(cells, pose, current_pose)
        plane.fill(0.0)
        render_frame(moved, config, plane)
        out[:, k] = plane
    return out
