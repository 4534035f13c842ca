"""Replay batches: HER "future" relabeling and the paper's transition augmentation (Section IV.E).

Index convention. An episode stores T + 1 rows of observation and achieved goal (row t is the state before action
t, row T the final state), so transition t goes from row t to row t + 1 and earns its reward from
achieved_goal[t + 1]. HER "future" replaces the goal of transition t by achieved_goal[t'] with t' drawn uniformly
from {t + 1, ..., T}: the achieved goal of the transition's own next state or of any later state of the same
episode. This is what openai/baselines does (future_t = t + 1 + future_offset), so the relabeled transition t' = t + 1
always earns the success reward and there is no relabeling with the state the action started from.

All sampling is vectorized: one `take` per array on flat row views of the buffer and one call of the task's reward
function per draw, however many batches it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcrl.core.envs import RewardFunction

from .cher import CherParameters
from .replay import EpisodeReplayBuffer


@dataclass(frozen=True)
class TransitionBatch:
    """Goal-conditioned transitions (s, a, r, s', g), float32; every array has the batch on axis 0."""

    observation: np.ndarray  # (B, observation_dim)
    action: np.ndarray  # (B, action_dim)
    reward: np.ndarray  # (B,)
    next_observation: np.ndarray  # (B, observation_dim)
    goal: np.ndarray  # (B, goal_dim): the goal the reward was computed for (relabeled or not)

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def split(self, per_batch: int) -> list[TransitionBatch]:
        """The consecutive batches of `per_batch` rows this chunk holds, as views (its length is a multiple)."""
        return [self.rows(start, start + per_batch) for start in range(0, len(self), per_batch)]

    def rows(self, start: int, stop: int) -> TransitionBatch:
        """Transitions start..stop-1 as views (no copy)."""
        return TransitionBatch(
            observation=self.observation[start:stop],
            action=self.action[start:stop],
            reward=self.reward[start:stop],
            next_observation=self.next_observation[start:stop],
            goal=self.goal[start:stop],
        )


def draw_indices(probability: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n indices into `probability` (non-negative, any positive sum), drawn with replacement in proportion to it.

    An entry of probability 0 is never drawn: its cumulative sum equals its left neighbour's, so no draw lands in it.
    """
    cdf = np.cumsum(probability)
    return np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(cdf) - 1)


def sample_transition_indices(
    buffer: EpisodeReplayBuffer, n: int, rng: np.random.Generator, episode_probability: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(episode, step) of n transitions drawn with replacement from the stored ones: uniformly, or with the episode
    drawn by `episode_probability` (one per stored episode: MEP's priorities) and its step uniformly."""
    if len(buffer) == 0:
        raise ValueError("the replay buffer is empty: add at least one episode before sampling")
    if episode_probability is not None:
        if episode_probability.shape != (buffer.episodes_stored,):
            raise ValueError(
                f"episode_probability has shape {episode_probability.shape}; it needs one entry per stored episode "
                f"({buffer.episodes_stored},)"
            )
        episode = draw_indices(episode_probability, n, rng)
        return episode, rng.integers(0, buffer.steps_per_episode, size=n)
    # One draw over the flat transition index e * T + t: every stored transition is equally likely.
    transition = rng.integers(0, len(buffer), size=n)
    episode, step = np.divmod(transition, buffer.steps_per_episode)
    return episode, step


def her_future_goals(
    achieved_goal: np.ndarray,
    pursued_goal: np.ndarray,
    episode: np.ndarray,
    step: np.ndarray,
    relabel_probability: float,
    rng: np.random.Generator,
    actual_fraction: float = 0.0,
) -> np.ndarray:
    """Goals for transitions (episode, step): each is relabeled with probability p by a future achieved goal.

    achieved_goal is (E, T + 1, G) and pursued_goal (E, G); a relabeled goal is achieved_goal[episode, t'] with t'
    uniform in {step + 1, ..., T} (see the module docstring), the others keep the episode's pursued goal.

    `actual_fraction` of the relabeled rows (spitis/mrl's "actual" goals) get instead the pursued goal of another
    row's episode of the same draw: a stored episode drawn as the draw draws them (uniformly, or by MEP's
    priorities), without needing to know how many are stored. At 0 no extra random number is drawn, so the stream,
    and every run made before the setting existed, is unchanged.
    """
    rows_per_episode = achieved_goal.shape[1]
    goal = pursued_goal.take(episode, axis=0)  # take copies, so the buffer is never written
    relabel = rng.random(episode.shape[0]) < relabel_probability
    future_step = rng.integers(step[relabel] + 1, rows_per_episode)
    # Flat row indices into a (E * (T + 1), G) view: `take` on one axis is ~3x faster than 2-D fancy indexing.
    future_row = episode[relabel] * rows_per_episode + future_step
    goal[relabel] = achieved_goal.reshape(-1, achieved_goal.shape[2]).take(future_row, axis=0)
    if actual_fraction > 0.0:
        actual = relabel & (rng.random(episode.shape[0]) < actual_fraction)
        other_row = rng.integers(0, episode.shape[0], size=int(np.count_nonzero(actual)))
        goal[actual] = pursued_goal.take(episode.take(other_row), axis=0)
    return goal


def gather_transitions(
    buffer: EpisodeReplayBuffer,
    episode: np.ndarray,
    step: np.ndarray,
    goal: np.ndarray,
    reward_fn: RewardFunction,
) -> TransitionBatch:
    """The transitions (episode, step) paired with `goal`, rewards from one call of the task's reward function."""
    steps = buffer.steps_per_episode
    row = episode * (steps + 1) + step  # flat row of the state transition `step` starts from
    next_row = row + 1
    reward = np.asarray(reward_fn(buffer.achieved_goal_rows.take(next_row, axis=0), goal), dtype=np.float32)
    if reward.shape != episode.shape:
        raise ValueError(
            f"reward function returned shape {reward.shape} for a batch of {episode.shape[0]}; it must be batched "
            "(achieved_goal[B, G], goal[B, G]) -> reward[B], as dcrl.core.envs.make_reward_function builds it"
        )
    return TransitionBatch(
        observation=buffer.observation_rows.take(row, axis=0),
        action=buffer.action_rows.take(episode * steps + step, axis=0),
        reward=reward,
        next_observation=buffer.observation_rows.take(next_row, axis=0),
        goal=goal,
    )


def sample_her_batch(
    buffer: EpisodeReplayBuffer,
    batch_size: int,
    relabel_probability: float,
    reward_fn: RewardFunction,
    rng: np.random.Generator,
    actual_fraction: float = 0.0,
) -> TransitionBatch:
    """batch_size uniform transitions, HER "future"-relabeled with probability relabel_probability (0.8 for k=4)
    (`her_future_goals` for `actual_fraction`)."""
    episode, step = sample_transition_indices(buffer, batch_size, rng)
    goal = her_future_goals(buffer.achieved_goal, buffer.goal, episode, step, relabel_probability, rng, actual_fraction)
    return gather_transitions(buffer, episode, step, goal, reward_fn)


def sample_augmented_batch(
    buffer: EpisodeReplayBuffer,
    goals: np.ndarray,
    n: int,
    reward_fn: RewardFunction,
    rng: np.random.Generator,
) -> TransitionBatch:
    """Transition augmentation: n uniform transitions paired with goals drawn uniformly from `goals` (B_ag u B_aug).

    A transition (s, a, s') is a sample of the dynamics whatever goal was pursued, so any goal with its recomputed
    reward is a valid training sample (Section IV.E).
    """
    _check_goals(goals, buffer)
    episode, step = sample_transition_indices(buffer, n, rng)
    goal = np.asarray(goals[rng.integers(0, goals.shape[0], size=n)], dtype=np.float32)
    return gather_transitions(buffer, episode, step, goal, reward_fn)


def sample_training_chunk(
    buffer: EpisodeReplayBuffer,
    batches: int,
    batch_size: int,
    relabel_probability: float,
    augmentation_goals: np.ndarray,
    augmented: int,
    reward_fn: RewardFunction,
    rng: np.random.Generator,
    episode_probability: np.ndarray | None = None,
    actual_fraction: float = 0.0,
) -> TransitionBatch:
    """`batches` training batches as one chunk of batches * (batch_size + augmented) rows: each batch batch_size HER
    transitions followed by `augmented` augmented ones, in order (`TransitionBatch.split` cuts it into its batches).

    Each batch is an independent draw from the same distribution as
    concatenate(sample_her_batch(...), sample_augmented_batch(...)), but all of them come from one index draw, one
    gather per array and one reward call. That matters: after a gradient step has flushed the CPU caches, every
    distinct numpy call costs tens of microseconds, so per-call overhead, not data, dominates batches this small.
    A learner on a GPU copies the whole chunk to the device at once and slices its batches there.
    `episode_probability` (MEP) weighs the episodes transitions are drawn from (see `sample_transition_indices`).
    """
    if augmented > 0:
        _check_goals(augmentation_goals, buffer)
    per_batch = batch_size + augmented
    episode, step = sample_transition_indices(buffer, batches * per_batch, rng, episode_probability)
    goal = np.empty((batches, per_batch, buffer.goal.shape[1]), dtype=np.float32)
    her_episode = episode.reshape(batches, per_batch)[:, :batch_size].ravel()
    her_step = step.reshape(batches, per_batch)[:, :batch_size].ravel()
    her_goal = her_future_goals(
        buffer.achieved_goal, buffer.goal, her_episode, her_step, relabel_probability, rng, actual_fraction
    )
    goal[:, :batch_size] = her_goal.reshape(batches, batch_size, -1)
    if augmented > 0:
        goal[:, batch_size:] = augmentation_goals.take(
            rng.integers(0, augmentation_goals.shape[0], size=(batches, augmented)), axis=0
        )
    return gather_transitions(buffer, episode, step, goal.reshape(batches * per_batch, -1), reward_fn)


def sample_selected_chunk(
    buffer: EpisodeReplayBuffer,
    batches: int,
    batch_size: int,
    relabel_probability: float,
    selection: CherParameters,
    first_batch_number: int,
    reward_fn: RewardFunction,
    rng: np.random.Generator,
    episode_probability: np.ndarray | None = None,
    actual_fraction: float = 0.0,
) -> TransitionBatch:
    """CHER's batches: each batch_size transitions selected from HER-relabeled candidates, one chunk, in order.

    Batch b is batch_size / picks_per_group independent groups, each picks_per_group transitions out of
    candidates_per_group candidates drawn and relabeled as `sample_her_batch` draws them; its selection weighs
    proximity by lambda of batch number `first_batch_number + b`. The rewards are computed for the kept
    transitions only. Only kept transitions count as samples for the samples-per-insert ratio: the candidates that
    are looked at and dropped are the selection's cost, not training samples.
    """
    groups_per_batch = selection.groups_for(batch_size)
    candidates = selection.candidates_per_group
    groups = batches * groups_per_batch
    episode, step = sample_transition_indices(buffer, groups * candidates, rng, episode_probability)
    goal = her_future_goals(buffer.achieved_goal, buffer.goal, episode, step, relabel_probability, rng, actual_fraction)
    # The achieved goal of each candidate's own state (row t), which CHER's proximity term measures against.
    achieved = buffer.achieved_goal_rows.take(episode * (buffer.steps_per_episode + 1) + step, axis=0)
    goal_dim = goal.shape[1]
    goal_groups = goal.reshape(batches, groups_per_batch, candidates, goal_dim)
    achieved_groups = achieved.reshape(batches, groups_per_batch, candidates, goal_dim)
    kept = np.empty((batches, groups_per_batch, selection.picks_per_group), dtype=np.int64)
    for b in range(batches):  # lambda is one number per batch; each call is vectorized over the batch's groups
        kept[b] = selection.select(goal_groups[b], achieved_groups[b], first_batch_number + b, rng)
    rows = (np.arange(groups).reshape(batches, groups_per_batch, 1) * candidates + kept).ravel()
    return gather_transitions(buffer, episode[rows], step[rows], goal[rows], reward_fn)


def _check_goals(goals: np.ndarray, buffer: EpisodeReplayBuffer) -> None:
    if goals.ndim != 2 or goals.shape[0] == 0 or goals.shape[1] != buffer.goal.shape[1]:
        raise ValueError(
            f"augmentation goals have shape {goals.shape}; they must be a non-empty (M, {buffer.goal.shape[1]}) array"
        )


def concatenate(*batches: TransitionBatch) -> TransitionBatch:
    """One batch holding the transitions of all `batches`, in order."""
    if not batches:
        raise ValueError("concatenate needs at least one TransitionBatch")
    return TransitionBatch(
        observation=np.concatenate([b.observation for b in batches]),
        action=np.concatenate([b.action for b in batches]),
        reward=np.concatenate([b.reward for b in batches]),
        next_observation=np.concatenate([b.next_observation for b in batches]),
        goal=np.concatenate([b.goal for b in batches]),
    )
