"""The data that moves between actors, learner and curriculum, whether in one process or over Zenoh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcrl.envs import TaskSpec


@dataclass(frozen=True)
class Episode:
    """One whole episode of T steps.

    Arrays are float32. `observation` and `achieved_goal` hold T + 1 rows: the state before each action and the
    final state, so transition t goes from row t to row t + 1.
    """

    observation: np.ndarray  # (T + 1, observation_dim)
    achieved_goal: np.ndarray  # (T + 1, goal_dim)
    action: np.ndarray  # (T, action_dim), each in [-1, 1]
    goal: np.ndarray  # (goal_dim,): the goal the policy pursued (an exploration goal or the task's own)
    desired_goal: np.ndarray  # (goal_dim,): the task's original desired goal, for the desired-goal buffer
    success: bool  # the final achieved goal is within delta of the pursued goal
    exploration: bool  # the task's goal was replaced by an exploration goal
    policy_version: int  # version of the weights that acted
    actor_id: int = 0
    sequence: int = 0  # this actor's episode number (1, 2, ...): how the learner's credits tell a lost episode
    policy_incarnation: int = 0  # the learner incarnation whose weights acted (see PolicySnapshot.incarnation)

    @property
    def length(self) -> int:
        return int(self.action.shape[0])

    def check(self, spec: TaskSpec) -> None:
        """Raise ValueError unless every array has the task's shape, float32 dtype and finite values."""
        steps = self.length
        expected = {
            "observation": (steps + 1, spec.observation_dim),
            "achieved_goal": (steps + 1, spec.goal_dim),
            "action": (steps, spec.action_dim),
            "goal": (spec.goal_dim,),
            "desired_goal": (spec.goal_dim,),
        }
        if not 1 <= steps <= spec.max_episode_steps:
            raise ValueError(f"episode has {steps} steps; {spec.env_id} allows 1 to {spec.max_episode_steps}")
        for name, shape in expected.items():
            array = getattr(self, name)
            if not isinstance(array, np.ndarray) or array.dtype != np.float32:
                raise ValueError(f"episode.{name} must be a float32 array, got {type(array).__name__}")
            if array.shape != shape:
                raise ValueError(f"episode.{name} has shape {array.shape}; {spec.env_id} needs {shape}")
            if not np.isfinite(array).all():
                raise ValueError(f"episode.{name} holds NaN or inf")
        if self.policy_version < 0:
            raise ValueError(f"episode.policy_version must be >= 0, got {self.policy_version}")


@dataclass(frozen=True)
class NormalizerStats:
    """A running normalizer's state as the policy uses it: x -> clip((clip(x, +-clip_raw) - mean) / std, +-clip)."""

    mean: np.ndarray  # (dim,) float32
    std: np.ndarray  # (dim,) float32, already floored at the normalizer's eps


@dataclass(frozen=True)
class PolicySnapshot:
    """Everything an actor needs to act as the learner's current policy.

    The normalizer statistics are part of the policy: the same weights with other statistics are another policy.
    """

    version: int  # increases by one with every broadcast
    actor_weights: dict[str, np.ndarray]  # torch state_dict of the actor network, as float32 arrays
    observation_stats: NormalizerStats
    goal_stats: NormalizerStats
    incarnation: int = 0
    """Which start of the learner broadcast it (milliseconds since the Unix epoch at that start): a restarted learner
    counts versions from its checkpoint, or from 1 without one, so (incarnation, version) is what increases."""

    @property
    def order(self) -> tuple[int, int]:
        """Newer snapshots compare greater: a restarted learner's first snapshot supersedes the old one's last."""
        return (self.incarnation, self.version)


@dataclass(frozen=True)
class CurriculumState:
    """What the curriculum publishes: exploration goals for the actors, augmentation goals for the learner."""

    version: int  # increases with every refit
    epsilon: float  # alpha * exp(-2 p_s): probability that an actor replaces the task's goal
    test_success: float  # the p_s that epsilon was computed from
    exploration_goals: np.ndarray  # (K, goal_dim) float32: top-ranked goals of B_ag u B_aug; K = 0 before a fit
    augmentation_goals: np.ndarray  # (M, goal_dim) float32: B_ag u B_aug, for transition augmentation


@dataclass(frozen=True)
class TestResult:
    """Test success of the deterministic policy on the task's own goals after an epoch."""

    env_steps: int  # training env steps when the evaluation started
    success_rate: float  # in [0, 1]
    episodes: int
    policy_version: int
