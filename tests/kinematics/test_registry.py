"""Read-only registry resolution: full versions, unique prefixes, aliases, and what is not there."""

from __future__ import annotations

import json
import re

import pytest

from kinematics.artifact import ArtifactError
from kinematics.registry import ModelRegistry, UnknownVersion


def add_version(root, version: str, created: str) -> None:
    folder = root / version
    folder.mkdir(parents=True)
    (folder / "card.json").write_text(json.dumps({"format": "cablesquad-model/1", "version": version, "created": created}))


@pytest.fixture
def registry(tmp_path):
    root = tmp_path / "models"
    add_version(root, "3f2a9c01b7d4", "2026-12-15T06:40:00+00:00")
    add_version(root, "3f2b00000000", "2026-12-14T06:40:00+00:00")
    add_version(root, "a1b2c3d4e5f6", "2026-12-16T06:40:00+00:00")
    staging = root / ".staging-1234"  # a version being written: its card names another folder
    staging.mkdir()
    (staging / "card.json").write_text(json.dumps({"version": "ffffffffffff"}))
    (root / "aliases.json").write_text(json.dumps({"champion": "3f2a9c01b7d4", "old": "0000deadbeef"}))
    return ModelRegistry(root)


def test_versions_are_listed_oldest_first_and_incomplete_ones_are_not(registry):
    assert [c["version"] for c in registry.versions()] == ["3f2b00000000", "3f2a9c01b7d4", "a1b2c3d4e5f6"]


def test_resolve_a_full_version_a_unique_prefix_or_an_alias(registry):
    assert registry.resolve("a1b2c3d4e5f6") == registry.root / "a1b2c3d4e5f6"
    assert registry.resolve("a1b") == registry.root / "a1b2c3d4e5f6"
    assert registry.resolve("3f2a") == registry.root / "3f2a9c01b7d4"
    assert registry.resolve("champion") == registry.root / "3f2a9c01b7d4"
    assert registry.aliases() == {"champion": "3f2a9c01b7d4", "old": "0000deadbeef"}


def test_unknown_ambiguous_and_dangling_names_say_what_exists(registry):
    with pytest.raises(UnknownVersion, match="several versions: 3f2b00000000, 3f2a9c01b7d4"):
        registry.resolve("3f2")
    with pytest.raises(
        UnknownVersion,
        match=r"no version or alias 'nope' \(versions: 3f2b00000000, 3f2a9c01b7d4, a1b2c3d4e5f6; "
        r"aliases: champion -> 3f2a9c01b7d4, old -> 0000deadbeef\)",
    ):
        registry.resolve("nope")
    with pytest.raises(UnknownVersion, match="alias 'old' points to version '0000deadbeef', which is not in the registry"):
        registry.resolve("old")
    with pytest.raises(UnknownVersion, match="no version or alias ''"):
        registry.resolve("")


def test_an_empty_or_missing_registry(tmp_path):
    missing = ModelRegistry(tmp_path / "none")
    assert missing.versions() == [] and missing.aliases() == {}
    with pytest.raises(UnknownVersion, match="the registry has no versions"):
        missing.resolve("champion")


def test_a_malformed_alias_file_is_refused(registry):
    (registry.root / "aliases.json").write_text(json.dumps(["champion"]))
    with pytest.raises(ArtifactError, match=re.escape("aliases.json: expected a JSON object of alias -> version strings")):
        registry.aliases()
    (registry.root / "aliases.json").write_text("{")
    with pytest.raises(ArtifactError, match=re.escape("aliases.json: cannot be read as JSON")):
        registry.resolve("champion")
