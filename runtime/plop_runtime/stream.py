"""Streaming preprocessing: raw :class:`Frame` s in, model feeds out.

The vehicle runtime and the dataset builder both replay frames through :class:`InputBuilder`,
so what a model is trained on is exactly what it sees in the car. Each :meth:`InputBuilder.push`
rasterises only the newest sweep (to capture cells, see :mod:`plop_runtime.bev`), resizes the
newest camera frame once and records the ego pose and the tracks; :meth:`InputBuilder.build`
re-expresses the kept frames in the current ego frame and encodes the track histories.

Memory is bounded: the builder keeps the last F frames' BEV cells, the last P ego poses and the
last Pn ticks of detections; a track not seen within Pn ticks is forgotten.

Nothing the caller owns is kept: each frame is validated and copied by
:func:`plop_runtime.frames.checked_frame` first, so arrays the vehicle software reuses and
updates in place after ``push`` never change the history. Each ego pose step is checked for
physical plausibility (:mod:`plop_runtime.plausibility`); an impossible step resets the history
and is flagged ``pose_glitch``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Generic, TypeVar

import numpy as np

from .bev import FrameCells, SweepStats, frame_cells, render_stack
from .config import PLOPConfig
from .errors import InputError, TimestampError
from .frames import Frame, checked_frame
from .geometry import world_to_ego
from .health import DEGRADED, INFO, classify
from .image import COLOR_ORDERS, normalise_image, resize_image
from .plausibility import PoseLimits, PoseMonitor
from .tracks import (INTERP_SPAN, JITTER_FLAG, GridClock, TrackFrame, clean_detections, encode_ego_past,
                     encode_nbr_past, select_neighbours)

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
    one), warmup (fewer than F frames seen since the start, the last reset or a pose glitch),
    pose_glitch (this frame's ego pose step was physically impossible: the history before it was
    dropped). Timing: timestamp_jitter (frames of the history window snapped to the grid by more
    than tracks.JITTER_FLAG, or, resampled, whose intervals are irregular by more than that),
    frames_resampled (history steps no frame fell on, interpolated because the stream is off the
    10 Hz grid). Severities: :data:`plop_runtime.health.FLAGS`.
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
    pose_glitch: bool = False
    timestamp_jitter: int = 0
    frames_resampled: int = 0

    def degraded(self) -> list[str]:
        """Names of the raised flags whose severity is "degraded" (plop_runtime.health.FLAGS), field order."""
        raised = classify(self.as_dict())
        return [f.name for f in fields(self) if raised.get(f.name) == DEGRADED]

    def informational(self) -> list[str]:
        """Names of the raised flags that are informational only (normal operation)."""
        raised = classify(self.as_dict())
        return [f.name for f in fields(self) if raised.get(f.name) == INFO]

    def as_dict(self) -> dict[str, int | bool]:
        # Field names cached once (dataclasses.fields() rebuilds its tuple on every call, every tick).
        return {name: getattr(self, name) for name in _DEGRADATION_FIELDS}


_DEGRADATION_FIELDS = tuple(f.name for f in fields(Degradations))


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


@dataclass(frozen=True)
class _Recorded:
    """One accepted frame as the builder keeps it (for resampling an off-grid stream)."""

    time: float  # the frame's own timestamp, s
    tick: int
    on_grid: bool
    snap: float  # |timestamp - its tick's grid time|, s (on-grid frames)
    cells: FrameCells
    pose: np.ndarray  # (3,)
    tracks: TrackFrame


# Two timestamps this close (in model steps) are the same instant when resampling.
SAME_INSTANT = 1e-3


class InputBuilder:
    """Streaming state shared by training and the vehicle: push frames at 10 Hz, build feeds.

    Frames are placed on the model's tick grid by :class:`plop_runtime.tracks.GridClock`. While
    every frame of the history window is on the grid (a 10 Hz stream, jittering within the tolerance,
    with or without lost frames), the history is kept by tick: each frame is snapped to its tick,
    exactly as at 10 Hz. While a frame off the grid is in the window (a 15 or 20 Hz stream, an
    extra frame between two ticks), the window is **resampled** onto the grid that ends at
    the newest frame, from the frames' true timestamps: ego poses and each track's position are
    interpolated linearly between the two frames around each step (at most
    ``tracks.INTERP_SPAN`` steps apart, else the step is a gap), and each BEV slot takes the sweep
    nearest to its time (within half a step, else the slot is missing). Such ticks raise
    ``frames_resampled`` (info): their inputs are those of a 10 Hz recording of the same drive up
    to the interpolation (tested against one).

    color: the colour order of the frames' camera images ("rgb" or "bgr"). with_neighbours:
    False omits nbr_past / nbr_mask from the feeds (the ego-only variant).
    """

    def __init__(self, config: PLOPConfig, color: str = "rgb", with_neighbours: bool = True,
                 pose_limits: PoseLimits | None = None) -> None:
        if not isinstance(color, str) or color not in COLOR_ORDERS:
            raise InputError(f"image colour order must be one of {COLOR_ORDERS}, got {color!r}")
        if pose_limits is not None and not isinstance(pose_limits, PoseLimits):
            raise InputError(f"pose_limits must be a plop_runtime.plausibility.PoseLimits, got "
                             f"{type(pose_limits).__name__}")
        self.config = config
        self.pose_limits = pose_limits or PoseLimits()
        self._monitor = PoseMonitor(self.pose_limits, config.dt)
        self.color = color
        self.with_neighbours = with_neighbours
        self._forget_after = max(config.bev_frames, config.ego_past, config.nbr_past)  # ticks
        self._clock = GridClock(config.dt, self._forget_after)
        self._recorded: deque[_Recorded] = deque()
        self._cells: _TickRing[tuple[FrameCells, np.ndarray]] = _TickRing(config.bev_frames)
        self._poses: _TickRing[np.ndarray] = _TickRing(config.ego_past)
        self._tracks: _TickRing[TrackFrame] = _TickRing(config.nbr_past)
        self._bev = np.zeros(config.bev_shape, np.float32)  # (5, F, X, Y)
        self._image = np.zeros((3,) + config.image_size, np.float32)  # (3, H, W)
        self.reset()

    def reset(self) -> None:
        """Forget every frame (a new drive, or after a sensor restart)."""
        self._forget_history()
        self._tick = -1  # the first frame after a reset is tick 0
        self._time: float | None = None
        self._first = 0  # tick of the first frame of the current history
        self._glitch = False
        self._glitch_reason = ""
        self._monitor.reset()
        self._clock.reset()
        self._on_grid = True  # the newest frame was on the grid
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

    def _forget_history(self) -> None:
        self._cells.clear()
        self._poses.clear()
        self._tracks.clear()
        self._recorded.clear()
        self._seen = 0
        self._first_time = 0.0  # timestamp of the history's first frame
        self._off_grid_tick: int | None = None  # tick of the newest frame off the grid in this history

    @property
    def last_pose_glitch(self) -> str:
        """Why the newest frame's pose step was judged impossible ("" when it was not)."""
        return self._glitch_reason

    def push(self, frame: Frame) -> None:
        """Validate one frame and add it. A rejected frame leaves the builder unchanged.

        Raises TimestampError (not after the previous frame), InputError (any field of the
        wrong type, shape or value: see :func:`plop_runtime.frames.checked_frame`) or
        CommandError (command not in config.commands). A physically impossible ego pose step
        is not an error: the history is reset, this frame starts a new one, and the next build
        flags ``pose_glitch``.
        """
        frame = checked_frame(frame, self.config.commands)  # the runtime's own copies from here on
        t = frame.timestamp
        if self._time is not None and t <= self._time:
            raise TimestampError(f"frame timestamp {t} is not after the previous {self._time}; "
                                 "frames must arrive in order")
        pose = frame.ego_pose
        # Beyond this the float32 track feeds (differences of world positions) overflow to Inf.
        if np.abs(pose[:2]).max() > MAX_WORLD_COORD:
            raise InputError(f"ego_pose position {pose[:2].tolist()} m is beyond +-{MAX_WORLD_COORD:g} m; world "
                             "poses must be in metres (a map frame, not degrees or millimetres)")
        self.config.command_index(frame.command)
        detections, invalid, duplicates = clean_detections(frame.detections)
        cells, sweep = frame_cells(frame.lidar, detections, self.config)
        resized = None if frame.image is None else resize_image(frame.image, self.config, self.color)
        placement = self._clock.place(t)  # FrameRateError (faster than 100 Hz) leaves the builder unchanged
        tick = placement.tick
        # A step between two frames on the grid lasts whole ticks (a jittering clock fakes no
        # acceleration); any other step its timestamps' difference.
        grid_step = placement.on_grid and self._on_grid and not placement.anchor and self._time is not None
        elapsed = (tick - self._tick) * self.config.dt if grid_step else None
        base = "grid" if grid_step else "raw"
        glitch = self._monitor.check(pose, t, elapsed, base)

        # Accepted from here on: the builder changes state.
        self._clock.accept(t, placement)
        if glitch is not None:
            self._forget_history()
        self._tick, self._time = tick, t
        if glitch is not None or self._seen == 0:
            self._first, self._first_time = tick, t
        self._glitch, self._glitch_reason = glitch is not None, glitch or ""
        self._monitor.accept(pose, t, glitch is not None, elapsed, base)
        self._on_grid = placement.on_grid
        if not placement.on_grid:
            self._off_grid_tick = tick
        self._seen += 1
        self._command = frame.command
        track_frame = TrackFrame.from_detections(detections, pose, tick)
        self._cells.push(tick, (cells, pose))
        self._poses.push(tick, pose)
        self._tracks.push(tick, track_frame)
        self._recorded.append(_Recorded(t, tick, placement.on_grid, abs(placement.residual), cells, pose, track_frame))
        horizon = t - (self._forget_after + INTERP_SPAN + 1) * self.config.dt
        while self._recorded[0].time < horizon:
            self._recorded.popleft()
        self._sweep = sweep
        self._invalid, self._duplicates = invalid, duplicates
        self._image_missing = resized is None
        if resized is not None:
            self._resized = resized
            normalise_image(resized, self.config, out=self._image)

    @property
    def resampling(self) -> bool:
        """The history window holds a frame off the 10 Hz grid: build() resamples it (see the class docstring)."""
        return self._off_grid_tick is not None and self._off_grid_tick > self._tick - self._forget_after

    def build(self, command: str | None = None) -> ModelInputs:
        """Feeds for the newest frame. ``command`` defaults to the newest frame's command."""
        if self._time is None:
            raise InputError("InputBuilder.build() needs at least one frame; push() one first")
        cfg = self.config
        command = self._command if command is None else command
        command_index = cfg.command_index(command)
        if self.resampling:
            history = self._resampled_history()
        else:
            history = self._tick_history()
        tick, first, current_pose = history.tick, history.first, history.current_pose

        render_stack(history.slots, current_pose, cfg, out=self._bev)
        ego_past, ego_gaps = encode_ego_past(history.pose_ticks, history.poses, current_pose, tick, first, cfg)

        current = history.current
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
            past, nbr_gaps = encode_nbr_past(history.track_frames, ids, tick, first, current_pose, cfg)  # (n, Pn, 2)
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
            missing_frames=history.missing, ego_history_gaps=ego_gaps, nbr_history_gaps=nbr_gaps,
            image_missing=self._image_missing, warmup=history.warmup, pose_glitch=self._glitch,
            timestamp_jitter=history.jitter, frames_resampled=history.resampled)
        return ModelInputs(feeds=feeds, nbr_track_ids=ids, nbr_positions=current.local[index].copy(),
                           nbr_classes=current.cls[index], image_resized=self._resized, degradations=health)

    def _tick_history(self) -> "_History":
        """The history kept by tick (every frame of the window on the grid)."""
        cfg = self.config
        tick, first = self._tick, self._first  # steps before the history's first frame are warm-up, not gaps
        cells = self._cells.by_tick()
        oldest = tick - cfg.bev_frames + 1
        slots = [cells.get(oldest + k) for k in range(cfg.bev_frames)]
        missing = sum(1 for k, s in enumerate(slots) if s is None and oldest + k >= first)
        jitter, limit, since = 0, JITTER_FLAG * cfg.dt, tick - self._forget_after
        for frame in reversed(self._recorded):
            if frame.tick <= since:
                break
            jitter += frame.snap > limit
        return _History(tick=tick, first=first, current_pose=self._poses.items[-1][1], slots=slots, missing=missing,
                        pose_ticks=np.array([tk for tk, _ in self._poses.items]),
                        poses=np.array([p for _, p in self._poses.items]),  # (M, 3)
                        current=self._tracks.items[-1][1], track_frames=[f for _, f in self._tracks.items],
                        warmup=self._seen < cfg.bev_frames, jitter=jitter, resampled=0)

    def _resampled_history(self) -> "_History":
        """The history resampled onto the grid ending at the newest frame, from the frames' timestamps.

        Steps j = 0 .. W-1 (W = the longest window) at times now - (W-1-j) dt are given the virtual
        ticks j, so the tick encoders run unchanged. A step at the time of a frame (within
        SAME_INSTANT) takes that frame; any other step between two frames at most INTERP_SPAN
        steps apart interpolates them linearly (ego pose; each track seen in both); a BEV slot takes
        the nearest sweep within half a step. Steps before the history's first frame are warm-up.
        """
        cfg = self.config
        dt, w = cfg.dt, self._forget_after
        frames = list(self._recorded)
        times = np.array([f.time for f in frames])  # (M,) increasing
        m = len(frames)
        now = times[-1]
        eps = SAME_INSTANT * dt
        taus = now - dt * np.arange(w - 1, -1, -1)  # (W,) the steps' times, oldest first
        after = np.searchsorted(times, taus - eps)  # (W,) first frame at or after each step
        b = np.minimum(after, m - 1)
        a = np.maximum(after - 1, 0)
        exact = (after < m) & (np.abs(times[b] - taus) <= eps)
        bracketed = (after > 0) & (after < m) & (times[b] - times[a] <= INTERP_SPAN * dt + eps)
        started = taus >= self._first_time - eps
        interpolated = ~exact & bracketed & started
        known = (exact & started) | interpolated
        weight = np.where(interpolated, (taus - times[a]) / np.where(interpolated, times[b] - times[a], 1.0), 0.0)

        poses = np.empty((w, 3))
        track_frames: list[TrackFrame] = []
        for j in np.flatnonzero(known):
            if exact[j]:
                pose, tracks = frames[b[j]].pose, frames[b[j]].tracks
                track = TrackFrame(int(j), tracks.track_id, tracks.world, tracks.local, tracks.cls)
            else:
                pose, track = _interpolate(frames[a[j]], frames[b[j]], float(weight[j]), int(j))
            poses[j] = pose
            track_frames.append(track)

        slots: list[tuple[FrameCells, np.ndarray] | None] = []
        missing = 0
        for j in range(w - cfg.bev_frames, w):
            near = min((i for i in (a[j], b[j]) if 0 <= i < m), key=lambda i: abs(times[i] - taus[j]))
            slot = (frames[near].cells, frames[near].pose) if abs(times[near] - taus[j]) <= 0.5 * dt + eps else None
            if slot is None and started[j]:
                missing += 1
            slots.append(slot if started[j] else None)

        recent = times[times > now - w * dt - eps]
        gaps = np.diff(recent)
        jitter = 0
        if len(gaps):
            typical = float(np.median(gaps))
            off = np.abs(gaps - np.maximum(np.round(gaps / typical), 1.0) * typical)
            jitter = int((off > JITTER_FLAG * dt).sum())
        return _History(tick=w - 1, first=int(np.argmax(started)), current_pose=frames[-1].pose, slots=slots,
                        missing=missing, pose_ticks=np.flatnonzero(known), poses=poses[known],
                        current=track_frames[-1], track_frames=track_frames,
                        warmup=now - self._first_time < (cfg.bev_frames - 1) * dt - eps, jitter=jitter,
                        resampled=int(interpolated.sum()))


@dataclass
class _History:
    """What build() encodes: the window by (real or virtual) tick. slots: F BEV slots (cells, pose) or
    None; pose_ticks (M,) / poses (M, 3): the known ego poses; current: the newest frame's tracks;
    track_frames: tracks by tick; jitter / resampled: the timing counters."""

    tick: int
    first: int
    current_pose: np.ndarray
    slots: list
    missing: int
    pose_ticks: np.ndarray
    poses: np.ndarray
    current: TrackFrame
    track_frames: list
    warmup: bool
    jitter: int
    resampled: int


def _interpolate(before: _Recorded, after: _Recorded, weight: float, tick: int) -> tuple[np.ndarray, TrackFrame]:
    """The ego pose (3,) and the tracks seen in both frames, ``weight`` of the way from ``before`` to ``after``."""
    pa, pb = before.pose, after.pose
    yaw = pa[2] + weight * np.arctan2(np.sin(pb[2] - pa[2]), np.cos(pb[2] - pa[2]))
    pose = np.array([pa[0] + weight * (pb[0] - pa[0]), pa[1] + weight * (pb[1] - pa[1]), yaw])
    ta, tb = before.tracks, after.tracks
    ids, ia, ib = np.intersect1d(ta.track_id, tb.track_id, assume_unique=True, return_indices=True)
    world = ta.world[ia] + weight * (tb.world[ib] - ta.world[ia])  # (n, 2)
    return pose, TrackFrame(tick, ids, world, world_to_ego(world, pose).reshape(-1, 2), ta.cls[ia])
