"""The wire contract: round trips, every kind of malformed input, key layout, session configuration, real Zenoh."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import queue
import re
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, get_args

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dcrl.app.launch import free_loopback_port
from dcrl.core import data
from dcrl.core.data import CurriculumState, Episode, NormalizerStats, PolicySnapshot
from dcrl.core.envs import TASKS, TaskSpec
from dcrl.core.errors import ConfigError
from dcrl.protocol import (
    EPISODE_QOS,
    SCHEMA_VERSION,
    Credits,
    InvalidArrayError,
    InvalidKeyError,
    InvalidKeyNameError,
    InvalidValueError,
    Keys,
    Limits,
    MalformedMessageError,
    MessageKind,
    Metrics,
    MissingFieldError,
    NonFiniteValueError,
    OutOfRangeError,
    ProtocolError,
    SessionConfig,
    SessionError,
    Status,
    Stop,
    TooLargeError,
    UnknownFieldError,
    UnsupportedVersionError,
    WeightMismatchError,
    WrongKindError,
    build_zenoh_config,
    check_endpoint,
    declare_publisher,
    decode_credits,
    decode_curriculum,
    decode_episode,
    decode_metrics,
    decode_policy,
    decode_status,
    decode_stop,
    decode_test_result,
    encode_credits,
    encode_curriculum,
    encode_episode,
    encode_metrics,
    encode_policy,
    encode_status,
    encode_stop,
    encode_test_result,
    open_session,
    weight_template,
)
from dcrl.protocol.codec import MESSAGE_FIELDS
from dcrl.protocol.fields import NAME_PATTERN, VALUE_NAME_PATTERN
from dcrl.protocol.payloads import PAYLOAD_TYPES

from .harness import ProcessOwner, still_episode, wait_until

# A small task keeps hypothesis fast; the real Fetch spec is exercised by the fixed-example tests.
TASK = TaskSpec(
    env_id="Tiny-v0",
    observation_dim=5,
    goal_dim=3,
    action_dim=2,
    max_episode_steps=8,
    distance_threshold=0.05,
    table_top=False,
    default_alpha=0.5,
    goal_low=(-1.0, -1.0, -1.0),
    goal_high=(2.0, 2.0, 2.0),
    source="test",
    description="a tiny task for protocol tests",
)
FETCH = TASKS["FetchPush-v4"]
TEMPLATE = {"net.0.weight": (4, 8), "net.0.bias": (4,), "net.2.weight": (2, 4), "net.2.bias": (2,)}
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ------------------------------------------------------------------------------------------------ strategies

VERSIONS = st.integers(min_value=0, max_value=2**63 - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False, width=32)
UNIT = st.floats(min_value=0.0, max_value=1.0)


def float32_arrays(shape: tuple[int, ...], low: float | None = None, high: float | None = None) -> st.SearchStrategy:
    elements = st.floats(min_value=low, max_value=high, allow_nan=False, allow_infinity=False, width=32)
    return hnp.arrays(np.float32, shape, elements=elements)


def goals(rows: int) -> st.SearchStrategy:
    return float32_arrays((rows, TASK.goal_dim), -1.0, 2.0)


@st.composite
def episodes(draw: st.DrawFn) -> Episode:
    steps = draw(st.integers(1, TASK.max_episode_steps))
    return Episode(
        observation=draw(float32_arrays((steps + 1, TASK.observation_dim))),
        achieved_goal=draw(goals(steps + 1)),
        action=draw(float32_arrays((steps, TASK.action_dim), -1.0, 1.0)),
        goal=draw(float32_arrays((TASK.goal_dim,), -1.0, 2.0)),
        desired_goal=draw(float32_arrays((TASK.goal_dim,), -1.0, 2.0)),
        success=draw(st.booleans()),
        exploration=draw(st.booleans()),
        policy_version=draw(VERSIONS),
        actor_id=draw(st.integers(0, 10_000)),
    )


def stats(dim: int) -> st.SearchStrategy:
    return st.builds(NormalizerStats, mean=float32_arrays((dim,)), std=float32_arrays((dim,), 2.0**-10, 2.0**10))


@st.composite
def snapshots(draw: st.DrawFn) -> PolicySnapshot:
    return PolicySnapshot(
        version=draw(VERSIONS),
        actor_weights={name: draw(float32_arrays(shape)) for name, shape in TEMPLATE.items()},
        observation_stats=draw(stats(TASK.observation_dim)),
        goal_stats=draw(stats(TASK.goal_dim)),
    )


@st.composite
def curriculum_states(draw: st.DrawFn) -> CurriculumState:
    return CurriculumState(
        version=draw(VERSIONS),
        epsilon=draw(UNIT),
        test_success=draw(UNIT),
        payload=draw(curriculum_payloads()),
    )


@st.composite
def curriculum_payloads(draw: st.DrawFn) -> data.CurriculumPayload:
    """Every payload type of the closed set, with random sizes (0 rows included)."""
    kind = draw(st.sampled_from(["none", "density", "candidates", "tasks", "mixture"]))
    if kind == "none":
        return None
    if kind == "density":
        return data.DensityGoals(draw(goals(draw(st.integers(0, 12)))), draw(goals(draw(st.integers(0, 12)))))
    if kind == "candidates":
        n = draw(st.integers(0, 12))
        return data.GoalCandidates(
            draw(goals(n)),
            draw(float32_arrays((n,))),
            draw(st.floats(-50.0, 0.0)),
            draw(UNIT),
        )
    if kind == "tasks":
        n = draw(st.integers(0, 12))
        return data.MatchedTasks(draw(goals(n)), draw(goals(n)), draw(goals(n)))
    components = draw(st.integers(0, 2))
    dim = (TASK.max_episode_steps + 1) * TASK.goal_dim
    weights = np.full(components, 1.0 / components, np.float32) if components else np.zeros(0, np.float32)
    return data.TrajectoryDensity(
        weights,
        draw(float32_arrays((components,))),
        draw(float32_arrays((components, dim))),
        draw(float32_arrays((components, dim, dim))),
    )


test_results = st.builds(
    data.TestResult, env_steps=VERSIONS, success_rate=UNIT, episodes=st.integers(1, 10_000), policy_version=VERSIONS
)
names = st.from_regex(NAME_PATTERN, fullmatch=True)
scalars = st.dictionaries(
    st.from_regex(VALUE_NAME_PATTERN, fullmatch=True), st.floats(allow_nan=False, allow_infinity=False), max_size=8
)
statuses = st.builds(Status, service=names, instance=names, wall_time=st.floats(0.0, 4e9), counters=scalars)
metrics_messages = st.builds(Metrics, service=names, instance=names, env_steps=VERSIONS, values=scalars)
stops = st.builds(Stop, reason=st.text(max_size=200))
credit_messages = st.builds(
    Credits,
    learner_incarnation=VERSIONS,
    received=st.dictionaries(st.integers(0, 2**40), st.integers(0, 2**40), max_size=20),
    pending=st.dictionaries(st.integers(0, 2**40), st.integers(0, 2**40), max_size=20),
)


def assert_same(decoded: Any, original: Any) -> None:
    """Dataclasses equal field by field; arrays equal in dtype, shape and every bit of value."""
    assert type(decoded) is type(original)
    for name in vars(original):
        got, want = getattr(decoded, name), getattr(original, name)
        if isinstance(want, np.ndarray):
            assert got.dtype == np.float32 and got.shape == want.shape
            assert got.flags.writeable and got.flags.c_contiguous
            assert np.array_equal(got.view(np.uint32), want.view(np.uint32)), name
        elif isinstance(want, dict) and want and isinstance(next(iter(want.values())), np.ndarray):
            assert list(got) == list(want)
            for key in want:
                assert got[key].shape == want[key].shape and got[key].dtype == np.float32
                assert np.array_equal(got[key], want[key])
        elif isinstance(
            want, NormalizerStats | data.DensityGoals | data.GoalCandidates | data.MatchedTasks | data.TrajectoryDensity
        ):
            assert type(got) is type(want), name
            assert_same(got, want)
        else:
            assert got == want and type(got) is type(want), name


# ------------------------------------------------------------------------------------------------ round trips


ROUND_TRIPS: dict[str, tuple[st.SearchStrategy[Any], Callable[[Any], bytes], Callable[[bytes], Any]]] = {
    "episode": (episodes(), encode_episode, lambda payload: decode_episode(payload, TASK)),
    "policy": (snapshots(), encode_policy, lambda payload: decode_policy(payload, TASK, TEMPLATE)),
    "curriculum": (curriculum_states(), encode_curriculum, lambda payload: decode_curriculum(payload, TASK)),
    "test_result": (test_results, encode_test_result, decode_test_result),
    "status": (statuses, encode_status, decode_status),
    "metrics": (metrics_messages, encode_metrics, decode_metrics),
    "stop": (stops, encode_stop, decode_stop),
    "credits": (credit_messages, encode_credits, decode_credits),
}
"""Each message kind: its messages, its encoder, its decoder (against the tiny task)."""


@FAST
@pytest.mark.parametrize("kind", ROUND_TRIPS)
@given(drawn=st.data())
def test_every_message_round_trips(kind: str, drawn: st.DataObject) -> None:
    messages, encode, decode = ROUND_TRIPS[kind]
    message = drawn.draw(messages)
    assert_same(decode(encode(message)), message)


def test_credits_refuse_bad_actor_ids_and_counts() -> None:
    good = encode_credits(Credits(1_797_000_000_000, {0: 3}, {0: 1}))
    for field in ("received", "pending"):
        with pytest.raises(InvalidValueError, match="actor id"):
            decode_credits(changed(good, **{field: {"-1": 2}}))
        with pytest.raises(OutOfRangeError):
            decode_credits(changed(good, **{field: {"0": -2}}))
        with pytest.raises(MalformedMessageError):
            decode_credits(changed(good, **{field: {"0": 1.5}}))
    with pytest.raises(TooLargeError, match="4096"):
        decode_credits(changed(good, received={str(i): 1 for i in range(4097)}))
    with pytest.raises(OutOfRangeError):
        decode_credits(changed(good, learner_incarnation=-1))


def fetch_episode(steps: int = 50) -> Episode:
    rng = np.random.default_rng(0)
    return Episode(
        observation=rng.normal(size=(steps + 1, FETCH.observation_dim)).astype(np.float32),
        achieved_goal=rng.uniform(0.0, 1.0, size=(steps + 1, FETCH.goal_dim)).astype(np.float32),
        action=rng.uniform(-1.0, 1.0, size=(steps, FETCH.action_dim)).astype(np.float32),
        goal=np.array([1.3, 0.7, 0.42], dtype=np.float32),
        desired_goal=np.array([1.3, 0.7, 0.42], dtype=np.float32),
        success=False,
        exploration=True,
        policy_version=7,
        actor_id=1,
    )


def test_fetch_episode_round_trip_and_size() -> None:
    episode = fetch_episode()
    payload = encode_episode(episode)
    assert len(payload) < 8000  # 50 steps of FetchPush: about 6.8 KB
    assert_same(decode_episode(payload, FETCH), episode)
    assert decode_episode(bytearray(payload), FETCH).length == 50
    assert decode_episode(memoryview(payload), FETCH).length == 50


def test_big_endian_float32_is_sent_little_endian() -> None:
    state = CurriculumState(
        1, 0.5, 0.0, data.DensityGoals(np.ones((2, 3), dtype=">f4"), np.zeros((0, 3), dtype=np.float32))
    )
    decoded = decode_curriculum(encode_curriculum(state), TASK)
    assert decoded.payload.exploration_goals.dtype == np.float32 and (decoded.payload.exploration_goals == 1.0).all()


def test_weight_template_of_arrays() -> None:
    assert weight_template({"a": np.zeros((3, 2), np.float32), "b": np.zeros(3, np.float32)}) == {
        "a": (3, 2),
        "b": (3,),
    }


def test_wire_bytes_are_the_documented_ones() -> None:
    """The README's worked example is exactly what the encoder writes."""
    readme = (Path(__file__).parents[1] / "protocol" / "README.md").read_text()
    documented = readme.split("Full hex: `", 1)[1].split("`", 1)[0].split()
    state = CurriculumState(
        2, 0.25, 0.5, data.DensityGoals(np.array([[1.25, 0.5, 0.375]], np.float32), np.zeros((0, 3), np.float32))
    )
    assert encode_curriculum(state).hex(" ").split() == documented
    payload = encode_test_result(data.TestResult(env_steps=5000, success_rate=0.5, episodes=10, policy_version=3))
    assert msgpack.unpackb(payload) == {
        "schema_version": SCHEMA_VERSION,
        "kind": "test_result",
        "env_steps": 5000,
        "success_rate": 0.5,
        "episodes": 10,
        "policy_version": 3,
    }
    assert msgpack.unpackb(encode_stop(Stop("done"))) == {
        "schema_version": SCHEMA_VERSION,
        "kind": "stop",
        "reason": "done",
    }


MESSAGE_TYPES = {
    MessageKind.EPISODE: Episode,
    MessageKind.POLICY: PolicySnapshot,
    MessageKind.CURRICULUM: CurriculumState,
    MessageKind.TEST_RESULT: data.TestResult,
    MessageKind.STATUS: Status,
    MessageKind.METRICS: Metrics,
    MessageKind.STOP: Stop,
    MessageKind.CREDITS: Credits,
}


def test_each_message_declares_exactly_the_fields_of_its_type() -> None:
    """The wire's declarations of the messages and payloads name each field of their types, and nothing else."""
    assert set(MESSAGE_FIELDS) == set(MessageKind) == set(MESSAGE_TYPES)
    for kind, fields in MESSAGE_FIELDS.items():
        assert set(fields) == {field.name for field in dataclasses.fields(MESSAGE_TYPES[kind])}, kind
    for name, (payload_type, fields) in PAYLOAD_TYPES.items():
        declared = {field.name for field in dataclasses.fields(payload_type)} if name != "none" else set()
        assert set(fields) == declared, name
    assert {payload_type for payload_type, _ in PAYLOAD_TYPES.values()} == {
        type(None),
        *get_args(data.CurriculumPayload),
    }


def readme_tables(section: str) -> list[list[list[str]]]:
    """The markdown tables of a README section: each a list of rows, each row its cells (header and rule left out)."""
    tables: list[list[list[str]]] = []
    rows: list[list[str]] = []
    for line in [*section.splitlines(), ""]:
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip("|").split("|")])
        elif rows:
            tables.append(rows[2:])
            rows = []
    return tables


def test_the_readme_documents_exactly_the_declared_fields() -> None:
    """Section 3 of protocol/README.md has a table of each kind's fields, in wire order, and one of the payloads."""
    readme = (Path(__file__).parents[1] / "protocol" / "README.md").read_text()
    messages = readme.split("\n## 3. Messages\n", 1)[1].split("\n## 4.", 1)[0]
    documented: dict[str, list[str]] = {}
    payloads: dict[str, list[str]] = {}
    for section in messages.split("\n### `")[1:]:
        kind = section.split("`", 1)[0]
        fields_table, *others = readme_tables(section)
        documented[kind] = [name for row in fields_table for name in re.findall(r"`(\w+)`", row[0])]
        for row in others[0] if others else []:
            payloads[row[0].strip("`")] = re.findall(r"`(\w+)`", row[2])
    assert documented == {kind.value: list(fields) for kind, fields in MESSAGE_FIELDS.items()}
    assert payloads == {name: list(fields) for name, (_, fields) in PAYLOAD_TYPES.items()}


# ------------------------------------------------------------------------------------------------ malformed input


def tiny_episode() -> Episode:
    return still_episode(
        observation_dim=5, action_dim=2, desired_goal=np.ones(3, np.float32), success=True, policy_version=2, actor_id=0
    )


def tiny_snapshot() -> PolicySnapshot:
    return PolicySnapshot(
        version=1,
        actor_weights={name: np.full(shape, 0.5, np.float32) for name, shape in TEMPLATE.items()},
        observation_stats=NormalizerStats(np.zeros(5, np.float32), np.ones(5, np.float32)),
        goal_stats=NormalizerStats(np.zeros(3, np.float32), np.ones(3, np.float32)),
    )


def tiny_curriculum() -> CurriculumState:
    return CurriculumState(3, 0.4, 0.2, data.DensityGoals(np.zeros((4, 3), np.float32), np.ones((6, 3), np.float32)))


# One valid payload and its decoder per message kind, for the tests that apply to every kind.
VALID: dict[str, tuple[bytes, Callable[[bytes], Any]]] = {
    "episode": (encode_episode(tiny_episode()), lambda p: decode_episode(p, TASK)),
    "policy": (encode_policy(tiny_snapshot()), lambda p: decode_policy(p, TASK, TEMPLATE)),
    "curriculum": (encode_curriculum(tiny_curriculum()), lambda p: decode_curriculum(p, TASK)),
    "test_result": (encode_test_result(data.TestResult(100, 0.3, 10, 4)), decode_test_result),
    "status": (encode_status(Status("actor", "0", 1.7e9, {"env_steps": 100.0, "rejected": 0.0})), decode_status),
    "metrics": (encode_metrics(Metrics("learner", "0", 500, {"loss/critic": 0.1})), decode_metrics),
    "stop": (encode_stop(Stop("total_env_steps reached")), decode_stop),
    "credits": (encode_credits(Credits(1_797_000_000_000, {0: 4, 1: 3}, {1: 1})), decode_credits),
}
KINDS = sorted(VALID)


def changed(payload: bytes, **changes: Any) -> bytes:
    message = msgpack.unpackb(payload)
    message.update(changes)
    return msgpack.packb(message)


def changed_payload(payload: bytes, **changes: Any) -> bytes:
    """A curriculum message whose payload map has `changes`."""
    message = msgpack.unpackb(payload)
    message["payload"].update(changes)
    return msgpack.packb(message)


def without(payload: bytes, field: str) -> bytes:
    message = msgpack.unpackb(payload)
    del message[field]
    return msgpack.packb(message)


def array_field(array: np.ndarray, dtype: str = "<f4") -> dict[str, Any]:
    return {"dtype": dtype, "shape": list(array.shape), "data": array.astype(dtype).tobytes()}


@pytest.mark.parametrize("kind", KINDS)
def test_random_bytes_raise_protocol_errors_only(kind: str) -> None:
    _, decode = VALID[kind]

    @settings(max_examples=150, deadline=None)
    @given(st.binary(max_size=300))
    def check(payload: bytes) -> None:
        with pytest.raises(ProtocolError):
            decode(payload)

    check()


@pytest.mark.parametrize("kind", KINDS)
def test_corrupted_valid_messages_raise_protocol_errors_only(kind: str) -> None:
    """Flipped bytes in a valid message may still parse; whatever they yield is either valid or a ProtocolError."""
    payload, decode = VALID[kind]

    @settings(max_examples=120, deadline=None)
    @given(st.lists(st.tuples(st.integers(0, len(payload) - 1), st.integers(0, 255)), min_size=1, max_size=4))
    def check(flips: list[tuple[int, int]]) -> None:
        corrupted = bytearray(payload)
        for position, value in flips:
            corrupted[position] = value
        with contextlib.suppress(ProtocolError):
            decode(bytes(corrupted))

    check()


def array_paths(value: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Where the array maps {dtype, shape, data} sit inside a decoded message (nested in weights and stats too)."""
    if isinstance(value, dict) and set(value) == {"dtype", "shape", "data"}:
        return [path]
    if isinstance(value, dict):
        return [found for key, item in value.items() for found in array_paths(item, (*path, key))]
    return []


ARRAY_KINDS = [kind for kind in KINDS if array_paths(msgpack.unpackb(VALID[kind][0]))]
# Sizes that break naive checks: 0 (a product of 0 passes an element cap), numpy's intp limit and beyond, negatives.
HOSTILE_SIZES = st.one_of(
    st.integers(0, 9),
    st.sampled_from([2**32, 2**40, 2**63 - 1, 2**63, 2**64 - 1, -1, -(2**63)]),
)
# The wire dtype and empty data half of the time, so the shape checks behind the dtype check are reached often.
HOSTILE_DTYPES = st.one_of(
    st.just("<f4"),
    st.sampled_from([">f4", "<f8", "<f2", "|u1", "<i8", "O", "V4", "<U4", "", "f4"]),
    st.integers(),
    st.none(),
    st.binary(max_size=4),
)
HOSTILE_SHAPES = st.one_of(
    # A zero among other sizes, at any position: the shapes whose element product is 0.
    st.tuples(st.lists(HOSTILE_SIZES, min_size=1, max_size=3), st.integers(0, 3)).map(
        lambda drawn: [*drawn[0][: drawn[1]], 0, *drawn[0][drawn[1] :]]
    ),
    st.lists(HOSTILE_SIZES, max_size=10),
    st.lists(st.one_of(st.floats(), st.booleans(), st.text(max_size=2), st.none()), min_size=1, max_size=3),
    st.integers(),
    st.none(),
)


@pytest.mark.parametrize("kind", ARRAY_KINDS)
def test_hostile_array_shapes_and_dtypes_raise_protocol_errors(kind: str) -> None:
    """Every array of every kind, replaced by any dtype, any shape (0 next to 2**63 included) and any data: the
    decoder raises its typed error and nothing else, without allocating what the shape claims."""
    payload, decode = VALID[kind]
    message = msgpack.unpackb(payload)
    paths = array_paths(message)

    @settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.sampled_from(paths), HOSTILE_DTYPES, HOSTILE_SHAPES, st.one_of(st.just(b""), st.binary(max_size=64)))
    def check(path: tuple[Any, ...], dtype: Any, shape: Any, data: bytes) -> None:
        forged = msgpack.unpackb(payload)
        parent = forged
        for key in path[:-1]:
            parent = parent[key]
        original = parent[path[-1]]
        assume((dtype, shape) != (original["dtype"], original["shape"]))
        # msgpack cannot carry integers outside [-2**63, 2**64): those are refused by the packer, not the decoder.
        assume(not isinstance(shape, list) or all(not isinstance(s, int) or -(2**63) <= s < 2**64 for s in shape))
        assume(not isinstance(shape, int) or -(2**63) <= shape < 2**64)
        assume(not isinstance(dtype, int) or -(2**63) <= dtype < 2**64)
        parent[path[-1]] = {"dtype": dtype, "shape": shape, "data": data}
        # Another number of rows, well formed, is a valid array where rows may vary (a curriculum's K = 0 goals): it
        # may decode, or be refused for its values or for disagreeing with another array, but by a ProtocolError.
        other_rows = (
            dtype == "<f4"
            and isinstance(shape, list)
            and len(shape) == len(original["shape"])
            and shape[1:] == original["shape"][1:]
            and all(isinstance(size, int) and not isinstance(size, bool) and size >= 0 for size in shape)
            and len(data) == 4 * math.prod(shape)
        )
        if other_rows:
            with contextlib.suppress(ProtocolError):
                decode(msgpack.packb(forged, use_bin_type=True))
            return
        with pytest.raises(ProtocolError):
            decode(msgpack.packb(forged, use_bin_type=True))

    check()


@pytest.mark.parametrize(
    "shape", [[0, 2**63], [0, 2**64 - 1], [0, 2**40, 2**40], [2**64 - 1, 0], [0, 2**31, 2**31, 2**31]]
)
def test_an_empty_array_with_a_huge_dimension_is_too_large(shape: list[int]) -> None:
    """The forged policy that once killed every actor: product 0 passed the element cap, then reshape raised."""
    message = msgpack.unpackb(VALID["policy"][0])
    message["actor_weights"]["net.0.weight"] = {"dtype": "<f4", "shape": shape, "data": b""}
    with pytest.raises(TooLargeError, match="counting each dimension of size 0 as 1"):
        decode_policy(msgpack.packb(message, use_bin_type=True), TASK, TEMPLATE)


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_messages_are_malformed(kind: str) -> None:
    payload, decode = VALID[kind]
    for cut in sorted({0, 1, 2, len(payload) // 3, len(payload) // 2, len(payload) - 2, len(payload) - 1}):
        with pytest.raises(MalformedMessageError):
            decode(payload[:cut])


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_schema_version(kind: str) -> None:
    payload, decode = VALID[kind]
    with pytest.raises(UnsupportedVersionError, match=f"speaks only version {SCHEMA_VERSION}"):
        decode(changed(payload, schema_version=SCHEMA_VERSION + 1))
    with pytest.raises(UnsupportedVersionError):
        decode(changed(payload, schema_version=0))
    with pytest.raises(MalformedMessageError):
        decode(changed(payload, schema_version="1"))
    with pytest.raises(MalformedMessageError):
        decode(changed(payload, schema_version=True))
    with pytest.raises(MissingFieldError):
        decode(without(payload, "schema_version"))


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_kind(kind: str) -> None:
    payload, decode = VALID[kind]
    other = KINDS[(KINDS.index(kind) + 1) % len(KINDS)]
    with pytest.raises(WrongKindError, match=f"'{other}' where '{kind}'"):
        decode(VALID[other][0])
    with pytest.raises(WrongKindError):
        decode(changed(payload, kind="nonsense"))
    with pytest.raises(WrongKindError):
        decode(changed(payload, kind=7))
    with pytest.raises(MissingFieldError):
        decode(without(payload, "kind"))


@pytest.mark.parametrize("kind", KINDS)
def test_every_missing_field(kind: str) -> None:
    payload, decode = VALID[kind]
    for field in set(msgpack.unpackb(payload)) - {"schema_version", "kind"}:
        with pytest.raises(MissingFieldError, match=field):
            decode(without(payload, field))


@pytest.mark.parametrize("kind", KINDS)
def test_unknown_fields_are_rejected(kind: str) -> None:
    payload, decode = VALID[kind]
    with pytest.raises(UnknownFieldError, match="surprise"):
        decode(changed(payload, surprise=1))


@pytest.mark.parametrize("kind", KINDS)
def test_not_a_map_and_not_bytes(kind: str) -> None:
    _, decode = VALID[kind]
    for payload in (msgpack.packb([1, 2]), msgpack.packb("episode"), msgpack.packb(None)):
        with pytest.raises(MalformedMessageError, match="must be a msgpack map"):
            decode(payload)
    with pytest.raises(MalformedMessageError, match="must be bytes"):
        decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(MalformedMessageError, match="extra data"):
        decode(VALID[kind][0] + b"\x00")
    with pytest.raises(MalformedMessageError, match="non-string field name"):
        decode(msgpack.packb({b"schema_version": 1}))
    with pytest.raises(TooLargeError, match="max_ext_len"):
        decode(msgpack.packb({"schema_version": msgpack.ExtType(1, b"abc")}))


@pytest.mark.parametrize("kind", KINDS)
def test_payload_size_cap(kind: str) -> None:
    payload, decode = VALID[kind]
    with pytest.raises(TooLargeError, match="bytes"):
        decode(payload + b"\x00" * (64 * 1024 * 1024))


def test_episode_field_types() -> None:
    payload = VALID["episode"][0]
    cases = {
        "success": 1,
        "exploration": "no",
        "policy_version": 2.0,
        "actor_id": True,
        "observation": [[0.0] * 5] * 3,
    }
    for field, value in cases.items():
        with pytest.raises((MalformedMessageError, InvalidArrayError), match=field):
            decode_episode(changed(payload, **{field: value}), TASK)


def test_wrong_dtype() -> None:
    episode = tiny_episode()
    payload = VALID["episode"][0]
    for dtype in ("<f8", ">f4", "<i4", "float32", "<f2"):
        bad = changed(payload, observation=array_field(episode.observation, dtype))
        with pytest.raises(InvalidArrayError, match="dtype"):
            decode_episode(bad, TASK)
    # No Episode holds float64 (its type refuses it); the encoder refuses it in what is not checked when built.
    with pytest.raises(ValueError, match="episode.observation must be a float32 numpy array"):
        Episode(**{**vars(episode), "observation": episode.observation.astype(np.float64)})
    float64_goals = data.DensityGoals(np.zeros((1, 3)), np.zeros((0, 3), np.float32))
    with pytest.raises(InvalidArrayError, match="float32 numpy array"):
        encode_curriculum(CurriculumState(1, 0.0, 0.0, float64_goals))


def test_wrong_shapes() -> None:
    episode, payload = tiny_episode(), VALID["episode"][0]
    wrong = {
        "observation": np.zeros((3, 6), np.float32),  # observation_dim 6 instead of 5
        "achieved_goal": np.zeros((2, 3), np.float32),  # T rows instead of T + 1
        "action": np.zeros((2, 2, 1), np.float32),  # rank 3
        "goal": np.zeros((1, 3), np.float32),
    }
    for field, array in wrong.items():
        with pytest.raises(InvalidArrayError, match=f"episode.{field} has shape"):
            decode_episode(changed(payload, **{field: array_field(array)}), TASK)
    too_long = Episode(
        **{
            **vars(episode),
            "observation": np.zeros((10, 5), np.float32),
            "achieved_goal": np.zeros((10, 3), np.float32),
            "action": np.zeros((9, 2), np.float32),
        }
    )
    with pytest.raises(InvalidArrayError, match="allows 1 to 8"):
        decode_episode(encode_episode(too_long), TASK)
    with pytest.raises(InvalidArrayError, match="episode.action has shape \\(2, 2\\); allowed: \\(.any., 4\\)"):
        decode_episode(VALID["episode"][0], FETCH)  # a Tiny-v0 episode is not a FetchPush episode
    empty = {"dtype": "<f4", "shape": [0, 2], "data": b""}
    with pytest.raises(InvalidArrayError, match="episode.action has 0 rows"):  # no Episode has 0 steps
        decode_episode(changed(payload, action=empty), TASK)


def test_array_encoding_errors() -> None:
    payload, good = VALID["episode"][0], array_field(np.zeros(3, np.float32))
    bad_arrays = [
        {**good, "data": good["data"][:-1]},  # byte count does not match the shape
        {**good, "shape": [3.0]},
        {**good, "shape": [-3]},
        {**good, "shape": "3"},
        {**good, "data": "abc"},
        {"dtype": "<f4", "shape": [3]},
        {**good, "extra": 1},
        [0.0, 0.0, 0.0],
    ]
    for array in bad_arrays:
        with pytest.raises(InvalidArrayError, match="episode.goal"):
            decode_episode(changed(payload, goal=array), TASK)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values(bad: float) -> None:
    observation = np.zeros((3, 5), np.float32)
    observation[1, 2] = bad
    with pytest.raises(NonFiniteValueError, match="episode.observation"):
        decode_episode(changed(VALID["episode"][0], observation=array_field(observation)), TASK)
    snapshot = tiny_snapshot()
    weights = snapshot.actor_weights | {"net.0.bias": np.array([0, bad, 0, 0], np.float32)}
    payload = encode_policy(PolicySnapshot(1, weights, snapshot.observation_stats, snapshot.goal_stats))
    with pytest.raises(NonFiniteValueError, match="net.0.bias"):
        decode_policy(payload, TASK, TEMPLATE)
    with pytest.raises(NonFiniteValueError, match="epsilon"):
        decode_curriculum(changed(VALID["curriculum"][0], epsilon=bad), TASK)
    with pytest.raises(NonFiniteValueError, match="env_steps"):
        decode_status(encode_status(Status("actor", "0", 0.0, {"env_steps": bad})))
    with pytest.raises(NonFiniteValueError, match="wall_time"):
        decode_status(changed(VALID["status"][0], wall_time=bad))


def test_out_of_range_values() -> None:
    episode_payload, curriculum_payload = VALID["episode"][0], VALID["curriculum"][0]
    cases: list[tuple[bytes, Callable[[bytes], Any], str]] = [
        (changed(curriculum_payload, epsilon=1.5), VALID["curriculum"][1], "epsilon"),
        (changed(curriculum_payload, test_success=-0.1), VALID["curriculum"][1], "test_success"),
        (changed(curriculum_payload, version=-1), VALID["curriculum"][1], "version"),
        (changed(VALID["test_result"][0], success_rate=1.01), decode_test_result, "success_rate"),
        (changed(VALID["test_result"][0], episodes=0), decode_test_result, "episodes"),
        (changed(VALID["test_result"][0], env_steps=-5), decode_test_result, "env_steps"),
        (changed(episode_payload, policy_version=-1), VALID["episode"][1], "policy_version"),
        (changed(VALID["status"][0], wall_time=-1.0), decode_status, "wall_time"),
        (changed(VALID["policy"][0], version=-2), VALID["policy"][1], "version"),
    ]
    for payload, decode, field in cases:
        with pytest.raises(OutOfRangeError, match=field):
            decode(payload)

    action = np.zeros((2, 2), np.float32)
    action[0, 1] = 1.5
    with pytest.raises(OutOfRangeError, match="episode.action"):
        decode_episode(changed(episode_payload, action=array_field(action)), TASK)
    far = np.array([0.0, 5.0, 0.0], np.float32)  # outside the goal box (-1, 2)
    for field in ("goal", "desired_goal"):
        with pytest.raises(OutOfRangeError, match=f"episode.{field} has a goal outside"):
            decode_episode(changed(episode_payload, **{field: array_field(far)}), TASK)
    with pytest.raises(OutOfRangeError, match="augmentation_goals"):
        decode_curriculum(changed_payload(curriculum_payload, augmentation_goals=array_field(far[None])), TASK)
    zero_std = tiny_snapshot().goal_stats.std.copy()
    zero_std[0] = 0.0
    message = msgpack.unpackb(VALID["policy"][0])
    message["goal_stats"]["std"] = array_field(zero_std)
    with pytest.raises(OutOfRangeError, match="goal_stats: normalizer std has values <= 0"):
        decode_policy(msgpack.packb(message), TASK, TEMPLATE)


def test_oversized_arrays_and_collections() -> None:
    small = Limits(max_goals=5, max_array_elements=100, max_counters=3, max_text_chars=20, max_weight_tensors=3)
    with pytest.raises(TooLargeError, match="exploration_goals has 6 goals"):
        decode_curriculum(
            changed_payload(VALID["curriculum"][0], exploration_goals=array_field(np.zeros((6, 3)))), TASK, small
        )
    with pytest.raises(TooLargeError, match="elements"):
        decode_curriculum(
            changed_payload(VALID["curriculum"][0], augmentation_goals=array_field(np.zeros((40, 3)))), TASK, small
        )
    # A shape that claims 2**40 elements is refused before anything is allocated.
    huge = {"dtype": "<f4", "shape": [2**20, 2**20], "data": b""}
    with pytest.raises(TooLargeError, match="elements"):
        decode_episode(changed(VALID["episode"][0], observation=huge), TASK)
    too_many_dims = {"dtype": "<f4", "shape": [1] * 9, "data": b"\x00" * 4}
    with pytest.raises(TooLargeError, match="dimensions"):
        decode_episode(changed(VALID["episode"][0], goal=too_many_dims), TASK)
    with pytest.raises(TooLargeError, match="entries"):
        decode_status(encode_status(Status("actor", "0", 0.0, {f"c{i}": 0.0 for i in range(4)})), small)
    with pytest.raises(TooLargeError, match="entries"):
        decode_policy(VALID["policy"][0], TASK, TEMPLATE, limits=small)
    with pytest.raises(TooLargeError):
        decode_stop(encode_stop(Stop("x" * 100)), small)
    with pytest.raises(TooLargeError, match="bytes"):
        decode_episode(VALID["episode"][0], TASK, Limits(max_payload_bytes=100))
    with pytest.raises(ValueError, match="max_goals"):
        Limits(max_goals=0)


def test_default_goal_cap_is_ten_thousand() -> None:
    state = CurriculumState(
        1, 0.1, 0.9, data.DensityGoals(np.zeros((10_001, 3), np.float32), np.zeros((0, 3), np.float32))
    )
    with pytest.raises(TooLargeError, match="10000"):
        decode_curriculum(encode_curriculum(state), TASK)


def test_weights_must_fit_the_template() -> None:
    snapshot = tiny_snapshot()
    missing = {k: v for k, v in snapshot.actor_weights.items() if k != "net.2.bias"}
    extra = snapshot.actor_weights | {"net.4.weight": np.zeros((1, 1), np.float32)}
    wrong_shape = snapshot.actor_weights | {"net.0.weight": np.zeros((8, 4), np.float32)}
    wrong_rank = snapshot.actor_weights | {"net.0.bias": np.zeros((4, 1), np.float32)}
    for weights, text in [
        (missing, "missing \\['net.2.bias'\\]"),
        (extra, "unexpected \\['net.4.weight'\\]"),
        (wrong_shape, "shape \\(8, 4\\); the receiving network needs \\(4, 8\\)"),
        (wrong_rank, "net.0.bias"),
    ]:
        payload = encode_policy(PolicySnapshot(1, weights, snapshot.observation_stats, snapshot.goal_stats))
        with pytest.raises(WeightMismatchError, match=text):
            decode_policy(payload, TASK, TEMPLATE)
    bad_stats = PolicySnapshot(1, snapshot.actor_weights, snapshot.goal_stats, snapshot.goal_stats)
    with pytest.raises(InvalidArrayError, match="observation_stats.mean has shape"):
        decode_policy(encode_policy(bad_stats), TASK, TEMPLATE)


def test_names_in_status_and_metrics() -> None:
    for bad in ("", "a/b", "x" * 65, "a b", "*"):
        with pytest.raises(InvalidValueError, match="status.service"):
            decode_status(changed(VALID["status"][0], service=bad))
    with pytest.raises(MalformedMessageError, match="metrics.instance"):
        decode_metrics(changed(VALID["metrics"][0], instance=3))
    with pytest.raises(InvalidValueError, match="has the name"):
        decode_metrics(changed(VALID["metrics"][0], values={"bad name": 1.0}))
    with pytest.raises(MalformedMessageError, match="metrics.values"):
        decode_metrics(changed(VALID["metrics"][0], values={"loss": "high"}))
    with pytest.raises(MalformedMessageError, match="must be a map"):
        decode_metrics(changed(VALID["metrics"][0], values=[1.0]))


def test_integers_are_accepted_for_float_fields() -> None:
    decoded = decode_curriculum(changed(VALID["curriculum"][0], epsilon=1, test_success=0), TASK)
    assert decoded.epsilon == 1.0 and isinstance(decoded.epsilon, float)


# ------------------------------------------------------------------------------------------------ keys


def test_key_layout() -> None:
    keys = Keys("push-s0_2")
    assert keys.root == "dcrl/push-s0_2"
    assert keys.episodes(3) == "dcrl/push-s0_2/episodes/3"
    assert keys.all_episodes == "dcrl/push-s0_2/episodes/*"
    assert keys.policy == "dcrl/push-s0_2/policy"
    assert keys.curriculum == "dcrl/push-s0_2/curriculum"
    assert keys.test_results == "dcrl/push-s0_2/test_results"
    assert keys.status("actor", "0") == "dcrl/push-s0_2/status/actor/0"
    assert keys.metrics("learner", "host-12") == "dcrl/push-s0_2/metrics/learner/host-12"
    assert keys.presence("curriculum", "0") == "dcrl/push-s0_2/presence/curriculum/0"
    assert keys.latest_query == "dcrl/push-s0_2/latest/*"
    assert keys.stop == "dcrl/push-s0_2/control/stop"


def test_keys_are_canonical_and_match_as_documented() -> None:
    keys = Keys("run1")
    every_key = [
        keys.episodes(0),
        keys.policy,
        keys.curriculum,
        keys.test_results,
        keys.status("actor", "1"),
        keys.metrics("actor", "1"),
        keys.presence("actor", "1"),
        keys.latest_policy,
        keys.latest_curriculum,
        keys.stop,
    ]
    everything = zenoh.KeyExpr(keys.everything)
    for key in every_key:
        assert str(zenoh.KeyExpr(key)) == key  # already canonical, no autocanonize needed
        assert everything.includes(zenoh.KeyExpr(key))
        assert not zenoh.KeyExpr(Keys("run2").everything).intersects(zenoh.KeyExpr(key))
        assert not zenoh.KeyExpr(Keys("run").everything).intersects(zenoh.KeyExpr(key))
    assert zenoh.KeyExpr(keys.all_episodes).includes(zenoh.KeyExpr(keys.episodes(12)))
    assert not zenoh.KeyExpr(keys.all_episodes).intersects(zenoh.KeyExpr(keys.policy))
    latest = zenoh.KeyExpr(keys.latest_query)
    assert latest.includes(zenoh.KeyExpr(keys.latest_policy)) and latest.includes(zenoh.KeyExpr(keys.latest_curriculum))
    assert not latest.intersects(zenoh.KeyExpr(keys.policy))
    assert zenoh.KeyExpr(keys.all_status).includes(zenoh.KeyExpr(keys.status("learner", "0")))
    assert not zenoh.KeyExpr(keys.all_status).intersects(zenoh.KeyExpr(keys.metrics("learner", "0")))
    assert zenoh.KeyExpr(keys.all_presence).includes(zenoh.KeyExpr(keys.presence("actor", "3")))


@pytest.mark.parametrize("name", ["", "a/b", "a*", "**", "$x", "@x", "a@b", "a b", "a.b", "x" * 65, "é", "a?b", "a#b"])
def test_invalid_run_names(name: str) -> None:
    with pytest.raises(InvalidKeyNameError, match="allowed: 1 to 64 characters"):
        Keys(name)


def test_invalid_service_and_instance_names_and_actor_ids() -> None:
    keys = Keys("r")
    with pytest.raises(InvalidKeyNameError, match="service"):
        keys.status("act/or", "0")
    with pytest.raises(InvalidKeyNameError, match="instance"):
        keys.presence("actor", "*")
    with pytest.raises(ConfigError, match="actor id"):
        keys.episodes(-1)
    with pytest.raises(ConfigError, match="actor id"):
        keys.episodes(True)


def test_parsing_received_keys() -> None:
    keys = Keys("r")
    assert keys.actor_id_of(keys.episodes(42)) == 42
    assert keys.actor_id_of(zenoh.KeyExpr(keys.episodes(0))) == 0  # type: ignore[arg-type]
    for bad in (
        "dcrl/r/episodes/",
        "dcrl/r/episodes/x",
        "dcrl/other/episodes/1",
        "dcrl/r/episodes/1/2",
        "dcrl/r/policy",
    ):
        with pytest.raises(InvalidKeyError):
            keys.actor_id_of(bad)
    assert keys.presence_of(keys.presence("learner", "0")) == ("learner", "0")
    with pytest.raises(InvalidKeyError):
        keys.presence_of("dcrl/r/presence/learner")


# ------------------------------------------------------------------------------------------------ session config


def settings_of(config: SessionConfig, environ: dict[str, str] | None = None) -> dict[str, Any]:
    zenoh_config = build_zenoh_config(config, environ or {})
    paths = ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled", "listen/exit_on_failure")
    return {path: json.loads(zenoh_config.get_json(path)) for path in paths}


def test_default_is_peer_on_loopback_without_multicast() -> None:
    assert settings_of(SessionConfig()) == {
        "mode": "peer",
        "listen/endpoints": ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0"],
        "connect/endpoints": ["tcp/127.0.0.1:7447"],
        "scouting/multicast/enabled": False,
        "listen/exit_on_failure": False,
    }
    assert settings_of(SessionConfig(loopback_port=9000))["connect/endpoints"] == ["tcp/127.0.0.1:9000"]


def test_client_router_and_explicit_endpoints() -> None:
    client = settings_of(SessionConfig(mode="client"))
    assert client["mode"] == "client" and client["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    router = settings_of(SessionConfig(mode="router", loopback_port=7500))
    assert router["mode"] == "router" and router["listen/endpoints"] == ["tcp/127.0.0.1:7500"]
    explicit = settings_of(SessionConfig(connect=("tcp/10.0.0.2:7447",), listen=["tcp/0.0.0.0:7448"]))
    assert explicit["connect/endpoints"] == ["tcp/10.0.0.2:7447"]
    assert explicit["listen/endpoints"] == ["tcp/0.0.0.0:7448"]
    assert explicit["listen/exit_on_failure"] is None  # zenoh's default: a listen that fails is an error
    multicast = settings_of(SessionConfig(multicast_scouting=True))
    assert multicast["scouting/multicast/enabled"] is True
    assert multicast["connect/endpoints"] == []  # multicast finds the peers; no loopback rendezvous
    timeout = build_zenoh_config(SessionConfig(mode="client", connect_timeout_ms=-1), {})
    assert json.loads(timeout.get_json("connect/timeout_ms")) == -1


def test_config_file_then_explicit_settings(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{
          // a json5 file as zenohd takes it
          mode: "client",
          connect: { endpoints: ["tcp/10.1.2.3:7447"] },
          scouting: { multicast: { enabled: true } },
          transport: { shared_memory: { enabled: false } },
        }"""
    )
    from_file = settings_of(SessionConfig(config_file=path))
    assert from_file["mode"] == "client"
    assert from_file["connect/endpoints"] == ["tcp/10.1.2.3:7447"]
    assert from_file["scouting/multicast/enabled"] is True
    overridden = SessionConfig(config_file=path, mode="peer", connect=("tcp/127.0.0.1:9001",), multicast_scouting=False)
    zenoh_config = build_zenoh_config(overridden, {})
    assert json.loads(zenoh_config.get_json("mode")) == "peer"
    assert json.loads(zenoh_config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9001"]
    assert json.loads(zenoh_config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zenoh_config.get_json("transport/shared_memory/enabled")) is False  # untouched file setting

    # $ZENOH_CONFIG is read when no file is given explicitly; an explicit file wins over it.
    assert settings_of(SessionConfig(), {"ZENOH_CONFIG": str(path)})["mode"] == "client"
    other = tmp_path / "other.json5"
    other.write_text('{ mode: "router" }')
    assert settings_of(SessionConfig(config_file=other), {"ZENOH_CONFIG": str(path)})["mode"] == "router"
    with pytest.raises(ConfigError, match="cannot load the zenoh config file"):
        build_zenoh_config(SessionConfig(config_file=tmp_path / "missing.json5"), {})
    (tmp_path / "bad.json5").write_text('{ mode: "bogus" }')
    with pytest.raises(ConfigError, match="bogus"):
        build_zenoh_config(SessionConfig(config_file=tmp_path / "bad.json5"), {})


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/127.0.0.1:7447", "udp/192.168.1.2:7447", "tls/zenoh.example.org:443", "quic/localhost:7447",
     "tcp/[::1]:7447", "tcp/0.0.0.0:0", "tcp/127.0.0.1:7447#iface=lo"],
)  # fmt: skip
def test_valid_endpoints(endpoint: str) -> None:
    assert check_endpoint(endpoint) == endpoint
    build_zenoh_config(SessionConfig(connect=(endpoint,)), {})


@pytest.mark.parametrize(
    "endpoint",
    ["127.0.0.1:7447", "tcp/127.0.0.1", "http/127.0.0.1:80", "tcp/127.0.0.1:99999", "tcp//x:1", "", "tcp/a b:1",
     "ws/127.0.0.1:80", "tcp/127.0.0.1:-1"],
)  # fmt: skip
def test_bad_endpoints(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="allowed"):
        SessionConfig(connect=(endpoint,))


def test_bad_session_settings() -> None:
    with pytest.raises(ConfigError, match="mode"):
        SessionConfig(mode="broker")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="list of endpoint strings"):
        SessionConfig(listen="tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="loopback_port"):
        SessionConfig(loopback_port=0)
    with pytest.raises(ConfigError, match="connect_timeout_ms"):
        SessionConfig(connect_timeout_ms=-5)


# ------------------------------------------------------------------------------------------------ real zenoh


@pytest.mark.process
def test_episode_over_zenoh_between_two_peer_sessions() -> None:
    keys, config = Keys("protocol-test"), SessionConfig(loopback_port=free_loopback_port())
    received: queue.Queue[bytes] = queue.Queue(maxsize=16)
    learner = open_session(config)
    try:
        actor = open_session(config)
        try:
            # The callback only enqueues: no decoding or Zenoh calls on Zenoh's thread.
            subscriber = learner.declare_subscriber(
                keys.all_episodes, lambda s: received.put_nowait(s.payload.to_bytes())
            )
            publisher = declare_publisher(actor, keys.episodes(1), EPISODE_QOS)
            deadline = time.monotonic() + 5.0
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            episode = fetch_episode()
            publisher.put(encode_episode(episode))
            assert_same(decode_episode(received.get(timeout=5.0), FETCH), episode)
            publisher.undeclare()
            subscriber.undeclare()
        finally:
            actor.close()
    finally:
        learner.close()


# A mesh node: opens a session, says "open", publishes its name on a status key, prints each other name it hears
# (once), and closes when its stdin closes.
_NODE = textwrap.dedent(
    """
    import queue, sys, threading, time
    from dcrl.protocol import Keys, SessionConfig, open_session
    name, port = sys.argv[1], int(sys.argv[2])
    keys, heard, names, closed = Keys("mesh-test"), set(), queue.Queue(), threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), closed.set()), daemon=True).start()
    with open_session(SessionConfig(loopback_port=port)) as session:
        session.declare_subscriber(keys.all_status, lambda s: names.put(str(s.key_expr).rsplit("/", 1)[1]))
        publisher = session.declare_publisher(keys.status("actor", name))
        print("open", flush=True)
        while not closed.is_set():
            publisher.put(b"hello")
            while not names.empty():
                other = names.get()
                if other != name and other not in heard:
                    heard.add(other)
                    print(other, flush=True)
            time.sleep(0.05)
    """
)


def test_default_config_meshes_processes_on_loopback_and_survives_the_rendezvous_holder(processes, tmp_path) -> None:
    """The documented default, in real processes: n0 opens first and holds the rendezvous port, n1 and n2 connect to
    it and find each other by gossip; after n0 has closed, n3 takes the port over and n1, n2 reconnect to it."""
    port, nodes = free_loopback_port(), {}

    def output(name: str) -> list[str]:
        return (tmp_path / f"{name}.log").read_text().split()

    def logs() -> str:
        return "\n".join(f"{name}: {' '.join(output(name))}" for name in nodes)

    def start(name: str) -> None:
        command = [sys.executable, "-c", _NODE, name, str(port)]
        nodes[name] = processes.start(command, log=tmp_path / f"{name}.log", stdin=subprocess.PIPE)

    def hears(name: str, *others: str) -> None:
        assert nodes[name].poll() is None, logs()
        wait_until(f"{name} to hear {others}", lambda: {"open", *others} <= set(output(name)), 120, logs)

    def close(name: str) -> None:
        nodes[name].stdin.close()
        assert nodes[name].wait(timeout=60) == 0, logs()

    start("n0")
    hears("n0")  # open: it holds the rendezvous port
    start("n1")
    start("n2")
    hears("n0", "n1", "n2")
    hears("n1", "n0", "n2")
    hears("n2", "n0", "n1")
    close("n0")
    start("n3")
    hears("n3", "n1", "n2")
    hears("n1", "n3")
    hears("n2", "n3")
    for name in ("n1", "n2", "n3"):
        close(name)
    heard = {name: sorted(set(output(name)) - {"open"}) for name in nodes}
    assert heard == {"n0": ["n1", "n2"], "n1": ["n0", "n2", "n3"], "n2": ["n0", "n1", "n3"], "n3": ["n1", "n2"]}


@pytest.mark.process
def test_open_session_failure_is_a_session_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config = SessionConfig(listen=(f"tcp/127.0.0.1:{taken.getsockname()[1]}",))
        with pytest.raises(SessionError, match="cannot open a zenoh session"):
            open_session(config).close()


# What importing the wire contract loads, in a fresh interpreter (the import contracts of pyproject.toml check the
# same statically; this checks the lazy package __init__ files too).
SIMULATOR_MODULES = ("mujoco", "gymnasium", "gymnasium_robotics")


def test_the_protocol_and_the_config_load_no_simulator(processes: ProcessOwner) -> None:
    # A fresh interpreter: this one has long since imported the envs for other tests.
    script = (
        "import sys\n"
        "import dcrl.core.config\n"
        "import dcrl.protocol\n"
        "from dcrl.core.envs import TASKS, TaskSpec, task_spec\n"
        "assert isinstance(task_spec('dcrl/FetchThrowBall-v0'), TaskSpec) and 'FetchPush-v4' in TASKS\n"
        f"print(' '.join(name for name in {SIMULATOR_MODULES!r} if name in sys.modules))\n"
    )
    result = processes.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"importing the protocol and the config loaded {result.stdout.strip()}"
