"""plop_runtime.metrics (numpy) against hand-computed values, and the torch-side TrajectoryEvaluator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy.metrics import TrajectoryEvaluator, default_ks
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import InputError
from plop_runtime.metrics import (CA_STEPS, MetricAccumulator, agent_metrics, ca_steps, constant_acceleration,
                                  constant_velocity, format_table, means_from_coef, metric_names)

# One agent, two steps, truth along x. Mode A: 1 m to the left all along; mode B: exact, then 2.5 m long.
GT = np.array([[[1.0, 0.0], [2.0, 0.0]]])  # (1, T=2, 2)
MODE_A = [[1.0, 1.0], [2.0, 1.0]]
MODE_B = [[1.0, 0.0], [4.5, 0.0]]
MEANS = np.array([[MODE_A, MODE_B]])  # (1, K=2, T=2, 2)
PI = np.array([[0.3, 0.7]])  # B ranks first
MASK = np.ones((1, 2))


def test_hand_computed_two_modes() -> None:
    m, scored = agent_metrics(MEANS, PI, GT, MASK, ks=(1, 5))
    assert scored.tolist() == [True]
    v = {k: float(x[0]) for k, x in m.items()}
    # A: d = (1, 1) ADE 1, FDE 1, MSD 1, max 1.  B: d = (0, 2.5) ADE 1.25, FDE 2.5, MSD 3.125, max 2.5.
    assert v["minADE_1"] == pytest.approx(1.25) and v["minFDE_1"] == pytest.approx(2.5)
    assert v["minMSD_1"] == pytest.approx(3.125)
    assert v["minADE_5"] == pytest.approx(1.0) and v["minFDE_5"] == pytest.approx(1.0) and v["minMSD_5"] == 1.0
    assert v["MR_1"] == 1.0  # B misses (2.5 > 2)
    assert v["MR_5"] == 0.0  # A does not: a miss needs every top-k mode to miss
    assert v["confADE"] == pytest.approx(1.25) and v["confFDE"] == pytest.approx(2.5)
    assert v["weightFDE"] == pytest.approx(0.3 * 1.0 + 0.7 * 2.5)
    # Per axis, min over modes independently: x best is A (0), y best is B (0).
    assert v["minADE_5_x"] == 0.0 and v["minADE_5_y"] == 0.0
    assert v["minADE_1_x"] == pytest.approx(1.25) and v["minADE_1_y"] == 0.0
    assert v["minFDE_1_x"] == pytest.approx(2.5) and v["minFDE_5_y"] == 0.0
    assert v["confFDE_y"] == 0.0 and v["weightFDE_y"] == pytest.approx(0.3 * 1.0)
    assert v["weightFDE_x"] == pytest.approx(0.7 * 2.5)


def test_miss_rate_threshold_is_2m_inclusive_as_in_the_devkit() -> None:
    # The nuScenes devkit's code counts max error >= 2 m as a miss.
    means = np.array([[[[1.0, 0.0], [4.0, 0.0]]]])  # max error exactly 2 m: a miss
    m, _ = agent_metrics(means, np.ones((1, 1)), GT, MASK, ks=(1,))
    assert m["MR_1"][0] == 1.0
    m, _ = agent_metrics(means - [0.01, 0.0], np.ones((1, 1)), GT, MASK, ks=(1,))
    assert m["MR_1"][0] == 0.0


def test_nan_in_a_masked_prediction_step_does_not_reach_the_metrics() -> None:
    means = MEANS.copy()
    means[0, :, 1] = np.nan  # both modes NaN at step 2, which has no ground truth
    m, _ = agent_metrics(means, PI, GT, np.array([[1.0, 0.0]]), ks=(1, 5))
    assert all(np.isfinite(v).all() for v in m.values())
    assert m["minADE_5"][0] == 0.0 and m["confADE"][0] == 0.0  # B is exact at step 1


def test_top_mode_is_best_entropy_and_failed_agents() -> None:
    m, _ = agent_metrics(MEANS, PI, GT, MASK, ks=(1,))
    assert m["top1_is_best"][0] == 0.0  # B ranks first, A has the smaller ADE
    assert m["top_pi"][0] == pytest.approx(0.7)
    assert m["pi_entropy"][0] == pytest.approx(-(0.3 * np.log(0.3) + 0.7 * np.log(0.7)))
    m, _ = agent_metrics(MEANS, PI[:, ::-1].copy(), GT, MASK, ks=(1,))
    assert m["top1_is_best"][0] == 1.0
    # A failed agent (no prediction) is a miss and a wrong top mode even when its means are exact.
    exact = np.repeat(GT[:, None], 2, axis=1)
    m, _ = agent_metrics(exact, PI, GT, MASK, ks=(1, 5), failed=np.array([True]))
    assert m["MR_1"][0] == 1.0 and m["MR_5"][0] == 1.0 and m["top1_is_best"][0] == 0.0
    assert m["minADE_1"][0] == 0.0
    with pytest.raises(InputError, match="failed must be"):
        agent_metrics(exact, PI, GT, MASK, failed=np.array([True, False]))


def test_calibration_bins_and_ece() -> None:
    acc = MetricAccumulator(ks=(1,))
    exact = np.array([[MODE_A, GT[0].tolist()]])  # mode 1 exact: always the best mode
    # Four agents, top weight 0.9 on the exact mode for three (right), on the wrong mode for one.
    for pi in ([[0.1, 0.9]], [[0.1, 0.9]], [[0.1, 0.9]], [[0.9, 0.1]]):
        acc.add(exact, np.array(pi), GT, MASK)
    cal = acc.calibration(bins=10)
    assert cal["count"] == 4 and cal["top1_is_best"] == pytest.approx(0.75)
    top_bin = cal["bins"][9]
    assert top_bin["count"] == 4 and top_bin["confidence"] == pytest.approx(0.9) and top_bin["accuracy"] == 0.75
    assert cal["ece_top"] == pytest.approx(0.15)
    # All modes: 8 pairs; weight 0.9 right 3 / 4 times, weight 0.1 right 1 / 4 times.
    assert cal["ece_all"] == pytest.approx(0.5 * 0.15 + 0.5 * 0.15)
    empty = MetricAccumulator().calibration()
    assert empty["count"] == 0 and np.isnan(empty["ece_top"])


def test_top_k_ranking_uses_pi_not_order() -> None:
    # Five modes; the exact one has the third highest pi: inside top-5, outside top-1.
    means = np.repeat(GT[:, None] + 10.0, 5, axis=1)
    means[0, 4] = GT[0]
    pi = np.array([[0.3, 0.1, 0.05, 0.35, 0.2]])
    m, _ = agent_metrics(means, pi, GT, MASK, ks=(1, 2, 3))
    assert m["minADE_1"][0] > 10 and m["minADE_2"][0] > 10 and m["minADE_3"][0] == 0.0
    # k above K uses all modes (nuScenes convention)
    m, _ = agent_metrics(means, pi, GT, MASK, ks=(10,))
    assert m["minADE_10"][0] == 0.0


def test_masked_steps_and_unscored_agents() -> None:
    gt = np.concatenate([GT, GT])  # (2, 2, 2)
    mask = np.array([[1.0, 0.0], [0.0, 0.0]])  # agent 0: step 1 only; agent 1: nothing
    means = np.concatenate([MEANS, MEANS])
    gt[0, 1] = np.nan  # a missing step may hold anything
    m, scored = agent_metrics(means, np.concatenate([PI, PI]), gt, mask, ks=(5,))
    assert scored.tolist() == [True, False]
    assert m["minFDE_5"].tolist() == [0.0]  # the last valid step is step 1, where B is exact
    assert m["minADE_5"].tolist() == [0.0] and m["MR_5"].tolist() == [0.0]
    assert np.isfinite(m["confFDE"]).all()


def test_constant_velocity() -> None:
    # Steady 1 m/s along x, then a kink: the 0.5 s average and the last-two-points velocity differ.
    past = np.array([[[-5.0, 0.0], [-4.0, 0.0], [-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]])
    pred = constant_velocity(past, horizon=3, dt=1.0, steps=5)
    np.testing.assert_allclose(pred, [[[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]]])
    kinked = past.copy()
    kinked[0, -2] = [-0.5, -1.0]
    kinked[0, -1] = [0.0, 0.0]
    np.testing.assert_allclose(constant_velocity(kinked, 1, 1.0, steps=1), [[[[0.5, 1.0]]]])
    np.testing.assert_allclose(constant_velocity(kinked, 1, 1.0, steps=5), [[[[1.0, 0.0]]]])  # (0 - (-5)) / 5
    # A past shorter than the window uses what there is.
    np.testing.assert_allclose(constant_velocity(past[:, -2:], 1, 0.5, steps=5), [[[[1.0, 0.0]]]])
    with pytest.raises(InputError, match="past must be"):
        constant_velocity(past[:, -1:], 1, 1.0, steps=5)
    with pytest.raises(InputError, match="steps must be >= 1"):
        constant_velocity(past, 1, 1.0, steps=0)


def test_constant_acceleration() -> None:
    # x(s) = 2 s + 0.5 * 3 s^2 on the past s = -4 .. 0 (dt 1): 2-step windows recover a = 3 exactly;
    # v is the mean velocity of the last window (the rule measured best on the main job's data).
    s_ = np.arange(-4.0, 1.0)
    past = np.stack([2.0 * s_ + 1.5 * s_ ** 2, np.zeros_like(s_)], axis=-1)[None]  # (1, 5, 2)
    pred = constant_acceleration(past, horizon=2, dt=1.0, steps=2)  # (1, 1, 2, 2)
    v = (past[0, -1, 0] - past[0, -3, 0]) / 2.0  # mean velocity over the last 2 s: 2 - 3 = -1
    np.testing.assert_allclose(pred[0, 0, :, 0], [v * 1 + 1.5 * 1, v * 2 + 1.5 * 4])
    np.testing.assert_allclose(pred[0, 0, :, 1], 0.0)
    # A 3-row past allows w = 1 only; a 2-row past is constant velocity.
    np.testing.assert_allclose(constant_acceleration(past[:, -3:], 1, 1.0, steps=2),
                               constant_acceleration(past, 1, 1.0, steps=1))
    np.testing.assert_allclose(constant_acceleration(past[:, -2:], 3, 1.0, steps=2),
                               constant_velocity(past[:, -2:], 3, 1.0, steps=1))
    with pytest.raises(InputError, match="steps must be >= 1"):
        constant_acceleration(past, 1, 1.0, steps=0)
    # One rule for the model's acceleration prior and the baseline.
    cfg = PLOPConfig.preset("tiny")
    assert ca_steps(cfg.replace(accel_prior_steps=3)) == 3 and ca_steps(cfg.replace(accel_prior_steps=0)) == CA_STEPS


def test_one_velocity_rule_for_the_prior_and_the_baseline() -> None:
    cfg = PLOPConfig.preset("tiny")
    assert cfg.cv_steps == cfg.velocity_prior_steps == 5
    assert cfg.replace(velocity_prior_steps=0).cv_steps == 1


def test_means_from_coef() -> None:
    coef = np.zeros((1, 1, 2, 2))
    coef[0, 0, 0] = [1.0, 2.0]  # x = t^2 + 2 t
    coef[0, 0, 1] = [0.0, -1.0]  # y = -t
    means = means_from_coef(coef, horizon=2, dt=0.5)
    np.testing.assert_allclose(means, [[[[1.25, -0.5], [3.0, -1.0]]]])


def test_accumulator_merge_groups_and_table() -> None:
    a, b = MetricAccumulator(ks=(1, 5)), MetricAccumulator(ks=(1, 5))
    assert a.add(MEANS, PI, GT, MASK, groups=np.array([1])) == 1
    exact = np.array([[MODE_B, MODE_B]])
    exact[0, :, 1] = GT[0, 1]
    b.add(exact, PI, GT, MASK, groups=np.array([3]))
    a.merge(b)
    s = a.summary()
    assert s["count"] == 2
    assert s["minADE_1"] == pytest.approx((1.25 + 0.0) / 2) and s["MR_1"] == pytest.approx(0.5)
    groups = a.summary_by_group()
    assert list(groups) == ["1", "2-3"]
    assert groups["1"]["minADE_1"] == pytest.approx(1.25) and groups["2-3"]["minADE_1"] == 0.0
    assert list(a.summary_by_group(bins=None)) == ["1", "3"]
    table = format_table({"model": s, "other": {"minADE_1": 0.5}}, ["minADE_1", "MR_1", "count"], title="T")
    lines = table.splitlines()
    assert lines[0] == "T" and "model" in lines[1] and "other" in lines[1]
    assert lines[3].split() == ["minADE_1", "0.625", "0.500"]
    assert lines[4].split() == ["MR_1", "0.500", "-"]
    assert lines[5].split() == ["count", "2", "-"]
    with pytest.raises(InputError, match="cannot merge"):
        a.merge(MetricAccumulator(ks=(1,)))


def test_empty_accumulator_and_bad_shapes() -> None:
    acc = MetricAccumulator()
    assert acc.count == 0 and np.isnan(acc.summary()["minADE_1"])
    with pytest.raises(InputError, match=r"expected means \(M, K, T, 2\)"):
        acc.add(MEANS[0], PI, GT, MASK)
    with pytest.raises(InputError, match="groups must be"):
        acc.add(MEANS, PI, GT, MASK, groups=np.array([1, 2]))
    assert metric_names((1,))[:4] == ["minADE_1", "minFDE_1", "minMSD_1", "MR_1"]


def test_trajectory_evaluator_on_a_torch_batch() -> None:
    cfg = PLOPConfig.preset("tiny").replace(num_modes=2, horizon=2, degree=1, dt=1.0, accel_prior_steps=0)
    assert default_ks(cfg) == (1, 2, 5, 10)
    ev = TrajectoryEvaluator(cfg)
    # Ego moves at 1 m/s along x; the model's mode 1 (pi 0.9) is exact, mode 0 is 1 m left.
    coef = torch.tensor([[[[1.0], [1.0]], [[1.0], [0.0]]]])  # (1, K, 2, 1)
    past = torch.tensor([[[-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]])
    outputs = {"ego_coef": coef, "ego_pi": torch.tensor([[0.1, 0.9]]),
               # two neighbours, the second absent; the present one's future is relative to its position
               "nbr_coef": torch.zeros(1, 2, 2, 2, 1), "nbr_pi": torch.full((1, 2, 2), 0.5)}
    batch = {"ego_past": past, "command": torch.tensor([0]), "ego_future": torch.tensor([[[1.0, 0.0], [2.0, 0.0]]]),
             "ego_future_mask": torch.ones(1, 2),
             "nbr_past": torch.tensor([[[[9.0, 5.0], [10.0, 5.0], [10.0, 5.0]], [[0.0, 0.0]] * 3]]),
             "nbr_mask": torch.tensor([[1.0, 0.0]]),
             "nbr_future": torch.tensor([[[[0.0, 0.0], [0.0, 3.0]], [[0.0, 0.0]] * 2]]),
             "nbr_future_mask": torch.ones(1, 2, 2)}
    ev.add_batch(outputs, batch)
    s = ev.summary()
    assert s["ego"]["model"]["minADE_1"] == 0.0 and s["ego"]["model"]["confADE"] == 0.0
    assert s["ego"]["cv"]["minADE_1"] == 0.0  # constant velocity is exact here too
    assert s["ego"]["ca"]["minADE_1"] == 0.0  # and so is constant acceleration (zero acceleration)
    assert s["nbr"]["model"]["count"] == 1 and s["nbr"]["model"]["minFDE_2"] == pytest.approx(3.0)
    # CV of the neighbour: (10 - 9) / 2 = 0.5 m/s along x -> (0.5, 0), (1, 0) vs (0, 0), (0, 3)
    assert s["nbr"]["cv"]["minFDE_1"] == pytest.approx(np.hypot(1.0, 3.0))
    assert list(s["ego"]["by_agents_in_scene"]["model"]) == ["2-3"]  # ego + one present neighbour
    assert s["ego"]["calibration"]["top1_is_best"] == 1.0 and s["ego"]["model"]["top1_is_best"] == 1.0
    assert list(s["ego"]["by_command"]) == [cfg.commands[0]]
    assert s["cv_velocity_steps"] == cfg.cv_steps
    table = ev.table()
    assert "ego PLOP" in table and "nbr CV" in table and "ego CA" in table and "minADE_2" in table and "By number of agents" in table
    assert "ECE_top" in table and "Ego by navigation command" in table
