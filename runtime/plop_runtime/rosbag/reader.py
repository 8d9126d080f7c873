"""A ROS 2 bag as the runtime's frames: :class:`BagReader`.

The bag (a rosbag2 folder, or one ``.mcap`` / ``.db3`` file; read with ``rosbags``, no ROS install)
is read in two passes:

1. the small topics, whole: the ego pose (``nav_msgs/Odometry``, or ``tf2_msgs/TFMessage`` resolved
   from ``frames.map`` to ``frames.base`` through the tf tree), ``/tf_static``, the tracked objects,
   their plop states and the navigation command;
2. the sensors, streamed in the bag's order: every ``sensor_msgs/PointCloud2`` sweep becomes one
   :class:`plop_runtime.Frame` at the sweep's header stamp, as a lidar-triggered perception stack
   runs. Each sensor keeps its own rate and clock; what the frame holds:

   - the sweep, moved into ``frames.base`` by ``/tf_static`` when recorded in a sensor frame;
   - the ego pose at the sweep's stamp, interpolated between the two pose samples around it (at most
     ``max_pose_gap_s`` apart; a sweep outside such a pair, before localisation starts say, is
     skipped and counted: ``sweeps_without_pose``);
   - the newest camera image stamped at or before the sweep, if at most ``max_image_age_s`` old
     (else none: the runtime reuses the last one and flags ``image_missing``). The sweep waits in
     the stream until a newer image has been read (or one second of bag time has passed, or 32
     sweeps wait), so a camera recorded with more latency than the lidar is still matched by stamp;
   - the tracked objects of the message stamped nearest the sweep within ``max_object_offset_s``,
     each moved to the sweep's stamp by its own twist and into the ego frame (boxes at the float32
     precision of drive logs); only vehicle labels
     (car, truck, bus, trailer, motorcycle, bicycle) are kept, as the model was trained;
     UUIDs become stable track ids (:func:`plop_runtime.rosbag.decode.track_id_of`);
   - the state parked / stopped / dynamic from ``plop_msgs/ObjectStates`` at the objects' stamp when the
     bag has it, else stopped for ``is_stationary`` and dynamic otherwise (Autoware has no parked);
   - the newest command received (log time) at or before the sweep's stamp, else ``command.default``.

The frames then go through :meth:`Predictor.step`: the runtime's streaming path places them on its
10 Hz grid (snapping, resampling a faster lidar, flagging gaps) exactly as in a car.

Bad bags are refused with a :class:`BagError` (a missing topic, another message type on a
configured topic, a truncated or corrupt file, a tf tree without the frames asked for) or a
:class:`BagMessageError` naming the topic and the message's index (a cloud without x / y / z or
with sizes that disagree, an image of an unsupported encoding or whose step and size disagree,
stamps going backwards, an unknown command). A message with the same stamp as the one before it on
its topic is a duplicate: skipped and counted.
"""

from __future__ import annotations

import bisect
import json
import struct
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..config import AGENT_STATES, COMMANDS
from ..frames import Detections, Frame
from ..geometry import ego_to_world, world_to_ego, wrap_angle
from . import cdr, decode, msgs
from .decode import ObjectTable, stamp_ns
from .errors import BagError, message_error
from .tf import PoseTrack, Transform, TransformTree
from .topics import BagTopics

# The message types each input may carry.
ACCEPTED = {"camera": (msgs.IMAGE, msgs.COMPRESSED_IMAGE), "lidar": (msgs.POINT_CLOUD,),
            "pose": (msgs.ODOMETRY, msgs.TF_MESSAGE), "tf_static": (msgs.TF_MESSAGE,),
            "objects": (msgs.TRACKED_OBJECTS,), "object_states": (msgs.OBJECT_STATES,),
            "command": (msgs.STRING, msgs.UINT8)}
# Inputs a bag may lack although configured (the others must be there unless set to "").
OPTIONAL = ("tf_static", "object_states", "command")
DRIVE_INFO_TOPIC = "/plop/drive_info"  # std_msgs/String JSON written by plop-data to-bag: the drive's scene name
CAMERA_WAIT_NS = 1_000_000_000  # bag time a sweep waits for a newer image before it is emitted with what there is
IMAGES_KEPT = 64  # undecoded camera messages held for sweeps still to come (a few seconds of a 10-30 Hz camera)
PENDING_MAX = 32  # sweeps held waiting for their image at most (a bag whose log times lag its stamps)
STATE_DYNAMIC, STATE_STOPPED = AGENT_STATES.index("dynamic"), AGENT_STATES.index("stopped")


@dataclass(frozen=True)
class TrackedInfo:
    """What the predictions repeat of a tracked object: its UUID (16 bytes), classification pairs, existence
    probability, Shape type and dimensions (length, width, height) and map z, m."""

    uuid: bytes
    labels: tuple[tuple[int, float], ...]
    existence: float
    shape: int
    dimensions: tuple[float, float, float]
    z: float


@dataclass
class BagFrame:
    """One frame read from a bag: the runtime's :class:`Frame`, the sweep's header stamp (ns), the sweep's
    index on the lidar topic, the ego's map z (m) and the vehicles given to the model by track id."""

    frame: Frame
    stamp_ns: int
    sweep: int
    ego_z: float
    objects: dict[int, TrackedInfo] = field(default_factory=dict)


def bag_name(path: Path) -> str:
    """A bag's name: its folder's, or its file's without the storage suffix."""
    return path.name[: -len(path.suffix)] if path.suffix in (".mcap", ".db3") else path.name


def _wrap_read_errors(path: Path, what: str, exc: Exception) -> BagError:
    return BagError(f"bag {path}: {what} ({type(exc).__name__}: {exc}); the file is truncated, corrupt or not a "
                    f"rosbag2 (a folder with metadata.yaml, an .mcap or a .db3 file)")


class BagReader:
    """Frames from a rosbag2 (module docstring). Use as a context manager::

        with BagReader("drive.mcap", BagTopics.load("topics.yaml")) as bag:
            for item in bag.frames():        # BagFrame: .frame goes to Predictor.step
                ...

    commands: the model's command names (a command message naming another is a BagMessageError).
    ``report`` counts what the reading skipped or degraded.
    """

    def __init__(self, path: str | Path, topics: BagTopics | None = None, commands: tuple[str, ...] = COMMANDS) -> None:
        msgs.require_rosbags()
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        self.topics = topics or BagTopics()
        self.commands = tuple(commands)
        if self.topics.default_command not in self.commands:
            raise BagError(f"command.default {self.topics.default_command!r} is not one of the model's commands "
                           f"{list(self.commands)}")
        if not self.path.exists():
            raise BagError(f"bag {self.path} not found")
        self.store = msgs.typestore()
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as exc:  # rosbags raises its own errors, and struct / OS errors on a broken file
            raise _wrap_read_errors(self.path, "cannot be opened", exc) from None
        self.report: dict[str, Any] = {"sweeps": 0, "frames": 0, "sweeps_without_pose": 0, "frames_without_objects": 0,
                                       "frames_without_image": 0, "frames_default_command": 0, "objects_not_vehicles": 0,
                                       "duplicates": {}, "track_id_collisions": 0}
        try:
            self.connections = self._check_topics()
        except BaseException:
            self._reader.close()
            raise
        self.drive_info: dict[str, Any] = {}
        self._ids: dict[bytes, int] = {}  # UUID -> track id, and back
        self._taken: dict[int, bytes] = {}
        self._scanned = False

    # -- context -------------------------------------------------------------------------------
    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_reader", None) is not None and self._reader.is_open:
            self._reader.close()

    @property
    def all_connections(self) -> list[Any]:
        """Every connection (topic, type, definition) of the bag, configured or not."""
        return list(self._reader.connections)

    @property
    def scene(self) -> str:
        """The drive's scene name: what plop-data to-bag recorded, else the bag's name."""
        name = self.drive_info.get("scene")
        return name if isinstance(name, str) and name else bag_name(self.path)

    # -- topics --------------------------------------------------------------------------------
    def _check_topics(self) -> dict[str, Any]:
        """role -> the connections of its topic; BagError for a missing topic or one of another type."""
        by_topic: dict[str, list] = {}
        for conn in self._reader.connections:
            by_topic.setdefault(conn.topic, []).append(conn)
        found: dict[str, Any] = {}
        for role, accepted in ACCEPTED.items():
            topic = getattr(self.topics, role)
            if not topic:
                continue
            conns = by_topic.get(topic)
            if not conns:
                if role in OPTIONAL:
                    continue
                listing = ", ".join(f"{t} ({c[0].msgtype})" for t, c in sorted(by_topic.items())) or "none"
                raise BagError(f"bag {self.path}: the {role} topic {topic} is not in the bag (topics: {listing}); name "
                               f"the right one in the topics file ({BagTopics._key(role)}), or \"\" if it was not "
                               f"recorded")
            types = sorted({c.msgtype for c in conns})
            wrong = [t for t in types if t not in accepted]
            if wrong:
                raise BagError(f"bag {self.path}: topic {topic} carries {', '.join(wrong)}, but the {role} input takes "
                               f"{' or '.join(accepted)}; point {BagTopics._key(role)} at the right topic")
            if len(types) > 1:
                raise BagError(f"bag {self.path}: topic {topic} carries two message types ({', '.join(types)}); give "
                               f"the {role} input a topic of one type")
            found[role] = conns
        info = by_topic.get(DRIVE_INFO_TOPIC)
        if info and info[0].msgtype == msgs.STRING:
            found["drive_info"] = info
        return found

    def _messages(self, roles: tuple[str, ...] | None) -> Iterator[tuple[Any, int, bytes]]:
        """(connection, log time ns, raw) of the roles' topics (every topic when None), truncation wrapped."""
        conns = [] if roles is None else [c for r in roles for c in self.connections.get(r, [])]
        if roles is not None and not conns:
            return
        try:
            iterator = iter(self._reader.messages(connections=conns))
        except Exception as exc:
            raise _wrap_read_errors(self.path, "cannot be read", exc) from None
        count = 0
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except Exception as exc:
                raise _wrap_read_errors(self.path, f"reading stopped after {count} messages", exc) from None
            count += 1
            yield item

    def _decode(self, conn: Any, raw: bytes, index: int) -> Any:
        try:
            return self.store.deserialize_cdr(raw, conn.msgtype)
        except Exception as exc:
            raise message_error(conn.topic, index, conn.msgtype, f"cannot be deserialised ({type(exc).__name__}: {exc}); "
                                                                 "the message is corrupt or of another definition") from None

    def _duplicate(self, topic: str) -> None:
        self.report["duplicates"][topic] = self.report["duplicates"].get(topic, 0) + 1

    def _newer(self, last: dict[str, int], conn: Any, i: int, stamp: int) -> bool:
        """Record ``stamp`` as the topic's newest; False for a duplicate (the previous stamp again, counted),
        BagMessageError for a stamp older than the previous one."""
        previous = last.get(conn.topic)
        if previous is not None and stamp <= previous:
            if stamp == previous:
                self._duplicate(conn.topic)
                return False
            raise message_error(conn.topic, i, conn.msgtype, f"header stamp {stamp} ns is older than the previous "
                                                             f"message's {previous} ns: stamps go backwards; "
                                                             "re-record or sort the bag")
        last[conn.topic] = stamp
        return True

    # -- pass 1: the small topics ----------------------------------------------------------------
    def scan(self) -> None:
        """Read the pose, tf, objects, states and command topics (called by :meth:`frames`)."""
        if self._scanned:
            return
        t = self.topics
        self.tree = TransformTree()
        self.poses = PoseTrack()
        self._objects: list[tuple[int, ObjectTable, str, int]] = []  # (stamp, table, frame_id, index)
        self._states: dict[int, dict[bytes, int]] = {}
        self._commands: list[tuple[int, str]] = []
        odometry: list[tuple[int, Any, int]] = []
        last: dict[str, int] = {}
        index: dict[str, int] = {}
        roles = ("tf_static", "pose", "objects", "object_states", "command", "drive_info")
        for conn, log_ns, raw in self._messages(roles):
            i = index[conn.topic] = index.get(conn.topic, -1) + 1
            if conn.msgtype == msgs.TRACKED_OBJECTS:  # every sweep's: read in place, not through rosbags' objects
                try:
                    fast = cdr.tracked_objects(raw)
                except (struct.error, ValueError, UnicodeDecodeError) as exc:
                    raise message_error(conn.topic, i, conn.msgtype, f"cannot be deserialised ({exc}); the message "
                                                                     "is corrupt or of another definition") from None
                if fast is not None:
                    stamp, frame_id, rows = fast
                    if self._newer(last, conn, i, stamp):
                        table = decode.object_table(rows, (conn.topic, i, conn.msgtype))
                        self._objects.append((stamp, table, frame_id.lstrip("/"), i))
                    continue
            msg = self._decode(conn, raw, i)
            where = f"{conn.topic} message {i} ({conn.msgtype})"
            if conn.topic == DRIVE_INFO_TOPIC:
                try:
                    info = json.loads(msg.data)
                except ValueError:
                    info = None
                self.drive_info = info if isinstance(info, dict) else {}
                continue
            if conn.msgtype == msgs.TF_MESSAGE:
                static = conn.topic == t.tf_static and conn.topic != t.pose
                for tr in msg.transforms:
                    if not self.tree.add(tr.header.frame_id, tr.child_frame_id, tr.transform,
                                         None if static else stamp_ns(tr.header), where):
                        self._duplicate(conn.topic)
                continue
            if conn.msgtype in (msgs.STRING, msgs.UINT8):
                self._commands.append((log_ns, self._command_name(msg, conn, i)))
                continue
            stamp = stamp_ns(msg.header)
            if not self._newer(last, conn, i, stamp):
                continue
            if conn.msgtype == msgs.ODOMETRY:
                odometry.append((stamp, msg, i))
            elif conn.msgtype == msgs.TRACKED_OBJECTS:
                table = decode.tracked_objects(msg, (conn.topic, i, conn.msgtype))
                self._objects.append((stamp, table, msg.header.frame_id.lstrip("/"), i))
            elif conn.msgtype == msgs.OBJECT_STATES:
                ids = [bytes(np.asarray(u.uuid, np.uint8)) for u in msg.object_ids]
                states = np.asarray(msg.states, np.int64).reshape(-1)
                if len(ids) != len(states) or (len(states) and (states.min() < 0 or states.max() >= len(AGENT_STATES))):
                    raise message_error(conn.topic, i, conn.msgtype, f"{len(ids)} object ids and {len(states)} states "
                                                                     f"(each in 0..{len(AGENT_STATES) - 1}) disagree")
                self._states[stamp] = dict(zip(ids, states.tolist()))
        self._pose_samples(odometry)
        self._object_stamps = [o[0] for o in self._objects]
        self._command_times = [c[0] for c in self._commands]
        self._scanned = True

    def _command_name(self, msg: Any, conn: Any, i: int) -> str:
        if conn.msgtype == msgs.UINT8:
            if not 0 <= int(msg.data) < len(self.commands):
                raise message_error(conn.topic, i, conn.msgtype, f"command index {msg.data} is not in 0.."
                                                                 f"{len(self.commands) - 1} {list(self.commands)}")
            return self.commands[int(msg.data)]
        name = str(msg.data).strip()
        if name not in self.commands:
            raise message_error(conn.topic, i, conn.msgtype, f"command {name!r} is not one of the model's commands "
                                                             f"{list(self.commands)}")
        return name

    def _pose_samples(self, odometry: list[tuple[int, Any, int]]) -> None:
        t = self.topics
        topic = t.pose
        if self.connections["pose"][0].msgtype == msgs.TF_MESSAGE:
            what = f"pose topic {topic}"
            moving = self.tree.moving_edges(t.map_frame, t.base_frame, what)
            if not moving:
                raise BagError(f"bag {self.path}: {what}: the chain {t.map_frame!r} -> {t.base_frame!r} has no moving "
                               f"transform; the ego pose needs one on {topic}")
            max_gap = int(t.max_pose_gap_s * 1e9)
            for stamp in self.tree.stamps(moving[0]):  # sampled where the edge nearest the vehicle was
                transform = self.tree.lookup(t.map_frame, t.base_frame, what, stamp, max_gap)
                if transform is not None:
                    self.poses.add(stamp, transform)
            return
        cache: dict[tuple[str, str], tuple[Transform, Transform]] = {}
        for stamp, msg, i in odometry:
            parent = msg.header.frame_id.lstrip("/") or t.map_frame
            child = msg.child_frame_id.lstrip("/") or t.base_frame
            key = (parent, child)
            if key not in cache:
                where = f"{topic} message {i} ({msgs.ODOMETRY})"
                outer = (Transform.identity() if parent == t.map_frame
                         else self.tree.lookup(t.map_frame, parent, where))
                inner = (Transform.identity() if child == t.base_frame
                         else self.tree.lookup(child, t.base_frame, where))
                cache[key] = (outer, inner)
            outer, inner = cache[key]
            pose = msg.pose.pose
            self.poses.add(stamp, outer @ Transform.from_msg(pose.position, pose.orientation) @ inner)

    # -- pass 2: the sensors --------------------------------------------------------------------
    def frames(self, on_message: Callable[[Any, int, bytes], None] | None = None) -> Iterator[BagFrame]:
        """One :class:`BagFrame` per usable sweep, in stamp order. ``on_message(connection, log_ns, raw)`` is
        called for every message of the bag, in its order (the writer copies the inputs with it)."""
        self.scan()
        t = self.topics
        lidar, camera = t.lidar, (t.camera if "camera" in self.connections else "")
        pending: deque[tuple[int, int, np.ndarray, str]] = deque()
        images: deque[tuple[int, int, Any, Any]] = deque(maxlen=IMAGES_KEPT)  # (stamp, index, connection, message)
        newest_image: int | None = None
        last: dict[str, int] = {}
        index: dict[str, int] = {}
        self._decoded: tuple[int, np.ndarray] | None = None
        for conn, log_ns, raw in self._messages(None):
            if on_message is not None:
                on_message(conn, log_ns, raw)
            if conn.topic != lidar and conn.topic != camera:
                continue
            i = index[conn.topic] = index.get(conn.topic, -1) + 1
            msg = self._decode(conn, raw, i)
            stamp = stamp_ns(msg.header)
            if not self._newer(last, conn, i, stamp):
                continue
            if conn.topic == lidar:
                self.report["sweeps"] += 1
                points = decode.pointcloud(msg, (conn.topic, i, conn.msgtype))
                pending.append((stamp, i, points, msg.header.frame_id.lstrip("/")))
            else:
                images.append((stamp, i, conn, msg))
                newest_image = stamp
            while pending and (not camera or (newest_image is not None and newest_image > pending[0][0])
                               or log_ns - pending[0][0] > CAMERA_WAIT_NS or len(pending) > PENDING_MAX):
                item = self._frame(*pending.popleft(), images)
                if item is not None:
                    yield item
        while pending:
            item = self._frame(*pending.popleft(), images)
            if item is not None:
                yield item

    def _frame(self, stamp: int, sweep: int, points: np.ndarray, frame_id: str, images: deque) -> BagFrame | None:
        t = self.topics
        pose = self.poses.at(stamp, int(t.max_pose_gap_s * 1e9))
        if pose is None:
            self.report["sweeps_without_pose"] += 1
            return None
        ego, ego_z = pose
        if frame_id and frame_id != t.base_frame:
            where = f"{t.lidar} message {sweep} ({msgs.POINT_CLOUD})"
            mount = self.tree.lookup(t.base_frame, frame_id, where)
            points = points.copy()
            points[:, :3] = mount.apply(points[:, :3].astype(np.float64)).astype(np.float32)
        image = self._image(stamp, images)
        if image is None and "camera" in self.connections:
            self.report["frames_without_image"] += 1
        detections, objects = self._detections(stamp, ego)
        k = bisect.bisect_right(self._command_times, stamp)
        if k:
            command = self._commands[k - 1][1]
        else:
            command = t.default_command
            self.report["frames_default_command"] += 1
        self.report["frames"] += 1
        frame = Frame(timestamp=stamp / 1e9, ego_pose=ego, lidar=points, detections=detections, image=image,
                      command=command)
        return BagFrame(frame=frame, stamp_ns=stamp, sweep=sweep, ego_z=ego_z, objects=objects)

    def _image(self, stamp: int, images: deque) -> np.ndarray | None:
        """The newest image at or before ``stamp`` within the age limit, decoded once; older ones dropped."""
        chosen = None
        while images and images[0][0] <= stamp:
            if len(images) > 1 and images[1][0] <= stamp:
                images.popleft()
                continue
            chosen = images[0]
            break
        if chosen is None or stamp - chosen[0] > int(self.topics.max_image_age_s * 1e9):
            return None
        image_stamp, i, conn, msg = chosen
        if self._decoded is not None and self._decoded[0] == image_stamp:
            return self._decoded[1]
        where = (conn.topic, i, conn.msgtype)
        picture = (decode.image(msg, where) if conn.msgtype == msgs.IMAGE else decode.compressed_image(msg, where))
        intr = self.topics.intrinsics
        if intr is not None and picture.shape[:2] != (intr.height, intr.width):
            raise message_error(*where, f"the image is {picture.shape[1]} x {picture.shape[0]} pixels, the topics "
                                        f"file's camera.intrinsics are for {intr.width} x {intr.height}")
        self._decoded = (image_stamp, picture)
        return picture

    def _detections(self, stamp: int, ego: np.ndarray) -> tuple[Detections, dict[int, TrackedInfo]]:
        t = self.topics
        if not self._objects:
            if "objects" in self.connections:
                self.report["frames_without_objects"] += 1
            return Detections.empty(), {}
        k = bisect.bisect_left(self._object_stamps, stamp)
        near = [j for j in (k - 1, k) if 0 <= j < len(self._objects)]
        j = min(near, key=lambda j: abs(self._object_stamps[j] - stamp))
        obj_stamp, table, frame_id, index = self._objects[j]
        if abs(obj_stamp - stamp) > int(t.max_object_offset_s * 1e9):
            self.report["frames_without_objects"] += 1
            return Detections.empty(), {}
        keep = np.flatnonzero(table.vehicle)
        self.report["objects_not_vehicles"] += len(table) - len(keep)
        if not len(keep):
            return Detections.empty(), {}
        dt = (stamp - obj_stamp) / 1e9
        x, y = table.x[keep] + table.vx[keep] * dt, table.y[keep] + table.vy[keep] * dt
        yaw = table.yaw[keep] + table.wz[keep] * dt
        z = table.z[keep]
        where = f"{t.objects} message {index} ({msgs.TRACKED_OBJECTS})"
        if frame_id == t.base_frame:
            at = self.poses.at(obj_stamp, int(t.max_pose_gap_s * 1e9))
            if at is None:
                raise message_error(t.objects, index, msgs.TRACKED_OBJECTS, "objects in the vehicle frame at a stamp "
                                                                            "without an ego pose")
            world = ego_to_world(np.stack([x, y], 1), at[0])
            yaw, z = yaw + at[0][2], z + at[1]
        elif frame_id and frame_id != t.map_frame:
            mount = self.tree.lookup(t.map_frame, frame_id, where)
            moved = mount.apply(np.stack([x, y, z], 1))
            world, yaw, z = moved[:, :2], yaw + mount.yaw, moved[:, 2]
        else:
            world = np.stack([x, y], 1)
        local = world_to_ego(world, ego)  # (n, 2)
        states = self._states.get(obj_stamp)
        uuids = table.uuid[keep]
        ids = np.zeros(len(keep), np.int64)
        cls = np.array([msgs.LABEL_TO_CLASS[int(lb)] for lb in table.label[keep]], np.int64)
        state = np.where(table.stationary[keep], STATE_STOPPED, STATE_DYNAMIC).astype(np.int64)
        infos: dict[int, TrackedInfo] = {}
        for n, row in enumerate(keep.tolist()):
            raw = bytes(uuids[n])
            track = self._track_id(raw)
            ids[n] = track
            if states is not None and raw in states:
                state[n] = states[raw]
            infos[track] = TrackedInfo(uuid=raw, labels=table.labels[row], existence=float(table.existence[row]),
                                       shape=int(table.shape[row]), z=float(z[n]),
                                       dimensions=(float(table.length[row]), float(table.width[row]),
                                                   float(table.height[row])))
        box = np.column_stack([local, wrap_angle(yaw - ego[2]), table.length[keep], table.width[keep]])  # (n, 5)
        # At the precision drive logs keep boxes in (float32: 4 um at 60 m), so that a drive and its bag
        # rasterise alike: a box centre one lane over on a straight road falls exactly on a cell edge, where
        # the map-frame round trip's 1e-15 m would pick the neighbouring cell. A yaw within 1e-5 of +-pi
        # stays float64 (rounding there can cross the branch cut the log's value sits on).
        exact = np.abs(box[:, 2]) < np.pi - 1e-5
        rounded = box.astype(np.float32).astype(np.float64)
        box[:, [0, 1, 3, 4]] = rounded[:, [0, 1, 3, 4]]
        box[exact, 2] = rounded[exact, 2]
        return Detections(ids, cls, state, box), infos

    def _track_id(self, uuid: bytes) -> int:
        """The stable track id of a UUID; a second UUID falling on a taken id gets the next free one."""
        table, taken = self._ids, self._taken
        if uuid in table:
            return table[uuid]
        track = decode.track_id_of(uuid)
        if taken.get(track, uuid) != uuid:
            self.report["track_id_collisions"] += 1
            while track in taken:
                track = (track + 1) & decode.TRACK_ID_MASK
        table[uuid], taken[track] = track, uuid
        return track
