"""CHER: Curriculum-guided Hindsight Experience Replay (Fang et al., 2019), the replay-time minibatch selection.

Per training batch the learner draws candidate transitions with HER "future" relabeling, and CHER keeps a subset of
them chosen greedily by a score that trades the diversity of the kept goals against their proximity to what the
agent already achieves. Everything here works on many independent groups at once: a paper-scale batch of 4096 is 64
groups of 64 picks out of 128 candidates each, as 64 workers of the official program would each select their own
batch of 64, and every pick step is one numpy step over all groups.

The score of candidate k, for one group of C candidates with goals g (the goal each transition is trained on, after
relabeling) and achieved goals ag:

- Similarity graph: NN(i) is the nearest other candidate of i by the Euclidean distance between goals, d_i that
  distance, and sim_i = exp(-d_i^2 / mean(d)^2), the mean over the group. The official program builds it with a
  1-nearest-neighbour kd tree that leaves each query point out, so i has exactly one neighbour (ties between
  equidistant neighbours fall to the lowest index here). When every goal of a group is the same point, every d_i and
  mean(d) are 0; the official formula gives 0/0 = NaN there (and its greedy then fails: no NaN score beats -inf,
  so it removes index -1 from the list of candidates and raises). Here every sim_i is then 1, the limit of a
  neighbour that coincides with i.
- Diversity (facility location): the coverage of i by a selected set A is max over k in A of sim(i, k), with
  sim(i, k) = sim_i when k = NN(i) and 0 otherwise; the gain of adding k is the increase of the summed coverage,
  sum over the not yet covered i with NN(i) = k of sim_i. Candidate k does not cover itself (NN(k) is never k).
  Because each i has a single neighbour, i is covered exactly when NN(i) is selected, so picking k never changes
  the gain of another candidate, and k is picked at most once: the gain is the same at every step,
  gain_k = sum_{i: NN(i) = k} sim_i, one bincount.
- Proximity: minus lambda * ||g_k - ag_k||, where ag_k is the achieved goal of the transition's state (the official
  code uses the sampled transition's 'ag', the achieved goal at time t, not 'ag_2' of the next state that the
  reward is computed from). For a relabeled transition that is the distance still to go to the future achieved goal.
- lambda = (1 + 1e-4) ** learning_step, with learning_step counting the batches selected since the start of the
  epoch (the official program resets it each epoch): with 50 cycles of 40 updates it rises from 1 to about 1.22.
  Here the restart comes every `lambda_restart_batches` (2,000) batches, so the schedule is the authors' whatever
  the evaluation interval (an epoch of the paper preset's updates is also 2,000: each stands for one update of
  every worker).

"Lazier than lazy greedy": each of the picks draws samples_per_pick (3) candidates uniformly without replacement
from those not yet picked and keeps the one of highest score (the first drawn among equal scores).

Deliberate difference from the official program, a bookkeeping bug in its greedy. It keeps one coverage state and,
while scanning the 3 drawn candidates, replaces that state by the provisional best's "coverage after adding me",
each computed from the state left by the previous provisional best. When a later candidate of the same draw wins,
its state therefore still holds the coverage of the earlier provisional best, which was not picked. That earlier one
stays in the pool but from then on its gain is 0 (the points it covers count as covered), so whenever it is drawn
again it competes on proximity alone; the selection depends on the order of the draw in a way the method does not
describe. We implement the greedy as described (coverage only from picked candidates). Given the same draws, a
plain transcription of the official loop picks the same candidate as this one at 83-88% of the pick positions (89-92%
of the selected sets agree) on random groups of 128 -> 64, and the transcription with the fix agrees on all of them.
Consequence of the fix: as explained above, with a 1-nearest-neighbour graph the gain does not depend on what was
picked, so each pick is the best of the draw by a fixed score, which is what makes one numpy step per pick
possible.
"""

from __future__ import annotations

import dataclasses
import math
from typing import overload

import numpy as np
from scipy.spatial.distance import cdist

from dcrl.core.strategy_config import CherConfig


@overload
def cher_lambda(learning_step: int, base: float) -> float: ...


@overload
def cher_lambda(learning_step: np.ndarray, base: float) -> np.ndarray: ...


def cher_lambda(learning_step: int | np.ndarray, base: float) -> float | np.ndarray:
    """lambda = base ** learning_step, the weight of proximity against diversity (the official lambda_starter is 1).

    learning_step is the number of batches selected since the epoch began (0 for the first), so lambda is 1 at the
    start of each epoch and grows geometrically: 1.0001 ** 2000 = 1.2214 after 2000 updates. An array of steps
    gives an array of lambdas.
    """
    if not (math.isfinite(base) and base > 0):
        raise ValueError(f"the lambda base must be finite and > 0, got {base}")
    steps = np.asarray(learning_step)
    if not np.issubdtype(steps.dtype, np.integer) or (steps < 0).any():
        raise ValueError(f"learning_step must be an integer >= 0 (or an array of them), got {learning_step!r}")
    lam = np.power(float(base), steps.astype(np.float64))
    if not np.isfinite(lam).all():
        raise ValueError(f"lambda = {base} ** {learning_step} overflows")
    return float(lam) if steps.ndim == 0 else lam


def _check_goals(goals: np.ndarray, name: str) -> np.ndarray:
    goals = np.asarray(goals, dtype=np.float64)
    if goals.ndim != 3 or goals.shape[0] < 1 or goals.shape[1] < 2 or goals.shape[2] < 1:
        raise ValueError(f"{name} must have shape (groups >= 1, candidates >= 2, goal_dim >= 1), got {goals.shape}")
    if not np.isfinite(goals).all():
        raise ValueError(f"{name} must be finite")
    return goals


def nearest_neighbour_graph(goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 1-nearest-neighbour graph of each group's goals, each candidate leaving itself out.

    goals (groups, C, G) -> (neighbour, distance), both (groups, C): neighbour[b, i] is the index of the nearest
    other candidate of i in group b (the lowest index among equidistant ones), distance[b, i] the Euclidean
    distance to it. Squared distances are sums of squared coordinate differences, exact 0 for equal goals (no
    |a|^2 + |b|^2 - 2ab cancellation), so duplicate goals, common once HER relabels with the achieved goals of an
    object that has not moved, are each other's neighbours at distance 0.

    One (C, C) scipy cdist per group: for C = 128 its C loop is several times faster than numpy broadcasting over
    all groups at once, which streams (groups, C, C) temporaries (8 MB each at 64 x 128) through memory, and faster
    than building kd trees. The loop is over groups, not samples.
    """
    goals = _check_goals(goals, "goals")
    groups, candidates, _ = goals.shape
    diagonal = np.arange(candidates)
    neighbour = np.empty((groups, candidates), dtype=np.intp)
    squared_distance = np.empty((groups, candidates))
    for group in range(groups):
        squared = cdist(goals[group], goals[group], "sqeuclidean")
        squared[diagonal, diagonal] = np.inf  # a candidate is not its own neighbour
        neighbour[group] = np.argmin(squared, axis=1)
        squared_distance[group] = squared[diagonal, neighbour[group]]
    distance = np.sqrt(squared_distance)
    return neighbour, distance


def neighbour_similarity(distance: np.ndarray) -> np.ndarray:
    """sim_i = exp(-d_i^2 / mean(d)^2) per group (distance (groups, C) -> (groups, C)).

    A group whose distances are all 0 (every goal the same point) has similarity 1 everywhere: the official
    formula is 0/0 there, and 1 is its limit for a neighbour at distance 0.
    """
    distance = np.asarray(distance, dtype=np.float64)
    if distance.ndim != 2 or distance.shape[1] < 1:
        raise ValueError(f"distance must have shape (groups, candidates >= 1), got {distance.shape}")
    if not (np.isfinite(distance).all() and (distance >= 0).all()):
        raise ValueError("distances must be finite and >= 0")
    mean = distance.mean(axis=1, keepdims=True)
    degenerate = mean == 0
    # Where the mean is 0 every distance is 0 too; dividing by 1 there gives exp(0) = 1 without a 0/0.
    scale = np.where(degenerate, 1.0, mean)
    return np.exp(-np.square(distance) / np.square(scale))


def diversity_gain(neighbour: np.ndarray, similarity: np.ndarray) -> np.ndarray:
    """Facility-location gain of each candidate: gain[b, k] = sum of similarity[b, i] over i with neighbour[b, i] = k.

    Under the corrected greedy this is the gain at every step (see the module docstring): a point is covered only
    by its one neighbour, and a candidate is picked at most once. A candidate nobody has as neighbour gains 0.
    """
    neighbour = np.asarray(neighbour)
    similarity = np.asarray(similarity, dtype=np.float64)
    if neighbour.ndim != 2 or neighbour.shape != similarity.shape:
        raise ValueError(
            f"neighbour and similarity must both have shape (groups, candidates), got {neighbour.shape}, "
            f"{similarity.shape}"
        )
    groups, candidates = neighbour.shape
    if not np.issubdtype(neighbour.dtype, np.integer) or ((neighbour < 0) | (neighbour >= candidates)).any():
        raise ValueError(f"neighbours must be integer candidate indices in [0, {candidates})")
    # One bincount over all groups: group b's candidates occupy the bins b*C .. b*C + C-1.
    flat = (neighbour + candidates * np.arange(groups)[:, None]).ravel()
    return np.bincount(flat, weights=similarity.ravel(), minlength=groups * candidates).reshape(groups, candidates)


def cher_scores(goals: np.ndarray, achieved_goals: np.ndarray, lam: float) -> np.ndarray:
    """Score of every candidate, (groups, C): diversity gain - lam * ||goal - achieved goal of its state||."""
    goals = _check_goals(goals, "goals")
    achieved_goals = _check_goals(achieved_goals, "achieved_goals")
    if achieved_goals.shape != goals.shape:
        raise ValueError(f"achieved_goals must have the shape of goals {goals.shape}, got {achieved_goals.shape}")
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"lambda must be finite and >= 0, got {lam}")
    neighbour, distance = nearest_neighbour_graph(goals)
    gain = diversity_gain(neighbour, neighbour_similarity(distance))
    proximity = np.sqrt(np.square(goals - achieved_goals).sum(axis=2))
    return gain - lam * proximity


def draw_pick_keys(rng: np.random.Generator, groups: int, candidates: int, picks: int) -> np.ndarray:
    """The randomness of one selection: uniform keys (picks, groups, candidates), drawn in one call.

    At pick t, group b draws the samples_per_pick not-yet-picked candidates of smallest keys[t, b], in increasing
    key order: iid uniform keys make that a uniform draw without replacement, in a uniformly random order.
    """
    if groups < 1 or candidates < 1 or picks < 1:
        raise ValueError(f"need groups, candidates and picks >= 1, got {groups}, {candidates}, {picks}")
    return rng.random((picks, groups, candidates))


def lazier_than_lazy_greedy(scores: np.ndarray, keys: np.ndarray, samples_per_pick: int = 3) -> np.ndarray:
    """The candidates picked in each group, (groups, picks), in pick order, from fixed scores and injected draws.

    scores (groups, C); keys (picks, groups, C) as draw_pick_keys makes them. Pick t of group b keeps, among the
    samples_per_pick not-yet-picked candidates of smallest keys[t, b], the one of highest score, the earliest drawn
    (smallest key) among equal scores, as the official loop keeps the first strict maximum. Picks within a group
    are distinct. Every pick must still find samples_per_pick candidates: picks + samples_per_pick - 1 <= C.
    """
    scores = np.asarray(scores, dtype=np.float64)
    keys = np.asarray(keys, dtype=np.float64)
    if scores.ndim != 2 or keys.ndim != 3 or keys.shape[1:] != scores.shape:
        raise ValueError(
            f"need scores (groups, candidates) and keys (picks, groups, candidates), got {scores.shape}, {keys.shape}"
        )
    if np.isnan(scores).any() or not np.isfinite(keys).all():
        raise ValueError("scores must not be NaN and keys must be finite")
    picks = keys.shape[0]
    groups, candidates = scores.shape
    if samples_per_pick < 1 or picks < 1 or picks + samples_per_pick - 1 > candidates:
        raise ValueError(
            f"need samples_per_pick >= 1, picks >= 1 and picks + samples_per_pick - 1 <= candidates, got "
            f"samples_per_pick = {samples_per_pick}, picks = {picks}, candidates = {candidates}"
        )
    rows = np.arange(groups)
    flat_scores = scores.ravel()
    row_offset = (rows * candidates)[:, None]  # drawn + row_offset indexes flat_scores
    taken = np.zeros((groups, candidates))  # +inf on the picked candidates: their keys never come out smallest
    picked = np.empty((groups, picks), dtype=np.intp)
    for t in range(picks):  # one vectorized step over all groups per pick: each pick depends on the previous
        key = keys[t] + taken
        # The samples_per_pick smallest keys one argmin at a time (cheaper than argpartition for 3 of 128), which
        # also leaves them in increasing key order, the order of the draw.
        drawn = np.empty((groups, samples_per_pick), dtype=np.intp)
        for j in range(samples_per_pick):
            drawn[:, j] = key.argmin(axis=1)
            key[rows, drawn[:, j]] = np.inf
        # argmax keeps the first of equal scores, the earliest drawn
        best = drawn[rows, flat_scores[drawn + row_offset].argmax(axis=1)]
        taken[rows, best] = np.inf
        picked[:, t] = best
    return picked


def select_cher_indices(
    goals: np.ndarray,
    achieved_goals: np.ndarray,
    picks_per_group: int,
    lam: float,
    rng: np.random.Generator,
    samples_per_pick: int = 3,
) -> np.ndarray:
    """CHER's selection in each group: the candidate indices (groups, picks_per_group), distinct within a group.

    goals (groups, C, G): the goal each candidate transition is trained on (relabeled by HER or not);
    achieved_goals (groups, C, G): the achieved goal of each candidate's state (time t, not t + 1); lam: the
    proximity weight (cher_lambda). Consumes rng exactly as draw_pick_keys(rng, groups, C, picks_per_group).
    The rewards of the kept transitions are computed after the selection, from their next achieved goals.
    """
    scores = cher_scores(goals, achieved_goals, lam)
    groups, candidates = scores.shape
    if picks_per_group < 1 or samples_per_pick < 1 or picks_per_group + samples_per_pick - 1 > candidates:
        raise ValueError(
            f"need picks_per_group >= 1, samples_per_pick >= 1 and picks_per_group + samples_per_pick - 1 <= "
            f"candidates = {candidates}, got {picks_per_group}, {samples_per_pick}"
        )
    keys = draw_pick_keys(rng, groups, candidates, picks_per_group)
    return lazier_than_lazy_greedy(scores, keys, samples_per_pick)


@dataclasses.dataclass(frozen=True)
class CherParameters:
    """CHER's sizes and schedule (the official ones, 128 candidates -> 64 picks, best of 3, are the defaults of the
    config's `cher` section, declared there once: `CherParameters.from_config`).

    A batch of `groups * picks_per_group` transitions is drawn as `groups * candidates_per_group` HER candidates
    (groups on axis 0), each group selected independently.
    """

    candidates_per_group: int
    picks_per_group: int
    samples_per_pick: int
    lambda_base: float
    lambda_restart_batches: int

    @classmethod
    def from_config(cls, config: CherConfig) -> CherParameters:
        return cls(
            config.candidates_per_group,
            config.picks_per_group,
            config.samples_per_pick,
            config.lambda_base,
            config.lambda_restart_batches,
        )

    def __post_init__(self) -> None:
        if self.candidates_per_group < 2:
            raise ValueError(
                f"candidates_per_group must be >= 2 (a goal needs a neighbour), got {self.candidates_per_group}"
            )
        if self.picks_per_group < 1 or self.samples_per_pick < 1:
            raise ValueError(
                f"picks_per_group and samples_per_pick must be >= 1, got {self.picks_per_group}, "
                f"{self.samples_per_pick}"
            )
        if self.picks_per_group + self.samples_per_pick - 1 > self.candidates_per_group:
            raise ValueError(
                f"every pick must find samples_per_pick unpicked candidates: need picks_per_group + "
                f"samples_per_pick - 1 <= candidates_per_group, got {self.picks_per_group} + "
                f"{self.samples_per_pick} - 1 > {self.candidates_per_group}"
            )
        if not (math.isfinite(self.lambda_base) and self.lambda_base > 0):
            raise ValueError(f"lambda_base must be finite and > 0, got {self.lambda_base}")
        if self.lambda_restart_batches < 1:
            raise ValueError(f"lambda_restart_batches must be >= 1, got {self.lambda_restart_batches}")

    def groups_for(self, batch_size: int) -> int:
        """How many groups make a batch of batch_size transitions (it must be a multiple of picks_per_group)."""
        if batch_size < 1 or batch_size % self.picks_per_group:
            raise ValueError(
                f"the batch size must be a positive multiple of picks_per_group = {self.picks_per_group}, "
                f"got {batch_size}"
            )
        return batch_size // self.picks_per_group

    def lam(self, batch_number: int) -> float:
        """lambda for the batch_number-th batch selected since the run began (from 0): the schedule restarts from 1
        every lambda_restart_batches batches, as the authors' restarts every epoch."""
        if batch_number < 0:
            raise ValueError(f"batch_number must be >= 0, got {batch_number}")
        return cher_lambda(batch_number % self.lambda_restart_batches, self.lambda_base)

    def select(
        self, goals: np.ndarray, achieved_goals: np.ndarray, batch_number: int, rng: np.random.Generator
    ) -> np.ndarray:
        """select_cher_indices with these sizes; goals must hold candidates_per_group candidates per group."""
        goals = np.asarray(goals)
        if goals.ndim != 3 or goals.shape[1] != self.candidates_per_group:
            raise ValueError(
                f"goals must have shape (groups, candidates_per_group = {self.candidates_per_group}, goal_dim), "
                f"got {goals.shape}"
            )
        return select_cher_indices(
            goals, achieved_goals, self.picks_per_group, self.lam(batch_number), rng, self.samples_per_pick
        )
