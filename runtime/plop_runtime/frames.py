"""Raw sensor-side inputs: what a car records each tick (one :class:`Frame`).

Vehicle software reuses its arrays from tick to tick. The runtime therefore never keeps a
reference to a caller's array: :func:`checked_frame` validates every field of a frame and returns
a copy whose arrays belong to the runtime (the streaming builder calls it on every frame), so a
pose or detection array updated in place after ``step()`` cannot rewrite the history.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from .config import AGENT_CLASSES, AGENT_STATES
from .errors import CommandError, InputError

def _numeric(value: object, what: str, integer: bool = False) -> np.ndarray:
    """``value`` as an array of a numeric dtype; InputError for strings, objects, booleans."""
    if value is None:
        raise InputError(f"{what} is None; expected a numeric array")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} is not an array of numbers ({exc})") from None
    if arr.dtype.kind not in ("iu" if integer else "iuf"):
        if integer and arr.dtype.kind == "f":
            finite = np.isfinite(arr)
            if not finite.all():
                raise InputError(f"{what} must be integer codes, got non-finite values {arr[~finite][:5].tolist()}")
            if (arr != np.round(arr)).any():
                raise InputError(f"{what} must be integer codes, got fractional values "
                                 f"{arr[arr != np.round(arr)][:5].tolist()}")
            return arr.astype(np.int64)
        kind = {"U": "strings", "S": "bytes", "O": "Python objects", "b": "booleans"}.get(arr.dtype.kind, str(arr.dtype))
        raise InputError(f"{what} must be {'integers' if integer else 'numbers'}, got {kind} ({arr.dtype})")
    return arr


def check_detections(track_id: object, cls: object, state: object, box: object,
                     what: str = "detections") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated private copies (int64, int64, int64, float64) of a detection set's arrays."""
    ids = _numeric(track_id, f"{what}.track_id", integer=True)
    if ids.ndim != 1:
        raise InputError(f"{what}.track_id must be 1-D, got shape {ids.shape}")
    m = ids.shape[0]
    codes = []
    for name, value, table in (("cls", cls, AGENT_CLASSES), ("state", state, AGENT_STATES)):
        arr = _numeric(value, f"{what}.{name}", integer=True)
        if arr.shape != (m,):
            raise InputError(f"{what}.{name} must have shape ({m},), got {arr.shape}")
        if m and (arr.min() < 0 or arr.max() >= len(table)):
            raise InputError(f"{what}.{name} must be in 0..{len(table) - 1} {table}, got {np.unique(arr).tolist()}")
        codes.append(np.array(arr, np.int64))
    b = _numeric(box, f"{what}.box")
    if b.shape != (m, 5):
        raise InputError(f"{what}.box must have shape ({m}, 5) [x, y, yaw, length, width], got {b.shape}")
    return np.array(ids, np.int64), codes[0], codes[1], np.array(b, np.float64)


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
        # Checked here for an early error, and again (with copies) by checked_frame at every push:
        # the caller may change the arrays after construction.
        check_detections(self.track_id, self.cls, self.state, self.box)

    def checked_copy(self) -> "Detections":
        """A validated copy whose arrays belong to the runtime (int64 ids and codes, float64 boxes)."""
        copy = object.__new__(Detections)  # the arrays were just validated: skip __post_init__'s second check
        for name, value in zip(("track_id", "cls", "state", "box"),
                               check_detections(self.track_id, self.cls, self.state, self.box)):
            object.__setattr__(copy, name, value)
        return copy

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


def checked_frame(frame: object, commands: tuple[str, ...] | None = None) -> Frame:
    """Validate every field of ``frame`` and return a copy holding the runtime's own arrays.

    timestamp: a real number (not a string or bool) that is finite as a float64.
    ego_pose: 3 finite numbers. lidar: a numeric (M, 3) or (M, 4) array (values are checked,
    and non-finite points dropped and counted, by the BEV stage). detections: a
    :class:`Detections` (not None) with integer ids and codes. image: None or an array (checked
    by the image stage). command: a string, one of ``commands`` when given.
    Raises InputError (CommandError for the command) naming the field.
    """
    if not isinstance(frame, Frame):
        raise InputError(f"frame must be a plop_runtime.Frame, got {type(frame).__name__}; build one per tick "
                         f"(see plop_runtime.frames.Frame)")
    t = frame.timestamp
    if isinstance(t, bool) or not isinstance(t, numbers.Real):
        raise InputError(f"frame.timestamp must be finite seconds (a number), got {type(t).__name__} {t!r}")
    try:
        t = float(t)
    except OverflowError:
        raise InputError(f"frame.timestamp must be finite seconds, got an integer too large for a float "
                         f"({len(str(t))} digits)") from None
    if not math.isfinite(t):
        raise InputError(f"frame.timestamp must be finite seconds, got {t}")
    pose = _numeric(frame.ego_pose, "frame.ego_pose")
    if pose.shape != (3,) or not np.isfinite(pose).all():
        raise InputError(f"frame.ego_pose must be 3 finite values [x, y, yaw] (world, m, rad), got "
                         f"{pose.tolist() if pose.size <= 8 else pose.shape}")
    lidar = np.asarray(frame.lidar) if isinstance(frame.lidar, np.ndarray) else frame.lidar
    kind = np.asarray(lidar).dtype if not isinstance(lidar, np.ndarray) else lidar.dtype
    if kind.kind not in "fiu":
        raise InputError(f"frame.lidar: lidar sweep must be numeric, got dtype {kind}")  # shape: bev.check_sweep
    if not isinstance(frame.detections, Detections):
        raise InputError(f"frame.detections must be a plop_runtime.Detections (Detections.empty() for none), got "
                         f"{type(frame.detections).__name__}")
    detections = frame.detections.checked_copy()
    image = frame.image  # None or checked by image.check_image when resized
    command = frame.command
    if not isinstance(command, str):
        raise CommandError(f"unknown command {command!r} (frame.command is a {type(command).__name__}, not a string); "
                           f"expected one of {list(commands or ())}")
    if commands is not None and command not in commands:
        raise CommandError(f"unknown command {command!r}; expected one of {list(commands)}")
    return Frame(timestamp=t, ego_pose=np.array(pose, np.float64), lidar=lidar, detections=detections, image=image,
                 command=command)
