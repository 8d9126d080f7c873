"""Situation strata (issue 24): the generator stages what only the sensors reveal, logs its truth, and
every evaluation reports the model beside the physics baselines per stratum."""

from __future__ import annotations

import numpy as np
import pytest

from plop_deploy.data import situations as sit
from plop_deploy.data.synth.generator import GENERATOR_VERSION, simulate_scene
from plop_deploy.data.synth.traffic import LIGHT_STATES
from plop_deploy.metrics import TrajectoryEvaluator, ca_miss_mask
from plop_runtime.config import PLOPConfig

DT = 0.1
TINY = PLOPConfig.preset("tiny")


def _track(v0: float, a: float, steps: int, start: int) -> np.ndarray:
    """Positions along x at t = start*dt .. (start + steps - 1)*dt of a point starting at 0 with v0, a."""
    t = DT * np.arange(start, start + steps)
    return np.stack([v0 * t + 0.5 * a * t * t, np.zeros_like(t)], -1)


def test_motion_tags_from_the_ego_track():
    past = _track(0.0, 0.0, 20, -19)  # standing
    assert sit.motion_tags(past, _track(0.0, 1.5, 40, 1), np.ones(40), DT) == sit.TAGS["starting"]
    assert sit.motion_tags(past, np.zeros((40, 2)), np.ones(40), DT) == sit.TAGS["stopped"]
    moving = _track(10.0, 0.0, 20, -19) - _track(10.0, 0.0, 20, -19)[-1]
    assert sit.motion_tags(moving, _track(10.0, 0.0, 40, 1), np.ones(40), DT) == 0  # free driving
    theta = np.linspace(0, np.pi / 2, 41)[1:]  # a quarter circle of 15 m radius over 4 s
    turn = np.stack([15 * np.sin(theta), 15 * (1 - np.cos(theta))], -1)
    assert sit.motion_tags(moving, turn, np.ones(40), DT) == sit.TAGS["turning"]
    assert sit.tag_names(0) == ["free"] and sit.tag_names(sit.TAGS["light"] | sit.TAGS["turning"]) == ["light", "turning"]
    assert sit.tag_names(sit.UNTAGGED) == ["untagged"]
    tags = np.array([0, 1, 3, 128])
    assert sit.stratum_mask(tags, "free").tolist() == [True, False, False, False]
    assert sit.stratum_mask(tags, "lead_braking").tolist() == [False, False, True, False]
    with pytest.raises(KeyError, match="unknown stratum"):
        sit.stratum_mask(tags, "rain")


def _truth(n: int = 60, **columns) -> dict[str, np.ndarray]:
    base = {"speed": 8.0, "accel": 0.0, "light_state": 0.0, "light_gap": np.inf, "lead_id": -1.0, "lead_gap": np.inf,
            "lead_speed": 0.0, "lead_accel": 0.0}
    out = {k: np.full(n, v, np.float64) for k, v in base.items()}
    for k, v in columns.items():
        out[k][:] = v
    return out


def test_truth_tags_light_ahead_turning_and_lead_braking():
    red = LIGHT_STATES.index("red")
    truth = _truth(light_gap=40.0, light_state=LIGHT_STATES.index("green"))
    assert sit.truth_tags(truth, 10, DT) == 0
    truth["light_state"][25:] = red  # turns red 1.5 s after frame 10: tagged (within the 2 s look-ahead)
    assert sit.truth_tags(truth, 10, DT) == sit.TAGS["light"] and sit.truth_tags(truth, 2, DT) == 0
    far = _truth(light_gap=90.0, light_state=red)
    assert sit.truth_tags(far, 10, DT) == 0
    lead = _truth(lead_id=7.0, lead_gap=20.0, lead_speed=6.0, lead_accel=-0.2)
    assert sit.truth_tags(lead, 10, DT) == 0
    lead["lead_accel"][8] = -3.0  # braked 0.2 s ago
    assert sit.truth_tags(lead, 10, DT) == sit.TAGS["lead_braking"]
    standing = _truth(lead_id=7.0, lead_gap=20.0, lead_speed=0.0)
    assert sit.truth_tags(standing, 10, DT) == sit.TAGS["lead_braking"]


def test_lead_braking_from_tracks_without_truth():
    ego_past = _track(8.0, 0.0, 20, -19) - _track(8.0, 0.0, 20, -19)[-1]
    nbr_past = np.zeros((2, 10, 2))
    nbr_past[0] = _track(8.0, 0.0, 10, -9) + [20.0, 0.3]  # ahead in the corridor
    nbr_past[1] = _track(8.0, 0.0, 10, -9) + [15.0, 6.0]  # beside: not a leader
    fut = np.zeros((2, 40, 2))
    fut[0] = _track(8.0, -3.0, 40, 1)  # brakes from 8 m/s: 2 m/s down within 1 s
    fut[0, 27:] = fut[0, 26]  # and stands
    mask = np.ones((2, 40))
    assert sit.track_lead_tags(ego_past, nbr_past, np.ones(2), fut, mask, DT) == sit.TAGS["lead_braking"]
    fut[0] = _track(8.0, 0.0, 40, 1)
    assert sit.track_lead_tags(ego_past, nbr_past, np.ones(2), fut, mask, DT) == 0


def test_generator_v2_stages_situations_deterministically():
    assert GENERATOR_VERSION >= 2
    seen = {"signal": set(), "events": set()}
    lights = 0
    for index in range(6):
        a = simulate_scene(5, index, 100, layout="crossroads", render=False)
        rows_a = [fr.truth for fr in a.frames]
        b = simulate_scene(5, index, 100, layout="crossroads", render=False)
        rows_b = [fr.truth for fr in b.frames]
        assert a.staged == b.staged and rows_a == rows_b  # a pure function of (seed, index)
        seen["signal"].add(a.staged["signal"])
        seen["events"] |= {e["kind"] for e in a.staged["events"]}
        assert set(rows_a[0]) >= {"speed", "light_state", "light_gap", "lead_id", "lead_gap", "ped_gap"}
        lights += any(r["light_gap"] < 60 and r["light_state"] >= LIGHT_STATES.index("yellow") for r in rows_a)
    assert len(seen["signal"] - {"none"}) >= 2 and seen["events"], seen
    assert lights >= 3  # a light ahead that shows yellow or red in most signalised scenes


def test_a_staged_lead_brake_makes_the_leader_brake():
    from plop_deploy.data.synth import traffic as tr

    for index in range(20):
        scene = simulate_scene(8, index, 120, layout="straight", render=False)
        events = [e for e in scene.staged["events"] if e["kind"] == "lead_brake"]
        rows = [fr.truth for fr in scene.frames]
        if not events:
            continue
        fired = int(round(events[0]["t"] / tr.DT))
        window = rows[fired: fired + 20]
        if any(r["lead_gap"] < 60 for r in window):  # a leader was there to brake
            assert min(r["lead_accel"] for r in window) < -1.5, (index, events)
            return
    pytest.fail("no staged lead brake found in 20 scenes")


def test_a_crossing_pedestrian_stops_the_traffic():
    for index in range(40):
        scene = simulate_scene(4, index, 150, layout="straight", render=False)
        if not any(e["kind"] == "ped_cross" for e in scene.staged["events"]):
            continue
        rows = [fr.truth for fr in scene.frames]
        near = [r for r in rows if r["ped_gap"] < 15.0]
        if near:
            # the ego never drives through the crossing while the pedestrian is on the road
            assert min(r["ped_gap"] for r in rows) > -1.0
            assert min(r["speed"] for r in near) < max(r["speed"] for r in rows)
            return
    pytest.fail("no crossing pedestrian met in 40 scenes")


def test_ca_miss_mask_and_strata_in_the_evaluator():
    ca = np.zeros((3, 1, 40, 2))
    gt = np.zeros((3, 40, 2))
    gt[1, :, 0] = np.linspace(0.1, 3.0, 40)  # ends 3 m from CA's (standing) prediction: a miss
    mask = np.ones((3, 40))
    mask[2] = 0.0  # no valid step: in neither stratum
    assert ca_miss_mask(ca, gt, mask).tolist() == [False, True, False]

    ev = TrajectoryEvaluator(TINY)
    k, t = TINY.num_modes, TINY.horizon
    past = np.zeros((3, TINY.ego_past, 2))
    means = np.zeros((3, k, t, 2))
    pi = np.full((3, k), 1.0 / k)
    ev.add_agents("ego", means, pi, gt, mask, past, np.array([1, 1, 1]),
                  situations=np.array([sit.TAGS["light"], 0, sit.UNTAGGED], np.uint8))
    summary = ev.summary()["ego"]["by_stratum"]
    assert summary["light"]["model"]["count"] == 1 and summary["free"]["model"]["count"] == 1
    assert summary["ca_miss"]["model"]["count"] == 1 and summary["ca_right"]["model"]["count"] == 1
    assert "untagged" not in summary and "stopped" not in summary
    assert summary["ca_miss"]["ca"]["minFDE_1"] == pytest.approx(3.0)
    table = ev.strata_table()
    assert "Ego by situation" in table and "light" in table and "ca_miss" in table
