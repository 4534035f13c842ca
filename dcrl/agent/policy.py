"""The deterministic policy an actor runs, rebuilt from a learner's `PolicySnapshot`.

It normalizes exactly as the learner does (same float32 statistics, same clipping, same operations) and runs the
actor's layers with the same torch kernels, so for one observation it returns the learner's actor output bit for
bit. Exploration noise is the rollout's business.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn.functional import linear

from dcrl.agent.networks import MAX_ACTION, Actor, load_actor_weights
from dcrl.agent.normalizer import normalize_with_stats
from dcrl.config import DDPGConfig
from dcrl.data import NormalizerStats, PolicySnapshot
from dcrl.envs import TaskSpec


class Policy:
    def __init__(self, actor: Actor, snapshot: PolicySnapshot, task: TaskSpec, config: DDPGConfig) -> None:
        actor = actor.eval().requires_grad_(False)
        self._version = snapshot.version
        self._observation_dim = task.observation_dim
        self._goal_dim = task.goal_dim
        self._clip_raw = config.clip_observation
        self._clip = config.normalizer_clip
        self._max_action = actor.max_action
        # float32 copies: statistics decoded from a message may come in another dtype, and float64 here would
        # make the normalization differ from the learner's in the last bits.
        self._observation_stats = _float32_stats(snapshot.observation_stats)
        self._goal_stats = _float32_stats(snapshot.goal_stats)
        # act() runs every env step: calling the layers' kernels directly skips nn.Module dispatch (~30 us of
        # ~80 us per call), and the normalized [observation, goal] is written into one preallocated input row, so
        # no concatenation is needed. Same kernels, same order: the result equals Actor.forward exactly.
        self._layers = [(layer.weight, layer.bias) for layer in actor.net if isinstance(layer, nn.Linear)]
        self._input = np.zeros(task.observation_dim + task.goal_dim, dtype=np.float32)
        self._input_tensor = torch.from_numpy(self._input).unsqueeze(0)

    @classmethod
    def from_snapshot(cls, snapshot: PolicySnapshot, task: TaskSpec, config: DDPGConfig) -> Policy:
        for name, stats, dim in (
            ("observation", snapshot.observation_stats, task.observation_dim),
            ("goal", snapshot.goal_stats, task.goal_dim),
        ):
            if stats.mean.shape != (dim,) or stats.std.shape != (dim,):
                raise ValueError(
                    f"snapshot {name} statistics have shapes {stats.mean.shape} and {stats.std.shape}; "
                    f"{task.env_id} needs ({dim},): the snapshot comes from another task"
                )
        actor = Actor(
            task.observation_dim,
            task.goal_dim,
            task.action_dim,
            config.hidden_size,
            config.hidden_layers,
            max_action=MAX_ACTION,
        )
        load_actor_weights(actor, snapshot.actor_weights)
        return cls(actor, snapshot, task, config)

    @property
    def version(self) -> int:
        return self._version

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The deterministic action (action_dim,) float32 for one raw observation (obs_dim,) and goal (goal_dim,)."""
        if observation.shape != (self._observation_dim,) or goal.shape != (self._goal_dim,):
            raise ValueError(
                f"act needs one observation ({self._observation_dim},) and one goal ({self._goal_dim},), "
                f"got {observation.shape} and {goal.shape}"
            )
        split = self._observation_dim
        normalize_with_stats(observation, self._observation_stats, self._clip_raw, self._clip, self._input[:split])
        normalize_with_stats(goal, self._goal_stats, self._clip_raw, self._clip, self._input[split:])
        with torch.inference_mode():
            hidden = self._input_tensor
            for weight, bias in self._layers[:-1]:
                hidden = torch.relu(linear(hidden, weight, bias))
            weight, bias = self._layers[-1]
            action = self._max_action * torch.tanh(linear(hidden, weight, bias))
        return action[0].numpy()


def _float32_stats(stats: NormalizerStats) -> NormalizerStats:
    return NormalizerStats(np.asarray(stats.mean, dtype=np.float32), np.asarray(stats.std, dtype=np.float32))
