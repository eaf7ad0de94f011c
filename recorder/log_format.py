"""The log format (docs/log-format.md): topics, ROS 2 message definitions, metadata names.

Logs are MCAP with the ros2 profile and CDR-encoded messages, so Foxglove and ROS 2 tools open
them; the message definitions travel inside each file.
"""

from __future__ import annotations

import math

from kinematics.names import INPUTS

FORMAT_VERSION = "2"  # run metadata `log_format` of every log written (docs/log-format.md); 2: RawFrame.sender

TOPIC_RAW = "/squad/raw"
TOPIC_REJECTED = "/squad/rejected"
TOPIC_JOINTS = "/squad/joint_states"
TOPIC_REFERENCE = "/squad/reference_pose"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_EVENTS = "/squad/events"
TOPIC_ESTIMATED = "/squad/estimated_pose"
TOPIC_NETWORK = "/squad/network_pose"
TOPIC_ESTIMATOR_STATUS = "/squad/estimator_status"  # `recorder record --estimate`: each live sample's verdict and residual

JOINT_NAMES = INPUTS  # the joints of every JointState message, in this order

METADATA_RUN = "run"
METADATA_END = "run_end"
ATTACHMENT_ROBOT = "robot.yaml"

_SEPARATOR = "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"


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
        ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"),
        ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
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
}

TOPIC_SCHEMAS = {
    TOPIC_RAW: "cablesquad_msgs/msg/RawFrame",
    TOPIC_REJECTED: "cablesquad_msgs/msg/RawFrame",
    TOPIC_JOINTS: "sensor_msgs/msg/JointState",
    TOPIC_REFERENCE: "geometry_msgs/msg/PoseStamped",
    TOPIC_DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    TOPIC_EVENTS: "diagnostic_msgs/msg/DiagnosticArray",
}
LIVE_TOPIC_SCHEMAS = {  # the topics `recorder record --estimate` adds
    TOPIC_ESTIMATED: "geometry_msgs/msg/PoseStamped",
    TOPIC_ESTIMATOR_STATUS: "diagnostic_msgs/msg/DiagnosticArray",
}


# Replay output (`replay run`): the cascade's pose where it converged, the network's guess, and
# the reference copied over, so one file overlays all three in Foxglove. Every pose is in the one
# frame {g} of the stay cables' base (POSE_FRAME); which estimate a pose is, its topic says.
POSE_FRAME = "squad_base"
ESTIMATE_TOPIC_SCHEMAS = {topic: "geometry_msgs/msg/PoseStamped" for topic in (TOPIC_ESTIMATED, TOPIC_NETWORK, TOPIC_REFERENCE)}


def pose_message(stamp_ns_: int, frame_id: str, x: float, y: float, phi: float) -> dict:
    """geometry_msgs/PoseStamped of a planar pose: position (x, y, 0), rotation by phi about z."""
    return {
        "header": {"stamp": stamp(stamp_ns_), "frame_id": frame_id},
        "pose": {
            "position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(phi / 2), "w": math.cos(phi / 2)},
        },
    }


def stamp(ns: int) -> dict:
    """builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def stamp_ns(value) -> int:
    """Integer nanoseconds from a decoded builtin_interfaces/Time."""
    return value.sec * 1_000_000_000 + value.nanosec
