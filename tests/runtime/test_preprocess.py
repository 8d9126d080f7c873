"""Image preprocessing, track encodings and the sample shard format (all torch-free)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from benchmarks import tick_reference as reference
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import DataError, InputError
from plop_runtime.frames import Detections
from plop_runtime.image import normalise_image, preprocess_image, resize_image, resize_labels
from plop_runtime.samples import SampleReader, SampleWriter, sample_fields
from plop_runtime.tracks import (TrackFrame, clean_detections, encode_ego_past, encode_nbr_past, fill_gaps,
                                 select_neighbours)

CFG = PLOPConfig.preset("tiny")
SMALL = CFG.replace(image_height=32, image_width=32)
RNG = np.random.default_rng(0)


# Images.

def test_shrink_is_the_area_average():
    img = RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    out = resize_image(img, SMALL)
    blocks = img.reshape(32, 2, 32, 2, 3).astype(np.float64).mean(axis=(1, 3))
    assert out.dtype == np.uint8 and out.shape == (32, 32, 3)
    assert np.abs(out - blocks).max() <= 0.5 + 1e-9


def test_enlarge_is_bilinear_and_same_size_is_a_copy():
    img = RNG.integers(0, 256, (16, 20, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_image(img, SMALL), cv2.resize(img, (32, 32), interpolation=cv2.INTER_LINEAR))
    same = RNG.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    out = resize_image(same, SMALL)
    np.testing.assert_array_equal(out, same)
    assert not np.shares_memory(out, same)


def test_camera_sized_frame_is_close_to_plain_area_resize():
    # 1600x900 -> 224x400 takes OpenCV's fast integer area path, then a small bilinear step.
    cfg = PLOPConfig.preset("paper")
    smooth = cv2.GaussianBlur(RNG.integers(0, 256, (900, 1600, 3), dtype=np.uint8), (0, 0), 4)
    out = resize_image(smooth, cfg).astype(np.float64)
    ref = cv2.resize(smooth, (400, 224), interpolation=cv2.INTER_AREA).astype(np.float64)
    assert out.shape == (224, 400, 3)
    assert np.abs(out - ref).mean() < 1.0



def test_resize_setting_area_is_the_default_and_linear_is_bilinear_below_2x():
    # The dataclass default reads every config saved before the setting as "area"; the paper preset
    # (new VGG16 models) and the edge preset (issue 23: 2 ms of its tick) resize bilinearly; small and tiny
    # keep "area". A saved checkpoint or bundle keeps the setting it was trained with.
    assert PLOPConfig().image_resize == "area" and PLOPConfig.preset("paper").image_resize == "linear"
    assert {PLOPConfig.preset(n).image_resize for n in ("small", "tiny")} == {"area"}
    assert PLOPConfig.preset("edge").image_resize == "linear" == PLOPConfig.preset("paper").image_resize
    old = PLOPConfig.preset("tiny").to_dict()
    del old["image_resize"]  # configs saved before the setting existed (checkpoints, bundles, samples)
    assert PLOPConfig.from_dict(old).image_resize == "area"
    cam = RNG.integers(0, 256, (103, 180, 3), dtype=np.uint8)  # 1.6x like 640x360 -> 400x224
    area, linear = CFG, CFG.replace(image_resize="linear")
    np.testing.assert_array_equal(resize_image(cam, area), cv2.resize(cam, (112, 64), interpolation=cv2.INTER_AREA))
    np.testing.assert_array_equal(resize_image(cam, linear), cv2.resize(cam, (112, 64), interpolation=cv2.INTER_LINEAR))
    # Whole-number steps stay area-averaged with either setting; 2x or more left: the area path.
    big = RNG.integers(0, 256, (256, 448, 3), dtype=np.uint8)  # divides by 4 exactly
    np.testing.assert_array_equal(resize_image(big, linear), resize_image(big, area))
    odd = RNG.integers(0, 256, (203, 341, 3), dtype=np.uint8)  # 3x, does not divide
    np.testing.assert_array_equal(resize_image(odd, linear), cv2.resize(odd, (112, 64), interpolation=cv2.INTER_AREA))
    with pytest.raises(Exception, match="image_resize must be 'area' or 'linear'"):
        CFG.replace(image_resize="cubic")


def test_samples_built_with_another_resize_are_refused():
    from plop_runtime.errors import SampleMismatchError
    from plop_runtime.samples import check_sample_config

    check_sample_config(CFG, CFG, "samples")
    with pytest.raises(SampleMismatchError, match=r"image_resize: samples 'area', model 'linear'"):
        check_sample_config(CFG, CFG.replace(image_resize="linear"), "samples")


def test_sample_sets_of_one_size_and_both_resize_settings_sit_side_by_side(tmp_path):
    from plop_runtime.samples import config_sample_key, sample_key

    linear = CFG.replace(image_resize="linear")
    assert config_sample_key(CFG) == sample_key(CFG.image_size) == "64x112"  # "area" sets keep their old name
    assert config_sample_key(linear) == "64x112-linear"
    for cfg in (CFG, linear):
        with SampleWriter(tmp_path, "train", cfg) as writer:
            writer.add(fake_sample(cfg, 1))
    assert SampleReader(tmp_path, "train", config_sample_key(linear)).config.image_resize == "linear"
    assert SampleReader(tmp_path, "train", config_sample_key(CFG)).config.image_resize == "area"
    with pytest.raises(DataError, match="need exactly one sample set"):
        SampleReader(tmp_path, "train")

def test_bgr_input_is_converted():
    img = np.zeros((40, 40, 3), np.uint8)
    img[..., 0] = 200  # blue in BGR
    rgb = resize_image(img, SMALL, color="bgr")
    assert (rgb[..., 2] == 200).all() and not rgb[..., :2].any()
    with pytest.raises(InputError, match="colour order"):
        resize_image(img, SMALL, color="hsv")


def test_normalise_values_and_buffer():
    img = RNG.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    expected = (img / 255.0 - np.array(SMALL.image_mean)) / np.array(SMALL.image_std)  # (H, W, 3)
    out = np.empty((3, 32, 32), np.float32)
    res = normalise_image(img, SMALL, out=out)
    assert res is out and res.dtype == np.float32
    np.testing.assert_allclose(res, expected.transpose(2, 0, 1), atol=1e-5)
    np.testing.assert_allclose(preprocess_image(np.repeat(np.repeat(img, 2, 0), 2, 1), SMALL), res, atol=1e-5)


@pytest.mark.parametrize("mean, std", [(None, None), ((0.1, 0.9, 0.33), (0.01, 2.0, 0.7))])
def test_normalise_tables_bit_identical_to_the_arithmetic(mean, std, tick_form):
    cfg = SMALL if mean is None else SMALL.replace(image_mean=mean, image_std=std)
    img = np.concatenate([np.arange(256, dtype=np.uint8).reshape(8, 32), RNG.integers(0, 256, (24, 32), dtype=np.uint8)])
    img = np.stack([img, img[::-1], img.T], axis=-1)  # (32, 32, 3): every value in every channel
    ref = reference.normalise(img, cfg)
    out = np.full((3, 32, 32), np.nan, np.float32)
    assert normalise_image(img, cfg, out=out) is out and out.tobytes() == ref.tobytes()
    assert normalise_image(np.asfortranarray(img), cfg).tobytes() == ref.tobytes()  # a strided input
    batch = np.full((2, 3, 32, 32), np.nan, np.float32)  # one row of a batch, as the sample reader fills it
    normalise_image(img, cfg, out=batch[1])
    assert batch[1].tobytes() == ref.tobytes() and np.isnan(batch[0]).all()
    strided = np.full((3, 32, 64), np.nan, np.float32)[:, :, ::2]  # a non-contiguous buffer is still written
    normalise_image(img, cfg, out=strided)
    assert np.ascontiguousarray(strided).tobytes() == ref.tobytes()

@pytest.mark.parametrize("image, match", [
    (np.zeros((8, 8, 3), np.float32), "uint8.*float32"),
    (np.zeros((8, 8), np.uint8), r"shape \(H, W, 3\).*\(8, 8\)"),
    (np.zeros((8, 8, 4), np.uint8), r"\(8, 8, 4\)"),
    (np.zeros((1, 8, 3), np.uint8), "at least 2x2"),
])
def test_bad_images_are_errors(image, match):
    with pytest.raises(InputError, match=match):
        resize_image(image, SMALL)


def test_labels_resize_nearest():
    seg = np.kron(np.arange(16, dtype=np.uint8).reshape(4, 4) % 7, np.ones((16, 16), np.uint8))  # (64, 64)
    out = resize_labels(seg, SMALL)
    assert out.shape == (32, 32) and set(np.unique(out)) <= set(np.unique(seg))
    np.testing.assert_array_equal(out, seg[::2, ::2])


# Tracks.

# Frame timing (GridClock) and fill_gaps: tests/runtime/test_tracks.py


def test_clean_detections_drops_invalid_and_duplicates():
    det = Detections(np.array([4, 2, 4, 7]), np.array([0, 1, 2, 1]), np.zeros(4, np.int64),
                     np.array([[1.0, 0, 0, 4, 2], [2.0, 0, 0, 4, 2], [3.0, 0, 0, 4, 2], [np.nan, 0, 0, 4, 2]]))
    kept, invalid, dup = clean_detections(det)
    assert (invalid, dup) == (1, 1)
    assert kept.track_id.tolist() == [4, 2] and kept.box[:, 0].tolist() == [1.0, 2.0]  # the first id 4 kept


def test_select_neighbours_nearest_ties_by_id():
    xy = [(5.0, 0.0), (-3.0, 0.0), (0.0, 3.0), (30.0, 0.0), (0.0, -3.0), (1.0, 1.0)]
    ids = np.array([9, 8, 7, 6, 3, 5])
    boxes = np.c_[np.array(xy), np.zeros(6), np.full((6, 2), 2.0)]
    det = Detections(ids, np.ones(6, np.int64), np.zeros(6, np.int64), boxes)
    frame = TrackFrame.from_detections(det, np.zeros(3), 0)
    index, dropped = select_neighbours(frame, 4)
    assert frame.track_id[index].tolist() == [5, 3, 7, 8] and dropped == 2


def test_ego_past_in_current_frame_with_gap():
    cfg = CFG.replace(ego_past=5, velocity_prior_steps=2, accel_prior_steps=0)
    ticks = np.array([10, 11, 13, 14])  # tick 12 missing
    poses = np.array([[float(t), 0.0, np.pi / 2] for t in ticks])  # driving along world x, facing +y
    past, gaps = encode_ego_past(ticks, poses, poses[-1], 14, 0, cfg)
    # World x behind the ego is its right-hand side (-y) when facing +y.
    np.testing.assert_allclose(past, [[0, 4], [0, 3], [0, 2], [0, 1], [0, 0]], atol=1e-12)
    assert gaps == 1
    past, gaps = encode_ego_past(ticks, poses, poses[-1], 14, 11, cfg)
    assert gaps == 1  # with the first frame at tick 11, tick 12 is still the only gap
    past, gaps = encode_ego_past(ticks[1:], poses[1:], poses[-1], 14, 11, cfg)
    assert gaps == 1  # tick 10 precedes the first frame: warm-up, not a gap
    np.testing.assert_allclose(past[0], [0, 4], atol=1e-12)  # extrapolated back at the observed velocity


def test_nbr_past_from_world_positions():
    cfg = CFG.replace(nbr_past=4, velocity_prior_steps=2, accel_prior_steps=0)
    frames = []
    for tick in range(4):
        pose = np.array([2.0 * tick, 0.0, 0.0])
        world = np.array([[10.0 + tick, 5.0]])  # moving 1 m / tick along x
        local = world - pose[:2]
        if tick == 1:
            frames.append(TrackFrame.from_detections(Detections.empty(), pose, tick))
            continue
        det = Detections(np.array([3]), np.array([1]), np.array([2]), np.c_[local, np.zeros(1), [[4.0, 2.0]]])
        frames.append(TrackFrame.from_detections(det, pose, tick))
    past, gaps = encode_nbr_past(frames, np.array([3]), 3, 0, np.array([6.0, 0.0, 0.0]), cfg)
    np.testing.assert_allclose(past[0], [[4, 5], [5, 5], [6, 5], [7, 5]])
    assert gaps == 1


# Sample shards.

def fake_sample(cfg, k):
    sample = {name: np.full(shape, k % 7, dtype) for name, (dtype, shape) in sample_fields(cfg).items()}
    sample["bev"] = RNG.normal(size=cfg.bev_shape).astype(np.float32)
    return sample


def test_samples_round_trip(tmp_path):
    written = [fake_sample(CFG, k) for k in range(7)]
    with SampleWriter(tmp_path, "train", CFG, shard_size=3) as writer:
        for s in written:
            writer.add(s)
    shards = sorted((tmp_path / "samples" / "64x112" / "train").iterdir())
    assert [json.loads((p / "shard.json").read_text())["count"] for p in shards] == [3, 3, 1]
    reader = SampleReader(tmp_path, "train")
    assert len(reader) == 7 and reader.config == CFG
    for k in (0, 4, 6, -1):
        for name, value in reader[k].items():
            np.testing.assert_array_equal(value, written[k][name], err_msg=name)
    assert isinstance(reader[5]["bev"], np.memmap)
    batches = list(reader.iter_batches(4, names=["bev", "scene"]))
    assert [len(b["bev"]) for b in batches] == [4, 3] and set(batches[0]) == {"bev", "scene"}
    np.testing.assert_array_equal(batches[1]["bev"][0], written[4]["bev"])
    feeds = reader.model_inputs(2)
    assert feeds["image"].shape == (1, 3, 64, 112) and feeds["image"].dtype == np.float32
    assert feeds["command"].dtype == np.int64 and feeds["nbr_mask"].shape == (1, CFG.max_neighbours)
    np.testing.assert_allclose(feeds["image"][0], normalise_image(written[2]["image"], CFG))
    calib = list(reader.iter_feeds(5, names=["image", "bev"]))
    assert [c["image"].shape[0] for c in calib] == [5, 2] and set(calib[0]) == {"image", "bev"}
    with pytest.raises(IndexError):
        reader[7]


def test_sample_errors(tmp_path):
    with pytest.raises(DataError, match="plop-data build --data DIR --config X"):
        SampleReader(tmp_path, "train")
    with SampleWriter(tmp_path, "train", CFG) as writer:
        writer.add(fake_sample(CFG, 0))
    with pytest.raises(DataError, match="split 'val' is missing"):
        SampleReader(tmp_path, "val")
    with pytest.raises(DataError, match="unknown split"):
        SampleReader(tmp_path, "dev")
    shard = tmp_path / "samples" / "64x112" / "train" / "shard_00000"
    meta = json.loads((shard / "shard.json").read_text())
    meta["shapes"]["bev"] = [1, 5, 3, 3, 3]
    (shard / "shard.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"bev: float32 \[1, 5, 3, 3, 3\].*plop-data build"):
        SampleReader(tmp_path, "train")
    (shard / "shard.json").unlink()
    with pytest.raises(DataError, match="shard.json is missing"):
        SampleReader(tmp_path, "train")
    with pytest.raises(DataError, match=r"shape \(2,\), expected \(\)"):
        with SampleWriter(tmp_path, "val", CFG) as writer:
            writer.add(fake_sample(CFG, 0) | {"command": np.zeros(2, np.int64)})
    assert not (tmp_path / "samples" / "64x112" / "val").exists()  # a failed write leaves no split
    with SampleWriter(tmp_path, "test", CFG) as writer:
        sample = fake_sample(CFG, 0)
        del sample["nbr_track_id"]
        writer.add(sample)  # written by a source without track ids
    assert SampleReader(tmp_path, "test")[0]["nbr_track_id"].tolist() == [-1] * CFG.max_neighbours
    with pytest.raises(DataError, match="'image' has dtype float32, expected uint8"):
        with SampleWriter(tmp_path, "test", CFG) as writer:
            writer.add(fake_sample(CFG, 0) | {"image": np.zeros((64, 112, 3), np.float32)})
    with pytest.raises(DataError, match=r"lacks fields \['bev'\]"):
        with SampleWriter(tmp_path, "test", CFG) as writer:
            writer.add({k: v for k, v in fake_sample(CFG, 0).items() if k != "bev"})
