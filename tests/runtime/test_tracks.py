"""Track timing and gap filling: the frame-rate rule and the observed-span velocity of new tracks."""

from __future__ import annotations

import numpy as np
import pytest

from plop_runtime.config import PLOPConfig

from plop_runtime.errors import FrameRateError, TimestampError
from plop_runtime.metrics import constant_velocity
from plop_runtime.tracks import TrackFrame, encode_nbr_past, fill_gaps, log_ticks
from plop_runtime.frames import Detections


def _ticks(times, dt=0.1, max_gap=20):
    ticks, on_grid = log_ticks(np.asarray(times, np.float64), dt, max_gap)
    return ticks.tolist(), on_grid.tolist()


def test_grid_ticks_of_a_10hz_stream_with_lost_and_jittered_frames():
    assert _ticks([1.0, 1.1, 1.2]) == ([0, 1, 2], [True] * 3)
    assert _ticks([1.0, 1.1, 1.41]) == ([0, 1, 4], [True] * 3)  # two frames lost: a hole
    assert _ticks([1.0, 1.1, 1.2, 1.34, 1.36, 1.5]) == ([0, 1, 2, 3, 4, 5], [True] * 6)  # +-40 ms, 20 ms apart


def test_a_10hz_clock_jittering_by_40ms_keeps_its_ticks_once_the_grid_has_settled():
    # Uniform +-40 ms per frame: consecutive frames can be 20 ms or 180 ms apart. Once the grid's
    # phase (a mean over the frames seen) has settled, every frame keeps its own tick; in 400 such
    # one-minute streams, 5 had a frame off its tick after the first 2 s (a bad start took up to
    # 10 s to settle), and the builder resamples those windows (tests/runtime/test_frame_rates.py).
    rng = np.random.default_rng(3)
    times = 100.0 + 0.1 * np.arange(600) + rng.uniform(-0.04, 0.04, 600)
    ticks, on_grid = _ticks(times)
    assert ticks[10:] == list(range(ticks[10], ticks[10] + 590)) and all(on_grid[10:])
    assert ticks == sorted(ticks)


def test_a_drifting_10hz_clock_never_skips_a_tick():
    times = 5.0 + np.arange(3000) * 0.1002  # 0.2 % slow: 60 ms behind the nominal grid after 300 frames
    ticks, on_grid = _ticks(times)
    assert ticks == list(range(3000)) and all(on_grid)


@pytest.mark.parametrize("hz", [15.0, 20.0, 12.0])
def test_frames_faster_than_10hz_are_off_the_grid(hz):
    ticks, on_grid = _ticks(np.arange(60) / hz)
    assert not all(on_grid)  # each 2 s window holds frames off the grid: the builder resamples it
    assert ticks == sorted(ticks)


@pytest.mark.parametrize("gap", [0.0099, 0.001])
def test_a_stream_faster_than_100hz_is_refused(gap):
    with pytest.raises(FrameRateError, match=r"faster than 100 Hz.*Decimate it"):
        _ticks([1.0, 1.0 + gap])
    assert issubclass(FrameRateError, TimestampError)


def test_fill_gaps_linear_and_hold():
    values = np.zeros((1, 6, 2))
    known = np.array([[False, True, False, False, True, False]])
    values[0, 1] = [1.0, 10.0]
    values[0, 4] = [4.0, 40.0]
    lin = fill_gaps(values.copy(), known, "linear")
    # Step 0 precedes the first sighting: extrapolated back at the observed 1 m (10 m) per step.
    np.testing.assert_allclose(lin[0, :, 0], [0, 1, 2, 3, 4, 4])
    np.testing.assert_allclose(lin[0, :, 1], [0, 10, 20, 30, 40, 40])
    hold = fill_gaps(values.copy(), known, "hold")
    np.testing.assert_allclose(hold[0, :, 0], [0, 1, 1, 1, 4, 4])


def test_fill_gaps_single_sighting_and_empty_rows_hold():
    values = np.zeros((2, 4, 2))
    values[0, 3] = [5.0, 1.0]
    known = np.array([[False, False, False, True], [False] * 4])
    out = fill_gaps(values.copy(), known, "linear")
    np.testing.assert_allclose(out[0], [[5.0, 1.0]] * 4)  # seen once: no velocity to extrapolate
    np.testing.assert_allclose(out[1], 0.0)


def test_a_newly_seen_car_keeps_its_speed_in_the_window():
    # A neighbour seen for 3 ticks at 10 m/s in a 10-tick window: the fixed 0.5 s window of the
    # velocity rule (prior and CV baseline) reads 10 m/s, not the 4 m/s that holding would give.
    cfg = PLOPConfig.preset("tiny")
    dt, current = cfg.dt, 20
    frames = []
    for tick in (18, 19, 20):
        x = 10.0 * dt * (tick - current)  # 1 m per tick along x, at 0 now
        det = Detections(np.array([7]), np.array([1]), np.array([2]), np.array([[x + 5.0, 2.0, 0.0, 4.0, 2.0]]))
        frames.append(TrackFrame.from_detections(det, np.zeros(3), tick))
    past, gaps = encode_nbr_past(frames, np.array([7]), current, 0, np.zeros(3), cfg)  # (1, Pn, 2)
    np.testing.assert_allclose(past[0, -3:, 0], [3.0, 4.0, 5.0])
    np.testing.assert_allclose(np.diff(past[0, :, 0]), 1.0)  # straight line back in time
    cv = constant_velocity(past - past[:, -1:], 1, dt, cfg.cv_steps)  # (1, 1, 1, 2)
    np.testing.assert_allclose(cv[0, 0, 0], [10.0 * dt, 0.0], atol=1e-12)
    assert gaps == cfg.nbr_past - 3


# The compiled track window (plop_runtime/_tick.c: lookup + tracks) is bit-identical to the NumPy form.

def _random_track_frames(rng, ticks, ids_pool):
    frames = []
    for tick in ticks:
        present = rng.random(len(ids_pool)) < 0.6
        ids = ids_pool[present]
        box = np.column_stack([rng.uniform(-60, 60, len(ids)), rng.uniform(-20, 20, len(ids)),
                               rng.uniform(-3, 3, len(ids)), np.full(len(ids), 4.0), np.full(len(ids), 2.0)])
        det = Detections(rng.permutation(ids), np.ones(len(ids), np.int64), np.ones(len(ids), np.int64), box)
        pose = np.array([rng.uniform(-1e5, 1e5), rng.uniform(-1e5, 1e5), rng.uniform(-np.pi, np.pi)])
        frames.append(TrackFrame.from_detections(det, pose, tick))
    return frames


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gap_fill", ["linear", "hold"])
def test_track_windows_bit_identical_to_the_numpy_form(seed, gap_fill, compiled_and_numpy):
    from plop_runtime.tracks import encode_ego_past

    rng = np.random.default_rng(seed)
    cfg = PLOPConfig.preset("tiny").replace(gap_fill=gap_fill)
    current = 40
    ticks = sorted(set(rng.integers(current - cfg.nbr_past - 3, current + 1, 12).tolist()) | {current})
    ids_pool = np.array([3, 8, 11, 20, 21, 99, 1000])
    frames = _random_track_frames(rng, ticks, ids_pool)
    wanted = np.concatenate([frames[-1].track_id, [5, 77]])  # two never seen: all-unknown rows
    pose = np.array([rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3), rng.uniform(-np.pi, np.pi)])
    ego_ticks = np.array(sorted(rng.choice(np.arange(current - cfg.ego_past - 2, current + 1), 9, replace=False)))
    ego_poses = rng.uniform(-500, 500, (len(ego_ticks), 3))

    def windows():
        results = []
        for first in (0, current - 5, current):
            nbr, nbr_gaps = encode_nbr_past(frames, wanted, current, first, pose, cfg)
            ego, ego_gaps = encode_ego_past(ego_ticks, ego_poses, pose, current, first, cfg)
            results.append((nbr.tobytes(), nbr.shape, nbr_gaps, ego.tobytes(), ego.shape, ego_gaps))
        return results

    got, ref = compiled_and_numpy(windows)
    assert got == ref


def test_lookup_kernel_checks_its_frames(compiled_tick):
    xy, known = np.zeros((1, 4, 2)), np.zeros((1, 4), bool)
    ids = np.array([1], np.int64)
    with pytest.raises(ValueError, match="frame ids"):
        compiled_tick.lookup(ids, ((0, np.array([1], np.int32), np.zeros((1, 2))),), xy, known)
    with pytest.raises(ValueError, match="slot 4 outside"):
        compiled_tick.lookup(ids, ((4, np.array([1], np.int64), np.zeros((1, 2))),), xy, known)
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        compiled_tick.lookup(ids, ((0, np.array([1], np.int64), np.zeros((2, 2))),), xy, known)
    compiled_tick.lookup(ids, ((np.int64(2), np.array([0, 1, 5], np.int64), np.arange(6.0).reshape(3, 2)),), xy, known)
    assert known.tolist() == [[False, False, True, False]] and xy[0, 2].tolist() == [2.0, 3.0]
    with pytest.raises(TypeError):
        compiled_tick.lookup(ids, ((2.0, np.array([1], np.int64), np.zeros((1, 2))),), xy, known)


def test_track_windows_agree_with_the_numpy_form_on_odd_inputs(compiled_and_numpy):
    """NumPy integer ticks, a float32 pose (its cosine in float32, as world_to_ego takes it) and two
    frames of one tick (the later one's column wins): the compiled window does what the NumPy one does."""
    from plop_runtime.tracks import encode_ego_past

    cfg = PLOPConfig.preset("tiny")
    det = lambda ids: Detections(np.array(ids), np.ones(len(ids), np.int64), np.ones(len(ids), np.int64),  # noqa: E731
                                 np.array([[3.0 * i, 1.0, 0.0, 4.0, 2.0] for i in ids]))
    frames = [TrackFrame.from_detections(det([1, 2]), np.zeros(3), 18), TrackFrame.from_detections(det([1]), np.zeros(3), 19),
              TrackFrame.from_detections(det([2]), np.zeros(3), 19), TrackFrame.from_detections(det([1, 2]), np.zeros(3), 20)]
    pose32 = np.array([0.5, -0.25, 0.3], np.float32)
    ego_ticks, ego_poses = np.array([17, 19, 20]), np.array([[0.0, 0.0, 0.1], [1.0, 0.2, 0.2], [2.0, 0.3, 0.3]])

    def windows():
        nbr, gaps = encode_nbr_past(frames, np.array([1, 2]), np.int64(20), np.int64(0), pose32, cfg)
        ego, ego_gaps = encode_ego_past(ego_ticks, ego_poses, pose32, np.int64(20), 0, cfg)
        return nbr.tobytes(), gaps, ego.tobytes(), ego_gaps

    got, ref = compiled_and_numpy(windows)
    assert got == ref
