"""The recorder's fixed CDR encoders write exactly what mcap-ros2-support writes."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Schema
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from recorder.cdr import ENCODERS
from recorder.log_format import SCHEMAS

text = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)
stamp = st.fixed_dictionaries({"sec": st.integers(-(2**31), 2**31 - 1), "nanosec": st.integers(0, 2**32 - 1)})
header = st.fixed_dictionaries({"stamp": stamp, "frame_id": text})
number = st.floats(allow_nan=False)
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
            "pose": st.fixed_dictionaries(
                {
                    "position": st.fixed_dictionaries({k: number for k in "xyz"}),
                    "orientation": st.fixed_dictionaries({k: number for k in "xyzw"}),
                }
            ),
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
