"""The tick's previous NumPy implementations, kept as references: the runtime's tests prove the current
forms (compiled and NumPy) bit-identical to them, and ``profile_tick.py`` times them as its "previous"
rows. Not part of any installed package: the vehicle never runs them. Each is written out in full, though
parts read like the runtime's NumPy forms: a reference that called the code it checks would prove nothing.

    frame_cells     one sweep and its boxes reduced to capture cells, step by step (before the one-pass form)
    transform_cells a frame's cells moved rigidly into another ego frame
    render_frame    one frame's cells binned into a (5, X, Y) plane
    render_stack    the 20-frame BEV, frame by frame (transform_cells + render_frame)
    normalise       the image normalisation in elementwise float32 arithmetic (before the lookup tables)
"""

from __future__ import annotations

import numpy as np

from plop_runtime.bev import FrameCells, SweepStats, _capture_grid, _cell_index, valid_boxes
from plop_runtime.config import PLOPConfig
from plop_runtime.geometry import box_points, relative_pose


def frame_cells(lidar, detections, config: PLOPConfig) -> tuple[FrameCells, SweepStats]:
    """plop_runtime.bev.frame_cells as it was: the same cells and counts, from one pass per step."""
    pts = np.asarray(lidar).astype(np.float64, copy=False)
    stats = SweepStats(points_in=len(pts))
    finite = np.isfinite(pts[:, :3]).all(axis=1)
    stats.non_finite = int(len(pts) - finite.sum())
    above = finite & (pts[:, 2] >= config.lidar_ground_z)
    stats.ground = int(finite.sum() - above.sum())
    pts = pts[above]
    box = np.asarray(detections.box, np.float64).reshape(-1, 5)
    ok = valid_boxes(box)
    stats.detections_invalid = int(len(box) - ok.sum())
    corners = box_points(box[ok]).reshape(-1, 2)
    det_cls = np.repeat(np.asarray(detections.cls, np.int64)[ok] + 1, 5)
    det_state = np.repeat(np.asarray(detections.state, np.int64)[ok] + 1, 5)
    x0, y0, nx, ny = _capture_grid(config)
    c = config.bev_cell
    lid_flat, lid_in = _cell_index(pts[:, 0], pts[:, 1], x0, y0, c, nx, ny)
    box_flat, box_in = _cell_index(corners[:, 0], corners[:, 1], x0, y0, c, nx, ny)
    stats.out_of_range = int(len(pts) - lid_in.sum())
    size = nx * ny
    flat = np.concatenate([lid_flat, box_flat])
    px = np.concatenate([pts[lid_in, 0], corners[box_in, 0]])
    py = np.concatenate([pts[lid_in, 1], corners[box_in, 1]])
    n = np.bincount(flat, minlength=size)
    occupied = np.flatnonzero(n)
    if len(occupied) == 0:
        return FrameCells.empty(), stats
    sx = np.bincount(flat, weights=px, minlength=size)
    sy = np.bincount(flat, weights=py, minlength=size)
    lid = np.bincount(lid_flat, minlength=size)
    cls = np.zeros(size, np.int64)
    st = np.zeros(size, np.int64)
    np.maximum.at(cls, box_flat, det_cls[box_in])
    np.maximum.at(st, box_flat, det_state[box_in])
    w = n[occupied].astype(np.float64)
    return FrameCells(sx[occupied] / w, sy[occupied] / w, w, lid[occupied].astype(np.float64),
                      cls[occupied].astype(np.int8), st[occupied].astype(np.int8)), stats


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
    flat, inside = _cell_index(cells.x, cells.y, x0, y0, c, nx, ny)
    if len(flat) == 0:
        return
    n = cells.n[inside]
    size = nx * ny
    w = np.bincount(flat, weights=n, minlength=size)
    sx = np.bincount(flat, weights=n * cells.x[inside], minlength=size)
    sy = np.bincount(flat, weights=n * cells.y[inside], minlength=size)
    lid = np.bincount(flat, weights=cells.lidar[inside], minlength=size)
    occ = np.flatnonzero(w)
    ix, iy = occ // ny, occ % ny
    out[0, ix, iy] = (sx[occ] / w[occ] - (x0 + (ix + 0.5) * c)) / c
    out[1, ix, iy] = (sy[occ] / w[occ] - (y0 + (iy + 0.5) * c)) / c
    out[4, ix, iy] = np.log1p(lid[occ])
    # Codes are 0 for pure lidar cells, so only vehicle cells need the (slow) unbuffered maximum.
    cls, state = cells.cls[inside], cells.state[inside]
    coded = np.flatnonzero((cls > 0) | (state > 0))
    if len(coded):
        codes = np.zeros((2, size), np.int64)
        np.maximum.at(codes[0], flat[coded], state[coded].astype(np.int64))
        np.maximum.at(codes[1], flat[coded], cls[coded].astype(np.int64))
        out[2:4] = codes.reshape(2, nx, ny)


def render_stack(history: list[tuple[FrameCells, np.ndarray] | None], current_pose: np.ndarray,
                 config: PLOPConfig) -> np.ndarray:
    """plop_runtime.bev.render_stack frame by frame: (5, F, X, Y) float32."""
    nx, ny = config.bev_size
    out = np.zeros((5, config.bev_frames, nx, ny), np.float32)
    for k, entry in enumerate(history):
        if entry is not None:
            render_frame(transform_cells(entry[0], entry[1], np.asarray(current_pose, np.float64)), config, out[:, k])
    return out


def normalise(img: np.ndarray, config: PLOPConfig, out: np.ndarray | None = None) -> np.ndarray:
    """The elementwise float32 form normalise_image had before its lookup tables: (3, H, W) float32."""
    std = np.asarray(config.image_std, np.float32)
    scale = (1.0 / (255.0 * std)).reshape(3, 1, 1)
    bias = (np.asarray(config.image_mean, np.float32) / std).reshape(3, 1, 1)
    out = np.multiply(img.transpose(2, 0, 1), scale, out=out)  # (3, H, W) float32
    out -= bias
    return out
