"""Drive logs on disk: what a car records, readable with numpy and OpenCV only.

Layout of one scene folder ``DATASET/logs/<scene>/``::

    log.json          {"format": "plop-drive-log", "version": 1, "scene": str, "source": str,
                       "hz": 10.0, "num_frames": F, "camera": {...intrinsics...}, "has_seg": bool}
    frames.npz        timestamp (F,) float64 s; ego_pose (F, 3) float64 world [x, y, yaw];
                      command (F,) int8 index into the command names in log.json
    detections.npz    frame (D,) int32; track_id (D,) int64; cls (D,) int8; state (D,) int8;
                      box (D, 5) float32 [x, y, yaw, length, width] in that frame's ego frame
    lidar/000000.npy  (M, 4) float32 x, y, z, intensity in the ego frame, one file per frame
    camera/000000.jpg the camera frame at native resolution (stored as a normal image file)
    seg/000000.png    uint8 class ids over config.SEG_CLASSES, same size as the camera (optional)
    truth.npz         ground truth a simulator knows and a car does not record (optional): one (F,)
                      float64 column per field, e.g. the synthetic generator's ego situation (speed,
                      acceleration, the next stop line and light on its route, its leader); read by
                      the evaluation's situation strata (plop_deploy.data.situations), never by the model
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .config import COMMANDS
from .errors import DataError, DataFileError
from .files import open_regular, read_regular
from .frames import Detections, Frame

LOG_FORMAT = "plop-drive-log"
LOG_VERSION = 1
MAX_META_BYTES = 16 * 1024 * 1024  # log.json


class DriveLogWriter:
    """Writes one scene frame by frame; :meth:`close` writes the tables and log.json."""

    def __init__(self, folder: str | Path, scene: str, source: str, camera: dict[str, Any],
                 hz: float = 10.0, commands: tuple[str, ...] = COMMANDS, jpeg_quality: int = 95) -> None:
        self.folder = Path(folder)
        for sub in ("lidar", "camera", "seg"):
            (self.folder / sub).mkdir(parents=True, exist_ok=True)
        self.scene, self.source, self.camera, self.hz = scene, source, dict(camera), hz
        self.commands = tuple(commands)
        self.jpeg_quality = jpeg_quality
        self._t: list[float] = []
        self._pose: list[np.ndarray] = []
        self._cmd: list[int] = []
        self._det: list[tuple[int, Detections]] = []
        self._has_seg = False
        self._truth: dict[str, list[float]] = {}

    def add(self, frame: Frame, seg: np.ndarray | None = None, truth: dict[str, float] | None = None) -> None:
        """Record one frame; ``truth``: that frame's ground-truth fields (the same fields every frame)."""
        i = len(self._t)
        if truth is not None:
            if i and set(truth) != set(self._truth):
                raise DataError(f"frame {i}: truth fields {sorted(truth)} differ from the log's {sorted(self._truth)}")
            for key, value in truth.items():
                self._truth.setdefault(key, []).append(float(value))
        elif self._truth:
            raise DataError(f"frame {i}: no truth, but earlier frames of this log have it")
        if self._t and frame.timestamp <= self._t[-1]:
            raise DataError(f"frame {i}: timestamp {frame.timestamp} is not after {self._t[-1]}")
        self._t.append(float(frame.timestamp))
        self._pose.append(np.asarray(frame.ego_pose, np.float64).reshape(3))
        self._cmd.append(self.commands.index(frame.command))
        self._det.append((i, frame.detections))
        pts = np.asarray(frame.lidar, np.float32)
        if pts.shape[1] == 3:
            pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
        np.save(self.folder / "lidar" / f"{i:06d}.npy", pts)
        if frame.image is not None:
            bgr = cv2.cvtColor(np.ascontiguousarray(frame.image), cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(self.folder / "camera" / f"{i:06d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if seg is not None:
            cv2.imwrite(str(self.folder / "seg" / f"{i:06d}.png"), np.asarray(seg, np.uint8))
            self._has_seg = True

    def close(self) -> Path:
        np.savez(self.folder / "frames.npz", timestamp=np.asarray(self._t, np.float64),
                 ego_pose=np.asarray(self._pose, np.float64).reshape(-1, 3), command=np.asarray(self._cmd, np.int8))
        frames, ids, cls, state, box = [], [], [], [], []
        for i, det in self._det:
            frames.append(np.full(len(det), i, np.int32))
            ids.append(np.asarray(det.track_id, np.int64))
            cls.append(np.asarray(det.cls, np.int8))
            state.append(np.asarray(det.state, np.int8))
            box.append(np.asarray(det.box, np.float32).reshape(-1, 5))
        np.savez(self.folder / "detections.npz", frame=np.concatenate(frames or [np.zeros(0, np.int32)]),
                 track_id=np.concatenate(ids or [np.zeros(0, np.int64)]), cls=np.concatenate(cls or [np.zeros(0, np.int8)]),
                 state=np.concatenate(state or [np.zeros(0, np.int8)]), box=np.concatenate(box or [np.zeros((0, 5), np.float32)]))
        if self._truth:
            np.savez(self.folder / "truth.npz", **{k: np.asarray(v, np.float64) for k, v in self._truth.items()})
        meta = {"format": LOG_FORMAT, "version": LOG_VERSION, "scene": self.scene, "source": self.source,
                "hz": self.hz, "num_frames": len(self._t), "camera": self.camera, "has_seg": self._has_seg,
                "commands": list(self.commands)}
        (self.folder / "log.json").write_text(json.dumps(meta, indent=2) + "\n")
        return self.folder


@dataclass
class DriveLog:
    """Read access to one scene folder. Frames load lazily; the tables are small and load at once."""

    folder: Path
    meta: dict[str, Any]
    timestamp: np.ndarray  # (F,)
    ego_pose: np.ndarray  # (F, 3)
    command: np.ndarray  # (F,) int
    _det: dict[str, np.ndarray]
    _det_index: np.ndarray  # (F+1,) start offsets into the detection table

    @classmethod
    def open(cls, folder: str | Path) -> "DriveLog":
        """Open a scene folder. Every file is opened without blocking and must be a regular file
        (a FIFO, device or folder in its place is a DataFileError, a DataError)."""
        folder = Path(folder)
        meta_path = folder / "log.json"
        if not meta_path.exists() and not meta_path.is_symlink():
            raise DataError(f"{folder} is not a drive log: log.json is missing")
        try:
            meta = json.loads(read_regular(meta_path, "drive log", DataFileError, DataError, limit=MAX_META_BYTES))
        except (ValueError, RecursionError) as exc:
            raise DataError(f"{meta_path}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise DataError(f"{meta_path}: expected a JSON object, found {type(meta).__name__}")
        if meta.get("format") != LOG_FORMAT:
            raise DataError(f"{meta_path}: format is {meta.get('format')!r}, expected {LOG_FORMAT!r}")
        if int(meta.get("version", 0)) > LOG_VERSION:
            raise DataError(f"{meta_path}: log version {meta['version']} is newer than {LOG_VERSION}; upgrade plop-runtime")
        for name in ("frames.npz", "detections.npz"):
            if not (folder / name).exists() and not (folder / name).is_symlink():
                raise DataError(f"{folder}: {name} is missing (was the log written completely?)")
        with open_regular(folder / "frames.npz", "drive log", DataFileError, DataError) as raw, np.load(raw) as f:
            ts, pose, cmd = f["timestamp"], f["ego_pose"], f["command"].astype(np.int64)
        with open_regular(folder / "detections.npz", "drive log", DataFileError, DataError) as raw, np.load(raw) as d:
            det = {k: d[k] for k in ("frame", "track_id", "cls", "state", "box")}
        n = len(ts)
        if n != int(meta["num_frames"]) or pose.shape != (n, 3) or cmd.shape != (n,):
            raise DataError(f"{folder}: frame tables disagree with log.json num_frames={meta['num_frames']}")
        order = np.argsort(det["frame"], kind="stable")
        det = {k: v[order] for k, v in det.items()}
        index = np.searchsorted(det["frame"], np.arange(n + 1))
        return cls(folder, meta, ts, pose, cmd, det, index)

    @property
    def scene(self) -> str:
        return str(self.meta["scene"])

    @property
    def num_frames(self) -> int:
        return len(self.timestamp)

    @property
    def commands(self) -> tuple[str, ...]:
        return tuple(self.meta.get("commands", COMMANDS))

    def truth(self) -> dict[str, np.ndarray] | None:
        """The log's ground-truth columns (each (F,) float64), or None when it has none (a real car's log)."""
        path = self.folder / "truth.npz"
        if not path.is_file():
            return None
        with np.load(path) as t:
            table = {k: t[k] for k in t.files}
        bad = [k for k, v in table.items() if v.shape != (self.num_frames,)]
        if bad:
            raise DataError(f"{path}: columns {bad} do not have one value per frame ({self.num_frames})")
        return table

    def detections(self, i: int) -> Detections:
        a, b = self._det_index[i], self._det_index[i + 1]
        d = self._det
        return Detections(d["track_id"][a:b].astype(np.int64), d["cls"][a:b].astype(np.int64),
                          d["state"][a:b].astype(np.int64), d["box"][a:b].astype(np.float64))

    def lidar(self, i: int) -> np.ndarray:
        path = self.folder / "lidar" / f"{i:06d}.npy"
        if not path.exists() and not path.is_symlink():
            raise DataError(f"{self.folder}: lidar sweep {path.name} is missing")
        with open_regular(path, "lidar sweep", DataFileError, DataError) as f:
            try:
                return np.load(f)
            except (ValueError, OSError, EOFError) as exc:
                raise DataError(f"{path}: not a readable .npy sweep ({exc})") from None

    def _picture(self, path: Path, flags: int) -> np.ndarray | None:
        """An image file decoded by OpenCV from bytes read through open_regular (None when absent)."""
        if not path.exists() and not path.is_symlink():
            return None
        data = read_regular(path, "drive log image", DataFileError, DataError)
        picture = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if picture is None:
            raise DataError(f"{path}: not a readable image")
        return picture

    def image(self, i: int) -> np.ndarray | None:
        """RGB uint8 (H, W, 3), or None if the camera frame was not recorded."""
        bgr = self._picture(self.folder / "camera" / f"{i:06d}.jpg", cv2.IMREAD_COLOR)
        return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def seg(self, i: int) -> np.ndarray | None:
        return self._picture(self.folder / "seg" / f"{i:06d}.png", cv2.IMREAD_UNCHANGED)

    def frame(self, i: int, with_image: bool = True) -> Frame:
        if not 0 <= i < self.num_frames:
            raise DataError(f"{self.folder}: frame {i} out of range 0..{self.num_frames - 1}")
        return Frame(timestamp=float(self.timestamp[i]), ego_pose=self.ego_pose[i].copy(), lidar=self.lidar(i),
                     detections=self.detections(i), image=self.image(i) if with_image else None,
                     command=self.commands[int(self.command[i])])

    def frames(self, start: int = 0, stop: int | None = None, with_image: bool = True) -> Iterator[Frame]:
        for i in range(start, self.num_frames if stop is None else stop):
            yield self.frame(i, with_image=with_image)


def list_logs(dataset: str | Path) -> list[Path]:
    """Scene folders under DATASET/logs, sorted by name."""
    root = Path(dataset) / "logs"
    if not root.is_dir():
        raise DataError(f"{dataset}: no logs/ folder; create one with `plop-data synth --out {dataset}`")
    return sorted(p for p in root.iterdir() if (p / "log.json").is_file())
