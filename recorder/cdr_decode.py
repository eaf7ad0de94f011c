"""Fixed-layout CDR decoders for the log's own message types, the inverse of `recorder.cdr`.

mcap-ros2-support decodes any message from its definition at run time, which is most of the cost
of reading a long log; these read the project's four types with `struct` straight from their
known layout (tests hold them equal to mcap-ros2-support's decoder). Their results have the same
field names, so callers read either alike. A channel whose schema is not exactly one of ours, or a
message that is not little-endian, goes to mcap-ros2-support's decoder.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import numpy as np
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from recorder.log_format import SCHEMAS

_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_POSE = struct.Struct("<7d")
LITTLE_ENDIAN_CDR = 1  # the encapsulation kind byte of CDR_LE


class Time(NamedTuple):
    sec: int
    nanosec: int


class Header(NamedTuple):
    stamp: Time
    frame_id: str


class RawFrame(NamedTuple):
    receive_stamp: Time
    transport: str
    sender: str
    reason: str
    data: bytes


class JointState(NamedTuple):
    header: Header
    name: list[str]
    position: list[float]
    velocity: list[float]
    effort: list[float]


class Point(NamedTuple):
    x: float
    y: float
    z: float


class Quaternion(NamedTuple):
    x: float
    y: float
    z: float
    w: float


class Pose(NamedTuple):
    position: Point
    orientation: Quaternion


class PoseStamped(NamedTuple):
    header: Header
    pose: Pose


class KeyValue(NamedTuple):
    key: str
    value: str


class DiagnosticStatus(NamedTuple):
    level: int
    name: str
    message: str
    hardware_id: str
    values: list[KeyValue]


class DiagnosticArray(NamedTuple):
    header: Header
    status: list[DiagnosticStatus]


def _aligned(pos: int, size: int) -> int:
    """`pos` moved up to a multiple of `size` counted from after the 4-byte encapsulation header."""
    return pos + (-(pos - 4) % size)


def _u32(data: bytes, pos: int) -> tuple[int, int]:
    pos = _aligned(pos, 4)
    return _U32.unpack_from(data, pos)[0], pos + 4


def _string(data: bytes, pos: int) -> tuple[str, int]:
    """A length-prefixed string; a length of 0 or 1 is the empty string (serializers differ)."""
    length, pos = _u32(data, pos)
    text = data[pos : pos + length - 1].decode() if length > 1 else ""
    return text, pos + length


def _strings(data: bytes, pos: int) -> tuple[list[str], int]:
    count, pos = _u32(data, pos)
    out = []
    for _ in range(count):
        text, pos = _string(data, pos)
        out.append(text)
    return out, pos


def _f64s(data: bytes, pos: int) -> tuple[list[float], int]:
    count, pos = _u32(data, pos)
    if not count:
        return [], pos
    pos = _aligned(pos, 8)
    return list(struct.unpack_from(f"<{count}d", data, pos)), pos + 8 * count


def _header(data: bytes) -> tuple[Header, int]:
    """The std_msgs/Header every headed type starts with, and where it ends."""
    stamp = Time(*_TIME.unpack_from(data, 4))
    frame_id, pos = _string(data, 12)
    return Header(stamp, frame_id), pos


def raw_frame(data: bytes) -> RawFrame:
    stamp = Time(*_TIME.unpack_from(data, 4))
    transport, pos = _string(data, 12)
    sender, pos = _string(data, pos)
    reason, pos = _string(data, pos)
    length, pos = _u32(data, pos)
    return RawFrame(stamp, transport, sender, reason, data[pos : pos + length])


def joint_state(data: bytes) -> JointState:
    return _joint_state(data)[0]


def _joint_state(data: bytes) -> tuple[JointState, int]:
    """A JointState and where its positions start."""
    header, pos = _header(data)
    names, pos = _strings(data, pos)
    count, pos = _u32(data, pos)
    at = _aligned(pos, 8) if count else pos
    position = list(struct.unpack_from(f"<{count}d", data, at))
    velocity, pos = _f64s(data, at + 8 * count)
    effort, _ = _f64s(data, pos)
    return JointState(header, names, position, velocity, effort), at


def pose_stamped(data: bytes) -> PoseStamped:
    return _pose_stamped(data)[0]


def _pose_stamped(data: bytes) -> tuple[PoseStamped, int]:
    """A PoseStamped and where its seven float64s start."""
    header, pos = _header(data)
    at = _aligned(pos, 8)
    x, y, z, qx, qy, qz, qw = _POSE.unpack_from(data, at)
    return PoseStamped(header, Pose(Point(x, y, z), Quaternion(qx, qy, qz, qw))), at


def diagnostic_array(data: bytes) -> DiagnosticArray:
    header, pos = _header(data)
    count, pos = _u32(data, pos)
    statuses = []
    for _ in range(count):
        level = data[pos]
        name, pos = _string(data, pos + 1)
        message, pos = _string(data, pos)
        hardware_id, pos = _string(data, pos)
        pairs, pos = _u32(data, pos)
        values = []
        for _ in range(pairs):
            key, pos = _string(data, pos)
            value, pos = _string(data, pos)
            values.append(KeyValue(key, value))
        statuses.append(DiagnosticStatus(level, name, message, hardware_id, values))
    return DiagnosticArray(header, statuses)


DECODERS: dict[str, Callable[[bytes], Any]] = {
    "cablesquad_msgs/msg/RawFrame": raw_frame,
    "sensor_msgs/msg/JointState": joint_state,
    "geometry_msgs/msg/PoseStamped": pose_stamped,
    "diagnostic_msgs/msg/DiagnosticArray": diagnostic_array,
}


def decoder_for(channel: Channel, schema: Schema | None, factory: DecoderFactory) -> Callable[[bytes], Any] | None:
    """The decoder of a channel's messages: ours for a CDR channel whose schema is exactly one of the
    log format's, mcap-ros2-support's for any other ROS 2 schema, None for what neither reads."""
    dynamic = factory.decoder_for(channel.message_encoding, schema) if schema is not None else None
    if dynamic is None or schema is None or not is_ours(schema):
        return dynamic
    fixed = DECODERS[schema.name]

    def decode(data: bytes) -> Any:
        return fixed(data) if data[1] == LITTLE_ENDIAN_CDR else dynamic(data)

    return decode


def is_ours(schema: Schema) -> bool:
    """Whether a schema is exactly one of the log format's, so the fixed layouts apply."""
    return schema.encoding == "ros2msg" and schema.name in DECODERS and schema.data == SCHEMAS[schema.name].encode()


class FloatBlock(NamedTuple):
    """Where a headed type keeps the float64s a reader wants: `locate` decodes a message and says where
    its block starts and how many floats it holds; `floats` takes the same block from a message any
    decoder made."""

    locate: Callable[[bytes], tuple[Any, int, int]]
    floats: Callable[[Any], list[float]]


def _pose_floats(message: Any) -> list[float]:
    p, q = message.pose.position, message.pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _joint_state_located(data: bytes) -> tuple[Any, int, int]:
    message, at = _joint_state(data)
    return message, at, len(message.position)


def _pose_stamped_located(data: bytes) -> tuple[Any, int, int]:
    message, at = _pose_stamped(data)
    return message, at, 7


FLOAT_BLOCKS = {
    "sensor_msgs/msg/JointState": FloatBlock(_joint_state_located, lambda m: list(m.position)),
    "geometry_msgs/msg/PoseStamped": FloatBlock(_pose_stamped_located, _pose_floats),
}
MAX_LAYOUTS = 32  # per message length and batch; past them (a hostile sender's) messages are decoded one by one


class Columns(NamedTuple):
    """Messages of one layout, decoded at once: which of the batch's they are, one of them decoded
    (the frame id, names... they share), their header stamps (ns) and float blocks (n, count)."""

    rows: np.ndarray
    template: Any
    stamps_ns: np.ndarray
    values: np.ndarray


def decode_columns(
    buffer: bytes, starts: np.ndarray, lengths: np.ndarray, block: FloatBlock, decode: Callable[[bytes], Any]
) -> Iterator[Columns]:
    """The messages at `starts` (with `lengths`) of `buffer`, all of one headed type, grouped by layout.
    Two messages of equal length whose bytes are equal but for the stamp and the float block decode
    alike but for those, so each layout is parsed once and its messages' stamps and floats are read as
    arrays. A message that is not little-endian, or past MAX_LAYOUTS, goes through `decode`."""
    for length in np.unique(lengths).tolist():
        rows = np.flatnonzero(lengths == length)
        joined = b"".join([buffer[start : start + length] for start in starts[rows].tolist()])
        data = np.frombuffer(joined, dtype=np.uint8).reshape(len(rows), length)
        left = np.ones(len(rows), dtype=bool)
        for _ in range(MAX_LAYOUTS):
            remaining = np.flatnonzero(left)
            if not len(remaining):
                break
            first = data[remaining[0]].tobytes()
            if first[1] != LITTLE_ENDIAN_CDR:
                yield one_column(rows[remaining[0]], decode(first), block)
                left[remaining[0]] = False
                continue
            template, at, count = block.locate(first)
            end = at + 8 * count
            differs = data != data[remaining[0]]
            differs[:, 4:12] = False  # the stamp
            differs[:, at:end] = False  # the float block
            same = left & ~differs.any(axis=1)
            matched = data[same]
            sec = matched[:, 4:8].copy().view("<i4").ravel().astype(np.int64)
            nanosec = matched[:, 8:12].copy().view("<u4").ravel().astype(np.int64)
            values = matched[:, at:end].copy().view("<f8")
            yield Columns(rows[same], template, sec * 1_000_000_000 + nanosec, values)
            left &= ~same
        for row in np.flatnonzero(left).tolist():
            yield one_column(rows[row], decode(data[row].tobytes()), block)


def one_column(row: int, message: Any, block: FloatBlock) -> Columns:
    """One message decoded by any decoder, as Columns."""
    stamp = message.header.stamp
    values = np.array([block.floats(message)], dtype=float).reshape(1, -1)
    return Columns(np.array([row]), message, np.array([stamp.sec * 1_000_000_000 + stamp.nanosec], dtype=np.int64), values)
