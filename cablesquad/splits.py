"""The names of a dataset's splits, the same in every command, file and manifest."""

from __future__ import annotations

from cablesquad.errors import UserError

SPLITS = ("train", "validation", "test")
LEGACY = {"val": "validation"}  # written by dataset versions before format 2


def split_name(name: str) -> str:
    """The current name of a split (old manifests and shards say `val`), refused when unknown."""
    name = LEGACY.get(name, name)
    if name not in SPLITS:
        raise UserError(f"unknown split {name!r}; expected one of {', '.join(SPLITS)}")
    return name
