"""The log format (docs/log-format.md): topics, ROS 2 message definitions, metadata names.

Logs are MCAP with the ros2 profile and CDR-encoded messages, so Foxglove and ROS 2 tools open
them; the message definitions travel inside each file.
"""

from __future__ import annotations

import math

import numpy as np

from kinematics.names import INPUTS
from recorder.wire import SOURCES, Kind

FORMAT_VERSION = "3"  # run metadata `log_format` of every log written (docs/log-format.md); 2: RawFrame.sender; 3: /tf_static

TOPIC_RAW = "/squad/raw"
TOPIC_REJECTED = "/squad/rejected"
TOPIC_JOINTS = "/squad/joint_states"
TOPIC_REFERENCE = "/squad/reference_pose"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_EVENTS = "/squad/events"
TOPIC_ESTIMATED = "/squad/estimated_pose"
TOPIC_NETWORK = "/squad/network_pose"
TOPIC_ESTIMATOR_STATUS = "/squad/estimator_status"  # `recorder record --estimate`: each live sample's verdict and residual
TOPIC_TF_STATIC = "/tf_static"  # the frames poses are in, once at the start of every file (static_transforms)
TOPIC_SCENE = "/squad/scene"  # replay output: stay cables, anchors, driving cables and platform outlines per sample

JOINT_NAMES = INPUTS  # the joints of every JointState message, in this order

METADATA_RUN = "run"
METADATA_END = "run_end"
ATTACHMENT_ROBOT = "robot.yaml"

_SEPARATOR = "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_MARKER = (
    "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\n"
    "int32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\n"
    "int32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
    "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
    "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\n"
    "geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n"
    "sensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n"
    "string mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n"
)  # ROS 2 Humble and Jazzy's visualization_msgs/msg/Marker, comments left out


def _definition(body: str, *dependencies: tuple[str, str]) -> str:
    return body + "".join(f"{_SEPARATOR}MSG: {name}\n{text}" for name, text in dependencies)


SCHEMAS = {
    "cablesquad_msgs/msg/RawFrame": _definition(
        "# One datagram or stream slice exactly as received, with the recorder's receive time and its sender (host:port).\n"
        "builtin_interfaces/Time receive_stamp\n"
        "string transport\n"
        "string sender\n"
        "string reason\n"
        "uint8[] data\n",
        ("builtin_interfaces/Time", _TIME),
    ),
    "sensor_msgs/msg/JointState": _definition(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
    ),
    "geometry_msgs/msg/PoseStamped": _definition(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Pose", _POSE),
        ("geometry_msgs/Point", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
    ),
    "diagnostic_msgs/msg/DiagnosticArray": _definition(
        "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n",
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        (
            "diagnostic_msgs/DiagnosticStatus",
            "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\n"
            "string hardware_id\ndiagnostic_msgs/KeyValue[] values\n",
        ),
        ("diagnostic_msgs/KeyValue", "string key\nstring value\n"),
    ),
    "tf2_msgs/msg/TFMessage": _definition(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n"),
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Transform", "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"),
        ("geometry_msgs/Vector3", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
    ),
    "visualization_msgs/msg/MarkerArray": _definition(
        "visualization_msgs/Marker[] markers\n",
        ("visualization_msgs/Marker", _MARKER),
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Pose", _POSE),
        ("geometry_msgs/Point", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
        ("geometry_msgs/Vector3", _POINT),
        ("std_msgs/ColorRGBA", "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"),
        ("builtin_interfaces/Duration", _TIME),
        ("sensor_msgs/CompressedImage", "std_msgs/Header header\nstring format\nuint8[] data\n"),
        ("visualization_msgs/UVCoordinate", "float32 u\nfloat32 v\n"),
        ("visualization_msgs/MeshFile", "string filename\nuint8[] data\n"),
    ),
}

TOPIC_SCHEMAS = {
    TOPIC_RAW: "cablesquad_msgs/msg/RawFrame",
    TOPIC_REJECTED: "cablesquad_msgs/msg/RawFrame",
    TOPIC_JOINTS: "sensor_msgs/msg/JointState",
    TOPIC_REFERENCE: "geometry_msgs/msg/PoseStamped",
    TOPIC_DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    TOPIC_EVENTS: "diagnostic_msgs/msg/DiagnosticArray",
}
STATIC_TOPIC_SCHEMAS = {TOPIC_TF_STATIC: "tf2_msgs/msg/TFMessage"}  # what `recorder record` and `replay run` add
LIVE_TOPIC_SCHEMAS = {  # the topics `recorder record --estimate` adds
    TOPIC_ESTIMATED: "geometry_msgs/msg/PoseStamped",
    TOPIC_ESTIMATOR_STATUS: "diagnostic_msgs/msg/DiagnosticArray",
}


# Replay output (`replay run`): the cascade's pose where it converged, the network's guess, and
# the reference copied over, so one file overlays all three in Foxglove. Every pose is in the one
# frame {g} of the stay cables' base (POSE_FRAME); which estimate a pose is, its topic says.
POSE_FRAME = "squad_base"
ESTIMATE_TOPIC_SCHEMAS = {
    **{topic: "geometry_msgs/msg/PoseStamped" for topic in (TOPIC_ESTIMATED, TOPIC_NETWORK, TOPIC_REFERENCE)},
    **STATIC_TOPIC_SCHEMAS,
    TOPIC_SCENE: "visualization_msgs/msg/MarkerArray",
}
# A field log's reference poses name their source, the tracker, as frame_id; the tracker reports poses in {g}, so
# /tf_static puts each tracker's frame at POSE_FRAME, unmoved.
TRACKER_FRAMES = tuple(source.name for source in SOURCES.values() if source.kind is Kind.TRACKER)


def pose_message(stamp_ns_: int, frame_id: str, x: float, y: float, phi: float) -> dict:
    """geometry_msgs/PoseStamped of a planar pose: position (x, y, 0), rotation by phi about z."""
    return {
        "header": {"stamp": stamp(stamp_ns_), "frame_id": frame_id},
        "pose": {
            "position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(phi / 2), "w": math.cos(phi / 2)},
        },
    }


def pose_floats(poses: np.ndarray) -> np.ndarray:
    """Planar poses (n, 3) as the float64s of geometry_msgs/Pose (n, 7), as `pose_message` places one."""
    half = poses[:, 2] / 2
    zeros = np.zeros(len(poses))
    return np.column_stack([poses[:, 0], poses[:, 1], zeros, zeros, zeros, np.sin(half), np.cos(half)])


def static_transforms(stamp_ns_: int) -> dict:
    """tf2_msgs/TFMessage of the frames poses are in: each of TRACKER_FRAMES is POSE_FRAME, unmoved."""
    identity = {"translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    header = {"stamp": stamp(stamp_ns_), "frame_id": POSE_FRAME}
    return {"transforms": [{"header": header, "child_frame_id": frame, "transform": identity} for frame in TRACKER_FRAMES]}


def stamp(ns: int) -> dict:
    """builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def stamp_ns(value) -> int:
    """Integer nanoseconds from a decoded builtin_interfaces/Time."""
    return value.sec * 1_000_000_000 + value.nanosec
