"""Streaming preprocessing: raw :class:`Frame` s in, model feeds out.

The vehicle runtime and the dataset builder both replay frames through :class:`InputBuilder`,
so what a model is trained on is exactly what it sees in the car. Each :meth:`InputBuilder.push`
rasterises only the newest sweep (to capture cells, see :mod:`plop_runtime.bev`), resizes the
newest camera frame once and records the ego pose and the tracks; :meth:`InputBuilder.build`
re-expresses the kept frames in the current ego frame and encodes the track histories.

Memory is bounded: the builder keeps the last F frames' BEV cells, the last P ego poses and the
last Pn ticks of detections; a track not seen within Pn ticks is forgotten.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Generic, TypeVar

import numpy as np

from .bev import FrameCells, SweepStats, frame_cells, render_stack
from .config import PLOPConfig
from .errors import InputError, TimestampError
from .frames import Frame
from .image import COLOR_ORDERS, normalise_image, resize_image
from .tracks import (TrackFrame, clean_detections, encode_ego_past, encode_nbr_past, next_tick,
                     select_neighbours)

T = TypeVar("T")

# m: the largest |x| or |y| of a world ego pose accepted (the Earth's circumference is 4e7 m).
MAX_WORLD_COORD = 1e9


@dataclass
class Degradations:
    """What the inputs of one build lacked or had dropped (the health report's input part).

    Counts of the newest sweep: points_in (received), points_non_finite, points_ground,
    points_out_of_range (outside the capture area); empty_sweep: no lidar point was kept.
    Detections of the newest frame: detections_invalid (non-finite or non-positive box),
    duplicate_track_ids (later copies dropped), neighbours_dropped (vehicles beyond the N
    nearest). History: missing_frames (BEV slots with no frame among the last F ticks since the
    first frame), ego_history_gaps and nbr_history_gaps (past steps filled per config.gap_fill),
    image_missing (no camera frame this tick: the last one is reused, black if there never was
    one), warmup (fewer than F frames seen since the start or the last reset).
    """

    points_in: int = 0
    points_non_finite: int = 0
    points_ground: int = 0
    points_out_of_range: int = 0
    empty_sweep: bool = False
    detections_invalid: int = 0
    duplicate_track_ids: int = 0
    neighbours_dropped: int = 0
    missing_frames: int = 0
    ego_history_gaps: int = 0
    nbr_history_gaps: int = 0
    image_missing: bool = False
    warmup: bool = False

    # Ground removal and points beyond the capture area are normal operation, not degradation.
    _INFORMATIONAL = ("points_in", "points_ground", "points_out_of_range")

    def degraded(self) -> list[str]:
        """Names of the fields that report a degradation (non-zero count or True flag)."""
        return [f.name for f in fields(self) if f.name not in self._INFORMATIONAL and getattr(self, f.name)]

    def as_dict(self) -> dict[str, int | bool]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class ModelInputs:
    """One build's feeds and what was selected to make them.

    feeds: batched model inputs named as :data:`plop_runtime.spec.INPUTS` (leading dim 1):
    image (1, 3, H, W) float32, bev (1, 5, F, X, Y) float32, ego_past (1, P, 2) float32,
    command (1,) int64 and, with neighbours, nbr_past (1, n, Pn, 2) float32 and nbr_mask (1, n)
    float32 with n = max(selected, 1): a scene without vehicles gets one all-zero row, mask 0,
    because a zero-size neighbour axis crashes ONNX Runtime. image and bev are views of buffers
    the builder reuses: they change on the next push/build; :meth:`copy` to keep them.
    nbr_track_ids (n_real,) int64, nbr_positions (n_real, 2) float64 current ego-frame centres
    (m), nbr_classes (n_real,) int64: the selected neighbours, in feed row order (nearest first).
    image_resized: the RGB uint8 (H, W, 3) image the image feed was normalised from.
    """

    feeds: dict[str, np.ndarray]
    nbr_track_ids: np.ndarray
    nbr_positions: np.ndarray
    nbr_classes: np.ndarray
    image_resized: np.ndarray
    degradations: Degradations

    def copy(self) -> "ModelInputs":
        return replace(self, feeds={k: v.copy() for k, v in self.feeds.items()}, degradations=replace(self.degradations))


class _TickRing(Generic[T]):
    """Items keyed by tick, keeping only those within the last ``window`` ticks."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.items: deque[tuple[int, T]] = deque()

    def push(self, tick: int, item: T) -> None:
        self.items.append((tick, item))
        while self.items[0][0] <= tick - self.window:
            self.items.popleft()

    def by_tick(self) -> dict[int, T]:
        return dict(self.items)

    def clear(self) -> None:
        self.items.clear()


class InputBuilder:
    """Streaming state shared by training and the vehicle: push frames at 10 Hz, build feeds.

    color: the colour order of the frames' camera images ("rgb" or "bgr"). with_neighbours:
    False omits nbr_past / nbr_mask from the feeds (the ego-only variant).
    """

    def __init__(self, config: PLOPConfig, color: str = "rgb", with_neighbours: bool = True) -> None:
        if color not in COLOR_ORDERS:
            raise InputError(f"image colour order must be one of {COLOR_ORDERS}, got {color!r}")
        self.config = config
        self.color = color
        self.with_neighbours = with_neighbours
        self._forget_after = max(config.bev_frames, config.ego_past, config.nbr_past)  # ticks
        self._cells: _TickRing[tuple[FrameCells, np.ndarray]] = _TickRing(config.bev_frames)
        self._poses: _TickRing[np.ndarray] = _TickRing(config.ego_past)
        self._tracks: _TickRing[TrackFrame] = _TickRing(config.nbr_past)
        self._bev = np.zeros(config.bev_shape, np.float32)  # (5, F, X, Y)
        self._image = np.zeros((3,) + config.image_size, np.float32)  # (3, H, W)
        self.reset()

    def reset(self) -> None:
        """Forget every frame (a new drive, or after a sensor restart)."""
        self._cells.clear()
        self._poses.clear()
        self._tracks.clear()
        self._tick = -1  # the first frame after a reset is tick 0
        self._time: float | None = None
        self._seen = 0
        self._command = self.config.commands[0]
        self._resized = np.zeros(self.config.image_size + (3,), np.uint8)  # (H, W, 3)
        normalise_image(self._resized, self.config, out=self._image)
        self._image_missing = False
        self._sweep = SweepStats()
        self._invalid = 0
        self._duplicates = 0

    @property
    def tick(self) -> int:
        """Tick of the newest frame (0 for the first frame after a reset; -1 before any)."""
        return self._tick

    @property
    def frames_seen(self) -> int:
        return self._seen

    def push(self, frame: Frame) -> None:
        """Validate one frame and add it. A rejected frame leaves the builder unchanged.

        Raises TimestampError (not after the previous frame), InputError (pose, lidar, image)
        or CommandError (command not in config.commands).
        """
        try:
            t = float(frame.timestamp)
        except (TypeError, ValueError):
            t = math.nan
        if not math.isfinite(t):
            raise InputError(f"frame timestamp must be finite seconds, got {frame.timestamp}")
        if self._time is not None and t <= self._time:
            raise TimestampError(f"frame timestamp {t} is not after the previous {self._time}; "
                                 "frames must arrive in order")
        pose = np.asarray(frame.ego_pose, np.float64)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise InputError(f"ego_pose must be 3 finite values [x, y, yaw] (world, m, rad), got {pose.tolist()}")
        # Beyond this the float32 track feeds (differences of world positions) overflow to Inf.
        if np.abs(pose[:2]).max() > MAX_WORLD_COORD:
            raise InputError(f"ego_pose position {pose[:2].tolist()} m is beyond +-{MAX_WORLD_COORD:g} m; world "
                             "poses must be in metres (a map frame, not degrees or millimetres)")
        self.config.command_index(frame.command)
        detections, invalid, duplicates = clean_detections(frame.detections)
        cells, sweep = frame_cells(frame.lidar, detections, self.config)
        resized = None if frame.image is None else resize_image(frame.image, self.config, self.color)

        if self._time is None:
            tick = 0
        elif (t - self._time) / self.config.dt > self._forget_after:
            # Longer than every history window: all history is forgotten either way. Capping the
            # step keeps ticks small when the clock jumps (nanoseconds given as seconds, say),
            # where the true count would overflow int64 or be infinite.
            tick = self._tick + self._forget_after + 1
        else:
            tick = next_tick(self._tick, self._time, t, self.config.dt)
        self._tick, self._time = tick, t
        self._seen += 1
        self._command = frame.command
        self._cells.push(tick, (cells, pose))
        self._poses.push(tick, pose)
        self._tracks.push(tick, TrackFrame.from_detections(detections, pose, tick))
        self._sweep = sweep
        self._invalid, self._duplicates = invalid, duplicates
        self._image_missing = resized is None
        if resized is not None:
            self._resized = resized
            normalise_image(resized, self.config, out=self._image)

    def build(self, command: str | None = None) -> ModelInputs:
        """Feeds for the newest frame. ``command`` defaults to the newest frame's command."""
        if self._time is None:
            raise InputError("InputBuilder.build() needs at least one frame; push() one first")
        cfg = self.config
        command = self._command if command is None else command
        command_index = cfg.command_index(command)
        tick, first = self._tick, 0  # steps before the first frame (tick 0) are warm-up, not gaps
        current_pose = self._poses.items[-1][1]

        cells = self._cells.by_tick()
        oldest = tick - cfg.bev_frames + 1
        slots = [cells.get(oldest + k) for k in range(cfg.bev_frames)]
        missing = sum(1 for k, s in enumerate(slots) if s is None and oldest + k >= first)
        render_stack(slots, current_pose, cfg, out=self._bev)

        pose_ticks = np.array([tk for tk, _ in self._poses.items])
        poses = np.array([p for _, p in self._poses.items])  # (M, 3)
        ego_past, ego_gaps = encode_ego_past(pose_ticks, poses, current_pose, tick, first, cfg)

        current = self._tracks.items[-1][1]
        index, dropped = select_neighbours(current, cfg.max_neighbours)
        ids = current.track_id[index]
        feeds = {
            "image": self._image[None],  # (1, 3, H, W)
            "bev": self._bev[None],  # (1, 5, F, X, Y)
            "ego_past": ego_past[None].astype(np.float32),  # (1, P, 2)
            "command": np.array([command_index], np.int64),  # (1,)
        }
        nbr_gaps = 0
        if self.with_neighbours:
            frames = [f for _, f in self._tracks.items]
            past, nbr_gaps = encode_nbr_past(frames, ids, tick, first, current_pose, cfg)  # (n, Pn, 2)
            rows = max(len(ids), 1)
            nbr_past = np.zeros((1, rows, cfg.nbr_past, 2), np.float32)  # (1, n, Pn, 2)
            nbr_mask = np.zeros((1, rows), np.float32)  # (1, n)
            nbr_past[0, : len(ids)] = past
            nbr_mask[0, : len(ids)] = 1.0
            feeds["nbr_past"], feeds["nbr_mask"] = nbr_past, nbr_mask

        sweep = self._sweep
        health = Degradations(
            points_in=sweep.points_in, points_non_finite=sweep.non_finite, points_ground=sweep.ground,
            points_out_of_range=sweep.out_of_range, empty_sweep=sweep.points_kept == 0,
            detections_invalid=self._invalid, duplicate_track_ids=self._duplicates, neighbours_dropped=dropped,
            missing_frames=missing, ego_history_gaps=ego_gaps, nbr_history_gaps=nbr_gaps,
            image_missing=self._image_missing, warmup=self._seen < cfg.bev_frames)
        return ModelInputs(feeds=feeds, nbr_track_ids=ids, nbr_positions=current.local[index].copy(),
                           nbr_classes=current.cls[index], image_resized=self._resized, degradations=health)
