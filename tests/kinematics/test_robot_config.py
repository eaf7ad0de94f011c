"""Robot config loading: the published values, stable hash, and refusal of bad files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from kinematics import ConfigError, Robot, load_robot_config
from tests.conftest import PAPER_YAML


def paper_data() -> dict:
    return yaml.safe_load(PAPER_YAML.read_text())


def write(tmp_path, data, name="robot.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_paper_config_holds_the_published_geometry():
    config = load_robot_config(PAPER_YAML)
    assert config.stay_cables["beta"].base_m == (0.125, 0.0)
    assert config.stay_cables["alpha"].base_m == (0.23, 0.0)
    assert set(config.stay_cables["beta"].anchors) == {1, 4}
    assert set(config.stay_cables["alpha"].anchors) == {2, 3}
    assert np.allclose(config.attachments_m, [[-0.095, -0.095], [0.095, -0.095], [0.095, 0.095], [-0.095, 0.095]])
    robot = Robot(config)
    assert np.allclose(robot.nominal_configuration(), [0.0, 0.74, 1.641, 0.883, np.radians(33.1), np.radians(45.0)])


def test_hash_ignores_layout_and_name_but_not_content(tmp_path):
    data = paper_data()
    reference = load_robot_config(PAPER_YAML).content_hash
    reordered = dict(reversed(list(data.items())), name="renamed")
    assert load_robot_config(write(tmp_path, reordered)).content_hash == reference
    flow = tmp_path / "flow.yaml"
    flow.write_text(yaml.safe_dump(data, default_flow_style=True).replace("0.125", "1.25e-1"))
    assert load_robot_config(flow).content_hash == reference
    data["attachments_m"][0][0] = -0.0951
    assert load_robot_config(write(tmp_path, data)).content_hash != reference


def mutate(path: str, value):
    """A paper config with the key at dotted `path` set to value (None deletes it)."""
    data = paper_data()
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node[key]
    if value is None:
        del node[last]
    else:
        node[last] = value
    return data


BAD = [
    ("unknown key", "platform_colour", "red", "platform_colour", "unknown key"),
    ("missing key", "platform_mass_kg", None, "platform_mass_kg", "missing"),
    ("missing nested key", "encoders.winch.offset_ticks", None, "encoders.winch.offset_ticks", "missing"),
    ("wrong shape", "attachments_m", [[0.1, 0.1], [0.2, 0.2]], "attachments_m", "shape (4, 2)"),
    ("non-finite", "stay_cables.beta.base_m", [float("nan"), 0.0], "stay_cables.beta.base_m", "finite"),
    ("infinite", "platform_mass_kg", float("inf"), "platform_mass_kg", "finite"),
    ("string number", "platform_mass_kg", "heavy", "platform_mass_kg", "finite number"),
    ("negative limit", "cable_length_m", [-0.1, 3.0], "cable_length_m", "within [0.0"),
    ("reversed interval", "configuration_limits.u_m", [3.0, 1.0], "configuration_limits.u_m", "min < max"),
    ("angle limit", "configuration_limits.alpha_deg", [10.0, 95.0], "configuration_limits.alpha_deg", "within"),
    ("zero mass", "platform_mass_kg", 0.0, "platform_mass_kg", "positive"),
    ("zero scale", "encoders.wheel.ticks_per_m", [1.0, 0.0, 1.0, 1.0], "encoders.wheel.ticks_per_m", "non-zero"),
    ("coincident attachments", "attachments_m", [[0, 0], [0.1, 0], [0.1, 0.1], [0.1, 0.1]], "attachments_m", "coincide"),
    ("collinear attachments", "attachments_m", [[0, 0], [0.1, 0], [0.2, 0], [0.3, 0]], "attachments_m", "collinear"),
    ("anchor twice", "stay_cables.alpha.anchors", [2, 3, 4], "stay_cables", "exactly one stay cable"),
    ("unknown anchor", "stay_cables.alpha.anchors", [2, 5], "stay_cables.alpha.anchors", "anchor numbers"),
    ("unknown stay cable", "stay_cables.gamma", {"base_m": [0, 0], "anchors": [1]}, "stay_cables.gamma", "unknown key"),
    ("nominal outside limits", "nominal.u_m", [0.0, 0.74, 4.0, 0.883], "nominal.u_m", "within configuration_limits"),
    (
        "ragged list",
        "pose_limits.phi_deg",
        [[1, 2], [3]],
        "pose_limits.phi_deg",
        "expected 2 finite numbers (shape (2,)), got a ragged",
    ),
    ("long name", "name", "n" * 201, "name", "expected at most 200 characters, got 201"),
    ("base point far away", "stay_cables.alpha.base_m", [0.0, 12.0], "stay_cables.alpha.base_m", "is 12 m, more than the 10 m"),
    ("platform too large", "attachments_m", [[-3, -3], [3, -3], [3, 3], [-3, 3]], "attachments_m", "centimetres or millimetres"),
    ("cables too long", "cable_length_m", [0.0, 80.0], "cable_length_m", "more than 10 times the longest cable the geometry"),
    ("cables too short", "cable_length_m", [6.0, 8.0], "cable_length_m", "the shortest cable 6 m is no shorter than the longest"),
]


@pytest.mark.parametrize("case, key, value, where, expected", BAD, ids=[b[0] for b in BAD])
def test_bad_config_is_refused_naming_file_key_and_expectation(tmp_path, case, key, value, where, expected):
    path = write(tmp_path, mutate(key, value))
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {where}:"), message
    assert expected in message, message


def test_unreadable_and_malformed_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="cannot read file"):
        load_robot_config(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_robot_config(broken)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_robot_config(listing)


def test_check_command_reports_hash_or_a_clear_error(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "kinematics", "check", str(PAPER_YAML)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert load_robot_config(PAPER_YAML).content_hash in ok.stdout
    bad = write(tmp_path, mutate("platform_mass_kg", -1.0))
    run = subprocess.run([sys.executable, "-m", "kinematics", "check", str(bad)], capture_output=True, text=True)
    assert run.returncode == 1
    assert f"{bad}: platform_mass_kg: expected a positive number" in run.stderr
    assert "Traceback" not in run.stderr


def scaled(factor: float) -> dict:
    """The paper config with every length multiplied by `factor`, as if written in other units."""
    data = paper_data()
    for cable in data["stay_cables"].values():
        cable["base_m"] = [v * factor for v in cable["base_m"]]
    data["attachments_m"] = [[v * factor for v in point] for point in data["attachments_m"]]
    data["cable_length_m"] = [v * factor for v in data["cable_length_m"]]
    data["configuration_limits"]["u_m"] = [v * factor for v in data["configuration_limits"]["u_m"]]
    data["nominal"]["u_m"] = [v * factor for v in data["nominal"]["u_m"]]
    return data


@pytest.mark.parametrize("factor", [100, 1000], ids=["centimetres", "millimetres"])
def test_a_file_in_centimetres_or_millimetres_is_refused_naming_the_lengths_that_look_wrong(tmp_path, factor):
    path = write(tmp_path, scaled(factor))
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    message = str(info.value)
    assert message.startswith(
        f"{path}: stay_cables.alpha.base_m: the base point's distance from the origin is {23 * factor / 100:g} m"
    )
    assert "(also too large: stay_cables.beta.base_m, attachments_m, cable_length_m, configuration_limits.u_m)" in message
    assert message.endswith("lengths are metres: is the file in centimetres or millimetres?")


def test_base_points_too_far_apart_for_the_cables_to_reach_are_refused(tmp_path):
    data = paper_data()
    data["stay_cables"]["beta"]["base_m"], data["stay_cables"]["alpha"]["base_m"] = [-6.0, 0.0], [6.0, 0.0]
    path = write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    assert str(info.value).startswith(f"{path}: cable_length_m: cables of at most 3 m cannot hold the platform"), str(info.value)
    assert "the two stay cables stay at least 8.96 m apart, and two cables and the platform span at most 6.19 m" in str(
        info.value
    )
    data["cable_length_m"] = [0.0, 5.0]  # long enough to span the 9.1 m gap with the platform between them
    assert load_robot_config(write(tmp_path, data)).cable_length_m == (0.0, 5.0)


def test_a_larger_robot_in_metres_is_accepted(tmp_path):
    """Plausibility bounds leave room for a field robot: base points metres apart, a platform of a metre."""
    data = scaled(10)
    data["cable_length_m"] = [0.5, 20.0]
    assert load_robot_config(write(tmp_path, data)).stay_cables["alpha"].base_m == pytest.approx((2.3, 0.0))
