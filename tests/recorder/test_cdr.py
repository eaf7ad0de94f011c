"""The recorder's fixed CDR encoders write exactly what mcap-ros2-support writes, and its fixed decoders
read exactly what mcap-ros2-support reads."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Channel, Schema
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from recorder.batch import MessageBatch
from recorder.cdr import ENCODERS
from recorder.cdr_decode import DECODERS, FLOAT_BLOCKS, MAX_LAYOUTS, decode_columns, decoder_for, joint_state
from recorder.log_format import SCHEMAS

text = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)
stamp = st.fixed_dictionaries({"sec": st.integers(-(2**31), 2**31 - 1), "nanosec": st.integers(0, 2**32 - 1)})
header = st.fixed_dictionaries({"stamp": stamp, "frame_id": text})
number = st.floats(allow_nan=False)
single = st.floats(allow_nan=False, width=32)
xyz = st.fixed_dictionaries({k: number for k in "xyz"})
xyzw = st.fixed_dictionaries({k: number for k in "xyzw"})
color = st.fixed_dictionaries({k: single for k in "rgba"})
MARKER = st.fixed_dictionaries(
    {
        "header": header,
        "ns": text,
        "id": st.integers(-(2**31), 2**31 - 1),
        "type": st.integers(0, 11),
        "action": st.sampled_from([0, 2, 3]),
        "pose": st.fixed_dictionaries({"position": xyz, "orientation": xyzw}),
        "scale": xyz,
        "color": color,
        "lifetime": stamp,
        "frame_locked": st.booleans(),
        "points": st.lists(xyz, max_size=3),
        "colors": st.lists(color, max_size=2),
        "texture_resource": text,
        "texture": st.fixed_dictionaries({"header": header, "format": text, "data": st.binary(max_size=9)}),
        "uv_coordinates": st.lists(st.fixed_dictionaries({"u": single, "v": single}), max_size=2),
        "text": text,
        "mesh_resource": text,
        "mesh_file": st.fixed_dictionaries({"filename": text, "data": st.binary(max_size=9)}),
        "mesh_use_embedded_materials": st.booleans(),
    }
)
MESSAGES = {
    "cablesquad_msgs/msg/RawFrame": st.fixed_dictionaries(
        {"receive_stamp": stamp, "transport": text, "sender": text, "reason": text, "data": st.binary(max_size=80)}
    ),
    "sensor_msgs/msg/JointState": st.fixed_dictionaries(
        {
            "header": header,
            "name": st.lists(text, max_size=3),
            "position": st.lists(number, max_size=3),
            "velocity": st.lists(number, max_size=2),
            "effort": st.lists(number, max_size=2),
        }
    ),
    "geometry_msgs/msg/PoseStamped": st.fixed_dictionaries(
        {
            "header": header,
            "pose": st.fixed_dictionaries({"position": xyz, "orientation": xyzw}),
        }
    ),
    "diagnostic_msgs/msg/DiagnosticArray": st.fixed_dictionaries(
        {
            "header": header,
            "status": st.lists(
                st.fixed_dictionaries(
                    {
                        "level": st.integers(0, 3),
                        "name": text,
                        "message": text,
                        "hardware_id": text,
                        "values": st.lists(st.fixed_dictionaries({"key": text, "value": text}), max_size=3),
                    }
                ),
                max_size=3,
            ),
        }
    ),
    "tf2_msgs/msg/TFMessage": st.fixed_dictionaries(
        {
            "transforms": st.lists(
                st.fixed_dictionaries(
                    {
                        "header": header,
                        "child_frame_id": text,
                        "transform": st.fixed_dictionaries({"translation": xyz, "rotation": xyzw}),
                    }
                ),
                max_size=3,
            )
        }
    ),
    "visualization_msgs/msg/MarkerArray": st.fixed_dictionaries({"markers": st.lists(MARKER, max_size=3)}),
}


@pytest.mark.parametrize("name", list(SCHEMAS))
def test_encoder_matches_the_reference_and_decodes(name):
    reference = serialize_dynamic(name, SCHEMAS[name])[name]
    decoder = DecoderFactory().decoder_for("cdr", Schema(id=1, name=name, encoding="ros2msg", data=SCHEMAS[name].encode()))

    @settings(max_examples=200, deadline=None)
    @given(MESSAGES[name])
    def check(message):
        ours = ENCODERS[name](message)
        assert ours == reference(message)
        decoder(ours)

    check()


def plain(value):
    """A decoded message as nested dicts and lists, whichever decoder made it."""
    if hasattr(value, "_asdict"):
        return {k: plain(v) for k, v in value._asdict().items()}
    if hasattr(value, "__slots__") and not isinstance(value, (str, bytes)):
        return {k: plain(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def schema_of(name: str, text: str | None = None) -> Schema:
    return Schema(id=1, name=name, encoding="ros2msg", data=(SCHEMAS[name] if text is None else text).encode())


@pytest.mark.parametrize("name", list(DECODERS))
def test_fixed_decoder_reads_what_mcap_ros2_support_reads(name):
    encode = serialize_dynamic(name, SCHEMAS[name])[name]
    reference = DecoderFactory().decoder_for("cdr", schema_of(name))
    ours = decoder_for(Channel(1, "/t", "cdr", 1, {}), schema_of(name), DecoderFactory())

    @settings(max_examples=200, deadline=None)
    @given(MESSAGES[name])
    def check(message):
        data = encode(message)
        decoded = ours(data)
        assert type(decoded) is not type(reference(data))  # the fixed decoder, not the dynamic one
        assert plain(decoded) == plain(reference(data))

    check()


def test_a_foreign_definition_or_a_big_endian_message_goes_to_mcap_ros2_support():
    name = "geometry_msgs/msg/PoseStamped"
    channel = Channel(1, "/t", "cdr", 1, {})
    foreign = decoder_for(channel, schema_of(name, SCHEMAS[name].replace("float64 w 1", "float64 w")), DecoderFactory())
    big_endian = b"\x00\x00\x00\x00" + struct.pack(">iII", 7, 8, 2) + b"a\x00" + bytes(2) + struct.pack(">7d", *range(7))
    decoded = decoder_for(channel, schema_of(name), DecoderFactory())(big_endian)
    assert isinstance(decoded, SimpleNamespace) and isinstance(foreign(big_endian), SimpleNamespace)
    assert (decoded.header.stamp.sec, decoded.header.frame_id, decoded.pose.orientation.w) == (7, "a", 6.0)
    assert decoder_for(Channel(1, "/t", "json", 1, {}), schema_of(name), DecoderFactory()) is None


def test_columns_of_many_layouts_read_what_each_message_holds():
    """JointStates of 40 sources with names of one length (40 layouts of one message length, past
    MAX_LAYOUTS) and three of one source: each message's stamp, names and positions as decoded alone."""
    encode = ENCODERS["sensor_msgs/msg/JointState"]
    names = [f"j{k:02d}" for k in range(40)] + ["j00"] * 3
    messages = [
        {
            "header": {"stamp": {"sec": 7 + k, "nanosec": 1000 * k}, "frame_id": "src"},
            "name": [name],
            "position": [0.5 * k],
            "velocity": [],
            "effort": [],
        }
        for k, name in enumerate(names)
    ]
    batch = MessageBatch.joined([(1, 0, encode(m)) for m in messages])
    block = FLOAT_BLOCKS["sensor_msgs/msg/JointState"]
    seen = {}
    for rows, template, stamps, values in decode_columns(batch.buffer, batch.starts, batch.lengths, block, joint_state):
        for row, stamp, value in zip(rows.tolist(), stamps.tolist(), values.tolist()):
            seen[row] = (template.name, stamp, value)
    assert MAX_LAYOUTS < 40 and sorted(seen) == list(range(len(messages)))
    for k, message in enumerate(messages):
        stamp = message["header"]["stamp"]
        assert seen[k] == (message["name"], stamp["sec"] * 1_000_000_000 + stamp["nanosec"], message["position"])
