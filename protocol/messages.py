"""What travels on the wire besides the shared domain types: schema version, message kinds, limits and errors.

The domain types (`Episode`, `PolicySnapshot`, `CurriculumState`, `TestResult`) live in `dcrl.core.data` because the
serial trainer uses them without any wire; the messages that exist only between services (`Status`, `Metrics`, `Stop`)
live here. `protocol/codec.py` turns all of them into msgpack bytes and back; `protocol/README.md` is the full contract.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = 3
"""The one wire schema this code writes and accepts. Any change to any message's fields bumps it (README: versions)."""


class MessageKind(enum.StrEnum):
    """The `kind` field of every message; each key expression carries exactly one kind."""

    EPISODE = "episode"
    POLICY = "policy"
    CURRICULUM = "curriculum"
    TEST_RESULT = "test_result"
    STATUS = "status"
    METRICS = "metrics"
    STOP = "stop"
    CREDITS = "credits"


WeightTemplate = Mapping[str, tuple[int, ...]]
"""Tensor name -> shape of the actor network that will load the weights (its state_dict's names and shapes)."""


def weight_template(weights: Mapping[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    """The template of a set of weights, e.g. of `weights_to_numpy(Actor(...))` built with the run's config."""
    return {name: tuple(int(size) for size in array.shape) for name, array in weights.items()}


@dataclass(frozen=True)
class Limits:
    """Caps the decoders enforce before and while they parse, so a hostile or broken peer cannot exhaust memory."""

    max_payload_bytes: int = 64 * 1024 * 1024
    """Whole message; a 3 x 256 actor's weights are about 0.6 MB, a 50-step FetchPush episode about 7 KB."""
    max_array_elements: int = 16 * 1024 * 1024
    """Elements of any one array."""
    max_array_dims: int = 8
    max_goals: int = 10_000
    """Rows of `exploration_goals` and of `augmentation_goals` each."""
    max_weight_tensors: int = 256
    max_counters: int = 256
    """Entries of a Status's counters or a Metrics message's values."""
    max_actors: int = 4096
    """Actors in one credits message (the actors the learner heard from recently)."""
    max_text_chars: int = 1024
    """Any one string: names, dtype, stop reason."""

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"Limits.{name} = {value!r}; allowed: an integer > 0")


DEFAULT_LIMITS = Limits()


@dataclass(frozen=True)
class Status:
    """A service instance's periodic report: counters such as env_steps, episodes, updates, policy_lag, rejected."""

    service: str  # e.g. "actor", "learner", "curriculum"; a key chunk ([A-Za-z0-9_-])
    instance: str  # unique within the service, e.g. "0" or a hostname-pid; a key chunk
    wall_time: float  # seconds since the Unix epoch when the report was made
    counters: dict[str, float]  # name -> value; totals since start or current gauges, per the service's README


@dataclass(frozen=True)
class Metrics:
    """Scalar training metrics of one service instance at one point of the run (losses, Q values, rates)."""

    service: str
    instance: str
    env_steps: int  # the run's env steps the values belong to (the x axis of every plot)
    values: dict[str, float]


@dataclass(frozen=True)
class Credits:
    """Flow control, learner -> actors: per actor, the last episode received and how many wait to be inserted.

    An actor keeps at most a window of episodes in flight: published but not yet received, plus received but held
    back by the learner's samples-per-insert limiter. When the learner falls behind, the held episodes fill the
    window and the actor pauses. An episode that never arrives (dropped by a full inbox) is known as lost from the
    sequence numbers or, when it was the last one, after a timeout, so it can never stall an actor for good.
    """

    learner_incarnation: int  # a new one (a restarted learner) knows nothing of what the old one received
    received: dict[int, int]  # actor id -> sequence number of the last episode of that actor received
    pending: dict[int, int]  # actor id -> episodes of that actor received but not inserted yet


@dataclass(frozen=True)
class Stop:
    """Asks every service of the run to finish its current step, write what it must, and exit."""

    reason: str  # for the logs, e.g. "total_env_steps reached" or "interrupted by user"


class ProtocolError(ValueError):
    """A message or key that breaks the wire contract; the text says what is wrong and what is allowed.

    Receivers catch this one class, count the message as rejected and drop it; nothing else escapes a decoder.
    """


class MalformedMessageError(ProtocolError):
    """Not msgpack, not a map, or a field of the wrong type."""


class MissingFieldError(MalformedMessageError):
    """A field the message kind requires is absent."""


class UnknownFieldError(MalformedMessageError):
    """A field the message kind does not define is present (a newer schema must bump SCHEMA_VERSION)."""


class UnsupportedVersionError(ProtocolError):
    """`schema_version` is not the one this code speaks."""


class WrongKindError(ProtocolError):
    """`kind` is not the kind this decoder (and this key) carries."""


class InvalidArrayError(ProtocolError):
    """An array field with a bad encoding, dtype, shape or byte count."""


class WeightMismatchError(InvalidArrayError):
    """Policy weights whose names or shapes differ from the receiving network's template."""


class InvalidValueError(ProtocolError):
    """A value of the right type outside what the contract allows."""


class NonFiniteValueError(InvalidValueError):
    """NaN or infinity in a number or an array."""


class OutOfRangeError(InvalidValueError):
    """A number or array element outside its allowed range (epsilon, success, versions, goals, actions)."""


class TooLargeError(ProtocolError):
    """The payload, an array, a string or a collection exceeds its cap in `Limits`."""


class InvalidKeyError(ProtocolError):
    """A received key expression that does not have the layout of `protocol.keys`."""
