"""Goal strategies: what the curriculum does with episodes and test results, and what it publishes.

The curriculum service and the serial trainer talk to a `GoalStrategy` only, so a baseline (OMEGA, HGG, CHER, MEP)
is one more class with these three methods.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from dcrl.core import seeding
from dcrl.core.agent.policy import Policy
from dcrl.core.checkpoint import array_to_tensor, tensor_to_array
from dcrl.core.config import CurriculumConfig, RunConfig, Strategy
from dcrl.core.data import CurriculumState, DensityGoals, Episode
from dcrl.core.envs import TaskSpec
from dcrl.core.strategies import CurriculumSide, strategy_parts

from .buffers import GoalBuffer
from .density import GoalDensityModel
from .other_strategies import MatchingCurriculum, RarestGoalCurriculum, TrajectoryRarityCurriculum, check_strategy
from .selection import (
    achieved_goal_sample_probability,
    augment_goals,
    explore_ratio,
    sample_achieved_goals,
    top_exploration_goals,
)
from .success import TestSuccessWindow


@runtime_checkable
class GoalStrategy(Protocol):
    def observe_episode(self, episode: Episode) -> None:
        """Take in one finished training episode."""
        ...

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        """Take in one test result: the success rate on the task's own goals over `episodes` test episodes."""
        ...

    def observe_policy(self, policy: Policy) -> None:
        """Take in the learner's newest policy (HGG values its trajectories with the critic; others ignore it)."""
        ...

    def state(self) -> CurriculumState:
        """What actors and learner should use now."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs (tensors and plain values, for a weights-only checkpoint)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from `state_dict`."""
        ...


def _no_goals(goal_dim: int) -> np.ndarray:
    return np.zeros((0, goal_dim), dtype=np.float32)


def _check_success_rate(success_rate: float) -> float:
    if not 0.0 <= success_rate <= 1.0:  # also refuses NaN
        raise ValueError(f"test success rate must lie in [0, 1], got {success_rate}")
    return float(success_rate)


class DensityCurriculum:
    """The paper's curriculum (Section IV): exploration goals from the achieved- and desired-goal densities.

    Every `refit_every_episodes` episodes (and as soon as both buffers first hold `min_goals_to_fit` goals) both KDE
    models are refitted, B_ag is drawn by Eq. 2-4, B_aug around it, and B_ag u B_aug is ranked (Eq. 5 or 6) for
    the top `exploration_goals`. Between refits `state` publishes the last result with the current epsilon.
    """

    def __init__(
        self,
        config: CurriculumConfig,
        task: TaskSpec,
        alpha: float,
        seed: int,
        min_goals_to_fit: int = 10,
    ) -> None:
        if min_goals_to_fit < 1:
            raise ValueError("min_goals_to_fit must be >= 1")
        explore_ratio(alpha, 0.0)  # refuses an alpha outside [0, 1] now rather than at the first state()
        self.config = config
        self.task = task
        self.alpha = alpha
        self.achieved_goals_per_episode = config.achieved_goals_per_episode
        self.min_goals_to_fit = min_goals_to_fit
        self.rng = seeding.curriculum_rng(seed)
        self.achieved_goal_buffer = GoalBuffer(config.achieved_buffer_size, task.goal_dim)
        self.desired_goal_buffer = GoalBuffer(config.desired_buffer_size, task.goal_dim)
        # Goals closer than the success threshold delta are the same goal for the reward (Eq. 1), so no dimension
        # is resolved finer than delta. This matters for the constant z of table-top desired goals: scaled by a
        # tiny epsilon, the millimetre jitter of a pushed block's height would put it outside the desired
        # distribution; scaled by delta, a block on the table is on the goal plane and one on the floor is not.
        self.achieved_model = GoalDensityModel(config.bandwidth, min_std=task.distance_threshold)
        self.desired_model = GoalDensityModel(config.bandwidth, min_std=task.distance_threshold)
        self.version = 0
        # p_s of epsilon: the success over the latest `test_success_window` test episodes, not the latest result.
        self.test_success_window = TestSuccessWindow(config.test_success_window)
        self.episodes_since_fit = 0
        self.selected_goals = _no_goals(task.goal_dim)  # B_ag
        self.augmented_goals = _no_goals(task.goal_dim)  # B_aug
        self.exploration_goals = _no_goals(task.goal_dim)

    def observe_episode(self, episode: Episode) -> None:
        self.achieved_goal_buffer.add(self._subsample_achieved_goals(episode.achieved_goal))
        # The task's own goal, not the pursued one: M_dg must describe the tasks the agent is tested on, and an
        # exploration goal would feed the curriculum's own output back into its constraint.
        self.desired_goal_buffer.add(episode.desired_goal)
        self.episodes_since_fit += 1
        due = self.version == 0 or self.episodes_since_fit >= self.config.refit_every_episodes
        if due and self._enough_goals():
            self.refit()

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        self.test_success_window.add(_check_success_rate(success_rate), episodes)

    def observe_policy(self, policy: Policy) -> None:
        """DCRL's densities need no value function."""

    @property
    def test_success(self) -> float:
        """p_s: the success over the window (0 before any test: every task goal is taken to fail, epsilon = alpha)."""
        return self.test_success_window.success_rate()

    def state(self) -> CurriculumState:
        config = self.config
        epsilon = explore_ratio(self.alpha, self.test_success) if config.goal_exploration else 0.0
        if config.transition_augmentation:
            augmentation_goals = np.concatenate([self.selected_goals, self.augmented_goals])
        else:
            augmentation_goals = _no_goals(self.task.goal_dim)
        return CurriculumState(
            version=self.version,
            epsilon=epsilon,
            test_success=self.test_success,
            payload=DensityGoals(self.exploration_goals.copy(), augmentation_goals),
        )

    def state_dict(self) -> dict[str, Any]:
        # The density models need no saving: `refit` fits both anew from the buffers before it uses them.
        return {
            "strategy": Strategy.DCRL.value,
            "achieved_goal_buffer": self.achieved_goal_buffer.state_dict(),
            "desired_goal_buffer": self.desired_goal_buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "version": self.version,
            "test_success_window": self.test_success_window.state_dict(),
            "episodes_since_fit": self.episodes_since_fit,
            "selected_goals": array_to_tensor(self.selected_goals),
            "augmented_goals": array_to_tensor(self.augmented_goals),
            "exploration_goals": array_to_tensor(self.exploration_goals),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_strategy(state, Strategy.DCRL)
        self.achieved_goal_buffer.load_state_dict(state["achieved_goal_buffer"])
        self.desired_goal_buffer.load_state_dict(state["desired_goal_buffer"])
        self.rng.bit_generator.state = state["rng"]
        self.version = int(state["version"])
        self.test_success_window.load_state_dict(state["test_success_window"])
        self.episodes_since_fit = int(state["episodes_since_fit"])
        self.selected_goals = tensor_to_array(state["selected_goals"])
        self.augmented_goals = tensor_to_array(state["augmented_goals"])
        self.exploration_goals = tensor_to_array(state["exploration_goals"])

    def refit(self) -> None:
        """Refit both density models and select B_ag, B_aug and the exploration goals anew."""
        config = self.config
        achieved_goals = self.achieved_goal_buffer.goals()
        self.achieved_model.fit(achieved_goals)
        self.desired_model.fit(self.desired_goal_buffer.goals())

        probability = achieved_goal_sample_probability(self.achieved_model.density(achieved_goals))
        self.selected_goals = sample_achieved_goals(achieved_goals, probability, config.selected_goals, self.rng)
        if config.goal_augmentation:
            self.augmented_goals = augment_goals(
                self.selected_goals, config.augmented_goals, config.augmentation_radius, self.task.table_top, self.rng
            )
        else:
            self.augmented_goals = _no_goals(self.task.goal_dim)

        # B_ag is drawn with replacement and a resting object repeats its position for many steps, so B_ag u B_aug
        # holds exact duplicates; ranking distinct goals keeps one goal from filling several exploration slots.
        candidates = np.unique(np.concatenate([self.selected_goals, self.augmented_goals]), axis=0)
        self.exploration_goals = top_exploration_goals(
            candidates,
            self.desired_model.density(candidates),
            config.exploration_goals,
            config.ranking,
            peak_density=self.desired_model.peak_density,
        )
        self.version += 1
        self.episodes_since_fit = 0

    def _enough_goals(self) -> bool:
        return all(
            len(buffer) >= min(self.min_goals_to_fit, buffer.capacity)
            for buffer in (self.achieved_goal_buffer, self.desired_goal_buffer)
        )

    def _subsample_achieved_goals(self, achieved_goal: np.ndarray) -> np.ndarray:
        # Not all T + 1 = 51 achieved goals of an episode: the 1000-goal buffer would then hold only the last ~20
        # episodes (one refit interval), and most of it would be near-copies, since consecutive achieved goals are
        # strongly correlated (an untouched block repeats its position 51 times). Evenly spaced steps from the
        # first to the final achieved goal keep the episode's path and where it ended, and let the buffer span the
        # last ~100 episodes. (The first author's code stores every step, in a 1e6-goal buffer.)
        steps = len(achieved_goal)
        if steps <= self.achieved_goals_per_episode:
            return achieved_goal
        rows = np.round(np.linspace(0, steps - 1, self.achieved_goals_per_episode)).astype(int)
        return achieved_goal[rows]


class NoCurriculum:
    """Strategies `her` and `cher`: the task's own goals, nothing for the learner (CHER acts on replay batches only).

    It only reports the latest test success.
    """

    def __init__(self, task: TaskSpec, strategy: Strategy = Strategy.HER) -> None:
        self.task = task
        self.strategy = strategy
        self.test_success = 0.0

    def observe_episode(self, episode: Episode) -> None:
        """HER needs nothing from the curriculum, so an episode changes nothing here."""

    def observe_policy(self, policy: Policy) -> None:
        """Nothing to value."""

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        """HER has no epsilon: p_s is only reported, as the latest result's rate."""
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"a test result needs an integer number of episodes >= 1, got {episodes!r}")
        self.test_success = _check_success_rate(success_rate)

    def state(self) -> CurriculumState:
        return CurriculumState(version=0, epsilon=0.0, test_success=self.test_success)

    def state_dict(self) -> dict[str, Any]:
        return {"strategy": self.strategy.value, "test_success": self.test_success}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_strategy(state, self.strategy)
        self.test_success = _check_success_rate(float(state["test_success"]))


def make_goal_strategy(config: RunConfig) -> GoalStrategy:
    """The strategy `config.curriculum.strategy` names, for `config.task`, seeded with `config.seed`."""
    match strategy_parts(config.curriculum.strategy).curriculum:
        case CurriculumSide.DENSITY:
            return DensityCurriculum(config.curriculum, config.task, config.alpha, config.seed)
        case CurriculumSide.NONE:
            return NoCurriculum(config.task, config.curriculum.strategy)
        case CurriculumSide.RAREST_GOALS:
            return RarestGoalCurriculum(config)
        case CurriculumSide.TASK_MATCHING:
            return MatchingCurriculum(config)
        case CurriculumSide.TRAJECTORY_RARITY:
            return TrajectoryRarityCurriculum(config)
