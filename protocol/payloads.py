"""The curriculum message's payload: one of a closed set of types, one for each strategy's goals or model.

`PAYLOAD_TYPES` declares each type's fields once, in wire order: `encode_payload` writes them from there and
`decode_payload` demands exactly them, then checks each against the task (goal dimension, goal box, episode
length) and `Limits.max_goals`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dcrl.core.data import CurriculumPayload, DensityGoals, GoalCandidates, MatchedTasks, TrajectoryDensity
from dcrl.core.envs.tasks import TaskSpec

from .fields import (
    FieldEncoder,
    as_float,
    check_goal_box,
    check_range,
    decode_array,
    encode_array,
    encode_fields,
    read_number,
)
from .messages import InvalidValueError, Limits, MalformedMessageError, OutOfRangeError, TooLargeError

PAYLOAD_TYPES: dict[str, tuple[type, dict[str, FieldEncoder]]] = {
    "none": (type(None), {}),
    "density_goals": (DensityGoals, {"exploration_goals": encode_array, "augmentation_goals": encode_array}),
    "goal_candidates": (
        GoalCandidates,
        {"goals": encode_array, "log_density": encode_array, "cutoff": as_float, "desired_goal_weight": as_float},
    ),
    "matched_tasks": (
        MatchedTasks,
        {"object_starts": encode_array, "desired_goals": encode_array, "goals": encode_array},
    ),
    "trajectory_density": (
        TrajectoryDensity,
        {
            "weights": encode_array,
            "log_offsets": encode_array,
            "means": encode_array,
            "precisions_cholesky": encode_array,
        },
    ),
}
"""The closed set of curriculum payloads: `type` names one, and its map holds exactly its type's fields besides, in
this order."""


def encode_payload(payload: CurriculumPayload, where: str) -> dict[str, Any]:
    """`payload` as the map of its type; `where` names it in an error message."""
    for type_name, (payload_type, fields) in PAYLOAD_TYPES.items():
        if isinstance(payload, payload_type):
            return {"type": type_name, **encode_fields(payload, fields, where)}
    raise InvalidValueError(f"{where} of type {type(payload).__name__}; allowed: {', '.join(PAYLOAD_TYPES)}")


def decode_payload(value: Any, task: TaskSpec, limits: Limits) -> CurriculumPayload:
    """The payload of a curriculum message for `task`: at most `limits.max_goals` goals per array, each inside the
    task's goal box, and a trajectory density over the task's whole episodes."""
    where = "curriculum.payload"
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map with a 'type', got {type(value).__name__}")
    kind = value.get("type")
    if not isinstance(kind, str) or kind not in PAYLOAD_TYPES:
        shown = repr(kind)[:80]
        raise InvalidValueError(f"{where}.type = {shown}; allowed: {', '.join(PAYLOAD_TYPES)}")
    expected = {"type", *PAYLOAD_TYPES[kind][1]}
    if set(value) != expected:
        raise MalformedMessageError(
            f"{where} of type {kind!r} has the fields {sorted(map(str, value))}; allowed: exactly {sorted(expected)}"
        )
    where = f"{where}[{kind}]"

    def goals(name: str, rows: int | None = None) -> np.ndarray:
        array = decode_array(value[name], f"{where}.{name}", (rows, task.goal_dim), limits)
        if array.shape[0] > limits.max_goals:
            raise TooLargeError(f"{where}.{name} has {array.shape[0]} goals; allowed: at most {limits.max_goals}")
        check_goal_box(f"{where}.{name}", array, task)
        return array

    match kind:
        case "none":
            return None
        case "density_goals":
            return DensityGoals(
                exploration_goals=goals("exploration_goals"), augmentation_goals=goals("augmentation_goals")
            )
        case "goal_candidates":
            candidates = goals("goals")
            log_density = decode_array(value["log_density"], f"{where}.log_density", (candidates.shape[0],), limits)
            return GoalCandidates(
                goals=candidates,
                log_density=log_density,
                cutoff=read_number(value, where, "cutoff", -math.inf, 0.0),
                desired_goal_weight=read_number(value, where, "desired_goal_weight", 0.0, 1.0),
            )
        case "matched_tasks":
            starts = goals("object_starts")
            rows = starts.shape[0]
            return MatchedTasks(
                object_starts=starts, desired_goals=goals("desired_goals", rows), goals=goals("goals", rows)
            )
        case _:  # "trajectory_density"
            dim = (task.max_episode_steps + 1) * task.goal_dim
            weights = decode_array(value["weights"], f"{where}.weights", (None,), limits)
            components = weights.shape[0]
            check_range(f"{where}.weights", weights, 0.0, 1.0)
            if components and abs(float(weights.sum()) - 1.0) > 1e-3:
                raise OutOfRangeError(f"{where}.weights sum to {float(weights.sum())}; allowed: 1 (a mixture)")
            return TrajectoryDensity(
                weights=weights,
                log_offsets=decode_array(value["log_offsets"], f"{where}.log_offsets", (components,), limits),
                means=decode_array(value["means"], f"{where}.means", (components, dim), limits),
                precisions_cholesky=decode_array(
                    value["precisions_cholesky"], f"{where}.precisions_cholesky", (components, dim, dim), limits
                ),
            )
