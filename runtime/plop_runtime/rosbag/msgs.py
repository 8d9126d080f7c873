"""Message definitions and the rosbags type store the bag path reads and writes with.

The standard messages (sensor_msgs, nav_msgs, tf2_msgs, geometry_msgs, visualization_msgs,
diagnostic_msgs, std_msgs, unique_identifier_msgs) come from rosbags' ROS 2 Humble store (Autoware's
reference distribution). Autoware's perception messages are not in it: :data:`AUTOWARE_MSGS` writes
the ones this project needs, field for field as ``autoware_perception_msgs`` documents them from
autoware_msgs release 1.1.0 on (checked against 1.12.0): ``PredictedObject`` with ``object_id``
(unique_identifier_msgs/UUID), ``existence_probability`` and a ``classification`` array, unbounded
``predicted_paths`` and ``path`` sequences, and the classification labels 0-11 (8-11 were added in
1.7.0; this project writes 0-7 only, which every 1.x reader knows). The pre-1.1 form (``id`` and a
single ``classification``) serialises differently and is not read.

``plop_msgs/msg/ObjectStates`` is this project's one extension: the runtime's parked / stopped /
dynamic state per tracked object, which Autoware's messages do not carry (``plop-data to-bag``
writes it so a drive log's states survive the round trip; a bag without it derives the state from
``TrackedObjectKinematics.is_stationary``).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from ..config import AGENT_CLASSES
from .errors import ROSBAG_EXTRA, BagSupportError

_PERCEPTION = "autoware_perception_msgs/msg/"

AUTOWARE_MSGS: dict[str, str] = {
    _PERCEPTION + "ObjectClassification": """
uint8 UNKNOWN=0
uint8 CAR=1
uint8 TRUCK=2
uint8 BUS=3
uint8 TRAILER=4
uint8 MOTORCYCLE=5
uint8 BICYCLE=6
uint8 PEDESTRIAN=7
uint8 ANIMAL=8
uint8 HAZARD=9
uint8 OVER_DRIVABLE=10
uint8 UNDER_DRIVABLE=11
uint8 label
float32 probability
""",
    _PERCEPTION + "Shape": """
uint8 BOUNDING_BOX=0
uint8 CYLINDER=1
uint8 POLYGON=2
uint8 type
geometry_msgs/Polygon footprint
geometry_msgs/Vector3 dimensions
""",
    _PERCEPTION + "PredictedPath": """
geometry_msgs/Pose[] path
builtin_interfaces/Duration time_step
float32 confidence
""",
    _PERCEPTION + "PredictedObjectKinematics": """
geometry_msgs/PoseWithCovariance initial_pose_with_covariance
geometry_msgs/TwistWithCovariance initial_twist_with_covariance
geometry_msgs/AccelWithCovariance initial_acceleration_with_covariance
PredictedPath[] predicted_paths
""",
    _PERCEPTION + "PredictedObject": """
unique_identifier_msgs/UUID object_id
float32 existence_probability
ObjectClassification[] classification
PredictedObjectKinematics kinematics
Shape shape
""",
    _PERCEPTION + "PredictedObjects": """
std_msgs/Header header
PredictedObject[] objects
""",
    _PERCEPTION + "TrackedObjectKinematics": """
uint8 UNAVAILABLE=0
uint8 SIGN_UNKNOWN=1
uint8 AVAILABLE=2
geometry_msgs/PoseWithCovariance pose_with_covariance
geometry_msgs/TwistWithCovariance twist_with_covariance
geometry_msgs/AccelWithCovariance acceleration_with_covariance
uint8 orientation_availability
bool is_stationary
""",
    _PERCEPTION + "TrackedObject": """
unique_identifier_msgs/UUID object_id
float32 existence_probability
ObjectClassification[] classification
TrackedObjectKinematics kinematics
Shape shape
""",
    _PERCEPTION + "TrackedObjects": """
std_msgs/Header header
TrackedObject[] objects
""",
    "plop_msgs/msg/ObjectStates": """
uint8 PARKED=0
uint8 STOPPED=1
uint8 DYNAMIC=2
std_msgs/Header header
unique_identifier_msgs/UUID[] object_ids
uint8[] states
""",
}

# The message types each configured input may carry.
PREDICTED_OBJECTS = _PERCEPTION + "PredictedObjects"
TRACKED_OBJECTS = _PERCEPTION + "TrackedObjects"
OBJECT_STATES = "plop_msgs/msg/ObjectStates"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"
UINT8 = "std_msgs/msg/UInt8"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

# Autoware ObjectClassification labels -> the runtime's agent classes (AGENT_CLASSES); labels absent
# here (UNKNOWN, PEDESTRIAN, ANIMAL, HAZARD, OVER_/UNDER_DRIVABLE) are not vehicles: not given to the model.
LABELS = ("UNKNOWN", "CAR", "TRUCK", "BUS", "TRAILER", "MOTORCYCLE", "BICYCLE", "PEDESTRIAN", "ANIMAL", "HAZARD",
          "OVER_DRIVABLE", "UNDER_DRIVABLE")
LABEL_TO_CLASS = {1: AGENT_CLASSES.index("car"), 2: AGENT_CLASSES.index("truck"), 3: AGENT_CLASSES.index("truck"),
                  4: AGENT_CLASSES.index("truck"), 5: AGENT_CLASSES.index("two_wheeler"),
                  6: AGENT_CLASSES.index("two_wheeler")}
# The runtime's classes -> the label written (to-bag, and a prediction without the input's classification).
CLASS_TO_LABEL = {AGENT_CLASSES.index("two_wheeler"): 5, AGENT_CLASSES.index("car"): 1,
                  AGENT_CLASSES.index("truck"): 2}


def require_rosbags() -> Any:
    """The ``rosbags`` package, or BagSupportError saying how to install it."""
    try:
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError as exc:
        raise BagSupportError(f"reading or writing ROS 2 bags needs the rosbags package ({exc}): "
                              f"{ROSBAG_EXTRA}") from None
    return rosbags


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Humble type store with :data:`AUTOWARE_MSGS` registered (built once per process)."""
    require_rosbags()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in AUTOWARE_MSGS.items():
        types.update(get_types_from_msg(text.strip() + "\n", name))
    store.register(types)
    return store


_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


class Messages:
    """Message instances of the type store with every field not given at its zero value.

    ``make("visualization_msgs/msg/Marker", ns="plop", points=[...])`` builds the nested defaults
    (zeros, empty strings and sequences, zero arrays) the writers need not spell out; the helpers
    below are the few composite values both writers use.
    """

    def __init__(self, store: Any) -> None:
        self.store = store
        self.types = store.types

    def make(self, typename: str, **values: Any) -> Any:
        from rosbags.typesys.base import Nodetype

        defs = self.store.fielddefs[typename][1]
        args: dict[str, Any] = {}
        for name, (kind, desc) in defs:
            if name in values:
                args[name] = values[name]
            elif kind == Nodetype.NAME:
                args[name] = self.make(desc)
            elif kind == Nodetype.BASE:
                args[name] = "" if desc[0] == "string" else (False if desc[0] == "bool" else 0)
            else:  # ARRAY (fixed size) or SEQUENCE of a base type or of messages
                (sub_kind, sub), size = desc
                if sub_kind == Nodetype.BASE and sub[0] in _NUMPY:
                    args[name] = np.zeros(size if kind == Nodetype.ARRAY else 0, _NUMPY[sub[0]])
                elif kind == Nodetype.ARRAY:
                    args[name] = [self.make(sub) if sub_kind == Nodetype.NAME else "" for _ in range(size)]
                else:
                    args[name] = []
        unknown = set(values) - {n for n, _ in defs}
        if unknown:
            raise TypeError(f"{typename} has no field(s) {sorted(unknown)}")
        return self.types[typename](**args)

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        return self.types["std_msgs/msg/Header"](stamp=self.time(stamp_ns), frame_id=frame_id)

    def time(self, stamp_ns: int) -> Any:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def duration(self, seconds: float) -> Any:
        sec, nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)
        return self.types["builtin_interfaces/msg/Duration"](sec=sec, nanosec=nanosec)

    def pose(self, x: float, y: float, z: float, yaw: float) -> Any:
        t = self.types
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw)))

    def vector3(self, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
        return self.types["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def uuid(self, raw: bytes) -> Any:
        return self.types["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(bytes(raw), np.uint8).copy())

    def serialize(self, message: Any) -> bytes:
        return bytes(self.store.serialize_cdr(message, message.__msgtype__))


@functools.lru_cache(maxsize=1)
def messages() -> Messages:
    """The :class:`Messages` of :func:`typestore` (one per process)."""
    return Messages(typestore())
