"""The refinement policy: how one sample's pose is found and when it is trusted.

Every path of the estimator (batch, one sample, stream) goes through `RefinementPolicy`, so the
same sample gets the same verdict and pose whichever way it comes in. Per sample:

1. Levenberg-Marquardt from the start (the network's guess; in a stream first the previous pose).
2. Where that fails, near retries: the 26 neighbours of the guess at 2 cm / 5 deg.
3. Then a wide retry: the 26 neighbours at 10 cm / 25 deg.
4. Then the global search: for phi on a 1 deg grid over the pose limits, each pair of cables'
   circles (centre A_i - R(phi) B_i, radius l_i) meet in at most two positions; the local minima
   of the four-cable residual along each such branch start LM. The true pose lies on every
   branch of every pair at its phi, so a start within half a grid step of it is always among them.

A solve is accepted when it is stationary, of full rank, within the pose bounds (a pose on a
bound that fits is a pose within the limits: noise can push the unbounded fit past them), and
passes the noise model's chi-square test (`kinematics.noise`). Where the residual is not tiny (T above its
99th percentile), the pose is poorly determined (WELL_DETERMINED), a retry was needed, or the
sample lies outside the network's training envelope (where its guess may start LM beside a wrong
root), the global search also looks for a second pose that passes the test: if there is one,
farther than the covariance allows, the sample is AMBIGUOUS and carries no pose.

A sample that fails the test, given a prior (the previous accepted pose of its stream), names its
suspect cable where one reading alone explains the failure (`kinematics.suspect`); it stays
NOT_CONVERGED.
"""

from __future__ import annotations

import itertools
import math
import operator
import time
from collections.abc import Callable
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from kinematics import lm
from kinematics.fk import FKResult, Verdict, retry_offsets
from kinematics.lm_scalar import Geometry, iterate, levenberg_marquardt_one, valid_inputs
from kinematics.noise import NoiseModel, assess, assess_one
from kinematics.robot import Robot
from kinematics.suspect import PLATFORM_MOTION, Prior, Priors, suspect_cable, suspect_cables

FIRST, NEAR, WIDE, GLOBAL = range(4)  # the stage that produced a sample's outcome
CONVERGED = int(Verdict.CONVERGED)  # compared in per-start loops, where an Enum member's lookup costs a call
NEAR_RADIUS = (0.02, 5.0)  # m, deg
WIDE_RADIUS = (0.1, 25.0)
GLOBAL_PHI_STEP_DEG = 1.0
GLOBAL_STARTS = 12  # local minima of the branch residuals that start LM, lowest first
TINY_STATISTIC = NormalDist().inv_cdf(0.995) ** 2  # T below its 99th percentile: no search for a second pose
WELL_DETERMINED = (1e-3, 1e-3, math.radians(0.1))  # std (m, m, rad) at or below which no search either
DISTINCT_D2 = 30.0  # two accepted poses farther apart than this (Mahalanobis d^2) are two answers
WARM_REACH = (0.04, 0.04, math.radians(10.0))  # a warm start's solve is trusted this close to the previous pose
PAIRS = tuple(itertools.combinations(range(4), 2))
POLISH_ITERATIONS_FACTOR = 5  # the global search's survivors may take this many times max_iter (LM crawls by short cables)
SCREEN_ITERATIONS = 12  # LM steps each global start takes before the survivors are solved to the end
SCREEN_REACH = 1e4  # a screened start survives while its squared residual is within this many length variances
SAME_BASIN = (1e-3, math.radians(0.1))  # screened end points this close (m, rad) are one start
SCALAR_BELOW = 64  # starts that run one by one on the scalar path rather than vectorised
TRAINED_MARGIN_SIGMA = 4.0  # an input this many of its noise std past the network's training range lies outside it
GLOBAL_CHUNK = 64  # samples whose global starts are found together (the branch arrays stay in cache)
BRANCH_DTYPE = np.float32  # the branch points' arithmetic: about half float64's time; every solve stays float64


@dataclass(slots=True)
class Solutions:
    """Per sample: `poses` and `covariance` NaN unless `verdict` is CONVERGED; `iterates` the
    last solve's end point; `residual` RMS (m); `statistic` the chi-square test's T; `stage`
    FIRST, NEAR, WIDE or GLOBAL; `iterations` over every solve; `suspect_cable` 1-4 where a
    failed sample's inconsistent reading was named (`kinematics.suspect`), 0 where none was."""

    poses: np.ndarray
    covariance: np.ndarray
    iterates: np.ndarray
    residual: np.ndarray
    statistic: np.ndarray
    iterations: np.ndarray
    verdict: np.ndarray
    stage: np.ndarray
    tension: np.ndarray
    suspect_cable: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Solutions:
        nan3 = np.full((n, 3), np.nan)
        return cls(
            nan3,
            np.full((n, 3, 3), np.nan),
            nan3.copy(),
            np.full(n, np.nan),
            np.full(n, np.inf),
            np.zeros(n, dtype=np.int64),
            np.full(n, Verdict.INVALID_INPUT, dtype=np.int8),
            np.zeros(n, dtype=np.int8),
            np.full(n, np.nan),
            np.zeros(n, dtype=np.int8),
        )


@dataclass(slots=True)
class Solution:
    """One sample's outcome (fields as in `Solutions`, for one row; `suspect_cable` None where none was named)."""

    pose: np.ndarray
    covariance: np.ndarray
    residual: float
    statistic: float
    iterations: int
    verdict: Verdict
    stage: int
    warm: bool = False
    guess: np.ndarray | None = None
    suspect_cable: int | None = None


class RefinementPolicy:
    """Start, retries, global search, acceptance and verdict for one robot and noise model.

    `residual_tol` (m, RMS) is the expert override that replaces the chi-square test by a fixed
    tolerance; `max_solve_s` caps one sample's time in `solve_one` (a sample cut short is
    NOT_CONVERGED, never a guess); `motion` (m/s, rad/s) is the platform's motion per second that
    grows a prior's covariance for the suspect cable (`kinematics.suspect`); `envelope` (low,
    high), (10,) each, the inputs' range the starts' network was trained on: a sample outside it
    (by more than TRAINED_MARGIN_SIGMA of its noise) always gets the second look, since a network
    guessing outside its training data may start LM beside a second pose that fits as well."""

    def __init__(
        self,
        robot: Robot,
        noise: NoiseModel,
        *,
        residual_tol: float | None = None,
        max_iter: int = 200,
        max_solve_s: float | None = None,
        motion: tuple[float, float] = PLATFORM_MOTION,
        envelope: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.robot = robot
        self.noise = noise
        self.residual_tol = residual_tol
        self.max_iter = max_iter
        self.max_solve_s = max_solve_s
        self.motion = motion
        self._threshold = noise.threshold
        self._trained = None if envelope is None else _widened(envelope, noise)
        self._trained_lists = None if self._trained is None else (self._trained[0].tolist(), self._trained[1].tolist())

    def solve_batch(
        self,
        lengths: np.ndarray,
        configs: np.ndarray,
        guesses: np.ndarray,
        spread: np.ndarray | None = None,
        times_s: np.ndarray | None = None,
        accepted: tuple[np.ndarray, np.ndarray, float] | None = None,
    ) -> Solutions:
        """Poses for N samples from their guesses (N, 3), the first solve vectorised over all. With
        `times_s` (N,, in time order), a failed sample's prior is the latest accepted one before it
        (`accepted`: the pose, covariance and time of one before the batch, for those before any in it)."""
        n = len(lengths)
        out = Solutions.empty(n)
        valid = self.robot.valid_lengths(lengths) & self.robot.valid_configurations(configs)
        rows = np.flatnonzero(valid)
        if rows.size:
            starts = np.where(np.isfinite(guesses[rows]), guesses[rows], np.nan)
            self._first(rows, lengths, configs, starts, spread, out)
        self._escalate(rows[self._unsettled(out, rows, lengths, configs)], lengths, configs, guesses, spread, out, None)
        if times_s is not None:
            self._attribute(out, lengths, configs, spread, np.asarray(times_s, dtype=float), accepted)
        return out

    def _attribute(self, out: Solutions, lengths, configs, spread, times_s: np.ndarray, earlier=None) -> None:
        """`suspect_cable` of every failed sample of a batch in time order, each against the latest
        accepted sample before it (`earlier`, solve_batch's `accepted`, where none in the batch is), all at once."""
        accepted = out.verdict == Verdict.CONVERGED
        latest = np.maximum.accumulate(np.where(accepted, np.arange(len(accepted)), -1))
        before = np.concatenate([[-1], latest[:-1]])
        rows = np.flatnonzero(self._attributable(out.verdict, out.statistic) & ((before >= 0) | (earlier is not None)))
        if not rows.size:
            return
        k = before[rows]
        inside = k >= 0
        poses = np.where(inside[:, None], out.poses[k], np.nan if earlier is None else earlier[0])
        covariances = np.where(inside[:, None, None], out.covariance[k], np.nan if earlier is None else earlier[1])
        ages = times_s[rows] - np.where(inside, times_s[k], np.nan if earlier is None else earlier[2])
        priors = Priors(poses, covariances, ages)
        extra = None if spread is None else spread[rows]
        out.suspect_cable[rows] = suspect_cables(self.robot, self.noise, lengths[rows], configs[rows], priors, extra, self.motion)

    def _attributable(self, verdict, statistic):
        """Whether a sample failed because its residual failed the test (not invalid input, a solve
        that did not settle or was cut short, nor under the fixed-tolerance override)."""
        return (verdict == Verdict.NOT_CONVERGED) & np.isfinite(statistic) & (self.residual_tol is None)

    def suspect(self, lengths: np.ndarray, config: np.ndarray, prior: Prior, spread: np.ndarray | None = None) -> int | None:
        """The cable (1-4) whose reading alone explains a failed sample, judged against `prior`, or None."""
        return suspect_cable(self.robot, self.noise, lengths, config, prior, spread, self.motion)

    def _unsettled(self, out: Solutions, rows: np.ndarray, lengths: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """Which of `rows` failed their first solve or need a second look (vectorised `_scalar`'s `settled`)."""
        variances = np.diagonal(out.covariance[rows], axis1=1, axis2=2)
        well = np.all(variances <= np.square(WELL_DETERMINED), axis=1)
        tiny = np.full(len(rows), True) if self.residual_tol is not None else out.statistic[rows] <= TINY_STATISTIC
        held = out.tension[rows] > 0.0
        if self._trained is not None:
            q = np.column_stack([lengths[rows], configs[rows]])
            held &= np.all((q >= self._trained[0]) & (q <= self._trained[1]), axis=1)
        return (out.verdict[rows] != Verdict.CONVERGED) | ~(tiny & well & held)

    def solve_one(
        self,
        lengths: np.ndarray,
        config: np.ndarray,
        guess: np.ndarray | Callable[[], np.ndarray],
        warm: np.ndarray | None = None,
        spread: np.ndarray | None = None,
        prior: Prior | None = None,
    ) -> Solution:
        """One sample, the control loop's path: scalar solves first, the batch machinery only
        for the rare sample that needs retries or a second look. With `warm` (the previous pose),
        that start is tried first and trusted only within WARM_REACH of it; `guess` may be a
        function, called only when the warm start does not settle (a stream's network call).
        With `prior` (the stream's last accepted pose), a sample that fails the test names its suspect cable."""
        began = time.perf_counter()
        spent = 0
        extra = None if spread is None else spread.tolist()
        if warm is not None:
            found = self._scalar(lengths, config, warm, extra)
            spent = found[3]
            if found[5] and _within_reach(found[0], warm):
                return self._accepted_one(found, spent, warm=True)
        if callable(guess):
            guess = guess()
        if all(map(math.isfinite, guess.tolist())):
            found = self._scalar(lengths, config, guess, extra)
        elif self.robot.valid_lengths(lengths[None])[0] and self.robot.valid_configurations(config[None])[0]:
            found = (np.full(3, np.nan), math.nan, math.inf, 0, Verdict.NOT_CONVERGED, False, None, math.nan)  # global search
        else:
            found = (np.full(3, np.nan), math.nan, math.inf, 0, Verdict.INVALID_INPUT, False, None, math.nan)
        spent += found[3]
        if found[4] == Verdict.INVALID_INPUT:
            return Solution(
                np.full(3, np.nan), np.full((3, 3), np.nan), math.nan, math.inf, spent, Verdict.INVALID_INPUT, FIRST, guess=guess
            )
        if found[5]:
            return self._accepted_one(found, spent, guess=guess)
        out = Solutions.empty(1)
        pose, residual, statistic, _iterations, verdict, _, covariance, tension = found
        out.iterates[0], out.residual[0], out.statistic[0], out.iterations[0] = pose, residual, statistic, spent
        out.verdict[0], out.tension[0] = verdict, tension
        if verdict == Verdict.CONVERGED:
            out.poses[0], out.covariance[0] = pose, covariance
        deadline = None if self.max_solve_s is None else began + self.max_solve_s
        self._escalate(
            np.zeros(1, dtype=np.int64),
            lengths[None],
            config[None],
            guess[None],
            None if spread is None else spread[None],
            out,
            deadline,
        )
        suspect = None
        if prior is not None and self._attributable(out.verdict[0], out.statistic[0]) and not _past(deadline):
            suspect = self.suspect(lengths, config, prior, spread)
        return Solution(
            out.poses[0],
            out.covariance[0],
            float(out.residual[0]),
            float(out.statistic[0]),
            int(out.iterations[0]),
            Verdict(int(out.verdict[0])),
            int(out.stage[0]),
            guess=guess,
            suspect_cable=suspect,
        )

    def judged(self, found: FKResult, lengths: np.ndarray, configs: np.ndarray, spread: np.ndarray | None = None) -> FKResult:
        """Another solver's results (the random-start baseline, solved with no tolerance) under
        this policy's acceptance, so both are compared on equal terms."""
        statistic = assess(self.robot, found.iterates, lengths, configs, self.noise, spread)[0]
        verdict = found.verdict.copy()
        verdict[(verdict == Verdict.CONVERGED) & ~self._passes(found.residual, statistic)] = Verdict.NOT_CONVERGED
        poses = np.where((verdict == Verdict.CONVERGED)[:, None], found.iterates, np.nan)
        return FKResult(poses, found.iterates, found.residual, found.iterations, verdict)

    def _accepted_one(self, found, spent: int, warm: bool = False, guess: np.ndarray | None = None) -> Solution:
        pose, residual, statistic, _, _, _, covariance, _ = found
        return Solution(np.array(pose), np.array(covariance), residual, statistic, spent, Verdict.CONVERGED, FIRST, warm, guess)

    def _scalar(self, lengths, config, start, extra, max_iter: int | None = None):
        """One scalar solve: (pose, residual, T, iterations, verdict, settled, covariance, tension);
        `settled` means accepted with nothing left to check: a tiny residual, a well-determined
        pose, and one the cables can hold (tension factor > 0)."""
        l, q, x = lengths.tolist(), config.tolist(), start.tolist()
        if not valid_inputs(self.robot, l, q, x):
            return [math.nan] * 3, math.nan, math.inf, 0, Verdict.INVALID_INPUT, False, None, math.nan
        geometry = Geometry(self.robot, q, l)
        x, residual, iterations, verdict = iterate(self.robot, geometry, x, math.inf, max_iter or self.max_iter)
        if verdict != Verdict.CONVERGED:
            return x, residual, math.inf, iterations, verdict, False, None, math.nan
        statistic, covariance, tension = assess_one(geometry, q, x, self.noise, extra)
        if not self._passes(residual, statistic):
            failed = Verdict.LEFT_WORKSPACE if _on_bound(x, geometry.lo, geometry.hi) else Verdict.NOT_CONVERGED
            return x, residual, statistic, iterations, failed, False, None, tension
        settled = self._tiny(statistic) and _well_determined(covariance) and tension > 0.0 and self._within_training(l + q)
        return x, residual, statistic, iterations, Verdict.CONVERGED, settled, covariance, tension

    def _within_training(self, inputs: list[float]) -> bool:
        """Whether one sample's inputs (10,) lie within the network's training envelope (always so without one)."""
        if self._trained_lists is None:
            return True
        low, high = self._trained_lists
        return all(map(operator.le, low, inputs)) and all(map(operator.le, inputs, high))

    @property
    def threshold(self) -> float | None:
        """The largest accepted T of the chi-square test, None under the fixed-tolerance override."""
        return None if self.residual_tol is not None else self._threshold

    def _passes(self, residual, statistic):
        return residual <= self.residual_tol if self.residual_tol is not None else statistic <= self._threshold

    def _first(self, rows, lengths, configs, starts, spread, out: Solutions) -> None:
        """The first solve of every valid sample with a finite start, vectorised."""
        usable = np.all(np.isfinite(starts), axis=1)
        out.verdict[rows[~usable]] = Verdict.NOT_CONVERGED
        rows, starts = rows[usable], starts[usable]
        if not rows.size:
            return
        found = self._solve_many(lengths[rows], configs[rows], starts, None if spread is None else spread[rows])
        out.iterates[rows], out.residual[rows], out.statistic[rows], out.iterations[rows], out.verdict[rows] = found[:5]
        ok = found[4] == Verdict.CONVERGED
        out.poses[rows[ok]], out.covariance[rows[ok]], out.tension[rows] = found[0][ok], found[5][ok], found[6]

    def _solve_many(self, lengths, configs, starts, spread, max_iter: int | None = None):
        """LM from `starts` (M, 3) and the verdict of each end point under the policy's
        acceptance: (poses, residual, T, iterations, verdict, covariance, tension). Few starts
        (retries, the global search) run one by one on the scalar path, where numpy's per-call
        cost would dominate."""
        if len(starts) <= SCALAR_BELOW:
            return self._solve_each(lengths, configs, starts, spread, max_iter)
        anchors = self.robot.anchor_xy(configs)
        lo, hi = self.robot.bounds_of_anchors(anchors)
        l = np.ascontiguousarray(lengths.T)
        xs, its, stationary, cost, normal = lm.levenberg_marquardt(
            self.robot, l, anchors, np.ascontiguousarray(starts.T), lo, hi, self.max_iter
        )
        verdict, residual = lm.verdicts(self.robot, xs, cost, normal, stationary, lo, hi, math.inf, bounded=True)
        poses = xs.T.copy()
        statistic, covariance, tension = assess(self.robot, poses, lengths, configs, self.noise, spread)
        failed = (verdict == Verdict.CONVERGED) & ~self._passes(residual, statistic)
        on_bound = np.any((xs <= lo) | (xs >= hi), axis=0)
        verdict[failed] = np.where(on_bound[failed], Verdict.LEFT_WORKSPACE, Verdict.NOT_CONVERGED)
        return poses, residual, statistic, its, verdict, covariance, tension

    def _solve_each(self, lengths, configs, starts, spread, max_iter: int | None = None):
        """`_solve_many` one start at a time with the scalar solver and test."""
        m = len(starts)
        poses, residual, statistic = np.full((m, 3), np.nan), np.full(m, np.nan), np.full(m, np.inf)
        its, verdict, covariance = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int8), np.full((m, 3, 3), np.nan)
        tension = np.full(m, np.nan)
        for k in range(m):
            extra = None if spread is None else spread[k].tolist()
            x, residual[k], t, its[k], verdict[k], _, cov, tension[k] = self._scalar(
                lengths[k], configs[k], starts[k], extra, max_iter
            )
            poses[k], statistic[k] = x, t
            if cov is not None:
                covariance[k] = cov
        return poses, residual, statistic, its, verdict, covariance, tension

    def _tiny(self, statistic: float) -> bool:
        """Whether the residual is too small to hint at a second pose (always so under a fixed
        tolerance, which says nothing of the noise)."""
        return self.residual_tol is not None or statistic <= TINY_STATISTIC

    def _escalate(self, rows, lengths, configs, guesses, spread, out: Solutions, deadline: float | None) -> None:
        """Retries and the global search for the samples `rows` (of the arrays given) whose first
        solve failed or needs a second look, each stage run over all the samples still in it at
        once; writes their outcomes into `out`. Every such sample ends in the global search."""
        if not rows.size:
            return
        pending = rows[(out.verdict[rows] != Verdict.CONVERGED) & np.all(np.isfinite(guesses[rows]), axis=1)]
        for stage, (radius_m, radius_deg) in ((NEAR, NEAR_RADIUS), (WIDE, WIDE_RADIUS)):
            if not pending.size:
                break
            if _past(deadline):
                out.verdict[pending] = Verdict.NOT_CONVERGED
                return
            offsets = retry_offsets(radius_m, radius_deg)
            starts = (guesses[pending][:, None, :] + offsets).reshape(-1, 3)
            owners, found = self._search(np.repeat(pending, len(offsets)), starts, lengths, configs, spread, out)
            hits = np.flatnonzero(found[4] == Verdict.CONVERGED)
            hit_rows, first = np.unique(owners[hits], return_index=True)
            for row, k in zip(hit_rows, hits[first]):
                self._take(out, row, found, k, stage)
            pending = pending[~np.isin(pending, hit_rows)]
        if _past(deadline):
            out.verdict[rows], out.poses[rows], out.covariance[rows] = Verdict.NOT_CONVERGED, np.nan, np.nan
            return
        self._global(rows, lengths, configs, spread, out)

    def _search(self, owners, starts, lengths, configs, spread, out: Solutions, max_iter: int | None = None):
        """Screen `starts` (M, 3), each of the sample `owners` names, and solve the survivors to the
        end, all together: returns the survivors' owners (in order) and `_solve_many`'s results;
        the iterations spent are added to `out`."""
        owners, starts, spent = self._screened(owners, starts, lengths, configs)
        out.iterations += spent
        found = self._solve_many(lengths[owners], configs[owners], starts, None if spread is None else spread[owners], max_iter)
        np.add.at(out.iterations, owners, found[3])
        return owners, found

    def _screened(self, owners, starts, lengths, configs):
        """The end points of a few LM steps from each start, in order, one per basin and sample,
        keeping those whose residual is within reach of the test (noisy lengths converge slowly:
        only these few are then solved to the end). Returns the kept ones' owners and end points,
        and the iterations spent per sample (an array as long as `lengths`)."""
        ends, residual, iterations, usable = self._screen_steps(owners, starts, lengths, configs)
        spent = np.bincount(owners, weights=iterations, minlength=len(lengths)).astype(np.int64)
        floor = self.noise.length_m**2 * 4.0
        usable &= ~(residual**2 * 4.0 > SCREEN_REACH * floor)
        chosen = np.flatnonzero(usable)
        chosen = chosen[_first_of_basins(owners[chosen], ends[chosen])]
        return owners[chosen], ends[chosen].reshape(-1, 3), spent

    def _screen_steps(self, owners, starts, lengths, configs):
        """SCREEN_ITERATIONS of LM from each start: end points (M, 3), RMS residuals, iterations,
        and whether each may go on (not singular). Few starts run one by one on the scalar path."""
        m = len(starts)
        if m <= SCALAR_BELOW:
            ends, residual, iterations, usable = np.empty((m, 3)), np.empty(m), np.empty(m, dtype=np.int64), np.empty(m, bool)
            geometries: dict[int, Geometry] = {}
            for i, (owner, start) in enumerate(zip(owners.tolist(), starts)):
                if owner not in geometries:
                    geometries[owner] = Geometry(self.robot, configs[owner].tolist(), lengths[owner].tolist())
                x, residual[i], iterations[i], verdict = levenberg_marquardt_one(
                    self.robot, lengths[owner], configs[owner], start, math.inf, SCREEN_ITERATIONS, geometries[owner]
                )
                ends[i], usable[i] = x, verdict not in (Verdict.INVALID_INPUT, Verdict.SINGULAR)
            return ends, residual, iterations, usable
        anchors = self.robot.anchor_xy(configs[owners])
        lo, hi = self.robot.bounds_of_anchors(anchors)
        l = np.ascontiguousarray(lengths[owners].T)
        xs, iterations, stationary, cost, normal = lm.levenberg_marquardt(
            self.robot, l, anchors, np.ascontiguousarray(starts.T), lo, hi, SCREEN_ITERATIONS
        )
        verdict, residual = lm.verdicts(self.robot, xs, cost, normal, stationary, lo, hi, math.inf, bounded=True)
        return xs.T.copy(), residual, iterations, verdict != Verdict.SINGULAR

    def _take(self, out: Solutions, row: int, found, k: int, stage: int) -> None:
        poses, residual, statistic, _, verdict, covariance, tension = found
        out.tension[row] = tension[k]
        out.poses[row], out.covariance[row], out.iterates[row] = poses[k], covariance[k], poses[k]
        out.residual[row], out.statistic[row], out.verdict[row], out.stage[row] = residual[k], statistic[k], verdict[k], stage

    def _global(self, rows, lengths, configs, spread, out: Solutions) -> None:
        """The global search for the samples `rows`: every pose within the limits that passes the
        test; one is the answer, two or more distinct ones make the sample AMBIGUOUS, none leave it
        failed. The starts of all the samples are screened and solved together."""
        out.stage[rows] = GLOBAL
        starts, counts = global_starts(self.robot, lengths[rows], configs[rows])
        owners, found = self._search(
            np.repeat(rows, counts), starts, lengths, configs, spread, out, POLISH_ITERATIONS_FACTOR * self.max_iter
        )
        order = np.lexsort((found[2], owners))  # by sample, and within one by T, best first
        owners, found = owners[order], tuple(values[order] for values in found)
        first, last = np.searchsorted(owners, rows, "left"), np.searchsorted(owners, rows, "right")
        accepted = (found[4] == CONVERGED).tolist()
        for row, a, b in zip(rows.tolist(), first.tolist(), last.tolist()):
            self._conclude(row, found, range(a, b), [k for k in range(a, b) if accepted[k]], out)

    def _conclude(self, row: int, found, solved: range, accepted: list[int], out: Solutions) -> None:
        """One sample's verdict from the poses its global search solved: `found` (`_solve_many`'s results)
        at the indices `solved`, of which `accepted` passed the test, best first."""
        poses, covariance = found[0], found[5]
        settled = out.verdict[row] == CONVERGED
        answers = [(out.poses[row].copy(), out.covariance[row].copy())] if settled else []
        for k in accepted:
            if all(_distinct(poses[k], covariance[k], pose, cov) for pose, cov in answers):
                answers.append((poses[k], covariance[k]))
        if len(answers) > 1:
            out.verdict[row], out.poses[row], out.covariance[row], out.stage[row] = Verdict.AMBIGUOUS, np.nan, np.nan, GLOBAL
        elif answers and not settled:
            self._take(out, row, found, accepted[0], GLOBAL)
        elif not answers and solved:
            best = solved.start + int(np.argmin(found[1][solved.start : solved.stop]))
            out.iterates[row], out.residual[row], out.statistic[row] = poses[best], found[1][best], found[2][best]
            out.verdict[row], out.stage[row] = found[4][best], GLOBAL
            out.poses[row], out.covariance[row] = np.nan, np.nan


def global_starts(robot: Robot, lengths: np.ndarray, configs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts for the global search of samples with lengths (R, 4) and configs (R, 6): the local
    minima, lowest first, of the four-cable residual along each branch of each cable pair's circle
    intersections over the phi grid, at most GLOBAL_STARTS per sample. Returns the starts (M, 3),
    sample by sample, and how many each sample has (R,)."""
    lo_phi, hi_phi = robot.phi_limits
    phi = np.linspace(lo_phi, hi_phi, math.ceil(math.degrees(hi_phi - lo_phi) / GLOBAL_PHI_STEP_DEG) + 1)
    lo, hi = robot.pose_bounds(configs)
    starts, counts = [], []
    for first in range(0, len(lengths), GLOBAL_CHUNK):
        rows = slice(first, first + GLOBAL_CHUNK)
        points, minima = _branch_minima(robot, lengths[rows], configs[rows], phi)
        order = np.argsort(minima, axis=1, kind="stable")[:, :GLOBAL_STARTS]
        chosen = np.isfinite(np.take_along_axis(minima, order, axis=1))
        k, picked = np.nonzero(chosen)
        f, b = np.divmod(order[k, picked], points.shape[1])
        at = np.column_stack([points[0, b, k, f], points[1, b, k, f], phi[f]])
        starts.append(np.clip(at, lo[rows][k], hi[rows][k]))
        counts.append(chosen.sum(axis=1))
    if not starts:
        return np.empty((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(starts), np.concatenate(counts)


def _branch_minima(robot: Robot, lengths: np.ndarray, configs: np.ndarray, phi: np.ndarray):
    """The branch points (2, B, R, F) of every cable pair's circles over the phi grid, and the
    four-cable residual (R, F * B) at those that are local minima along their branch, inf elsewhere.
    Where a pair's circles meet, its own two cables fit exactly; where they miss, the branch point
    is their nearest approach (h = 0), off by |a| - l_i and |d - a| - l_j. In BRANCH_DTYPE: a start
    need only lie in its pose's basin, and the grid's half step (0.5 deg) already puts it millimetres off."""
    ax, ay = (a.astype(BRANCH_DTYPE) for a in robot.anchor_xy(configs))
    c, s = np.cos(phi).astype(BRANCH_DTYPE)[:, None], np.sin(phi).astype(BRANCH_DTYPE)[:, None]
    bx, by = robot.attachments[:, 0].astype(BRANCH_DTYPE), robot.attachments[:, 1].astype(BRANCH_DTYPE)
    cx = ax.T[:, None, :] - (c * bx - s * by)  # circle centres A_i - R(phi) B_i, (R, F, 4)
    cy = ay.T[:, None, :] - (s * bx + c * by)
    l = lengths.astype(BRANCH_DTYPE)[:, None, :]  # (R, 1, 4)
    l2 = l * l
    px, py, costs = [], [], []
    for i, j in PAIRS:
        dx, dy = cx[..., j] - cx[..., i], cy[..., j] - cy[..., i]
        d2 = dx * dx + dy * dy
        dist = np.sqrt(d2)
        with np.errstate(invalid="ignore", divide="ignore"):
            a = (l2[..., i] - l2[..., j] + d2) / (2.0 * dist)
            h2 = l2[..., i] - a * a
            miss = h2 < 0.0
            h = np.sqrt(np.where(miss, 0.0, h2))
            ux, uy = dx / dist, dy / dist
        own = np.where(miss, (np.abs(a) - l[..., i]) ** 2 + (np.abs(dist - a) - l[..., j]) ** 2, 0.0)
        base_x, base_y = cx[..., i] + a * ux, cy[..., i] + a * uy
        hx, hy = h * uy, h * ux
        for x, y in ((base_x - hx, base_y + hy), (base_x + hx, base_y - hy)):
            cost = own.copy()
            for k in set(range(4)) - {i, j}:
                ex, ey = cx[..., k] - x, cy[..., k] - y
                ex *= ex
                ey *= ey
                ex += ey
                np.sqrt(ex, out=ex)
                ex -= l[..., k]
                ex *= ex
                cost += ex
            px.append(x)
            py.append(y)
            costs.append(cost)
    points = np.stack([np.stack(px), np.stack(py)])  # (2, B, R, F): B = 12 branches
    cost = np.stack(costs)
    cost[~np.isfinite(cost)] = np.inf
    minima = cost.copy()
    minima[..., 1:][cost[..., 1:] > cost[..., :-1]] = np.inf  # along each branch, not above either neighbour
    minima[..., :-1][cost[..., :-1] > cost[..., 1:]] = np.inf
    return points, np.moveaxis(minima, 0, -1).reshape(len(lengths), -1)


def _first_of_basins(owners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which of `points` (M, 3) lie in no basin of an earlier kept point of the same owner (the first
    of each basin, in order): kept unless within SAME_BASIN of such a point on every axis. Greedy,
    a rank within its owner at a time over all owners at once (a few dozen ranks at most)."""
    if not len(owners):
        return np.zeros(0, dtype=bool)
    order = np.argsort(owners, kind="stable")
    grouped = owners[order]
    new_group = np.r_[True, grouped[1:] != grouped[:-1]]
    begins = np.flatnonzero(new_group)
    group = np.cumsum(new_group) - 1
    rank = np.arange(len(order)) - begins[group]
    width = int(rank.max()) + 1
    laid = np.zeros((len(begins), width, 3))
    laid[group, rank] = points[order]
    position, angle = SAME_BASIN
    present = np.zeros((len(begins), width), dtype=bool)
    present[group, rank] = True
    kept = np.zeros_like(present)
    for k in range(width):
        apart = np.abs(laid[:, k, None, :] - laid[:, :k, :]) > (position, position, angle)  # rank k against the earlier
        near = ~np.any(apart, axis=-1)  # (groups, k); a NaN point is near every point, as `>` is False
        kept[:, k] = present[:, k] & ~np.any(near & kept[:, :k], axis=1)
    out = np.empty(len(order), dtype=bool)
    out[order] = kept[group, rank]
    return out


def _widened(envelope: tuple[np.ndarray, np.ndarray], noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """The training envelope grown by TRAINED_MARGIN_SIGMA of each input's noise: lengths, anchor
    positions, inclinations."""
    sigma = noise.input_std()
    return envelope[0] - TRAINED_MARGIN_SIGMA * sigma, envelope[1] + TRAINED_MARGIN_SIGMA * sigma


def _distinct(pose, covariance, other, other_covariance) -> bool:
    """Whether two accepted poses are two answers: farther apart than either's covariance allows."""
    delta = (pose - other).tolist()
    return all(_mahalanobis2(delta, cov.tolist()) > DISTINCT_D2 for cov in (covariance, other_covariance))


def _mahalanobis2(delta: list[float], cov: list[list[float]]) -> float:
    """delta^T C^-1 delta for a symmetric 3 x 3 C by its cofactors (numpy's solve costs tens of us a call);
    NaN where C is singular or not finite, which no threshold passes: no evidence of a second answer."""
    (a, b, c), (_, d, e), (_, _, f) = cov
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    if det == 0.0:
        return math.nan
    x, y, z = delta
    return (ca * x * x + cd * y * y + cf * z * z + 2.0 * (cb * x * y + cc * x * z + ce * y * z)) / det


def _well_determined(covariance) -> bool:
    (sx, sy, sp), (cx, cy, cp) = WELL_DETERMINED, covariance
    return cx[0] <= sx * sx and cy[1] <= sy * sy and cp[2] <= sp * sp


def _within_reach(x, previous) -> bool:
    return all(abs(x[k] - previous[k]) <= WARM_REACH[k] for k in range(3))


def _on_bound(x, lo, hi) -> bool:
    return not all(lo[k] < x[k] < hi[k] for k in range(3))


def _past(deadline: float | None) -> bool:
    return deadline is not None and time.perf_counter() > deadline
