"""HGG: the trajectory pool, the cost w(i, j), the min-cost matching, D and the goal noise."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.core.checkpoint import load_checkpoint, save_atomically
from dcrl.core.data import Episode
from dcrl.services.curriculum import hgg
from dcrl.services.curriculum.hgg import (
    TrajectoryPool,
    hgg_cost_matrix,
    match_goals,
    max_goal_distance,
    padding_copies,
    perturb_goals,
    trajectory_values,
)


def _moving(start: float, steps: int = 3, goal_dim: int = 3) -> np.ndarray:
    """A trajectory whose first coordinate goes from start to start + 1 in `steps` rows: it moved by 1."""
    trajectory = np.zeros((steps, goal_dim), dtype=np.float32)
    trajectory[:, 0] = start + np.linspace(0.0, 1.0, steps)
    return trajectory


# --- TrajectoryPool ---------------------------------------------------------------------------------------------


def test_pool_keeps_the_last_capacity_trajectories_oldest_first():
    pool = TrajectoryPool(capacity=3)
    for k in range(5):
        assert pool.insert(_moving(10.0 * k), np.full(2, k, dtype=np.float32))
    assert len(pool) == 3
    achieved, initial = pool.trajectories()
    np.testing.assert_array_equal(achieved[:, 0, 0], [20.0, 30.0, 40.0])
    np.testing.assert_array_equal(initial[:, 0], [2.0, 3.0, 4.0])
    achieved[:] = -1.0  # a copy: the pool is unchanged
    np.testing.assert_array_equal(pool.trajectories()[0][:, 0, 0], [20.0, 30.0, 40.0])


def test_pool_keeps_only_trajectories_whose_last_goal_moved_more_than_the_threshold():
    pool = TrajectoryPool(capacity=10, min_movement=0.01)
    still = np.zeros((4, 3), dtype=np.float32)
    assert not pool.insert(still, np.zeros(2))
    # Out and back: it moved on the way, but the last achieved goal is where the first was (first vs last, as HGG).
    out_and_back = still.copy()
    out_and_back[1:3, 0] = 0.5
    assert not pool.insert(out_and_back, np.zeros(2))
    above = still.copy()
    above[-1, 1] = 0.0101
    assert pool.insert(above, np.zeros(2))
    assert len(pool) == 1
    # Exactly the threshold is not more than it (0.25 and 0.5 are exact in float32).
    strict = TrajectoryPool(capacity=10, min_movement=0.25)
    at_threshold = still.copy()
    at_threshold[-1, 2] = 0.25
    assert not strict.insert(at_threshold, np.zeros(2))
    at_threshold[-1, 2] = 0.5
    assert strict.insert(at_threshold, np.zeros(2))


def test_pool_takes_an_episode_with_its_first_observation_and_refuses_other_shapes():
    steps = 4
    observation = np.arange((steps + 1) * 5, dtype=np.float32).reshape(steps + 1, 5)
    episode = Episode(
        observation=observation,
        achieved_goal=_moving(0.0, steps + 1),
        action=np.zeros((steps, 4), dtype=np.float32),
        goal=np.zeros(3, dtype=np.float32),
        desired_goal=np.zeros(3, dtype=np.float32),
        success=False,
        exploration=True,
        policy_version=0,
    )
    pool = TrajectoryPool(capacity=2)
    assert pool.add_episode(episode)
    np.testing.assert_array_equal(pool.trajectories()[1], observation[:1])
    with pytest.raises(ValueError, match="shape"):
        pool.insert(_moving(0.0, steps + 2), observation[0])
    with pytest.raises(ValueError, match="shape"):
        pool.insert(_moving(0.0, steps + 1), observation[0, :3])
    with pytest.raises(ValueError, match="NaN"):
        pool.insert(np.full((steps + 1, 3), np.nan), observation[0])


def test_pool_state_round_trips_through_a_checkpoint(tmp_path):
    pool = TrajectoryPool(capacity=3)
    for k in range(4):
        pool.insert(_moving(float(k)), np.full(2, k))
    path = tmp_path / "pool.pt"
    save_atomically({"pool": pool.state_dict()}, path)
    restored = TrajectoryPool(capacity=3)
    restored.load_state_dict(load_checkpoint(path)["pool"])
    for mine, theirs in zip(pool.trajectories(), restored.trajectories(), strict=True):
        np.testing.assert_array_equal(mine, theirs)
    # FIFO continues: the next insert evicts the oldest of the restored ones.
    for each in (pool, restored):
        each.insert(_moving(9.0), np.full(2, 9))
    np.testing.assert_array_equal(restored.trajectories()[0], pool.trajectories()[0])
    np.testing.assert_array_equal(restored.trajectories()[0][:, 0, 0], [2.0, 3.0, 9.0])

    empty = TrajectoryPool(capacity=3)
    restored.load_state_dict(empty.state_dict())
    assert len(restored) == 0
    numpy_state = {
        **pool.state_dict(),
        "achieved_goal": pool.trajectories()[0],
        "initial_observation": np.zeros((3, 2)),
    }
    restored.load_state_dict(numpy_state)
    assert len(restored) == 3
    with pytest.raises(ValueError, match="capacity 3"):
        TrajectoryPool(capacity=4).load_state_dict(pool.state_dict())


def test_padding_copies_repeat_the_pool_cyclically_up_to_capacity():
    # A pool of 3 padded to 10 entries: [0 1 2 0 1 2 0 1 2 0] -> trajectory 0 four times, 1 and 2 three times.
    np.testing.assert_array_equal(padding_copies(3, 10), [4, 3, 3])
    np.testing.assert_array_equal(padding_copies(10, 10), np.ones(10))
    assert len(padding_copies(0, 10)) == 0
    pool = TrajectoryPool(capacity=5)
    pool.insert(_moving(0.0), np.zeros(2))
    pool.insert(_moving(1.0), np.zeros(2))
    np.testing.assert_array_equal(pool.copies(), [3, 2])


def test_trajectory_values_pair_each_achieved_goal_with_its_own_initial_observation():
    achieved = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)
    initial = np.array([[100.0], [200.0]], dtype=np.float32)
    calls = []

    def value(observations, goals):
        calls.append(len(observations))
        return observations[:, 0] + goals[:, 0] * 10 + goals[:, 1]

    values = trajectory_values(value, achieved, initial)
    expected = [[initial[i, 0] + achieved[i, t, 0] * 10 + achieved[i, t, 1] for t in range(3)] for i in range(2)]
    np.testing.assert_allclose(values, expected)
    assert calls == [6]  # one call for the whole pool
    with pytest.raises(ValueError, match="one value per pair"):
        trajectory_values(lambda o, g: np.zeros(2), achieved, initial)


# --- The cost w(i, j) -------------------------------------------------------------------------------------------


def test_cost_of_two_trajectories_and_two_tasks_by_hand():
    gamma, max_distance, c, L = 0.5, 2.0, 3.0, 5.0
    # Goals in the plane; two steps per trajectory.
    achieved = np.array([[[0.0, 0.0], [3.0, 4.0]], [[1.0, 0.0], [1.0, 1.0]]])
    # Clip range [-1/(1-gamma), 0] = [-2, 0]; V (1-gamma) D / L = V * 0.5 * 2 / 5 = V / 5.
    values = np.array([[0.0, -1.0], [-5.0, 0.5]])  # clipped to [[0, -1], [-2, 0]]: penalties [[0, .2], [.4, 0]]
    starts = np.array([[0.0, 0.0], [1.0, 1.0]])
    goals = np.array([[3.0, 4.0], [1.0, 2.0]])
    cost, best = hgg_cost_matrix(achieved, values, starts, goals, gamma, max_distance, c, L)
    # (0, task 0): steps 5 + 0 and 0 + 0.2 -> 0.2 at t = 1; start 0 -> 0.2.
    # (0, task 1): steps sqrt(5) + 0 = 2.236 and sqrt(8) + 0.2 = 3.028 -> 2.236 at t = 0; start 3 sqrt(2).
    # (1, task 0): steps sqrt(20) + 0.4 = 4.872 and sqrt(13) = 3.606 -> t = 1; start 3 * 1.
    # (1, task 1): steps 2 + 0.4 = 2.4 and 1 + 0 -> 1 at t = 1; start 3 * 1.
    expected = [[0.2, math.sqrt(5) + 3 * math.sqrt(2)], [math.sqrt(13) + 3.0, 1.0 + 3.0]]
    np.testing.assert_allclose(cost, expected, rtol=1e-12)
    np.testing.assert_array_equal(best, [[1, 0], [1, 1]])


def _reference_cost(achieved, values, starts, goals, gamma, max_distance, c, L):
    """w(i, j) written plainly, loop by loop, as in the authors' code."""
    P, J = len(achieved), len(goals)
    cost, best = np.zeros((P, J)), np.zeros((P, J), dtype=int)
    for i in range(P):
        value = np.clip(values[i], -1.0 / (1.0 - gamma), 0.0)
        for j in range(J):
            bracket = np.sqrt(((achieved[i] - goals[j]) ** 2).sum(axis=1)) - value / (L / max_distance / (1 - gamma))
            cost[i, j] = bracket.min() + c * np.sqrt(((achieved[i][0] - starts[j]) ** 2).sum())
            best[i, j] = bracket.argmin()
    return cost, best


@pytest.mark.parametrize(("P", "chunk"), [(1, None), (7, None), (300, None), (300, 7)])
def test_cost_matrix_matches_the_plain_loops(P, chunk, monkeypatch):
    rng = np.random.default_rng(P)
    steps, J = 51, 13
    if chunk is not None:  # 7 trajectories a chunk: 43 chunks, the last one short
        monkeypatch.setattr(hgg, "_CHUNK_ELEMENTS", chunk * steps * J)
    achieved = rng.normal(size=(P, steps, 3))
    values = rng.uniform(-80.0, 10.0, size=(P, steps))  # beyond both ends of the clip range [-50, 0]
    starts, goals = rng.normal(size=(J, 3)), rng.normal(size=(J, 3))
    cost, best = hgg_cost_matrix(achieved, values, starts, goals, 0.98, 0.7, 3.0, 5.0)
    expected_cost, expected_best = _reference_cost(achieved, values, starts, goals, 0.98, 0.7, 3.0, 5.0)
    np.testing.assert_allclose(cost, expected_cost, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(best, expected_best)


def test_values_are_clipped_to_the_return_range():
    achieved = np.zeros((1, 2, 1))
    goals = starts = np.zeros((1, 1))
    gamma, max_distance, L = 0.9, 1.0, 1.0  # penalty = -clip(V, -10, 0) * 0.1
    for value, penalty in ((5.0, 0.0), (0.0, 0.0), (-4.0, 0.4), (-10.0, 1.0), (-1e6, 1.0)):
        cost, _ = hgg_cost_matrix(achieved, np.full((1, 2), value), starts, goals, gamma, max_distance, 0.0, L)
        assert cost[0, 0] == pytest.approx(penalty)
    # The penalty never exceeds D / L: an unreachable goal costs at most D / L more than a sure one.
    cost, _ = hgg_cost_matrix(achieved, np.full((1, 2), -1e9), starts, goals, 0.5, 3.0, 0.0, 6.0)
    assert cost[0, 0] == pytest.approx(0.5)


def test_cost_matrix_refuses_bad_input():
    achieved, values, tasks = np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros((4, 3))
    with pytest.raises(ValueError, match="values must have shape"):
        hgg_cost_matrix(achieved, np.zeros((2, 2)), tasks, tasks, 0.98, 1.0)
    with pytest.raises(ValueError, match=r"\(J, 3\)"):
        hgg_cost_matrix(achieved, values, tasks[:, :2], tasks[:, :2], 0.98, 1.0)
    with pytest.raises(ValueError, match="gamma"):
        hgg_cost_matrix(achieved, values, tasks, tasks, 1.0, 1.0)
    with pytest.raises(ValueError, match="max_distance"):
        hgg_cost_matrix(achieved, values, tasks, tasks, 0.98, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        hgg_cost_matrix(achieved, np.full((2, 3), np.nan), tasks, tasks, 0.98, 1.0)


# --- The matching -----------------------------------------------------------------------------------------------


def _brute_force_total(cost: np.ndarray) -> float:
    """The least total cost over every way of giving each task (column) a distinct trajectory (row)."""
    P, J = cost.shape
    return min(sum(cost[rows[j], j] for j in range(J)) for rows in itertools.permutations(range(P), J))


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    P=st.integers(1, 6),
    J=st.integers(1, 4),
    integer_costs=st.booleans(),  # small integers: many ties
)
def test_matching_is_a_brute_force_optimum_with_distinct_trajectories(seed, P, J, integer_costs):
    if P < J:
        P, J = J, P
    rng = np.random.default_rng(seed)
    steps = 4
    cost = rng.integers(0, 4, size=(P, J)).astype(float) if integer_costs else rng.uniform(0, 5, size=(P, J))
    best_step = rng.integers(0, steps, size=(P, J))
    achieved = rng.normal(size=(P, steps, 3)).astype(np.float32)
    goals, matched = match_goals(cost, best_step, achieved)
    assert len(set(matched.tolist())) == J and (matched >= 0).all()
    assert cost[matched, np.arange(J)].sum() == pytest.approx(_brute_force_total(cost))
    np.testing.assert_array_equal(goals, achieved[matched, best_step[matched, np.arange(J)]])


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), size=st.integers(1, 4), capacity=st.integers(4, 8), J=st.integers(1, 4))
def test_copies_give_the_assignment_on_the_padded_pool(seed, size, capacity, J):
    """The authors tile a pool of `size` trajectories to `capacity` rows; copies must reach the same optimum."""
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0, 5, size=(size, J))
    achieved = rng.normal(size=(size, 2, 3))
    best_step = rng.integers(0, 2, size=(size, J))
    tiled = np.arange(capacity) % size
    goals, matched = match_goals(cost, best_step, achieved, copies=padding_copies(size, capacity))
    assert (np.bincount(matched, minlength=size) <= padding_copies(size, capacity)).all()
    assert cost[matched, np.arange(J)].sum() == pytest.approx(_brute_force_total(cost[tiled]))


def test_fewer_trajectories_than_tasks_fall_back_to_the_given_goals():
    cost = np.array([[5.0, 1.0, 9.0], [0.0, 0.0, 0.0]])
    achieved = np.array([[[1.0, 1.0]], [[2.0, 2.0]]])
    best_step = np.zeros((2, 3), dtype=int)
    fallback = np.array([[-1.0, -1.0], [-2.0, -2.0], [-3.0, -3.0]])
    goals, matched = match_goals(cost, best_step, achieved, fallback_goals=fallback)
    # Least total: trajectory 0 -> task 1 (1), trajectory 1 -> task 0 or 2 (0); the other task keeps its own goal.
    assert matched[1] == 0 and sorted(matched.tolist()) == [-1, 0, 1]
    unmatched = int(np.flatnonzero(matched == -1)[0])
    np.testing.assert_array_equal(goals[unmatched], fallback[unmatched])
    np.testing.assert_array_equal(goals[1], [1.0, 1.0])
    with pytest.raises(ValueError, match="2 trajectory slots for 3 tasks"):
        match_goals(cost, best_step, achieved)
    # An empty pool: every task pursues its fallback (desired) goal.
    empty_goals, empty_matched = match_goals(
        np.zeros((0, 3)), np.zeros((0, 3), dtype=int), np.zeros((0, 0, 0)), fallback_goals=fallback
    )
    np.testing.assert_array_equal(empty_goals, fallback)
    np.testing.assert_array_equal(empty_matched, [-1, -1, -1])


def test_matching_refuses_inconsistent_input():
    cost, best, achieved = np.zeros((3, 2)), np.zeros((3, 2), dtype=int), np.zeros((3, 4, 3))
    with pytest.raises(ValueError, match="same shape"):
        match_goals(cost, best[:2], achieved)
    with pytest.raises(ValueError, match="best_step must index"):
        match_goals(cost, best + 4, achieved)
    with pytest.raises(ValueError, match="copies"):
        match_goals(cost, best, achieved, copies=np.array([1, -1, 1]))
    with pytest.raises(ValueError, match="NaN"):
        match_goals(np.full((3, 2), np.inf), best, achieved)


def test_pool_cost_and_matching_together_pick_the_reachable_goal_nearest_each_task():
    """End to end on a line: two tasks, three trajectories; the value term steers away from an unreachable goal."""
    pool = TrajectoryPool(capacity=3)
    for start in (0.0, 0.0, 5.0):
        pool.insert(_moving(start, steps=11, goal_dim=1), np.array([start], dtype=np.float32))
    achieved, initial = pool.trajectories()

    def value(observations, goals):  # reachable only within 0.5 of where the trajectory started
        return np.where(np.abs(goals[:, 0] - observations[:, 0]) <= 0.5, 0.0, -50.0)

    values = trajectory_values(value, achieved, initial)
    starts, task_goals = np.array([[0.0], [5.0]]), np.array([[1.0], [6.0]])
    cost, best = hgg_cost_matrix(achieved, values, starts, task_goals, gamma=0.98, max_distance=1.0, c=3.0, L=1.0)
    goals, matched = match_goals(cost, best, achieved)
    # Task 0 starts at 0: a trajectory from 0, goal 0.5 (value 0) beats 1.0 (penalty D / L = 1). Task 1: from 5.
    assert matched[0] in (0, 1) and matched[1] == 2
    np.testing.assert_allclose(goals[:, 0], [0.5, 5.5], atol=1e-6)


# --- D and the noise --------------------------------------------------------------------------------------------


def test_max_goal_distance_is_the_largest_reset_distance():
    initial = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    desired = np.array([[3.0, 4.0, 0.0], [1.0, 1.0, 2.0]])
    assert max_goal_distance(initial, desired) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="same shape"):
        max_goal_distance(initial, desired[:1])
    with pytest.raises(ValueError, match="would be 0"):
        max_goal_distance(initial, initial)


def test_perturb_touches_only_x_and_y_with_the_given_sigma():
    goals = np.tile(np.array([1.3, 0.7, 0.42], dtype=np.float32), (20000, 1))
    noisy = perturb_goals(goals, 0.05, np.random.default_rng(0))
    np.testing.assert_array_equal(noisy[:, 2], goals[:, 2])
    offset = noisy[:, :2] - goals[:, :2]
    np.testing.assert_allclose(offset.mean(axis=0), 0.0, atol=0.002)
    np.testing.assert_allclose(offset.std(axis=0), 0.05, rtol=0.03)
    assert abs(np.corrcoef(offset.T)[0, 1]) < 0.03  # independent per coordinate
    np.testing.assert_array_equal(goals[0], np.array([1.3, 0.7, 0.42], dtype=np.float32))  # input untouched
    assert noisy.dtype == np.float32


def test_perturb_one_goal_other_dims_and_bad_dims():
    goal = np.array([1.0, 2.0, 3.0])
    noisy = perturb_goals(goal, 0.1, np.random.default_rng(1), dims=(2,))
    assert noisy.shape == (3,) and noisy[2] != 3.0
    np.testing.assert_array_equal(noisy[:2], [1.0, 2.0])
    np.testing.assert_array_equal(perturb_goals(goal, 0.0, np.random.default_rng(1)), goal)
    np.testing.assert_array_equal(perturb_goals(goal, 0.1, np.random.default_rng(1), dims=()), goal)
    for bad in ((0, 3), (1, 1), (-1,)):
        with pytest.raises(ValueError, match="dims"):
            perturb_goals(goal, 0.1, np.random.default_rng(1), dims=bad)
    with pytest.raises(ValueError, match="sigma"):
        perturb_goals(goal, -0.1, np.random.default_rng(1))


def test_perturb_is_reproducible_from_the_seed():
    goals = np.zeros((4, 3))
    first = perturb_goals(goals, 0.05, np.random.default_rng(7))
    np.testing.assert_array_equal(first, perturb_goals(goals, 0.05, np.random.default_rng(7)))
    assert not np.array_equal(first, perturb_goals(goals, 0.05, np.random.default_rng(8)))
