"""Reading back an MCAP written by :mod:`plop_runtime.rosbag.writer` (what ``plop-eval`` scores).

:func:`read_prediction_bag` returns the run's info and, per predicted sweep, the ego pose and every
agent's ranked modes as map-frame paths; :func:`to_ego_frame` puts them on the model's time grid in
that sweep's ego frame, the form of a ``plop-predictions`` JSON entry.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import world_to_ego
from . import msgs
from .decode import stamp_ns, track_id_of
from .errors import BagError, message_error
from .tf import yaw_of
from .writer import INFO_FORMAT, INFO_VERSION, NIL_UUID


@dataclass
class AgentPaths:
    """One agent's modes at one sweep: name ("ego" or the track id), probabilities (K,), the path times
    (n,) s from the sweep, map-frame positions (K, n, 2) m."""

    agent: str
    probabilities: np.ndarray
    times: np.ndarray
    xy: np.ndarray


@dataclass
class SweepPredictions:
    """The predictions made at one sweep: its stamp (ns), the ego's map pose [x, y, yaw], the agents."""

    stamp_ns: int
    ego_pose: np.ndarray
    agents: list[AgentPaths]


def _paths(obj: Any, agent: str, where: tuple[str, int, str]) -> AgentPaths:
    paths = obj.kinematics.predicted_paths
    if not paths:
        raise message_error(*where, f"agent {agent} has no predicted path")
    steps = {(p.time_step.sec, p.time_step.nanosec) for p in paths}
    sizes = {len(p.path) for p in paths}
    if len(steps) != 1 or len(sizes) != 1:
        raise message_error(*where, f"agent {agent}: its paths differ in time_step or length; expected one grid")
    sec, nanosec = steps.pop()
    step = sec + nanosec * 1e-9
    n = sizes.pop()
    xy = np.array([[(q.position.x, q.position.y) for q in p.path] for p in paths], np.float64).reshape(len(paths), n, 2)
    return AgentPaths(agent, np.array([p.confidence for p in paths], np.float64), step * np.arange(n, dtype=np.float64), xy)


def read_prediction_bag(path: str | Path, topics: dict[str, str] | None = None) -> tuple[dict[str, Any], list[SweepPredictions]]:
    """(the run's info, the sweeps in stamp order) of a predictions MCAP. BagError when it is not one."""
    msgs.require_rosbags()
    from rosbags.rosbag2 import Reader

    path = Path(path)
    store = msgs.typestore()
    try:
        reader = Reader(path)
    except Exception as exc:
        raise BagError(f"predictions file {path}: cannot be opened ({type(exc).__name__}: {exc})") from None
    with reader:
        strings = [c for c in reader.connections if c.msgtype == msgs.STRING]
        info: dict[str, Any] | None = None
        for conn, _, raw in reader.messages(connections=strings) if strings else ():
            try:
                payload = json.loads(store.deserialize_cdr(raw, conn.msgtype).data)
            except ValueError:
                continue
            if isinstance(payload, dict) and payload.get("kind") == "run" and payload.get("format") == INFO_FORMAT:
                info = payload
                break
        if info is None:
            raise BagError(f"predictions file {path}: no {INFO_FORMAT} info message; was it written by plop-predict --bag?")
        if int(info.get("version", 0)) > INFO_VERSION:
            raise BagError(f"predictions file {path}: version {info['version']} is newer than {INFO_VERSION}; upgrade")
        names = topics or info["topics"]["predictions"]
        wanted = {names["ego"]: "ego", names["objects"]: "objects"}
        conns = [c for c in reader.connections if c.topic in wanted and c.msgtype == msgs.PREDICTED_OBJECTS]
        if {wanted[c.topic] for c in conns} != {"ego", "objects"}:
            raise BagError(f"predictions file {path}: the topics {sorted(wanted)} are not both there as PredictedObjects")
        sweeps: dict[int, SweepPredictions] = {}
        counts: dict[str, int] = {}
        for conn, _, raw in reader.messages(connections=conns):
            i = counts[conn.topic] = counts.get(conn.topic, -1) + 1
            where = (conn.topic, i, conn.msgtype)
            msg = store.deserialize_cdr(raw, conn.msgtype)
            stamp = stamp_ns(msg.header)
            sweep = sweeps.setdefault(stamp, SweepPredictions(stamp, np.zeros(3), []))
            for obj in msg.objects:
                uuid = bytes(np.asarray(obj.object_id.uuid, np.uint8))
                if wanted[conn.topic] == "ego":
                    if uuid != NIL_UUID:
                        raise message_error(*where, "the ego's object_id is not the nil UUID")
                    pose = obj.kinematics.initial_pose_with_covariance.pose
                    q = pose.orientation
                    sweep.ego_pose = np.array([pose.position.x, pose.position.y, yaw_of(q.x, q.y, q.z, q.w)])
                    sweep.agents.insert(0, _paths(obj, "ego", where))
                else:
                    sweep.agents.append(_paths(obj, str(track_id_of(uuid)), where))
    return info, [sweeps[s] for s in sorted(sweeps)]


def to_ego_frame(sweep: SweepPredictions, times: np.ndarray, where: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Each agent's (name, probabilities (K,), positions (K, T, 2) at ``times`` in the sweep's ego frame),
    linearly interpolated along its path (exact where a path sample falls on a time, as with the default
    step = dt). BagError when a path ends before the last time."""
    out = []
    for agent in sweep.agents:
        if agent.times[-1] < times[-1] - 1e-9:
            raise BagError(f"{where}: agent {agent.agent}'s paths end at {agent.times[-1]:.3f} s, before the "
                           f"{times[-1]:.3f} s horizon scored")
        local = world_to_ego(agent.xy, sweep.ego_pose)  # (K, n, 2)
        at = np.stack([np.stack([np.interp(times, agent.times, mode[:, a]) for a in (0, 1)], -1) for mode in local])
        out.append((agent.agent, agent.probabilities, at))
    return out
