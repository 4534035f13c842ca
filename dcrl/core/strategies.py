"""What each strategy does, in one table: where it acts on top of DDPG + HER, and what its curriculum publishes.

A strategy can act in three places: the goal an actor pursues (its goal selector, `core/agent/goals.py`), what the
curriculum keeps and fits (its `GoalStrategy`, `services/curriculum/strategy.py`) and which transitions the learner
trains on (`services/learner/learner.py`). Each of those builds its part from this table, so a strategy's parts are
decided here and nowhere else; docs/strategies.md says why each part is what it is.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from dcrl.core.config import Strategy
from dcrl.core.data import DensityGoals, GoalCandidates, MatchedTasks, TrajectoryDensity


class GoalSource(enum.Enum):
    """What an actor pursues at an episode's start."""

    TASK = "the task's goal"
    EXPLORATION_GOALS = "an exploration goal of the curriculum with probability epsilon (Section IV)"
    RAREST_REACHABLE = "the rarest achieved goal the critic still values (MEGA)"
    RAREST_REACHABLE_OR_TASK = "MEGA's goal, or the task's the closer p_ag gets to p_dg (OMEGA)"
    MATCHED_TASK = "one of the tasks the curriculum matched, its goal with noise (HGG)"


class CurriculumSide(enum.Enum):
    """What the curriculum keeps, fits and publishes."""

    NONE = "nothing but the latest test success"
    DENSITY = "goal buffers and KDEs of achieved and desired goals, Eq. 2-6 (Section IV)"
    RAREST_GOALS = "a KDE of achieved goals and their candidates (MEGA, OMEGA)"
    TASK_MATCHING = "hindsight goals matched to tasks by a min-cost assignment (HGG)"
    TRAJECTORY_RARITY = "a mixture density of achieved-goal trajectories (MEP)"


CURRICULUM_PAYLOADS: dict[CurriculumSide, type | None] = {
    CurriculumSide.NONE: None,
    CurriculumSide.DENSITY: DensityGoals,
    CurriculumSide.RAREST_GOALS: GoalCandidates,
    CurriculumSide.TASK_MATCHING: MatchedTasks,
    CurriculumSide.TRAJECTORY_RARITY: TrajectoryDensity,
}
"""The type of the payload each curriculum side publishes in its state (None: it publishes none)."""


class ReplayHook(enum.Enum):
    """What the learner does to its batches beyond HER."""

    NONE = "HER batches as drawn"
    TRANSITION_AUGMENTATION = "transitions relabeled with B_ag u B_aug added to each batch (Section IV.C)"
    EPISODE_PRIORITIES = "episodes drawn by the rarity of their trajectory (MEP)"
    BATCH_SELECTION = "batches selected for diversity and proximity (CHER)"


@dataclass(frozen=True)
class StrategyParts:
    goals: GoalSource
    curriculum: CurriculumSide
    replay: ReplayHook
    needs_critic: bool
    """Whether goals are chosen with the critic's values (the policy message then carries the critic)."""

    @property
    def payload(self) -> type | None:
        """The type of the curriculum state's payload, its curriculum side's (None: it publishes none)."""
        return CURRICULUM_PAYLOADS[self.curriculum]


STRATEGY_PARTS: dict[Strategy, StrategyParts] = {
    Strategy.DCRL: StrategyParts(
        GoalSource.EXPLORATION_GOALS, CurriculumSide.DENSITY, ReplayHook.TRANSITION_AUGMENTATION, needs_critic=False
    ),
    Strategy.HER: StrategyParts(GoalSource.TASK, CurriculumSide.NONE, ReplayHook.NONE, needs_critic=False),
    Strategy.CHER: StrategyParts(GoalSource.TASK, CurriculumSide.NONE, ReplayHook.BATCH_SELECTION, needs_critic=False),
    Strategy.MEP: StrategyParts(
        GoalSource.TASK, CurriculumSide.TRAJECTORY_RARITY, ReplayHook.EPISODE_PRIORITIES, needs_critic=False
    ),
    Strategy.MEGA: StrategyParts(
        GoalSource.RAREST_REACHABLE, CurriculumSide.RAREST_GOALS, ReplayHook.NONE, needs_critic=True
    ),
    Strategy.OMEGA: StrategyParts(
        GoalSource.RAREST_REACHABLE_OR_TASK, CurriculumSide.RAREST_GOALS, ReplayHook.NONE, needs_critic=True
    ),
    Strategy.HGG: StrategyParts(
        GoalSource.MATCHED_TASK, CurriculumSide.TASK_MATCHING, ReplayHook.NONE, needs_critic=True
    ),
}


def strategy_parts(strategy: Strategy) -> StrategyParts:
    return STRATEGY_PARTS[Strategy(strategy)]
