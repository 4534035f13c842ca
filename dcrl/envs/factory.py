"""Build any supported Fetch task by id, with its goal-space description and batched reward.

A task is described by a `TaskSpec` (plain data that travels in configs and messages) and built by `make_env`.
The paper's own variants register themselves in `TASKS` under the `dcrl/` namespace (see `dcrl.envs.paper`), so
every id that `TASKS` knows works the same way in the factory, the actors and `dcrl train --env`.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from dcrl.errors import ConfigError

RewardFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(achieved_goal[B, G], desired_goal[B, G]) -> reward[B]: the task's own sparse reward, batched."""


@dataclass(frozen=True)
class TaskSpec:
    """What the algorithm needs to know about a task, without building it."""

    env_id: str
    observation_dim: int
    goal_dim: int
    action_dim: int
    max_episode_steps: int
    distance_threshold: float
    """delta of Eq. 1: a goal is reached when the achieved goal is within this distance (metres)."""
    table_top: bool
    """Goals lie on the table plane: goal augmentation then adds no z offset."""
    default_alpha: float
    """The paper's explore ratio for this task (0.2 for FetchSlide, 0.5 otherwise)."""
    goal_low: tuple[float, ...]
    goal_high: tuple[float, ...]
    """A box that holds every goal the task can produce or the robot can reach; used to validate messages."""
    source: str
    description: str


# The Fetch workspace: the robot base sits near x = 0.4 and the table top at z ~ 0.42; anything achieved or
# desired lies well inside this box, including objects knocked off the table onto the floor (z = 0).
FETCH_GOAL_LOW = (-1.0, -1.0, -1.0)
FETCH_GOAL_HIGH = (3.5, 2.5, 2.5)


def _gymnasium_robotics_task(env_id: str, obs_dim: int, table_top: bool, alpha: float, text: str) -> TaskSpec:
    return TaskSpec(
        env_id=env_id,
        observation_dim=obs_dim,
        goal_dim=3,
        action_dim=4,
        max_episode_steps=50,
        distance_threshold=0.05,
        table_top=table_top,
        default_alpha=alpha,
        goal_low=FETCH_GOAL_LOW,
        goal_high=FETCH_GOAL_HIGH,
        source="gymnasium-robotics",
        description=text,
    )


TASKS: dict[str, TaskSpec] = {
    spec.env_id: spec
    for spec in (
        _gymnasium_robotics_task("FetchReach-v4", 10, False, 0.5, "move the gripper to a goal in the air"),
        _gymnasium_robotics_task("FetchPush-v4", 25, True, 0.5, "push a block to a goal on the table"),
        _gymnasium_robotics_task("FetchSlide-v4", 25, True, 0.2, "slide a puck to a goal beyond the arm's reach"),
        _gymnasium_robotics_task(
            "FetchPickAndPlace-v4", 25, False, 0.5, "pick a block up and place it at a goal, half of them in the air"
        ),
    )
}


def register_task(spec: TaskSpec) -> None:
    """Make a task known to the factory; the paper's variants call this when `dcrl.envs.paper` is imported."""
    TASKS[spec.env_id] = spec


def _ensure_registered() -> None:
    # Importing registers gymnasium-robotics' and the paper's ids with gymnasium; both are idempotent.
    with contextlib.redirect_stderr(io.StringIO()):  # it prints a notice about Adroit envs on import
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    try:
        import dcrl.envs.paper  # noqa: F401  (registers the dcrl/ tasks)
    except ModuleNotFoundError as error:
        if error.name != "dcrl.envs.paper":
            raise


def task_spec(env_id: str) -> TaskSpec:
    """The spec of a known task; an unknown id is refused with the list of known ones."""
    _ensure_registered()
    if env_id not in TASKS:
        raise ConfigError(f"unknown env id {env_id!r}; known tasks: {', '.join(sorted(TASKS))}")
    return TASKS[env_id]


def make_env(
    env_id: str, render_mode: str | None = None, width: int | None = None, height: int | None = None
) -> gym.Env:
    """A fresh gymnasium env of a known task, wrapped as gymnasium.make wraps it (time limit included)."""
    spec = task_spec(env_id)
    if render_mode is None:
        env = gym.make(spec.env_id)
    else:
        env = gym.make(spec.env_id, render_mode=render_mode, width=width or 480, height=height or 360)
    spaces = env.observation_space
    assert isinstance(spaces, gym.spaces.Dict), f"{env_id} is not a goal-conditioned (Dict observation) env"
    observation = int(np.prod(spaces["observation"].shape or ()))
    if observation != spec.observation_dim:
        raise RuntimeError(f"{env_id}: observation has {observation} dims, its TaskSpec says {spec.observation_dim}")
    return env


def make_reward_function(env_id: str) -> RewardFunction:
    """The task's own `compute_reward`, batched over goals, for relabeling whole batches in one call."""
    env = make_env(env_id)
    compute_reward = env.unwrapped.compute_reward  # type: ignore[attr-defined]

    def reward(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return np.asarray(compute_reward(achieved_goal, desired_goal, None), dtype=np.float32)

    return reward
