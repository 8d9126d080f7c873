"""The synthetic drive-log generator: layouts, traffic, sensors, determinism, log round trip."""

from __future__ import annotations

import filecmp
import json
from pathlib import Path

import numpy as np
import pytest

from plop_runtime.config import AGENT_CLASSES, AGENT_STATES, COMMANDS, SEG_CLASSES
from plop_runtime.errors import ConfigError, DataError
from plop_runtime.geometry import ego_to_world
from plop_runtime.logs import DriveLog, list_logs

from plop_deploy.data.synth import LAYOUTS, simulate_scene, synthesize
from plop_deploy.data.synth import palette as pal
from plop_deploy.data.synth.roads import LANE_WIDTH, Solids, build_layout
from plop_deploy.data.synth.sensors import Lidar, surface_distance

SMALL = (160, 90)


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _frames(seed: int, index: int, frames: int, **kw):
    scene = simulate_scene(seed, index, frames, SMALL, **kw)
    return scene, list(scene.frames)


def test_synthesize_writes_logs_that_round_trip(tmp_path):
    folders = synthesize(tmp_path, 2, 5, frames=25, camera_size=SMALL, progress=False)
    assert [f.name for f in folders] == ["synth-s5-0000", "synth-s5-0001"]
    assert folders == list_logs(tmp_path)
    assert not (tmp_path / "dataset.json").exists() and not (tmp_path / "samples").exists()
    log = DriveLog.open(folders[1])
    assert log.num_frames == 25 and log.meta["has_seg"] and log.meta["source"] == "synthetic"
    cam = log.meta["camera"]
    assert (cam["width"], cam["height"], cam["fov_deg"], cam["height_m"]) == (160, 90, 70.0, 1.5)
    assert cam["fx"] == pytest.approx(80 / np.tan(np.radians(35))) and cam["cx"] == 80
    assert np.allclose(np.diff(log.timestamp), 0.1)
    _, sim = _frames(5, 1, 25)
    for fr in sim:
        got = log.frame(fr.index)
        np.testing.assert_array_equal(got.ego_pose, fr.pose)
        np.testing.assert_array_equal(got.lidar, fr.lidar)
        assert got.lidar.dtype == np.float32 and got.lidar.shape[1] == 4
        assert got.command == fr.command
        np.testing.assert_array_equal(got.detections.track_id, fr.detections.track_id)
        np.testing.assert_array_equal(got.detections.cls, fr.detections.cls)
        np.testing.assert_array_equal(got.detections.state, fr.detections.state)
        np.testing.assert_allclose(got.detections.box, fr.detections.box, atol=1e-5)
        np.testing.assert_array_equal(log.seg(fr.index), fr.label)  # PNG is lossless
        assert got.image.shape == (90, 160, 3)
        assert np.abs(got.image.astype(int) - fr.image).mean() < 4.0  # JPEG quality 95
    truth = log.truth()  # the simulator's ground truth, one column per field (issue 24)
    assert set(truth) == set(sim[0].truth) and all(v.shape == (25,) for v in truth.values())
    assert truth["speed"].tolist() == [fr.truth["speed"] for fr in sim]
    assert json.loads((folders[1] / "synth.json").read_text())["staged"]["signal"] in (
        "none", "turns_red", "red", "turns_green", "as_is")


def test_same_seed_is_byte_identical_and_scenes_are_independent(tmp_path):
    a = synthesize(tmp_path / "a", 2, 11, frames=12, camera_size=SMALL, progress=False)
    b = synthesize(tmp_path / "b", 1, 11, frames=12, camera_size=SMALL, progress=False)  # fewer scenes asked
    c = synthesize(tmp_path / "c", 1, 12, frames=12, camera_size=SMALL, progress=False)
    assert _files(a[0]) == _files(b[0])
    for rel in _files(a[0]):
        assert filecmp.cmp(a[0] / rel, b[0] / rel, shallow=False), rel
    assert not np.array_equal(DriveLog.open(a[0]).lidar(0), DriveLog.open(c[0]).lidar(0))
    assert not np.array_equal(DriveLog.open(a[0]).ego_pose, DriveLog.open(c[0]).ego_pose)


def test_workers_give_the_same_logs(tmp_path):
    one = synthesize(tmp_path / "one", 2, 4, frames=6, camera_size=SMALL, progress=False)
    two = synthesize(tmp_path / "two", 2, 4, frames=6, camera_size=SMALL, progress=False, workers=2)
    for x, y in zip(one, two):
        for rel in _files(x):
            assert filecmp.cmp(x / rel, y / rel, shallow=False), rel


def test_palette_maps_each_colour_to_one_class():
    keys = {}
    for rgb, cls in zip(map(tuple, pal.COLOURS.tolist()), pal.COLOUR_CLASS.tolist()):
        assert keys.setdefault(rgb, cls) == cls, f"colour {rgb} is used by two classes"
    assert set(pal.COLOUR_CLASS.tolist()) == set(range(len(SEG_CLASSES)))


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_segmentation_label_is_pixel_exact_with_the_render(kind):
    _, frames = _frames(2, 3, 4, layout=kind)
    seen = set()
    for fr in frames:
        from_colour = pal.class_of_rgb(fr.image)
        assert (from_colour != 255).all(), "a pixel has a colour outside the palette (blending or anti-aliasing?)"
        bad = from_colour != fr.label
        assert not bad.any(), f"{bad.sum()} pixels disagree with the label"
        seen |= set(np.unique(fr.label).tolist())
    names = {SEG_CLASSES[i] for i in seen}
    assert {"void", "road", "sidewalk", "lane_marking"} <= names


def test_segmentation_shows_every_class_over_a_few_scenes():
    seen = set()
    for index, kind in enumerate(["crossroads", "t_junction", "straight", "crossroads"]):
        _, frames = _frames(8, index, 3, layout=kind)
        for fr in frames:
            seen |= set(np.unique(fr.label).tolist())
    assert seen == set(range(len(SEG_CLASSES))), [SEG_CLASSES[i] for i in sorted(seen)]


@pytest.mark.parametrize("kind", ["straight", "crossroads"])
def test_lidar_points_lie_on_obstacle_surfaces(kind):
    scene, frames = _frames(4, 1, 6, layout=kind, render=False)
    for fr in frames[::2]:
        pts = fr.lidar
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4 and len(pts) > 200
        assert pts[:, 2].min() >= 0.3  # ground removed
        assert np.linalg.norm(pts[:, :3] - [0, 0, scene.lidar.mount_z], axis=1).max() <= scene.lidar.max_range + 0.1
        assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
        d = surface_distance(pts[:, :3].astype(np.float64), fr.solids)
        assert d.max() <= scene.lidar.noise_bound + 1e-3, f"point {d.argmax()} is {d.max():.3f} m off any surface"
        assert d.mean() > 1e-3  # the range noise is there


def _brute_force_ranges(lidar: Lidar, box: np.ndarray, az: np.ndarray) -> np.ndarray:
    """Horizontal hit distance (R, A) of every ring x azimuth ray against all boxes at once (inf: no hit)."""
    m = np.tan(np.radians(np.asarray(lidar.rings_deg)))[:, None, None]  # (R, 1, 1)
    d = np.stack([np.cos(az), np.sin(az)], -1)[None, :, None, :]  # (1, A, 1, 2)
    c, s = np.cos(box[:, 2]), np.sin(box[:, 2])
    rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # (B, 2, 2) world -> box
    o = -np.einsum("bij,bj->bi", rot, box[:, :2])  # (B, 2)
    dl = np.einsum("bij,rabj->rabi", rot, d)  # (1, A, B, 2)
    half = box[:, 3:5] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / dl, (half - o) / dl
    lo = np.nanmax(np.minimum(t1, t2), -1)
    hi = np.nanmin(np.maximum(t1, t2), -1)
    z_lo = np.minimum((box[:, 5] - lidar.mount_z) / m, (box[:, 6] - lidar.mount_z) / m)  # (R, 1, B)
    z_hi = np.maximum((box[:, 5] - lidar.mount_z) / m, (box[:, 6] - lidar.mount_z) / m)
    entry = np.maximum(np.maximum(lo, z_lo), 0.0)
    exit_ = np.minimum(hi, z_hi)
    return np.where(entry <= exit_, entry, np.inf).min(-1)  # (R, A)


def test_lidar_matches_brute_force_ray_casting():
    # Boxes all around, one straddling the +-180 degree azimuth seam, one tall and close, one beyond range.
    box = np.array([[10.0, 0.0, 0.3, 4.5, 1.8, 0.0, 1.5], [-12.0, 0.2, 0.0, 8.0, 2.5, 0.0, 3.5],
                    [3.0, 4.0, 1.0, 2.0, 0.8, 0.0, 1.6], [0.0, -15.0, 0.0, 30.0, 8.0, 0.0, 12.0],
                    [90.0, 0.0, 0.0, 4.0, 2.0, 0.0, 1.5], [-5.0, -3.0, 0.7, 0.3, 0.3, 0.0, 6.0]])
    solids = Solids(box, np.full(len(box), pal.colour("vehicle")), np.full(len(box), pal.VEHICLE), np.full(len(box), 0.5))
    lidar = Lidar(noise=0.0)
    pts = lidar.sweep(solids, np.random.default_rng(1))
    az = np.radians(np.random.default_rng(1).uniform(0, 1.0) + np.arange(360))
    rho = _brute_force_ranges(lidar, box, az)  # (R, A)
    ring, a = np.nonzero(np.isfinite(rho))
    m = np.tan(np.radians(np.asarray(lidar.rings_deg)))[ring]
    r = rho[ring, a]
    z = lidar.mount_z + m * r
    keep = (r > 0.3) & (r * np.sqrt(1 + m ** 2) <= lidar.max_range) & (z >= lidar.min_z)
    ref = np.stack([r * np.cos(az[a]), r * np.sin(az[a]), z], -1)[keep]
    assert len(pts) == len(ref) > 300
    gap = np.sqrt(((pts[:, None, :3] - ref[None]) ** 2).sum(-1))
    assert gap.min(axis=1).max() < 1e-4 and gap.min(axis=0).max() < 1e-4


def test_lidar_surface_check_catches_a_point_in_the_air():
    _, frames = _frames(4, 1, 1, layout="straight", render=False)
    pts = np.vstack([frames[0].lidar[:, :3], [[3.0, 0.0, 8.0]]]).astype(np.float64)
    assert surface_distance(pts, frames[0].solids)[-1] > 1.0


def _ego_lanes_through(scene, frames):
    """Per frame: the connector (turn) the ego is on or will take next, and the distance to its start."""
    lanes = scene.layout.lanes
    visited = [fr.ego_lane for fr in frames] + scene.traffic.vehicles[scene.traffic.ego_id].route
    out = []
    for i, fr in enumerate(frames):
        lane = lanes[fr.ego_lane]
        if lane.turn is not None:
            out.append((lane.turn, 0.0))
            continue
        nxt = next((lanes[k] for k in visited[i + 1:] if k != fr.ego_lane), None)
        if nxt is not None and nxt.turn is not None:
            out.append((nxt.turn, lane.length - fr.ego_s))
        else:
            out.append((None, np.inf))
    return out


def test_command_is_follow_far_from_junctions_and_the_taken_turn_before_and_through_it():
    turns = set()
    n_follow = 0
    for index in range(4):
        kind = ("crossroads", "t_junction")[index % 2]
        scene, frames = _frames(21, index, 100, layout=kind, render=False)
        for fr, (turn, dist) in zip(frames, _ego_lanes_through(scene, frames)):
            assert fr.command in COMMANDS
            if dist <= 20.0:
                assert fr.command == turn, (index, fr.index, dist)
                turns.add(turn)
            elif dist > 30.0:
                assert fr.command == "follow", (index, fr.index, dist)
                n_follow += 1
    for kind in ("straight", "curve"):
        _, frames = _frames(21, 9, 20, layout=kind, render=False)
        assert {fr.command for fr in frames} == {"follow"}
    assert len(turns) >= 2 and n_follow > 0, turns


def test_all_classes_and_states_appear_and_sizes_are_realistic():
    cls, state, dims = [], [], {}
    for index, kind in enumerate(["crossroads", "t_junction", "crossroads", "straight"]):
        _, frames = _frames(3, index, 30, layout=kind, render=False)
        for fr in frames:
            det = fr.detections
            cls += det.cls.tolist()
            state += det.state.tolist()
            for c, (length, width) in zip(det.cls.tolist(), det.box[:, 3:5].tolist()):
                dims.setdefault(AGENT_CLASSES[c], []).append((length, width))
    assert set(cls) == set(range(len(AGENT_CLASSES)))
    assert set(state) == set(range(len(AGENT_STATES)))
    lw = {k: np.array(v) for k, v in dims.items()}
    assert lw["two_wheeler"][:, 0].max() < 2.5 and lw["two_wheeler"][:, 1].max() < 1.0
    assert 3.5 < lw["car"][:, 0].min() and lw["car"][:, 0].max() < 5.5
    assert lw["truck"][:, 0].min() > 6.5 and lw["truck"][:, 1].min() > 2.3


def test_track_ids_are_stable_and_detections_in_range():
    for kind in ("crossroads", "curve"):
        _, frames = _frames(6, 2, 40, layout=kind, render=False)
        last: dict[int, tuple] = {}
        for fr in frames:
            det = fr.detections
            assert len(np.unique(det.track_id)) == len(det.track_id)
            assert (np.hypot(det.box[:, 0], det.box[:, 1]) <= 70.0 + 1e-6).all()
            world = ego_to_world(det.box[:, :2], fr.pose)
            for k, tid in enumerate(det.track_id.tolist()):
                key = (int(det.cls[k]), round(float(det.box[k, 3]), 4), round(float(det.box[k, 4]), 4))
                if tid in last and last[tid][2] == fr.index - 1:
                    assert last[tid][0] == key, f"track {tid} changed class or size"
                    assert np.hypot(*(world[k] - last[tid][1])) < 2.5, f"track {tid} jumped"
                last[tid] = (key, world[k], fr.index)
        assert len(last) > 5


def test_vehicles_do_not_drive_into_each_other():
    for index in range(4):
        kind = ("crossroads", "t_junction")[index % 2]
        _, frames = _frames(31, index, 120, layout=kind, render=False)
        for fr in frames:
            xy = fr.detections.box[:, :2]
            moving = fr.detections.state != AGENT_STATES.index("parked")
            xy = np.vstack([xy[moving], [[0.0, 0.0]]])  # with the ego
            d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.eye(len(xy)) * 1e9
            assert d.min() > 1.0, f"scene {index} frame {fr.index}: two vehicles {d.min():.2f} m apart"


def test_layouts_have_two_way_lanes_and_junction_turns():
    for kind in sorted(LAYOUTS):
        lay = build_layout(kind, np.random.default_rng(0))
        plain = [ln for ln in lay.lanes if ln.turn is None]
        a, b = plain[0].line.pts, plain[1].line.pts
        d = np.hypot(*(a[:, None] - b[None]).transpose(2, 0, 1)).min(axis=1)
        assert np.median(d) == pytest.approx(LANE_WIDTH, abs=0.05)  # opposite lanes, one lane width apart
        assert len(lay.ground) > 50 and len(lay.solids) > 20
        turns = {ln.turn for ln in lay.lanes if ln.turn is not None}
        if kind == "crossroads":
            assert turns == {"left", "straight", "right"} and lay.stops
        elif kind == "t_junction":
            assert turns == {"left", "straight", "right"}
            stem = [st for st in lay.stops if st.control in ("stop", "yield")]
            assert len(stem) == 1 and {lay.lanes[k].turn for k in lay.lanes[stem[0].lane].successors} == {"left", "right"}
        else:
            assert not turns


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="scenes must be"):
        synthesize(tmp_path, -1, 0, progress=False)
    with pytest.raises(ConfigError, match="camera_size"):
        synthesize(tmp_path, 1, 0, camera_size=(8, 8), progress=False)
    with pytest.raises(ConfigError, match="seed must be"):
        synthesize(tmp_path, 1, -3, progress=False)
    with pytest.raises(ConfigError, match="unknown road layout"):
        simulate_scene(0, 0, 5, layout="roundabout")
    squatter = tmp_path / "logs" / "synth-s0-0000"
    squatter.mkdir(parents=True)
    (squatter / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not a drive log"):
        synthesize(tmp_path, 1, 0, frames=2, camera_size=SMALL, progress=False)
    assert (squatter / "notes.txt").read_text() == "mine"
