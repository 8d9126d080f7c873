"""Predictions into one MCAP file beside the bag's own topics: :class:`PredictionBagWriter`.

What the file holds (topic names from :class:`BagTopics`, defaults shown), all in ``frames.map``
and stamped with the sweep's header stamp (its log time too):

- every topic of the input bag, copied message for message with its definition, so Foxglove or
  RViz show the sensors and the predictions from one file;
- ``/plop/prediction/objects`` ``autoware_perception_msgs/PredictedObjects``: one ``PredictedObject``
  per neighbour the model predicted (its tracked ``object_id``, classification, existence
  probability and shape repeated; ``initial_*_with_covariance`` from the top mode's polynomial at
  t = 0, covariances zero: not estimated), one ``PredictedPath`` per mode, ranked, its pi as
  ``confidence``, poses at t = 0, step, .. 4 s sampled from the mode's polynomial (position and the
  tangent's heading, exact), ``time_step`` = step;
- ``/plop/prediction/ego``: the same for the ego vehicle alone (object_id the nil UUID, label CAR).
  The ego is kept out of the objects list so a planner that avoids predicted objects does not
  avoid itself;
- ``/plop/prediction/markers`` ``visualization_msgs/MarkerArray``: a DELETEALL, then a LINE_STRIP
  per agent and mode, width 0.05 + 0.95 pi m (namespace ``plop/ego`` or ``plop/<track id>``, id =
  rank), for viewers without Autoware's types;
- ``/plop/prediction/health`` ``diagnostic_msgs/DiagnosticArray``: the tick's health report (level
  OK / WARN degraded / ERROR unusable, the flags as message, every counter and timing as a value);
- ``/plop/prediction/info`` ``std_msgs/String``: JSON, once at the first stamp (format, bundle,
  engine, scene, topics) and once at the last (what the reading skipped: BagReader.report);
- ``/tf`` map -> base frame at every prediction when the input has no ``/tf`` of its own, so the
  vehicle-frame sensors can be placed in the map.

The file is written to a hidden folder beside ``out`` and moved into place (one rename) only when
complete: an error anywhere leaves no file behind (and an older ``out`` untouched).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from .. import poly
from ..config import AGENT_CLASSES
from ..geometry import ego_to_world
from . import cdr, msgs
from .decode import uuid_of_track
from .errors import BagError
from .reader import BagFrame
from .topics import BagTopics

INFO_FORMAT = "plop-bag-predictions"
INFO_VERSION = 1
NIL_UUID = bytes(16)  # the ego's object_id
EGO_LABEL = 1  # CAR
MARKER_WIDTH = (0.05, 0.95)  # m: a mode's line is 0.05 + 0.95 pi wide
COLOURS = {"ego": (0.1, 0.55, 1.0), "nbr": (1.0, 0.55, 0.1)}  # RGB of the mode lines
LEVELS = {"ok": 0, "warn": 1, "error": 2}  # diagnostic_msgs/DiagnosticStatus levels


def path_times(horizon_s: float, step: float) -> np.ndarray:
    """The PredictedPath sample times t = 0, step, ... up to ``horizon_s`` inclusive, (n,) s."""
    n = int(round(horizon_s / step)) + 1
    return step * np.arange(n, dtype=np.float64)


def _headings(vx: np.ndarray, vy: np.ndarray, start: np.ndarray | float) -> np.ndarray:
    """atan2(vy, vx) (..., n); where the speed is below 1 mm/s, the last heading before it (``start``, broadcast
    over the leading axes, before the first moving step)."""
    heading = np.arctan2(vy, vx)
    moving = np.hypot(vx, vy) > 1e-3
    n = heading.shape[-1]
    last = np.maximum.accumulate(np.where(moving, np.arange(n), -1), axis=-1)  # (..., n) last moving step so far
    held = np.take_along_axis(heading, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, held, np.broadcast_to(start, heading.shape))


class PredictionBagWriter:
    """Writes the MCAP the module docstring describes. Use as a context manager: the file is committed
    when the block ends without an error and removed otherwise::

        with PredictionBagWriter(out, topics, info, horizon_s=4.0, dt=0.1) as writer:
            writer.add_inputs(reader.all_connections)
            for item in reader.frames(on_message=writer.copy):
                writer.write(item, predictor.step(item.frame))
            writer.finish(reader.report)
    """

    def __init__(self, out: str | Path, topics: BagTopics, info: dict[str, Any], *, horizon_s: float, dt: float) -> None:
        msgs.require_rosbags()
        self.out = Path(out)
        if self.out.is_dir():
            raise BagError(f"{self.out} is a folder; give the MCAP file to write (e.g. {self.out}/predictions.mcap)")
        self.topics = topics
        self.m = msgs.messages()
        self.step = float(topics.path_step_s or dt)
        self.times = path_times(horizon_s, self.step)
        self.info = {"format": INFO_FORMAT, "version": INFO_VERSION, "path_step_s": self.step,
                     "horizon_s": horizon_s, "dt": dt, "ego_object_id": NIL_UUID.hex(), **info,
                     "topics": topics.to_dict()}
        self._tmp: Path | None = None
        self._writer: Any = None
        self._inputs: dict[int, Any] = {}
        self._skipped: dict[str, str] = {}
        self._last_stamp: int | None = None
        self.written = 0

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> "PredictionBagWriter":
        try:
            self.open()
        except BaseException:
            self.abort()
            raise
        return self

    def __exit__(self, kind: type | None, *exc: object) -> None:
        if kind is None:
            self.commit()
        else:
            self.abort()

    def open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.out.parent / f".{self.out.name}.partial-{os.getpid()}"
        if self._tmp.exists():
            shutil.rmtree(self._tmp)  # a run of this process killed before it cleaned up
        self._tmp.mkdir()
        self._writer = Writer(self._tmp / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        store = self.m.store
        t = self.topics
        own = {t.out_objects: msgs.PREDICTED_OBJECTS, t.out_ego: msgs.PREDICTED_OBJECTS, t.out_markers: msgs.MARKER_ARRAY,
               t.out_health: msgs.DIAGNOSTIC_ARRAY, t.out_info: msgs.STRING}
        self._out = {topic: self._writer.add_connection(topic, kind, typestore=store) for topic, kind in own.items()}
        self._tf = None

    def add_inputs(self, connections: list[Any]) -> None:
        """Copy these input connections (definitions, QoS); the prediction topics of an earlier run are not copied."""
        store = self.m.store
        taken = set(self._out)
        has_tf = False
        for conn in connections:
            if conn.topic in taken:
                self._skipped[conn.topic] = "a prediction topic of this run"
                continue
            msgdef, digest = conn.msgdef.data, conn.digest
            if (not msgdef or not str(digest).startswith("RIHS01_")) and conn.msgtype in store.types:
                msgdef, _ = store.generate_msgdef(conn.msgtype, ros_version=2)
                digest = store.hash_rihs01(conn.msgtype)
            if not msgdef or not str(digest).startswith("RIHS01_"):
                self._skipped[conn.topic] = f"{conn.msgtype}: no message definition in the bag"
                continue
            ext = conn.ext
            try:
                self._inputs[conn.id] = self._writer.add_connection(
                    conn.topic, conn.msgtype, msgdef=msgdef, rihs01=digest,
                    serialization_format=getattr(ext, "serialization_format", "cdr"),
                    offered_qos_profiles=getattr(ext, "offered_qos_profiles", ()))
            except Exception as exc:  # rosbags refuses a second identical connection
                self._skipped[conn.topic] = f"{type(exc).__name__}: {exc}"
                continue
            has_tf = has_tf or conn.topic == self.topics.out_tf
        if not has_tf:
            self._tf = self._writer.add_connection(self.topics.out_tf, msgs.TF_MESSAGE, typestore=store)

    def copy(self, connection: Any, log_ns: int, raw: bytes) -> None:
        """Write one input message as it was recorded (the reader's ``on_message``)."""
        out = self._inputs.get(connection.id)
        if out is not None:
            self._writer.write(out, log_ns, raw)

    def commit(self) -> Path:
        """Close the MCAP and move it to ``out`` (replacing an older one at once). Not synced to disk: a
        validation output (hundreds of MB a drive, whose fsync cost a tenth of the replay) is rerun after a
        power cut; errors and concurrent readers never see a partial file."""
        self._writer.close()
        os.replace(self._tmp / "bag" / "bag.mcap", self.out)
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None
        return self.out

    def abort(self) -> None:
        """Drop everything written (``out`` is left as it was)."""
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    # -- predictions -----------------------------------------------------------------------------
    def _string(self, topic: str, stamp: int, payload: dict) -> None:
        text = json.dumps(payload, separators=(",", ":"), default=str)
        self._writer.write(self._out[topic], stamp, self.m.serialize(self.m.types[msgs.STRING](data=text)))

    def write(self, item: BagFrame, prediction: Any) -> None:
        """The predictions, markers, health (and ego tf) of one frame, at its stamp."""
        stamp = item.stamp_ns
        t, m = self.topics, self.m
        if self._last_stamp is None:
            self._string(t.out_info, stamp, {"kind": "run", **self.info})
        self._last_stamp = stamp
        records, lines = self._records(item, prediction)
        w = self._writer
        w.write(self._out[t.out_objects], stamp, cdr.predicted_objects(stamp, t.map_frame, records[1:]))
        w.write(self._out[t.out_ego], stamp, cdr.predicted_objects(stamp, t.map_frame, records[:1]))
        w.write(self._out[t.out_markers], stamp, cdr.marker_array(stamp, t.map_frame, lines))
        header = m.header(stamp, t.map_frame)
        w.write(self._out[t.out_health], stamp, m.serialize(self._health(header, prediction)))
        if self._tf is not None:
            pose = item.frame.ego_pose
            tf = m.make("geometry_msgs/msg/TransformStamped", header=header, child_frame_id=t.base_frame)
            p = m.pose(pose[0], pose[1], item.ego_z, pose[2])
            tf.transform = m.types["geometry_msgs/msg/Transform"](
                translation=m.vector3(p.position.x, p.position.y, p.position.z), rotation=p.orientation)
            w.write(self._tf, stamp, m.serialize(m.types[msgs.TF_MESSAGE](transforms=[tf])))
        self.written += 1

    def finish(self, report: dict[str, Any]) -> None:
        """The closing info message: what the reading skipped (``report``) and what was not copied."""
        if self._last_stamp is not None:
            self._string(self.topics.out_info, self._last_stamp,
                         {"kind": "summary", "frames_predicted": self.written, "reading": report,
                          "topics_not_copied": self._skipped})

    def _records(self, item: BagFrame, prediction: Any) -> tuple[list[cdr.ObjectRecord], list[cdr.LineStrip]]:
        """The PredictedObject of the ego then of each neighbour, and every mode's line, all agents at once."""
        pose = np.asarray(item.frame.ego_pose, np.float64)
        det = item.frame.detections
        yaw_of = dict(zip(np.asarray(det.track_id).tolist(), np.asarray(det.box)[:, 2].tolist()))
        agents = prediction.agents()
        infos = [None] + [item.objects.get(a.track_id) for a in agents[1:]]
        yaw_local = np.array([0.0] + [yaw_of.get(a.track_id, 0.0) for a in agents[1:]])  # (A,) ego frame
        z = np.array([item.ego_z] + [i.z if i is not None else item.ego_z for i in infos[1:]])  # (A,)
        coef = np.stack([np.asarray(a.coef, np.float64) for a in agents])  # (A, K, 2, D) ranked
        origin = np.stack([np.asarray(a.origin, np.float64) for a in agents])  # (A, 2)
        times = self.times
        pos = poly.evaluate(coef, times) + origin[:, None, :, None]  # (A, K, 2, n) ego frame
        vel = poly.evaluate(coef, times, 1)  # (A, K, 2, n)
        acc = poly.evaluate(coef[:, 0], times[:1], 2)[..., 0]  # (A, 2): the top modes at t = 0
        world = ego_to_world(np.swapaxes(pos, 2, 3), pose)  # (A, K, n, 2)
        heading = _headings(vel[:, :, 0], vel[:, :, 1], yaw_local[:, None, None]) + pose[2]  # (A, K, n) map frame
        paths = np.zeros(heading.shape + (7,))  # (A, K, n, 7) x, y, z, qx, qy, qz, qw
        paths[..., :2] = world
        paths[..., 2] = z[:, None, None]
        paths[..., 5], paths[..., 6] = np.sin(0.5 * heading), np.cos(0.5 * heading)
        origin_world = ego_to_world(origin, pose)  # (A, 2)
        yaw = yaw_local + pose[2]  # (A,)
        v0, c, s = vel[:, 0, :, 0], np.cos(yaw_local), np.sin(yaw_local)  # (A, 2) top mode at t = 0, ego frame
        speed2 = (v0 ** 2).sum(-1)
        yaw_rate = np.where(speed2 > 1e-6, (v0[:, 0] * acc[:, 1] - v0[:, 1] * acc[:, 0]) / np.maximum(speed2, 1e-6), 0.0)
        zero = np.zeros(len(agents))
        initial = np.stack([origin_world[:, 0], origin_world[:, 1], z, zero, zero, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], 1)
        twist = np.stack([c * v0[:, 0] + s * v0[:, 1], -s * v0[:, 0] + c * v0[:, 1], zero, zero, zero, yaw_rate], 1)
        accel = np.stack([c * acc[:, 0] + s * acc[:, 1], -s * acc[:, 0] + c * acc[:, 1], zero, zero, zero, zero], 1)
        step_ns = int(round(self.step * 1e9))
        width_min, width_span = MARKER_WIDTH
        records, lines = [], []
        for a, agent in enumerate(agents):
            info = infos[a]
            pi = np.asarray(agent.pi, np.float64)
            r, g, b = COLOURS["ego" if a == 0 else "nbr"]
            name = f"plop/{agent.agent}"
            alpha = (0.25 + 0.75 * pi / max(float(pi[0]), 1e-9)).tolist()
            widths = (width_min + width_span * pi).tolist()
            lines.extend(cdr.LineStrip(name, k, paths[a, k, :, :3], widths[k], (r, g, b, alpha[k])) for k in range(len(pi)))
            fallback = ((msgs.CLASS_TO_LABEL[_class_index(agent.cls)], 1.0),)
            if info is not None:
                uuid, existence, labels, shape, dims = info.uuid, info.existence, info.labels or fallback, info.shape, info.dimensions
            elif a == 0:
                uuid, existence, labels, shape, dims = NIL_UUID, 1.0, ((EGO_LABEL, 1.0),), 0, self.topics.ego_dimensions
            else:
                uuid, existence, labels, shape, dims = uuid_of_track(agent.track_id), 1.0, fallback, 0, (0.0, 0.0, 0.0)
            records.append(cdr.ObjectRecord(uuid=uuid, existence=float(existence), labels=tuple(labels), pose=initial[a],
                                            twist=twist[a], accel=accel[a], paths=paths[a], step_ns=step_ns,
                                            confidences=pi, shape_type=int(shape), dimensions=tuple(dims)))
        return records, lines

    def _health(self, header: Any, prediction: Any) -> Any:
        h = prediction.health
        m, types = self.m, self.m.types
        level = "error" if not h.usable else ("ok" if h.ok else "warn")
        flags = list(h.invalid) + list(h.degraded) + (["overrun"] if h.overrun else [])
        text = "ok" if level == "ok" else ("unusable: " if level == "error" else "degraded: ") + ", ".join(flags)
        KeyValue = types["diagnostic_msgs/msg/KeyValue"]
        values = [KeyValue(key=k, value=str(v)) for k, v in h.counters.items()]
        values += [KeyValue(key=k, value=f"{getattr(h, k):.3f}") for k in ("preprocess_ms", "engine_ms", "postprocess_ms",
                                                                           "total_ms")]
        values += [KeyValue(key="info", value=", ".join(h.info)), KeyValue(key="command", value=prediction.command)]
        status = types["diagnostic_msgs/msg/DiagnosticStatus"](
            level=LEVELS[level], name="plop_runtime: prediction", message=text,
            hardware_id=str(self.info.get("bundle", {}).get("sha256", ""))[:16], values=values)
        return types[msgs.DIAGNOSTIC_ARRAY](header=header, status=[status])


def _class_index(name: str | None) -> int:
    return AGENT_CLASSES.index(name) if name in AGENT_CLASSES else AGENT_CLASSES.index("car")
