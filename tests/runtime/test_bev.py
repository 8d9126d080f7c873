"""BEV rasteriser: exact channel values for hand-placed points and boxes, counts, re-expression."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import tick_reference as reference
from plop_runtime.bev import FrameCells, frame_cells, render_stack
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import InputError
from plop_runtime.frames import Detections

CFG = PLOPConfig.preset("tiny")
F = CFG.bev_frames
X0, Y0 = CFG.bev_x_range[0], CFG.bev_y_range[0]  # -60.5, -10.5
ORIGIN = np.zeros(3)


def cell(x: float, y: float) -> tuple[int, int]:
    return int(np.floor(x - X0)), int(np.floor(y - Y0))


def one_frame(lidar, detections=None, pose=ORIGIN) -> tuple[np.ndarray, object]:
    cells, stats = frame_cells(np.asarray(lidar, np.float64).reshape(-1, 3), detections or Detections.empty(), CFG)
    history = [None] * (F - 1) + [(cells, pose)]
    return render_stack(history, pose, CFG)[:, -1], stats  # (5, X, Y)


def test_points_exact_values():
    bev, stats = one_frame([[10.2, -3.1, 1.0], [10.4, -3.3, 0.5], [-20.0, 5.0, 2.0]])
    ix, iy = cell(10.2, -3.1)
    assert (ix, iy) == (70, 7)  # centre (10.0, -3.0)
    np.testing.assert_allclose(bev[0, ix, iy], 0.3, atol=1e-6)  # mean x 10.3 - 10.0
    np.testing.assert_allclose(bev[1, ix, iy], -0.2, atol=1e-6)  # mean y -3.2 - (-3.0)
    np.testing.assert_allclose(bev[4, ix, iy], np.log1p(2), rtol=1e-6)
    assert bev[2, ix, iy] == 0 and bev[3, ix, iy] == 0
    jx, jy = cell(-20.0, 5.0)
    np.testing.assert_allclose(bev[:, jx, jy], [0.0, 0.0, 0.0, 0.0, np.log1p(1)], atol=1e-6)
    assert np.count_nonzero(bev[4]) == 2
    assert stats.points_in == 3 and stats.points_kept == 3


def test_cell_boundaries():
    # x = 0.5 is the lower edge of the cell centred on 1.0; just below it belongs to the cell centred on 0.
    bev, _ = one_frame([[0.5, 0.0, 1.0], [0.49, 3.0, 1.0], [60.49, -10.5, 1.0], [60.5, 0.0, 1.0], [0.0, 10.5, 1.0]])
    np.testing.assert_allclose(bev[0, 61, 10], -0.5, atol=1e-6)
    np.testing.assert_allclose(bev[0, 60, 13], 0.49, atol=1e-6)
    np.testing.assert_allclose(bev[1, 120, 0], -0.5, atol=1e-6)  # last x cell, first y cell
    # x = 60.5 and y = 10.5 are past the grid's last cells: kept for later frames, absent now.
    assert np.count_nonzero(bev[4]) == 3


def test_boxes_class_state_and_mixing_with_lidar():
    # A car (class 1 -> code 2), dynamic (state 2 -> code 3), 4.4 x 1.6 m at (20, 0), yaw 0.
    det = Detections(np.array([5]), np.array([1]), np.array([2]), np.array([[20.0, 0.0, 0.0, 4.4, 1.6]]))
    bev, _ = one_frame([[22.0, 0.9, 1.0]], det)
    corner = cell(22.2, 0.8)
    assert corner == (82, 11)  # centre (22.0, 1.0): the corner and the lidar point share it
    np.testing.assert_allclose(bev[0, 82, 11], ((22.2 + 22.0) / 2 - 22.0), atol=1e-6)
    np.testing.assert_allclose(bev[1, 82, 11], ((0.8 + 0.9) / 2 - 1.0), atol=1e-6)
    assert bev[2, 82, 11] == 3 and bev[3, 82, 11] == 2
    np.testing.assert_allclose(bev[4, 82, 11], np.log1p(1), rtol=1e-6)  # only lidar is counted
    for x, y in [(22.2, -0.8), (17.8, -0.8), (17.8, 0.8), (20.0, 0.0)]:
        i, j = cell(x, y)
        assert bev[2, i, j] == 3 and bev[3, i, j] == 2 and bev[4, i, j] == 0
    assert np.count_nonzero(bev[3]) == 5
    # Two vehicles in one cell: the highest codes win.
    det2 = Detections(np.array([1, 2]), np.array([0, 2]), np.array([1, 0]),
                      np.array([[0.0, 0.0, 0.0, 0.1, 0.1], [0.0, 0.0, 0.0, 0.2, 0.2]]))
    bev2, _ = one_frame(np.zeros((0, 3)), det2)
    assert bev2[2, 60, 10] == 2 and bev2[3, 60, 10] == 3


def test_dropped_points_are_counted(tick_form):
    pts = [[1.0, 1.0, 1.0], [np.nan, 1.0, 1.0], [1.0, np.inf, 1.0], [2.0, 2.0, 0.1], [2.0, 2.0, 0.25],
           [200.0, 0.0, 1.0], [0.0, -50.0, 1.0], [85.0, 0.0, 1.0]]
    bev, stats = one_frame(pts)
    assert (stats.points_in, stats.non_finite, stats.ground, stats.out_of_range) == (8, 2, 1, 2)
    assert stats.points_kept == 3  # (85, 0) is inside the capture margin, outside the grid
    assert np.count_nonzero(bev[4]) == 2 and np.isfinite(bev).all()


def test_invalid_boxes_are_counted():
    det = Detections(np.array([1, 2, 3]), np.zeros(3, np.int64), np.zeros(3, np.int64),
                     np.array([[1.0, 1.0, 0.0, 4.0, 2.0], [np.nan, 0, 0, 4, 2], [3.0, 3.0, 0.0, 0.0, 2.0]]))
    _, stats = frame_cells(np.zeros((0, 3)), det, CFG)
    assert stats.detections_invalid == 2


def test_empty_sweep_is_a_valid_empty_bev():
    cells, stats = frame_cells(np.zeros((0, 4), np.float32), Detections.empty(), CFG)
    assert len(cells) == 0 and stats.points_in == 0
    bev = render_stack([(cells, ORIGIN)] * F, ORIGIN, CFG)
    assert bev.shape == CFG.bev_shape and bev.dtype == np.float32 and not bev.any()


def test_bad_sweep_shape_is_an_error():
    with pytest.raises(InputError, match=r"shape \(M, 3\) or \(M, 4\)"):
        frame_cells(np.zeros((5, 2)), Detections.empty(), CFG)
    with pytest.raises(InputError, match="needs 20 entries"):
        render_stack([None] * 3, ORIGIN, CFG)


def test_past_frame_is_re_expressed_in_the_current_ego_frame():
    """Ego at the origin sees a point at (10.3, 2.2); it then turns left 90 degrees in place."""
    cells, _ = frame_cells(np.array([[10.3, 2.2, 1.0]]), Detections.empty(), CFG)
    now = np.array([0.0, 0.0, np.pi / 2])
    empty, _ = frame_cells(np.zeros((0, 3)), Detections.empty(), CFG)
    bev = render_stack([None] * (F - 2) + [(cells, ORIGIN), (empty, now)], now, CFG)
    # In the new frame the point is at x = 2.2 (ahead), y = -10.3 (right).
    assert not bev[:, -1].any()
    assert np.count_nonzero(bev[4, -2]) == 1
    np.testing.assert_allclose(bev[:, -2, 62, 0], [0.2, -0.3, 0, 0, np.log1p(1)], atol=1e-6)
    # Translation: the ego drove 5 m forward and 1 m left.
    moved = np.array([5.0, 1.0, 0.0])
    bev = render_stack([None] * (F - 2) + [(cells, ORIGIN), None], moved, CFG)
    np.testing.assert_allclose(bev[:, -2, cell(5.3, 1.2)[0], cell(5.3, 1.2)[1]], [0.3, 0.2, 0, 0, np.log1p(1)], atol=1e-6)


def test_cells_outside_the_grid_come_in_when_the_ego_drives_on():
    # 70 m ahead is outside the 60.5 m grid but inside the 30 m capture margin.
    cells, stats = frame_cells(np.array([[70.4, 0.0, 1.0]]), Detections.empty(), CFG)
    assert stats.out_of_range == 0 and len(cells) == 1
    now = np.array([20.0, 0.0, 0.0])
    moved = reference.transform_cells(cells, ORIGIN, now)
    np.testing.assert_allclose([moved.x[0], moved.y[0]], [50.4, 0.0])
    bev = render_stack([None] * (F - 1) + [(cells, ORIGIN)], now, CFG)
    np.testing.assert_allclose(bev[0, -1, 110, 10], 0.4, atol=1e-6)


def test_out_buffer_is_reused():
    cells, _ = frame_cells(np.array([[1.0, 1.0, 1.0]]), Detections.empty(), CFG)
    out = np.full(CFG.bev_shape, 7.0, np.float32)
    res = render_stack([None] * (F - 1) + [(cells, ORIGIN)], ORIGIN, CFG, out=out)
    assert res is out and np.count_nonzero(out[4]) == 1
    with pytest.raises(InputError, match="out buffer"):
        render_stack([None] * F, ORIGIN, CFG, out=np.zeros((5, F, 3, 3), np.float32))


# The one-pass rasteriser is bit-identical to the step-by-step one it replaced (issue 12) ----------
# The previous implementation, verbatim in its arithmetic, is the reference (benchmarks/tick_reference.py).

def _drive(seed: int, frames: int = 20, points: int = 4000, config=CFG):
    """Random sweeps with NaN / Inf, ground and far points, boxes (some invalid), a turning ego."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(frames):
        pts = np.column_stack([rng.uniform(-100, 100, points), rng.uniform(-45, 45, points),
                               rng.uniform(-3, 3, points), rng.uniform(0, 1, points)]).astype(np.float32)
        bad = rng.choice(points, 40, replace=False)
        pts[bad[:20], rng.integers(0, 3, 20)] = np.nan
        pts[bad[20:], rng.integers(0, 3, 20)] = np.inf * rng.choice([-1, 1], 20)
        m = 8
        box = np.column_stack([rng.uniform(-70, 70, m), rng.uniform(-15, 15, m), rng.uniform(-np.pi, np.pi, m),
                               rng.uniform(1, 9, m), rng.uniform(0.7, 2.6, m)])
        box[0, 3] = -1.0  # invalid: counted, skipped
        det = Detections(track_id=np.arange(m), cls=rng.integers(0, 3, m), state=rng.integers(0, 3, m), box=box)
        pose = np.array([1.3 * k, 0.2 * k, 0.03 * k])
        out.append((pts, det, pose))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frame_cells_bit_identical_to_the_reference(seed, tick_form):
    for pts, det, _ in _drive(seed, frames=3):
        # float32 read in place, float64, a strided view, big-endian and integer sweeps (widened first)
        for lidar in (pts, pts.astype(np.float64), pts[:, :3], pts.astype(">f4"),
                      np.nan_to_num(pts, posinf=1e3, neginf=-1e3).astype(np.int32)):
            got, got_stats = frame_cells(lidar, det, CFG)
            ref, ref_stats = reference.frame_cells(lidar, det, CFG)
            assert got_stats == ref_stats
            for field in ("x", "y", "n", "lidar", "cls", "state"):
                a, b = getattr(got, field), getattr(ref, field)
                assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), field


@pytest.mark.parametrize("seed,cell", [(0, 1.0), (1, 1.0), (2, 0.7)])
def test_render_stack_bit_identical_to_the_frame_by_frame_reference(seed, cell, tick_form):
    # 1 m cells (the presets': the compiled loops skip the division by 1) and another size.
    cfg = CFG if cell == 1.0 else CFG.replace(bev_cell=cell, bev_x_range=(-42.35, 42.35), bev_y_range=(-7.35, 7.35))
    drive = _drive(seed)
    for p, d, _ in drive[:2]:
        got_cells, got_stats = frame_cells(p, d, cfg)
        ref_cells, ref_stats = reference.frame_cells(p, d, cfg)
        assert got_stats == ref_stats and got_cells.packed.tobytes() == ref_cells.packed.tobytes()
    history = [(frame_cells(p, d, cfg)[0], pose) for p, d, pose in drive]
    history[3] = None  # a missing frame
    history[5] = (frame_cells(np.zeros((0, 3)), Detections.empty(), cfg)[0], drive[5][2])  # an empty sweep
    now = drive[-1][2]
    got = render_stack(history, now, cfg, out=np.full(cfg.bev_shape, 3.0, np.float32))
    ref = reference.render_stack(history, now, cfg)
    assert got.dtype == ref.dtype and got.tobytes() == ref.tobytes()
    assert np.count_nonzero(got[2]) > 0 and np.count_nonzero(got[4]) > 100  # codes and lidar both exercised


def test_render_stack_edge_cells_bit_identical(tick_form):
    """Cells on the grid's edges and outside it, weights of every size, a frame with no cell inside."""
    rng = np.random.default_rng(7)
    nx, ny = CFG.bev_size
    edges = np.array([X0, X0 + nx - 1e-9, X0 + nx, X0 - 1e-12, 0.0, np.nextafter(X0 + nx, 0)])
    history = []
    for k in range(F):
        m = 50 + 10 * k
        x = np.concatenate([rng.choice(edges, 20), rng.uniform(X0 - 5, X0 + nx + 5, m)])
        y = np.concatenate([rng.uniform(Y0, Y0 + ny, 20), rng.uniform(Y0 - 5, Y0 + ny + 5, m)])
        n = rng.integers(1, 500, len(x)).astype(np.float64)
        cells = FrameCells(x, y, n, np.floor(n * rng.uniform(0, 1, len(x))), rng.integers(0, 4, len(x)).astype(np.int8),
                           rng.integers(0, 4, len(x)).astype(np.int8))
        if k == 4:
            cells = FrameCells(x + 1e4, y, n, n, cells.cls, cells.state)  # every cell far outside the grid
        history.append((cells, np.array([0.7 * k, -0.1 * k, 0.02 * k])))
    got = render_stack(history, history[-1][1], CFG)
    ref = reference.render_stack(history, history[-1][1], CFG)
    assert got.tobytes() == ref.tobytes()
    assert not got[:, 4].any() and got[4].any()



def test_render_stack_sparse_frames_and_large_lidar_counts_bit_identical(tick_form):
    """Only a few frames kept (the compiled form zeroes the blocks around them itself, so a dirty
    out buffer must come back as zeros there), and lidar counts past the log1p table or not whole
    (they take np.log1p, not the table)."""
    from plop_runtime.bev import LOG1P_TABLE

    x = np.array([0.2, 5.3, -7.9, 12.0, 30.4, -40.1])
    y = np.array([0.1, -2.2, 3.3, 8.0, -9.5, 0.0])
    lidar = np.array([LOG1P_TABLE - 1, LOG1P_TABLE, 3 * LOG1P_TABLE + 7, 2.5, 0.0, 1e9])
    cells = FrameCells(x, y, np.ones(6), lidar, np.zeros(6, np.int8), np.zeros(6, np.int8))
    history = [None] * F
    history[2] = (cells, np.array([0.0, 0.0, 0.1]))
    history[7] = (cells, np.array([1.0, 0.5, 0.0]))
    now = np.array([2.0, 0.4, -0.05])
    got = render_stack(history, now, CFG, out=np.full(CFG.bev_shape, np.nan, np.float32))
    ref = reference.render_stack(history, now, CFG)
    assert got.tobytes() == ref.tobytes()
    assert np.count_nonzero(got[4, 2]) == 5 and not got[:, [0, 1, 3, 6, 8, F - 1]].any()


def test_log1p_table_is_numpys_log1p():
    """The compiled binning's table holds exactly what np.log1p gives a count, whatever the array around it."""
    from plop_runtime.bev import LOG1P_TABLE, _log1p_table

    table = _log1p_table()
    counts = np.arange(LOG1P_TABLE, dtype=np.float64)
    assert table.dtype == np.float32 and table.shape == (LOG1P_TABLE,)
    rng = np.random.default_rng(0)
    for size in (1, 3, 7, 8, 17, 1000):
        pick = rng.integers(0, LOG1P_TABLE, size)
        assert np.log1p(counts[pick]).astype(np.float32).tobytes() == table[pick].tobytes()
    for k in (0, 1, 2, 255, LOG1P_TABLE - 1):
        assert np.float32(np.log1p(np.float64(k))) == table[k]

def test_stored_sample_bev_is_reproduced_bit_for_bit(tick_form):
    """A fixed drive through the runtime's InputBuilder gives the stored digest of the BEV and image."""
    import hashlib

    from plop_runtime.tools.replay import procedural_drive
    from plop_runtime.stream import InputBuilder

    builder = InputBuilder(CFG)
    for frame in procedural_drive(22, seed=3, points=3000, image_size=(90, 160)):
        builder.push(frame)
    feeds = builder.build().feeds
    digest = {k: hashlib.sha256(np.ascontiguousarray(feeds[k]).tobytes()).hexdigest()[:16] for k in ("bev", "image")}
    assert digest == STORED_DIGESTS, digest


# sha256 (first 16 hex digits) of the feeds above, computed with the implementation before the
# one-pass rasteriser (commit cd2f98f: frame-by-frame render_stack, step-by-step frame_cells).
STORED_DIGESTS = {"bev": "4d3fe38ad5381616", "image": "b55e22ba1a97e845"}
