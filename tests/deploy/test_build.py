"""Sample building from drive logs: shapes, splits, futures, and runtime-vs-dataset equality."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from plop_deploy.data.build import build_samples, split_scenes
from plop_deploy.data.dataset import PLOPDataset
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError, DataError
from plop_runtime.frames import Detections, Frame
from plop_runtime.logs import DriveLog, DriveLogWriter
from plop_runtime.samples import SampleReader, sample_fields
from plop_runtime.stream import InputBuilder

CFG = PLOPConfig.preset("tiny")
FRAMES = 66  # 20 past + 40 future + a few: eligible frames 19..25, stride 3 -> 19, 22, 25
EGO_YAW = 0.3
EGO_SPEED = 8.0  # m/s along EGO_YAW
# Vehicles: track id -> (world start xy, world velocity, first frame, last frame present)
VEHICLES = {
    11: ((20.0, 4.0), (6.0, 3.0), 0, FRAMES - 1),
    12: ((-10.0, 1.0), (9.0, 1.0), 0, 45),  # leaves the log before the end of some futures
    13: ((35.0, 12.0), (0.0, 0.0), 10, FRAMES - 1),  # parked, appears at frame 10
}


def ego_pose(i: int, offset: float) -> np.ndarray:
    d = EGO_SPEED * 0.1 * i
    return np.array([offset + d * np.cos(EGO_YAW), d * np.sin(EGO_YAW), EGO_YAW])


def vehicle_world(track: int, i: int) -> np.ndarray:
    start, vel, _, _ = VEHICLES[track]
    return np.asarray(start) + np.asarray(vel) * 0.1 * i


def write_scene(root, name: str, offset: float, seed: int, with_seg: bool) -> None:
    rng = np.random.default_rng(seed)
    writer = DriveLogWriter(root / "logs" / name, scene=name, source="test", camera={"fov_deg": 70})
    for i in range(FRAMES):
        pose = ego_pose(i, offset)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        ids, boxes = [], []
        for track, (_, _, a, b) in VEHICLES.items():
            if a <= i <= b:
                w = vehicle_world(track, i) + (offset, 0.0)
                d = w - pose[:2]
                boxes.append([c * d[0] + s * d[1], -s * d[0] + c * d[1], 0.1, 4.5, 1.9])
                ids.append(track)
        det = Detections(np.array(ids, np.int64), np.ones(len(ids), np.int64), np.full(len(ids), 2, np.int64),
                         np.array(boxes, np.float64).reshape(-1, 5))
        lidar = np.c_[rng.uniform(-40, 40, (150, 2)), rng.uniform(-0.5, 2.0, 150), rng.uniform(0, 1, 150)]
        image = rng.integers(0, 256, (72, 128, 3), dtype=np.uint8)
        seg = rng.integers(0, CFG.num_seg_classes, (72, 128), dtype=np.uint8) if with_seg else None
        writer.add(Frame(timestamp=100.0 + 0.1 * i, ego_pose=pose, lidar=lidar, detections=det, image=image,
                         command=CFG.commands[i % 4]), seg=seg)
    writer.close()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("dataset")
    for k, name in enumerate(("scene-a", "scene-b", "scene-c")):
        write_scene(root, name, offset=1000.0 * k, seed=k, with_seg=(k != 1))
    summary = build_samples(root, CFG, stride=3, splits=(0.34, 0.33, 0.33), seed=1, progress=False)
    return root, summary


def test_fields_and_shapes(built):
    root, summary = built
    assert summary["key"] == "64x112"
    assert summary["count"] == {"train": 3, "val": 3, "test": 3}
    reader = SampleReader(root, "train")
    sample = reader[0]
    for name, (dtype, shape) in sample_fields(CFG).items():
        assert sample[name].dtype == np.dtype(dtype), name
        assert sample[name].shape == shape, name
    meta = json.loads((reader.folder / "shard_00000" / "shard.json").read_text())
    assert meta["count"] == 3 and meta["shapes"]["bev"] == [3, *CFG.bev_shape]
    assert sorted(int(s["frame"]) for s in (reader[i] for i in range(3))) == [19, 22, 25]


def test_a_source_without_ground_truth_is_tagged_from_its_tracks_and_read_without_it(built):
    """These hand-written logs carry no truth.npz (a real car's): the light fields say unknown, the strata
    come from the motion, and a sample set written before the optional fields existed still reads."""
    import shutil

    root, _ = built
    reader = SampleReader(root, "train")
    sample = reader[0]
    assert int(sample["light_state"]) == -1 and np.isnan(sample["light_gap"]) and np.isnan(sample["lead"]).all()
    assert int(sample["situation"]) & 128 == 0  # tagged (from the ego's motion and the tracks)
    old = root.parent / (root.name + "-old")
    shutil.copytree(root, old, symlinks=True)
    for shard in (old / "samples" / "64x112" / "train").iterdir():
        meta = json.loads((shard / "shard.json").read_text())
        for name in ("situation", "light_state", "light_gap", "lead"):
            (shard / f"{name}.npy").unlink()
            meta["dtypes"].pop(name), meta["shapes"].pop(name)
            meta["fields"] = [f for f in meta.get("fields", []) if f != name]
        (shard / "shard.json").write_text(json.dumps(meta))
    legacy = SampleReader(old, "train")
    assert "situation" not in legacy.fields and "bev" in legacy.fields
    np.testing.assert_array_equal(legacy[0]["bev"], sample["bev"])
    assert "situation" not in PLOPDataset(old, "train")[0]


def test_dataset_json_and_splits_by_scene(built):
    root, _ = built
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["format"] == "plop-dataset" and meta["version"] == 1 and meta["source"] == "test"
    assert meta["scenes"] == ["scene-a", "scene-b", "scene-c"]
    splits = meta["splits"]
    assert sorted(sum(splits.values(), [])) == meta["scenes"]  # every scene in exactly one split
    assert all(len(v) == 1 for v in splits.values())
    assert meta["samples"]["64x112"]["count"] == {"train": 3, "val": 3, "test": 3}
    for split, scenes in splits.items():
        reader = SampleReader(root, split)
        assert {int(reader[i]["scene"]) for i in range(len(reader))} == {0}
        log = DriveLog.open(root / "logs" / scenes[0])
        assert bool(reader[0]["has_seg"]) == log.meta["has_seg"]


def test_split_scenes_deterministic_and_covering():
    scenes = [f"s{i:02d}" for i in range(10)]
    a = split_scenes(scenes, (0.8, 0.1, 0.1), seed=0)
    assert a == split_scenes(scenes, (0.8, 0.1, 0.1), seed=0)
    assert [len(a[s]) for s in ("train", "val", "test")] == [8, 1, 1]
    assert sorted(sum(a.values(), [])) == scenes
    assert a != split_scenes(scenes, (0.8, 0.1, 0.1), seed=1)
    assert [len(v) for v in split_scenes(scenes[:3], (0.8, 0.1, 0.1), 0).values()] == [1, 1, 1]
    with pytest.raises(ConfigError, match="summing to 1"):
        split_scenes(scenes, (0.8, 0.1, 0.2), 0)


def test_sample_equals_runtime_builder(built):
    """DESIGN: what training reads is exactly what the vehicle computes from the same frames."""
    root, _ = built
    meta = json.loads((root / "dataset.json").read_text())
    for split in ("train", "test"):
        reader = SampleReader(root, split)
        log = DriveLog.open(root / "logs" / meta["splits"][split][0])
        for k in range(len(reader)):
            sample = reader[k]
            builder = InputBuilder(CFG)
            for frame in log.frames(0, int(sample["frame"]) + 1):
                builder.push(frame)
            inputs = builder.build()
            np.testing.assert_array_equal(sample["bev"], inputs.feeds["bev"][0])
            np.testing.assert_array_equal(sample["image"], inputs.image_resized)
            np.testing.assert_array_equal(sample["ego_past"], inputs.feeds["ego_past"][0])
            n = len(inputs.nbr_track_ids)
            np.testing.assert_array_equal(sample["nbr_past"][:n], inputs.feeds["nbr_past"][0, :n])
            assert sample["nbr_mask"].tolist() == [1.0] * n + [0.0] * (CFG.max_neighbours - n)
            assert sample["nbr_track_id"].tolist() == inputs.nbr_track_ids.tolist() + [-1] * (CFG.max_neighbours - n)
            assert int(sample["command"]) == int(inputs.feeds["command"][0])
            feeds = reader.model_inputs(k)
            np.testing.assert_allclose(feeds["image"], inputs.feeds["image"], atol=1e-6)
            np.testing.assert_array_equal(feeds["bev"], inputs.feeds["bev"])


def test_futures_match_the_motion(built):
    root, _ = built
    meta = json.loads((root / "dataset.json").read_text())
    scene = meta["splits"]["val"][0]
    offset = 1000.0 * ["scene-a", "scene-b", "scene-c"].index(scene)
    reader = SampleReader(root, "val")
    t = 0.1 * np.arange(1, CFG.horizon + 1)
    c, s = np.cos(EGO_YAW), np.sin(EGO_YAW)
    for k in range(len(reader)):
        sample = reader[k]
        i = int(sample["frame"])
        np.testing.assert_allclose(sample["ego_future"], np.c_[EGO_SPEED * t, 0 * t], atol=1e-4)
        assert sample["ego_future_mask"].all()
        builder = InputBuilder(CFG)
        for frame in DriveLog.open(root / "logs" / scene).frames(0, i + 1, with_image=False):
            builder.push(frame)
        ids = builder.build().nbr_track_ids
        assert sorted(ids.tolist()) == [11, 12, 13]
        for row, track in enumerate(ids):
            vel = np.asarray(VEHICLES[track][1])
            rel = np.outer(t, vel)  # world displacement (T, 2)
            expected = np.c_[c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]]
            present = (i + np.arange(1, CFG.horizon + 1)) <= VEHICLES[track][3]
            np.testing.assert_array_equal(sample["nbr_future_mask"][row], present.astype(np.float32))
            np.testing.assert_allclose(sample["nbr_future"][row][present], expected[present], atol=1e-3)
            assert not sample["nbr_future"][row][~present].any()
            current = vehicle_world(track, i) + (offset, 0.0) - ego_pose(i, offset)[:2]
            np.testing.assert_allclose(sample["nbr_past"][row, -1], [c * current[0] + s * current[1],
                                                                    -s * current[0] + c * current[1]], atol=1e-3)
        assert not sample["nbr_future_mask"][3:].any() and not sample["nbr_mask"][3:].any()


def test_torch_dataset_and_collate(built):
    root, _ = built
    ds = PLOPDataset(root, "train")
    item = ds[0]
    assert item["image"].dtype == torch.float32 and item["image"].shape == (3, 64, 112)
    assert item["seg"].dtype == torch.int64 and item["seg"].shape == (64, 112)
    assert item["command"].dtype == torch.int64 and item["bev"].dtype == torch.float32
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["bev"].shape == (2, *CFG.bev_shape)
    assert batch["nbr_future"].shape == (2, CFG.max_neighbours, CFG.horizon, 2)
    reader = SampleReader(root, "train")
    np.testing.assert_allclose(item["image"].numpy()[None], reader.model_inputs(0)["image"])


def test_rebuild_replaces_and_missing_data_errors(built, tmp_path):
    root, _ = built
    with pytest.raises(DataError, match="no logs/ folder"):
        build_samples(tmp_path, CFG, progress=False)
    with pytest.raises(DataError, match="plop-data build"):
        SampleReader(tmp_path, "train")
    with pytest.raises(DataError, match="no samples for image size 32x32"):
        SampleReader(root, "train", image_size=(32, 32))
