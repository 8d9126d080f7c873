"""Predictor end to end on frames built here (random sweeps, a few tracked vehicles)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from plop_runtime import Predictor
from plop_runtime import poly
from plop_runtime.config import AGENT_CLASSES
from plop_runtime.errors import CommandError, TimestampError
from plop_runtime.frames import Detections, Frame
from plop_runtime.stream import InputBuilder


import test_bundle as bundles  # noqa: E402 (tests/runtime/conftest.py puts this folder on sys.path)


def make_frames(n: int = 24, vehicles: int = 3, seed: int = 0, t0: float = 100.0, command: str = "follow",
                image: bool = True) -> list[Frame]:
    """A drive at ~8 m/s along a gentle curve with ``vehicles`` tracked cars around, 10 Hz."""
    rng = np.random.default_rng(seed)
    frames = []
    starts = np.column_stack([rng.uniform(-30, 40, vehicles), rng.uniform(-8, 8, vehicles)])  # world, m
    speeds = rng.uniform(0, 12, vehicles)
    for i in range(n):
        t = t0 + 0.1 * i
        yaw = 0.02 * i
        pose = np.array([8.0 * 0.1 * i, 0.05 * i * i * 0.1, yaw])
        pts = np.column_stack([rng.uniform(-50, 50, 400), rng.uniform(-12, 12, 400), rng.uniform(-0.5, 2.5, 400),
                               rng.uniform(0, 1, 400)])
        world = starts + np.column_stack([speeds * 0.1 * i, np.zeros(vehicles)])
        c, s = np.cos(yaw), np.sin(yaw)
        d = world - pose[:2]
        local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
        box = np.column_stack([local, np.zeros(vehicles), np.full(vehicles, 4.5), np.full(vehicles, 1.9)])
        det = Detections(np.arange(10, 10 + vehicles, dtype=np.int64), np.arange(vehicles, dtype=np.int64) % 3,
                         np.full(vehicles, 2, np.int64), box)
        img = rng.integers(0, 256, (72, 128, 3), dtype=np.uint8) if image else None
        frames.append(Frame(timestamp=t, ego_pose=pose, lidar=pts, detections=det, image=img, command=command))
    return frames


@pytest.fixture(scope="module")
def bundle_and_model(tmp_path_factory):
    return bundles.make_bundle(tmp_path_factory.mktemp("pred"), with_model=True)


@pytest.fixture(scope="module")
def predictor(bundle_and_model):
    with Predictor.from_bundle(bundle_and_model[0], threads=2) as p:
        yield p


def test_outputs_shapes_and_ranking(predictor):
    cfg = predictor.config
    k, t, d = cfg.num_modes, cfg.horizon, cfg.degree
    pred = predictor.predict(make_frames(vehicles=3))
    assert pred.ego.coef.shape == (k, 2, d) and pred.ego.pi.shape == (k,)
    assert pred.ego.means.shape == (k, t, 2) and pred.ego.sigmas.shape == (k, t, 2)
    assert np.all(np.diff(pred.ego.pi) <= 0) and np.isclose(pred.ego.pi.sum(), 1.0, atol=1e-5)
    assert np.all(pred.ego.sigmas >= cfg.sigma_min - 1e-6)
    assert len(pred.neighbours) == 3 and {a.track_id for a in pred.neighbours} == {10, 11, 12}
    for a in pred.neighbours:
        assert np.all(np.diff(a.pi) <= 0) and a.cls in AGENT_CLASSES and a.agent == str(a.track_id)
    assert pred.seg.shape == cfg.image_size and pred.seg.dtype == np.uint8 and pred.seg.max() < cfg.num_seg_classes
    assert pred.command == "follow" and pred.timestamp == pytest.approx(102.3)
    h = pred.health
    assert h.total_ms >= h.engine_ms > 0 and h.deadline_ms == 100.0 and "warmup" not in h.degraded


def test_ranking_and_means_follow_raw_outputs(predictor, bundle_and_model):
    frames = make_frames(vehicles=2, seed=1)
    pred = predictor.predict(frames)
    builder = InputBuilder(predictor.config)
    for f in frames:
        builder.push(f)
    inputs = builder.build()
    raw = predictor.runner.infer(inputs.feeds)
    order = np.argsort(-raw["ego_pi"][0], kind="stable")
    np.testing.assert_array_equal(pred.ego.coef, raw["ego_coef"][0][order].astype(np.float64))
    np.testing.assert_array_equal(pred.ego.sigmas, np.swapaxes(raw["ego_sigma"][0][order], -1, -2))
    times = poly.time_grid(predictor.config.horizon, predictor.config.dt)
    for row, agent in enumerate(pred.neighbours):
        assert agent.track_id == inputs.nbr_track_ids[row]
        np.testing.assert_allclose(agent.origin, inputs.nbr_positions[row])
        expected = np.swapaxes(poly.evaluate(agent.coef, times), -1, -2) + agent.origin  # (K, T, 2)
        np.testing.assert_allclose(agent.means, expected, rtol=0, atol=1e-9)
        nbr_order = np.argsort(-raw["nbr_pi"][0, row], kind="stable")
        np.testing.assert_array_equal(agent.pi, raw["nbr_pi"][0, row][nbr_order].astype(np.float64))
    assert np.allclose(pred.ego.origin, 0.0)


def test_runtime_matches_pytorch(bundle_and_model, predictor):
    import torch

    folder, model = bundle_and_model
    builder = InputBuilder(predictor.config)
    for f in make_frames(vehicles=4, seed=2):
        builder.push(f)
    feeds = builder.build().copy().feeds
    got = predictor.runner.infer(feeds)
    with torch.no_grad():
        ref = model(**{k: torch.from_numpy(v) for k, v in feeds.items()})
    for spec in predictor.bundle.outputs:
        want = ref[spec.name].numpy()
        assert got[spec.name].shape == want.shape
        np.testing.assert_allclose(got[spec.name], want, atol=spec.atol, rtol=spec.rtol, err_msg=spec.name)


def test_deterministic_and_streaming_equals_stateless(bundle_and_model):
    frames = make_frames(vehicles=3, seed=3)
    with Predictor.from_bundle(bundle_and_model[0], threads=2) as p:
        a = p.predict(frames)
        b = p.predict(frames)
        for f in frames:
            s = p.step(f)
    for x in (b, s):
        np.testing.assert_array_equal(a.ego.coef, x.ego.coef)
        np.testing.assert_array_equal(a.ego.sigmas, x.ego.sigmas)
        np.testing.assert_array_equal(a.ego.pi, x.ego.pi)
        np.testing.assert_array_equal(a.seg, x.seg)
        for n1, n2 in zip(a.neighbours, x.neighbours):
            np.testing.assert_array_equal(n1.means, n2.means)


def test_predict_leaves_streaming_state_alone(predictor):
    predictor.reset()
    frames = make_frames(n=5, seed=4)
    for f in frames[:3]:
        predictor.step(f)
    predictor.predict(make_frames(n=3, seed=5, t0=500.0))
    assert predictor.frames_seen == 3
    predictor.step(frames[3])  # still accepts the stream's next frame (the t0=500 frames left no trace)
    predictor.reset()


def test_no_neighbour_around(predictor):
    pred = predictor.predict(make_frames(vehicles=0, seed=6))
    assert pred.neighbours == []
    assert np.isfinite(pred.ego.means).all()


def test_more_than_n_neighbours_keeps_nearest(predictor):
    n = predictor.config.max_neighbours
    frames = make_frames(vehicles=n + 4, seed=7)
    pred = predictor.predict(frames)
    assert len(pred.neighbours) == n
    last = frames[-1].detections
    dist = np.hypot(last.box[:, 0], last.box[:, 1])
    nearest = set(np.asarray(last.track_id)[np.argsort(dist)[:n]].tolist())
    assert {a.track_id for a in pred.neighbours} == nearest
    # Keeping the N nearest is the design, not a degradation: informational, ok stays as the rest says.
    assert "neighbours_dropped" in pred.health.info and pred.health.counters["neighbours_dropped"] == 4
    assert "neighbours_dropped" not in pred.health.degraded and pred.health.flags["neighbours_dropped"] == "info"


def test_unknown_command(predictor):
    frames = make_frames(n=3, seed=8)
    with pytest.raises(CommandError, match=r"unknown command 'reverse'; expected one of \['follow'"):
        predictor.predict(frames, command="reverse")
    predictor.reset()
    with pytest.raises(CommandError, match="unknown command 'reverse'"):
        predictor.step(frames[0], command="reverse")
    assert predictor.frames_seen == 0
    bad = Frame(frames[0].timestamp, frames[0].ego_pose, frames[0].lidar, command="uturn")
    with pytest.raises(CommandError, match="unknown command 'uturn'"):
        predictor.step(bad)


def test_command_selects_ego_head(predictor):
    frames = make_frames(n=22, seed=9)
    left = predictor.predict(frames, command="left")
    right = predictor.predict(frames, command="right")
    assert left.command == "left" and not np.allclose(left.ego.coef, right.ego.coef)


def test_older_timestamp(predictor):
    predictor.reset()
    frames = make_frames(n=3, seed=10)
    predictor.step(frames[1])
    with pytest.raises(TimestampError, match="is not after the previous"):
        predictor.step(frames[0])
    with pytest.raises(TimestampError):
        predictor.step(frames[1])
    assert predictor.step(frames[2]).timestamp == frames[2].timestamp
    with pytest.raises(TimestampError):
        predictor.predict([frames[2], frames[0]])
    predictor.reset()


def test_target_point_and_samples(predictor):
    pred = predictor.predict(make_frames(seed=11))
    target = pred.target_point()
    assert target.shape == (2,)
    np.testing.assert_allclose(target, pred.ego.means[0, 9], atol=1e-9)  # t = 1.0 s is the 10th step
    np.testing.assert_allclose(pred.target_point(0.25), pred.ego.at(0.25, mode=0)[0])
    draws = pred.ego.sample(64, seed=3)
    assert draws.shape == (64, predictor.config.horizon, 2) and np.isfinite(draws).all()
    np.testing.assert_array_equal(draws, pred.ego.sample(64, seed=3))
    assert not np.array_equal(draws, pred.ego.sample(64, seed=4))


def test_health_warmup_gap_and_overrun(bundle_and_model):
    frames = make_frames(n=22, seed=12, image=False)
    with Predictor.from_bundle(bundle_and_model[0], deadline_ms=1e-6) as p:
        first = p.step(frames[0])
        assert "warmup" in first.health.degraded and "image_missing" in first.health.degraded
        assert first.health.overrun and not first.health.ok
        for f in frames[1:20]:
            p.step(f)
        gap = p.step(frames[21])  # frames[20] lost
        assert "warmup" not in gap.health.degraded
        assert "missing_frames" in gap.health.degraded and gap.health.counters["missing_frames"] == 1
        d = gap.health.to_dict()
        assert d["overrun"] is True and d["ok"] is False and d["counters"]["missing_frames"] == 1


def test_ego_only_bundle(tmp_path):
    folder = bundles.make_bundle(tmp_path, variant="ego-only")
    with Predictor.from_bundle(folder) as p:
        assert not p.bundle.has_neighbours
        pred = p.predict(make_frames(vehicles=3, seed=13))
    assert pred.neighbours == [] and pred.seg is None and pred.ego.means.shape[0] == p.config.num_modes


def _write_dataset(root: Path, scenes: dict[str, list[Frame]], splits: dict[str, list[str]] | None) -> Path:
    from plop_runtime.logs import DriveLogWriter

    for name, frames in scenes.items():
        writer = DriveLogWriter(root / "logs" / name, scene=name, source="test", camera={"fov_deg": 70})
        for f in frames:
            writer.add(f)
        writer.close()
    if splits is not None:
        (root / "dataset.json").write_text(__import__("json").dumps({"splits": splits}))
    return root


def test_plop_predict_file_layout(bundle_and_model, tmp_path):
    import json

    from plop_runtime.logs import DriveLog
    from plop_runtime.tools.predict_cli import main

    frames_b = make_frames(n=30, vehicles=2, seed=20)
    data = _write_dataset(tmp_path / "data", {"scene-a": make_frames(n=8, seed=21), "scene-b": frames_b},
                          {"train": ["scene-a"], "val": [], "test": ["scene-b"]})
    out = tmp_path / "pred.json"
    assert main([str(bundle_and_model[0]), "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "plop-predictions" and doc["version"] == 1 and doc["engine"] == "onnxruntime"
    assert doc["horizon_s"] == pytest.approx(4.0) and doc["dt"] == pytest.approx(0.1)
    assert doc["bundle"]["variant"] == "full" and len(doc["bundle"]["sha256"]) == 64
    rows = doc["predictions"]
    assert {r["scene"] for r in rows} == {"scene-b"}
    assert sorted({r["frame"] for r in rows}) == [19, 24, 29]  # every 5th frame once the 20-frame history is full
    at29 = [r for r in rows if r["frame"] == 29]
    assert sorted(r["agent"] for r in at29) == ["10", "11", "ego"]
    for r in rows:
        assert set(r) == {"scene", "frame", "timestamp", "agent", "probabilities", "prediction"}
        p = np.asarray(r["probabilities"])
        assert np.all(np.diff(p) <= 0) and np.isclose(p.sum(), 1.0, atol=1e-4)
        assert np.asarray(r["prediction"]).shape == (12, 40, 2)
    # Same numbers as a stateless prediction on the recorded frames (the log's JPEG images included).
    log = DriveLog.open(data / "logs" / "scene-b")
    with Predictor.from_bundle(bundle_and_model[0]) as p:
        ref = p.predict(list(log.frames(0, 30)))
    ego = next(r for r in at29 if r["agent"] == "ego")
    np.testing.assert_allclose(ego["prediction"], ref.ego.means, atol=1e-4)
    assert ego["timestamp"] == pytest.approx(frames_b[29].timestamp)
    # No dataset.json: every log is replayed.
    (data / "dataset.json").unlink()
    assert main([str(bundle_and_model[0]), "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    assert {r["scene"] for r in json.loads(out.read_text())["predictions"]} == {"scene-b"}  # scene-a never warms up
    assert main([str(tmp_path / "nope"), "--data", str(data), "--out", str(out)]) == 2


def test_vehicle_loop_example_runs(bundle_and_model, tmp_path, capsys):
    import importlib.util as iu

    data = _write_dataset(tmp_path / "data", {"drive": make_frames(n=4, seed=22)}, None)
    path = Path(__file__).resolve().parents[2] / "examples" / "vehicle_loop.py"
    spec = iu.spec_from_file_location("vehicle_loop", path)
    module = iu.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([str(bundle_and_model[0]), "--data", str(data), "--fast"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("target=(") == 4 and "4 ticks: total p50" in printed


@pytest.mark.slow
@pytest.mark.skipif(not bundles._has_plop_export(), reason="plop_export's pipeline is not importable")
def test_int8_bundle_runs_close_to_fp32(tmp_path, predictor):
    folder = bundles.make_bundle(tmp_path, precision="int8")
    frames = make_frames(vehicles=2, seed=30)
    with Predictor.from_bundle(folder) as p:
        assert p.bundle.precision == "int8"
        pred = p.predict(frames)
    ref = predictor.predict(frames)
    assert np.isfinite(pred.ego.means).all() and len(pred.neighbours) == 2
    assert np.abs(pred.target_point() - ref.target_point()).max() < 0.5  # m: dynamic INT8 on random weights
    if importlib.util.find_spec("openvino") is not None:
        with Predictor.from_bundle(folder, engine="openvino") as ov:
            assert np.abs(ov.predict(frames).target_point() - ref.target_point()).max() < 0.5


def test_plop_predict_uses_the_sample_frames(bundle_and_model, tmp_path):
    import json

    from plop_deploy.data.build import build_samples
    from plop_runtime.tools.predict_cli import predict_dataset

    data = _write_dataset(tmp_path / "data", {"s1": make_frames(n=70, vehicles=1, seed=40)}, None)
    build_samples(data, "tiny", stride=3, splits=(0.0, 0.0, 1.0), seed=0, progress=False)
    test_scenes = json.loads((data / "dataset.json").read_text())["splits"]["test"]
    assert test_scenes == ["s1"]
    doc = predict_dataset(bundle_and_model[0], data, split="test", progress=False)
    assert {r["scene"] for r in doc["predictions"]} == set(test_scenes)
    assert sorted({r["frame"] for r in doc["predictions"]}) == [19, 22, 25, 28]  # the samples' frames, not every 5th
