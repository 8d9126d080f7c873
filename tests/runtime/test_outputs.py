"""Outputs: ranking, polynomial means, exact kinematics, mixture sampling, world frame, health."""

from __future__ import annotations

import numpy as np
import pytest

from plop_runtime.errors import InputError
from plop_runtime import poly
from plop_runtime.geometry import world_to_ego
from plop_runtime.health import HealthReport
from plop_runtime.outputs import OutputDecoder, Prediction, rank_modes, seg_classes
from plop_runtime.stream import Degradations

K, T, D, DT = 5, 40, 4, 0.1


def random_agents(a: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    coef = rng.normal(0, 0.5, (a, K, 2, D)).astype(np.float32)
    sigma = rng.uniform(0.1, 1.0, (a, K, 2, T)).astype(np.float32)
    logits = rng.normal(0, 1, (a, K))
    pi = (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).astype(np.float32)
    origins = rng.uniform(-20, 20, (a, 2))
    return coef, sigma, pi, origins


@pytest.fixture
def decoder():
    return OutputDecoder(T, DT, D)


def test_rank_modes_descending_and_stable():
    pi = np.array([[0.1, 0.3, 0.3, 0.2, 0.1]])
    np.testing.assert_array_equal(rank_modes(pi), [[1, 2, 3, 0, 4]])


def test_decoded_modes_ranked_and_means_on_grid(decoder):
    coef, sigma, pi, origins = random_agents()
    agents = decoder.agents(coef, sigma, pi, origins, ["a", "b", "c"], [1, 2, 3], ["car", "truck", "car"])
    times = DT * np.arange(1, T + 1)
    for i, agent in enumerate(agents):
        order = np.argsort(-pi[i], kind="stable")
        np.testing.assert_array_equal(agent.pi, pi[i][order])
        assert np.all(np.diff(agent.pi) <= 0)
        np.testing.assert_array_equal(agent.coef, coef[i][order])
        np.testing.assert_array_equal(agent.sigmas, np.swapaxes(sigma[i][order], -1, -2))
        # Mean = origin + a0 t^4 + a1 t^3 + a2 t^2 + a3 t, written out by hand.
        c = agent.coef
        by_hand = (c[..., 0:1] * times**4 + c[..., 1:2] * times**3 + c[..., 2:3] * times**2 + c[..., 3:4] * times)
        np.testing.assert_allclose(agent.means, np.swapaxes(by_hand, -1, -2) + origins[i], atol=1e-9)
        np.testing.assert_allclose(agent.at(times), agent.means, atol=1e-9)
        np.testing.assert_allclose(agent.at(0.0, mode=2)[0], origins[i], atol=1e-12)
        np.testing.assert_allclose(agent.best, agent.means[0])
    assert agents[1].track_id == 2 and agents[1].cls == "truck" and agents[1].agent == "b"
    assert decoder.agents(coef[:0], sigma[:0], pi[:0], origins[:0], []) == []


def test_kinematics_exact_against_finite_differences(decoder):
    coef, sigma, pi, origins = random_agents(1, seed=1)
    agent = decoder.agents(coef, sigma, pi, origins, ["x"])[0]
    t = np.linspace(0.3, 3.7, 9)
    h = 1e-4
    kin = agent.kinematics(t, mode=1)
    pos = agent.at(t, mode=1)
    plus, minus = agent.at(t + h, mode=1), agent.at(t - h, mode=1)
    vel = (plus - minus) / (2 * h)
    acc = (plus - 2 * pos + minus) / h**2
    np.testing.assert_allclose(np.column_stack([kin["x"], kin["y"]]), pos, atol=1e-12)
    np.testing.assert_allclose(np.column_stack([kin["vx"], kin["vy"]]), vel, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.column_stack([kin["ax"], kin["ay"]]), acc, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(kin["heading"], np.arctan2(vel[:, 1], vel[:, 0]), atol=1e-6)
    # Curvature = d(heading)/ds: finite differences of heading over arc length.
    hp = agent.kinematics(t + h, mode=1)["heading"]
    hm = agent.kinematics(t - h, mode=1)["heading"]
    dheading = np.angle(np.exp(1j * (hp - hm)))
    np.testing.assert_allclose(kin["curvature"], dheading / (2 * h * kin["speed"]), rtol=1e-4, atol=1e-6)


def test_sampling_reproducible_and_matches_the_mixture(decoder):
    coef, sigma, pi, origins = random_agents(1, seed=2)
    agent = decoder.agents(coef, sigma, pi, origins, ["x"])[0]
    draws = agent.sample(20000, seed=7)
    assert draws.shape == (20000, T, 2) and np.isfinite(draws).all()
    np.testing.assert_array_equal(draws, agent.sample(20000, seed=7))
    assert not np.array_equal(draws[:10], agent.sample(10, seed=8))
    # Mixture mean and variance at one step, per axis.
    step = 25
    mix_mean = (agent.pi[:, None] * agent.means[:, step]).sum(0)
    mix_var = (agent.pi[:, None] * (agent.sigmas[:, step] ** 2 + agent.means[:, step] ** 2)).sum(0) - mix_mean**2
    assert np.all(np.abs(draws[:, step].mean(0) - mix_mean) < 4 * np.sqrt(mix_var / 20000))
    np.testing.assert_allclose(draws[:, step].var(0), mix_var, rtol=0.05)
    # Modes are picked with probability pi: well separated modes (5 m/s apart, sigma 0.1 m) make the
    # nearest mode mean identify each draw's mode.
    sep = np.zeros((1, K, 2, D), np.float32)
    sep[0, :, 0, -1] = 5.0 * np.arange(K)
    separated = decoder.agents(sep, np.full((1, K, 2, T), 0.1, np.float32), pi, origins, ["y"])[0]
    ends = separated.sample(20000, seed=9)[:, -1]  # (n, 2)
    nearest = np.argmin(np.linalg.norm(ends[:, None] - separated.means[None, :, -1], axis=-1), axis=1)
    np.testing.assert_allclose(np.bincount(nearest, minlength=K) / 20000, separated.pi, atol=0.015)
    assert agent.sample(0, seed=1).shape == (0, T, 2)
    with pytest.raises(InputError, match=r"n must be an integer in 0\.\.1000000"):
        agent.sample(-1)


def test_to_world_round_trip(decoder):
    coef, sigma, pi, origins = random_agents(1, seed=3)
    agent = decoder.agents(coef, sigma, pi, origins, ["x"])[0]
    pose = np.array([105.0, -40.0, 0.7])
    world = agent.to_world(pose)
    assert world.shape == agent.means.shape
    np.testing.assert_allclose(world_to_ego(world, pose), agent.means, atol=1e-9)
    np.testing.assert_allclose(world_to_ego(agent.origin_world(pose), pose), agent.origin, atol=1e-9)
    d = agent.to_dict()
    assert len(d["probabilities"]) == K and np.array(d["prediction"]).shape == (K, T, 2)


def test_seg_classes():
    logits = np.random.default_rng(0).normal(size=(7, 6, 9)).astype(np.float32)
    ids = seg_classes(logits)
    assert ids.dtype == np.uint8 and ids.shape == (6, 9)
    np.testing.assert_array_equal(ids, logits.argmax(0))
    out = np.zeros((6, 9), np.uint8)
    assert seg_classes(logits, out) is out


def test_seg_classes_is_numpy_argmax_with_ties_nans_and_infinities(tick_form):
    rng = np.random.default_rng(3)
    logits = rng.integers(-2, 3, (7, 33, 45)).astype(np.float32)  # many ties: the first maximum wins
    logits[rng.integers(0, 7, 40), rng.integers(0, 33, 40), rng.integers(0, 45, 40)] = np.nan
    logits[:, 0, 0] = [1, np.nan, 5, np.nan, 0, 0, 0]  # the first NaN wins, whatever follows
    logits[:, 0, 1] = -np.inf
    logits[3, 0, 2] = np.inf
    want = np.argmax(logits, axis=0).astype(np.uint8)
    got = seg_classes(logits)
    assert got.dtype == np.uint8 and got.shape == (33, 45) and np.array_equal(got, want)
    assert got[0, 0] == 1 and got[0, 1] == 0 and got[0, 2] == 3
    strided = np.ascontiguousarray(np.moveaxis(logits, 0, 2)).transpose(2, 0, 1)  # not C-contiguous
    assert np.array_equal(seg_classes(strided), want)
    buf = np.zeros((33, 45), np.uint8)
    assert seg_classes(logits, buf) is buf and np.array_equal(buf, want)
    assert np.array_equal(seg_classes(logits.astype(np.float64)), want)
    finite = rng.integers(-3, 4, (7, 224, 400)).astype(np.float32)  # no NaN: the vectorised path, ties everywhere
    finite[5, 100, 100] = np.inf
    assert np.array_equal(seg_classes(finite), np.argmax(finite, axis=0).astype(np.uint8))


def test_health_report_from_degradations():
    d = Degradations(points_in=100, points_non_finite=3, points_ground=20, neighbours_dropped=2, warmup=True)
    h = HealthReport.build(d, preprocess_ms=2.0, engine_ms=30.0, postprocess_ms=0.5, total_ms=32.5, deadline_ms=100.0)
    assert h.degraded == ("warmup",) and h.info == ("points_ground", "points_non_finite", "neighbours_dropped")
    assert h.flags == {"points_ground": "info", "points_non_finite": "info", "neighbours_dropped": "info",
                       "warmup": "degraded"}
    assert h.counters["points_ground"] == 20 and h.counters["points_non_finite"] == 3
    assert not h.overrun and not h.ok
    clean = HealthReport.build(Degradations(points_in=100), 1.0, 5.0, 0.1, 150.0, 100.0)
    assert clean.degraded == () and clean.overrun and not clean.ok
    fine = HealthReport.build(Degradations(points_in=100), 1.0, 5.0, 0.1, 6.1, 100.0)
    assert fine.ok and fine.to_dict()["ok"] is True and fine.to_dict()["total_ms"] == 6.1


def test_target_point_on_top_mode(decoder):
    coef, sigma, pi, origins = random_agents(1, seed=4)
    ego = decoder.agents(coef, sigma, pi, np.zeros((1, 2)), ["ego"])[0]
    pred = Prediction(ego=ego, neighbours=[], seg=None, health=HealthReport(), command="follow", timestamp=1.0)
    expected = np.array([poly.evaluate(ego.coef[0, a], [1.0])[0] for a in range(2)])
    np.testing.assert_allclose(pred.target_point(), expected, atol=1e-12)
    np.testing.assert_allclose(pred.target_point(2.0), ego.means[0, 19], atol=1e-9)


# The compiled output loops (plop_runtime/_tick.c: check, decode) give the NumPy form's bits. ----

@pytest.mark.parametrize("seed", range(4))
def test_decode_bit_identical_to_the_numpy_form(seed, compiled_and_numpy):
    rng = np.random.default_rng(seed)
    a, k, t, d = 11, 12, 40, 4
    dec = OutputDecoder(t, DT, d)
    coef = rng.normal(0, 3, (a, k, 2, d)).astype(np.float32)
    sigma = rng.uniform(0.01, 5, (a, k, 2, t)).astype(np.float32)
    pi = rng.dirichlet(np.ones(k), a).astype(np.float32)
    pi[1, [7, 2, 5]] = 0.5  # ties keep the network's order
    pi[2, [0, 4]] = np.nan  # NaN ranks last, in order
    pi[3, 3] = -0.0
    pi[3, 6] = 0.0
    origins = rng.uniform(-50, 50, (a, 2))
    got, ref = compiled_and_numpy(lambda: dec.decode(coef, sigma, pi, origins))
    for g, r in zip(got, ref):
        assert g.shape == r.shape and g.dtype == r.dtype and g.tobytes() == np.ascontiguousarray(r).tobytes()
    np.testing.assert_array_equal(got[0][1, :3], coef[1, [2, 5, 7]])
    assert np.isnan(got[1][2, -2:]).all()
    # The means are the polynomial on the grid (the basis product within rounding of BLAS's).
    np.testing.assert_allclose(got[2], np.swapaxes(got[0] @ dec._basis_t, -1, -2) + origins[:, None, None],
                               rtol=1e-12, atol=1e-9)


def _sum_orders(row):
    """NumPy's float64 sum of a float32 row, and the plain left-to-right one."""
    ref = float(np.add.reduce(row[None], axis=-1, dtype=np.float64)[0])
    seq = 0.0
    for v in row.astype(np.float64):
        seq += v
    return ref, seq


@pytest.mark.parametrize("k", [8, 12, 13, 20])  # under 8 modes NumPy sums left to right
def test_output_check_decides_as_numpy_at_the_tolerance_edge(k, tick_form, monkeypatch):
    """pi rows whose NumPy sum and a plain left-to-right sum straddle 1 + tolerance: the compiled
    check must sum in NumPy's order to decide the same."""
    from plop_runtime import outputs

    rng = np.random.default_rng(k)
    straddled = 0
    for _ in range(3000):
        row = (rng.random(k) * 10.0 ** rng.uniform(-12, 0, k)).astype(np.float32)
        row[0] = np.float32(1.0005) - row[1:].astype(np.float32).sum()
        ref, seq = _sum_orders(row)
        if ref == seq or min(ref, seq) <= 1.0:
            continue
        tol = (ref + seq) / 2 - 1.0
        if not min(ref, seq) < 1.0 + tol < max(ref, seq):
            continue
        straddled += 1
        monkeypatch.setattr(outputs, "PI_TOLERANCE", tol)
        coef = np.zeros((1, k, 2, 4), np.float32)
        sigma = np.ones((1, k, 2, 5), np.float32)
        bad, _ = outputs.check_outputs(coef, sigma, row[None])
        assert bool(bad[0]) == (ref > 1.0 + tol)
    assert straddled >= 3


def test_output_check_fast_path_flags_what_numpy_flags(tick_form):
    from plop_runtime.outputs import check_outputs

    rng = np.random.default_rng(3)
    coef = rng.normal(size=(4, K, 2, D)).astype(np.float32)
    sigma = rng.uniform(0.1, 1, (4, K, 2, T)).astype(np.float32)
    pi = rng.dirichlet(np.ones(K), 4).astype(np.float32)
    bad, problems = check_outputs(coef, sigma, pi)
    assert not bad.any() and problems == []
    for field, index, value, message in [("coef", (1, 0, 0, 0), np.inf, "non-finite"), ("sigma", (2, 1, 1, 3), 0.0, "sigma <= 0"),
                                         ("sigma", (0, 0, 0, 0), np.nan, "non-finite"), ("pi", (3, 2), -0.1, "pi not a distribution")]:
        arrays = {"coef": coef.copy(), "sigma": sigma.copy(), "pi": pi.copy()}
        arrays[field][index] = value
        bad, problems = check_outputs(arrays["coef"], arrays["sigma"], arrays["pi"])
        assert bad.tolist() == [i == index[0] for i in range(4)] and message in problems[0]


def test_decode_without_modes_and_check_without_coefficients_agree_in_both_forms(tick_form):
    dec = OutputDecoder(T, DT, D)
    coef, sigma, pi = np.zeros((2, 0, 2, D), np.float32), np.zeros((2, 0, 2, T), np.float32), np.zeros((2, 0), np.float32)
    got = dec.decode(coef, sigma, pi, np.zeros((2, 2)))
    assert [g.shape for g in got] == [(2, 0, 2, D), (2, 0), (2, 0, T, 2), (2, 0, T, 2)]
    from plop_runtime.outputs import check_outputs

    with pytest.raises(ValueError):  # no coefficients to check: NumPy's reductions refuse, the compiled form too
        check_outputs(np.zeros((1, K, 2, 0), np.float32), np.ones((1, K, 2, T), np.float32),
                      np.full((1, K), 1 / K, np.float32))
