"""Frame sources for replay and benchmarks: recorded drive logs, or a procedural drive.

``plop-bench`` and the vehicle example feed real frames (``--data DIR``: drive logs written by the
synthetic generator or the nuScenes reader). Where no dataset is at hand (a fresh vehicle computer)
:func:`procedural_drive` makes a plausible stream with realistic sizes (a 32-beam-like sweep of tens
of thousands of points on vehicles and walls, moving tracked vehicles, a camera frame) so that the
preprocessing cost measured is the real one; it is not meant to be predicted well.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from ..frames import Detections, Frame
from ..logs import DriveLog, list_logs
from ..samples import read_json


def load_frames(dataset: str | Path, count: int = 200, split: str | None = "test") -> list[Frame]:
    """Up to ``count`` consecutive frames from the dataset's first log of ``split`` (all logs if unknown), in memory."""
    logs = list_logs(dataset)
    if not logs:
        raise DataError(f"{dataset}: logs/ holds no drive log")
    meta_path = Path(dataset) / "dataset.json"
    if split and (meta_path.exists() or meta_path.is_symlink()):
        meta = read_json(meta_path, "dataset.json")
        scenes = meta.get("splits", {}).get(split) if isinstance(meta, dict) else None
        if scenes:
            chosen = [p for p in logs if p.name in set(scenes)]
            logs = chosen or logs
    frames: list[Frame] = []
    for folder in logs:
        log = DriveLog.open(folder)
        frames.extend(log.frames(0, min(log.num_frames, count - len(frames))))
        if len(frames) >= count:
            break
        break  # one continuous scene: a jump between scenes would look like teleporting
    return frames


def procedural_drive(count: int = 200, *, seed: int = 0, points: int = 30000, vehicles: int = 12,
                     image_size: tuple[int, int] = (900, 1600), dt: float = 0.1) -> list[Frame]:
    """A straight two-way road with ``vehicles`` tracked cars, walls, and an ego at 10 m/s."""
    rng = np.random.default_rng(seed)
    lanes = np.where(rng.random(vehicles) < 0.5, -1.75, 1.75)
    start = rng.uniform(-50, 80, vehicles)
    speed = np.where(lanes < 0, rng.uniform(6, 14, vehicles), -rng.uniform(6, 14, vehicles))
    cls = rng.integers(0, 3, vehicles)
    size = np.array([[2.0, 0.8], [4.5, 1.9], [9.0, 2.5]])[cls]
    h, w = image_size
    sky = np.linspace(200, 90, h // 2, dtype=np.float32)[:, None, None] * np.ones((1, w, 3), np.float32)
    road = np.full((h - h // 2, w, 3), 70, np.float32)
    base = np.concatenate([sky, road]).astype(np.uint8)
    frames = []
    for i in range(count):
        t = i * dt
        ego_x = 10.0 * t
        vx = start + speed * t  # world x of each vehicle
        box = np.stack([vx - ego_x, lanes, np.where(speed > 0, 0.0, np.pi), size[:, 0], size[:, 1]], 1)
        # Points on the vehicles' sides facing the ego, on two walls, a few in the air.
        per = points // (vehicles + 4)
        pts = [np.stack([box[j, 0] + rng.uniform(-box[j, 3] / 2, box[j, 3] / 2, per),
                         box[j, 1] - np.sign(box[j, 1]) * box[j, 4] / 2 + rng.normal(0, 0.02, per),
                         rng.uniform(0.3, 1.5, per)], 1) for j in range(vehicles)]
        for side in (-9.0, 9.0):
            pts.append(np.stack([rng.uniform(-70, 70, 2 * per), side + rng.normal(0, 0.03, 2 * per),
                                 rng.uniform(0.3, 3.0, 2 * per)], 1))
        sweep = np.concatenate(pts).astype(np.float32)
        sweep = np.concatenate([sweep, rng.random((len(sweep), 1), dtype=np.float32)], 1)
        img = base.copy()
        img[h // 2:, (i * 7) % w] = 255
        det = Detections(np.arange(vehicles, dtype=np.int64), cls.astype(np.int64),
                         np.full(vehicles, 2, np.int64), box)
        frames.append(Frame(timestamp=t, ego_pose=np.array([ego_x, 0.0, 0.0]), lidar=sweep, detections=det,
                            image=img, command="follow"))
    return frames
