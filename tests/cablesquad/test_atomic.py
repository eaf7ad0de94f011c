"""Atomic writes: complete under the name asked for, or absent; leftovers of killed writers removed, live ones kept."""

from __future__ import annotations

import pytest

from cablesquad.atomic import publish, remove_abandoned, replace_folder, staged_file, staged_folder, write_file


def test_a_published_folder_keeps_its_first_copy_and_leaves_no_staging(tmp_path):
    for text in ("first", "second"):
        with staged_folder(tmp_path) as staging:
            (staging / "data").write_text(text)
            publish(staging, tmp_path / "version")
    assert (tmp_path / "version" / "data").read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["version"]


def test_replace_folder_swaps_the_whole_folder(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old").write_text("old")
    with staged_folder(tmp_path) as staging:
        (staging / "new").write_text("new")
        replace_folder(staging, tmp_path / "out")
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["new"] and [p.name for p in tmp_path.iterdir()] == ["out"]


def test_only_abandoned_staging_is_removed(tmp_path):
    (tmp_path / ".staging-killed").mkdir()
    (tmp_path / ".staging-killed.lock").touch()  # its writer died: nobody holds the lock
    (tmp_path / ".staging-older").mkdir()  # no lock at all, as before locks were paired with staging folders
    with staged_folder(tmp_path) as running:
        remove_abandoned(tmp_path)
        assert sorted(p.name for p in tmp_path.iterdir()) == [running.name, running.name + ".lock"]
    assert not list(tmp_path.iterdir())


def test_a_file_appears_complete_or_not_at_all(tmp_path):
    target = write_file(tmp_path / "out.json", "{}")
    with pytest.raises(RuntimeError), staged_file(target) as staging:
        staging.write_text("half")
        raise RuntimeError("the writer fails")
    assert target.read_text() == "{}" and [p.name for p in tmp_path.iterdir()] == ["out.json"]
    write_file(target, b"[]")
    assert target.read_text() == "[]" and [p.name for p in tmp_path.iterdir()] == ["out.json"]
