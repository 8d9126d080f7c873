"""ROS 2 bags in, Autoware predictions out (plop_runtime.rosbag), on bags written here with the real rosbags.

The bags are made by :class:`BagMaker` from an analytic drive whose every sensor runs at its own rate
and clock (odometry 50 Hz, lidar 10 Hz in a tilted sensor frame, camera 15 Hz arriving late, tracked
objects stamped 4 ms off the sweeps), so each frame the reader makes can be checked against the
truth it was drawn from. The MCAPs written by the replay are read back with mcap-ros2 (an MCAP reader
independent of rosbags, decoding from the schemas in the file as Foxglove does).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from plop_runtime.geometry import world_to_ego  # noqa: E402
from plop_runtime.rosbag import cdr, msgs  # noqa: E402
from plop_runtime.rosbag.decode import pointcloud, track_id_of  # noqa: E402
from plop_runtime.rosbag.errors import BagError, BagMessageError, TopicsConfigError  # noqa: E402
from plop_runtime.rosbag.reader import BagReader  # noqa: E402
from plop_runtime.rosbag.tf import Transform, rotation_matrix  # noqa: E402
from plop_runtime.rosbag.topics import BagTopics  # noqa: E402

T0 = 1_700_000_000_000_000_000  # ns: epoch-like stamps, as a car records them
SEC = 1_000_000_000
DEFAULT = BagTopics()
MOUNT_T = np.array([1.2, 0.1, 1.8])
MOUNT_Q = np.array([0.004, 0.01, 0.025, 1.0]) / np.linalg.norm([0.004, 0.01, 0.025, 1.0])  # a tilted lidar


def ego_at(t: float) -> tuple[float, float, float]:
    """The analytic ego: straight at 5 m/s (x) and 0.5 m/s (y), heading turning at 0.1 rad/s: x, y, yaw."""
    return 2.0 + 5.0 * t, 1.0 + 0.5 * t, 0.3 + 0.1 * t


# Three tracked objects in the map frame: a moving car, a stationary bus, a pedestrian (not a vehicle).
OBJECTS = [  # label, position at t = 0, world velocity, yaw, stationary
    (1, np.array([30.0, 2.0]), np.array([3.0, 0.4]), 0.2, False),
    (3, np.array([15.0, -3.0]), np.array([0.0, 0.0]), -1.0, True),
    (7, np.array([20.0, 6.0]), np.array([0.5, 0.0]), 1.5, False),
]
UUIDS = [bytes(np.random.default_rng(i).integers(0, 256, 16, dtype=np.uint8)) for i in range(3)]


def base_points(k: int) -> np.ndarray:
    """The sweep k in the vehicle frame: (40, 3) float64, points on a wall and two boxes, 1-3 m high."""
    rng = np.random.default_rng(100 + k)
    return np.column_stack([rng.uniform(-20, 40, 40), rng.uniform(-8, 8, 40), rng.uniform(1.0, 3.0, 40)])


class BagMaker:
    """Writes rosbag2s of the analytic drive, message by message, with the project's type store."""

    def __init__(self, path: Path, storage: str = "mcap") -> None:
        self.m = msgs.messages()
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.conns: dict[str, object] = {}
        self.path = path

    def write(self, topic: str, log_ns: int, message: object, msgtype: str | None = None) -> None:
        kind = msgtype or message.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, kind, typestore=self.m.store)
        self.writer.write(self.conns[topic], log_ns, self.m.store.serialize_cdr(message, kind))

    def close(self) -> Path:
        self.writer.close()
        return self.path

    # -- messages of the analytic drive ---------------------------------------------------------
    def odometry(self, stamp: int) -> object:
        x, y, yaw = ego_at((stamp - T0) / SEC)
        odom = self.m.make(msgs.ODOMETRY, header=self.m.header(stamp, "map"), child_frame_id="base_link")
        odom.pose.pose = self.m.pose(x, y, 0.4, yaw)
        return odom

    def mount(self, stamp: int, child: str = "velodyne") -> object:
        t = self.m.types
        tf = self.m.make("geometry_msgs/msg/TransformStamped", header=self.m.header(stamp, "base_link"),
                         child_frame_id=child)
        tf.transform = t["geometry_msgs/msg/Transform"](translation=self.m.vector3(*MOUNT_T),
                                                         rotation=t["geometry_msgs/msg/Quaternion"](*MOUNT_Q))
        return t[msgs.TF_MESSAGE](transforms=[tf])

    def cloud(self, stamp: int, k: int, frame: str = "velodyne", drop: str | None = None, short: bool = False) -> object:
        """The sweep k in ``frame``: an organised 2 x 20 cloud, 20-byte points (ring, x, y, z, intensity),
        8 bytes of row padding."""
        t = self.m.types
        p = base_points(k)
        if frame == "velodyne":
            p = Transform(rotation_matrix(MOUNT_Q), MOUNT_T).inverse().apply(p)
        dtype = np.dtype({"names": ["ring", "x", "y", "z", "intensity"], "formats": ["<u2", "<f4", "<f4", "<f4", "u1"],
                          "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
        rows = np.zeros((2, 20 * 20 + 8), np.uint8)
        for r in range(2):
            block = np.zeros(20, dtype)
            part = p[20 * r: 20 * (r + 1)]
            block["x"], block["y"], block["z"], block["intensity"], block["ring"] = (part[:, 0], part[:, 1], part[:, 2],
                                                                                    k, r)
            rows[r, :400] = block.view(np.uint8)
        fields = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
                  for n, o, d in (("ring", 0, 4), ("x", 4, 7), ("y", 8, 7), ("z", 12, 7), ("intensity", 16, 2))
                  if n != drop]
        data = rows.reshape(-1)[:-10] if short else rows.reshape(-1)
        return t[msgs.POINT_CLOUD](header=self.m.header(stamp, frame), height=2, width=20, fields=fields,
                                   is_bigendian=False, point_step=20, row_step=408, data=data, is_dense=True)

    def image(self, stamp: int, k: int, encoding: str = "bgr8", short: bool = False) -> object:
        """A 6 x 8 image whose every pixel is (k, 2k, 3k) in its encoding's order, rows padded by 4 bytes."""
        h, w = 6, 8
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[:] = (k % 256, (2 * k) % 256, (3 * k) % 256)
        px = rgb[..., ::-1] if encoding == "bgr8" else rgb
        rows = np.zeros((h, w * 3 + 4), np.uint8)
        rows[:, : w * 3] = px.reshape(h, -1)
        data = rows.reshape(-1)[:-5] if short else rows.reshape(-1)
        return self.m.types[msgs.IMAGE](header=self.m.header(stamp, "camera"), height=h, width=w, encoding=encoding,
                                        is_bigendian=0, step=w * 3 + 4, data=data)

    def objects(self, stamp: int, frame: str = "map") -> object:
        """The tracked objects at ``stamp`` in the map frame, or in the vehicle frame at that stamp."""
        m, t = self.m, self.m.types
        tnow = (stamp - T0) / SEC
        ego = np.array(ego_at(tnow))
        out = []
        for (label, p0, v, yaw, stationary), uuid in zip(OBJECTS, UUIDS):
            kin = m.make("autoware_perception_msgs/msg/TrackedObjectKinematics", is_stationary=stationary,
                         orientation_availability=2)
            p = p0 + v * tnow
            c, s = math.cos(yaw), math.sin(yaw)  # the twist is in the object's own frame, whatever the message's
            kin.twist_with_covariance.twist.linear = m.vector3(c * v[0] + s * v[1], -s * v[0] + c * v[1])
            if frame == "base_link":
                p, yaw = world_to_ego(p, ego), yaw - ego[2]
            kin.pose_with_covariance.pose = m.pose(p[0], p[1], 1.0, yaw)
            out.append(t["autoware_perception_msgs/msg/TrackedObject"](
                object_id=m.uuid(uuid), existence_probability=0.9,
                classification=[t["autoware_perception_msgs/msg/ObjectClassification"](label=label, probability=0.8),
                                t["autoware_perception_msgs/msg/ObjectClassification"](label=0, probability=0.2)],
                kinematics=kin,
                shape=m.make("autoware_perception_msgs/msg/Shape", type=0, dimensions=m.vector3(4.5, 1.9, 1.6))))
        return t[msgs.TRACKED_OBJECTS](header=m.header(stamp, frame), objects=out)

    def command(self, name: str) -> object:
        return self.m.types[msgs.STRING](data=name)


LIDAR_STAMPS = [T0 + 13_000_000 + k * 100_000_000 for k in range(24)]  # 10 Hz, 13 ms off the second
CAMERA_STAMPS = [T0 + k * SEC // 15 for k in range(40)]  # 15 Hz


def analytic_bag(path: Path, storage: str = "mcap", *, sweeps: int = 24, break_at: dict | None = None,
                 objects_frame: str = "map") -> Path:
    """The analytic drive as a bag: odometry 50 Hz from T0 - 0.2 s, lidar 10 Hz (log 10 ms late), camera
    15 Hz (log 60 ms late: after the sweeps it belongs to), objects 4 ms after each sweep, commands.
    break_at: {"cloud": (k, kwargs), "image": (k, kwargs), "stamp": k} to spoil one message."""
    bag = BagMaker(path, storage)
    brk = break_at or {}
    events: list[tuple[int, str, object]] = [(T0, DEFAULT.tf_static, bag.mount(T0))]
    for j in range(-10, 5 * sweeps + 10):
        stamp = T0 + j * 20_000_000
        events.append((stamp, DEFAULT.pose, bag.odometry(stamp)))
    for k, stamp in enumerate(LIDAR_STAMPS[:sweeps]):
        kwargs = brk["cloud"][1] if brk.get("cloud", (None,))[0] == k else {}
        if brk.get("stamp") == k:
            stamp = LIDAR_STAMPS[k - 2]
        events.append((stamp + 10_000_000, DEFAULT.lidar, bag.cloud(stamp, k, **kwargs)))
        events.append((stamp + 4_000_000 + 30_000_000, DEFAULT.objects, bag.objects(stamp + 4_000_000, objects_frame)))
    for k, stamp in enumerate(CAMERA_STAMPS[: int(sweeps * 1.5) + 2]):
        kwargs = brk["image"][1] if brk.get("image", (None,))[0] == k else {}
        events.append((stamp + 60_000_000, DEFAULT.camera, bag.image(stamp, k, **kwargs)))
    events.append((T0, DEFAULT.command, bag.command("follow")))
    events.append((T0 + 1_500_000_000, DEFAULT.command, bag.command("left")))
    for log_ns, topic, message in sorted(events, key=lambda e: e[0]):
        bag.write(topic, log_ns, message)
    return bag.close()


# -- the topics file -----------------------------------------------------------------------------
def test_topics_file_reads_yaml_and_refuses_unknown_keys(tmp_path: Path) -> None:
    path = tmp_path / "topics.yaml"
    path.write_text("version: 1\nframes: {map: world, base: vehicle}\ncamera:\n  topic: /cam/image\n"
                    "  intrinsics: {fx: 400.0, fy: 400.0, cx: 320.0, cy: 180.0, width: 640, height: 360}\n"
                    "command: {topic: ''}\ntolerances: {max_image_age_s: 0.2}\n")
    topics = BagTopics.load(path)
    assert (topics.map_frame, topics.base_frame, topics.camera, topics.command) == ("world", "vehicle", "/cam/image", "")
    assert topics.intrinsics.width == 640 and topics.max_image_age_s == 0.2
    assert topics.intrinsics.horizontal_fov_deg == pytest.approx(77.3, abs=0.1)
    assert BagTopics.from_dict(topics.to_dict()) == topics
    (tmp_path / "t.json").write_text(json.dumps(topics.to_dict()))
    assert BagTopics.load(tmp_path / "t.json") == topics
    path.write_text("lidar: {topic: /l, rate: 10}\n")
    with pytest.raises(TopicsConfigError, match=r"unknown key lidar.rate; lidar takes \['topic'\]"):
        BagTopics.load(path)
    path.write_text("radar: {topic: /r}\n")
    with pytest.raises(TopicsConfigError, match="unknown section 'radar'"):
        BagTopics.load(path)
    with pytest.raises(TopicsConfigError, match="two inputs share one topic"):
        BagTopics(camera="/x", lidar="/x")
    with pytest.raises(TopicsConfigError, match=r"lidar.topic 'points' must be an absolute topic name"):
        BagTopics(lidar="points")
    with pytest.raises(TopicsConfigError, match=r"tolerances.max_pose_gap_s must be seconds"):
        BagTopics(max_pose_gap_s=0)
    path.write_text("camera: {intrinsics: {fx: 1, fy: 1, cx: 0, cy: 0, width: 10}}\n")
    with pytest.raises(TopicsConfigError, match=r"missing \['height'\]"):
        BagTopics.load(path)


# -- the CDR encoders ------------------------------------------------------------------------------
def test_cdr_encoders_write_rosbags_bytes() -> None:
    """The fast encoders and rosbags' serialiser give the same bytes for the same messages."""
    m = msgs.messages()
    t = m.types
    rng = np.random.default_rng(3)
    records, objects = [], []
    for n, (k, steps, labels) in enumerate(((3, 5, ((1, 0.7), (2, 0.3))), (1, 41, ()), (2, 2, ((5, 1.0),)))):
        paths = rng.normal(size=(k, steps, 7))
        conf = rng.random(k).astype(np.float32).astype(np.float64)
        rec = cdr.ObjectRecord(uuid=bytes(range(n, n + 16)), existence=0.5, labels=labels, pose=rng.normal(size=7),
                               twist=rng.normal(size=6), accel=rng.normal(size=6), paths=paths, step_ns=100_000_000,
                               confidences=conf, shape_type=2, dimensions=(4.0, 1.5, 1.2),
                               footprint=rng.random((n, 3)).astype(np.float32))
        records.append(rec)
        kin = m.make("autoware_perception_msgs/msg/PredictedObjectKinematics")
        kin.initial_pose_with_covariance.pose = _pose(t, rec.pose)
        tw, ac = kin.initial_twist_with_covariance.twist, kin.initial_acceleration_with_covariance.accel
        tw.linear, tw.angular = m.vector3(*rec.twist[:3]), m.vector3(*rec.twist[3:])
        ac.linear, ac.angular = m.vector3(*rec.accel[:3]), m.vector3(*rec.accel[3:])
        kin.predicted_paths = [t["autoware_perception_msgs/msg/PredictedPath"](
            path=[_pose(t, p) for p in paths[j]], time_step=m.duration(0.1), confidence=float(conf[j])) for j in range(k)]
        footprint = t["geometry_msgs/msg/Polygon"](points=[t["geometry_msgs/msg/Point32"](x=float(a), y=float(b), z=float(c))
                                                           for a, b, c in rec.footprint])
        objects.append(t["autoware_perception_msgs/msg/PredictedObject"](
            object_id=m.uuid(rec.uuid), existence_probability=0.5,
            classification=[t["autoware_perception_msgs/msg/ObjectClassification"](label=a, probability=b) for a, b in labels],
            kinematics=kin, shape=m.make("autoware_perception_msgs/msg/Shape", type=2, footprint=footprint,
                                         dimensions=m.vector3(4.0, 1.5, 1.2))))
    stamp = T0 + 123
    reference = m.serialize(t[msgs.PREDICTED_OBJECTS](header=m.header(stamp, "map"), objects=objects))
    assert cdr.predicted_objects(stamp, "map", records) == reference
    assert cdr.predicted_objects(stamp, "map", []) == m.serialize(t[msgs.PREDICTED_OBJECTS](header=m.header(stamp, "map"), objects=[]))

    lines = [cdr.LineStrip("plop/ego", 0, rng.normal(size=(41, 3)), 0.3, (0.1, 0.5, 1.0, 0.9)),
             cdr.LineStrip("plop/17", 4, np.zeros((0, 3)), 0.05, (1.0, 0.5, 0.1, 0.25)),
             cdr.LineStrip("p", 1, rng.normal(size=(2, 3)), 1.0, (1.0, 1.0, 1.0, 1.0))]
    header = m.header(stamp, "map")
    markers = [m.make("visualization_msgs/msg/Marker", header=header, action=3, pose=_pose(t, [0, 0, 0, 0, 0, 0, 1]))]
    for line in lines:
        markers.append(m.make("visualization_msgs/msg/Marker", header=header, ns=line.ns, id=line.id, type=4, action=0,
                              pose=_pose(t, [0, 0, 0, 0, 0, 0, 1]), scale=m.vector3(line.width),
                              color=t["std_msgs/msg/ColorRGBA"](*(float(np.float32(c)) for c in line.rgba)),
                              points=[t["geometry_msgs/msg/Point"](x=a, y=b, z=c) for a, b, c in line.points.tolist()]))
    reference = m.serialize(t[msgs.MARKER_ARRAY](markers=markers))
    assert cdr.marker_array(stamp, "map", lines) == reference


def test_tracked_objects_read_in_place_as_rosbags_reads_them(tmp_path: Path) -> None:
    from plop_runtime.rosbag.decode import object_rows

    mk = BagMaker(tmp_path / "scratch")
    for frame in ("map", "base_link"):
        msg = mk.objects(T0 + 40_000_000, frame)
        raw = mk.m.serialize(msg)
        stamp, frame_id, rows = cdr.tracked_objects(raw)
        assert (stamp, frame_id) == (T0 + 40_000_000, frame)
        assert rows == object_rows(mk.m.store.deserialize_cdr(raw, msgs.TRACKED_OBJECTS))
        with pytest.raises(Exception, match="unpack_from requires a buffer|ends"):
            cdr.tracked_objects(raw[: len(raw) - 30])
    assert cdr.tracked_objects(b"\x00\x00\x00\x00" + bytes(raw[4:])) is None  # big-endian: rosbags reads it
    mk.close()


def _pose(t: dict, p: np.ndarray) -> object:
    p = [float(v) for v in p]
    return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](*p[:3]),
                                       orientation=t["geometry_msgs/msg/Quaternion"](*p[3:]))


# -- reading -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage, objects_frame", [("mcap", "map"), ("sqlite3", "base_link")])
def test_reader_makes_the_frames_of_sensors_at_their_own_rates(tmp_path: Path, storage: str, objects_frame: str) -> None:
    path = analytic_bag(tmp_path / "drive", storage, objects_frame=objects_frame)
    with BagReader(path) as reader:
        items = list(reader.frames())
        report = reader.report
    assert [i.stamp_ns for i in items] == LIDAR_STAMPS and [i.sweep for i in items] == list(range(24))
    assert report["frames"] == 24 and report["frames_without_image"] == 0 and report["objects_not_vehicles"] == 24
    for item in items:
        f, s = item.frame, (item.stamp_ns - T0) / SEC
        assert f.timestamp == item.stamp_ns / 1e9
        x, y, yaw = ego_at(s)
        np.testing.assert_allclose(f.ego_pose, [x, y, yaw], atol=1e-9)  # interpolated between 50 Hz samples
        assert item.ego_z == pytest.approx(0.4)
        # The tilted sweep back in the vehicle frame, as float32; intensity read from a uint8 field.
        np.testing.assert_allclose(f.lidar[:, :3], base_points(item.sweep), atol=2e-5)
        assert (f.lidar[:, 3] == item.sweep).all()
        # The newest 15 Hz image stamped at or before the sweep, RGB whatever the encoding.
        k = int((item.stamp_ns - T0) * 15 // SEC)
        assert f.image.shape == (6, 8, 3) and f.image[0, 0].tolist() == [k, 2 * k, 3 * k]
        # The car and the bus (the pedestrian is not a vehicle), moved 4 ms back to the sweep by their twist.
        d = f.detections
        assert d.track_id.tolist() == [track_id_of(UUIDS[0]), track_id_of(UUIDS[1])]
        assert d.cls.tolist() == [1, 2] and d.state.tolist() == [2, 1]  # car dynamic, bus (-> truck) stopped
        world = np.array([OBJECTS[j][1] + OBJECTS[j][2] * s for j in (0, 1)])
        np.testing.assert_allclose(d.box[:, :2], world_to_ego(world, np.array([x, y, yaw])), atol=1e-5)  # float32 boxes
        np.testing.assert_allclose(d.box[:, 2], [OBJECTS[0][3] - yaw, OBJECTS[1][3] - yaw], atol=1e-6)
        assert f.command == ("follow" if item.stamp_ns < T0 + 1_500_000_000 else "left")
        assert set(item.objects) == set(d.track_id.tolist())
        assert item.objects[d.track_id[0]].labels == ((1, pytest.approx(0.8)), (0, pytest.approx(0.2)))


def test_reader_takes_the_pose_from_a_tf_chain(tmp_path: Path) -> None:
    """map -> odom moving at 20 Hz, odom -> base_link at 50 Hz, both interpolated at the sweeps."""
    bag = BagMaker(tmp_path / "tf")
    m, t = bag.m, bag.m.types

    def edge(stamp: int, parent: str, child: str, x: float, y: float, yaw: float) -> object:
        tf = m.make("geometry_msgs/msg/TransformStamped", header=m.header(stamp, parent), child_frame_id=child)
        p = m.pose(x, y, 0.0, yaw)
        tf.transform = t["geometry_msgs/msg/Transform"](translation=m.vector3(x, y, 0.0), rotation=p.orientation)
        return t[msgs.TF_MESSAGE](transforms=[tf])

    events = [(T0, "/tf_static", bag.mount(T0))]
    for j in range(-2, 30):
        stamp = T0 + j * 50_000_000
        events.append((stamp, "/tf", edge(stamp, "map", "odom", 10.0 + 0.01 * j, -5.0, 0.5)))
    for j in range(-5, 75):
        stamp = T0 + j * 20_000_000
        s = j * 0.02
        events.append((stamp, "/tf", edge(stamp, "odom", "base_link", 2.0 * s, 0.0, 0.0)))
    for k in range(10):
        events.append((LIDAR_STAMPS[k], DEFAULT.lidar, bag.cloud(LIDAR_STAMPS[k], k)))
    for log_ns, topic, message in sorted(events, key=lambda e: e[0]):
        bag.write(topic, log_ns, message)
    path = bag.close()
    topics = BagTopics(pose="/tf", camera="", objects="", command="")
    with BagReader(path, topics) as reader:
        items = list(reader.frames())
    assert len(items) == 10
    for item in items:
        s = (item.stamp_ns - T0) / SEC
        odom_x = 10.0 + 0.01 * s / 0.05  # the map -> odom edge, linear in time
        expect = np.array([odom_x + math.cos(0.5) * 2.0 * s, -5.0 + math.sin(0.5) * 2.0 * s, 0.5])
        np.testing.assert_allclose(item.frame.ego_pose, expect, atol=1e-9)
        assert item.frame.image is None and len(item.frame.detections) == 0 and item.frame.command == "follow"
    # A tf tree without the vehicle frame asked for.
    with pytest.raises(BagError, match=r"no transform between 'map' and 'vehicle' \(frames in the bag's tf: "
                                       r"\['base_link', 'map', 'odom', 'velodyne'\]\)"):
        with BagReader(path, BagTopics(pose="/tf", camera="", objects="", command="", base_frame="vehicle")) as r:
            list(r.frames())


def _topic_bag(tmp_path: Path, name: str, **extra: object) -> Path:
    """A two-sweep bag with only the topics given (topic -> [(log_ns, message)]), Odometry around them."""
    bag = BagMaker(tmp_path / name)
    events = [(T0 + j * 50_000_000, DEFAULT.pose, bag.odometry(T0 + j * 50_000_000)) for j in range(-2, 12)]
    for topic, items in extra.items():
        events += [(log_ns, topic.replace("__", "/"), message) for log_ns, message in items]
    for log_ns, topic, message in sorted(events, key=lambda e: e[0]):
        bag.write(topic, log_ns, message)
    return bag.close()


LIDAR_ONLY = BagTopics(camera="", objects="", command="")


@pytest.mark.parametrize("case, match", [
    ("missing topic", r"the lidar topic /sensing/lidar/top/pointcloud is not in the bag \(topics: "
                      r"/localization/kinematic_state \(nav_msgs/msg/Odometry\)"),
    ("another type", r"topic /sensing/lidar/top/pointcloud carries sensor_msgs/msg/Image, but the lidar input takes "
                     r"sensor_msgs/msg/PointCloud2"),
    ("no z", r"/sensing/lidar/top/pointcloud message 1 \(sensor_msgs/msg/PointCloud2\): the cloud has no field z"),
    ("short cloud", r"/sensing/lidar/top/pointcloud message 1 \(sensor_msgs/msg/PointCloud2\): sizes disagree: "
                    r"806 data bytes for height 2 x row_step 408"),
    ("encoding", r"/sensing/camera/front/image_raw message 1 \(sensor_msgs/msg/Image\): encoding 'yuv422' is not "
                 r"supported"),
    ("short image", r"/sensing/camera/front/image_raw message 1 \(sensor_msgs/msg/Image\): step and size disagree"),
    ("backwards", r"/sensing/lidar/top/pointcloud message 2 \(sensor_msgs/msg/PointCloud2\): header stamp "
                  r"\d+ ns is older than the previous message's \d+ ns: stamps go backwards"),
    ("no mount", r"no transform between 'base_link' and 'velodyne'"),
    ("command", r"/plop/navigation/command message 0 \(std_msgs/msg/String\): command 'fly' is not one of the model's "
                r"commands"),
])
def test_bad_bags_name_the_topic_and_message(tmp_path: Path, case: str, match: str) -> None:
    mk = BagMaker(tmp_path / "scratch")  # a message factory only
    clouds = [(LIDAR_STAMPS[k], mk.cloud(LIDAR_STAMPS[k], k, frame="base_link")) for k in range(3)]
    topics = LIDAR_ONLY
    extra: dict[str, list] = {"__sensing__lidar__top__pointcloud": clouds}
    if case == "missing topic":
        extra = {}
    elif case == "another type":
        extra = {"__sensing__lidar__top__pointcloud": [(LIDAR_STAMPS[0], mk.image(LIDAR_STAMPS[0], 0))]}
    elif case == "no z":
        clouds[1] = (clouds[1][0], mk.cloud(LIDAR_STAMPS[1], 1, frame="base_link", drop="z"))
    elif case == "short cloud":
        clouds[1] = (clouds[1][0], mk.cloud(LIDAR_STAMPS[1], 1, frame="base_link", short=True))
    elif case in ("encoding", "short image"):
        images = [mk.image(LIDAR_STAMPS[k] - 5_000_000, k) for k in range(3)]
        images[1] = mk.image(LIDAR_STAMPS[1] - 5_000_000, 1, **({"encoding": "yuv422"} if case == "encoding"
                                                                 else {"short": True}))
        extra["__sensing__camera__front__image_raw"] = [(LIDAR_STAMPS[k] - 5_000_000, images[k]) for k in range(3)]
        topics = BagTopics(objects="", command="")
    elif case == "backwards":
        clouds[2] = (LIDAR_STAMPS[2], mk.cloud(LIDAR_STAMPS[0] - 1, 2, frame="base_link"))
    elif case == "no mount":
        clouds[0] = (clouds[0][0], mk.cloud(LIDAR_STAMPS[0], 0))  # in "velodyne", and no /tf_static
    elif case == "command":
        extra["__plop__navigation__command"] = [(T0, mk.command("fly"))]
        topics = BagTopics(camera="", objects="")
    mk.close()
    path = _topic_bag(tmp_path, "bad", **extra)
    error = BagMessageError if case in ("no z", "short cloud", "encoding", "short image", "backwards", "command") else BagError
    with pytest.raises(error, match=match):
        with BagReader(path, topics) as reader:
            list(reader.frames())


@pytest.mark.parametrize("damage", ["truncated", "corrupt"])
def test_damaged_mcap_is_refused(tmp_path: Path, damage: str) -> None:
    path = analytic_bag(tmp_path / "drive", sweeps=6)
    mcap = next(path.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 3: len(data) // 3 + 4096] = bytes(range(256)) * 16
    broken = tmp_path / f"{damage}.mcap"
    broken.write_bytes(bytes(data))
    # A cut file fails in the reader; bytes overwritten inside a chunk fail the message they land in.
    expected = (rf"bag {broken}: .*truncated, corrupt or not a rosbag2" if damage == "truncated" else
                rf"(bag {broken}: .*truncated, corrupt or not a rosbag2|message \d+ \(.*\): cannot be deserialised "
                rf".*the message is corrupt)")
    with pytest.raises(BagError, match=expected):
        with BagReader(broken) as reader:
            list(reader.frames())


def test_pointcloud_reads_big_endian_float64_points() -> None:
    m = msgs.messages()
    t = m.types
    pts = np.array([[1.5, -2.0, 0.75], [1e3, 3.0, -1.0]])
    data = np.zeros((2, 32), np.uint8)
    data[:, 8:32] = pts.astype(">f8").view(np.uint8).reshape(2, 24)
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=8 + 8 * i, datatype=8, count=1) for i, n in enumerate("xyz")]
    msg = t[msgs.POINT_CLOUD](header=m.header(0, "base_link"), height=1, width=2, fields=fields, is_bigendian=True,
                              point_step=32, row_step=64, data=data.reshape(-1), is_dense=True)
    out = pointcloud(msg, ("/l", 0, msgs.POINT_CLOUD))
    np.testing.assert_array_equal(out, np.column_stack([pts, np.zeros(2)]).astype(np.float32))


# -- replaying into an MCAP ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import bundle_factory

    if not bundle_factory._has_plop_export():
        pytest.skip("plop_export is not importable: no bundle to replay with")
    return bundle_factory.make_bundle(tmp_path_factory.mktemp("bundle"), variant="full")


def test_replay_writes_an_mcap_foxglove_reads(tmp_path: Path, tiny_bundle: Path) -> None:
    mcap_ros2 = pytest.importorskip("mcap_ros2.reader")
    from plop_runtime import Predictor
    from plop_runtime.rosbag.predictions import read_prediction_bag, to_ego_frame
    from plop_runtime.rosbag.replay import replay_bag

    bag = analytic_bag(tmp_path / "drive", sweeps=24)
    out = tmp_path / "out" / "drive.mcap"
    with Predictor.from_bundle(tiny_bundle, threads=1) as predictor:
        summary = replay_bag(predictor, bag, out)
        predictor.reset()
        with BagReader(bag) as reader:
            reference = [(item, predictor.step(item.frame)) for item in reader.frames()]
    assert summary["frames"] == 24 and summary["scene"] == "drive" and out.is_file()
    assert not list(out.parent.glob(".*partial*"))

    decoded: dict[str, list] = {}
    for message in mcap_ros2.read_ros2_messages(str(out)):
        assert message.schema.encoding == "ros2msg"
        decoded.setdefault(message.channel.topic, []).append(message)
    # The input topics are all there, message for message.
    with BagReader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.all_connections}
    for topic, count in counts.items():
        assert len(decoded[topic]) == count, topic
    assert len(decoded["/tf"]) == 24  # the input had no /tf: the ego's pose is added for the viewers
    for topic in ("/plop/prediction/objects", "/plop/prediction/ego", "/plop/prediction/markers", "/plop/prediction/health"):
        assert len(decoded[topic]) == 24, topic
    for (item, pred), objs, ego, markers, health in zip(reference, decoded["/plop/prediction/objects"],
                                                         decoded["/plop/prediction/ego"],
                                                         decoded["/plop/prediction/markers"],
                                                         decoded["/plop/prediction/health"]):
        stamp = item.stamp_ns
        assert objs.log_time_ns == stamp and objs.ros_msg.header.stamp.sec * SEC + objs.ros_msg.header.stamp.nanosec == stamp
        assert objs.ros_msg.header.frame_id == "map"
        (e,) = ego.ros_msg.objects
        assert bytes(e.object_id.uuid) == bytes(16) and e.classification[0].label == 1
        assert len(objs.ros_msg.objects) == len(pred.neighbours) == 2
        for obj, agent in zip([e] + list(objs.ros_msg.objects), pred.agents()):
            paths = obj.kinematics.predicted_paths
            assert len(paths) == 12 and all(len(p.path) == 41 for p in paths)
            assert all(p.time_step.sec == 0 and p.time_step.nanosec == 100_000_000 for p in paths)
            np.testing.assert_allclose([p.confidence for p in paths], agent.pi, rtol=1e-6)
            xy = np.array([[(q.position.x, q.position.y) for q in p.path] for p in paths])  # (K, 41, 2)
            local = world_to_ego(xy, item.frame.ego_pose)
            np.testing.assert_allclose(local[:, 1:], agent.means, atol=1e-9)  # t = dt .. 4 s: the means
            np.testing.assert_allclose(local[:, 0], np.broadcast_to(agent.origin, (12, 2)), atol=1e-9)  # t = 0
            init = obj.kinematics.initial_pose_with_covariance.pose.position
            np.testing.assert_allclose(world_to_ego(np.array([init.x, init.y]), item.frame.ego_pose), agent.origin,
                                       atol=1e-9)
        by_uuid = {bytes(o.object_id.uuid): o for o in objs.ros_msg.objects}
        assert set(by_uuid) == {UUIDS[0], UUIDS[1]}  # the car and the bus, nearest first; not the pedestrian
        car = by_uuid[UUIDS[0]]
        assert car.existence_probability == pytest.approx(0.9)
        assert [c.label for c in car.classification] == [1, 0] and car.shape.dimensions.x == pytest.approx(4.5)
        mk = markers.ros_msg.markers
        assert mk[0].action == 3 and len(mk) == 1 + 3 * 12
        assert [x.ns for x in mk[1:13]] == ["plop/ego"] * 12 and [x.id for x in mk[1:13]] == list(range(12))
        np.testing.assert_allclose([x.scale.x for x in mk[1:13]], 0.05 + 0.95 * pred.ego.pi, rtol=1e-9)
        (status,) = health.ros_msg.status
        level = {True: 0, False: 1}[pred.health.ok]
        assert status.level == level and status.name == "plop_runtime: prediction"
        assert ("warmup" in status.message) == ("warmup" in pred.health.degraded)
    info = [json.loads(m.ros_msg.data) for m in decoded["/plop/prediction/info"]]
    assert [i["kind"] for i in info] == ["run", "summary"] and info[0]["format"] == "plop-bag-predictions"
    assert info[1]["frames_predicted"] == 24 and info[1]["reading"]["objects_not_vehicles"] == 24

    read_info, sweeps = read_prediction_bag(out)
    assert read_info["scene"] == "drive" and [s.stamp_ns for s in sweeps] == LIDAR_STAMPS
    for sweep, (_, pred) in zip(sweeps, reference):
        for (name, pi, xy), agent in zip(to_ego_frame(sweep, pred.times, "test"), pred.agents()):
            assert name == agent.agent
            np.testing.assert_allclose(xy, agent.means, atol=1e-9)
            np.testing.assert_allclose(pi, agent.pi, rtol=1e-6)


def test_failed_replay_writes_nothing(tmp_path: Path, tiny_bundle: Path) -> None:
    """A bad message late in the bag: no file, no partial folder, an older output left as it was."""
    from plop_runtime import Predictor
    from plop_runtime.rosbag.replay import replay_bag

    bag = analytic_bag(tmp_path / "drive", sweeps=12, break_at={"cloud": (9, {"drop": "y"})})
    out = tmp_path / "out.mcap"
    out.write_bytes(b"an earlier run")
    with Predictor.from_bundle(tiny_bundle, threads=1) as predictor:
        with pytest.raises(BagMessageError, match=r"/sensing/lidar/top/pointcloud message 9 .*no field y"):
            replay_bag(predictor, bag, out)
        assert out.read_bytes() == b"an earlier run"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["drive", "out.mcap"]
        with pytest.raises(BagError, match=r"none of its 3 sweeps .* could be predicted \(3 had no ego pose"):
            replay_bag(predictor, _topic_bag(tmp_path, "late", __sensing__lidar__top__pointcloud=[
                (T0 + 5 * SEC + k, BagMaker(tmp_path / f"f{k}").cloud(T0 + 5 * SEC + k * 100_000_000, k, "base_link"))
                for k in range(3)]), tmp_path / "late.mcap", LIDAR_ONLY)
        assert not (tmp_path / "late.mcap").exists()


def test_the_lean_runtime_does_not_import_rosbags_or_dask() -> None:
    code = ("import sys, plop_runtime, plop_runtime.tools.predict_cli, plop_runtime.rosbag, plop_runtime.tools.fleet\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'rosbags', 'dask', 'distributed', 'ruamel'}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
    blocked = ("import sys\nclass B:\n    def find_spec(self, name, path=None, target=None):\n"
               "        if name.split('.')[0] == 'rosbags': raise ImportError('blocked', name=name)\n"
               "sys.meta_path.insert(0, B())\nfrom plop_runtime.rosbag.reader import BagReader\n"
               "from plop_runtime.rosbag.errors import BagSupportError\ntry:\n    BagReader('x.mcap')\n"
               "except BagSupportError as e:\n    print(e)\n")
    done = subprocess.run([sys.executable, "-c", blocked], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "pip install 'plop-runtime[rosbag]'" in done.stdout
