"""Typed fields of JSON records: present, of their type, a JSON boolean never taken for a number."""

from __future__ import annotations

import pytest

from cablesquad.errors import UserError
from kinematics.records import typed_field

RECORD = {"seed": 3, "robot": {"name": "paper", "hash": None}, "flag": True, "inputs": []}


def test_a_nested_field_of_its_type_is_returned():
    assert typed_field(RECORD, "robot.name", str) == "paper"
    assert typed_field(RECORD, "seed", (int, float)) == 3
    assert typed_field(RECORD, "flag", bool) is True


@pytest.mark.parametrize(
    "dotted, kind, message",
    [
        ("robot.version", str, "missing field 'robot.version'"),
        ("seed.low", int, "missing field 'seed.low'"),
        ("robot.hash", str, "field 'robot.hash' must be of type str, got None"),
        ("flag", int, "field 'flag' must be of type int, got True"),
        ("inputs", (dict, str), "field 'inputs' must be of type dict or str, got []"),
    ],
)
def test_a_missing_or_mistyped_field_is_named(dotted, kind, message):
    with pytest.raises(UserError) as caught:
        typed_field(RECORD, dotted, kind)
    assert str(caught.value) == message


def test_the_message_uses_the_name_given():
    with pytest.raises(UserError, match=r"missing field 'inputs\[\]\.sha256'"):
        typed_field({}, "sha256", str, "inputs[].sha256")
