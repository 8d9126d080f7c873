"""nuScenes reader: a tiny release in the real table format and layout -> drive logs."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from plop_deploy.data.nuscenes import convert_nuscenes, heading_commands, quaternion_yaw, vehicle_class
from plop_runtime.config import AGENT_CLASSES, AGENT_STATES
from plop_runtime.errors import ConfigError, DataError
from plop_runtime.geometry import ego_to_world, world_to_ego, wrap_angle
from plop_runtime.logs import DriveLog

# Loaded by path so the helper imports the same way whether or not tests/ folders are packages.
_spec = importlib.util.spec_from_file_location("_plop_nuscenes_fixture", Path(__file__).with_name("nuscenes_fixture.py"))
fx = sys.modules.setdefault(_spec.name, importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(fx)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    specs = fx.write_nuscenes_fixture(root)
    out = tmp_path_factory.mktemp("dataset")
    folders = convert_nuscenes(root, "v1.0-mini", out, progress=False)
    logs = {p.name: DriveLog.open(p) for p in folders}
    meta = {p.name: json.loads((p / "nuscenes.json").read_text()) for p in folders}
    return root, {s.name: s for s in specs}, folders, logs, meta


def _track(meta, log, inst):
    """Per frame index -> detection row (box, cls, state) of one instance."""
    ids = [int(k) for k, v in meta["tracks"].items() if v["instance_token"] == inst["token"]]
    assert len(ids) == 1
    rows = {}
    for i in range(log.num_frames):
        det = log.detections(i)
        hit = np.nonzero(det.track_id == ids[0])[0]
        if len(hit):
            rows[i] = (det.box[hit[0]], int(det.cls[hit[0]]), int(det.state[hit[0]]))
    return rows


def test_converts_two_scenes_into_drive_logs(converted, tmp_path):
    _, specs, folders, logs, meta = converted
    assert [p.name for p in folders] == ["scene-0001", "scene-0002"]
    assert all(p.parent.name == "logs" for p in folders)
    assert not (folders[0].parent.parent / "dataset.json").exists()
    for name, log in logs.items():
        spec = specs[name]
        assert log.meta["source"] == "nuscenes"
        assert log.num_frames == 5 * (spec.keyframes - 1) + 1  # 10 Hz from the first to the last keyframe
        np.testing.assert_allclose(np.diff(log.timestamp), 0.1, atol=2e-6)
        assert log.timestamp[0] == pytest.approx(spec.first_us / 1e6, abs=1e-6)
        assert log.meta["has_seg"] is False and log.seg(0) is None
        assert log.meta["camera"]["channel"] == "CAM_FRONT" and log.meta["camera"]["width"] == fx.CAM_W
        frame = log.frame(3)
        assert frame.image.shape == (fx.CAM_H, fx.CAM_W, 3) and frame.lidar.shape[1] == 4
    only = convert_nuscenes(converted[0], "v1.0-mini", tmp_path, scenes=["scene-0002"], progress=False)
    assert [p.name for p in only] == ["scene-0002"] and not (tmp_path / "logs" / "scene-0001").exists()


def test_ego_pose_at_keyframes_is_the_lidar_keyframe_pose(converted):
    _, specs, _, logs, _ = converted
    for name, log in logs.items():
        spec = specs[name]
        key = np.arange(0, log.num_frames, 5)
        expect = spec.pose(np.arange(spec.keyframes) * 0.5)  # (K, 3)
        np.testing.assert_allclose(log.ego_pose[key, :2], expect[:, :2], atol=1e-9)
        np.testing.assert_allclose(wrap_angle(log.ego_pose[key, 2] - expect[:, 2]), 0.0, atol=1e-9)
        # Between keyframes the pose is interpolated from the ~32 Hz sensor poses: close to the truth.
        truth = spec.pose((log.timestamp - log.timestamp[0]))
        assert np.abs(log.ego_pose[:, :2] - truth[:, :2]).max() < 0.01


def test_tracks_pass_through_keyframes_and_are_linear_between(converted):
    _, specs, _, logs, meta = converted
    for name, log in logs.items():
        for inst in specs[name].instances:
            if inst["cls"] is None:
                continue
            rows = _track(meta[name], log, inst)
            world = {i: (ego_to_world(b[:2], log.ego_pose[i]), wrap_angle(b[2] + log.ego_pose[i, 2]), b[3], b[4])
                     for i, (b, _, _) in rows.items()}
            for k in inst["keys"]:
                i = 5 * k
                xy, yaw, length, width = world[i]
                np.testing.assert_allclose(xy, inst["xy"](k), atol=1e-3)
                assert abs(wrap_angle(yaw - inst["yaw"](k))) < 1e-5
                assert (length, width) == pytest.approx((inst["size"][1], inst["size"][0]), abs=1e-5)
            for k0, k1 in zip(inst["keys"][:-1], inst["keys"][1:]):
                if k1 != k0 + 1:
                    continue
                for j in range(1, 5):
                    a = j / 5
                    xy, yaw, _, _ = world[5 * k0 + j]
                    lin = (1 - a) * np.array(inst["xy"](k0)) + a * np.array(inst["xy"](k1))
                    np.testing.assert_allclose(xy, lin, atol=1e-3)
                    d = wrap_angle(inst["yaw"](k1) - inst["yaw"](k0))  # shortest arc
                    assert abs(wrap_angle(yaw - inst["yaw"](k0) - a * d)) < 1e-5


def test_yaw_interpolation_takes_the_shortest_arc_across_pi(converted):
    _, specs, _, logs, meta = converted
    car = specs["scene-0001"].instances[0]
    assert car["yaw"](1) < math.pi < car["yaw"](2)
    rows = _track(meta["scene-0001"], logs["scene-0001"], car)
    log = logs["scene-0001"]
    yaw = wrap_angle(rows[7][0][2] + log.ego_pose[7, 2])  # 0.4 of the way from keyframe 1 to 2
    assert abs(wrap_angle(yaw - (car["yaw"](1) + 0.04))) < 1e-5  # not the long way round, through 0


def test_no_extrapolation_late_lone_and_gapped_instances(converted):
    _, specs, _, logs, meta = converted
    moto = specs["scene-0001"].instances[2]
    rows = _track(meta["scene-0001"], logs["scene-0001"], moto)
    assert sorted(rows) == list(range(5 * moto["keys"][0], 5 * moto["keys"][-1] + 1))
    police, gap = specs["scene-0002"].instances[2], specs["scene-0002"].instances[3]
    assert sorted(_track(meta["scene-0002"], logs["scene-0002"], police)) == [15]
    assert sorted(_track(meta["scene-0002"], logs["scene-0002"], gap)) == [*range(0, 6), *range(20, 26)]


def test_classes_and_states(converted):
    _, specs, _, logs, meta = converted
    states = {}
    for name, log in logs.items():
        for inst in specs[name].instances:
            if inst["cls"] is None:
                assert inst["token"] not in {v["instance_token"] for v in meta[name]["tracks"].values()}
                continue
            rows = _track(meta[name], log, inst)
            assert {c for _, c, _ in rows.values()} == {AGENT_CLASSES.index(inst["cls"])}
            states[inst["name"]] = [AGENT_STATES[s] for _, _, s in (rows[i] for i in sorted(rows))]
    assert set(states["car"]) == {"dynamic"} and set(states["bus"]) == {"parked"}
    assert set(states["bike"]) == {"dynamic"} and set(states["trailer"]) == {"stopped"}
    assert states["police"] == ["stopped"]
    # stopped at keyframes 4..6, moving from 7: the nearer keyframe's attribute decides.
    assert states["moto"][:13] == ["stopped"] * 13 and states["moto"][13:] == ["dynamic"] * (len(states["moto"]) - 13)
    total = sum(len(log.detections(i)) for log in logs.values() for i in range(log.num_frames))
    assert total == 81 + 81 + 31 + 61 + 61 + 1 + 12


def test_lidar_points_are_in_the_ego_frame(converted):
    _, specs, _, logs, _ = converted
    sensor_point = fx.lidar_sensor_to_ego(np.array(fx.SENSOR_POINT))  # explicit Rz @ Ry, not quaternions
    for name, log in logs.items():
        spec = specs[name]
        for i in range(log.num_frames):
            pts = log.lidar(i)
            if len(pts) == 0:
                continue
            assert pts.dtype == np.float32 and pts.shape == (32, 4)
            # A point fixed in the world lands at the same world place at every tick (motion compensated).
            land = pts[pts[:, 3] == 7.0][0]
            expect = world_to_ego(np.array(spec.landmark[:2]), log.ego_pose[i])
            np.testing.assert_allclose(land[:2], expect, atol=2e-3)
            assert land[2] == pytest.approx(spec.landmark[2], abs=1e-4)
            if i % 5 == 0:  # keyframe: the sweep is exactly at the tick, no compensation
                fixed = pts[pts[:, 3] == 5.0][0]
                np.testing.assert_allclose(fixed[:3], sensor_point, atol=1e-4)
    pitch = fx.LIDAR_PITCH  # the fixture's own matrices: z = tz + (-sin p * x + cos p * z) of the sensor point
    assert sensor_point[2] == pytest.approx(fx.LIDAR_T[2] - 10 * math.sin(pitch) - 1.5 * math.cos(pitch), abs=1e-9)


def test_missing_sweeps_give_empty_frames_and_are_counted(converted):
    _, _, _, logs, meta = converted
    log = logs["scene-0002"]
    empty = [i for i in range(log.num_frames) if len(log.lidar(i)) == 0]
    assert empty == [21, 22, 23, 24] and meta["scene-0002"]["empty_sweeps"] == 4
    assert meta["scene-0001"]["empty_sweeps"] == 0


def test_camera_is_the_nearest_cam_front_frame_in_rgb(converted):
    _, specs, _, logs, _ = converted
    for name, log in logs.items():
        spec = specs[name]
        cam_t = np.array([spec.first_us + round(j * 1e6 / 12) + 8000 for j in range(int(12 * spec.duration_s) + 1)])
        for i in range(log.num_frames):
            img = log.image(i).astype(int)
            j = int(np.argmin(np.abs(cam_t - round(log.timestamp[i] * 1e6))))
            assert abs(img[..., 0].mean() - 220) < 4 and abs(img[..., 2].mean() - 30) < 4  # RGB, not CAM_BACK
            assert abs(img[..., 1].mean() - (10 + 2 * (j % 100))) < 3


def test_commands_from_future_heading(converted):
    _, _, _, logs, _ = converted
    left = [logs["scene-0001"].commands[c] for c in logs["scene-0001"].command]
    right = [logs["scene-0002"].commands[c] for c in logs["scene-0002"].command]
    assert left[0] == "left" and left[-1] == "follow" and "right" not in left and "straight" not in left
    assert right[0] == "right" and right[-1] == "follow" and "left" not in right
    # scene-0001 turns between 2 and 4 s: by 4 s and later the heading ahead is steady.
    assert set(left[40:]) == {"follow"}


def test_heading_commands_thresholds_and_unwrapping():
    hz = 10.0
    t = np.arange(60) / hz
    assert set(heading_commands(np.zeros(60), hz)) == {"follow"}
    gentle = np.radians(20.0) * np.clip(t / 4.0, 0, 1)  # 20 deg bend: under the 30 deg threshold
    assert set(heading_commands(gentle, hz)) == {"follow"}
    # A right turn through -pi, given wrapped: unwrapping must not read it as a left turn.
    turn = wrap_angle(-2.9 - np.radians(90.0) * np.clip((t - 1.0) / 2.0, 0, 1))
    cmds = heading_commands(turn, hz)
    assert cmds[0] == "right" and "left" not in cmds


def test_taxonomy_and_quaternions():
    assert [vehicle_class(c) for c in ("vehicle.bicycle", "vehicle.motorcycle", "vehicle.car",
                                       "vehicle.emergency.ambulance", "vehicle.bus.bendy", "vehicle.truck",
                                       "vehicle.trailer", "vehicle.construction")] == [0, 0, 1, 1, 2, 2, 2, 2]
    assert vehicle_class("human.pedestrian.adult") is None and vehicle_class("movable_object.barrier") is None
    for yaw in (-3.0, -1.0, 0.0, 0.7, 3.1):
        assert quaternion_yaw(fx.quat_yaw_pitch(yaw, 0.05)) == pytest.approx(yaw, abs=1e-9)


def test_missing_table_is_a_data_error(tmp_path):
    fx.write_nuscenes_fixture(tmp_path, specs=fx.default_scenes()[1:])
    (tmp_path / "v1.0-mini" / "sample_annotation.json").unlink()
    with pytest.raises(DataError, match=r"sample_annotation\.json is missing.*extract"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "out", progress=False)


def test_unknown_version_missing_file_and_bad_arguments(tmp_path):
    fx.write_nuscenes_fixture(tmp_path, specs=fx.default_scenes()[1:])
    with pytest.raises(DataError, match=r"v1\.0-trainval: no such nuScenes version folder.*v1\.0-mini"):
        convert_nuscenes(tmp_path, "v1.0-trainval", tmp_path / "out", progress=False)
    with pytest.raises(DataError, match="does not exist"):
        convert_nuscenes(tmp_path / "nowhere", "v1.0-mini", tmp_path / "out", progress=False)
    with pytest.raises(DataError, match=r"no scene named \['scene-9999'\]"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "out", scenes=["scene-9999"], progress=False)
    with pytest.raises(ConfigError, match="hz must be"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "out", hz=0, progress=False)
    first = fx.default_scenes()[1].first_us
    sweep = min((tmp_path / "sweeps" / "LIDAR_TOP").iterdir(),  # the sweep nearest tick 1
                key=lambda p: abs(int(p.name.split("__")[-1].split(".")[0]) - first - 100_000))
    sweep.unlink()
    with pytest.raises(DataError, match=rf"{sweep.name}: nuScenes file is missing.*sweeps/"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "out", progress=False)


def test_refuses_to_overwrite_a_folder_that_is_not_a_drive_log(tmp_path):
    fx.write_nuscenes_fixture(tmp_path / "ns", specs=fx.default_scenes()[1:])
    target = tmp_path / "out" / "logs" / "scene-0002"
    target.mkdir(parents=True)
    (target / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not a drive log"):
        convert_nuscenes(tmp_path / "ns", "v1.0-mini", tmp_path / "out", progress=False)
    (target / "notes.txt").unlink()
    first = convert_nuscenes(tmp_path / "ns", "v1.0-mini", tmp_path / "out", progress=False)
    again = convert_nuscenes(tmp_path / "ns", "v1.0-mini", tmp_path / "out", progress=False)
    assert first == again and DriveLog.open(again[0]).num_frames == 61
