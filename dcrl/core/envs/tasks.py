"""Every task dcrl knows, as plain data: what the algorithm and the wire contract need to know about it.

A codec checks a message against the task's dimensions and goal box, a config checks an env id: neither needs the
simulator. This module imports neither gymnasium nor MuJoCo (an import contract holds it to that), so the protocol
and the configs load in a fraction of a second and a client in another process can use them without the envs.
`dcrl.core.envs.factory.make_env` builds the envs themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

from dcrl.core.errors import ConfigError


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
    has_object: bool = True
    """The achieved goal is an object's position (every Fetch task but Reach, whose achieved goal is the gripper)."""


# The Fetch workspace: the robot base sits near x = 0.4 and the table top at z ~ 0.42; anything achieved or
# desired lies well inside this box, including objects knocked off the table onto the floor (z = 0).
FETCH_GOAL_LOW = (-1.0, -1.0, -1.0)
FETCH_GOAL_HIGH = (3.5, 2.5, 2.5)

FETCH_MAX_EPISODE_STEPS = 50
FETCH_DISTANCE_THRESHOLD = 0.05
"""delta of Eq. 1 on every Fetch task, gymnasium-robotics' and the paper's: success within 0.05 m of the goal."""

PAPER_SOURCE = "dcrl (paper Section V.A)"
"""The `source` of the paper's own tasks, which `dcrl.core.envs.paper` builds."""


def _fetch_task(
    env_id: str, observation_dim: int, table_top: bool, alpha: float, source: str, description: str
) -> TaskSpec:
    # Every Fetch task moves the gripper by a 4-D action and scores the object's (or gripper's) 3-D position.
    return TaskSpec(
        env_id=env_id,
        observation_dim=observation_dim,
        goal_dim=3,
        action_dim=4,
        max_episode_steps=FETCH_MAX_EPISODE_STEPS,
        distance_threshold=FETCH_DISTANCE_THRESHOLD,
        table_top=table_top,
        default_alpha=alpha,
        goal_low=FETCH_GOAL_LOW,
        goal_high=FETCH_GOAL_HIGH,
        source=source,
        description=description,
        # A Fetch observation holds 10 numbers of the gripper, plus 15 of the object when there is one.
        has_object=observation_dim > 10,
    )


_ROBOTICS = "gymnasium-robotics"

TASKS: dict[str, TaskSpec] = {
    spec.env_id: spec
    for spec in (
        _fetch_task("FetchReach-v4", 10, False, 0.5, _ROBOTICS, "move the gripper to a goal in the air"),
        _fetch_task("FetchPush-v4", 25, True, 0.5, _ROBOTICS, "push a block to a goal on the table"),
        _fetch_task("FetchSlide-v4", 25, True, 0.2, _ROBOTICS, "slide a puck to a goal beyond the arm's reach"),
        _fetch_task(
            "FetchPickAndPlace-v4",
            25,
            False,
            0.5,
            _ROBOTICS,
            "pick a block up and place it at a goal, half of them in the air",
        ),
        _fetch_task(
            "dcrl/FetchPushObstacle-v0",
            25,
            True,
            0.5,
            PAPER_SOURCE,
            "push a block through the 12 cm gap between two walls to a goal on the table's far side",
        ),
        _fetch_task(
            "dcrl/FetchPnPInAir-v0",
            25,
            False,
            0.5,
            PAPER_SOURCE,
            "pick a block up and hold it at a goal 0.20 to 0.45 m above the table",
        ),
        _fetch_task(
            "dcrl/FetchPnPObstacle-v0",
            25,
            False,
            0.5,
            PAPER_SOURCE,
            "carry a block over a wall across the table to a goal beyond it, half of them in the air",
        ),
        _fetch_task(
            "dcrl/FetchThrowBall-v0",
            25,
            True,
            0.5,
            PAPER_SOURCE,
            "throw a rubber ball held in the gripper to a goal on the table beyond the arm's reach",
        ),
    )
}
"""Every known task by id: gymnasium-robotics' Fetch tasks and the paper's (`dcrl/` ids, built by envs.paper)."""


def register_task(spec: TaskSpec) -> None:
    """Make another task known to configs, codecs and the factory; `make_env` needs its id registered with gymnasium."""
    TASKS[spec.env_id] = spec


def task_spec(env_id: str) -> TaskSpec:
    """The spec of a known task; an unknown id is refused with the list of known ones."""
    if env_id not in TASKS:
        raise ConfigError(f"unknown env id {env_id!r}; known tasks: {', '.join(sorted(TASKS))}")
    return TASKS[env_id]
