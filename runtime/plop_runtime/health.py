"""The health report attached to every prediction: what was degraded, and how long it took.

Every flag has a severity, and ``HealthReport.ok`` means "safe to use as it is":

- ``info``: normal operation worth knowing, never makes ``ok`` false (the N nearest vehicles
  kept out of more, a new track with a short history, ground points removed).
- ``degraded``: the prediction was made on less than the model expects (a lost camera frame,
  missing history, a reset history after an ego-pose glitch, warm-up) or arrived late; it is
  finite and usable with care, ``ok`` is false.
- ``invalid``: the engine's ego output failed the output checks (non-finite, sigma <= 0, pi not
  a distribution); ``usable`` is false and the ego trajectories must not be used.

:data:`FLAGS` is the table of every flag, its severity and what it means; the README lists it.
``counters`` holds the numbers behind the flags; timings are wall-clock milliseconds;
``overrun`` is True (a degraded flag) when the tick took longer than ``deadline_ms``.

Frame timing (plop_runtime.tracks): a frame is snapped to the 10 Hz tick after the previous frame's
when within +-60 ms of it, else to its nearest tick (+-50 ms) when that one is free (the tolerance;
``timestamp_jitter`` when the snap exceeds 10 ms); a
stream off the grid (a frame on a tick already taken: faster than 10 Hz, an extra frame) is
resampled onto the grid from the true timestamps (``frames_resampled``, info); frames closer than
10 ms are refused (FrameRateError).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

INFO, DEGRADED, INVALID = "info", "degraded", "invalid"

# name -> (severity, meaning). The input flags are the fields of plop_runtime.stream.Degradations.
FLAGS: dict[str, tuple[str, str]] = {
    "points_ground": (INFO, "lidar points below config.lidar_ground_z were removed (normal)"),
    "points_out_of_range": (INFO, "lidar points outside the BEV capture area were removed (normal)"),
    "points_non_finite": (DEGRADED, "more than NON_FINITE_POINTS_DEGRADED of the sweep's points were NaN/Inf "
                                    "and dropped (below that fraction: info)"),
    "empty_sweep": (DEGRADED, "no lidar point was kept this tick: the newest BEV frame is empty"),
    "detections_invalid": (DEGRADED, "detections with a non-finite or non-positive box were dropped"),
    "duplicate_track_ids": (DEGRADED, "a track id appeared twice in one frame; later copies were dropped"),
    "neighbours_dropped": (INFO, "more vehicles than config.max_neighbours: the N nearest were kept (by design)"),
    "nbr_history_gaps": (INFO, "neighbour past steps were filled per config.gap_fill (new or briefly occluded tracks)"),
    "missing_frames": (DEGRADED, "BEV slots of the last F ticks had no frame (lost frames)"),
    "ego_history_gaps": (DEGRADED, "ego past steps were filled per config.gap_fill (lost frames)"),
    "image_missing": (DEGRADED, "no camera frame this tick: the last one was reused (black if none yet)"),
    "warmup": (DEGRADED, "fewer than config.bev_frames frames since the start, a reset or a pose glitch"),
    "pose_glitch": (DEGRADED, "the ego pose step implied an impossible speed, acceleration or yaw rate: the "
                              "history was reset and this frame starts a new one"),
    "timestamp_jitter": (DEGRADED, "frames of the last 2 s had timestamps off the 10 Hz grid by more than 10 ms "
                                   "(tracks.JITTER_FLAG) and up to the tolerance (60 ms from the next tick, 50 ms from the "
                                   "nearest: tracks.NEXT_TICK_TOLERANCE, SNAP_TOLERANCE): they were snapped to it; "
                                   "or, resampled, the frame intervals were irregular by more than 10 ms"),
    "frames_resampled": (INFO, "the stream is off the 10 Hz grid (a frame on a tick already taken: faster than 10 "
                               "Hz, or an extra frame): the last 2 s were resampled onto the grid ending at this "
                               "frame (poses and tracks interpolated, each BEV slot the nearest sweep within 50 ms); "
                               "the counter is the number of steps interpolated"),
    "overrun": (DEGRADED, "the tick took longer than deadline_ms"),
    "nbr_output_invalid": (DEGRADED, "neighbours whose engine outputs failed the output checks were dropped from "
                                     "Prediction.neighbours"),
    "ego_output_invalid": (INVALID, "the engine's ego outputs failed the output checks: do not use the ego trajectories"),
}

NON_FINITE_POINTS_DEGRADED = 0.05  # fraction of a sweep; some lidars report every missing return as NaN


class _Degradations(Protocol):
    def as_dict(self) -> dict[str, int | bool]: ...


def classify(counters: dict[str, Any]) -> dict[str, str]:
    """Flag name -> severity for every flag raised by these input counters (Degradations.as_dict())."""
    out: dict[str, str] = {}
    for name, value in counters.items():
        if name not in FLAGS or not value:
            continue
        severity = FLAGS[name][0]
        if name == "points_non_finite":
            total = counters.get("points_in") or 0
            severity = DEGRADED if total == 0 or value > NON_FINITE_POINTS_DEGRADED * total else INFO
        out[name] = severity
    return out


@dataclass(frozen=True)
class HealthReport:
    """What this tick degraded and how long it took (milliseconds).

    degraded: names of the degraded flags raised (overrun aside: see ``overrun``); info: names of
    the informational flags; invalid: names of the invalid flags; output_problems: what the
    output checks found, one line each (empty when the outputs passed).
    """

    degraded: tuple[str, ...] = ()
    counters: dict[str, Any] = field(default_factory=dict)
    preprocess_ms: float = 0.0
    engine_ms: float = 0.0
    postprocess_ms: float = 0.0
    total_ms: float = 0.0
    deadline_ms: float = 100.0
    overrun: bool = False
    info: tuple[str, ...] = ()
    invalid: tuple[str, ...] = ()
    output_problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Safe to use as it is: no degraded or invalid flag and the deadline was met."""
        return not self.degraded and not self.invalid and not self.overrun

    @property
    def usable(self) -> bool:
        """The ego trajectories passed the output checks (they may still be degraded: see ``ok``)."""
        return not self.invalid

    @property
    def flags(self) -> dict[str, str]:
        """Every flag raised this tick -> its severity."""
        out = {n: INFO for n in self.info}
        out.update({n: DEGRADED for n in self.degraded})
        if self.overrun:
            out["overrun"] = DEGRADED
        out.update({n: INVALID for n in self.invalid})
        return out

    @classmethod
    def build(cls, degradations: _Degradations | None, preprocess_ms: float, engine_ms: float,
              postprocess_ms: float, total_ms: float, deadline_ms: float, output_flags: dict[str, int] | None = None,
              output_problems: tuple[str, ...] | list[str] = ()) -> "HealthReport":
        """From the preprocessing's Degradations and the output checks' flags (name -> count)."""
        counters: dict[str, Any] = dict(degradations.as_dict()) if degradations is not None else {}
        raised = classify(counters)
        for name, count in (output_flags or {}).items():
            if name not in FLAGS:
                raise KeyError(f"unknown health flag {name!r}")
            counters[name] = count
            if count:
                raised[name] = FLAGS[name][0]
        pick = lambda sev: tuple(n for n in FLAGS if raised.get(n) == sev)  # noqa: E731 (FLAGS order)
        return cls(degraded=pick(DEGRADED), counters=counters, preprocess_ms=float(preprocess_ms),
                   engine_ms=float(engine_ms), postprocess_ms=float(postprocess_ms), total_ms=float(total_ms),
                   deadline_ms=float(deadline_ms), overrun=bool(total_ms > deadline_ms), info=pick(INFO),
                   invalid=pick(INVALID), output_problems=tuple(output_problems))

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "usable": self.usable, "degraded": list(self.degraded), "info": list(self.info),
                "invalid": list(self.invalid), "output_problems": list(self.output_problems),
                "counters": dict(self.counters),
                "preprocess_ms": round(self.preprocess_ms, 3), "engine_ms": round(self.engine_ms, 3),
                "postprocess_ms": round(self.postprocess_ms, 3), "total_ms": round(self.total_ms, 3),
                "deadline_ms": self.deadline_ms, "overrun": self.overrun}
