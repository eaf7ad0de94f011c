"""Dataset versions as in-memory tensors, shuffled in batches without per-sample overhead.

The whole paper dataset is 360k x 13 floats (37 MB), so it is held as tensors and sliced by a
seeded permutation each epoch; under DDP each rank takes its share of that permutation. Each
batch carries the samples' training weights (the dataset's `weight` column, `--field-weight`),
divided by their mean over the training split so that the loss keeps its scale.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import torch

from pipeline.arrays import Arrays, dataset_id, load_splits
from pipeline.store import Store


class ShuffledBatches:
    """Batches of in-memory tensors in a fresh seeded order each epoch, one share per rank."""

    def __init__(
        self,
        q: torch.Tensor,
        poses: torch.Tensor,
        weights: torch.Tensor,
        batch_size: int,
        seed: int | None,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.q, self.poses, self.weights, self.batch_size, self.seed = q, poses, weights, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    def _order(self) -> torch.Tensor:
        n = len(self.q)
        if self.seed is None:
            order = torch.arange(n)
        else:
            order = torch.randperm(n, generator=torch.Generator().manual_seed(self.seed * 100003 + self.epoch))
        share = n // self.world_size
        return order[self.rank * share : (self.rank + 1) * share]

    def __len__(self) -> int:
        return -(-(len(self.q) // self.world_size) // self.batch_size)

    def __iter__(self):
        order = self._order()
        self.epoch += 1
        for start in range(0, len(order), self.batch_size):
            rows = order[start : start + self.batch_size]
            yield self.q[rows], self.poses[rows], self.weights[rows]


class DatasetModule(L.LightningDataModule):
    """The splits of one dataset version from the store, read once: train and validation to fit, all three to measure."""

    def __init__(self, store_dir: Path, dataset: str, batch_size: int, seed: int) -> None:
        super().__init__()
        self.store = Store(store_dir)
        self.dataset = dataset_id(self.store, dataset)
        self.batch_size, self.seed = batch_size, seed
        self.splits = load_splits(self.store, self.dataset)
        self.train, self.validation = self.splits["train"], self.splits["validation"]
        self.weight_scale = float(np.mean(sample_weights(self.train)))

    def _tensors(self, samples: Arrays) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q, poses and the weights relative to the training split's mean weight (all 1 when every sample weighs the same)."""
        weights = sample_weights(samples) / self.weight_scale
        return _float32(samples.q), _float32(samples.poses), _float32(weights)

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def train_dataloader(self) -> ShuffledBatches:
        return ShuffledBatches(*self._tensors(self.train), self.batch_size, self.seed, *self._rank())

    def val_dataloader(self) -> ShuffledBatches:
        return ShuffledBatches(*self._tensors(self.validation), 8192, None, *self._rank())


def sample_weights(samples: Arrays) -> np.ndarray:
    """The training weight of each sample (1 where the data carry none)."""
    return np.ones(len(samples.q)) if samples.weights is None else samples.weights


def _float32(values: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(values, dtype=torch.float32)
