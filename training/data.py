"""Dataset versions as in-memory tensors, shuffled in batches without per-sample overhead.

The whole paper dataset is 360k x 13 floats (37 MB), so it is held as tensors and sliced by a
seeded permutation each epoch; under DDP each rank takes its share of that permutation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import pyarrow as pa
import torch

from pipeline.store import Store, StoreError
from pipeline.table import INPUTS, TARGETS

SPLITS = {"train": "train", "validation": "val", "test": "test"}


class DataError(ValueError):
    """A dataset that cannot be trained or evaluated on, with what is wrong."""


@dataclass(frozen=True)
class Samples:
    """One split as arrays: q (N, 10) in INPUTS order and poses (N, 3)."""

    q: np.ndarray
    poses: np.ndarray


def load_split(store: Store, dataset: str, split: str) -> Samples:
    """One split of a dataset version, refusing empty splits and non-finite values."""
    try:
        table = store.table(dataset, SPLITS.get(split, split))
    except StoreError as exc:
        raise DataError(str(exc)) from None
    return table_samples(table, f"dataset {dataset[:16]}: the {split} split")


def table_samples(table: pa.Table, what: str) -> Samples:
    """Rows of a dataset table as arrays, refusing an empty table and non-finite values."""
    if not table.num_rows:
        raise DataError(f"{what} is empty")
    values = np.column_stack([table.column(c).to_numpy() for c in INPUTS + TARGETS]).astype(float)
    bad = ~np.isfinite(values)
    if bad.any():
        column = (INPUTS + TARGETS)[int(np.flatnonzero(bad.any(axis=0))[0])]
        raise DataError(f"{what}: {int(bad.any(axis=1).sum())} rows have non-finite values (first in column {column!r})")
    return Samples(values[:, :10], values[:, 10:])


def dataset_id(store: Store, prefix: str) -> str:
    """The full id of a dataset version given by id or unique prefix."""
    try:
        return store.manifest(prefix)["id"]
    except StoreError as exc:
        raise DataError(str(exc)) from None


def dataset_robot(store: Store, dataset: str) -> dict:
    """The robot a dataset version was built for (name and content hash)."""
    try:
        return store.manifest(dataset)["robot"]
    except StoreError as exc:
        raise DataError(str(exc)) from None


class ShuffledBatches:
    """Batches of in-memory tensors in a fresh seeded order each epoch, one share per rank."""

    def __init__(self, q: torch.Tensor, poses: torch.Tensor, batch_size: int, seed: int | None,
                 rank: int = 0, world_size: int = 1) -> None:
        self.q, self.poses, self.batch_size, self.seed = q, poses, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    def _order(self) -> torch.Tensor:
        n = len(self.q)
        if self.seed is None:
            order = torch.arange(n)
        else:
            order = torch.randperm(n, generator=torch.Generator().manual_seed(self.seed * 100003 + self.epoch))
        share = n // self.world_size
        return order[self.rank * share:(self.rank + 1) * share]

    def __len__(self) -> int:
        return -(-(len(self.q) // self.world_size) // self.batch_size)

    def __iter__(self):
        order = self._order()
        self.epoch += 1
        for start in range(0, len(order), self.batch_size):
            rows = order[start:start + self.batch_size]
            yield self.q[rows], self.poses[rows]


class DatasetModule(L.LightningDataModule):
    """Train and validation splits of one dataset version from the store."""

    def __init__(self, store_dir: Path, dataset: str, batch_size: int, seed: int) -> None:
        super().__init__()
        self.store = Store(store_dir)
        self.dataset = dataset_id(self.store, dataset)
        self.batch_size, self.seed = batch_size, seed
        self.train = load_split(self.store, self.dataset, "train")
        self.validation = load_split(self.store, self.dataset, "validation")

    def _tensors(self, samples: Samples) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.as_tensor(samples.q, dtype=torch.float32), torch.as_tensor(samples.poses, dtype=torch.float32)

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def train_dataloader(self) -> ShuffledBatches:
        return ShuffledBatches(*self._tensors(self.train), self.batch_size, self.seed, *self._rank())

    def val_dataloader(self) -> ShuffledBatches:
        return ShuffledBatches(*self._tensors(self.validation), 8192, None, *self._rank())

