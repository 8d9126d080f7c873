"""Raw sensor-side inputs: what a car records each tick (one :class:`Frame`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import AGENT_CLASSES, AGENT_STATES
from .errors import InputError


@dataclass(frozen=True)
class Detections:
    """Tracked objects seen at one frame, in that frame's ego frame.

    track_id: (M,) int64, stable across frames. cls: (M,) int64 index into AGENT_CLASSES
    (two_wheeler, car, truck); other classes are not given to the model. state: (M,) int64 index
    into AGENT_STATES (parked, stopped, dynamic). box: (M, 5) float64 [x, y, yaw, length, width]
    in metres / radians.
    """

    track_id: np.ndarray
    cls: np.ndarray
    state: np.ndarray
    box: np.ndarray

    @staticmethod
    def empty() -> "Detections":
        return Detections(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 5)))

    def __post_init__(self) -> None:
        m = np.shape(self.track_id)[0] if np.ndim(self.track_id) == 1 else -1
        if m < 0:
            raise InputError(f"detections.track_id must be 1-D, got shape {np.shape(self.track_id)}")
        for name in ("cls", "state"):
            if np.shape(getattr(self, name)) != (m,):
                raise InputError(f"detections.{name} must have shape ({m},), got {np.shape(getattr(self, name))}")
        if np.shape(self.box) != (m, 5):
            raise InputError(f"detections.box must have shape ({m}, 5) [x, y, yaw, length, width], got {np.shape(self.box)}")
        if m:
            cls = np.asarray(self.cls)
            state = np.asarray(self.state)
            if cls.min() < 0 or cls.max() >= len(AGENT_CLASSES):
                raise InputError(f"detections.cls must be in 0..{len(AGENT_CLASSES) - 1} {AGENT_CLASSES}, got {np.unique(cls).tolist()}")
            if state.min() < 0 or state.max() >= len(AGENT_STATES):
                raise InputError(f"detections.state must be in 0..{len(AGENT_STATES) - 1} {AGENT_STATES}, got {np.unique(state).tolist()}")

    def __len__(self) -> int:
        return int(np.shape(self.track_id)[0])

    def select(self, index: np.ndarray) -> "Detections":
        return Detections(np.asarray(self.track_id)[index], np.asarray(self.cls)[index],
                          np.asarray(self.state)[index], np.asarray(self.box)[index])


@dataclass(frozen=True)
class Frame:
    """One 10 Hz tick of raw data.

    timestamp: seconds (float). ego_pose: (3,) world [x, y, yaw]. image: uint8 (H, W, 3) in the
    colour order the predictor is told (RGB by default), any size, or None when the camera frame
    was lost. lidar: (M, 3) or (M, 4) float points in the ego frame (x, y, z[, intensity]).
    detections: :class:`Detections`. command: one of config.commands.
    """

    timestamp: float
    ego_pose: np.ndarray
    lidar: np.ndarray
    detections: Detections = field(default_factory=Detections.empty)
    image: np.ndarray | None = None
    command: str = "follow"
