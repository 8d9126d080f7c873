"""Physical plausibility of the ego pose stream: a car cannot teleport, flip or out-brake gravity.

The world pose comes from localisation, which can jump (a relocalisation, a map switch, a bad
GNSS fix, a sign error). A jump makes every past frame re-expressed in the current ego frame
wrong, and the prediction with it, while every value stays finite. :class:`PoseMonitor` checks
each new pose against the previous ones and the limits of a road vehicle (:class:`PoseLimits`):
the speed implied by the position step, the acceleration implied by two consecutive steps, and
the yaw rate implied by the heading step.

Policy (applied by :class:`plop_runtime.stream.InputBuilder`): a frame whose pose step is
implausible is accepted as the first frame of a new history: everything before it is forgotten
(so no stale frame is re-expressed through the jump), the tick's health report raises
``pose_glitch`` (degraded) and the following ticks are ``warmup`` until the history refills.
This is right whether the new pose or the old ones were wrong: either way the two cannot be
combined. A step over a gap longer than the history windows is still checked (distance / time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class PoseLimits:
    """Bounds of a road vehicle's motion, with margins over what any car can do.

    max_speed m/s (70 = 252 km/h). max_accel m/s^2 (40: four times a hard brake, so that
    localisation jitter of a few cm per tick does not trip it; a 0.5 m jump at 10 Hz does).
    max_yaw_rate rad/s (2.5: a car at full lock and walking pace turns at under 1 rad/s; a
    heading flip of 180 degrees in one 10 Hz tick is 31 rad/s).
    """

    max_speed: float = 70.0
    max_accel: float = 40.0
    max_yaw_rate: float = 2.5

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_accel", "max_yaw_rate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
                raise InputError(f"PoseLimits.{name} must be a finite number > 0, got {value!r}")


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


class PoseMonitor:
    """Checks each pose step against :class:`PoseLimits`; keeps the last pose and velocity.

    ``check`` has no side effect (a frame refused later leaves the monitor as it was);
    ``accept`` records the pose once the frame is taken; ``reset`` forgets everything.
    """

    def __init__(self, limits: PoseLimits, dt: float) -> None:
        self.limits = limits
        self.dt = float(dt)
        self.reset()

    def reset(self) -> None:
        self._pose: np.ndarray | None = None
        self._time: float | None = None
        self._velocity: np.ndarray | None = None  # (2,) m/s, world frame, of the last step
        self._base: str | None = None  # time base of the last step (see check)

    def _step(self, pose: np.ndarray, time: float, elapsed: float | None) -> tuple[float, np.ndarray, float, bool] | None:
        """(elapsed, velocity, yaw rate, short) of the step to ``pose``; None for the first pose."""
        if self._pose is None or self._time is None:
            return None
        elapsed = time - self._time if elapsed is None else elapsed
        # Frames closer than half a tick are judged as half a tick apart (speed and yaw rate err on the
        # lenient side), and such a short step is too short to measure an acceleration on: a jittering
        # clock or a fast stream would fake one.
        short = elapsed < 0.5 * self.dt
        elapsed = max(elapsed, 0.5 * self.dt)
        velocity = (pose[:2] - self._pose[:2]) / elapsed
        yaw_rate = abs(wrap_angle(float(pose[2] - self._pose[2]))) / elapsed
        return elapsed, velocity, yaw_rate, short

    def check(self, pose: np.ndarray, time: float, elapsed: float | None = None, base: str = "raw") -> str | None:
        """Why the step to ``pose`` at ``time`` is implausible, or None when it is plausible.

        elapsed: the step's duration, s (default the timestamp difference); the stream builder
        gives whole ticks for a step between two frames snapped to the grid, so that a jittering
        clock does not fake accelerations. base: what ``elapsed`` was measured in ("grid" or
        "raw"); the acceleration is judged only between two steps measured the same way.
        """
        step = self._step(pose, time, elapsed)
        if step is None:
            return None
        elapsed, velocity, yaw_rate, short = step
        lim = self.limits
        speed = float(np.hypot(*velocity))
        if speed > lim.max_speed:
            return (f"ego pose moved {speed * elapsed:.3g} m in {elapsed:.3g} s ({speed:.3g} m/s > max_speed "
                    f"{lim.max_speed:g})")
        if yaw_rate > lim.max_yaw_rate:
            return (f"ego heading turned {math.degrees(yaw_rate * elapsed):.3g} deg in {elapsed:.3g} s "
                    f"({yaw_rate:.3g} rad/s > max_yaw_rate {lim.max_yaw_rate:g})")
        if self._velocity is not None and not short and elapsed <= 2.5 * self.dt and base == self._base:
            accel = float(np.hypot(*(velocity - self._velocity))) / elapsed
            if accel > lim.max_accel:
                return (f"ego velocity changed by {accel * elapsed:.3g} m/s in {elapsed:.3g} s ({accel:.3g} m/s^2 > "
                        f"max_accel {lim.max_accel:g})")
        return None

    def accept(self, pose: np.ndarray, time: float, glitch: bool, elapsed: float | None = None,
               base: str = "raw") -> None:
        """Record ``pose`` as the newest; after a glitch it starts a new history (no velocity yet).

        A short step (under half a tick) keeps the velocity of the step before it for the next
        acceleration check."""
        step = None if glitch else self._step(pose, time, elapsed)
        if step is None or not step[3]:
            self._velocity = None if step is None or step[0] > 2.5 * self.dt else step[1]
            self._base = base
        self._pose = np.array(pose, np.float64)
        self._time = float(time)
