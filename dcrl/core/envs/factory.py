"""Build any known Fetch task by id, and its batched reward.

A task is described by a `TaskSpec` in `dcrl.core.envs.tasks` (plain data that travels in configs and messages) and
built here. gymnasium, gymnasium-robotics and MuJoCo are imported on the first env built, not with this module:
`dcrl.core.envs` is imported by the protocol and the configs, which need a task's spec and not its simulator.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from dcrl.core.envs.tasks import task_spec

if TYPE_CHECKING:
    import gymnasium as gym

RewardFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(achieved_goal[B, G], desired_goal[B, G]) -> reward[B]: the task's own sparse reward, batched."""


def _register_with_gymnasium() -> None:
    # Importing gymnasium_robotics registers its Fetch ids, importing dcrl.core.envs.paper the paper's; a module runs
    # once, so every later call costs a dictionary lookup.
    with contextlib.redirect_stderr(io.StringIO()):  # gymnasium_robotics prints a notice about Adroit envs on import
        import gymnasium_robotics  # noqa: F401
    import dcrl.core.envs.paper  # noqa: F401


def make_env(
    env_id: str, render_mode: str | None = None, width: int | None = None, height: int | None = None
) -> gym.Env:
    """A fresh gymnasium env of a known task, wrapped as gymnasium.make wraps it (time limit included)."""
    import gymnasium as gym

    spec = task_spec(env_id)
    _register_with_gymnasium()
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


def place_task(env: gym.Env, object_start: np.ndarray, desired_goal: np.ndarray) -> dict[str, np.ndarray]:
    """Right after a reset, play another task: the object at `object_start` (x, y; z stays the table's) with goal
    `desired_goal`. Returns the observation of the placed task. HGG plays the tasks its curriculum matched this way.

    The object's orientation and the gripper stay as the reset left them, as in the authors' code, which draws the
    task's start and goal itself and places them the same way.
    """
    fetch = env.unwrapped
    if not getattr(fetch, "has_object", False):
        raise ValueError(f"{env.spec.id if env.spec else 'this env'} has no object to place: HGG needs an object task")
    utils, model, data = fetch._utils, fetch.model, fetch.data  # type: ignore[attr-defined]
    qpos = utils.get_joint_qpos(model, data, "object0:joint").copy()
    qpos[:2] = object_start[:2]
    utils.set_joint_qpos(model, data, "object0:joint", qpos)
    fetch.goal = np.asarray(desired_goal, dtype=np.float64).copy()  # type: ignore[attr-defined]
    fetch._mujoco.mj_forward(model, data)  # type: ignore[attr-defined]
    return fetch._get_obs()  # type: ignore[attr-defined]
