"""The export accuracy gate: minADE and confADE losses, top-mode agreement, every failure named."""

from __future__ import annotations

import numpy as np
import pytest

from plop_export.verify import AccuracyReport, top_mode_agreement
from plop_runtime.errors import AccuracyGateError


def _out(ego_top: int, nbr_tops: list[int], k: int = 4) -> dict[str, np.ndarray]:
    ego = np.full((1, k), 0.1)
    ego[0, ego_top] = 0.7
    nbr = np.full((1, len(nbr_tops), k), 0.1)
    for j, t in enumerate(nbr_tops):
        nbr[0, j, t] = 0.7
    return {"ego_pi": ego, "nbr_pi": nbr}


def _truth(present: list[float]) -> dict[str, np.ndarray]:
    n = len(present)
    return {"nbr_mask": np.array(present), "nbr_future_mask": np.ones((n, 3))}


def test_top_mode_agreement_counts_scored_agents_only() -> None:
    ref = [_out(0, [1, 2, 3]), _out(2, [0, 0, 0])]
    cand = [_out(0, [1, 0, 3]), _out(1, [0, 0, 1])]  # ego: 1 of 2 same; nbr: see below
    truths = [_truth([1, 1, 0]), _truth([1, 0, 1])]  # absent neighbours do not count
    got = top_mode_agreement(ref, cand, truths)
    assert got["ego_top_mode_agreement"] == pytest.approx(0.5)
    # present: sample 0 rows 0 (same), 1 (changed); sample 1 rows 0 (same), 2 (changed)
    assert got["nbr_top_mode_agreement"] == pytest.approx(0.5)
    # An ego-only graph has no neighbour figure.
    ego_only = [{"ego_pi": o["ego_pi"]} for o in ref]
    assert list(top_mode_agreement(ego_only, ego_only, truths)) == ["ego_top_mode_agreement"]


def _coef_out(pis: list[float], shift: list[float], k: int = 3, degree: int = 4) -> dict[str, np.ndarray]:
    """One ego agent: weights ``pis``, mode m a straight line moving ``shift[m]`` metres along x by the horizon."""
    coef = np.zeros((1, k, 2, degree))
    coef[0, :, 0, -1] = np.asarray(shift) / 4.0  # x = shift * t / 4 s: the last coefficient is the linear one
    return {"ego_pi": np.asarray([pis]), "ego_coef": coef}


def test_agreement_keeps_ties_and_same_paths_and_counts_real_changes() -> None:
    from plop_export.verify import FOLLOWED_TOLERANCE_M, PI_TIE, _agreement
    from plop_runtime.config import PLOPConfig

    cfg = PLOPConfig.preset("tiny")
    truths = [_truth([])] * 3
    paths = [0.0, 0.1, 5.0]  # modes 0 and 1 mean the same path within 0.25 m; mode 2 another one
    ref = [_coef_out([0.5, 0.3, 0.2], paths),  # decided for mode 0 ...
           _coef_out([0.40, 0.395, 0.205], [0.0, 3.0, 5.0]),  # tied between 0 and 1 (other paths)
           _coef_out([0.6, 0.1, 0.3], paths)]  # decided for 0 over 2
    cand = [_coef_out([0.3, 0.5, 0.2], paths),  # ... the graph picks mode 1: the same path, kept
            _coef_out([0.39, 0.40, 0.21], [0.0, 3.0, 5.0]),  # the tie turned: kept
            _coef_out([0.3, 0.1, 0.6], paths)]  # decided, and 5 m away: a real change
    got = _agreement(ref, cand, truths, cfg, FOLLOWED_TOLERANCE_M)
    assert got["agreement"]["ego_top_mode_agreement"] == pytest.approx(2 / 3)
    assert got["detail"]["ego_top_index_agreement"] == 0.0
    assert got["detail"]["ego_changed_pi_margin_max"] == pytest.approx(0.3) and PI_TIE < 0.3
    assert got["detail"]["ego_changed_followed_ade_max_m"] > 2.0
    # Without coefficients (or a config) only the index and the tie count.
    bare = [{"ego_pi": o["ego_pi"]} for o in ref], [{"ego_pi": o["ego_pi"]} for o in cand]
    assert top_mode_agreement(*bare, truths)["ego_top_mode_agreement"] == pytest.approx(1 / 3)


def _report(onnx: dict[str, float], agreement: dict[str, float]) -> AccuracyReport:
    torch_m = {"ego_minADE": 1.0, "nbr_minADE": 1.0, "ego_confADE": 2.0, "nbr_confADE": 2.0}
    return AccuracyReport(split="val", samples=10, torch=torch_m, onnx={**torch_m, **onnx}, max_accuracy_loss=0.02,
                          agreement=agreement)


def test_gate_passes_within_limits() -> None:
    report = _report({"ego_minADE": 1.01}, {"ego_top_mode_agreement": 0.98, "nbr_top_mode_agreement": 1.0})
    assert report.failures() == [] and report.to_dict()["passed"]
    report.gate(precision="int8", recipe="static-qdq", calib_method="minmax")
    assert "ego_top_mode_agreement" in report.table()


def test_gate_names_every_failing_figure() -> None:
    report = _report({"ego_confADE": 2.1}, {"ego_top_mode_agreement": 0.95, "nbr_top_mode_agreement": 0.99})
    assert len(report.failures()) == 2 and not report.to_dict()["passed"]
    with pytest.raises(AccuracyGateError, match=r"val split.*ego_confADE rises from 2\.0000 m.*5\.00 % loss.*"
                                                r"ego_top_mode_agreement is 95\.0 % \(the followed trajectory changed on "
                                                r"5\.0 % of agents.*\), below the required 97 %.*try"):
        report.gate(precision="int8", recipe="static-qdq", calib_method="minmax")


def test_export_gates_on_val_and_only_reports_test(tiny_checkpoint, tiny_config, make_dataset, tmp_path) -> None:
    import json

    from plop_export.pipeline import export_bundle

    data = tmp_path / "data"
    make_dataset(data, tiny_config, {"train": 4, "val": 5, "test": 6})
    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", eval_data=data, progress=False)
    reports = json.loads((out / "plop.json").read_text())["reports"]
    assert reports["accuracy"]["split"] == "val" and reports["accuracy"]["samples"] == 5
    assert reports["accuracy"]["top_mode_agreement"]["ego_top_mode_agreement"] == 1.0  # FP32: same graph
    assert reports["accuracy_test"]["split"] == "test" and reports["accuracy_test"]["samples"] == 6
    assert reports["accuracy_test"]["gated"] is False
