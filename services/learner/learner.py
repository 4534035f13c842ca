"""The learner's state and one update step, without any transport: replay buffer, DDPG and the sampling generator.

The training loop (`loop.py`) drives it, for the serial trainer and the learner service alike. Everything a resumed
run needs is in `save` (the replay buffer optionally), so an interrupted run continues with the identical sequence
of updates.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcrl.core import seeding
from dcrl.core.checkpoint import arrays_to_tensors, load_checkpoint, save_atomically, tensors_to_arrays
from dcrl.core.config import RunConfig
from dcrl.core.data import CurriculumState, DensityGoals, Episode, PolicySnapshot, TrajectoryDensity
from dcrl.core.envs import RewardFunction
from dcrl.core.strategies import ReplayHook, strategy_parts
from dcrl.core.trajectories import trajectory_features

from .cher import CherParameters
from .ddpg import DDPG, UpdateMetrics, mean_metrics
from .priorities import EpisodePriorities
from .replay import EpisodeReplayBuffer
from .sampling import TransitionBatch, sample_selected_chunk, sample_training_chunk

CHECKPOINT_FORMAT = 1

MAX_BATCHES_PER_DRAW = 64
"""update_many draws at most this many batches at once (~6 MB at 384 transitions of FetchPush each)..."""
MAX_ROWS_PER_DRAW = MAX_BATCHES_PER_DRAW * 384
"""...and at most this many transitions, so that draws of the paper's 6,144-transition batches (4 at a time) stay
as small; at that size numpy's per-call cost no longer matters."""


class Learner:
    def __init__(self, config: RunConfig, reward_fn: RewardFunction) -> None:
        self.config = config.resolved()
        self.config.check_device()
        self.task = self.config.task
        self.reward_fn = reward_fn
        self.buffer = EpisodeReplayBuffer(self.task, self.config.replay.capacity)
        self.ddpg = DDPG(
            self.task,
            self.config.ddpg,
            self.config.seed,
            # The normalizer's goals follow the training mix: future goals in the share that training gives them,
            # the episode's own pursued goal for the rest ("actual" goals are other episodes' pursued goals, drawn
            # from the same distribution as this one's under HER).
            relabel_probability=self.config.replay.relabel_probability
            * (1.0 - self.config.replay.actual_goal_fraction),
            device=self.config.device,
        )
        self.rng = seeding.learner_rng(self.config.seed)
        self.augmentation_goals = np.zeros((0, self.task.goal_dim), dtype=np.float32)
        # Transition augmentation is part of the curriculum: plain HER runs never use it, and its ablation switch
        # turns it off (Section V, "w/o TA").
        curriculum = self.config.curriculum
        replay = strategy_parts(curriculum.strategy).replay
        self.transition_augmentation = (
            replay is ReplayHook.TRANSITION_AUGMENTATION and curriculum.transition_augmentation
        )
        # The learner's two extension points besides transition augmentation: which episodes transitions are drawn
        # from (MEP's priorities) and which drawn transitions a batch keeps (CHER's selection).
        self.priorities = (
            EpisodePriorities(self.buffer.capacity_episodes, self.config.mep.temperature)
            if replay is ReplayHook.EPISODE_PRIORITIES
            else None
        )
        cher = self.config.cher
        self.selection = CherParameters.from_config(cher) if replay is ReplayHook.BATCH_SELECTION else None
        self.batches_sampled = 0  # since the run began: CHER's lambda schedule follows it
        self.samples_drawn = 0
        self.snapshots_taken = 0

    @property
    def updates(self) -> int:
        return self.ddpg.updates

    def add_episode(self, episode: Episode) -> None:
        """Store a finished episode and update the normalizers with it (baselines' store_episode)."""
        slot = self.buffer.episodes_inserted % self.buffer.capacity_episodes
        self.buffer.add(episode)  # validates first, so a refused episode leaves the normalizers untouched
        self.ddpg.update_normalizers(episode)
        if self.priorities is not None:
            self.priorities.score(np.array([slot]), trajectory_features(episode.achieved_goal[None]))

    def use_curriculum(self, state: CurriculumState) -> None:
        """Take what the curriculum's latest message holds for the learner: DCRL's augmentation goals, MEP's
        trajectory density (every stored episode is scored anew under a new one); other payloads hold nothing for it."""
        payload = state.payload
        if isinstance(payload, DensityGoals):
            self.set_augmentation_goals(payload.augmentation_goals)
        elif isinstance(payload, TrajectoryDensity) and self.priorities is not None and len(payload.weights):
            stored = self.buffer.episodes_stored
            # The serial trainer hands over the curriculum's state every round: score again only after a new fit.
            if self.priorities.set_model(payload) and stored:
                self.priorities.score(np.arange(stored), trajectory_features(self.buffer.achieved_goal[:stored]))

    @property
    def prioritized_episodes(self) -> int:
        """Stored episodes that MEP's priorities rank under a mixture (0 before its first, and for other strategies)."""
        if self.priorities is None or not self.priorities.has_model:
            return 0
        return self.buffer.episodes_stored

    def set_augmentation_goals(self, goals: np.ndarray) -> None:
        """Replace the goals of transition augmentation with the curriculum's B_ag u B_aug (M, goal_dim)."""
        goal_dim = self.task.goal_dim
        if goals.ndim != 2 or goals.shape[1] != goal_dim:
            raise ValueError(f"augmentation goals have shape {goals.shape}; they must be (M, {goal_dim})")
        if not np.isfinite(goals).all():
            raise ValueError("augmentation goals hold NaN or inf")
        self.augmentation_goals = np.array(goals, dtype=np.float32)

    @property
    def augmented_per_batch(self) -> int:
        """Augmented transitions on top of each batch: none for plain HER, w/o TA, or before the curriculum's goals."""
        augmenting = self.transition_augmentation and self.augmentation_goals.shape[0] > 0
        return self.config.curriculum.augmented_transitions if augmenting else 0

    def sample_batches(self, n: int) -> list[TransitionBatch]:
        """The next n training batches: batch_size HER transitions each, plus the augmented ones when they apply."""
        return self._sample_chunk(n).split(self.config.ddpg.batch_size + self.augmented_per_batch)

    def _sample_chunk(self, n: int) -> TransitionBatch:
        """The next n training batches as one chunk of rows (see `sample_training_chunk`)."""
        if len(self.buffer) == 0:
            raise RuntimeError("the learner has no transitions yet: add episodes before sampling or updating")
        probability = self.priorities.probabilities(self.buffer.episodes_stored) if self.priorities else None
        first_batch = self.batches_sampled
        self.batches_sampled += n
        if self.selection is not None:
            return sample_selected_chunk(
                self.buffer,
                n,
                self.config.ddpg.batch_size,
                self.config.replay.relabel_probability,
                self.selection,
                first_batch,
                self.reward_fn,
                self.rng,
                probability,
                actual_fraction=self.config.replay.actual_goal_fraction,
            )
        return sample_training_chunk(
            self.buffer,
            n,
            self.config.ddpg.batch_size,
            self.config.replay.relabel_probability,
            self.augmentation_goals,
            self.augmented_per_batch,
            self.reward_fn,
            self.rng,
            probability,
            actual_fraction=self.config.replay.actual_goal_fraction,
        )

    def sample_batch(self) -> TransitionBatch:
        return self.sample_batches(1)[0]

    def update(self) -> UpdateMetrics:
        """One gradient step on a fresh batch.

        `samples_drawn` grows by batch_size: the samples-per-insert ratio counts HER replay samples, and the augmented
        transitions come on top of them (as in the paper, where the augmented batch is extra).
        """
        return self.update_many(1)

    def update_many(self, n: int) -> UpdateMetrics:
        """n gradient steps, their batches drawn together in bounded chunks; the means of their losses.

        The same as n calls of `update` in distribution (batches depend on the buffer and the generator, never on
        the weights, and nothing is added in between), but faster: drawing many batches at once pays numpy's
        per-call cost once instead of n times, a chunk goes to the device in one copy, and no step waits for the
        device: the losses are summed there and reach the host once, at the end. The batch stream depends only on
        the replay contents, the generator and n, so a run is reproducible and resumable exactly. The serial
        trainer and the learner service call this with the updates owed.
        """
        if n < 1:
            raise ValueError(f"update_many({n}): the number of updates must be >= 1")
        batch_size = self.config.ddpg.batch_size
        per_batch = batch_size + self.augmented_per_batch
        per_draw = max(1, min(MAX_BATCHES_PER_DRAW, MAX_ROWS_PER_DRAW // per_batch))
        totals = torch.zeros(3, device=self.ddpg.device)
        for first in range(0, n, per_draw):  # bounded draws keep memory flat for any n
            count = min(per_draw, n - first)
            chunk = self.ddpg.to_device(self._sample_chunk(count))
            for i in range(count):
                totals += self.ddpg.train_step(chunk.rows(i * per_batch, (i + 1) * per_batch))
                self.samples_drawn += batch_size
        return mean_metrics(totals, n)

    def snapshot(self) -> PolicySnapshot:
        """The current policy; its version is the number of snapshots taken so far, this one included (1, 2, ...)."""
        self.snapshots_taken += 1
        return self.ddpg.snapshot(
            self.snapshots_taken, with_critic=strategy_parts(self.config.curriculum.strategy).needs_critic
        )

    def state_dict(self, include_replay: bool = True) -> dict[str, Any]:
        """Everything needed to resume, as tensors and plain values (loadable with torch.load(weights_only=True))."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "ddpg": self.ddpg.state_dict(),
            "rng": self.rng.bit_generator.state,
            "samples_drawn": self.samples_drawn,
            "snapshots_taken": self.snapshots_taken,
            "augmentation_goals": torch.from_numpy(self.augmentation_goals),
            "batches_sampled": self.batches_sampled,
            "priorities": arrays_to_tensors(self.priorities.state_dict()) if self.priorities is not None else None,
            "replay": self.buffer.state_dict() if include_replay else None,
        }

    def load_state_dict(self, state: dict[str, Any], where: str = "checkpoint") -> None:
        """Resume from `state_dict`; one saved without replay leaves this learner's buffer as it is."""
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{where} is not a learner checkpoint of format {CHECKPOINT_FORMAT}")
        saved = RunConfig.from_dict(state["config"])
        # Checkpoints are fp32 whatever the precision they were trained in, so a resume may change it.
        saved_ddpg = dataclasses.replace(saved.ddpg, precision=self.config.ddpg.precision)
        for what, mine, theirs in (
            ("env_id", self.config.env_id, saved.env_id),
            ("ddpg", self.config.ddpg, saved_ddpg),
            ("replay", self.config.replay, saved.replay),
        ):
            if mine != theirs:
                raise ValueError(
                    f"{where} was saved with {what} = {theirs}, this learner has {mine}: "
                    "build the learner from the checkpoint's config to resume it"
                )
        self.ddpg.load_state_dict(state["ddpg"])
        self.rng.bit_generator.state = state["rng"]
        self.samples_drawn = int(state["samples_drawn"])
        self.snapshots_taken = int(state["snapshots_taken"])
        self.augmentation_goals = state["augmentation_goals"].numpy().copy()
        # Older checkpoints counted batches since the last evaluation ("learning_step"): lambda's phase only.
        self.batches_sampled = int(state.get("batches_sampled", state.get("learning_step", 0)))
        if self.priorities is not None and state.get("priorities") is not None:
            self.priorities.load_state_dict(tensors_to_arrays(state["priorities"]))
        if state["replay"] is not None:
            self.buffer.load_state_dict(state["replay"])

    def save(self, path: str | Path, include_replay: bool = True) -> None:
        """Write `state_dict` to `path` atomically: a crash mid-write leaves the previous file whole."""
        save_atomically(self.state_dict(include_replay), Path(path))

    def load(self, path: str | Path) -> None:
        self.load_state_dict(load_checkpoint(Path(path)), where=str(path))
