"""Episode replay, HER "future" relabeling and transition augmentation.

Episodes here encode where every row came from: observation[t] = (episode id, t, 0, ...), achieved_goal[t] =
(episode id, t, 0) and the pursued goal (episode id, -1, 1), so a sampled transition says exactly which episode
and step each of its parts was taken from.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.core.data import Episode
from dcrl.core.envs import TaskSpec, make_reward_function, task_spec
from dcrl.core.strategy_config import CherConfig
from dcrl.services.learner import (
    EpisodeReplayBuffer,
    concatenate,
    sample_augmented_batch,
    sample_her_batch,
    sample_training_chunk,
)
from dcrl.services.learner.cher import CherParameters
from dcrl.services.learner.sampling import sample_selected_chunk

torch.set_num_threads(1)

PUSH = task_spec("FetchPush-v4")
SHORT = dataclasses.replace(PUSH, env_id="FetchPush-v4 (5 steps)", max_episode_steps=5)
"""A 5-step variant of FetchPush's shapes, so property tests can insert many episodes quickly."""


@pytest.fixture(scope="module")
def reward_fn():
    return make_reward_function("FetchPush-v4")


def encoded_episode(task: TaskSpec, episode_id: int, steps: int | None = None) -> Episode:
    steps = task.max_episode_steps if steps is None else steps
    rows = np.arange(steps + 1, dtype=np.float32)
    observation = np.zeros((steps + 1, task.observation_dim), dtype=np.float32)
    observation[:, 0] = episode_id
    observation[:, 1] = rows
    achieved_goal = np.zeros((steps + 1, task.goal_dim), dtype=np.float32)
    achieved_goal[:, 0] = episode_id
    achieved_goal[:, 1] = rows
    action = np.zeros((steps, task.action_dim), dtype=np.float32)
    action[:, 0] = episode_id
    action[:, 1] = rows[:-1]
    goal = np.array([episode_id, -1.0, 1.0], dtype=np.float32)
    return Episode(
        observation=observation,
        achieved_goal=achieved_goal,
        action=action,
        goal=goal,
        desired_goal=goal.copy(),
        success=False,
        exploration=False,
        policy_version=0,
    )


def filled_buffer(task: TaskSpec, capacity_episodes: int, episodes: int) -> EpisodeReplayBuffer:
    buffer = EpisodeReplayBuffer(task, capacity_episodes * task.max_episode_steps)
    for episode_id in range(episodes):
        buffer.add(encoded_episode(task, episode_id))
    return buffer


def test_full_size_fetchpush_buffer_fits_well_under_500_mb():
    buffer = EpisodeReplayBuffer(PUSH, 1_000_000)
    # 20,000 episodes x (51 x 25 obs + 51 x 3 achieved goals + 50 x 4 actions + 3 goal) x 4 bytes = 130,480,000 B
    # (~130.5 MB, ~124.4 MiB).
    assert buffer.capacity_episodes == 20_000
    assert buffer.nbytes == 130_480_000
    assert buffer.nbytes < 500e6


def test_capacity_below_one_episode_is_refused():
    with pytest.raises(ValueError, match="holds no whole 50-step episode"):
        EpisodeReplayBuffer(PUSH, 49)


def test_episode_of_other_length_is_refused_and_changes_nothing():
    # Dtypes and shapes are the Episode type's and the codec's to check (test_data.py, test_protocol.py); the
    # ring's own constraint is that it stores whole T-step episodes.
    buffer = EpisodeReplayBuffer(PUSH, 500)
    with pytest.raises(ValueError, match="49 steps.*whole 50-step"):
        buffer.add(encoded_episode(PUSH, 0, steps=49))
    assert len(buffer) == 0 and buffer.transitions_inserted == 0


def test_counts_follow_the_ring():
    buffer = filled_buffer(PUSH, capacity_episodes=3, episodes=2)
    assert (len(buffer), buffer.episodes_stored, buffer.transitions_inserted) == (100, 2, 100)
    for episode_id in range(2, 7):
        buffer.add(encoded_episode(PUSH, episode_id))
    assert (len(buffer), buffer.episodes_stored, buffer.transitions_inserted) == (150, 3, 350)
    # Slot i holds the newest episode written there: 7 episodes into 3 slots leave ids 6, 4, 5.
    assert buffer.goal[:, 0].tolist() == [6.0, 4.0, 5.0]


def check_transitions_are_whole(batch, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Every part of each transition comes from one episode and one step; returns (episode id, step)."""
    episode_id = batch.observation[:, 0]
    step = batch.observation[:, 1]
    np.testing.assert_array_equal(batch.next_observation[:, 0], episode_id)
    np.testing.assert_array_equal(batch.next_observation[:, 1], step + 1)
    np.testing.assert_array_equal(batch.action[:, 0], episode_id)
    np.testing.assert_array_equal(batch.action[:, 1], step)
    assert ((step >= 0) & (step < steps)).all()
    return episode_id, step


def test_her_goals_are_future_achieved_goals_of_the_same_episode(reward_fn):
    steps = PUSH.max_episode_steps
    buffer = filled_buffer(PUSH, capacity_episodes=10, episodes=10)
    batch = sample_her_batch(buffer, 40_000, 0.8, reward_fn, np.random.default_rng(0))
    episode_id, step = check_transitions_are_whole(batch, steps)

    np.testing.assert_array_equal(batch.goal[:, 0], episode_id)  # relabeled or not, the goal is this episode's
    relabeled = batch.goal[:, 2] == 0.0
    kept = ~relabeled
    np.testing.assert_array_equal(
        batch.goal[kept], np.stack([episode_id[kept], -np.ones(kept.sum()), np.ones(kept.sum())], 1)
    )
    future_step = batch.goal[relabeled, 1]
    # Transition t goes from row t to row t + 1; HER future draws achieved_goal[t'] with t + 1 <= t' <= T.
    assert (future_step >= step[relabeled] + 1).all() and (future_step <= steps).all()
    # From step 0 every future row 1..T is reachable; from the last step only row T is.
    assert set(future_step[step[relabeled] == 0].tolist()) == set(range(1, steps + 1))
    assert set(future_step[step[relabeled] == steps - 1].tolist()) == {float(steps)}

    # The reward is the task's compute_reward on (achieved_goal[t + 1], goal): 0 exactly when t' = t + 1 here.
    next_achieved = np.stack([episode_id, step + 1, np.zeros_like(step)], axis=1)
    np.testing.assert_array_equal(batch.reward, reward_fn(next_achieved, batch.goal))
    np.testing.assert_array_equal(batch.reward == 0.0, relabeled & (batch.goal[:, 1] == step + 1))
    assert batch.reward.dtype == np.float32 and batch.reward.shape == (40_000,)


def test_relabel_fraction_is_the_her_probability(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=4, episodes=4)
    rng = np.random.default_rng(1)
    for probability in (0.8, 0.5, 0.0, 1.0):
        batch = sample_her_batch(buffer, 20_000, probability, reward_fn, rng)
        fraction = float(np.mean(batch.goal[:, 2] == 0.0))
        # Binomial standard deviation at most 0.0035 for n = 20,000: 0.015 is over four of them.
        assert abs(fraction - probability) < 0.015, (probability, fraction)


def test_actual_goals_replace_that_share_of_the_future_goals_with_stored_episodes_pursued_goals(reward_fn):
    """mrl's futureactual_2_2 at her_k 4 and fraction 0.5: 40% future achieved goals, 40% pursued goals of stored
    episodes drawn as the batch draws them, 20% the transition's own pursued goal; rewards computed for each."""
    steps = PUSH.max_episode_steps
    buffer = filled_buffer(PUSH, capacity_episodes=10, episodes=14)  # episodes 0-3 are overwritten
    n = 40_000
    batch = sample_her_batch(buffer, n, 0.8, reward_fn, np.random.default_rng(4), actual_fraction=0.5)
    episode_id, step = check_transitions_are_whole(batch, steps)

    future = batch.goal[:, 2] == 0.0
    pursued = batch.goal[:, 2] == 1.0
    assert (future | pursued).all()
    np.testing.assert_array_equal(batch.goal[future, 0], episode_id[future])  # future goals stay in the episode
    assert (batch.goal[future, 1] >= step[future] + 1).all()
    np.testing.assert_array_equal(batch.goal[pursued, 1], -1.0)  # a pursued goal, whole
    assert set(batch.goal[pursued, 0].tolist()) == set(range(4, 14))  # only stored episodes' goals
    other = pursued & (batch.goal[:, 0] != episode_id)
    # Shares: future 0.8 x 0.5; another episode's goal 0.8 x 0.5 x 9/10 (the drawn row may be of the same episode).
    # Binomial standard deviations are under 0.0025 at n = 40,000: 0.012 is about five of them.
    assert abs(future.mean() - 0.4) < 0.012 and abs(other.mean() - 0.36) < 0.012, (future.mean(), other.mean())
    assert abs(np.mean(batch.goal[other, 0] == 13.0) - 0.1) < 0.012  # stored episodes are drawn uniformly

    next_achieved = np.stack([episode_id, step + 1, np.zeros_like(step)], axis=1)
    np.testing.assert_array_equal(batch.reward, reward_fn(next_achieved, batch.goal))
    assert (batch.reward[other] == -1.0).all()  # another episode's goal is never where this one ends


def reference_future_goals(buffer, episode, step, probability, rng):
    """HER future relabeling as it was written before actual goals existed, plainly: the same draws in the same
    order (the relabel coin of every row, then a future row for each relabeled one)."""
    goal = buffer.goal[episode].copy()
    relabel = rng.random(len(episode)) < probability
    for row in np.flatnonzero(relabel):
        goal[row] = buffer.achieved_goal[episode[row], rng.integers(step[row] + 1, buffer.steps_per_episode + 1)]
    return goal


def test_actual_fraction_zero_draws_the_batches_it_drew_before_and_one_takes_every_relabeled_goal(reward_fn):
    """Runs made before the setting existed resume with the same random stream: at 0 no draw is added."""
    from dcrl.services.learner import her_future_goals

    buffer = filled_buffer(PUSH, capacity_episodes=6, episodes=6)
    episode = np.random.default_rng(7).integers(0, 6, size=400)
    step = np.random.default_rng(8).integers(0, PUSH.max_episode_steps, size=400)
    ours, reference = np.random.default_rng(5), np.random.default_rng(5)
    zero = her_future_goals(buffer.achieved_goal, buffer.goal, episode, step, 0.8, ours, 0.0)
    np.testing.assert_array_equal(zero, reference_future_goals(buffer, episode, step, 0.8, reference))
    assert ours.random() == reference.random()  # and nothing more was drawn: the next batch is the one of before

    plain = sample_her_batch(buffer, 5000, 0.8, reward_fn, np.random.default_rng(5))
    every = sample_her_batch(buffer, 5000, 0.8, reward_fn, np.random.default_rng(5), actual_fraction=1.0)
    np.testing.assert_array_equal(every.observation, plain.observation)  # same transitions: the draw comes after
    relabeled = plain.goal[:, 2] == 0.0
    assert (every.goal[:, 2] == 1.0).all()  # no future goal is left
    np.testing.assert_array_equal(every.goal[~relabeled], plain.goal[~relabeled])


def test_wrap_around_keeps_episodes_whole(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=3, episodes=8)
    batch = sample_her_batch(buffer, 3000, 0.8, reward_fn, np.random.default_rng(2))
    episode_id, _ = check_transitions_are_whole(batch, PUSH.max_episode_steps)
    np.testing.assert_array_equal(batch.goal[:, 0], episode_id)
    assert set(episode_id.tolist()) == {5.0, 6.0, 7.0}  # the three newest; older ones are gone whole


def test_augmented_transitions_take_goals_from_the_given_set(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=5, episodes=5)
    rng = np.random.default_rng(3)
    # Half the goals are achieved goals of stored states (reward 0 for the transitions that end there), half not.
    goals = np.concatenate(
        [np.array([[e, t, 0.0] for e in range(5) for t in range(1, 51)], dtype=np.float32)[::10], rng.random((25, 3))]
    ).astype(np.float32)
    batch = sample_augmented_batch(buffer, goals, 4000, reward_fn, rng)
    episode_id, step = check_transitions_are_whole(batch, PUSH.max_episode_steps)
    matches = (batch.goal[:, None, :] == goals[None, :, :]).all(axis=2)
    assert matches.any(axis=1).all()
    assert len(np.unique(matches.argmax(axis=1))) == len(goals)  # drawn from the whole set
    next_achieved = np.stack([episode_id, step + 1, np.zeros_like(step)], axis=1)
    np.testing.assert_array_equal(batch.reward, reward_fn(next_achieved, batch.goal))
    assert (batch.reward == 0.0).any() and (batch.reward == -1.0).any()


def test_training_batches_are_her_rows_then_augmented_rows(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=6, episodes=6)
    goals = np.random.default_rng(5).random((40, 3)).astype(np.float32) + 100.0  # unlike any goal in the buffer
    batches = sample_training_chunk(buffer, 7, 32, 0.8, goals, 16, reward_fn, np.random.default_rng(6)).split(48)
    assert len(batches) == 7 and {len(batch) for batch in batches} == {48}
    for batch in batches:
        episode_id, step = check_transitions_are_whole(batch, PUSH.max_episode_steps)
        her, augmented = slice(0, 32), slice(32, 48)
        np.testing.assert_array_equal(batch.goal[her, 0], episode_id[her])  # the episode's own goals
        assert ((batch.goal[augmented, None, :] == goals[None]).all(axis=2)).any(axis=1).all()
        next_achieved = np.stack([episode_id, step + 1, np.zeros_like(step)], axis=1)
        np.testing.assert_array_equal(batch.reward, reward_fn(next_achieved, batch.goal))
    # Independent draws, not copies of one batch.
    assert not np.array_equal(batches[0].observation, batches[1].observation)
    without = sample_training_chunk(
        buffer, 2, 32, 0.8, np.zeros((0, 3), np.float32), 0, reward_fn, np.random.default_rng(7)
    ).split(32)
    assert [len(batch) for batch in without] == [32, 32]


def test_augmentation_needs_goals(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=1, episodes=1)
    with pytest.raises(ValueError, match="non-empty"):
        sample_augmented_batch(buffer, np.zeros((0, 3), np.float32), 8, reward_fn, np.random.default_rng(0))


@dataclasses.dataclass(frozen=True)
class RecordedSelection(CherParameters):
    """CHER's selection at its official sizes, recording what each call was given and what it kept."""

    calls: list = dataclasses.field(default_factory=list, compare=False)

    def select(self, goals, achieved_goals, batch_number, rng):
        kept = super().select(goals, achieved_goals, batch_number, rng)
        self.calls.append((goals.copy(), achieved_goals.copy(), batch_number, kept.copy()))
        return kept


def test_cher_trains_on_the_kept_candidates_with_their_own_state_s_achieved_goal(reward_fn):
    """The wiring around CHER's selection: the proximity term sees each candidate's achieved goal at its own step t
    (not t + 1), lambda counts batches from first_batch_number, and each kept pick becomes exactly that candidate's
    transition, rewarded from achieved_goal[t + 1] against its relabeled goal."""
    steps = PUSH.max_episode_steps
    buffer = filled_buffer(PUSH, capacity_episodes=6, episodes=6)
    official = CherParameters.from_config(CherConfig())
    selection = RecordedSelection(*dataclasses.astuple(official))
    batches, batch_size = 3, 2 * official.picks_per_group
    batch = sample_selected_chunk(buffer, batches, batch_size, 1.0, selection, 41, reward_fn, np.random.default_rng(0))

    assert [call[2] for call in selection.calls] == [41, 42, 43]
    episode_id, step = check_transitions_are_whole(batch, steps)
    kept_goals, kept_achieved = [], []
    for goals, achieved, _, kept in selection.calls:
        for group in range(goals.shape[0]):
            kept_goals.append(goals[group, kept[group]])
            kept_achieved.append(achieved[group, kept[group]])
    kept_goals, kept_achieved = np.concatenate(kept_goals), np.concatenate(kept_achieved)
    assert len(batch.goal) == batches * batch_size
    np.testing.assert_array_equal(batch.goal, kept_goals)  # the picks, in order, and nothing else
    np.testing.assert_array_equal(kept_achieved[:, 0], episode_id)  # the candidate's own episode ...
    np.testing.assert_array_equal(kept_achieved[:, 1], step)  # ... at its own step t
    for goals, achieved, _, _ in selection.calls:  # every candidate, kept or not: ag_t against a goal from t + 1 on
        np.testing.assert_array_equal(achieved[..., 0], goals[..., 0])
        assert (goals[..., 1] > achieved[..., 1]).all()
    future_step = batch.goal[:, 1]  # every goal is relabeled (p = 1): achieved_goal[t'] with t' > t
    np.testing.assert_array_equal(batch.reward, np.where(future_step == step + 1, 0.0, -1.0))


def test_sampling_an_empty_buffer_says_what_to_do(reward_fn):
    with pytest.raises(ValueError, match="add at least one episode"):
        sample_her_batch(EpisodeReplayBuffer(PUSH, 500), 8, 0.8, reward_fn, np.random.default_rng(0))


def test_unbatched_reward_function_is_refused():
    buffer = filled_buffer(PUSH, capacity_episodes=1, episodes=1)
    with pytest.raises(ValueError, match="batched"):
        sample_her_batch(buffer, 8, 0.8, lambda achieved, goal: np.float32(0.0), np.random.default_rng(0))


def test_concatenate_keeps_order(reward_fn):
    buffer = filled_buffer(PUSH, capacity_episodes=2, episodes=2)
    rng = np.random.default_rng(4)
    first = sample_her_batch(buffer, 7, 0.8, reward_fn, rng)
    second = sample_augmented_batch(buffer, np.ones((2, 3), np.float32), 5, reward_fn, rng)
    joined = concatenate(first, second)
    assert len(joined) == 12
    np.testing.assert_array_equal(joined.goal[:7], first.goal)
    np.testing.assert_array_equal(joined.observation[7:], second.observation)
    assert all(getattr(joined, f.name).dtype == np.float32 for f in dataclasses.fields(joined))


def test_state_dict_round_trip_keeps_the_ring_position():
    buffer = filled_buffer(SHORT, capacity_episodes=3, episodes=5)
    restored = EpisodeReplayBuffer(SHORT, 3 * 5)
    restored.load_state_dict(buffer.state_dict())
    for fresh in (buffer, restored):
        fresh.add(encoded_episode(SHORT, 99))
    for name in ("observation", "achieved_goal", "action", "goal"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(buffer, name))
    assert restored.transitions_inserted == buffer.transitions_inserted == 30


# An insertion sequence: episode lengths, where anything but SHORT's 5 steps must be refused without a trace.
insertions = st.lists(st.sampled_from([5, 5, 5, 4, 6]), max_size=25)


@settings(max_examples=60, deadline=None)
@given(capacity_episodes=st.integers(1, 6), lengths=insertions, seed=st.integers(0, 2**32 - 1))
def test_any_insertion_sequence_keeps_sizes_and_whole_episodes(capacity_episodes, lengths, seed):
    steps = SHORT.max_episode_steps
    buffer = EpisodeReplayBuffer(SHORT, capacity_episodes * steps + seed % steps)  # a ragged capacity rounds down
    accepted: list[int] = []
    for index, length in enumerate(lengths):
        episode = encoded_episode(SHORT, index, steps=length)
        if length == steps:
            buffer.add(episode)
            accepted.append(index)
        else:
            with pytest.raises(ValueError):
                buffer.add(episode)

    stored = min(len(accepted), capacity_episodes)
    assert buffer.episodes_stored == stored
    assert len(buffer) == stored * steps
    assert buffer.transitions_inserted == len(accepted) * steps
    assert sorted(buffer.goal[:stored, 0].tolist()) == sorted(float(i) for i in accepted[len(accepted) - stored :])
    for slot in range(stored):  # each slot is one episode, every row in order
        episode_id = buffer.goal[slot, 0]
        assert (buffer.observation[slot, :, 0] == episode_id).all()
        assert (buffer.achieved_goal[slot, :, 0] == episode_id).all()
        np.testing.assert_array_equal(buffer.observation[slot, :, 1], np.arange(steps + 1))

    if stored:
        reward_fn = lambda achieved, goal: -(np.linalg.norm(achieved - goal, axis=-1) > 0.05).astype(np.float32)  # noqa: E731
        batch = sample_her_batch(buffer, 64, 0.8, reward_fn, np.random.default_rng(seed))
        episode_id, step = check_transitions_are_whole(batch, steps)
        np.testing.assert_array_equal(batch.goal[:, 0], episode_id)
        relabeled = batch.goal[:, 2] == 0.0
        assert (batch.goal[relabeled, 1] > step[relabeled]).all()
        assert set(episode_id.tolist()) <= {float(i) for i in accepted[len(accepted) - stored :]}
