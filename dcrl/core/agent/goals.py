"""Rollout goal selection: which goal an episode pursues, chosen at its start. One extension point, every strategy.

An actor (or the serial trainer's actor loop) resets its env, then asks its `GoalSelector` for the episode's goal
given its `EpisodeStart`: the first observation, the task's own goal, the curriculum's latest message and the acting
policy (whose critic values candidate goals for MEGA and OMEGA). Strategies that act elsewhere (CHER on replay
batches, MEP on replay priorities) and HER pursue the task's own goal.

| strategy | selector | what it needs |
|---|---|---|
| her, cher, mep | `TaskGoals` | nothing |
| dcrl | `ExplorationGoals` | `DensityGoals`: exploration goals and epsilon (Section IV.C) |
| mega, omega | `RarestReachableGoals` | `GoalCandidates` and the critic |
| hgg | `MatchedTaskGoals` | `MatchedTasks`: the episode plays a matched task, placed in the env |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np

from dcrl.core.config import RunConfig
from dcrl.core.data import CurriculumState, DensityGoals, GoalCandidates, MatchedTasks
from dcrl.core.strategies import GoalSource, strategy_parts

from .mega import choose_mega_goal, choose_omega_goal

PayloadT = TypeVar("PayloadT")


class ActingPolicy(Protocol):
    """A deterministic goal-conditioned policy: the learner's snapshot, or a scripted one in tests."""

    @property
    def version(self) -> int: ...

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class ValuedPolicy(Protocol):
    """A policy with its critic's value Q(o, g, pi(o, g)) of many (observation, goal) pairs at once."""

    @property
    def has_value(self) -> bool: ...

    def value(self, observations: np.ndarray, goals: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class PlacedTask:
    """A task to play instead of the one the env's reset drew: where the object starts and the task's goal."""

    object_start: np.ndarray  # (goal_dim,): the object's position; only x and y are placed, z stays the table's
    desired_goal: np.ndarray  # (goal_dim,)


@dataclass(frozen=True)
class GoalChoice:
    goal: np.ndarray  # (goal_dim,) float32: the goal the policy pursues
    exploration: bool  # the goal is not the task's own
    task: PlacedTask | None = None  # HGG: the task the episode plays, placed in the env before the first action


@dataclass(frozen=True)
class EpisodeStart:
    """What a goal selector knows when an episode starts."""

    observation: np.ndarray  # (observation_dim,) float32: the episode's first observation
    task_goal: np.ndarray  # (goal_dim,) float32: the goal the env's reset drew
    curriculum: CurriculumState | None  # the curriculum's latest message; None before its first
    policy: ActingPolicy  # the policy that plays the episode

    def payload(self, kind: type[PayloadT]) -> PayloadT | None:
        """The curriculum's payload if it is a `kind`, the one a selector acts on; None otherwise."""
        payload = None if self.curriculum is None else self.curriculum.payload
        return payload if isinstance(payload, kind) else None

    @property
    def epsilon(self) -> float:
        """The curriculum's epsilon; 0 before its first message."""
        return 0.0 if self.curriculum is None else self.curriculum.epsilon

    def pursue_task_goal(self) -> GoalChoice:
        """The task's own goal: what a selector chooses while it has nothing else to go on."""
        return GoalChoice(self.task_goal, exploration=False)


class GoalSelector(Protocol):
    def choose(self, start: EpisodeStart, rng: np.random.Generator) -> GoalChoice:
        """The goal of the episode that starts at `start`."""
        ...


class TaskGoals:
    """HER, CHER and MEP: every episode pursues the task's own goal."""

    def choose(self, start: EpisodeStart, rng: np.random.Generator) -> GoalChoice:
        return start.pursue_task_goal()


class ExplorationGoals:
    """DCRL (Section IV.C): with probability epsilon pursue one of the curriculum's exploration goals instead.

    Without exploration goals yet (before the curriculum's first fit) the task's goal is kept.
    """

    def choose(self, start: EpisodeStart, rng: np.random.Generator) -> GoalChoice:
        payload = start.payload(DensityGoals)
        if payload is None or len(payload.exploration_goals) == 0:
            return start.pursue_task_goal()
        goals = payload.exploration_goals
        # Draw the coin every time so the random stream does not depend on epsilon being zero.
        replace = rng.random() < start.epsilon
        index = int(rng.integers(len(goals)))
        if not replace:
            return start.pursue_task_goal()
        return GoalChoice(goals[index].astype(np.float32), exploration=True)


class RarestReachableGoals:
    """MEGA and OMEGA: among `candidates` achieved goals drawn from the curriculum's, the rarest that the critic
    values at the cutoff or more at this episode's first state; OMEGA first keeps the task's goal with probability
    alpha (the payload's `desired_goal_weight`) while it is reachable too.

    Before the curriculum's first fit, or for a policy without a critic, the task's goal is kept.
    """

    def __init__(self, candidates: int, mix_desired_goal: bool) -> None:
        if candidates < 1:
            raise ValueError(f"candidates = {candidates}; allowed: at least 1")
        self.candidates = candidates
        self.mix_desired_goal = mix_desired_goal

    def choose(self, start: EpisodeStart, rng: np.random.Generator) -> GoalChoice:
        payload = start.payload(GoalCandidates)
        policy = start.policy
        if payload is None or len(payload.goals) == 0 or not isinstance(policy, ValuedPolicy) or not policy.has_value:
            return start.pursue_task_goal()

        observation, task_goal = start.observation, start.task_goal
        rows = rng.integers(0, len(payload.goals), size=self.candidates)
        candidates = payload.goals[rows]
        observations = np.broadcast_to(observation.astype(np.float32), (len(rows) + 1, observation.shape[0]))
        values = policy.value(np.ascontiguousarray(observations), np.concatenate([candidates, task_goal[None]]))
        chosen = candidates[choose_mega_goal(candidates, payload.log_density[rows], values[:-1], payload.cutoff)]
        if not self.mix_desired_goal:
            return GoalChoice(chosen.astype(np.float32), exploration=True)
        goal, explored = choose_omega_goal(
            task_goal, float(values[-1]), chosen, payload.desired_goal_weight, payload.cutoff, rng
        )
        return GoalChoice(np.asarray(goal, dtype=np.float32), exploration=explored)


class MatchedTaskGoals:
    """HGG: play one of the curriculum's matched tasks, drawn uniformly, and pursue its goal plus Gaussian noise
    of `noise` metres on x and y (the authors' exploration around the matched goal)."""

    def __init__(self, noise: float) -> None:
        if noise < 0:
            raise ValueError(f"noise = {noise}; allowed: >= 0 metres")
        self.noise = noise

    def choose(self, start: EpisodeStart, rng: np.random.Generator) -> GoalChoice:
        tasks = start.payload(MatchedTasks)
        if tasks is None or len(tasks.goals) == 0:
            return start.pursue_task_goal()
        j = int(rng.integers(len(tasks.goals)))
        goal = tasks.goals[j].astype(np.float32).copy()
        goal[:2] += (self.noise * rng.standard_normal(2)).astype(np.float32)
        return GoalChoice(goal, exploration=True, task=PlacedTask(tasks.object_starts[j], tasks.desired_goals[j]))


def make_goal_selector(config: RunConfig) -> GoalSelector:
    """The rollout goal selector of `config.curriculum.strategy`."""
    match strategy_parts(config.curriculum.strategy).goals:
        case GoalSource.EXPLORATION_GOALS:
            return ExplorationGoals()
        case GoalSource.RAREST_REACHABLE:
            return RarestReachableGoals(config.mega.candidates, mix_desired_goal=False)
        case GoalSource.RAREST_REACHABLE_OR_TASK:
            return RarestReachableGoals(config.mega.candidates, mix_desired_goal=True)
        case GoalSource.MATCHED_TASK:
            return MatchedTaskGoals(config.hgg.goal_noise)
        case GoalSource.TASK:
            return TaskGoals()
