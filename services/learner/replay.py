"""Episode replay: a ring of whole T-step episodes in preallocated float32 arrays.

Storing episodes whole (rather than loose transitions) is what HER needs: relabeling a transition with a future
achieved goal looks up a later row of the same episode. The ring overwrites the oldest episode as a unit, so a
sampled transition can never mix rows of two episodes.
"""

from __future__ import annotations

import numpy as np
import torch

from dcrl.core.data import Episode
from dcrl.core.envs import TaskSpec


class EpisodeReplayBuffer:
    def __init__(self, task: TaskSpec, capacity_transitions: int) -> None:
        steps = task.max_episode_steps
        capacity_episodes = capacity_transitions // steps
        if capacity_episodes < 1:
            raise ValueError(
                f"replay capacity of {capacity_transitions} transitions holds no whole {steps}-step episode of "
                f"{task.env_id}; use a capacity of at least {steps}"
            )
        self.task = task
        self.steps_per_episode = steps
        self.capacity_episodes = capacity_episodes
        # Rows [0, episodes_stored) are valid; the rest is preallocated so the ring never reallocates.
        self.observation = np.zeros((capacity_episodes, steps + 1, task.observation_dim), dtype=np.float32)
        self.achieved_goal = np.zeros((capacity_episodes, steps + 1, task.goal_dim), dtype=np.float32)
        self.action = np.zeros((capacity_episodes, steps, task.action_dim), dtype=np.float32)
        self.goal = np.zeros((capacity_episodes, task.goal_dim), dtype=np.float32)
        # The same memory with episodes and steps flattened into rows (row e * (T + 1) + t is observation[e, t]):
        # sampling gathers with `take` on these, which is much faster than 2-D fancy indexing.
        self.observation_rows = self.observation.reshape(-1, task.observation_dim)
        self.achieved_goal_rows = self.achieved_goal.reshape(-1, task.goal_dim)
        self.action_rows = self.action.reshape(-1, task.action_dim)
        self._episodes_inserted = 0

    @property
    def capacity_transitions(self) -> int:
        """Transitions the ring holds when full: capacity // T whole episodes."""
        return self.capacity_episodes * self.steps_per_episode

    @property
    def episodes_stored(self) -> int:
        return min(self._episodes_inserted, self.capacity_episodes)

    @property
    def episodes_inserted(self) -> int:
        return self._episodes_inserted

    @property
    def transitions_inserted(self) -> int:
        """Transitions ever added, including those already overwritten."""
        return self._episodes_inserted * self.steps_per_episode

    def __len__(self) -> int:
        """Transitions stored now."""
        return self.episodes_stored * self.steps_per_episode

    @property
    def nbytes(self) -> int:
        return self.observation.nbytes + self.achieved_goal.nbytes + self.action.nbytes + self.goal.nbytes

    def add(self, episode: Episode) -> None:
        """Store one whole episode, overwriting the oldest one when the ring is full.

        The episode is one of this task (checked where it came in: `decode_episode`, or the env of the serial
        trainer); what is the ring's own is that it stores only whole T-step episodes.
        """
        if episode.length != self.steps_per_episode:
            raise ValueError(
                f"episode has {episode.length} steps; the replay buffer of {self.task.env_id} stores only whole "
                f"{self.steps_per_episode}-step episodes (collect until the time limit, do not stop at success)"
            )
        slot = self._episodes_inserted % self.capacity_episodes
        self.observation[slot] = episode.observation
        self.achieved_goal[slot] = episode.achieved_goal
        self.action[slot] = episode.action
        self.goal[slot] = episode.goal
        self._episodes_inserted += 1

    def state_dict(self) -> dict[str, torch.Tensor | int]:
        """The stored episodes and the ring position, as tensors that share memory with the buffer."""
        stored = self.episodes_stored
        return {
            "capacity_episodes": self.capacity_episodes,
            "episodes_inserted": self._episodes_inserted,
            "observation": torch.from_numpy(self.observation[:stored]),
            "achieved_goal": torch.from_numpy(self.achieved_goal[:stored]),
            "action": torch.from_numpy(self.action[:stored]),
            "goal": torch.from_numpy(self.goal[:stored]),
        }

    def set_position(self, episodes_inserted: int) -> None:
        """Set the ring's position after its slots were filled from a checkpoint's segments."""
        if episodes_inserted < 0:
            raise ValueError(f"a ring position of {episodes_inserted} episodes: it must be >= 0")
        self._episodes_inserted = episodes_inserted

    def load_state_dict(self, state: dict[str, torch.Tensor | int]) -> None:
        if state["capacity_episodes"] != self.capacity_episodes:
            raise ValueError(
                f"replay checkpoint holds a ring of {state['capacity_episodes']} episodes, this buffer has "
                f"{self.capacity_episodes}: build the learner with the checkpoint's replay.capacity"
            )
        observation = state["observation"]
        assert isinstance(observation, torch.Tensor)
        stored = observation.shape[0]
        if observation.shape[1:] != self.observation.shape[1:]:
            raise ValueError(
                f"replay checkpoint stores observations of shape {tuple(observation.shape[1:])}, "
                f"{self.task.env_id} needs {self.observation.shape[1:]}: it comes from another task"
            )
        for name in ("observation", "achieved_goal", "action", "goal"):
            # Rows past `stored` are never read before the ring writes them; leaving them untouched keeps the
            # pages of a large, lazily allocated ring unallocated (a 16M-transition ring is gigabytes).
            getattr(self, name)[:stored] = state[name].numpy()  # type: ignore[union-attr]
        self._episodes_inserted = int(state["episodes_inserted"])
        if self.episodes_stored != stored:
            raise ValueError(
                f"replay checkpoint is inconsistent: {stored} episodes stored but {self._episodes_inserted} "
                f"inserted into a ring of {self.capacity_episodes}"
            )
