"""Dataset splits and paper text files as plain arrays (q, poses), the form training and
evaluation consume; everything non-finite or empty is refused here, once for both."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from cablesquad.errors import UserError
from pipeline.sources import paper_text_samples
from pipeline.store import Store
from pipeline.table import INPUTS, TARGETS

WEIGHT = "weight"  # the dataset column of training weights (docs/dataset-format.md)


class DataError(UserError):
    """Data that cannot be trained or evaluated on, with what is wrong."""


@dataclass(frozen=True)
class Arrays:
    """Samples as q (N, 10) in INPUTS order (l1..l4, u1..u4, alpha, beta), poses (N, 3) and their training weights (N,)
    (the dataset's `weight` column; None: every sample weighs 1, as in paper text)."""

    q: np.ndarray
    poses: np.ndarray
    weights: np.ndarray | None = None


def load_split(store: Store, dataset: str, split: str) -> Arrays:
    """One split (`train`, `validation` or `test`) of a dataset version."""
    return table_arrays(store.table(dataset, split), f"dataset {dataset[:16]}: the {split} split")


def load_splits(store: Store, dataset: str) -> dict[str, Arrays]:
    """Every split of a dataset version from one read of its shards, by split name."""
    return {
        name: table_arrays(table, f"dataset {dataset[:16]}: the {name} split") for name, table in store.splits(dataset).items()
    }


def table_arrays(table: pa.Table, what: str) -> Arrays:
    """Rows of a dataset table as arrays, refusing an empty table, non-finite values and weights that are not above 0."""
    if not table.num_rows:
        raise DataError(f"{what} is empty")
    values = np.column_stack([table.column(c).to_numpy() for c in INPUTS + TARGETS]).astype(float)
    bad = ~np.isfinite(values)
    if bad.any():
        column = (INPUTS + TARGETS)[int(np.flatnonzero(bad.any(axis=0))[0])]
        raise DataError(f"{what}: {int(bad.any(axis=1).sum())} rows have non-finite values (first in column {column!r})")
    weights = table.column(WEIGHT).to_numpy().astype(float) if WEIGHT in table.column_names else None
    if weights is not None and not (np.isfinite(weights) & (weights > 0)).all():
        bad_weights = weights[~(np.isfinite(weights) & (weights > 0))]
        raise DataError(f"{what}: {len(bad_weights)} rows have a weight that is not a finite number above 0 ({bad_weights[0]})")
    return Arrays(values[:, :10], values[:, 10:], weights)


def text_arrays(path: Path) -> Arrays:
    """A paper-format text file (13 columns, cm and degrees) in SI units."""
    found = paper_text_samples(path)
    if not len(found.poses):
        raise DataError(f"{path}: no samples")
    return Arrays(np.column_stack([found.lengths, found.q]), found.poses)


def dataset_id(store: Store, prefix: str) -> str:
    """The full id of a dataset version given by id or unique prefix."""
    return store.manifest(prefix)["id"]


def dataset_robot(store: Store, dataset: str) -> dict:
    """The robot a dataset version was built for (name and content hash)."""
    return store.manifest(dataset)["robot"]


def require_robot(store: Store, dataset: str, robot_hash: str, robot_name: str = "") -> None:
    """Refuse a dataset built for another robot config than `robot_hash`."""
    built_for = dataset_robot(store, dataset)
    if built_for["hash"] != robot_hash:
        raise DataError(
            f"dataset {dataset[:16]} was built for robot {built_for['name']!r} ({built_for['hash'][:12]}), "
            f"not for {robot_name + ' ' if robot_name else ''}({robot_hash[:12]})"
        )


def split_for_robot(store: Store, dataset: str, split: str, robot_hash: str) -> Arrays:
    """A split, refused when the dataset was built for another robot than `robot_hash`."""
    require_robot(store, dataset, robot_hash)
    return load_split(store, dataset, split)
