"""The dataset's table: columns, Parquet shards, per-column statistics."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from kinematics.names import INPUTS
from kinematics.names import POSE as TARGETS

# The network's inputs, then the pose, then bookkeeping.
NUMERIC = INPUTS + TARGETS
SCHEMA = pa.schema(
    [(name, pa.float64()) for name in NUMERIC]
    + [("source", pa.string()), ("group", pa.string()), ("time_ns", pa.int64()), ("weight", pa.float64()), ("split", pa.string())]
)


def rows(q: np.ndarray, lengths: np.ndarray, poses: np.ndarray, source: str, group, time_ns, weight, split) -> pa.Table:
    """A table of samples: configurations q (N, 6), lengths (N, 4), poses (N, 3) and per-row
    (or scalar) bookkeeping."""
    n = len(poses)
    numeric = [lengths[:, k] for k in range(4)] + [q[:, k] for k in range(6)] + [poses[:, k] for k in range(3)]
    columns = dict(zip(NUMERIC, numeric))  # column views: arrow copies each once, with no stacked copy of them all
    columns["source"] = np.full(n, source, dtype=object)
    columns["group"] = np.broadcast_to(np.asarray(group, dtype=object), (n,))
    columns["time_ns"] = np.broadcast_to(np.asarray(time_ns, dtype=np.int64), (n,))
    columns["weight"] = np.broadcast_to(np.asarray(weight, dtype=float), (n,))
    columns["split"] = np.asarray(split, dtype=object)
    return pa.table({k: pa.array(v, type=SCHEMA.field(k).type) for k, v in columns.items()}, schema=SCHEMA)


def write_shard(table: pa.Table, path: Path) -> dict:
    """Write one Parquet shard deterministically; returns its entry for the manifest."""
    pq.write_table(table, path, compression="zstd", write_statistics=True, store_schema=True)
    splits = pc.value_counts(table.column("split")).to_pylist()
    return {
        "file": path.name,
        "rows": table.num_rows,
        "sha256": file_sha256(path),
        "stats": statistics(table),
        "splits": {item["values"]: item["counts"] for item in splits},
    }


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def statistics(table: pa.Table) -> dict:
    """Mergeable sums per numeric column: count, sum, sum of squares, min, max."""
    out = {}
    for name in NUMERIC:
        v = table.column(name).to_numpy()
        out[name] = {
            "count": int(v.size),
            "sum": float(v.sum()),
            "sumsq": float((v * v).sum()),
            "min": float(v.min()) if v.size else None,
            "max": float(v.max()) if v.size else None,
        }
    return out


def merge_statistics(parts: list[dict]) -> dict:
    """Per-column count, mean, std, min, max over shards."""
    out = {}
    for name in NUMERIC:
        items = [p[name] for p in parts if p[name]["count"]]
        count = sum(i["count"] for i in items)
        if not count:
            out[name] = {"count": 0}
            continue
        mean = sum(i["sum"] for i in items) / count
        var = max(sum(i["sumsq"] for i in items) / count - mean * mean, 0.0)
        out[name] = {
            "count": count,
            "mean": mean,
            "std": var**0.5,
            "min": min(i["min"] for i in items),
            "max": max(i["max"] for i in items),
        }
    return out
