"""The generic config reader: a dataclass declares each key once, and `read` refuses what does
not fit it with the file, the dotted key and what was expected."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from kinematics import yamlconfig as cfg
from kinematics.yamlconfig import ConfigError, Section

SOURCE = "/configs/x.yaml"


def _even(value: int) -> str | None:
    return None if value % 2 == 0 else f"expected an even number, got {value}"


@dataclass(frozen=True)
class Motor:
    kind: str = cfg.choice("brushed", "stepper")
    poles: int = cfg.count(maximum=64, check=_even)


@dataclass(frozen=True)
class Machine:
    name: str = cfg.string()
    gain: float = cfg.number(positive=True)
    share: float = cfg.number(minimum=0.0, below=1.0)
    shape: tuple[tuple[float, float], ...] = cfg.array((2, 2))
    travel_m: tuple[float, float] = cfg.interval(low=0.0, key="limits.travel_m")
    motor: Motor = cfg.section(Motor)
    spare: Motor | None = cfg.section(Motor, default=None)
    retries: int = cfg.count(minimum=0, default=3)


GOOD = {
    "name": "m1",
    "gain": 2.0,
    "share": 0.5,
    "shape": [[1, 2], [3, 4]],
    "limits": {"travel_m": [0.0, 1.5]},
    "motor": {"kind": "stepper", "poles": 8},
}


def machine(**changes) -> Machine:
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in GOOD.items()}
    for key, value in changes.items():
        *parents, last = key.split("__")
        node = data
        for parent in parents:
            node = node[parent]
        if value is None:
            del node[last]
        else:
            node[last] = value
    return cfg.read(Machine, Section(data, SOURCE))


def refusal(**changes) -> str:
    with pytest.raises(ConfigError) as refused:
        machine(**changes)
    return str(refused.value)


def test_a_good_section_is_read_with_optional_defaults():
    read = machine()
    assert read == Machine("m1", 2.0, 0.5, ((1.0, 2.0), (3.0, 4.0)), (0.0, 1.5), Motor("stepper", 8), None, 3)
    assert machine(spare={"kind": "brushed", "poles": 2}, retries=0).spare == Motor("brushed", 2)


def test_unknown_keys_are_refused_naming_what_is_allowed():
    assert refusal(colour="red") == (
        f"{SOURCE}: colour: unknown key (allowed here: gain, limits, motor, name, retries, shape, share, spare)"
    )
    assert refusal(motor__colour="red") == f"{SOURCE}: motor.colour: unknown key (allowed here: kind, poles)"
    assert refusal(limits__extra=1) == f"{SOURCE}: limits.extra: unknown key (allowed here: travel_m)"


def test_missing_required_keys_are_refused_optional_ones_are_not():
    assert refusal(gain=None) == f"{SOURCE}: gain: missing required key"
    assert refusal(motor__poles=None) == f"{SOURCE}: motor.poles: missing required key"
    assert refusal(limits=None) == f"{SOURCE}: limits: missing required key"
    assert refusal(limits__travel_m=None) == f"{SOURCE}: limits.travel_m: missing required key"


def test_wrong_types_and_shapes_are_refused():
    assert refusal(gain="fast") == f"{SOURCE}: gain: expected a finite number, got 'fast'"
    assert refusal(gain=True) == f"{SOURCE}: gain: expected a finite number, got True"
    assert refusal(name="") == f"{SOURCE}: name: expected a non-empty string, got ''"
    assert refusal(motor__kind="servo") == f"{SOURCE}: motor.kind: expected one of brushed, stepper, got 'servo'"
    assert refusal(motor=[1]) == f"{SOURCE}: motor: expected a mapping, got [1]"
    assert refusal(shape=[[1, 2]]) == f"{SOURCE}: shape: expected 2 x 2 finite numbers (shape (2, 2)), got shape (1, 2)"
    assert refusal(retries=1.5) == f"{SOURCE}: retries: expected a whole number >= 0, got 1.5"


def test_non_finite_numbers_are_refused():
    assert refusal(gain=float("inf")) == f"{SOURCE}: gain: expected a finite number, got inf"
    assert refusal(shape=[[1, 2], [3, float("nan")]]) == (
        f"{SOURCE}: shape: expected 2 x 2 finite numbers, got a non-finite value in [[1, 2], [3, nan]]"
    )


def test_values_out_of_bounds_are_refused():
    assert refusal(gain=0) == f"{SOURCE}: gain: expected a positive number, got 0"
    assert refusal(share=1.0) == f"{SOURCE}: share: expected a value in [0, 1), got 1.0"
    assert refusal(motor__poles=128) == f"{SOURCE}: motor.poles: expected at most 64, got 128"
    assert refusal(motor__poles=0) == f"{SOURCE}: motor.poles: expected a whole number >= 1, got 0.0"
    travel = f"{SOURCE}: limits.travel_m: expected [min, max]"
    assert refusal(limits__travel_m=[-1.0, 1.0]) == f"{travel} within [0.0, inf], got [-1.0, 1.0]"
    assert refusal(limits__travel_m=[1.0, 1.0]) == f"{travel} with min < max, got [1.0, 1.0]"


def test_a_field_check_names_the_key_and_the_nested_optional_section_is_checked_too():
    assert refusal(motor__poles=7) == f"{SOURCE}: motor.poles: expected an even number, got 7"
    assert refusal(spare={"kind": "brushed"}) == f"{SOURCE}: spare.poles: missing required key"


def test_given_fields_come_from_the_caller_and_are_refused_in_the_file():
    section = Section({"kind": "brushed"}, SOURCE, "motor")
    assert cfg.read(Motor, section, given={"poles": 2}) == Motor("brushed", 2)
    with pytest.raises(ConfigError, match=r"motor\.poles: unknown key \(allowed here: kind\)"):
        cfg.read(Motor, Section({"kind": "brushed", "poles": 2}, SOURCE, "motor"), given={"poles": 2})


@dataclass(frozen=True)
class Pair:
    data: Path = cfg.path()
    motors: dict[str, Motor] = cfg.sections(Motor, ("left", "right"))


def test_paths_are_relative_to_the_file_and_named_sections_are_exactly_those():
    motor = {"kind": "brushed", "poles": 2}
    pair = cfg.read(Pair, Section({"data": "../logs", "motors": {"left": motor, "right": motor}}, SOURCE))
    assert pair.data == Path("/logs") and list(pair.motors) == ["left", "right"]
    with pytest.raises(ConfigError, match=r"motors\.middle: unknown key \(allowed here: left, right\)"):
        cfg.read(Pair, Section({"data": "x", "motors": {"left": motor, "right": motor, "middle": motor}}, SOURCE))
    with pytest.raises(ConfigError, match=r"motors\.right: missing required key"):
        cfg.read(Pair, Section({"data": "x", "motors": {"left": motor}}, SOURCE))


def test_ragged_lists_and_integers_too_large_for_a_float_are_refused():
    assert refusal(shape=[[1, 2], [3]]) == (
        f"{SOURCE}: shape: expected 2 x 2 finite numbers (shape (2, 2)), got a ragged list [[1, 2], [3]]"
    )
    assert refusal(shape=[1, [2, 3]]).endswith("got a ragged list [1, [2, 3]]")
    assert refusal(gain=10**400).startswith(f"{SOURCE}: gain: expected a finite number, got 1000")
    assert "shape: expected 2 x 2 finite numbers" in refusal(shape=[[1, 2], [3, 10**400]])


def test_a_name_is_at_most_200_characters():
    assert machine(name="n" * cfg.MAX_NAME_CHARS).name == "n" * cfg.MAX_NAME_CHARS
    assert refusal(name="n" * 201) == f"{SOURCE}: name: expected at most 200 characters, got 201"


def load_text(tmp_path: Path, text: str | bytes) -> str:
    """What `load_yaml` says about a file holding `text`."""
    path = tmp_path / "x.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError) as refused:
        cfg.load_yaml(path)
    message = str(refused.value)
    assert message.startswith(f"{path}: ") and "\n" not in message, message
    return message.removeprefix(f"{path}: ")


def test_aliases_and_merge_keys_are_refused_with_the_key_and_line(tmp_path):
    assert load_text(tmp_path, "a: &x [1, 2]\nb:\n  c: *x\n") == "b.c: line 3: alias *x refused; write the value out"
    assert load_text(tmp_path, "a: [&x 1, 2]\nb: [3, *x]\n") == "b[1]: line 2: alias *x refused; write the value out"
    assert load_text(tmp_path, "a:\n  <<: {b: 1}\n") == "a: line 2: merge key << refused; write the values out"
    assert cfg.load_yaml(_write(tmp_path, "a: &x 1\n")).data == {"a": 1}  # an anchor nothing refers to is harmless


def test_duplicate_keys_are_refused_at_any_depth(tmp_path):
    assert load_text(tmp_path, "a: 1\nb: 2\na: 3\n") == "a: line 3: duplicate key (first given on line 1)"
    assert (
        load_text(tmp_path, "m:\n  - k: {x: 1, y: 2,\n      x: 3}\n") == "m[0].k.x: line 3: duplicate key (first given on line 2)"
    )
    assert load_text(tmp_path, "'a': 1\na: 2\n") == "a: line 2: duplicate key (first given on line 1)"
    assert load_text(tmp_path, "p: {a: 1, a: 2}\n") == "p.a: line 1: duplicate key (first given on line 1)"


def test_files_too_large_too_deep_or_not_text_are_refused_before_anything_is_built(tmp_path):
    too_big = "name: " + "x" * cfg.MAX_FILE_BYTES + "\n"
    assert load_text(tmp_path, too_big) == "<top level>: file larger than 65,536 bytes; a config is a few kB"
    long_value = "a: [1, " + "x" * (cfg.MAX_SCALAR_CHARS + 1) + "]\n"
    assert load_text(tmp_path, long_value) == "a[1]: line 1: a value of 4,097 characters, at most 4,096"
    deep = "".join(" " * i + "k:\n" for i in range(cfg.MAX_DEPTH + 1))
    assert load_text(tmp_path, deep) == f"{'.'.join(['k'] * (cfg.MAX_DEPTH - 1))}: line 16: nested deeper than 16 levels"
    assert "line 1" in load_text(tmp_path, "a: " + "[" * 30_000 + "]" * 30_000)  # libyaml refuses past 1000 levels itself
    assert load_text(tmp_path, b"a: \xff\n") == "<top level>: not UTF-8 text (byte 3 is 0xff)"
    assert load_text(tmp_path, "a: [1\n").startswith(
        "<top level>: line 2, column 1: not valid YAML: while parsing a flow sequence"
    )


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "ok.yaml"
    path.write_text(text)
    return path
