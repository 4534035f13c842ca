"""Goal-conditioned Fetch tasks: one factory for gymnasium-robotics' tasks and the paper's variants."""

from dcrl.envs.factory import (
    TASKS,
    RewardFunction,
    TaskSpec,
    make_env,
    make_reward_function,
    register_task,
    task_spec,
)

__all__ = ["TASKS", "RewardFunction", "TaskSpec", "make_env", "make_reward_function", "register_task", "task_spec"]

# The paper's tasks register with gymnasium on import, so `import dcrl.envs` is enough for gymnasium.make.
from dcrl.envs import paper  # noqa: E402, F401
