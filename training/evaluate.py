"""Evaluation of a registered model on a dataset split or a paper-format text file, with the
numpy runtime the control computer runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinematics.accuracy import split_report
from kinematics.cascade import CascadeEstimator
from kinematics.fk import Verdict
from pipeline.sources import SourceError, paper_text_samples
from pipeline.store import Store
from training.data import DataError, Samples, dataset_robot, load_split


def measure(estimator: CascadeEstimator, samples: Samples, *, cascade: bool = True) -> dict:
    """The card's metrics for one split: network alone, and with `cascade` the refinement too."""
    if not cascade:
        guesses = estimator.network.predict(samples.q)
        return split_report(guesses, guesses, np.zeros(len(guesses), bool), samples.poses) | {"cascade_convergence": None}
    result = estimator.estimate(samples.q)
    return split_report(result.guesses, result.poses, result.verdict == Verdict.CONVERGED, samples.poses)


def text_samples(path: Path) -> Samples:
    """A paper-format text file (13 columns, cm and degrees) as SI samples."""
    try:
        found = paper_text_samples(path)
    except SourceError as exc:
        raise DataError(str(exc)) from None
    if not len(found.poses):
        raise DataError(f"{path}: no samples")
    return Samples(np.column_stack([found.lengths, found.q]), found.poses)


def dataset_samples(store: Store, dataset: str, split: str, robot_hash: str) -> Samples:
    """A split of a dataset version, refused when it was built for another robot than the model's."""
    built_for = dataset_robot(store, dataset)
    if built_for["hash"] != robot_hash:
        raise DataError(f"dataset {dataset[:16]} was built for robot {built_for['name']!r} ({built_for['hash'][:12]}); "
                        f"the model was trained for robot {robot_hash[:12]}")
    return load_split(store, dataset, split)
