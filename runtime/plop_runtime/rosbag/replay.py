"""A bag through a bundle into an MCAP: what ``plop-predict BUNDLE --bag BAG --out OUT.mcap`` runs."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import PlopError
from .errors import BagError, BagMessageError
from .reader import BagReader, bag_name
from .topics import BagTopics
from .writer import PredictionBagWriter


def replay_bag(predictor: Any, bag: str | Path, out: str | Path, topics: BagTopics | None = None) -> dict[str, Any]:
    """Replay ``bag`` through ``predictor`` (a :class:`plop_runtime.Predictor`, reset first) frame by frame
    with :meth:`Predictor.step`, and write ``out`` (:mod:`plop_runtime.rosbag.writer`). Returns a summary:
    bag, out, scene, frames predicted, the reader's report, seconds, bytes written.

    A bag without a single usable sweep is a BagError; a frame the runtime refuses is a BagMessageError
    naming the sweep. Either way nothing is written.
    """
    started = time.perf_counter()
    topics = topics or BagTopics()
    bag, out = Path(bag), Path(out)
    cfg = predictor.config
    predictor.reset()
    with BagReader(bag, topics, cfg.commands) as reader:
        reader.scan()
        bundle = predictor.bundle
        info = {"scene": reader.scene, "bag": bag.name, "drive_info": reader.drive_info, "engine": predictor.engine,
                "bundle": {"sha256": bundle.sha256, "variant": bundle.variant, "precision": bundle.precision,
                           "config": cfg.name}, "frames_from": topics.lidar}
        with PredictionBagWriter(out, topics, info, horizon_s=round(cfg.horizon * cfg.dt, 9), dt=cfg.dt) as writer:
            writer.add_inputs(reader.all_connections)
            for item in reader.frames(on_message=writer.copy):
                try:
                    prediction = predictor.step(item.frame)
                except PlopError as exc:
                    raise BagMessageError(f"{topics.lidar} message {item.sweep}: the runtime refused the frame at "
                                          f"{item.stamp_ns} ns ({type(exc).__name__}: {exc})", topic=topics.lidar,
                                          index=item.sweep, msgtype="sensor_msgs/msg/PointCloud2") from exc
                writer.write(item, prediction)
            if writer.written == 0:
                report = reader.report
                raise BagError(f"bag {bag}: none of its {report['sweeps']} sweeps on {topics.lidar} could be predicted "
                               f"({report['sweeps_without_pose']} had no ego pose on {topics.pose} within "
                               f"{topics.max_pose_gap_s} s); check the pose topic and frames.map / frames.base")
            writer.finish(reader.report)
    return {"bag": str(bag), "out": str(out), "scene": reader.scene, "frames": writer.written, "report": reader.report,
            "seconds": round(time.perf_counter() - started, 3), "bytes": out.stat().st_size}


def output_paths(bags: list[Path], out: str | Path) -> list[Path]:
    """Where each bag's predictions go: ``out`` itself for one bag, ``out/<name>.predictions.mcap`` for several."""
    out = Path(out)
    if len(bags) == 1:
        return [out]
    names = [bag_name(b) for b in bags]
    if len(set(names)) != len(names):
        raise BagError(f"two bags share a name ({sorted(names)}); the outputs out/<name>.predictions.mcap would collide")
    return [out / f"{n}.predictions.mcap" for n in names]
