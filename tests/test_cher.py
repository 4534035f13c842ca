"""CHER's replay-time selection: the lambda schedule, the 1-NN similarity graph, the facility-location gain, and the
vectorized lazier-than-lazy greedy against a plain per-group reference of the corrected algorithm."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.core.strategy_config import CherConfig
from dcrl.services.learner.cher import (
    CherParameters,
    cher_lambda,
    cher_scores,
    diversity_gain,
    draw_pick_keys,
    lazier_than_lazy_greedy,
    nearest_neighbour_graph,
    neighbour_similarity,
    select_cher_indices,
)

OFFICIAL_BASE = 1.0001
"""The official code's lambda base, 1 + 1e-4."""


def official() -> CherParameters:
    """The sizes and schedule the config's `cher` section defaults to."""
    return CherParameters.from_config(CherConfig())


# --- reference: one group at a time, plain loops, coverage kept as the official `fa` keeps it (bug fixed) ---------


def reference_graph(goals: np.ndarray) -> tuple[list[int], list[float]]:
    """For each candidate the nearest other one (lowest index on ties) and the distance to it."""
    neighbours, distances = [], []
    for i in range(len(goals)):
        best_j, best = -1, math.inf
        for j in range(len(goals)):
            if j == i:
                continue
            squared = 0.0
            for a, b in zip(goals[i], goals[j], strict=True):
                squared += (float(a) - float(b)) ** 2
            if squared < best:
                best_j, best = j, squared
        neighbours.append(best_j)
        distances.append(math.sqrt(best))
    return neighbours, distances


def reference_similarity(distances: list[float]) -> list[float]:
    mean = sum(distances) / len(distances)
    if mean == 0:
        return [1.0] * len(distances)
    # np.exp, not math.exp: the two differ in the last bit for a few percent of arguments, and the comparison with
    # the vectorized code is exact.
    return [float(np.exp(-(d * d) / (mean * mean))) for d in distances]


def reference_select(goals: np.ndarray, achieved: np.ndarray, lam: float, keys: np.ndarray, samples: int) -> list[int]:
    """One group: each pick draws the `samples` unpicked candidates of smallest key (in key order) and keeps the
    first of highest facility-location gain minus lam * proximity; coverage changes only for the picked one."""
    neighbours, distances = reference_graph(goals)
    similarity = reference_similarity(distances)
    candidates = len(goals)
    coverage = [0.0] * candidates  # coverage[i]: the best similarity of i to a picked candidate

    def similarity_to(i: int, k: int) -> float:
        return similarity[i] if neighbours[i] == k else 0.0

    def gain(k: int) -> float:
        total = 0.0
        for i in range(candidates):
            total += max(0.0, similarity_to(i, k) - coverage[i])
        return total

    def proximity(k: int) -> float:
        squared = 0.0
        for a, b in zip(goals[k], achieved[k], strict=True):
            squared += (float(a) - float(b)) ** 2
        return math.sqrt(squared)

    remaining = list(range(candidates))
    picked: list[int] = []
    for key in keys:
        drawn = sorted(remaining, key=lambda c: key[c])[:samples]
        best, best_score = -1, -math.inf
        for k in drawn:
            score = gain(k) - lam * proximity(k)
            if score > best_score:
                best, best_score = k, score
        for i in range(candidates):
            coverage[i] = max(coverage[i], similarity_to(i, best))
        remaining.remove(best)
        picked.append(best)
    return picked


def reference_select_groups(goals, achieved, lam, keys, samples) -> np.ndarray:
    return np.array([reference_select(goals[b], achieved[b], lam, keys[:, b], samples) for b in range(goals.shape[0])])


# --- lambda ---------------------------------------------------------------------------------------------------------


def test_lambda_is_one_at_the_start_of_an_epoch_and_grows_geometrically():
    assert cher_lambda(0, OFFICIAL_BASE) == 1.0
    assert cher_lambda(1, OFFICIAL_BASE) == pytest.approx(1.0001, rel=1e-15)
    # 2000 updates per epoch (50 cycles x 40 batches): 1.0001 ** 2000 = exp(2000 ln 1.0001) = 1.22140...
    assert cher_lambda(2000, OFFICIAL_BASE) == pytest.approx(math.exp(2000 * math.log1p(1e-4)), rel=1e-12)
    assert cher_lambda(2000, OFFICIAL_BASE) == pytest.approx(1.2214, abs=1e-4)
    assert cher_lambda(3, base=2.0) == 8.0
    np.testing.assert_allclose(cher_lambda(np.array([0, 1, 2]), OFFICIAL_BASE), [1.0, 1.0001, 1.0001**2], rtol=1e-15)


def test_lambda_restarts_from_one_every_epoch_of_batches_whatever_the_evaluations():
    """The authors restart lambda each epoch (2,000 batches); it follows the batches, not the test schedule."""
    parameters = dataclasses.replace(official(), lambda_base=2.0, lambda_restart_batches=4)
    assert [parameters.lam(b) for b in range(10)] == [1.0, 2.0, 4.0, 8.0, 1.0, 2.0, 4.0, 8.0, 1.0, 2.0]
    assert official().lam(1999) == pytest.approx(1.0001**1999) and official().lam(2000) == 1.0
    with pytest.raises(ValueError, match="batch_number"):
        parameters.lam(-1)


@pytest.mark.parametrize("step", [-1, 1.5, True])
def test_lambda_refuses_a_step_that_is_not_a_count(step):
    with pytest.raises(ValueError, match="learning_step"):
        cher_lambda(step, OFFICIAL_BASE)


@pytest.mark.parametrize("base", [0.0, -1.0, math.inf, math.nan])
def test_lambda_refuses_a_bad_base(base):
    with pytest.raises(ValueError, match="base"):
        cher_lambda(1, base=base)


# --- graph, similarity, gain -----------------------------------------------------------------------------------------

# Four goals on a line at 0, 1, 3, 7 (x only): nearest others 1, 0, 1 (at 2; 7 is at 4), 2 (at 4).
LINE = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [7.0, 0.0, 0.0]]])


def test_nearest_neighbour_graph_on_four_points_by_hand():
    neighbour, distance = nearest_neighbour_graph(LINE)
    np.testing.assert_array_equal(neighbour, [[1, 0, 1, 2]])
    np.testing.assert_array_equal(distance, [[1.0, 1.0, 2.0, 4.0]])


def test_similarity_and_gain_on_four_points_by_hand():
    _, distance = nearest_neighbour_graph(LINE)
    similarity = neighbour_similarity(distance)
    # mean distance (1 + 1 + 2 + 4) / 4 = 2, so sim_i = exp(-d_i^2 / 4)
    e = math.exp
    np.testing.assert_allclose(similarity, [[e(-0.25), e(-0.25), e(-1.0), e(-4.0)]], rtol=1e-15)
    # 0 is the neighbour of 1; 1 of 0 and 2; 2 of 3; nobody's neighbour is 3, and 3 does not count itself
    gain = diversity_gain(np.array([[1, 0, 1, 2]]), similarity)
    np.testing.assert_allclose(gain, [[e(-0.25), e(-0.25) + e(-1.0), e(-4.0), 0.0]], rtol=1e-15)


def test_scores_subtract_lambda_times_the_distance_to_the_state_s_achieved_goal():
    achieved = LINE.copy()
    achieved[0, :, 1] = [0.0, 3.0, 0.0, 4.0]  # 1 and 3 are 3 and 4 away from their goals
    e = math.exp
    expected = [e(-0.25), e(-0.25) + e(-1.0) - 2 * 3.0, e(-4.0), 0.0 - 2 * 4.0]
    np.testing.assert_allclose(cher_scores(LINE, achieved, lam=2.0), [expected], rtol=1e-15)


def test_identical_goals_give_similarity_one_instead_of_nan():
    goals = np.ones((1, 5, 3))
    neighbour, distance = nearest_neighbour_graph(goals)
    np.testing.assert_array_equal(neighbour, [[1, 0, 0, 0, 0]])  # lowest other index on ties
    np.testing.assert_array_equal(distance, np.zeros((1, 5)))
    similarity = neighbour_similarity(distance)
    np.testing.assert_array_equal(similarity, np.ones((1, 5)))
    np.testing.assert_array_equal(diversity_gain(neighbour, similarity), [[4.0, 1.0, 0.0, 0.0, 0.0]])
    picked = select_cher_indices(goals, goals, 3, 1.0, np.random.default_rng(0))
    assert len(set(picked[0])) == 3


def test_duplicate_goals_are_neighbours_at_distance_zero():
    goals = np.array([[[0.1, 0.2, 0.3], [5.0, 5.0, 5.0], [0.1, 0.2, 0.3], [5.0, 5.0, 6.0]]], dtype=np.float32)
    neighbour, distance = nearest_neighbour_graph(goals)
    np.testing.assert_array_equal(neighbour, [[2, 3, 0, 1]])
    np.testing.assert_array_equal(distance, [[0.0, 1.0, 0.0, 1.0]])


def test_groups_are_independent():
    rng = np.random.default_rng(3)
    goals = rng.normal(size=(3, 10, 3))
    achieved = rng.normal(size=(3, 10, 3))
    together = cher_scores(goals, achieved, 1.3)
    for b in range(3):
        np.testing.assert_array_equal(together[b], cher_scores(goals[b : b + 1], achieved[b : b + 1], 1.3)[0])


# --- the greedy ------------------------------------------------------------------------------------------------------


def test_greedy_keeps_the_best_of_the_drawn_and_the_first_drawn_on_ties():
    scores = np.array([[0.0, 5.0, 1.0, 5.0, 2.0]])
    keys = np.array(
        [
            [[0.9, 0.3, 0.5, 0.1, 0.7]],  # draws 3, 1, 2: 3 and 1 tie at 5, 3 was drawn first
            [[0.9, 0.3, 0.5, 0.1, 0.7]],  # 3 is gone: draws 1, 2, 4 -> 1
            [[0.1, 0.3, 0.5, 0.2, 0.7]],  # draws 0, 2, 4 -> 4
        ]
    )
    np.testing.assert_array_equal(lazier_than_lazy_greedy(scores, keys, 3), [[3, 1, 4]])
    np.testing.assert_array_equal(lazier_than_lazy_greedy(scores, keys, 1), [[3, 1, 0]])


def test_greedy_equals_the_reference_on_random_groups():
    rng = np.random.default_rng(7)
    goals = rng.normal(size=(4, 40, 3))
    achieved = goals + 0.5 * rng.normal(size=goals.shape)
    keys = draw_pick_keys(rng, 4, 40, 20)
    for lam in (0.0, 1.0, 1.2214):
        picked = lazier_than_lazy_greedy(cher_scores(goals, achieved, lam), keys, 3)
        np.testing.assert_array_equal(picked, reference_select_groups(goals, achieved, lam, keys, 3))


def test_select_consumes_the_generator_as_draw_pick_keys():
    goals = np.random.default_rng(1).normal(size=(5, 16, 3)).astype(np.float32)
    achieved = goals + np.float32(0.1)
    picked = select_cher_indices(goals, achieved, 8, 1.1, np.random.default_rng(42))
    keys = draw_pick_keys(np.random.default_rng(42), 5, 16, 8)
    np.testing.assert_array_equal(picked, reference_select_groups(goals, achieved, 1.1, keys, 3))


def test_paper_size_selection_picks_distinct_candidates_in_every_group():
    rng = np.random.default_rng(0)
    goals = rng.normal(size=(64, 128, 3)).astype(np.float32)
    achieved = (goals + 0.05 * rng.normal(size=goals.shape)).astype(np.float32)
    picked = official().select(goals, achieved, batch_number=100, rng=rng)
    assert picked.shape == (64, 64)
    assert ((picked >= 0) & (picked < 128)).all()
    assert all(len(set(row)) == 64 for row in picked)


def test_picks_can_use_all_but_samples_minus_one_candidates():
    goals = np.random.default_rng(2).normal(size=(2, 6, 3))
    picked = select_cher_indices(goals, goals, 4, 1.0, np.random.default_rng(0), samples_per_pick=3)
    assert all(len(set(row)) == 4 for row in picked)
    with pytest.raises(ValueError, match="picks_per_group"):
        select_cher_indices(goals, goals, 5, 1.0, np.random.default_rng(0), samples_per_pick=3)


# Candidate 0 is the neighbour of 1, 2 and 3 (a hub, gain ~3) but 2 away from its achieved goal; candidate 4 is
# nobody's neighbour (gain 0) and sits on its achieved goal.
HUB = np.array([[[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [3.0, 3.0, 3.0]]])
HUB_ACHIEVED = HUB.copy()
HUB_ACHIEVED[0, 0] = [2.0, 0, 0]
HUB_ACHIEVED[0, 1:4] += 1.0


def test_without_lambda_the_pick_favours_diversity():
    assert select_cher_indices(HUB, HUB_ACHIEVED, 1, 0.0, np.random.default_rng(0), samples_per_pick=5)[0, 0] == 0


def test_with_a_huge_lambda_the_pick_favours_proximity():
    assert select_cher_indices(HUB, HUB_ACHIEVED, 1, 1e6, np.random.default_rng(0), samples_per_pick=5)[0, 0] == 4
    # With the best of 3, every pick is the drawn candidate closest to its achieved goal.
    rng = np.random.default_rng(5)
    goals = rng.normal(size=(3, 30, 3))
    achieved = goals + rng.normal(size=goals.shape)
    proximity = np.linalg.norm(goals - achieved, axis=2)
    keys = draw_pick_keys(rng, 3, 30, 10)
    picked = lazier_than_lazy_greedy(cher_scores(goals, achieved, 1e9), keys, 3)
    proximity_only = lazier_than_lazy_greedy(-proximity, keys, 3)
    np.testing.assert_array_equal(picked, proximity_only)


@settings(max_examples=150, deadline=None)
@given(
    groups=st.integers(1, 3),
    candidates=st.integers(2, 9),
    goal_dim=st.integers(1, 3),
    grid=st.sampled_from([2, 3, 10]),
    picks_fraction=st.floats(0.0, 1.0),
    samples=st.integers(1, 4),
    lam=st.sampled_from([0.0, 0.5, 1.0, 1.2214, 100.0]),
    seed=st.integers(0, 2**32 - 1),
)
def test_vectorized_selection_equals_the_reference(
    groups, candidates, goal_dim, grid, picks_fraction, samples, lam, seed
):
    samples = min(samples, candidates)
    picks = 1 + int(picks_fraction * (candidates - samples))  # 1 .. candidates - samples + 1
    rng = np.random.default_rng(seed)
    # Goals on a coarse integer grid: duplicates, equidistant neighbours and equal scores are frequent.
    goals = rng.integers(0, grid, size=(groups, candidates, goal_dim)).astype(np.float32)
    achieved = rng.integers(0, grid, size=(groups, candidates, goal_dim)).astype(np.float32)
    keys = draw_pick_keys(np.random.default_rng(seed + 1), groups, candidates, picks)
    picked = select_cher_indices(goals, achieved, picks, lam, np.random.default_rng(seed + 1), samples)
    np.testing.assert_array_equal(picked, reference_select_groups(goals, achieved, lam, keys, samples))
    assert all(len(set(row)) == picks for row in picked)


# --- validation and parameters ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("goals", "achieved", "match"),
    [
        (np.zeros((4, 3)), np.zeros((4, 3)), "shape"),
        (np.zeros((1, 1, 3)), np.zeros((1, 1, 3)), "candidates >= 2"),
        (np.full((1, 4, 3), np.nan), np.zeros((1, 4, 3)), "finite"),
        (np.zeros((1, 4, 3)), np.zeros((1, 5, 3)), "achieved_goals"),
    ],
)
def test_selection_refuses_bad_goals(goals, achieved, match):
    with pytest.raises(ValueError, match=match):
        select_cher_indices(goals, achieved, 1, 1.0, np.random.default_rng(0))


@pytest.mark.parametrize("lam", [-0.1, math.inf, math.nan])
def test_selection_refuses_a_bad_lambda(lam):
    with pytest.raises(ValueError, match="lambda"):
        cher_scores(np.zeros((1, 4, 3)), np.zeros((1, 4, 3)), lam)


def test_greedy_refuses_mismatched_keys():
    with pytest.raises(ValueError, match="keys"):
        lazier_than_lazy_greedy(np.zeros((2, 5)), np.zeros((3, 1, 5)), 3)
    with pytest.raises(ValueError, match="finite"):
        lazier_than_lazy_greedy(np.zeros((1, 5)), np.full((1, 1, 5), np.inf), 3)


def test_the_configs_defaults_are_the_official_sizes_and_schedule():
    parameters = official()
    assert (parameters.candidates_per_group, parameters.picks_per_group, parameters.samples_per_pick) == (128, 64, 3)
    assert parameters.lam(0) == 1.0
    assert parameters.lam(1999) == cher_lambda(1999, OFFICIAL_BASE) and parameters.lam(2000) == 1.0  # an epoch
    assert parameters.groups_for(4096) == 64
    with pytest.raises(ValueError, match="multiple"):
        parameters.groups_for(100)
    with pytest.raises(ValueError, match="candidates_per_group"):
        parameters.select(np.zeros((1, 64, 3)), np.zeros((1, 64, 3)), 0, np.random.default_rng(0))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"candidates_per_group": 1}, "candidates_per_group"),
        ({"picks_per_group": 0}, "picks_per_group"),
        ({"samples_per_pick": 0}, "samples_per_pick"),
        ({"candidates_per_group": 8, "picks_per_group": 7, "samples_per_pick": 3}, "samples_per_pick - 1"),
        ({"lambda_base": 0.0}, "lambda_base"),
        ({"lambda_restart_batches": 0}, "lambda_restart_batches"),
    ],
)
def test_parameters_refuse_impossible_sizes(fields, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(official(), **fields)
