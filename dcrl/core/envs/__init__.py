"""Goal-conditioned Fetch tasks: their specs, and one factory for gymnasium-robotics' tasks and the paper's variants.

Importing this package loads no simulator: the specs (`dcrl.core.envs.tasks`) are plain data, and gymnasium,
gymnasium-robotics and MuJoCo are imported by the first `make_env` (or `import dcrl.core.envs.paper`), which also
registers the paper's `dcrl/` ids with gymnasium.
"""

from dcrl.core.envs.factory import RewardFunction, make_env, make_reward_function, place_task
from dcrl.core.envs.tasks import TASKS, TaskSpec, register_task, task_spec

__all__ = [
    "TASKS",
    "RewardFunction",
    "TaskSpec",
    "make_env",
    "make_reward_function",
    "place_task",
    "register_task",
    "task_spec",
]
