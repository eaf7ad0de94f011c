"""CDR (little-endian, XCDR1 as ROS 2 writes it) encoders for the log's message types.

mcap-ros2-support encodes any message from its definition at run time, at about 12 us a
message; the recorder writes two messages per frame at tens of thousands of frames a second,
so these fixed encoders do the same job (tests hold them byte-equal to mcap-ros2-support's).
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_F64 = struct.Struct("<d")
_I32 = struct.Struct("<i")
_COLOR = struct.Struct("<4f")


class _Buffer:
    """A CDR body being written; alignment counts from after the encapsulation header."""

    __slots__ = ("data",)

    def __init__(self) -> None:
        self.data = bytearray(ENCAPSULATION)

    def align(self, size: int) -> None:
        pad = -(len(self.data) - 4) % size
        if pad:
            self.data += bytes(pad)

    def u32(self, value: int) -> None:
        self.align(4)
        self.data += _U32.pack(value)

    def time(self, value: dict) -> None:
        self.align(4)
        self.data += _TIME.pack(value["sec"], value["nanosec"])

    def string(self, value: str) -> None:
        encoded = value.encode()
        self.u32(len(encoded) + 1)
        self.data += encoded
        self.data += b"\x00"

    def strings(self, values: list[str]) -> None:
        self.u32(len(values))
        for value in values:
            self.string(value)

    def f64s(self, values: list[float]) -> None:
        self.u32(len(values))
        if values:
            self.align(8)
            self.data += struct.pack(f"<{len(values)}d", *values)

    def f64(self, value: float) -> None:
        self.align(8)
        self.data += _F64.pack(value)

    def i32(self, value: int) -> None:
        self.align(4)
        self.data += _I32.pack(value)

    def octets(self, value: bytes) -> None:
        self.u32(len(value))
        self.data += value

    def xyz(self, value: dict) -> None:
        self.align(8)
        self.data += struct.pack("<3d", value["x"], value["y"], value["z"])

    def xyzw(self, value: dict) -> None:
        self.align(8)
        self.data += struct.pack("<4d", value["x"], value["y"], value["z"], value["w"])

    def color(self, value: dict) -> None:
        self.align(4)
        self.data += _COLOR.pack(value["r"], value["g"], value["b"], value["a"])

    def header(self, value: dict) -> None:
        self.time(value["stamp"])
        self.string(value["frame_id"])


class _Marked(_Buffer):
    """A buffer that notes where each stamp and each float64 lands, for `layout`."""

    __slots__ = ("floats", "stamps")

    def __init__(self) -> None:
        super().__init__()
        self.stamps: list[int] = []
        self.floats: list[int] = []

    def _note(self, count: int) -> None:
        self.align(8)
        self.floats += range(len(self.data), len(self.data) + 8 * count, 8)

    def time(self, value: dict) -> None:
        self.align(4)
        self.stamps.append(len(self.data))
        super().time(value)

    def f64(self, value: float) -> None:
        self._note(1)
        super().f64(value)

    def f64s(self, values: list[float]) -> None:
        self.u32(len(values))
        if values:
            self._note(len(values))
            self.data += struct.pack(f"<{len(values)}d", *values)

    def xyz(self, value: dict) -> None:
        self._note(3)
        super().xyz(value)

    def xyzw(self, value: dict) -> None:
        self._note(4)
        super().xyzw(value)


class Layout(NamedTuple):
    """A message's encoding and where its stamps and float64s lie in it, in the order the encoder writes them, so
    messages of one layout are written as columns (`encode_columns`)."""

    template: bytes
    stamps: np.ndarray
    floats: np.ndarray


def layout(name: str, message: dict) -> Layout:
    """The layout of `message`, a `name` (one of MARKED)."""
    out = _Marked()
    MARKED[name](out, message)
    return Layout(bytes(out.data), np.array(out.stamps, dtype=np.int64), np.array(out.floats, dtype=np.int64))


def encode_columns(shape: Layout, stamps_ns: np.ndarray, floats: np.ndarray) -> list[bytes]:
    """Messages of one layout, its template with each row's stamps (n, stamps, ns) and float64s (n, floats) put in.
    CDR aligns a float64 to 8 and a stamp to 4 bytes from the body's start, so each row's body is viewed as float64s
    and as uint32s, and the values go in by column."""
    length = len(shape.template)
    data = np.zeros((len(stamps_ns), len(ENCAPSULATION) + 8 * -(-(length - len(ENCAPSULATION)) // 8)), dtype=np.uint8)
    data[:, :length] = np.frombuffer(shape.template, dtype=np.uint8)
    body = data[:, len(ENCAPSULATION) :]
    body.view("<f8")[:, (shape.floats - len(ENCAPSULATION)) // 8] = floats
    sec, nanosec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    words = body.view("<u4")
    at = (shape.stamps - len(ENCAPSULATION)) // 4
    words[:, at] = sec.astype("<i4").view("<u4")
    words[:, at + 1] = nanosec
    return [row[:length].tobytes() for row in data]


@functools.lru_cache(maxsize=1024)
def _raw_frame_middle(transport: str, sender: str, reason: str) -> bytes:
    """The bytes between a RawFrame's stamp and its data's length: they depend only on the
    transport, the sender and the reason, so a squad's few are encoded once each (the recorder
    writes one per datagram); bounded, since anyone on the network can send from a new address."""
    out = _Buffer()
    out.time({"sec": 0, "nanosec": 0})
    out.string(transport)
    out.string(sender)
    out.string(reason)
    out.align(4)
    return bytes(out.data[len(ENCAPSULATION) + _TIME.size :])


def raw_frame(message: dict) -> bytes:
    stamp, data = message["receive_stamp"], message["data"]
    middle = _raw_frame_middle(message["transport"], message["sender"], message["reason"])
    return b"".join((ENCAPSULATION, _TIME.pack(stamp["sec"], stamp["nanosec"]), middle, _U32.pack(len(data)), data))


@functools.lru_cache(maxsize=1024)
def _joint_state_parts(frame_id: str, names: tuple[str, ...], count: int) -> tuple[bytes, struct.Struct, bytes]:
    """The bytes of a JointState without velocities or efforts before its positions and after them, and their packer:
    they depend only on the frame, the names and how many positions there are, so a squad's few kinds are encoded once
    each (the recorder writes one per frame); bounded, like `_raw_frame_middle`."""
    out = _Buffer()
    out.header({"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame_id})
    out.strings(list(names))
    out.u32(count)
    if count:
        out.align(8)
    before = bytes(out.data[len(ENCAPSULATION) + _TIME.size :])
    out.data += bytes(8 * count)
    end = len(out.data)
    out.f64s([])
    out.f64s([])
    return before, struct.Struct(f"<{count}d"), bytes(out.data[end:])


def joint_state(message: dict) -> bytes:
    """sensor_msgs/JointState; one without velocities or efforts (the recorder's) from its cached parts."""
    if message["velocity"] or message["effort"]:
        return _joint_state(message)
    header, positions = message["header"], message["position"]
    stamp = header["stamp"]
    before, packer, after = _joint_state_parts(header["frame_id"], tuple(message["name"]), len(positions))
    return b"".join((ENCAPSULATION, _TIME.pack(stamp["sec"], stamp["nanosec"]), before, packer.pack(*positions), after))


def _joint_state(message: dict) -> bytes:
    out = _Buffer()
    out.header(message["header"])
    out.strings(message["name"])
    out.f64s(message["position"])
    out.f64s(message["velocity"])
    out.f64s(message["effort"])
    return bytes(out.data)


def pose_stamped(message: dict) -> bytes:
    out = _Buffer()
    _pose_stamped(out, message)
    return bytes(out.data)


def _pose_stamped(out: _Buffer, message: dict) -> None:
    out.header(message["header"])
    pose = message["pose"]
    for key in ("x", "y", "z"):
        out.f64(pose["position"][key])
    for key in ("x", "y", "z", "w"):
        out.f64(pose["orientation"][key])


def tf_message(message: dict) -> bytes:
    out = _Buffer()
    out.u32(len(message["transforms"]))
    for transform in message["transforms"]:
        out.header(transform["header"])
        out.string(transform["child_frame_id"])
        out.xyz(transform["transform"]["translation"])
        out.xyzw(transform["transform"]["rotation"])
    return bytes(out.data)


def marker_array(message: dict) -> bytes:
    out = _Buffer()
    _marker_array(out, message)
    return bytes(out.data)


def _marker_array(out: _Buffer, message: dict) -> None:
    out.u32(len(message["markers"]))
    for marker in message["markers"]:
        _marker(out, marker)


def _marker(out: _Buffer, marker: dict) -> None:
    out.header(marker["header"])
    out.string(marker["ns"])
    for key in ("id", "type", "action"):
        out.i32(marker[key])
    out.xyz(marker["pose"]["position"])
    out.xyzw(marker["pose"]["orientation"])
    out.xyz(marker["scale"])
    out.color(marker["color"])
    out.time(marker["lifetime"])
    out.data.append(marker["frame_locked"])
    out.u32(len(marker["points"]))
    for point in marker["points"]:
        out.xyz(point)
    out.u32(len(marker["colors"]))
    for color in marker["colors"]:
        out.color(color)
    out.string(marker["texture_resource"])
    texture = marker["texture"]
    out.header(texture["header"])
    out.string(texture["format"])
    out.octets(texture["data"])
    out.u32(len(marker["uv_coordinates"]))
    for uv in marker["uv_coordinates"]:
        out.align(4)
        out.data += struct.pack("<2f", uv["u"], uv["v"])
    out.string(marker["text"])
    out.string(marker["mesh_resource"])
    out.string(marker["mesh_file"]["filename"])
    out.octets(marker["mesh_file"]["data"])
    out.data.append(marker["mesh_use_embedded_materials"])


def diagnostic_array(message: dict) -> bytes:
    out = _Buffer()
    out.header(message["header"])
    out.u32(len(message["status"]))
    for status in message["status"]:
        out.data.append(status["level"])
        out.string(status["name"])
        out.string(status["message"])
        out.string(status["hardware_id"])
        out.u32(len(status["values"]))
        for pair in status["values"]:
            out.string(pair["key"])
            out.string(pair["value"])
    return bytes(out.data)


ENCODERS = {
    "cablesquad_msgs/msg/RawFrame": raw_frame,
    "sensor_msgs/msg/JointState": joint_state,
    "geometry_msgs/msg/PoseStamped": pose_stamped,
    "diagnostic_msgs/msg/DiagnosticArray": diagnostic_array,
    "tf2_msgs/msg/TFMessage": tf_message,
    "visualization_msgs/msg/MarkerArray": marker_array,
}
MARKED: dict[str, Callable[[_Buffer, dict], None]] = {  # the types `layout` knows
    "geometry_msgs/msg/PoseStamped": _pose_stamped,
    "visualization_msgs/msg/MarkerArray": _marker_array,
}
