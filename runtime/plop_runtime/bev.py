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

import functools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import tick_loops
from .config import PLOPConfig
from .errors import InputError
from .frames import Detections
from .geometry import box_points

# Whole lidar counts per bin whose log1p the compiled binning looks up (16 kB); larger ones go to np.log1p.
LOG1P_TABLE = 4096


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

    @cached_property
    def packed(self) -> np.ndarray:
        """(M, 6) float64 rows x, y, n, lidar, cls, state: what the compiled binning reads, built once per frame."""
        return np.column_stack([self.x, self.y, self.n, self.lidar, self.cls, self.state]).astype(np.float64)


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


def _checked_sweep(lidar: np.ndarray) -> np.ndarray:
    """Validate a lidar sweep's type and shape; returns it as an ndarray of its own dtype."""
    pts = np.asarray(lidar)
    if pts.dtype.kind not in "fiu":
        raise InputError(f"lidar sweep must be numeric, got dtype {pts.dtype}")
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise InputError(f"lidar sweep must have shape (M, 3) or (M, 4) [x, y, z(, intensity)], got {pts.shape}")
    return pts


def check_sweep(lidar: np.ndarray) -> np.ndarray:
    """Validate a lidar sweep's type and shape; returns it as float64 (M, >=3)."""
    return _checked_sweep(lidar).astype(np.float64, copy=False)


def valid_boxes(box: np.ndarray) -> np.ndarray:
    """(M,) bool: the box [x, y, yaw, length, width] is finite, has positive size and a sane position.

    The same rule decides which detections reach the BEV and the track histories.
    """
    box = np.asarray(box, np.float64).reshape(-1, 5)
    return np.isfinite(box).all(axis=1) & (box[:, 3] > 0) & (box[:, 4] > 0) & (np.abs(box[:, :2]) < 1e4).all(axis=1)


def _cell_index(x: np.ndarray, y: np.ndarray, x0: float, y0: float, cell: float, nx: int, ny: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index ix * ny + iy (int64) of points and the mask of those inside the nx x ny grid."""
    ix = np.floor((x - x0) / cell)
    iy = np.floor((y - y0) / cell)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    return (ix * ny + iy)[inside].astype(np.int64), inside


def frame_cells(lidar: np.ndarray, detections: Detections, config: PLOPConfig) -> tuple[FrameCells, SweepStats]:
    """Reduce one sweep and its detections (both in the frame's own ego frame) to capture cells.

    Non-finite points are dropped and counted, ground points (z below config.lidar_ground_z) and
    points outside the capture area are dropped and counted. An empty sweep is valid.
    Detections with a non-finite or non-positive box are skipped and counted. Cells come out in
    increasing flat index (ix * ny + iy over the capture grid).
    """
    pts = _checked_sweep(lidar)
    stats = SweepStats(points_in=len(pts))
    box = np.asarray(detections.box, np.float64).reshape(-1, 5)
    ok = valid_boxes(box)
    stats.detections_invalid = int(len(box) - ok.sum())
    if tick_loops.compiled is not None:  # the compiled loop counts the drops and places the box points itself
        return _cells_compiled(pts, box[ok], np.asarray(detections.cls, np.int64)[ok],
                               np.asarray(detections.state, np.int64)[ok], stats, config)
    corners = box_points(box[ok]).reshape(-1, 2)  # (M*5, 2)
    det_cls = np.repeat(np.asarray(detections.cls, np.int64)[ok] + 1, 5)  # (M*5,)
    det_state = np.repeat(np.asarray(detections.state, np.int64)[ok] + 1, 5)

    # Columns as float64 (exact for float32 input), one mask for every drop reason, one compress:
    # the same points in the same order, and the same float64 arithmetic, as filtering step by step.
    x, y, z = (np.asarray(pts[:, i], np.float64) for i in range(3))  # (M,) each
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    n_finite = int(finite.sum())
    stats.non_finite = int(len(pts) - n_finite)
    above = finite & (z >= config.lidar_ground_z)
    n_above = int(above.sum())
    stats.ground = n_finite - n_above
    x0, y0, nx, ny = _capture_grid(config)
    c = config.bev_cell
    # A dense bincount over the capture grid (a few thousand cells) is linear in the points,
    # where np.unique would sort them.
    with np.errstate(invalid="ignore"):  # non-finite points give NaN here; they are masked out by `above`
        ix = np.floor((x - x0) / c)
        iy = np.floor((y - y0) / c)
    lid_in = above & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    lid_flat = (ix[lid_in] * ny + iy[lid_in]).astype(np.int64)
    box_flat, box_in = _cell_index(corners[:, 0], corners[:, 1], x0, y0, c, nx, ny)
    stats.out_of_range = int(n_above - len(lid_flat))
    size = nx * ny
    flat = np.concatenate([lid_flat, box_flat])
    px = np.concatenate([x[lid_in], corners[box_in, 0]])
    py = np.concatenate([y[lid_in], corners[box_in, 1]])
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
    cells = FrameCells(sx[occupied] / w, sy[occupied] / w, w, lid[occupied].astype(np.float64),
                       cls[occupied].astype(np.int8), st[occupied].astype(np.int8))
    return cells, stats


def _cells_compiled(pts: np.ndarray, boxes: np.ndarray, cls: np.ndarray, state: np.ndarray, stats: SweepStats,
                    config: PLOPConfig) -> tuple[FrameCells, SweepStats]:
    """frame_cells's reduction in C (plop_runtime/_tick.c): the same sums in the same order.

    boxes (K, 5) are the valid boxes; their five points each are placed in C with box_points's
    arithmetic, from NumPy's cosine and sine of the yaw (computed here, as box_points does).
    """
    x0, y0, nx, ny = _capture_grid(config)
    if (pts.dtype not in (np.float32, np.float64) or not pts.dtype.isnative or not pts.flags.c_contiguous
            or not pts.flags.aligned):
        pts = np.ascontiguousarray(pts, np.float64)  # (P, 3 | 4), exact for float32 and integer sweeps
    rows = np.empty((nx * ny, 6), np.float64)  # (G, 6) at most every capture cell
    codes = np.empty((nx * ny, 2), np.int8)
    counts = np.zeros(3, np.int64)
    m = tick_loops.compiled.cells(pts, pts.shape[1], boxes, np.cos(boxes[:, 2]), np.sin(boxes[:, 2]), cls, state,
                                  float(config.lidar_ground_z), x0, y0, float(config.bev_cell), nx, ny, rows, codes,
                                  counts)
    stats.non_finite, stats.ground, stats.out_of_range = (int(v) for v in counts)
    if m == 0:
        return FrameCells.empty(), stats
    packed = rows[:m].copy()  # (M, 6)
    codes = codes[:m].copy()
    cells = FrameCells(packed[:, 0], packed[:, 1], packed[:, 2], packed[:, 3], codes[:, 0], codes[:, 1])
    cells.__dict__["packed"] = packed  # FrameCells.packed already built: the rows render_stack reads
    return cells, stats


def render_stack(history: list[tuple[FrameCells, np.ndarray] | None], current_pose: np.ndarray,
                 config: PLOPConfig, out: np.ndarray | None = None) -> np.ndarray:
    """The model's BEV (5, F, X, Y) float32 from the last F frames' cells, oldest first.

    history: F entries, each (cells, world pose of that frame) or None for a missing frame (left
    empty). The last entry is the current frame. ``out`` (5, F, X, Y) float32 C-contiguous is
    reused when given.

    One pass over every frame's cells: each frame's cells are moved into the current ego frame,
    all frames are binned together into the flat (F * X * Y) grid (frame k at offset k * X * Y),
    and the five planes are written with one scatter each. Per cell this is the same float64
    arithmetic in the same order as binning frame by frame (``benchmarks/tick_reference.py``): the result
    is bit-identical (``tests/runtime/test_bev.py`` checks it against that frame-by-frame form), at a
    fraction of the per-frame NumPy call overhead (about 20 calls per frame before).

    The binning runs compiled (``plop_runtime/_tick.c``, the same float64 operations cell by
    cell: 0.11 ms at the paper preset, zero fill included, where the NumPy form takes 0.50) where the package was built
    with a C compiler, in NumPy otherwise (:data:`plop_runtime.tick_loops.FORM` says which).
    Both give the same bits.
    """
    f = config.bev_frames
    if len(history) != f:
        raise InputError(f"BEV history needs {f} entries (oldest first), got {len(history)}")
    nx, ny = config.bev_size
    if out is None:
        out = np.empty((5, f, nx, ny), np.float32)
    elif out.shape != (5, f, nx, ny) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise InputError(f"BEV out buffer must be C-contiguous float32 {(5, f, nx, ny)}, got {out.dtype} {out.shape}")
    current_pose = np.asarray(current_pose, np.float64)
    parts = [(k, entry) for k, entry in enumerate(history) if entry is not None and len(entry[0])]
    if not parts or tick_loops.compiled is None:  # the compiled binning zeroes each frame's block itself
        out.fill(0.0)
    if not parts:
        return out
    # geometry.relative_pose for every kept frame at once: the same float64 operations, element by element.
    poses = np.array([pose for _, (_, pose) in parts], np.float64).reshape(-1, 3)  # (P, 3)
    xt, yt, at = (float(v) for v in current_pose)
    c, s = np.cos(poses[:, 2] - at), np.sin(poses[:, 2] - at)  # (P,)
    ct, st = np.cos(at), np.sin(at)
    dx, dy = poses[:, 0] - xt, poses[:, 1] - yt
    tx, ty = ct * dx + st * dy, -st * dx + ct * dy  # (P,)
    if tick_loops.compiled is not None:
        return _render_compiled(parts, c, s, tx, ty, config, out)
    return _render_numpy(parts, c, s, tx, ty, config, out)


def _render_compiled(parts, c, s, tx, ty, config: PLOPConfig, out: np.ndarray) -> np.ndarray:
    """render_stack's binning in C (plop_runtime/_tick.c): the same arithmetic, cell by cell."""
    nx, ny = config.bev_size
    rows = np.concatenate([cells.packed for _, (cells, _) in parts])  # (M, 6) every kept frame's cells
    starts = np.zeros(len(parts) + 1, np.int64)  # (P + 1,) frame p is rows starts[p]:starts[p + 1]
    np.cumsum([len(cells) for _, (cells, _) in parts], out=starts[1:])
    slots = np.array([k for k, _ in parts], np.int64)  # (P,)
    occ = np.empty(len(rows), np.int64)  # (M,) at most one bin per cell
    lid = np.empty(len(rows), np.float64)
    rest = tick_loops.compiled.render(out, rows, starts, slots, c, s, tx, ty, nx, ny, config.bev_x_range[0],
                                      config.bev_y_range[0], config.bev_cell, _log1p_table(), occ, lid)
    if rest:  # lidar counts beyond the table (thousands of points in one bin)
        out.reshape(5, -1)[4, occ[:rest]] = np.log1p(lid[:rest])
    return out


@functools.lru_cache(maxsize=1)
def _log1p_table() -> np.ndarray:
    """(LOG1P_TABLE,) float32: NumPy's log1p of each whole lidar count as plane 4 stores it (the compiled binning's)."""
    table = np.log1p(np.arange(LOG1P_TABLE, dtype=np.float64)).astype(np.float32)
    table.setflags(write=False)
    return table


def _render_numpy(parts, c, s, tx, ty, config: PLOPConfig, out: np.ndarray) -> np.ndarray:
    """render_stack's binning in NumPy (where the compiled kernel is not built)."""
    nx, ny = config.bev_size
    size = nx * ny
    counts = np.array([len(cells) for _, (cells, _) in parts])  # (P,) cells per kept frame
    frame = np.repeat(np.arange(len(parts)), counts)  # (M,) which kept frame each cell is from
    cx = np.concatenate([cells.x for _, (cells, _) in parts])  # (M,) all frames' cells, own ego frames
    cy = np.concatenate([cells.y for _, (cells, _) in parts])
    cf, sf = c[frame], s[frame]
    x = cf * cx + (-sf) * cy + tx[frame]  # (M,) current ego frame
    y = sf * cx + cf * cy + ty[frame]
    x0, y0, cell = config.bev_x_range[0], config.bev_y_range[0], config.bev_cell
    flat, inside = _cell_index(x, y, x0, y0, cell, nx, ny)
    if len(flat) == 0:
        return out
    offsets = np.array([k * size for k, _ in parts], np.int64)  # (P,) frame k's block of the (F * X * Y) grid
    flat += offsets[frame[inside]]  # (M_in,) index into the (F * X * Y) grid
    # Bin over the occupied cells only (a few thousand) rather than the dense F * X * Y grid: fresh
    # dense arrays of that size cost more in allocation and page faults than the binning itself.
    # Sums per bin still run over the same elements in the same order, so nothing changes.
    occ, inv = np.unique(flat, return_inverse=True)  # occ ascending, as flatnonzero over the grid
    bins = len(occ)
    n = np.concatenate([cells.n for _, (cells, _) in parts])[inside]
    lidar = np.concatenate([cells.lidar for _, (cells, _) in parts])[inside]
    w = np.bincount(inv, weights=n)
    sx = np.bincount(inv, weights=n * x[inside])
    sy = np.bincount(inv, weights=n * y[inside])
    lid = np.bincount(inv, weights=lidar)
    keep = np.flatnonzero(w)
    if len(keep) < bins:
        occ, w, sx, sy, lid = occ[keep], w[keep], sx[keep], sy[keep], lid[keep]
    rem = occ % size
    ix, iy = rem // ny, rem % ny
    planes = out.reshape(5, -1)  # (5, F * X * Y) view: occ indexes a plane directly
    planes[0, occ] = (sx / w - (x0 + (ix + 0.5) * cell)) / cell
    planes[1, occ] = (sy / w - (y0 + (iy + 0.5) * cell)) / cell
    planes[4, occ] = np.log1p(lid)
    # Codes are 0 for pure lidar cells, so only vehicle cells need the (slow) unbuffered maximum.
    cls = np.concatenate([cells.cls for _, (cells, _) in parts])[inside]
    state = np.concatenate([cells.state for _, (cells, _) in parts])[inside]
    coded = np.flatnonzero((cls > 0) | (state > 0))
    if len(coded):
        codes = np.zeros((2, bins), np.int64)
        np.maximum.at(codes[0], inv[coded], state[coded].astype(np.int64))
        np.maximum.at(codes[1], inv[coded], cls[coded].astype(np.int64))
        if len(keep) < bins:
            codes = codes[:, keep]
        planes[2, occ] = codes[0]
        planes[3, occ] = codes[1]
    return out
