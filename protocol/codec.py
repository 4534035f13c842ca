"""msgpack encoders and validating decoders for every message of the wire contract (see protocol/README.md).

Every message is one msgpack map: `schema_version`, `kind`, then the kind's fields, nothing else. Arrays are maps
{dtype: "<f4", shape: [..], data: <bin>}. Decoders trust nothing: they check the size before parsing, then the
version, the kind, the exact field set, every type, dtype, shape (against the task's `TaskSpec` or the receiving
network's weight template), finiteness and range, and raise a `ProtocolError` subclass on the first violation.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from dcrl.core.data import (
    CurriculumPayload,
    CurriculumState,
    DensityGoals,
    Episode,
    GoalCandidates,
    MatchedTasks,
    NormalizerStats,
    PolicySnapshot,
    TestResult,
    TrajectoryDensity,
)
from dcrl.core.envs.tasks import TaskSpec

from .messages import (
    DEFAULT_LIMITS,
    SCHEMA_VERSION,
    Credits,
    InvalidArrayError,
    InvalidValueError,
    Limits,
    MalformedMessageError,
    MessageKind,
    Metrics,
    MissingFieldError,
    NonFiniteValueError,
    OutOfRangeError,
    Status,
    Stop,
    TooLargeError,
    UnknownFieldError,
    UnsupportedVersionError,
    WeightMismatchError,
    WeightTemplate,
    WrongKindError,
)

WIRE_DTYPE = "<f4"
"""The only array dtype on the wire: little-endian IEEE 754 float32, whatever the sender's byte order."""
_FLOAT32_BYTES = 4

_ENVELOPE_FIELDS = ("schema_version", "kind")
_ARRAY_FIELDS = frozenset({"dtype", "shape", "data"})
_STATS_FIELDS = frozenset({"mean", "std"})

# Service and instance names become key chunks (`dcrl/<run>/status/<service>/<instance>`), so they obey the same
# rule as run names; counter and metric names may also hold "." and "/" ("loss/critic"), as TensorBoard tags do.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
VALUE_NAME_PATTERN = re.compile(r"[A-Za-z0-9_./-]{1,128}")

_EPISODE_FIELDS = (
    "observation",
    "achieved_goal",
    "action",
    "goal",
    "desired_goal",
    "success",
    "exploration",
    "policy_version",
    "policy_incarnation",
    "actor_id",
    "sequence",
)
_EPISODE_ARRAY_RANKS = {"observation": 2, "achieved_goal": 2, "action": 2, "goal": 1, "desired_goal": 1}
_POLICY_FIELDS = ("version", "incarnation", "actor_weights", "critic_weights", "observation_stats", "goal_stats")
_CURRICULUM_FIELDS = ("version", "epsilon", "test_success", "payload")
_PAYLOAD_FIELDS: dict[str, tuple[str, ...]] = {
    "none": (),
    "density_goals": ("exploration_goals", "augmentation_goals"),
    "goal_candidates": ("goals", "log_density", "cutoff", "desired_goal_weight"),
    "matched_tasks": ("object_starts", "desired_goals", "goals"),
    "trajectory_density": ("weights", "log_offsets", "means", "precisions_cholesky"),
}
"""The closed set of curriculum payloads: `type` names one, and its map holds exactly these fields besides."""
_TEST_RESULT_FIELDS = ("env_steps", "success_rate", "episodes", "policy_version")
_STATUS_FIELDS = ("service", "instance", "wall_time", "counters")
_METRICS_FIELDS = ("service", "instance", "env_steps", "values")
_STOP_FIELDS = ("reason",)
_CREDITS_FIELDS = ("learner_incarnation", "received", "pending")

Shape = tuple[int | None, ...]
"""An expected array shape; None marks a dimension whose size the decoder checks separately."""


# ----------------------------------------------------------------------------------------------------- encoders


def encode_episode(episode: Episode) -> bytes:
    return _pack(
        MessageKind.EPISODE,
        {
            "observation": _encode_array(episode.observation, "episode.observation"),
            "achieved_goal": _encode_array(episode.achieved_goal, "episode.achieved_goal"),
            "action": _encode_array(episode.action, "episode.action"),
            "goal": _encode_array(episode.goal, "episode.goal"),
            "desired_goal": _encode_array(episode.desired_goal, "episode.desired_goal"),
            "success": bool(episode.success),
            "exploration": bool(episode.exploration),
            "policy_version": int(episode.policy_version),
            "policy_incarnation": int(episode.policy_incarnation),
            "actor_id": int(episode.actor_id),
            "sequence": int(episode.sequence),
        },
    )


def encode_policy(snapshot: PolicySnapshot) -> bytes:
    return _pack(
        MessageKind.POLICY,
        {
            "version": int(snapshot.version),
            "incarnation": int(snapshot.incarnation),
            "actor_weights": _encode_weights(snapshot.actor_weights, "policy.actor_weights"),
            "critic_weights": _encode_weights(snapshot.critic_weights, "policy.critic_weights"),
            "observation_stats": _encode_stats(snapshot.observation_stats, "policy.observation_stats"),
            "goal_stats": _encode_stats(snapshot.goal_stats, "policy.goal_stats"),
        },
    )


def encode_curriculum(state: CurriculumState) -> bytes:
    return _pack(
        MessageKind.CURRICULUM,
        {
            "version": int(state.version),
            "epsilon": float(state.epsilon),
            "test_success": float(state.test_success),
            "payload": _encode_payload(state.payload),
        },
    )


def _encode_payload(payload: CurriculumPayload) -> dict[str, Any]:
    where = "curriculum.payload"
    match payload:
        case None:
            return {"type": "none"}
        case DensityGoals():
            return {
                "type": "density_goals",
                "exploration_goals": _encode_array(payload.exploration_goals, f"{where}.exploration_goals"),
                "augmentation_goals": _encode_array(payload.augmentation_goals, f"{where}.augmentation_goals"),
            }
        case GoalCandidates():
            return {
                "type": "goal_candidates",
                "goals": _encode_array(payload.goals, f"{where}.goals"),
                "log_density": _encode_array(payload.log_density, f"{where}.log_density"),
                "cutoff": float(payload.cutoff),
                "desired_goal_weight": float(payload.desired_goal_weight),
            }
        case MatchedTasks():
            return {
                "type": "matched_tasks",
                "object_starts": _encode_array(payload.object_starts, f"{where}.object_starts"),
                "desired_goals": _encode_array(payload.desired_goals, f"{where}.desired_goals"),
                "goals": _encode_array(payload.goals, f"{where}.goals"),
            }
        case TrajectoryDensity():
            return {
                "type": "trajectory_density",
                "weights": _encode_array(payload.weights, f"{where}.weights"),
                "log_offsets": _encode_array(payload.log_offsets, f"{where}.log_offsets"),
                "means": _encode_array(payload.means, f"{where}.means"),
                "precisions_cholesky": _encode_array(payload.precisions_cholesky, f"{where}.precisions_cholesky"),
            }
    raise InvalidValueError(f"{where} of type {type(payload).__name__}; allowed: {', '.join(_PAYLOAD_FIELDS)}")


def encode_test_result(result: TestResult) -> bytes:
    return _pack(
        MessageKind.TEST_RESULT,
        {
            "env_steps": int(result.env_steps),
            "success_rate": float(result.success_rate),
            "episodes": int(result.episodes),
            "policy_version": int(result.policy_version),
        },
    )


def encode_status(status: Status) -> bytes:
    return _pack(
        MessageKind.STATUS,
        {
            "service": status.service,
            "instance": status.instance,
            "wall_time": float(status.wall_time),
            "counters": {name: float(value) for name, value in status.counters.items()},
        },
    )


def encode_metrics(metrics: Metrics) -> bytes:
    return _pack(
        MessageKind.METRICS,
        {
            "service": metrics.service,
            "instance": metrics.instance,
            "env_steps": int(metrics.env_steps),
            "values": {name: float(value) for name, value in metrics.values.items()},
        },
    )


def encode_stop(stop: Stop) -> bytes:
    return _pack(MessageKind.STOP, {"reason": stop.reason})


def encode_credits(credits: Credits) -> bytes:
    return _pack(
        MessageKind.CREDITS,
        {
            "learner_incarnation": int(credits.learner_incarnation),
            "received": {str(actor_id): int(sequence) for actor_id, sequence in credits.received.items()},
            "pending": {str(actor_id): int(count) for actor_id, count in credits.pending.items()},
        },
    )


def _pack(kind: MessageKind, fields: dict[str, Any]) -> bytes:
    message = {"schema_version": SCHEMA_VERSION, "kind": kind.value, **fields}
    return msgpack.packb(message, use_bin_type=True)


def _encode_array(array: np.ndarray, where: str) -> dict[str, Any]:
    # Only float32 goes on the wire: a float64 array here is a bug at the sender, better caught before it is sent.
    if not isinstance(array, np.ndarray) or array.dtype.kind != "f" or array.dtype.itemsize != _FLOAT32_BYTES:
        found = array.dtype if isinstance(array, np.ndarray) else type(array).__name__
        raise InvalidArrayError(f"{where} must be a float32 numpy array to be sent, got {found}")
    little_endian = np.ascontiguousarray(array, dtype=WIRE_DTYPE)
    return {"dtype": WIRE_DTYPE, "shape": list(array.shape), "data": little_endian.tobytes()}


def _encode_weights(weights: Mapping[str, np.ndarray], where: str) -> dict[str, Any]:
    return {name: _encode_array(array, f"{where}[{name!r}]") for name, array in weights.items()}


def _encode_stats(stats: NormalizerStats, where: str) -> dict[str, Any]:
    return {"mean": _encode_array(stats.mean, f"{where}.mean"), "std": _encode_array(stats.std, f"{where}.std")}


# ----------------------------------------------------------------------------------------------------- decoders


def decode_episode(payload: bytes, task: TaskSpec, limits: Limits = DEFAULT_LIMITS) -> Episode:
    """An Episode of `task`: 1 to max_episode_steps steps, float32 arrays of the task's dims, actions in [-1, 1],
    goals inside the task's goal box."""
    fields = _open(payload, MessageKind.EPISODE, _EPISODE_FIELDS, limits)
    # Arrays first with their rank only: the Episode type checks how their shapes agree, `_check_episode_fits`
    # whether they are the task's, each once.
    arrays = {name: _array(fields, name, (None,) * rank, limits) for name, rank in _EPISODE_ARRAY_RANKS.items()}
    success = _boolean(fields, "episode", "success")
    exploration = _boolean(fields, "episode", "exploration")
    policy_version = _integer(fields, "episode", "policy_version", minimum=0)
    policy_incarnation = _integer(fields, "episode", "policy_incarnation", minimum=0)
    actor_id = _integer(fields, "episode", "actor_id", minimum=0)
    sequence = _integer(fields, "episode", "sequence", minimum=0)
    try:
        episode = Episode(
            **arrays,
            success=success,
            exploration=exploration,
            policy_version=policy_version,
            policy_incarnation=policy_incarnation,
            actor_id=actor_id,
            sequence=sequence,
        )
    except ValueError as error:
        # The arrays are finite float32 of the right ranks already: what the type can still refuse is their shapes.
        raise InvalidArrayError(str(error)) from None
    _check_episode_fits(episode, task)
    _check_range("episode.action", episode.action, -1.0, 1.0)
    for name in ("achieved_goal", "goal", "desired_goal"):
        _check_goal_box(f"episode.{name}", getattr(episode, name), task)
    return episode


def _check_episode_fits(episode: Episode, task: TaskSpec) -> None:
    """The one check of an episode against a task's dimensions and time limit (the rest holds for any Episode)."""
    steps = episode.length
    _check_shape("episode.action", episode.action.shape, (None, task.action_dim))
    if steps > task.max_episode_steps:  # an Episode has at least one step
        raise InvalidArrayError(
            f"episode.action has {steps} rows (steps); {task.env_id} allows 1 to {task.max_episode_steps}"
        )
    _check_shape("episode.observation", episode.observation.shape, (steps + 1, task.observation_dim))
    _check_shape("episode.achieved_goal", episode.achieved_goal.shape, (steps + 1, task.goal_dim))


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
    fields = _open(payload, MessageKind.POLICY, _POLICY_FIELDS, limits)
    version = _integer(fields, "policy", "version", minimum=0)
    incarnation = _integer(fields, "policy", "incarnation", minimum=0)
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
    weights = _mapping(value, where, limits.max_weight_tensors)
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
        array = _decode_array(weights[name], f"{where}[{name!r}]", None, limits)
        if array.shape != tuple(expected_shape):
            raise WeightMismatchError(
                f"{where}[{name!r}] has shape {array.shape}; the receiving network needs {tuple(expected_shape)} "
                "(same hidden_size and hidden_layers on learner and actors)"
            )
        decoded[name] = array
    return decoded


def decode_curriculum(payload: bytes, task: TaskSpec, limits: Limits = DEFAULT_LIMITS) -> CurriculumState:
    """A CurriculumState: epsilon and test_success in [0, 1], and one payload of the closed set `_PAYLOAD_FIELDS`
    with exactly its fields: at most `limits.max_goals` goals per array, every goal inside the task's goal box, and
    a trajectory density over the task's whole episodes."""
    fields = _open(payload, MessageKind.CURRICULUM, _CURRICULUM_FIELDS, limits)
    return CurriculumState(
        version=_integer(fields, "curriculum", "version", minimum=0),
        epsilon=_number(fields, "curriculum", "epsilon", 0.0, 1.0),
        test_success=_number(fields, "curriculum", "test_success", 0.0, 1.0),
        payload=_decode_payload(fields["payload"], task, limits),
    )


def _decode_payload(value: Any, task: TaskSpec, limits: Limits) -> CurriculumPayload:
    where = "curriculum.payload"
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map with a 'type', got {type(value).__name__}")
    kind = value.get("type")
    if not isinstance(kind, str) or kind not in _PAYLOAD_FIELDS:
        shown = repr(kind)[:80]
        raise InvalidValueError(f"{where}.type = {shown}; allowed: {', '.join(_PAYLOAD_FIELDS)}")
    expected = {"type", *_PAYLOAD_FIELDS[kind]}
    if set(value) != expected:
        raise MalformedMessageError(
            f"{where} of type {kind!r} has the fields {sorted(map(str, value))}; allowed: exactly {sorted(expected)}"
        )
    where = f"{where}[{kind}]"

    def goals(name: str, rows: int | None = None) -> np.ndarray:
        array = _decode_array(value[name], f"{where}.{name}", (rows, task.goal_dim), limits)
        if array.shape[0] > limits.max_goals:
            raise TooLargeError(f"{where}.{name} has {array.shape[0]} goals; allowed: at most {limits.max_goals}")
        _check_goal_box(f"{where}.{name}", array, task)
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
            log_density = _decode_array(value["log_density"], f"{where}.log_density", (candidates.shape[0],), limits)
            return GoalCandidates(
                goals=candidates,
                log_density=log_density,
                cutoff=_number(value, where, "cutoff", -math.inf, 0.0),
                desired_goal_weight=_number(value, where, "desired_goal_weight", 0.0, 1.0),
            )
        case "matched_tasks":
            starts = goals("object_starts")
            rows = starts.shape[0]
            return MatchedTasks(
                object_starts=starts, desired_goals=goals("desired_goals", rows), goals=goals("goals", rows)
            )
        case _:  # "trajectory_density"
            dim = (task.max_episode_steps + 1) * task.goal_dim
            weights = _decode_array(value["weights"], f"{where}.weights", (None,), limits)
            components = weights.shape[0]
            _check_range(f"{where}.weights", weights, 0.0, 1.0)
            if components and abs(float(weights.sum()) - 1.0) > 1e-3:
                raise OutOfRangeError(f"{where}.weights sum to {float(weights.sum())}; allowed: 1 (a mixture)")
            return TrajectoryDensity(
                weights=weights,
                log_offsets=_decode_array(value["log_offsets"], f"{where}.log_offsets", (components,), limits),
                means=_decode_array(value["means"], f"{where}.means", (components, dim), limits),
                precisions_cholesky=_decode_array(
                    value["precisions_cholesky"], f"{where}.precisions_cholesky", (components, dim, dim), limits
                ),
            )


def decode_test_result(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> TestResult:
    fields = _open(payload, MessageKind.TEST_RESULT, _TEST_RESULT_FIELDS, limits)
    return TestResult(
        env_steps=_integer(fields, "test_result", "env_steps", minimum=0),
        success_rate=_number(fields, "test_result", "success_rate", 0.0, 1.0),
        episodes=_integer(fields, "test_result", "episodes", minimum=1),
        policy_version=_integer(fields, "test_result", "policy_version", minimum=0),
    )


def decode_status(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Status:
    fields = _open(payload, MessageKind.STATUS, _STATUS_FIELDS, limits)
    return Status(
        service=_name(fields, "status", "service"),
        instance=_name(fields, "status", "instance"),
        wall_time=_number(fields, "status", "wall_time", 0.0, math.inf),
        counters=_scalar_map(fields["counters"], "status.counters", limits),
    )


def decode_metrics(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Metrics:
    fields = _open(payload, MessageKind.METRICS, _METRICS_FIELDS, limits)
    return Metrics(
        service=_name(fields, "metrics", "service"),
        instance=_name(fields, "metrics", "instance"),
        env_steps=_integer(fields, "metrics", "env_steps", minimum=0),
        values=_scalar_map(fields["values"], "metrics.values", limits),
    )


def decode_stop(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Stop:
    fields = _open(payload, MessageKind.STOP, _STOP_FIELDS, limits)
    return Stop(reason=_text(fields["reason"], "stop.reason", limits))


def decode_credits(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Credits:
    fields = _open(payload, MessageKind.CREDITS, _CREDITS_FIELDS, limits)
    return Credits(
        learner_incarnation=_integer(fields, "credits", "learner_incarnation", minimum=0),
        received=_actor_counts(fields["received"], "credits.received", limits),
        pending=_actor_counts(fields["pending"], "credits.pending", limits),
    )


def _actor_counts(value: Any, where: str, limits: Limits) -> dict[int, int]:
    entries = _mapping(value, where, limits.max_actors)
    counts: dict[int, int] = {}
    for actor in entries:
        if not (actor.isascii() and actor.isdigit() and len(actor) <= 18):
            raise InvalidValueError(f"{where} has the key {actor[:80]!r}; allowed: an actor id, 0 to 2^62")
        counts[int(actor)] = _integer(entries, where, actor, minimum=0)
    return counts


# ------------------------------------------------------------------------------------------- decoding helpers


def _open(payload: bytes, kind: MessageKind, field_names: tuple[str, ...], limits: Limits) -> dict[str, Any]:
    """Parse the payload and check its envelope and exact field set; the fields' values are checked by the caller."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MalformedMessageError(f"a {kind} payload must be bytes, got {type(payload).__name__}")
    size = len(payload) if not isinstance(payload, memoryview) else payload.nbytes
    if size > limits.max_payload_bytes:
        raise TooLargeError(f"{kind} payload of {size} bytes; allowed: at most {limits.max_payload_bytes} bytes")
    message = _unpack(payload, kind, limits)
    if not isinstance(message, dict):
        raise MalformedMessageError(f"a {kind} message must be a msgpack map, got {type(message).__name__}")
    non_text_keys = [key for key in message if not isinstance(key, str)]
    if non_text_keys:
        raise MalformedMessageError(f"{kind} message has a non-string field name {non_text_keys[0]!r}")

    if "schema_version" not in message:
        raise MissingFieldError(f"{kind} message lacks 'schema_version'; allowed: the integer {SCHEMA_VERSION}")
    version = message["schema_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise MalformedMessageError(
            f"{kind} message has schema_version {version!r}; allowed: the integer {SCHEMA_VERSION}"
        )
    if version != SCHEMA_VERSION:
        raise UnsupportedVersionError(
            f"{kind} message has schema_version {version}; this code speaks only version {SCHEMA_VERSION} "
            "(every service of a run must run the same dcrl protocol version)"
        )
    if "kind" not in message:
        raise MissingFieldError(f"message lacks 'kind'; allowed: {kind.value!r} on this key")
    found_kind = message["kind"]
    if found_kind != kind.value:
        known = ", ".join(repr(k.value) for k in MessageKind)
        raise WrongKindError(f"message of kind {found_kind!r} where {kind.value!r} is expected (known kinds: {known})")

    expected = set(_ENVELOPE_FIELDS) | set(field_names)
    missing = [name for name in (*_ENVELOPE_FIELDS, *field_names) if name not in message]
    if missing:
        raise MissingFieldError(f"{kind} message lacks {missing}; a {kind} has exactly {sorted(expected)}")
    unknown = sorted(set(message) - expected)
    if unknown:
        raise UnknownFieldError(
            f"{kind} message has unknown fields {unknown}; a {kind} of schema_version {SCHEMA_VERSION} has exactly "
            f"{sorted(expected)}"
        )
    return message


def _unpack(payload: bytes | bytearray | memoryview, kind: MessageKind, limits: Limits) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=limits.max_payload_bytes,
            max_str_len=4 * limits.max_text_chars,  # UTF-8 takes at most 4 bytes per character
            max_array_len=1024,  # only array shapes are lists; their length is checked precisely later
            max_map_len=max(limits.max_weight_tensors, limits.max_counters, limits.max_actors, 16),
            max_ext_len=0,  # no extension types (timestamps included) belong to this contract
        )
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError) as error:
        # msgpack signals its length caps with a plain ValueError whose text reads "N exceeds max_xxx_len(M)".
        if "exceeds max_" in str(error):
            raise TooLargeError(f"{kind} payload exceeds a size cap: {error}") from None
        raise MalformedMessageError(
            f"{kind} payload is not a valid msgpack message: {type(error).__name__}: {error}"
        ) from None


def _integer(fields: Mapping[str, Any], kind: str, name: str, minimum: int) -> int:
    value = fields[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: an integer >= {minimum}")
    if value < minimum:
        raise OutOfRangeError(f"{kind}.{name} = {value}; allowed: an integer >= {minimum}")
    return value


def _number(fields: Mapping[str, Any], kind: str, name: str, low: float, high: float) -> float:
    value = fields[name]
    # Integers are accepted for float fields: a client in another language may well write 1 for 1.0.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: a number from {low} to {high}")
    number = float(value)
    if not math.isfinite(number):
        raise NonFiniteValueError(f"{kind}.{name} = {number}; allowed: a finite number from {low} to {high}")
    if not low <= number <= high:
        raise OutOfRangeError(f"{kind}.{name} = {number}; allowed: {low} to {high} inclusive")
    return number


def _boolean(fields: Mapping[str, Any], kind: str, name: str) -> bool:
    value = fields[name]
    if not isinstance(value, bool):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: true or false (msgpack bool)")
    return value


def _text(value: Any, where: str, limits: Limits) -> str:
    if not isinstance(value, str):
        raise MalformedMessageError(f"{where} = {value!r}; allowed: a string")
    if len(value) > limits.max_text_chars:
        raise TooLargeError(f"{where} has {len(value)} characters; allowed: at most {limits.max_text_chars}")
    return value


def _name(fields: Mapping[str, Any], kind: str, name: str) -> str:
    value = fields[name]
    if not isinstance(value, str):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: a string of 1 to 64 of [A-Za-z0-9_-]")
    if not NAME_PATTERN.fullmatch(value):
        raise InvalidValueError(f"{kind}.{name} = {value[:80]!r}; allowed: 1 to 64 characters of [A-Za-z0-9_-]")
    return value


def _mapping(value: Any, where: str, max_entries: int) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map, got {type(value).__name__}")
    if len(value) > max_entries:
        raise TooLargeError(f"{where} has {len(value)} entries; allowed: at most {max_entries}")
    for key in value:
        if not isinstance(key, str):
            raise MalformedMessageError(f"{where} has a non-string key {key!r}")
    return value


def _scalar_map(value: Any, where: str, limits: Limits) -> dict[str, float]:
    entries = _mapping(value, where, limits.max_counters)
    result: dict[str, float] = {}
    for name in entries:
        if not VALUE_NAME_PATTERN.fullmatch(name):
            raise InvalidValueError(
                f"{where} has the name {name[:80]!r}; allowed: 1 to 128 characters of [A-Za-z0-9_./-]"
            )
        result[name] = _number(entries, where, name, -math.inf, math.inf)
    return result


def _array(fields: Mapping[str, Any], name: str, shape: Shape, limits: Limits) -> np.ndarray:
    kind = fields["kind"]
    return _decode_array(fields[name], f"{kind}.{name}", shape, limits)


def _decode_array(value: Any, where: str, shape: Shape | None, limits: Limits) -> np.ndarray:
    """A writable native float32 array from {dtype, shape, data}, all finite, with `shape`'s rank and fixed sizes
    (any shape for None: the caller compares it, as policy weights are compared with their template)."""
    if not isinstance(value, dict):
        raise InvalidArrayError(f"{where} must be an array map {{dtype, shape, data}}, got {type(value).__name__}")
    if set(value) != _ARRAY_FIELDS:
        raise InvalidArrayError(
            f"{where} has the fields {sorted(map(str, value))}; an array has exactly dtype, shape, data"
        )
    dtype, dims, data = value["dtype"], value["shape"], value["data"]
    if dtype != WIRE_DTYPE:
        raise InvalidArrayError(f"{where} has dtype {dtype!r}; allowed: {WIRE_DTYPE!r} (little-endian float32)")
    if not isinstance(dims, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims):
        raise InvalidArrayError(f"{where} has shape {dims!r}; allowed: a list of integers >= 0")
    if len(dims) > limits.max_array_dims:
        raise TooLargeError(f"{where} has {len(dims)} dimensions; allowed: at most {limits.max_array_dims}")
    # Every dimension is bounded, not only their product: a product of 0 ([0, 2**63]) would pass an element cap and
    # then make numpy's reshape raise its own error. Zeros count as 1 here, so no dimension can exceed the cap.
    if math.prod(max(size, 1) for size in dims) > limits.max_array_elements:
        raise TooLargeError(
            f"{where} has shape {tuple(dims)}; allowed: at most {limits.max_array_elements} elements, counting "
            "each dimension of size 0 as 1"
        )
    elements = math.prod(dims)
    if not isinstance(data, bytes):
        raise InvalidArrayError(f"{where}.data must be msgpack bin, got {type(data).__name__}")
    if len(data) != elements * _FLOAT32_BYTES:
        raise InvalidArrayError(
            f"{where}.data holds {len(data)} bytes; shape {tuple(dims)} of float32 needs {elements * _FLOAT32_BYTES}"
        )
    if shape is not None:
        _check_shape(where, tuple(dims), shape)
    # astype copies: the result owns writable memory in native byte order instead of viewing the payload.
    array = np.frombuffer(data, dtype=WIRE_DTYPE).astype(np.float32).reshape(dims)
    if not np.isfinite(array).all():
        raise NonFiniteValueError(f"{where} holds NaN or infinity; allowed: finite float32 values")
    return array


def _decode_stats(value: Any, where: str, dim: int, task: TaskSpec, limits: Limits) -> NormalizerStats:
    """Statistics of `dim` values, the size of `task`'s observations or goals; NormalizerStats refuses a std <= 0."""
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map {{mean, std}}, got {type(value).__name__}")
    if set(value) != _STATS_FIELDS:
        raise MalformedMessageError(f"{where} has the fields {sorted(map(str, value))}; allowed: exactly mean, std")
    arrays = {field: _decode_array(value[field], f"{where}.{field}", (None,), limits) for field in ("mean", "std")}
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


def _check_shape(where: str, dims: tuple[int, ...], shape: Shape) -> None:
    if len(dims) != len(shape) or any(wanted not in (None, size) for wanted, size in zip(shape, dims, strict=True)):
        allowed = tuple("any" if size is None else size for size in shape)
        raise InvalidArrayError(f"{where} has shape {dims}; allowed: {allowed}")


def _check_range(where: str, array: np.ndarray, low: float, high: float) -> None:
    if array.size and not ((array >= low).all() and (array <= high).all()):
        raise OutOfRangeError(f"{where} spans [{array.min()}, {array.max()}]; allowed: {low} to {high}")


def _check_goal_box(where: str, goals: np.ndarray, task: TaskSpec) -> None:
    low = np.asarray(task.goal_low, dtype=np.float32)
    high = np.asarray(task.goal_high, dtype=np.float32)
    if goals.size and not ((goals >= low).all() and (goals <= high).all()):
        raise OutOfRangeError(
            f"{where} has a goal outside the goal box of {task.env_id}; allowed: {task.goal_low} to {task.goal_high}"
        )
