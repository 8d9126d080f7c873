"""Property-based tests over the runtime's public inputs (hypothesis).

Every case must end in either a typed PlopError whose message names the problem, or a finite
prediction whose health report flags what was degraded: never another exception, never NaN or
Inf in an output. Expected counts (invalid boxes, duplicates, dropped neighbours, non-finite
points) are computed here from the documented rules, not by calling the runtime's helpers.

The neighbour property: the neighbour head sees [BEV code, own track code] only, so adding a
neighbour row must not change another neighbour's (or the ego's) outputs when the BEV is the same.
It is checked on the engine with identical BEV / image / ego feeds, and on the Predictor with an
extra vehicle placed outside the BEV capture area (so the BEV cannot change) but inside the
detection selection (so it becomes a neighbour row).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from plop_runtime import Predictor
from plop_runtime.errors import CommandError, FrameRateError, InputError, PlopError, TimestampError
from plop_runtime.tracks import MIN_FRAME_GAP
from plop_runtime.frames import Detections, Frame
from plop_runtime.stream import InputBuilder

FUZZ = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


import test_bundle as bundles  # noqa: E402 (tests/runtime/conftest.py puts this folder on sys.path)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    folder = bundles.make_bundle(tmp_path_factory.mktemp("fuzz"))
    with Predictor.from_bundle(folder, threads=1) as p:
        yield p


def _box(x, y, yaw=0.0, length=4.5, width=1.9):
    return [x, y, yaw, length, width]


def drive(n: int = 4, t0: float = 10.0, vehicles=((12.0, 3.5), (-8.0, -3.5)), seed: int = 0) -> list[Frame]:
    """A short straight drive at 8 m/s with a small sweep, a small camera frame and tracked cars."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        pts = np.column_stack([rng.uniform(-40, 40, 200), rng.uniform(-10, 10, 200), rng.uniform(0.3, 2.0, 200)])
        det = Detections(np.arange(len(vehicles), dtype=np.int64), np.ones(len(vehicles), np.int64),
                         np.full(len(vehicles), 2, np.int64),
                         np.array([_box(x, y) for x, y in vehicles]).reshape(-1, 5))
        frames.append(Frame(timestamp=t0 + 0.1 * i, ego_pose=np.array([0.8 * i, 0.0, 0.0]), lidar=pts,
                            detections=det, image=rng.integers(0, 256, (36, 64, 3), dtype=np.uint8)))
    return frames


def assert_finite(prediction) -> None:
    for agent in prediction.agents():
        for name in ("coef", "pi", "means", "sigmas", "origin"):
            value = getattr(agent, name)
            assert np.isfinite(value).all(), f"{agent.agent}.{name} is not finite"
        assert np.isclose(agent.pi.sum(), 1.0, atol=1e-4)
    assert np.isfinite(prediction.target_point()).all()


def outcome(run, names: tuple[str, ...]):
    """Run ``run()``: a PlopError must name one of ``names``; otherwise the prediction must be finite."""
    try:
        prediction = run()
    except PlopError as exc:
        text = str(exc).lower()
        assert any(n in text for n in names), f"{type(exc).__name__} does not name {names}: {exc}"
        return exc
    assert_finite(prediction)
    return prediction


def last_with(frames: list[Frame], **changes) -> list[Frame]:
    import dataclasses

    return frames[:-1] + [dataclasses.replace(frames[-1], **changes)]


# --- lidar sweeps ----------------------------------------------------------------------------------

_VALUES = st.one_of(st.floats(-80, 80), st.floats(-80, 80), st.floats(-80, 80),
                    st.sampled_from([np.nan, np.inf, -np.inf, 1e30, -1e30, 1e300, 0.0, -0.0]))


@FUZZ
@given(points=hnp.arrays(np.float64, st.tuples(st.integers(0, 400), st.sampled_from([3, 4])), elements=_VALUES),
       dtype=st.sampled_from([np.float64, np.float32, np.float16]))
@example(points=np.full((50, 3), np.nan), dtype=np.float64)  # all invalid
@example(points=np.zeros((0, 4)), dtype=np.float32)  # empty
def test_adversarial_sweeps_are_dropped_counted_and_flagged(predictor, points, dtype):
    with np.errstate(over="ignore"):
        sweep = points.astype(dtype)  # 1e30 is Inf in float16 / float32: still non-finite, still dropped
    pred = outcome(lambda: predictor.predict(last_with(drive(), lidar=sweep)), ())
    xyz = sweep[:, :3].astype(np.float64)
    non_finite = int((~np.isfinite(xyz).all(axis=1)).sum())
    counters = pred.health.counters
    assert counters["points_in"] == len(sweep)
    assert counters["points_non_finite"] == non_finite
    assert ("points_non_finite" in pred.health.flags) == (non_finite > 0)
    # Degraded above 5 % of the sweep, informational below (some lidars report every lost return as NaN).
    assert ("points_non_finite" in pred.health.degraded) == (non_finite > 0.05 * len(sweep))
    kept = len(sweep) - non_finite - counters["points_ground"] - counters["points_out_of_range"]
    assert ("empty_sweep" in pred.health.degraded) == (kept == 0)


@pytest.mark.parametrize("sweep, match", [
    (np.zeros((5, 2)), r"shape \(M, 3\) or \(M, 4\).*got \(5, 2\)"),
    (np.zeros((5, 5)), r"got \(5, 5\)"),
    (np.zeros(12), r"got \(12,\)"),
    (np.zeros((2, 3, 3)), r"got \(2, 3, 3\)"),
    (np.array([["a", "b", "c"]]), "must be numeric, got dtype <U1"),
    (np.zeros((3, 3), complex), "must be numeric, got dtype complex128"),
    (np.zeros((3, 3), bool), "must be numeric, got dtype bool"),
    (None, "must be numeric, got dtype object"),
])
def test_unusable_sweeps_are_input_errors(predictor, sweep, match):
    with pytest.raises(InputError, match=match):
        predictor.predict(last_with(drive(), lidar=sweep))


def test_ten_times_the_usual_sweep(predictor):
    rng = np.random.default_rng(1)
    n = 300_000  # the procedural drive's realistic sweep is 30,000 points
    sweep = np.column_stack([rng.uniform(-100, 100, n), rng.uniform(-30, 30, n), rng.uniform(-1, 3, n),
                             rng.random(n)]).astype(np.float32)
    sweep[::1000, 0] = np.nan
    pred = predictor.predict(last_with(drive(), lidar=sweep))
    assert_finite(pred)
    assert pred.health.counters["points_in"] == n and pred.health.counters["points_non_finite"] == 300
    assert pred.health.counters["points_out_of_range"] > 0 and pred.health.counters["points_ground"] > 0


# --- detections ------------------------------------------------------------------------------------

_COORD = st.one_of(st.floats(-60, 60), st.sampled_from([np.nan, np.inf, -np.inf, 2e4, -9999.0]))
_SIZE = st.one_of(st.floats(0.5, 12), st.sampled_from([0.0, -1.0, -4.5, np.nan, np.inf, 1e30]))


@st.composite
def detections(draw, max_count: int = 45):
    m = draw(st.integers(0, max_count))
    ids = draw(hnp.arrays(np.int64, m, elements=st.integers(0, max(1, m // 2 + 3))))  # duplicates likely
    box = np.column_stack([draw(hnp.arrays(np.float64, m, elements=_COORD)),
                           draw(hnp.arrays(np.float64, m, elements=_COORD)),
                           draw(hnp.arrays(np.float64, m, elements=st.floats(-10, 10))),
                           draw(hnp.arrays(np.float64, m, elements=_SIZE)),
                           draw(hnp.arrays(np.float64, m, elements=_SIZE))]).reshape(m, 5)
    cls = draw(hnp.arrays(np.int64, m, elements=st.integers(0, 2)))
    state = draw(hnp.arrays(np.int64, m, elements=st.integers(0, 2)))
    return Detections(ids, cls, state, box)


def _expected(det: Detections, n_max: int) -> dict[str, int]:
    box = np.asarray(det.box, np.float64)
    valid = [bool(np.isfinite(b).all() and b[3] > 0 and b[4] > 0 and abs(b[0]) < 1e4 and abs(b[1]) < 1e4) for b in box]
    seen, unique = set(), []
    for i, ok in enumerate(valid):
        if ok and int(det.track_id[i]) not in seen:
            seen.add(int(det.track_id[i]))
            unique.append(i)
    kept = sum(valid)
    return {"invalid": len(box) - kept, "duplicates": kept - len(unique), "unique": len(unique),
            "selected": min(len(unique), n_max), "dropped": max(0, len(unique) - n_max),
            "ids": {int(det.track_id[i]) for i in unique}}


@FUZZ
@given(det=detections())
def test_adversarial_detections_are_cleaned_counted_and_flagged(predictor, det):
    n_max = predictor.config.max_neighbours
    want = _expected(det, n_max)
    pred = outcome(lambda: predictor.predict(last_with(drive(), detections=det)), ())
    c = pred.health.counters
    assert (c["detections_invalid"], c["duplicate_track_ids"], c["neighbours_dropped"]) == \
        (want["invalid"], want["duplicates"], want["dropped"])
    assert len(pred.neighbours) == want["selected"]
    assert {a.track_id for a in pred.neighbours} <= want["ids"]
    for flag, count in (("detections_invalid", want["invalid"]), ("duplicate_track_ids", want["duplicates"]),
                        ("neighbours_dropped", want["dropped"])):
        assert (flag in pred.health.flags) == (count > 0)
        assert (flag in pred.health.degraded) == (count > 0 and flag != "neighbours_dropped")


@pytest.mark.parametrize("count", ["0", "N", "N+1", "10N"])
def test_zero_n_n_plus_one_and_ten_n_neighbours(predictor, count):
    n_max = predictor.config.max_neighbours
    m = {"0": 0, "N": n_max, "N+1": n_max + 1, "10N": 10 * n_max}[count]
    rng = np.random.default_rng(m)
    xy = np.column_stack([rng.uniform(-50, 50, m), rng.uniform(-9, 9, m)])
    vehicles = tuple(map(tuple, xy))
    pred = predictor.predict(drive(vehicles=vehicles))
    assert_finite(pred)
    assert len(pred.neighbours) == min(m, n_max)
    assert pred.health.counters["neighbours_dropped"] == max(0, m - n_max)
    if m > n_max:
        dist = np.hypot(xy[:, 0], xy[:, 1])
        assert {a.track_id for a in pred.neighbours} == set(np.argsort(dist, kind="stable")[:n_max].tolist())


@pytest.mark.parametrize("make, match", [
    (lambda: Detections(np.zeros((2, 1), np.int64), np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros((2, 5))),
     "track_id must be 1-D"),
    (lambda: Detections(np.zeros(2, np.int64), np.zeros(3, np.int64), np.zeros(2, np.int64), np.zeros((2, 5))),
     r"cls must have shape \(2,\)"),
    (lambda: Detections(np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros((2, 4))),
     r"box must have shape \(2, 5\)"),
    (lambda: Detections(np.zeros(1, np.int64), np.array([3]), np.zeros(1, np.int64), np.zeros((1, 5))),
     r"cls must be in 0..2"),
    (lambda: Detections(np.zeros(1, np.int64), np.zeros(1, np.int64), np.array([-1]), np.zeros((1, 5))),
     r"state must be in 0..2"),
])
def test_malformed_detections_are_input_errors(make, match):
    with pytest.raises(InputError, match=match):
        make()


# --- images ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("image, match", [
    (np.zeros((36, 64, 3), np.float32), "must be uint8.*dtype float32"),
    (np.zeros((36, 64, 3), np.uint16), "must be uint8.*dtype uint16"),
    (np.zeros((36, 64, 3), bool), "must be uint8.*dtype bool"),
    (np.zeros((36, 64), np.uint8), r"shape \(H, W, 3\).*shape \(36, 64\)"),
    (np.zeros((2, 36, 64, 3), np.uint8), r"shape \(2, 36, 64, 3\)"),
    (np.zeros((36, 64, 4), np.uint8), r"shape \(36, 64, 4\)"),
    (np.zeros((36, 64, 1), np.uint8), r"shape \(36, 64, 1\)"),
    (np.zeros((1, 1, 3), np.uint8), r"at least 2x2 pixels.*\(1, 1, 3\)"),
    (np.zeros((0, 64, 3), np.uint8), r"at least 2x2 pixels"),
    ("not an image", "must be uint8"),
])
def test_unusable_images_are_input_errors(predictor, image, match):
    with pytest.raises(InputError, match=match):
        predictor.predict(last_with(drive(), image=image))


@FUZZ
@given(h=st.integers(2, 400), w=st.integers(2, 400), seed=st.integers(0, 2**16), flip=st.booleans())
def test_any_image_size_gives_a_finite_prediction(predictor, h, w, seed, flip):
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    if flip:
        img = img[::-1, ::-1]  # negative strides, not contiguous
    pred = outcome(lambda: predictor.predict(last_with(drive(), image=img)), ())
    assert "image_missing" not in pred.health.degraded


def test_huge_image(predictor):
    img = np.full((3000, 5000, 3), 127, np.uint8)
    assert_finite(predictor.predict(last_with(drive(), image=img)))


# --- ego poses -------------------------------------------------------------------------------------

@FUZZ
@given(poses=st.lists(st.tuples(st.floats(allow_nan=True, allow_infinity=True, width=64),
                                st.floats(allow_nan=True, allow_infinity=True, width=64),
                                st.floats(-1e6, 1e6)), min_size=1, max_size=5))
@example(poses=[(1e300, 0.0, 0.0), (-1e300, 0.0, 0.0)])
@example(poses=[(3e38, -3e38, 0.0), (-3e38, 3e38, 1e6)])
def test_adversarial_poses(predictor, poses):
    frames = drive(n=len(poses))
    frames = [Frame(f.timestamp, np.array(p), f.lidar, f.detections, f.image) for f, p in zip(frames, poses)]
    outcome(lambda: predictor.predict(frames), ("ego_pose",))


@pytest.mark.parametrize("pose", [np.zeros(2), np.zeros(4), np.zeros((1, 3)), np.array([0.0, np.nan, 0.0]),
                                  np.array([np.inf, 0, 0])])
def test_malformed_poses_are_input_errors(predictor, pose):
    with pytest.raises(InputError, match="ego_pose must be 3 finite values"):
        predictor.predict(last_with(drive(), ego_pose=pose))


# --- timestamps ------------------------------------------------------------------------------------

_GAPS = st.one_of(st.floats(1e-9, 1.0), st.sampled_from([0.0, -0.1, -1e9, 0.1, 0.05, 0.149, 2.0, 1e3, 1e6, 1e9,
                                                          1.7e18, 1e300]))


@FUZZ
@given(gaps=st.lists(_GAPS, min_size=1, max_size=25), start=st.sampled_from([0.0, 1.7e9, -1e300, 1e15]))
@example(gaps=[1.7e18], start=0.0)  # nanoseconds passed as seconds
@example(gaps=[1e300, 1e300], start=-1e300)
def test_timestamps_equal_backwards_and_large_gaps(gaps, start):
    builder = InputBuilder(bundles_config())
    base = drive(n=1)[0]
    t = start
    accepted = None
    for i, gap in enumerate([0.0] + gaps):
        t_new = t + gap
        frame = Frame(t_new, np.array([0.8 * i, 0.0, 0.0]), base.lidar, base.detections, base.image)
        try:
            builder.push(frame)
        except FrameRateError as exc:  # faster than 100 Hz: refused by design (tracks.GridClock)
            assert accepted is not None and 0 < t_new - accepted < MIN_FRAME_GAP * builder.config.dt, str(exc)
            continue
        except TimestampError as exc:
            assert accepted is not None and not t_new > accepted, f"refused a newer frame: {exc}"
            assert "is not after the previous" in str(exc)
            continue
        except InputError as exc:
            assert not np.isfinite(t_new) and "timestamp must be finite" in str(exc)
            continue
        assert accepted is None or t_new > accepted
        accepted = t = t_new
        inputs = builder.build()
        for name, value in inputs.feeds.items():
            assert np.isfinite(value).all(), name
        if i > 0 and gap >= 2.0:  # longer than the 20-frame BEV history: every past slot is empty
            assert inputs.degradations.missing_frames == builder.config.bev_frames - 1


def bundles_config():
    from plop_runtime.config import PLOPConfig

    return PLOPConfig.preset("tiny")


def test_timestamp_errors_through_the_predictor(predictor):
    frames = drive(n=3)
    with pytest.raises(TimestampError, match=r"frame timestamp 10.1 is not after the previous 10.1"):
        predictor.predict([frames[0], frames[1], frames[1]])
    with pytest.raises(TimestampError, match="is not after the previous"):
        predictor.predict([frames[1], frames[0]])
    for bad in (np.nan, np.inf, "soon", None):
        with pytest.raises(InputError, match="timestamp must be finite seconds"):
            predictor.predict(last_with(frames, timestamp=bad))
    gap = predictor.predict(frames[:2] + last_with(frames, timestamp=1e6)[-1:])
    assert_finite(gap)
    assert "missing_frames" in gap.health.degraded and "ego_history_gaps" in gap.health.degraded


# --- commands --------------------------------------------------------------------------------------

@FUZZ
@given(command=st.one_of(st.text(max_size=12), st.integers(), st.none(), st.lists(st.text(max_size=3), max_size=2),
                         st.sampled_from(["Follow", "LEFT", " straight", "right\n", "follow\x00"])))
def test_unknown_commands_are_command_errors(predictor, command):
    assume(command not in predictor.config.commands)
    frames = drive(n=2)
    if command is not None:  # None as the argument means "the frame's command"
        with pytest.raises(CommandError, match=r"unknown command .*expected one of \['follow', 'left', 'straight', 'right'\]"):
            predictor.predict(frames, command=command)
    with pytest.raises(CommandError, match="unknown command"):
        predictor.predict(last_with(frames, command=command))


# --- neighbour independence ------------------------------------------------------------------------

@FUZZ
@given(n=st.integers(1, 9), extra=st.integers(1, 9), seed=st.integers(0, 2**16), masked=st.booleans())
def test_engine_neighbour_rows_are_independent(predictor, n, extra, seed, masked):
    n_max = predictor.config.max_neighbours
    extra = min(extra, n_max - n)
    assume(extra >= 1)
    builder = InputBuilder(predictor.config)
    for f in drive(n=3):
        builder.push(f)
    feeds = builder.build().copy().feeds
    rng = np.random.default_rng(seed)
    past = (10 * rng.standard_normal((1, n + extra, predictor.config.nbr_past, 2))).astype(np.float32)
    mask = np.ones((1, n + extra), np.float32)
    if masked:
        mask[0, n:] = 0.0
    small = dict(feeds, nbr_past=past[:, :n].copy(), nbr_mask=mask[:, :n].copy())
    large = dict(feeds, nbr_past=past, nbr_mask=mask)
    a = {k: v.copy() for k, v in predictor.runner.infer(small).items()}
    b = predictor.runner.infer(large)
    for name in ("nbr_coef", "nbr_sigma", "nbr_pi"):
        np.testing.assert_allclose(b[name][:, :n], a[name], rtol=1e-5, atol=1e-6, err_msg=name)
    for name in ("ego_coef", "ego_sigma", "ego_pi", "seg_logits"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-5, atol=1e-6, err_msg=name)


def _far_vehicle_drive(far: tuple[float, float] | None, n: int = 22) -> list[Frame]:
    frames = drive(n=n, vehicles=((12.0, 3.5), (-8.0, -3.5), (30.0, 0.0)), seed=5)
    if far is None:
        return frames
    out = []
    for f in frames:
        d = f.detections
        det = Detections(np.append(d.track_id, 99), np.append(d.cls, 2), np.append(d.state, 0),
                         np.vstack([d.box, _box(far[0], far[1], 0.3, 9.0, 2.5)]))
        out.append(Frame(f.timestamp, f.ego_pose, f.lidar, det, f.image, f.command))
    return out


@settings(max_examples=8, deadline=None, derandomize=True, database=None)
@given(x=st.floats(-300, 300), y=st.floats(27, 300), side=st.sampled_from([-1.0, 1.0]))
def test_predictor_far_vehicle_does_not_change_the_others(predictor, x, y, side):
    """A vehicle beyond the BEV capture area (|y| > 20.5 m + its half length) is still a neighbour row."""
    far = (x, side * y)
    with_far, without = _far_vehicle_drive(far), _far_vehicle_drive(None)
    b1, b2 = InputBuilder(predictor.config), InputBuilder(predictor.config)
    for f1, f2 in zip(with_far, without):
        b1.push(f1), b2.push(f2)
    np.testing.assert_array_equal(b1.build().feeds["bev"], b2.build().feeds["bev"])  # the premise

    a, b = predictor.predict(with_far), predictor.predict(without)
    assert {n.track_id for n in a.neighbours} == {0, 1, 2, 99} and {n.track_id for n in b.neighbours} == {0, 1, 2}
    others = {n.track_id: n for n in b.neighbours}
    for agent in a.neighbours:
        if agent.track_id == 99:
            continue
        ref = others[agent.track_id]
        np.testing.assert_allclose(agent.means, ref.means, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(agent.sigmas, ref.sigmas, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(agent.pi, ref.pi, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.ego.means, b.ego.means, rtol=1e-5, atol=1e-5)
