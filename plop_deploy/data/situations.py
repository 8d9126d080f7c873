"""Situation strata: which samples are the ones a motion prior cannot predict (issue 24).

PLOP exists for the futures that the past track does not tell: a light turning red, the car ahead
braking, a start from a stop, a turn at a junction. Every sample gets a bit set of tags, computed
when the samples are built (``situation`` field, uint8) from the drive log's ground truth where the
source has it (the synthetic generator's ``truth.npz``: the light on the ego's route, its leader)
and from the ego's own past and future otherwise:

- ``light``: within the next 2 s the first light on the ego's route within 60 m shows yellow or red
  (a light turning while the ego approaches is tagged too); ground truth only.
- ``lead_braking``: the ego's leader within 40 m brakes (decelerates by more than 1 m/s^2 at some
  step of the last 0.5 s) or stands while the ego moves faster than 2 m/s; from ground truth, or,
  without it, from the neighbour tracks (the nearest present neighbour ahead in the ego's corridor
  whose future speed falls by more than 2 m/s within 2 s, or that stands while the ego moves).
- ``starting``: the ego stands (below 0.5 m/s) and moves more than 3 m in the next 4 s.
- ``stopped``: the ego stands and moves less than 1 m in the next 4 s.
- ``turning``: the ego's heading changes by more than 25 degrees over the next 4 s while it moves
  more than 5 m.
- ``free``: none of the above (no bit set).

The evaluation adds two strata of its own from the constant-acceleration baseline, per agent:
``ca_miss`` (its final displacement error above 2 m: where physics fails) and ``ca_right``.
"""

from __future__ import annotations

import numpy as np

# Bit of each tag in a sample's ``situation`` field; "free" is the absence of every bit.
TAGS: dict[str, int] = {"light": 1, "lead_braking": 2, "starting": 4, "stopped": 8, "turning": 16}
STRATA = tuple(TAGS) + ("free",)
# A sample written without tags (plop_runtime.samples.FIELD_DEFAULTS): in no situation stratum.
UNTAGGED = 128
# Where CA's final displacement error exceeds this, the sample is in the ca_miss stratum (metres: the
# nuScenes miss threshold).
CA_MISS_FDE = 2.0

LIGHT_RANGE_M = 60.0
LIGHT_LOOKAHEAD_S = 2.0
LEAD_RANGE_M = 40.0
LEAD_BRAKE_MPS2 = 1.0
LEAD_WINDOW_S = 0.5
STANDING_MPS = 0.5
MOVING_MPS = 2.0
START_DISPLACEMENT_M = 3.0
STOP_DISPLACEMENT_M = 1.0
TURN_DEG = 25.0
TURN_MIN_PATH_M = 5.0
CORRIDOR_HALF_WIDTH_M = 2.0
LEAD_SPEED_DROP_MPS = 2.0
_YELLOW, _RED = 2, 3  # plop_deploy.data.synth.traffic.LIGHT_STATES codes


def tag_names(bits: int) -> list[str]:
    """The strata of a ``situation`` value (``["free"]`` for 0, ``["untagged"]`` for :data:`UNTAGGED`)."""
    if bits & UNTAGGED:
        return ["untagged"]
    names = [name for name, bit in TAGS.items() if bits & bit]
    return names or ["free"]


def stratum_mask(situation: np.ndarray, name: str) -> np.ndarray:
    """Boolean mask (M,) of the samples in stratum ``name`` (one of :data:`STRATA`)."""
    situation = np.asarray(situation).astype(np.int64)
    if name == "free":
        return situation == 0
    if name == "untagged":
        return (situation & UNTAGGED) != 0
    if name not in TAGS:
        raise KeyError(f"unknown stratum {name!r}; strata are {list(STRATA)}")
    return (situation & TAGS[name]) != 0


def _last_valid(future: np.ndarray, mask: np.ndarray) -> np.ndarray:
    valid = np.flatnonzero(mask > 0.5)
    return future[valid[-1]] if len(valid) else np.zeros(2)


def motion_tags(ego_past: np.ndarray, ego_future: np.ndarray, ego_mask: np.ndarray, dt: float) -> int:
    """The tags the ego's own motion gives: starting, stopped, turning. ego_past (P, 2) with the last row
    the current position, ego_future (T, 2) relative to it, ego_mask (T,)."""
    bits = 0
    speed = float(np.linalg.norm(ego_past[-1] - ego_past[-2])) / dt
    end = _last_valid(ego_future, ego_mask)
    moved = float(np.linalg.norm(end))
    if speed < STANDING_MPS:
        if moved > START_DISPLACEMENT_M:
            bits |= TAGS["starting"]
        elif moved < STOP_DISPLACEMENT_M:
            bits |= TAGS["stopped"]
    valid = np.flatnonzero(ego_mask > 0.5)
    if len(valid) >= 11:
        path = float(np.linalg.norm(np.diff(np.vstack([np.zeros(2), ego_future[valid]]), axis=0), axis=1).sum())
        back = ego_past[-1] - ego_past[-6]  # the last 0.5 s: the heading now
        last = ego_future[valid[-1]] - ego_future[valid[-11]]  # the last 1 s of the future
        if path > TURN_MIN_PATH_M and np.linalg.norm(last) > 0.5:
            h0 = np.arctan2(back[1], back[0]) if np.linalg.norm(back) > 0.2 else 0.0  # standing: facing x
            h1 = np.arctan2(last[1], last[0])
            if abs(np.degrees(np.angle(np.exp(1j * (h1 - h0))))) > TURN_DEG:
                bits |= TAGS["turning"]
    return bits


def truth_tags(truth: dict[str, np.ndarray], frame: int, dt: float) -> int:
    """The tags the simulator's ground truth gives at ``frame``: light, lead_braking."""
    bits = 0
    n = len(truth["speed"])
    ahead = range(frame, min(n, frame + int(round(LIGHT_LOOKAHEAD_S / dt)) + 1))
    if any(truth["light_gap"][j] < LIGHT_RANGE_M and truth["light_state"][j] in (_YELLOW, _RED) for j in ahead):
        bits |= TAGS["light"]
    lead = truth["lead_id"][frame]
    if lead >= 0 and truth["lead_gap"][frame] < LEAD_RANGE_M:
        window = range(max(0, frame - int(round(LEAD_WINDOW_S / dt))), frame + 1)
        braking = any(truth["lead_id"][j] == lead and truth["lead_accel"][j] < -LEAD_BRAKE_MPS2 for j in window)
        standing = truth["lead_speed"][frame] < STANDING_MPS and truth["speed"][frame] > MOVING_MPS
        if braking or standing:
            bits |= TAGS["lead_braking"]
    return bits


def track_lead_tags(ego_past: np.ndarray, nbr_past: np.ndarray, nbr_mask: np.ndarray, nbr_future: np.ndarray,
                    nbr_future_mask: np.ndarray, dt: float) -> int:
    """lead_braking from the neighbour tracks, for sources without ground truth. nbr_past (N, Pn, 2) absolute
    in the current ego frame, nbr_future (N, T, 2) relative to each neighbour's current position."""
    present = np.flatnonzero(nbr_mask > 0.5)
    now = nbr_past[present, -1] if len(present) else np.zeros((0, 2))
    ahead = [(float(p[0]), j) for p, j in zip(now, present)
             if 0.0 < p[0] < LEAD_RANGE_M and abs(p[1]) < CORRIDOR_HALF_WIDTH_M]
    if not ahead:
        return 0
    _, j = min(ahead)
    speed = float(np.linalg.norm(nbr_past[j, -1] - nbr_past[j, -2])) / dt
    ego_speed = float(np.linalg.norm(ego_past[-1] - ego_past[-2])) / dt
    if speed < STANDING_MPS and ego_speed > MOVING_MPS:
        return TAGS["lead_braking"]
    steps = int(round(LIGHT_LOOKAHEAD_S / dt))
    fut, fmask = nbr_future[j, :steps + 1], nbr_future_mask[j, :steps + 1] > 0.5
    if fmask[:2].all() and fmask[steps - 1:steps + 1].all():
        v_end = float(np.linalg.norm(fut[steps] - fut[steps - 1])) / dt
        if speed - v_end > LEAD_SPEED_DROP_MPS:
            return TAGS["lead_braking"]
    return 0


def light_ahead(truth: dict[str, np.ndarray] | None, frame: int) -> tuple[np.int8, np.float32]:
    """(state code, distance m) of the first light on the ego's route at ``frame`` (0 and inf: none within
    the truth's range; -1 and NaN: no ground truth), the samples' light_state / light_gap fields."""
    if truth is None:
        return np.int8(-1), np.float32(np.nan)
    return np.int8(truth["light_state"][frame]), np.float32(truth["light_gap"][frame])


def lead_ahead(truth: dict[str, np.ndarray] | None, frame: int) -> np.ndarray:
    """(gap m, speed m/s, acceleration m/s^2) float32 of the ego's leader at ``frame`` (gap inf: none within
    the truth's range; all NaN: no ground truth), the samples' ``lead`` field."""
    if truth is None:
        return np.full(3, np.nan, np.float32)
    if truth["lead_id"][frame] < 0:
        return np.array([np.inf, 0.0, 0.0], np.float32)
    return np.array([truth["lead_gap"][frame], truth["lead_speed"][frame], truth["lead_accel"][frame]], np.float32)


def situation(sample: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None, frame: int, dt: float) -> int:
    """The ``situation`` bits of one sample (the fields of plop_deploy.data.build's samples)."""
    bits = motion_tags(sample["ego_past"], sample["ego_future"], sample["ego_future_mask"], dt)
    if truth is not None:
        return bits | truth_tags(truth, frame, dt)
    return bits | track_lead_tags(sample["ego_past"], sample["nbr_past"], sample["nbr_mask"], sample["nbr_future"],
                                  sample["nbr_future_mask"], dt)
