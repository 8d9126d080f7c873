"""Build sample shards from drive logs with the runtime's own preprocessing.

Every scene is replayed frame by frame through :class:`plop_runtime.stream.InputBuilder`, the
object the vehicle runs, so a sample's BEV stack, image and track encodings are bit-for-bit what
the runtime would feed the model at that frame. Futures come from the log itself: the ego poses,
and each selected neighbour's box centre found by track id (masked where the track is absent).

    build_samples("work/data", PLOPConfig.preset("small"))  # -> DATASET/samples/96x176/{train,val,test}
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError, DataError, PlopError
from plop_runtime.geometry import world_to_ego
from plop_runtime.image import resize_labels
from plop_runtime.logs import DriveLog, list_logs
from plop_runtime.samples import SPLITS, SampleWriter, config_sample_key
from plop_runtime.stream import InputBuilder
from plop_runtime.samples import read_json
from plop_runtime.tracks import TrackFrame, clean_detections, log_ticks

from .situations import lead_ahead, light_ahead, situation

log = logging.getLogger(__name__)

DATASET_FORMAT = "plop-dataset"
DATASET_VERSION = 1


def split_scenes(scenes: list[str], fractions: tuple[float, float, float], seed: int) -> dict[str, list[str]]:
    """Assign whole scenes to train / val / test: a seeded shuffle, then largest-remainder counts.

    A split with a non-zero fraction gets at least one scene when there are enough scenes to go
    round. Each split's list is sorted by name (sample ``scene`` fields index into it).
    """
    fr = np.asarray(fractions, np.float64)
    if fr.shape != (3,) or (fr < 0).any() or abs(fr.sum() - 1.0) > 1e-6:
        raise ConfigError(f"splits must be three fractions (train, val, test) >= 0 summing to 1, got {fractions}")
    n = len(scenes)
    counts = np.floor(fr * n).astype(int)
    for k in np.argsort(-(fr * n - counts), kind="stable")[: n - counts.sum()]:
        counts[k] += 1
    for k in range(3):
        if fr[k] > 0 and counts[k] == 0 and counts.max() > 1:
            counts[int(np.argmax(counts))] -= 1
            counts[k] += 1
    order = [scenes[i] for i in np.random.default_rng(seed).permutation(n)]
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return {split: sorted(order[bounds[k]: bounds[k + 1]]) for k, split in enumerate(SPLITS)}


def _log_ticks(drive_log: DriveLog, config: PLOPConfig) -> np.ndarray:
    """Tick of every frame of a log, by the same rule as InputBuilder.push. Samples are built from
    logs on the 10 Hz grid only (futures are looked up by tick): DataError for one that is not."""
    ticks, on_grid = log_ticks(drive_log.timestamp, config.dt, max(config.bev_frames, config.ego_past, config.nbr_past))
    if not on_grid.all():
        bad = np.flatnonzero(~on_grid)
        raise DataError(f"{drive_log.folder}: frames {bad[:5].tolist()} are off the {1 / config.dt:g} Hz grid "
                        f"(faster than {1 / config.dt:g} Hz or more than 45 ms off a tick); resample or decimate the "
                        f"log to {1 / config.dt:g} Hz before building samples from it")
    return ticks


def scene_samples(drive_log: DriveLog, config: PLOPConfig, stride: int) -> Iterator[dict[str, np.ndarray]]:
    """Samples of one scene (every field but ``scene``), one every ``stride`` eligible frames.

    A frame is eligible once the builder has seen max(F, P) frames (a full past) and the log
    reaches 4 s (T ticks) beyond it.
    """
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    cfg = config
    n_frames = drive_log.num_frames
    ticks = _log_ticks(drive_log, cfg)
    first = max(cfg.bev_frames, cfg.ego_past) - 1
    eligible = [i for i in range(first, n_frames) if ticks[-1] >= ticks[i] + cfg.horizon]
    chosen = set(eligible[::stride])
    if not chosen:
        return
    index_of = {int(t): i for i, t in enumerate(ticks)}
    tracks = [TrackFrame.from_detections(clean_detections(drive_log.detections(i))[0], drive_log.ego_pose[i], ticks[i])
              for i in range(n_frames)]
    n, t_len = cfg.max_neighbours, cfg.horizon
    truth = drive_log.truth()  # the simulator's ground truth for the strata, None for a real car's log
    builder = InputBuilder(cfg)
    for i in range(max(chosen) + 1):
        try:
            builder.push(drive_log.frame(i))
        except PlopError as exc:
            raise DataError(f"{drive_log.folder} frame {i}: {exc}") from exc
        assert builder.tick == ticks[i], "log ticks must follow InputBuilder's rule"
        if i not in chosen:
            continue
        inputs = builder.build()
        feeds = inputs.feeds
        pose = drive_log.ego_pose[i]
        n_real = len(inputs.nbr_track_ids)

        future = [index_of.get(int(ticks[i]) + j, -1) for j in range(1, t_len + 1)]
        ego_future = np.zeros((t_len, 2), np.float32)
        ego_mask = np.zeros(t_len, np.float32)
        nbr_future = np.zeros((n, t_len, 2), np.float32)
        nbr_future_mask = np.zeros((n, t_len), np.float32)
        for j, k in enumerate(future):
            if k < 0:
                continue
            ego_future[j] = world_to_ego(drive_log.ego_pose[k, :2], pose)
            ego_mask[j] = 1.0
            xy, found = tracks[k].lookup(inputs.nbr_track_ids)  # (n_real, 2) world
            rel = world_to_ego(xy, pose) - inputs.nbr_positions  # (n_real, 2)
            nbr_future[:n_real, j] = np.where(found[:, None], rel, 0.0)
            nbr_future_mask[:n_real, j] = found

        nbr_past = np.zeros((n, cfg.nbr_past, 2), np.float32)
        nbr_mask = np.zeros(n, np.float32)
        nbr_past[:n_real] = feeds["nbr_past"][0, :n_real]
        nbr_mask[:n_real] = feeds["nbr_mask"][0, :n_real]
        track_id = np.full(n, -1, np.int64)
        track_id[:n_real] = inputs.nbr_track_ids

        labels = drive_log.seg(i)
        seg = np.zeros(cfg.image_size, np.uint8)
        if labels is not None:
            if labels.ndim != 2 or labels.size == 0 or int(labels.max()) >= cfg.num_seg_classes:
                raise DataError(f"{drive_log.folder} seg {i:06d}.png: expected class ids (H, W) in "
                                f"0..{cfg.num_seg_classes - 1}, got shape {labels.shape} max {labels.max()}")
            seg = resize_labels(labels, cfg)

        sample = {
            "image": inputs.image_resized, "bev": feeds["bev"][0], "ego_past": feeds["ego_past"][0],
            "command": feeds["command"][0], "nbr_past": nbr_past, "nbr_mask": nbr_mask,
            "ego_future": ego_future, "ego_future_mask": ego_mask, "nbr_future": nbr_future,
            "nbr_future_mask": nbr_future_mask, "nbr_track_id": track_id, "seg": seg,
            "has_seg": np.bool_(labels is not None),
            "frame": np.int32(i),
        }
        sample["situation"] = np.uint8(situation(sample, truth, i, cfg.dt))
        sample["light_state"], sample["light_gap"] = light_ahead(truth, i)
        sample["lead"] = lead_ahead(truth, i)
        yield sample


def build_samples(dataset: str | Path, config: PLOPConfig | str, *, stride: int = 5,
                  splits: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0, progress: bool = True) -> dict:
    """Replay every drive log under DATASET/logs into sample shards under DATASET/samples/<H>x<W>/.

    Scenes are split whole (seeded shuffle); dataset.json is written or updated with the scene
    list, the split and this sample set's entry. Returns a summary: key, counts per split,
    scenes per split, bytes written and seconds taken.
    """
    started = time.perf_counter()
    dataset = Path(dataset)
    cfg = PLOPConfig.preset(config) if isinstance(config, str) else config
    folders = list_logs(dataset)
    if not folders:
        raise DataError(f"{dataset}/logs holds no drive logs (folders with a log.json); write some first")
    logs = {}
    for folder in folders:
        drive_log = DriveLog.open(folder)
        if drive_log.scene in logs:
            raise DataError(f"scene name {drive_log.scene!r} appears twice ({logs[drive_log.scene].folder} and {folder})")
        logs[drive_log.scene] = drive_log
    scenes = sorted(logs)
    assignment = split_scenes(scenes, splits, seed)
    key = config_sample_key(cfg)

    counts, nbytes = {}, 0
    bar = tqdm(total=len(scenes), desc=f"samples {key}", unit="scene", disable=not progress)
    for split in SPLITS:
        with SampleWriter(dataset, split, cfg) as writer:
            for index, scene in enumerate(assignment[split]):
                bar.set_postfix_str(scene)
                for sample in scene_samples(logs[scene], cfg, stride):
                    writer.add(sample | {"scene": np.int32(index)})
                bar.update(1)
        counts[split], nbytes = writer.count, nbytes + writer.nbytes
    bar.close()

    meta_path = dataset / "dataset.json"
    meta = {}
    if meta_path.exists() or meta_path.is_symlink():
        meta = read_json(meta_path, "dataset.json")  # a regular file only: DataError otherwise (delete it to rebuild)
        if not isinstance(meta, dict):
            raise DataError(f"{meta_path}: expected a JSON object; delete it to rebuild")
    sources = sorted({str(lg.meta.get("source", "unknown")) for lg in logs.values()})
    meta.update(format=DATASET_FORMAT, version=DATASET_VERSION, source=sources[0] if len(sources) == 1 else sources,
                scenes=scenes, splits=assignment)
    meta.setdefault("samples", {})[key] = {"config": cfg.name, "count": counts, "stride": stride, "seed": seed,
                                           "fractions": list(splits)}
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")

    seconds = time.perf_counter() - started
    log.info("built %s samples %s from %d scenes in %.1f s, %.1f MB", key, counts, len(scenes), seconds, nbytes / 1e6)
    return {"key": key, "folder": str(dataset / "samples" / key), "count": counts, "scenes": assignment,
            "bytes": nbytes, "seconds": seconds}
