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

from dcrl.core.agent.networks import MAX_ACTION, Actor, Critic, load_weights, weight_shapes
from dcrl.core.agent.normalizer import normalize_with_stats
from dcrl.core.config import DDPGConfig
from dcrl.core.data import PolicySnapshot
from dcrl.core.envs import TaskSpec


def actor_network(task: TaskSpec, config: DDPGConfig) -> Actor:
    """The run's actor network, untrained: what a snapshot's actor weights load into."""
    return Actor(
        task.observation_dim, task.goal_dim, task.action_dim, config.hidden_size, config.hidden_layers, MAX_ACTION
    )


def critic_network(task: TaskSpec, config: DDPGConfig) -> Critic:
    """The run's critic network, untrained: what a snapshot's critic weights load into."""
    return Critic(
        task.observation_dim, task.goal_dim, task.action_dim, config.hidden_size, config.hidden_layers, MAX_ACTION
    )


def weight_templates(
    task: TaskSpec, config: DDPGConfig, with_critic: bool
) -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]] | None]:
    """Names and shapes of the actor's weights, and of the critic's when the receiver values goals (else None):
    exactly what a policy message must carry for this run's networks."""
    critic = weight_shapes(critic_network(task, config)) if with_critic else None
    return weight_shapes(actor_network(task, config)), critic


class Policy:
    """The acting policy pi(o, g) and, when the snapshot carries the critic, its value Q(o, g, pi(o, g))."""

    def __init__(
        self,
        actor: Actor,
        snapshot: PolicySnapshot,
        task: TaskSpec,
        config: DDPGConfig,
        critic: Critic | None = None,
    ) -> None:
        actor = actor.eval().requires_grad_(False)
        self._actor = actor
        self._critic = critic.eval().requires_grad_(False) if critic is not None else None
        self._version = snapshot.version
        self._observation_dim = task.observation_dim
        self._goal_dim = task.goal_dim
        self._clip_raw = config.clip_observation
        self._clip = config.normalizer_clip
        self._max_action = actor.max_action
        # NormalizerStats are float32 by construction: float64 here would make the normalization differ from the
        # learner's in the last bits.
        self._observation_stats = snapshot.observation_stats
        self._goal_stats = snapshot.goal_stats
        # act() runs every env step: calling the layers' kernels directly skips nn.Module dispatch (~30 us of
        # ~80 us per call), and the normalized [observation, goal] is written into one preallocated input row, so
        # no concatenation is needed. Same kernels, same order: the result equals Actor.forward exactly.
        self._layers = [(layer.weight, layer.bias) for layer in actor.net if isinstance(layer, nn.Linear)]
        self._input = np.zeros(task.observation_dim + task.goal_dim, dtype=np.float32)
        self._input_tensor = torch.from_numpy(self._input).unsqueeze(0)

    @classmethod
    def from_snapshot(cls, snapshot: PolicySnapshot, task: TaskSpec, config: DDPGConfig) -> Policy:
        """The policy of a snapshot of `task`: one the learner of this process took, or one `decode_policy` let in,
        which refuses statistics and weights of another task or architecture (here torch's strict load would)."""
        actor = actor_network(task, config)
        load_weights(actor, snapshot.actor_weights)
        critic = None
        if snapshot.critic_weights:
            critic = critic_network(task, config)
            load_weights(critic, snapshot.critic_weights)
        return cls(actor, snapshot, task, config, critic)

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

    @property
    def has_value(self) -> bool:
        return self._critic is not None

    def value(self, observations: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Q(o, g, pi(o, g)) (N,) float32 for raw observations (N, obs_dim) and goals (N, goal_dim): how well the
        policy expects to do from o when it pursues g (0 at the goal, about -1 / (1 - gamma) far from it)."""
        if self._critic is None:
            raise ValueError(
                "this policy has no critic: the learner sends it only to strategies that value goals (mega, omega, hgg)"
            )
        if observations.ndim != 2 or goals.ndim != 2 or len(observations) != len(goals):
            raise ValueError(
                f"value needs (N, obs_dim) observations and (N, goal_dim) goals, got {observations.shape}"
                f" and {goals.shape}"
            )
        observation = normalize_with_stats(observations, self._observation_stats, self._clip_raw, self._clip)
        goal = normalize_with_stats(goals, self._goal_stats, self._clip_raw, self._clip)
        with torch.inference_mode():
            observation_tensor, goal_tensor = torch.from_numpy(observation), torch.from_numpy(goal)
            action = self._actor(observation_tensor, goal_tensor)
            return self._critic(observation_tensor, goal_tensor, action).numpy()
