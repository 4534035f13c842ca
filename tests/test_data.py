"""The invariants the shared types hold by construction, whatever the task: Episode and NormalizerStats.

Whether an episode or a snapshot's statistics have a task's dimensions is checked once, where they come in from
another process (test_protocol.py); these are the checks that hold for every value of the type, in any process.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.core.data import Episode, NormalizerStats

from .harness import still_episode


def episode(steps: int = 2, observation_dim: int = 4, goal_dim: int = 3, action_dim: int = 2, **arrays) -> Episode:
    return still_episode(
        observation_dim, action_dim, steps, goal_dim, **{"desired_goal": np.ones(goal_dim, np.float32), **arrays}
    )


def test_a_consistent_episode_of_any_dimensions_is_built():
    built = episode(steps=1, observation_dim=25, goal_dim=2, action_dim=4)
    assert built.length == 1
    assert built.observation.shape == (2, 25) and built.goal.shape == (2,)


def with_value(shape: tuple[int, ...], index: tuple[int, ...], value: float) -> np.ndarray:
    array = np.zeros(shape, np.float32)
    array[index] = value
    return array


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"observation": np.zeros((3, 4))}, r"episode.observation must be a float32 numpy array, got float64"),
        ({"goal": [0.0, 0.0, 0.0]}, r"episode.goal must be a float32 numpy array, got list"),
        ({"action": np.zeros(2, np.float32)}, r"episode.action has shape \(2,\); an episode needs \(steps, action_dim"),
        ({"action": np.zeros((0, 2), np.float32)}, r"episode.action has 0 rows \(steps\); an episode has at least 1"),
        ({"observation": np.zeros((2, 4), np.float32)}, r"episode.observation has shape \(2, 4\).* 2 steps needs 3"),
        ({"achieved_goal": np.zeros((4, 3), np.float32)}, r"episode.achieved_goal has shape \(4, 3\).*needs 3 rows"),
        ({"achieved_goal": np.zeros(3, np.float32)}, r"episode.achieved_goal has shape \(3,\)"),
        ({"goal": np.zeros(2, np.float32)}, r"episode.goal has shape \(2,\); its achieved goals have 3 .* \(3,\)"),
        ({"desired_goal": np.zeros((1, 3), np.float32)}, r"episode.desired_goal has shape \(1, 3\)"),
        ({"action": with_value((2, 2), (1, 0), np.nan)}, r"episode.action holds NaN or infinity"),
        ({"desired_goal": with_value((3,), (2,), -np.inf)}, r"episode.desired_goal holds NaN or infinity"),
    ],
)
def test_an_episode_of_no_task_is_refused(arrays, message):
    with pytest.raises(ValueError, match=message):
        episode(**arrays)


def test_a_copy_with_changes_is_checked_too():
    valid = episode()
    with pytest.raises(ValueError, match="episode.achieved_goal has shape"):
        dataclasses.replace(valid, achieved_goal=valid.achieved_goal[1:])


@settings(max_examples=60, deadline=None)
@given(
    steps=st.integers(1, 6),
    dims=st.tuples(st.integers(1, 5), st.integers(1, 4), st.integers(1, 4)),
    change=st.sampled_from(["none", "observation", "achieved_goal", "action", "goal", "desired_goal"]),
    delta=st.sampled_from([-1, 1]),
)
def test_an_episode_is_built_exactly_when_its_arrays_agree(steps, dims, change, delta):
    """One row too many or too few (one coordinate for the goal vectors) in any one array is refused; none is not."""
    observation_dim, goal_dim, action_dim = dims
    shapes = {
        "observation": (steps + 1, observation_dim),
        "achieved_goal": (steps + 1, goal_dim),
        "action": (steps, action_dim),
        "goal": (goal_dim,),
        "desired_goal": (goal_dim,),
    }
    if change == "none":
        assert episode(steps, *dims).length == steps
        return
    rows, *rest = shapes[change]
    if change == "action" and rows + delta == 0:
        delta = 1  # an episode of 0 steps is refused as well, with its own message (above)
    with pytest.raises(ValueError, match="has shape"):
        episode(steps, *dims, **{change: np.zeros((rows + delta, *rest), np.float32)})


def test_normalizer_stats_are_finite_float32_vectors_with_std_above_zero():
    stats = NormalizerStats(np.zeros(3, np.float32), np.full(3, 0.5, np.float32))
    assert stats.mean.shape == stats.std.shape == (3,)
    ones = np.ones(3, np.float32)
    cases = [
        (ones.astype(np.float64), ones, r"normalizer mean must be a 1-D float32 numpy array, got float64 \(3,\)"),
        (ones, np.ones((1, 3), np.float32), r"normalizer std must be a 1-D float32 numpy array, got float32 \(1, 3\)"),
        (ones, [1.0, 1.0, 1.0], "normalizer std must be a 1-D float32 numpy array, got list"),
        (ones, np.ones(2, np.float32), r"normalizer mean has shape \(3,\) but std \(2,\)"),
        (with_value((3,), (0,), np.nan), ones, "normalizer mean holds NaN or infinity"),
        (ones, with_value((3,), (1,), np.inf) + 1, "normalizer std holds NaN or infinity"),
        (ones, np.array([1.0, 0.0, 1.0], np.float32), r"normalizer std has values <= 0 \(min 0.0\)"),
        (ones, np.array([1.0, 2.0, -0.5], np.float32), r"normalizer std has values <= 0 \(min -0.5\)"),
    ]
    for mean, std, message in cases:
        with pytest.raises(ValueError, match=message):
            NormalizerStats(mean, std)
