"""msgpack encoders and validating decoders for every message of the wire contract (see protocol/README.md).

Every message is one msgpack map: `schema_version`, `kind`, then the kind's fields, nothing else. Arrays are maps
{dtype: "<f4", shape: [..], data: <bin>}. Decoders trust nothing: they check the size before parsing, then the
version, the kind, the exact field set, every type, dtype, shape (against the task's `TaskSpec` or the receiving
network's weight template), finiteness and range, and raise a `ProtocolError` subclass on the first violation.

`MESSAGE_FIELDS` declares each message's fields once, in wire order: the encoders write them from there and the
decoders demand exactly them, then check each value. The envelope, the array map and the readers of single fields
are in `protocol/fields.py`, the curriculum's payloads in `protocol/payloads.py`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import numpy as np

from dcrl.core.data import CurriculumState, Episode, NormalizerStats, PolicySnapshot, TestResult
from dcrl.core.envs.tasks import TaskSpec

from .fields import (
    FieldEncoder,
    as_bool,
    as_float,
    as_int,
    as_is,
    check_goal_box,
    check_range,
    check_shape,
    decode_array,
    decode_mapping,
    decode_scalar_map,
    decode_text,
    encode_array,
    encode_fields,
    open_message,
    pack,
    read_array,
    read_boolean,
    read_integer,
    read_name,
    read_number,
)
from .messages import (
    DEFAULT_LIMITS,
    Credits,
    InvalidArrayError,
    InvalidValueError,
    Limits,
    MalformedMessageError,
    MessageKind,
    Metrics,
    OutOfRangeError,
    Status,
    Stop,
    WeightMismatchError,
    WeightTemplate,
)
from .payloads import decode_payload, encode_payload

# ------------------------------------------------------------------------------------------ the messages' fields


def _floats(values: Mapping[str, float], where: str) -> dict[str, float]:
    return {name: float(value) for name, value in values.items()}


def _actor_map(counts: Mapping[int, int], where: str) -> dict[str, int]:
    return {str(actor_id): int(count) for actor_id, count in counts.items()}


def _weights(weights: Mapping[str, np.ndarray], where: str) -> dict[str, Any]:
    return {name: encode_array(array, f"{where}[{name!r}]") for name, array in weights.items()}


def _stats(stats: NormalizerStats, where: str) -> dict[str, Any]:
    return {"mean": encode_array(stats.mean, f"{where}.mean"), "std": encode_array(stats.std, f"{where}.std")}


MESSAGE_FIELDS: dict[MessageKind, dict[str, FieldEncoder]] = {
    MessageKind.EPISODE: {
        "observation": encode_array,
        "achieved_goal": encode_array,
        "action": encode_array,
        "goal": encode_array,
        "desired_goal": encode_array,
        "success": as_bool,
        "exploration": as_bool,
        "policy_version": as_int,
        "policy_incarnation": as_int,
        "actor_id": as_int,
        "sequence": as_int,
    },
    MessageKind.POLICY: {
        "version": as_int,
        "incarnation": as_int,
        "actor_weights": _weights,
        "critic_weights": _weights,
        "observation_stats": _stats,
        "goal_stats": _stats,
    },
    MessageKind.CURRICULUM: {
        "version": as_int,
        "epsilon": as_float,
        "test_success": as_float,
        "payload": encode_payload,
    },
    MessageKind.TEST_RESULT: {
        "env_steps": as_int,
        "success_rate": as_float,
        "episodes": as_int,
        "policy_version": as_int,
    },
    MessageKind.STATUS: {"service": as_is, "instance": as_is, "wall_time": as_float, "counters": _floats},
    MessageKind.METRICS: {"service": as_is, "instance": as_is, "env_steps": as_int, "values": _floats},
    MessageKind.STOP: {"reason": as_is},
    MessageKind.CREDITS: {"learner_incarnation": as_int, "received": _actor_map, "pending": _actor_map},
}
"""Each message's fields besides the envelope, in wire order, with how each is written: each a field of the same
name of the message's type (`Episode`, `PolicySnapshot`, ...); the decoder of the kind accepts exactly these."""

_EPISODE_ARRAY_RANKS = {"observation": 2, "achieved_goal": 2, "action": 2, "goal": 1, "desired_goal": 1}
_EPISODE_COUNTS = ("policy_version", "policy_incarnation", "actor_id", "sequence")
_STATS_FIELDS = frozenset({"mean", "std"})


# ----------------------------------------------------------------------------------------------------- encoders


def _encode(kind: MessageKind, message: Any) -> bytes:
    return pack(kind, encode_fields(message, MESSAGE_FIELDS[kind], kind.value))


encode_episode: Callable[[Episode], bytes] = partial(_encode, MessageKind.EPISODE)
encode_policy: Callable[[PolicySnapshot], bytes] = partial(_encode, MessageKind.POLICY)
encode_curriculum: Callable[[CurriculumState], bytes] = partial(_encode, MessageKind.CURRICULUM)
encode_test_result: Callable[[TestResult], bytes] = partial(_encode, MessageKind.TEST_RESULT)
encode_status: Callable[[Status], bytes] = partial(_encode, MessageKind.STATUS)
encode_metrics: Callable[[Metrics], bytes] = partial(_encode, MessageKind.METRICS)
encode_stop: Callable[[Stop], bytes] = partial(_encode, MessageKind.STOP)
encode_credits: Callable[[Credits], bytes] = partial(_encode, MessageKind.CREDITS)
"""One encoder per message kind: the kind's envelope, then the message's `MESSAGE_FIELDS` in wire order."""


# ----------------------------------------------------------------------------------------------------- decoders


def _open(payload: bytes, kind: MessageKind, limits: Limits) -> dict[str, Any]:
    return open_message(payload, kind, MESSAGE_FIELDS[kind].keys(), limits)


def decode_episode(payload: bytes, task: TaskSpec, limits: Limits = DEFAULT_LIMITS) -> Episode:
    """An Episode of `task`: 1 to max_episode_steps steps, float32 arrays of the task's dims, actions in [-1, 1],
    goals inside the task's goal box."""
    fields = _open(payload, MessageKind.EPISODE, limits)
    # Arrays first with their rank only: the Episode type checks how their shapes agree, `_check_episode_fits`
    # whether they are the task's, each once.
    values: dict[str, Any] = {
        name: read_array(fields, name, (None,) * rank, limits) for name, rank in _EPISODE_ARRAY_RANKS.items()
    }
    values |= {name: read_boolean(fields, "episode", name) for name in ("success", "exploration")}
    values |= {name: read_integer(fields, "episode", name, minimum=0) for name in _EPISODE_COUNTS}
    try:
        episode = Episode(**values)
    except ValueError as error:
        # The arrays are finite float32 of the right ranks already: what the type can still refuse is their shapes.
        raise InvalidArrayError(str(error)) from None
    _check_episode_fits(episode, task)
    check_range("episode.action", episode.action, -1.0, 1.0)
    for name in ("achieved_goal", "goal", "desired_goal"):
        check_goal_box(f"episode.{name}", getattr(episode, name), task)
    return episode


def _check_episode_fits(episode: Episode, task: TaskSpec) -> None:
    """The one check of an episode against a task's dimensions and time limit (the rest holds for any Episode)."""
    steps = episode.length
    check_shape("episode.action", episode.action.shape, (None, task.action_dim))
    if steps > task.max_episode_steps:  # an Episode has at least one step
        raise InvalidArrayError(
            f"episode.action has {steps} rows (steps); {task.env_id} allows 1 to {task.max_episode_steps}"
        )
    check_shape("episode.observation", episode.observation.shape, (steps + 1, task.observation_dim))
    check_shape("episode.achieved_goal", episode.achieved_goal.shape, (steps + 1, task.goal_dim))


def decode_policy(
    payload: bytes,
    task: TaskSpec,
    template: WeightTemplate,
    critic_template: WeightTemplate | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> PolicySnapshot:
    """A PolicySnapshot whose weights have exactly the names and shapes of `template` (the receiving actor network's
    state_dict), so a weight of the wrong architecture never reaches a policy; its critic weights fit
    `critic_template` when the receiver values goals, and are empty when it does not (None)."""
    fields = _open(payload, MessageKind.POLICY, limits)
    version = read_integer(fields, "policy", "version", minimum=0)
    incarnation = read_integer(fields, "policy", "incarnation", minimum=0)
    # The statistics before the weights: their sizes are the task's observation and goal dimensions, so a snapshot
    # of another task is refused as such rather than as weights of another architecture.
    observation_stats = _decode_stats(
        fields["observation_stats"], "policy.observation_stats", task.observation_dim, task, limits
    )
    goal_stats = _decode_stats(fields["goal_stats"], "policy.goal_stats", task.goal_dim, task, limits)
    return PolicySnapshot(
        version=version,
        incarnation=incarnation,
        actor_weights=_decode_weights(fields["actor_weights"], "policy.actor_weights", template, limits),
        critic_weights=_decode_weights(
            fields["critic_weights"], "policy.critic_weights", critic_template or {}, limits
        ),
        observation_stats=observation_stats,
        goal_stats=goal_stats,
    )


def _decode_weights(value: Any, where: str, template: WeightTemplate, limits: Limits) -> dict[str, np.ndarray]:
    weights = decode_mapping(value, where, limits.max_weight_tensors)
    missing = sorted(set(template) - set(weights))
    unexpected = sorted(set(weights) - set(template))
    if missing or unexpected:
        raise WeightMismatchError(
            f"{where} do not fit the receiving network: missing {missing}, unexpected {unexpected}; the learner and "
            "its receivers must build the networks with the same hidden_size and hidden_layers, and run the same "
            "strategy (only strategies that value goals send the critic)"
        )
    decoded: dict[str, np.ndarray] = {}
    for name, expected_shape in template.items():
        array = decode_array(weights[name], f"{where}[{name!r}]", None, limits)
        if array.shape != tuple(expected_shape):
            raise WeightMismatchError(
                f"{where}[{name!r}] has shape {array.shape}; the receiving network needs {tuple(expected_shape)} "
                "(same hidden_size and hidden_layers on learner and actors)"
            )
        decoded[name] = array
    return decoded


def _decode_stats(value: Any, where: str, dim: int, task: TaskSpec, limits: Limits) -> NormalizerStats:
    """Statistics of `dim` values, the size of `task`'s observations or goals; NormalizerStats refuses a std <= 0."""
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map {{mean, std}}, got {type(value).__name__}")
    if set(value) != _STATS_FIELDS:
        raise MalformedMessageError(f"{where} has the fields {sorted(map(str, value))}; allowed: exactly mean, std")
    arrays = {field: decode_array(value[field], f"{where}.{field}", (None,), limits) for field in ("mean", "std")}
    for field, array in arrays.items():
        if array.shape != (dim,):
            raise InvalidArrayError(
                f"{where}.{field} has shape {array.shape}; {task.env_id} needs ({dim},): the snapshot comes from "
                "another task"
            )
    try:
        return NormalizerStats(**arrays)
    except ValueError as error:
        # Finite float32 arrays of one shape already: what the type can still refuse is a std <= 0.
        raise OutOfRangeError(f"{where}: {error}") from None


def decode_curriculum(payload: bytes, task: TaskSpec, limits: Limits = DEFAULT_LIMITS) -> CurriculumState:
    """A CurriculumState: epsilon and test_success in [0, 1], and one payload of the closed set
    `payloads.PAYLOAD_TYPES` with exactly its fields: at most `limits.max_goals` goals per array, every goal inside
    the task's goal box, and a trajectory density over the task's whole episodes."""
    fields = _open(payload, MessageKind.CURRICULUM, limits)
    return CurriculumState(
        version=read_integer(fields, "curriculum", "version", minimum=0),
        epsilon=read_number(fields, "curriculum", "epsilon", 0.0, 1.0),
        test_success=read_number(fields, "curriculum", "test_success", 0.0, 1.0),
        payload=decode_payload(fields["payload"], task, limits),
    )


def decode_test_result(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> TestResult:
    fields = _open(payload, MessageKind.TEST_RESULT, limits)
    return TestResult(
        env_steps=read_integer(fields, "test_result", "env_steps", minimum=0),
        success_rate=read_number(fields, "test_result", "success_rate", 0.0, 1.0),
        episodes=read_integer(fields, "test_result", "episodes", minimum=1),
        policy_version=read_integer(fields, "test_result", "policy_version", minimum=0),
    )


def decode_status(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Status:
    fields = _open(payload, MessageKind.STATUS, limits)
    return Status(
        service=read_name(fields, "status", "service"),
        instance=read_name(fields, "status", "instance"),
        wall_time=read_number(fields, "status", "wall_time", 0.0, math.inf),
        counters=decode_scalar_map(fields["counters"], "status.counters", limits),
    )


def decode_metrics(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Metrics:
    fields = _open(payload, MessageKind.METRICS, limits)
    return Metrics(
        service=read_name(fields, "metrics", "service"),
        instance=read_name(fields, "metrics", "instance"),
        env_steps=read_integer(fields, "metrics", "env_steps", minimum=0),
        values=decode_scalar_map(fields["values"], "metrics.values", limits),
    )


def decode_stop(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Stop:
    fields = _open(payload, MessageKind.STOP, limits)
    return Stop(reason=decode_text(fields["reason"], "stop.reason", limits))


def decode_credits(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Credits:
    fields = _open(payload, MessageKind.CREDITS, limits)
    return Credits(
        learner_incarnation=read_integer(fields, "credits", "learner_incarnation", minimum=0),
        received=_actor_counts(fields["received"], "credits.received", limits),
        pending=_actor_counts(fields["pending"], "credits.pending", limits),
    )


def _actor_counts(value: Any, where: str, limits: Limits) -> dict[int, int]:
    entries = decode_mapping(value, where, limits.max_actors)
    counts: dict[int, int] = {}
    for actor in entries:
        if not (actor.isascii() and actor.isdigit() and len(actor) <= 18):
            raise InvalidValueError(f"{where} has the key {actor[:80]!r}; allowed: an actor id, 0 to 2^62")
        counts[int(actor)] = read_integer(entries, where, actor, minimum=0)
    return counts
