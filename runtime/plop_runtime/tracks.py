"""Track histories and their encodings, the one implementation training and the vehicle share.

Frames are placed on an integer *tick* grid (one tick = config.dt) by :class:`GridClock`. The
**tolerance**: a frame within :data:`NEXT_TICK_TOLERANCE` (60 ms at 10 Hz) of the tick after the
previous frame's is snapped to that tick; any other frame to its nearest tick (at most half a
step, 50 ms, away: :data:`SNAP_TOLERANCE`) when that tick is still free. Such a frame is *on the
grid*. A 10 Hz stream whose clock jitters by +-40 ms thus keeps exactly its 10 Hz ticks (snaps
above :data:`JITTER_FLAG`, 10 ms, are flagged ``timestamp_jitter``), and a lost frame leaves a
hole instead of squeezing the history. The grid follows the stream's clock: its phase is the mean
offset of the last 64 frames on it, those further than 45 ms from their median left out, so a
slowly drifting clock never skips a tick and a jittering one barely moves the grid. The phase
starts from the first frame's (jittered) time and settles over the next few seconds; until then
a jittering frame can land on a tick already taken. A frame whose nearest tick is already taken
(a stream faster than the grid: 15 Hz, 20 Hz, an extra frame) is *off the grid*: while one is in
the history, :class:`plop_runtime.stream.InputBuilder` resamples the history onto the grid ending
at the newest frame from the true timestamps (see there). Frames less than :data:`MIN_FRAME_GAP`
model steps apart (a stream above 100 Hz) are refused (:class:`FrameRateError`): decimate such a
stream first. A stream slower than the grid (below 10 Hz) stays on it, with holes where no frame
fell and jitter flags where frames fell far from a tick. Windows are always the last L ticks
ending at the current tick:

- ego past: (P, 2) ego positions at ticks tc-P+1 .. tc, in the current ego frame (last row 0, 0);
- neighbour past: (Pn, 2) per selected track id, box centres at ticks tc-Pn+1 .. tc, in the current
  ego frame; the last row is the neighbour's current position.

A step with no observation is filled as config.gap_fill says ("linear": interpolated between the
nearest known steps; "hold": the last known value). Before a track's first sighting in the window
its position is extrapolated back at the mean velocity over the steps it was seen (one sighting:
held), so the fixed-window velocity of the prior and of the constant-velocity baseline is the
velocity over the span actually observed, not one slowed by held positions. Filled steps at or after the first frame the caller has
seen are counted as gaps; steps before it are warm-up (flagged separately, not counted).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import tick_loops
from .bev import valid_boxes
from .config import PLOPConfig
from .errors import FrameRateError
from .frames import Detections
from .geometry import ego_to_world, world_to_ego


# Frame timing, in model steps (dt).
NEXT_TICK_TOLERANCE = 0.6  # a frame this close to the tick after the previous frame's is snapped to it...
SNAP_TOLERANCE = 0.5  # ...else to its nearest grid tick (any offset up to half a step) if that tick is free
JITTER_FLAG = 0.1  # snaps larger than this are flagged timestamp_jitter
MIN_FRAME_GAP = 0.1  # frames closer together are refused (FrameRateError): a stream above 10x the model rate
INTERP_SPAN = 1.5  # resampling interpolates between frames at most this far apart (else the step is a gap)
PHASE_FRAMES = 64  # the grid's phase is the mean offset of the last this many frames snapped to it...
PHASE_TRIM = 0.45  # ...that lie within this of their median (a frame snapped to a wrong tick is not counted)


@dataclass(frozen=True)
class Placement:
    """Where :class:`GridClock` puts one frame.

    tick: the frame's grid tick (for a frame off the grid, the previous frame's tick).
    on_grid: snapped to ``tick``. residual: timestamp minus the grid time of ``tick``, seconds.
    anchor: the grid restarts at this frame (the first frame, or a jump longer than the history).
    """

    tick: int
    on_grid: bool
    residual: float
    anchor: bool = False


class GridClock:
    """Places frame timestamps on the model's tick grid (see the module docstring).

    dt: the model step, s. max_gap: ticks; a longer gap between two frames restarts the grid
    (every history window is empty after it anyway). :meth:`place` has no side effect (a frame
    refused later leaves the clock as it was); :meth:`accept` records a placed frame.
    """

    def __init__(self, dt: float, max_gap: int) -> None:
        self.dt = float(dt)
        self.max_gap = int(max_gap)
        self.reset()

    def reset(self) -> None:
        self._time: float | None = None  # timestamp of the last frame
        self._tick = -1  # tick of the last frame
        self._anchor, self._anchor_tick = 0.0, 0  # nominal grid: tick k at anchor + (k - anchor_tick) * dt
        self._offsets: deque[float] = deque(maxlen=PHASE_FRAMES)  # on-grid frames' offsets from the nominal grid
        self._phase = 0.0  # their mean: the grid is the nominal one shifted by this

    def grid_time(self, tick: int) -> float:
        """The time of ``tick`` on the current grid, s."""
        return self._anchor + (tick - self._anchor_tick) * self.dt + self._phase

    def place(self, t: float) -> Placement:
        """Where a frame at ``t`` (after the last one) goes. FrameRateError when it is too close."""
        if self._time is None:
            return Placement(0, True, 0.0, anchor=True)
        dt = self.dt
        gap = (t - self._time) / dt
        if gap < MIN_FRAME_GAP:
            raise FrameRateError(f"frame at t={t:.6f} s is {t - self._time:.4f} s after the previous one, less than "
                                 f"{MIN_FRAME_GAP:g} of the model's step ({dt} s): the stream is faster than "
                                 f"{1 / (MIN_FRAME_GAP * dt):g} Hz. Decimate it before step() (at most "
                                 f"{1 / (MIN_FRAME_GAP * dt):g} Hz; any rate up to that is resampled to {1 / dt:g} Hz)")
        if gap > self.max_gap:
            # Longer than every history window: all history is forgotten either way. Capping the
            # step keeps ticks small when the clock jumps (nanoseconds given as seconds, say),
            # where the true count would overflow int64 or be infinite.
            return Placement(self._tick + self.max_gap + 1, True, 0.0, anchor=True)
        following = t - self.grid_time(self._tick + 1)
        if abs(following) <= NEXT_TICK_TOLERANCE * dt:  # the tick after the last frame's: no hole, no collision
            return Placement(self._tick + 1, True, following)
        k = self._anchor_tick + int(round((t - self._anchor - self._phase) / dt))  # the nearest grid tick
        residual = t - self.grid_time(k)  # |residual| <= SNAP_TOLERANCE * dt
        if k > self._tick:
            return Placement(k, True, residual)  # frames were lost in between
        return Placement(self._tick, False, residual)  # its tick is taken: the stream is faster than the grid

    def accept(self, t: float, placement: Placement) -> None:
        if placement.anchor:
            self._anchor, self._anchor_tick, self._phase = float(t), placement.tick, 0.0
            self._offsets.clear()
        if placement.on_grid:
            self._offsets.append(float(t) - self._anchor - (placement.tick - self._anchor_tick) * self.dt)
            # The mean of the offsets near their median: a frame snapped to a wrong tick (possible
            # while the phase is uncertain, in the first frames of a jittering stream) is a step
            # away from the others and is left out instead of pulling the grid.
            ordered = sorted(self._offsets)  # plain Python: 64 floats, every frame (NumPy's median costs 5x)
            n = len(ordered)
            median = ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])
            trim = PHASE_TRIM * self.dt
            near = (ordered if ordered[-1] - median <= trim and median - ordered[0] <= trim
                    else [o for o in ordered if abs(o - median) <= trim])
            self._phase = sum(near) / len(near)
        self._tick, self._time = placement.tick, float(t)


def log_ticks(timestamps: np.ndarray, dt: float, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Ticks (F,) int64 and on-grid flags (F,) bool of a log's frames, by InputBuilder's rule (GridClock)."""
    clock = GridClock(dt, max_gap)
    ticks = np.zeros(len(timestamps), np.int64)
    on_grid = np.zeros(len(timestamps), bool)
    for i, t in enumerate(np.asarray(timestamps, np.float64).tolist()):
        placement = clock.place(t)
        clock.accept(t, placement)
        ticks[i], on_grid[i] = placement.tick, placement.on_grid
    return ticks, on_grid


def clean_detections(detections: Detections) -> tuple[Detections, int, int]:
    """Keep detections with a valid box and the first of each repeated track id (input order kept).

    Returns (kept, number invalid, number of duplicate ids dropped). The BEV and the track
    histories both read the kept set, so a doubled detection is not drawn twice either.
    """
    valid = valid_boxes(detections.box)
    if valid.all():  # the usual frame: every box valid; a sort tells whether an id repeats
        ids = np.sort(np.asarray(detections.track_id, np.int64))
        if not (ids[1:] == ids[:-1]).any():
            return detections, 0, 0
    ok = np.flatnonzero(valid)
    ids = np.asarray(detections.track_id, np.int64)[ok]
    _, first = np.unique(ids, return_index=True)
    keep = ok[np.sort(first)]
    invalid = len(detections) - len(ok)
    duplicates = len(ok) - len(keep)
    if invalid == 0 and duplicates == 0:
        return detections, 0, 0
    return detections.select(keep), invalid, duplicates


@dataclass(frozen=True)
class TrackFrame:
    """One frame's (cleaned) detections as track samples, sorted by track id. Arrays (M,) / (M, 2)."""

    tick: int
    track_id: np.ndarray  # int64, unique, ascending
    world: np.ndarray  # box centres, world frame, m
    local: np.ndarray  # box centres, this frame's ego frame, m
    cls: np.ndarray  # int64 index into AGENT_CLASSES

    @staticmethod
    def from_detections(detections: Detections, pose: np.ndarray, tick: int) -> "TrackFrame":
        """``detections`` must be cleaned (unique ids, valid boxes): see :func:`clean_detections`."""
        ids = np.asarray(detections.track_id, np.int64)
        order = np.argsort(ids, kind="stable")
        local = np.asarray(detections.box, np.float64).reshape(-1, 5)[order, :2]  # (M, 2)
        return TrackFrame(int(tick), ids[order], ego_to_world(local, pose).reshape(-1, 2), local,
                          np.asarray(detections.cls, np.int64)[order])

    def lookup(self, track_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World centres (n, 2) of ``track_ids`` in this frame (0 where absent) and found (n,) bool."""
        ids = np.asarray(track_ids, np.int64)
        xy = np.zeros((len(ids), 2))
        if len(self.track_id) == 0:
            return xy, np.zeros(len(ids), bool)
        pos = np.minimum(np.searchsorted(self.track_id, ids), len(self.track_id) - 1)
        found = self.track_id[pos] == ids
        xy[found] = self.world[pos[found]]
        return xy, found


def fill_gaps(values: np.ndarray, known: np.ndarray, mode: str) -> np.ndarray:
    """Fill unknown steps of tracks (n, L, 2) in place and return them; ``known`` (n, L) bool.

    "linear": interpolate between the nearest known steps before and after; "hold": the last
    known step. Before the first known step both extrapolate back at the mean velocity between
    the first and the last known step (a single known step is held); after the last known step
    both hold it. Rows with no known step are left as they are.
    """
    n, length = known.shape
    if known.all() or n == 0:
        return values
    idx = np.arange(length)
    prev = np.maximum.accumulate(np.where(known, idx, -1), axis=1)  # (n, L) last known at or before
    nxt = np.minimum.accumulate(np.where(known, idx, length)[:, ::-1], axis=1)[:, ::-1]  # first at or after
    has_prev, has_next = prev >= 0, nxt < length
    rows = np.arange(n)[:, None]
    before = values[rows, np.where(has_prev, prev, np.where(has_next, nxt, idx))]  # (n, L, 2)
    after = values[rows, np.where(has_next, nxt, np.where(has_prev, prev, idx))]
    if mode == "linear":
        inner = has_prev & has_next & (nxt > prev)
        w = np.where(inner, (idx - prev) / np.where(inner, nxt - prev, 1), np.where(has_prev, 0.0, 1.0))  # (n, L)
        filled = before + w[..., None] * (after - before)
    else:
        filled = np.where(has_prev[..., None], before, after)
    first, last = nxt[:, 0], prev[:, -1]  # (n,) first and last known step (length / -1 when none)
    span = np.where(last > first, last - first, 1)  # (n,)
    first_xy = values[np.arange(n), np.minimum(first, length - 1)]  # (n, 2)
    last_xy = values[np.arange(n), np.maximum(last, 0)]
    velocity = np.where((last > first)[:, None], (last_xy - first_xy) / span[:, None], 0.0)  # (n, 2) per step
    lead = ~has_prev  # (n, L) before the first known step
    back = first_xy[:, None, :] - velocity[:, None, :] * (first[:, None] - idx)[..., None]  # (n, L, 2)
    filled = np.where(lead[..., None], back, filled)
    gap = ~known
    values[gap] = filled[gap]
    return values


def _window(ticks: np.ndarray, current_tick: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Slots (index into a window of ``length`` ticks ending at current_tick) of ``ticks`` inside it."""
    slot = np.asarray(ticks, np.int64) - (current_tick - length + 1)
    inside = (slot >= 0) & (slot < length)
    return slot, inside


def encode_ego_past(ticks: np.ndarray, poses: np.ndarray, current_pose: np.ndarray, current_tick: int,
                    first_tick: int, config: PLOPConfig) -> tuple[np.ndarray, int]:
    """Ego past (P, 2) float64 in the current ego frame and the number of gap-filled steps.

    ticks (M,), poses (M, 3) world [x, y, yaw]: the recorded frames (those outside the last P
    ticks are ignored), one of them the current frame at current_tick with pose current_pose.
    """
    p = config.ego_past
    slot, inside = _window(ticks, current_tick, p)
    xy = np.zeros((1, p, 2))
    known = np.zeros((1, p), bool)
    xy[0, slot[inside]] = np.asarray(poses, np.float64)[inside, :2]
    known[0, slot[inside]] = True
    if tick_loops.compiled is not None:
        past, gaps = _fill_compiled(xy, known, current_tick, first_tick, current_pose, config)
        return past[0], gaps  # (P, 2)
    gaps = _count_gaps(known, current_tick, first_tick)
    fill_gaps(xy, known, config.gap_fill)
    return world_to_ego(xy[0], current_pose), gaps  # (P, 2)


def select_neighbours(current: TrackFrame, max_neighbours: int) -> tuple[np.ndarray, int]:
    """Indices into ``current`` of the max_neighbours vehicles nearest the ego (ties by track id).

    Returns (index (n,), number dropped). Every detection class is a vehicle (AGENT_CLASSES).
    """
    dist = np.hypot(current.local[:, 0], current.local[:, 1])
    order = np.lexsort((current.track_id, dist))
    return order[:max_neighbours], max(0, len(order) - max_neighbours)


def encode_nbr_past(frames: list[TrackFrame], track_ids: np.ndarray, current_tick: int, first_tick: int,
                    current_pose: np.ndarray, config: PLOPConfig) -> tuple[np.ndarray, int]:
    """Neighbour pasts (n, Pn, 2) float64 in the current ego frame and the number of gap-filled steps.

    frames: the recorded track frames (any order; those outside the last Pn ticks are ignored);
    each of ``track_ids`` must be present in the frame at current_tick.
    """
    pn = config.nbr_past
    n = len(track_ids)
    xy = np.zeros((n, pn, 2))
    known = np.zeros((n, pn), bool)
    oldest = current_tick - pn + 1
    if tick_loops.compiled is not None and n:
        window = tuple((frame.tick - oldest, frame.track_id, frame.world) for frame in frames
                       if 0 <= frame.tick - oldest < pn)
        tick_loops.compiled.lookup(np.ascontiguousarray(track_ids, np.int64), window, xy, known)
        return _fill_compiled(xy, known, current_tick, first_tick, current_pose, config)  # (n, Pn, 2)
    for frame in frames:
        slot = frame.tick - oldest
        if 0 <= slot < pn:
            xy[:, slot], known[:, slot] = frame.lookup(track_ids)
    gaps = _count_gaps(known, current_tick, first_tick)
    fill_gaps(xy, known, config.gap_fill)
    return world_to_ego(xy, current_pose).reshape(n, pn, 2), gaps


def _fill_compiled(xy: np.ndarray, known: np.ndarray, current_tick: int, first_tick: int, current_pose: np.ndarray,
                   config: PLOPConfig) -> tuple[np.ndarray, int]:
    """_count_gaps, fill_gaps and world_to_ego of a window (n, L, 2) in C (plop_runtime/_tick.c).

    The same float64 operations in the same order; the yaw's cosine and sine are NumPy's, as in
    world_to_ego. Returns the window in the current ego frame (n, L, 2) and the gap count.
    """
    length = known.shape[1]
    pose = np.asarray(current_pose)
    c, s = np.cos(pose[2]), np.sin(pose[2])  # in the pose's own dtype, as world_to_ego takes them
    out = np.empty(xy.shape)
    first_slot = int(first_tick - (current_tick - length + 1))  # steps before it are warm-up
    gaps = tick_loops.compiled.tracks(xy, known, length, config.gap_fill == "linear", first_slot, float(c), float(s),
                                      float(pose[0]), float(pose[1]), out)
    return out, gaps


def _count_gaps(known: np.ndarray, current_tick: int, first_tick: int) -> int:
    """Unknown steps of a window ending at current_tick, not counting those before first_tick."""
    length = known.shape[1]
    ticks = np.arange(current_tick - length + 1, current_tick + 1)
    return int((~known[:, ticks >= first_tick]).sum())
