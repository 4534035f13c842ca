"""The curriculum side of the paper's baselines: MEGA and OMEGA, HGG, and MEP, each a `GoalStrategy`.

Each keeps what its method needs from the finished episodes and publishes it as its typed payload:
`RarestGoalCurriculum` (mega, omega) achieved goals with their density and the value cutoff, `MatchingCurriculum`
(hgg) tasks matched to hindsight goals, `TrajectoryRarityCurriculum` (mep) a mixture over trajectories. The actors
choose from the payload (dcrl/core/agent/goals.py), the learner samples with it (services/learner/learner.py).
docs/strategies.md says how each follows its authors' code and where it departs from it, and why.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from dcrl.core import seeding
from dcrl.core.agent.policy import Policy
from dcrl.core.checkpoint import array_to_tensor, arrays_to_tensors, tensor_to_array, tensors_to_arrays
from dcrl.core.config import RunConfig, Strategy
from dcrl.core.data import CurriculumState, Episode, GoalCandidates, MatchedTasks, TrajectoryDensity
from dcrl.core.envs import make_env

from .achieved_density import (
    CutoffController,
    ZScoredKernelDensity,
    desired_vs_achieved_kl,
    omega_alpha,
    pursued_goal_reached,
    q_cutoff_floor,
    subsample_rows,
)
from .buffers import GoalBuffer
from .hgg import TrajectoryPool, hgg_cost_matrix, match_goals, max_goal_distance, padding_copies, trajectory_values
from .success import TestSuccessWindow
from .trajectory_density import TrajectoryBuffer, fit_trajectory_mixture

log = logging.getLogger("dcrl.curriculum")

KL_SAMPLES = 1000
"""Desired goals OMEGA's KL(p_dg || p_ag) is estimated on (mrl's number)."""


def check_strategy(state: dict[str, Any], expected: Strategy) -> None:
    """Refuse a curriculum checkpoint of another strategy (every GoalStrategy's load_state_dict asks this first)."""
    if state.get("strategy") != expected.value:
        raise ValueError(
            f"curriculum checkpoint is of strategy {state.get('strategy')!r}, this run's is {expected.value!r}: "
            "resume a run with the strategy it was started with"
        )


class RarestGoalCurriculum:
    """MEGA and OMEGA: the achieved goals, their z-scored KDE, and the value cutoff the actors rank candidates by.

    Every achieved goal of every episode enters the buffer (as mrl stores every transition's). Every
    `refit_every_episodes` episodes the KDE is refitted on `kde_samples` of them, `published_candidates` are drawn
    with their log densities, and OMEGA's alpha = 1 / max(beta + KL(p_dg || p_ag), 1) is estimated on desired goals.
    The cutoff moves after every episode with the intrinsic success (the pursued goal reached at any step) and is
    published with the next refit.
    """

    def __init__(self, config: RunConfig) -> None:
        self.strategy = config.curriculum.strategy
        self.mix_desired_goal = self.strategy is Strategy.OMEGA
        self.task = config.task
        self.mega = config.mega
        self.refit_every_episodes = config.mega.refit_every_episodes
        self.rng = seeding.curriculum_rng(config.seed)
        self.achieved_goals = GoalBuffer(self.mega.achieved_buffer_size, self.task.goal_dim)
        self.desired_goals = GoalBuffer(config.curriculum.desired_buffer_size, self.task.goal_dim)
        self.density = ZScoredKernelDensity(self.mega.bandwidth, self.mega.kde_samples)
        self.cutoff = CutoffController(
            floor=q_cutoff_floor(config.ddpg.gamma, self.task.max_episode_steps),
            initial=self.mega.cutoff,
            window=self.mega.success_window,
        )
        self.test_success_window = TestSuccessWindow(config.curriculum.test_success_window)
        self.version = 0
        self.episodes_since_fit = 0
        self.alpha = 0.0  # mrl's alpha before its first estimate: OMEGA starts as MEGA
        self.candidates = np.zeros((0, self.task.goal_dim), np.float32)
        self.log_density = np.zeros(0, np.float32)

    def observe_episode(self, episode: Episode) -> None:
        self.achieved_goals.add(episode.achieved_goal)
        self.desired_goals.add(episode.desired_goal[None])
        self.cutoff.observe(pursued_goal_reached(episode.achieved_goal, episode.goal, self.task.distance_threshold))
        self.episodes_since_fit += 1
        if self.version == 0 or self.episodes_since_fit >= self.refit_every_episodes:
            self.refit()

    def observe_policy(self, policy: Policy) -> None:
        """The actors value the candidates themselves."""

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        self.test_success_window.add(success_rate, episodes)

    def refit(self) -> None:
        goals = self.achieved_goals.goals()
        self.density.fit(goals, self.rng)
        self.candidates = subsample_rows(goals, self.mega.published_candidates, self.rng).astype(np.float32)
        self.log_density = self.density.log_density(self.candidates).astype(np.float32)
        if self.mix_desired_goal:
            desired = subsample_rows(self.desired_goals.goals(), KL_SAMPLES, self.rng)
            self.alpha = omega_alpha(self.mega.omega_beta, desired_vs_achieved_kl(desired, self.density))
        self.version += 1
        self.episodes_since_fit = 0

    def state(self) -> CurriculumState:
        return CurriculumState(
            version=self.version,
            epsilon=1.0 - self.alpha if self.mix_desired_goal else 1.0,
            test_success=self.test_success_window.success_rate(),
            payload=GoalCandidates(self.candidates, self.log_density, self.cutoff.cutoff, self.alpha),
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "strategy": self.strategy.value,
            "achieved_goals": self.achieved_goals.state_dict(),
            "desired_goals": self.desired_goals.state_dict(),
            "cutoff": self.cutoff.state_dict(),
            "test_success_window": self.test_success_window.state_dict(),
            "rng": self.rng.bit_generator.state,
            "version": self.version,
            "episodes_since_fit": self.episodes_since_fit,
            "alpha": self.alpha,
            "candidates": array_to_tensor(self.candidates),
            "log_density": array_to_tensor(self.log_density),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_strategy(state, self.strategy)
        self.achieved_goals.load_state_dict(state["achieved_goals"])
        self.desired_goals.load_state_dict(state["desired_goals"])
        self.cutoff.load_state_dict(state["cutoff"])
        self.test_success_window.load_state_dict(state["test_success_window"])
        self.rng.bit_generator.state = state["rng"]
        self.version = int(state["version"])
        self.episodes_since_fit = int(state["episodes_since_fit"])
        self.alpha = float(state["alpha"])
        self.candidates = tensor_to_array(state["candidates"])
        self.log_density = tensor_to_array(state["log_density"])
        if len(self.achieved_goals):
            self.density.fit(self.achieved_goals.goals(), self.rng)  # the KDE is a pure function of the buffer


class MatchingCurriculum:
    """HGG: a pool of achieved-goal trajectories, matched every `tasks_per_match` episodes to as many fresh tasks.

    The tasks are drawn from this curriculum's own env (the task distribution the actors reset from): their object
    starts a_j and desired goals g*_j. The cost of pairing trajectory i with task j is
    min_t [||ag_it - g*_j|| - V_it (1 - gamma) D / L] + c ||ag_i0 - a_j|| with V the critic's value of ag_it from
    trajectory i's first state; the min-cost assignment gives each task the ag_it of its trajectory's best step.
    Actors then play the matched tasks (placing the object and the goal) and pursue the matched goals with noise.
    Until the pool and the critic exist there is nothing to match: the actors pursue the task goals.
    """

    def __init__(self, config: RunConfig) -> None:
        self.task = config.task
        self.hgg = config.hgg
        self.gamma = config.ddpg.gamma
        self.pool = TrajectoryPool(self.hgg.pool_size, self.hgg.min_movement)
        self.env = make_env(self.task.env_id)
        self.env.reset(seed=seeding.curriculum_env_seed(config.seed))
        starts, goals = self._draw_tasks(self.hgg.distance_resets)
        self.max_distance = max_goal_distance(starts, goals)  # D of the cost, from the task distribution
        self.policy: Policy | None = None
        self.test_success_window = TestSuccessWindow(config.curriculum.test_success_window)
        self.version = 0
        self.episodes_since_match = 0
        empty = np.zeros((0, self.task.goal_dim), np.float32)
        self.matched = MatchedTasks(empty, empty, empty)

    def _draw_tasks(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        starts, goals = [], []
        for _ in range(n):
            observation, _ = self.env.reset()
            starts.append(observation["achieved_goal"])
            goals.append(observation["desired_goal"])
        return np.asarray(starts, np.float32), np.asarray(goals, np.float32)

    def observe_episode(self, episode: Episode) -> None:
        self.pool.add_episode(episode)
        self.episodes_since_match += 1
        if self.episodes_since_match >= self.hgg.tasks_per_match or self.version == 0:
            self.match()

    def observe_policy(self, policy: Policy) -> None:
        if policy.has_value:
            self.policy = policy

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        self.test_success_window.add(success_rate, episodes)

    def match(self) -> None:
        """Match `tasks_per_match` fresh tasks to the pool (once the pool and the critic exist)."""
        if self.policy is None or len(self.pool) == 0:
            return
        achieved, initial = self.pool.trajectories()
        values = trajectory_values(self.policy.value, achieved, initial)
        starts, task_goals = self._draw_tasks(self.hgg.tasks_per_match)
        cost, best_step = hgg_cost_matrix(
            achieved,
            values,
            starts,
            task_goals,
            self.gamma,
            self.max_distance,
            self.hgg.distance_weight,
            self.hgg.value_scale,
        )
        goals, _ = match_goals(
            cost,
            best_step,
            achieved,
            copies=padding_copies(len(self.pool), self.hgg.pool_size),
            fallback_goals=task_goals,
        )
        self.matched = MatchedTasks(starts, task_goals, goals.astype(np.float32))
        self.version += 1
        self.episodes_since_match = 0

    def state(self) -> CurriculumState:
        return CurriculumState(
            version=self.version,
            epsilon=1.0 if len(self.matched.goals) else 0.0,
            test_success=self.test_success_window.success_rate(),
            payload=self.matched,
        )

    def state_dict(self) -> dict[str, Any]:
        # The critic is not saved: the curriculum receives the learner's next broadcast within seconds.
        return {
            "strategy": Strategy.HGG.value,
            "pool": self.pool.state_dict(),
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,  # type: ignore[attr-defined]
            "test_success_window": self.test_success_window.state_dict(),
            "version": self.version,
            "episodes_since_match": self.episodes_since_match,
            "matched": [
                array_to_tensor(a) for a in (self.matched.object_starts, self.matched.desired_goals, self.matched.goals)
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_strategy(state, Strategy.HGG)
        self.pool.load_state_dict(state["pool"])
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]  # type: ignore[attr-defined]
        self.test_success_window.load_state_dict(state["test_success_window"])
        self.version = int(state["version"])
        self.episodes_since_match = int(state["episodes_since_match"])
        self.matched = MatchedTasks(*(tensor_to_array(t) for t in state["matched"]))


class TrajectoryRarityCurriculum:
    """MEP: a Bayesian Gaussian mixture over the latest `trajectories` flattened achieved-goal trajectories, refitted
    every `refit_every_episodes` episodes and published for the learner's episode priorities.

    The authors fit it once per epoch on every episode of the replay; fitting here, on the latest trajectories,
    keeps the fit (seconds) off the learner's critical path and bounds its cost (docs/strategies.md).
    """

    def __init__(self, config: RunConfig) -> None:
        self.task = config.task
        self.mep = config.mep
        self.seed = config.seed
        self.buffer = TrajectoryBuffer(self.mep.trajectories, self.task.max_episode_steps + 1, self.task.goal_dim)
        self.test_success_window = TestSuccessWindow(config.curriculum.test_success_window)
        self.version = 0
        self.episodes_since_fit = 0
        self.density = _no_mixture(self.task)
        self.fit_failures = 0

    def observe_episode(self, episode: Episode) -> None:
        if len(episode.achieved_goal) != self.task.max_episode_steps + 1:
            return  # a truncated episode has no trajectory of the model's length
        self.buffer.add(episode.achieved_goal)
        self.episodes_since_fit += 1
        if self.episodes_since_fit >= self.mep.refit_every_episodes and len(self.buffer) >= self.mep.components:
            self.refit()

    def observe_policy(self, policy: Policy) -> None:
        """The mixture needs no value function."""

    def observe_test_success(self, success_rate: float, episodes: int) -> None:
        self.test_success_window.add(success_rate, episodes)

    def refit(self) -> None:
        try:
            params = fit_trajectory_mixture(self.buffer.features(), self.mep.components, seed=self.seed + self.version)
        except (ValueError, np.linalg.LinAlgError) as error:
            # Degenerate trajectories (every block left where it was) can leave a component without a proper
            # covariance; the authors' program stops there. Keep the last mixture and try again next time.
            self.fit_failures += 1
            self.episodes_since_fit = 0
            log.warning("MEP: the trajectory mixture could not be fitted (%s); keeping the previous one", error)
            return
        self.density = TrajectoryDensity(
            weights=params.weights.astype(np.float32),
            log_offsets=params.log_offsets.astype(np.float32),
            means=params.means.astype(np.float32),
            precisions_cholesky=params.precisions_cholesky.astype(np.float32),
        )
        self.version += 1
        self.episodes_since_fit = 0

    def state(self) -> CurriculumState:
        return CurriculumState(
            version=self.version,
            epsilon=0.0,
            test_success=self.test_success_window.success_rate(),
            payload=self.density,
        )

    def state_dict(self) -> dict[str, Any]:
        density = self.density
        return {
            "strategy": Strategy.MEP.value,
            "buffer": arrays_to_tensors(self.buffer.state_dict()),
            "test_success_window": self.test_success_window.state_dict(),
            "version": self.version,
            "episodes_since_fit": self.episodes_since_fit,
            "density": [
                array_to_tensor(a)
                for a in (density.weights, density.log_offsets, density.means, density.precisions_cholesky)
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_strategy(state, Strategy.MEP)
        self.buffer.load_state_dict(tensors_to_arrays(state["buffer"]))
        self.test_success_window.load_state_dict(state["test_success_window"])
        self.version = int(state["version"])
        self.episodes_since_fit = int(state["episodes_since_fit"])
        self.density = TrajectoryDensity(*(tensor_to_array(t) for t in state["density"]))


def _no_mixture(task: Any) -> TrajectoryDensity:
    dim = (task.max_episode_steps + 1) * task.goal_dim
    return TrajectoryDensity(
        np.zeros(0, np.float32),
        np.zeros(0, np.float32),
        np.zeros((0, dim), np.float32),
        np.zeros((0, dim, dim), np.float32),
    )
