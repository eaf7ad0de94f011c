"""CDR (little-endian, XCDR1 as ROS 2 writes it) encoders for the log's message types.

mcap-ros2-support encodes any message from its definition at run time, at about 12 us a
message; the recorder writes two messages per frame at tens of thousands of frames a second,
so these fixed encoders do the same job (tests hold them byte-equal to mcap-ros2-support's).
"""

from __future__ import annotations

import functools
import struct

ENCAPSULATION = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_F64 = struct.Struct("<d")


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

    def header(self, value: dict) -> None:
        self.time(value["stamp"])
        self.string(value["frame_id"])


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


def joint_state(message: dict) -> bytes:
    out = _Buffer()
    out.header(message["header"])
    out.strings(message["name"])
    out.f64s(message["position"])
    out.f64s(message["velocity"])
    out.f64s(message["effort"])
    return bytes(out.data)


def pose_stamped(message: dict) -> bytes:
    out = _Buffer()
    out.header(message["header"])
    pose = message["pose"]
    for key in ("x", "y", "z"):
        out.f64(pose["position"][key])
    for key in ("x", "y", "z", "w"):
        out.f64(pose["orientation"][key])
    return bytes(out.data)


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
}
