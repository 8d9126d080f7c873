"""Health flags: every flag has a documented severity, and ``ok`` means safe to use."""

from __future__ import annotations

import dataclasses

import pytest

from plop_runtime.health import DEGRADED, FLAGS, INFO, INVALID, NON_FINITE_POINTS_DEGRADED, HealthReport, classify
from plop_runtime.stream import Degradations


def test_every_input_flag_has_a_severity_and_a_meaning():
    counters = {f.name for f in dataclasses.fields(Degradations)} - {"points_in"}  # points_in is a count only
    assert counters <= set(FLAGS), counters - set(FLAGS)
    for name, (severity, meaning) in FLAGS.items():
        assert severity in (INFO, DEGRADED, INVALID) and len(meaning) > 20, name


def test_informational_flags_never_make_ok_false():
    d = Degradations(points_in=100, points_ground=40, points_out_of_range=10, neighbours_dropped=5, nbr_history_gaps=3)
    h = HealthReport.build(d, 1.0, 5.0, 0.1, 6.1, 100.0)
    assert h.ok and h.usable and h.degraded == ()
    assert h.info == ("points_ground", "points_out_of_range", "neighbours_dropped", "nbr_history_gaps")
    assert h.to_dict()["info"] == list(h.info)


@pytest.mark.parametrize("field", [n for n, (sev, _) in FLAGS.items() if sev == DEGRADED and n not in (
    "overrun", "nbr_output_invalid", "points_non_finite")])
def test_each_degraded_input_flag_makes_ok_false(field):
    d = Degradations(points_in=100, **{field: True if isinstance(getattr(Degradations(), field), bool) else 1})
    h = HealthReport.build(d, 1.0, 5.0, 0.1, 6.1, 100.0)
    assert h.degraded == (field,) and not h.ok and h.usable and h.flags == {field: DEGRADED}


def test_non_finite_points_are_degraded_only_above_a_fraction_of_the_sweep():
    few = int(NON_FINITE_POINTS_DEGRADED * 1000)
    assert classify({"points_in": 1000, "points_non_finite": few}) == {"points_non_finite": INFO}
    assert classify({"points_in": 1000, "points_non_finite": few + 1}) == {"points_non_finite": DEGRADED}
    assert classify({"points_in": 0, "points_non_finite": 0}) == {}


def test_output_flags_overrun_and_invalid():
    h = HealthReport.build(Degradations(points_in=10), 1.0, 5.0, 0.1, 6.1, 100.0,
                           output_flags={"ego_output_invalid": 1, "nbr_output_invalid": 2},
                           output_problems=["ego: non-finite values in rows [0]"])
    assert not h.ok and not h.usable and h.invalid == ("ego_output_invalid",) and h.degraded == ("nbr_output_invalid",)
    assert h.counters["nbr_output_invalid"] == 2 and h.to_dict()["output_problems"] == ["ego: non-finite values in rows [0]"]
    late = HealthReport.build(Degradations(points_in=10), 1.0, 5.0, 0.1, 150.0, 100.0)
    assert late.overrun and not late.ok and late.usable and late.flags == {"overrun": DEGRADED}
    with pytest.raises(KeyError, match="unknown health flag"):
        HealthReport.build(None, 0, 0, 0, 0, 100.0, output_flags={"gremlins": 1})


def test_a_dense_scene_and_the_ego_only_bundle_are_ok(tmp_path):
    """The noise the issue saw: dense traffic (more than N vehicles, tracks coming and going) and the
    ego-only bundle (no neighbour inputs at all) must come back ok once warmed up."""
    import bundle_factory as bf
    from plop_runtime import Predictor
    from plop_runtime.tools.replay import procedural_drive

    frames = procedural_drive(24, points=400, vehicles=16, image_size=(36, 64))
    for variant in ("full", "ego-only"):
        with Predictor.from_bundle(bf.make_bundle(tmp_path, variant=variant), threads=1) as p:
            last = [p.step(f) for f in frames][-1]
        assert last.health.ok, (variant, last.health.flags)
        if variant == "full":
            assert "neighbours_dropped" in last.health.info
