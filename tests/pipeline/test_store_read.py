"""Reading a dataset version: every split from one read, each shard hashed once and parsed from the bytes it was
hashed on, a shard changed since the build refused."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

import pipeline.synthetic
from cablesquad.splits import SPLITS
from pipeline.arrays import load_splits
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store, StoreError
from tests.pipeline.helpers import as_format_1, write_recipe


@pytest.fixture
def version(tmp_path, monkeypatch) -> tuple[Store, dict]:
    """A small version of four shards (250 rows each)."""
    monkeypatch.setattr(pipeline.synthetic, "ROWS_PER_SHARD", 250)
    store = Store(tmp_path / "store")
    manifest, _ = store.build(load_recipe(write_recipe(tmp_path)), BuildOptions(workers=1))
    assert len(manifest["shards"]) == 4
    return store, manifest


def test_all_splits_come_from_one_read_of_each_shard(version, monkeypatch):
    store, manifest = version
    reads: list[str] = []
    read_bytes = Path.read_bytes

    def read_then_change(path: Path) -> bytes:
        data = read_bytes(path)
        if path.suffix == ".parquet":
            reads.append(path.name)
            path.write_bytes(b"changed right after it was hashed")  # a store that read the file again would see this
        return data

    monkeypatch.setattr(Path, "read_bytes", read_then_change)
    splits = store.splits(manifest["id"])
    assert sorted(reads) == sorted(entry["file"] for entry in manifest["shards"])
    assert list(splits) == list(SPLITS)
    assert {name: table.num_rows for name, table in splits.items()} == manifest["counts"]["synthetic"]
    assert sum(table.num_rows for table in splits.values()) == manifest["rows"]
    assert all(set(table.column("split").to_pylist()) == {name} for name, table in splits.items())


def test_the_trainers_arrays_hold_every_split_of_a_format_1_version(version):
    store, manifest = version
    as_format_1(store.root / manifest["id"])  # its shards say `val`
    arrays = load_splits(store, manifest["id"])
    assert {name: len(a.q) for name, a in arrays.items()} == manifest["counts"]["synthetic"]


def test_a_shard_changed_after_the_build_is_refused(version):
    store, manifest = version
    shard = store.root / manifest["id"] / manifest["shards"][2]["file"]
    pq.write_table(pq.read_table(shard).slice(1), shard)  # one sample quietly removed
    with pytest.raises(StoreError, match=f"{shard.name}: shard does not match its hash in the manifest"):
        store.splits(manifest["id"])
    with pytest.raises(StoreError, match="does not match its hash"):
        store.table(manifest["id"], "test")
