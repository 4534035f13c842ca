"""Key expressions of one run: everything lives under `dcrl/<run>/`, so runs sharing a Zenoh network never mix.

| key                                        | message         | publisher            | subscribers          |
|--------------------------------------------|-----------------|----------------------|----------------------|
| dcrl/<run>/episodes/<actor_id>             | episode         | each actor           | learner, curriculum  |
| dcrl/<run>/policy                          | policy          | learner              | actors               |
| dcrl/<run>/curriculum                      | curriculum      | curriculum           | actors, learner      |
| dcrl/<run>/test_results                    | test_result     | learner (evaluation) | curriculum           |
| dcrl/<run>/status/<service>/<instance>     | status          | every service        | launcher, monitors   |
| dcrl/<run>/metrics/<service>/<instance>    | metrics         | learner (per epoch)  | launcher, loggers    |
| dcrl/<run>/presence/<service>/<instance>   | liveliness token| every service        | liveliness listeners |
| dcrl/<run>/presence/learner/incarnation-<n>| liveliness token| learner              | actors               |
| dcrl/<run>/latest/policy                   | policy (reply)  | learner's queryable  | late joiners' get    |
| dcrl/<run>/latest/curriculum               | curriculum (rep)| curriculum's queryab.| late joiners' get    |
| dcrl/<run>/control/stop                    | stop            | launcher, any user   | every service        |
| dcrl/<run>/credits                         | credits         | learner              | actors               |

A late joiner sends one `get` on `latest_query` (`dcrl/<run>/latest/*`) and receives the newest policy and
curriculum state at once, one reply per queryable. protocol/README.md has the full contract.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from dcrl.core.errors import ConfigError

from .messages import InvalidKeyError

PREFIX = "dcrl"
"""First chunk of every key of this project."""

# One chunk of a key expression: no "/", no wildcards "*" and "**", no "$" (sub-chunk wildcard), no "#" or "?"
# (selector syntax), and no leading "@" (verbatim chunks that `**` never matches); 64 characters keep keys short.
_CHUNK = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ALLOWED = "1 to 64 characters of A-Z a-z 0-9 _ -"
_INCARNATION_PREFIX = "incarnation-"


class InvalidKeyNameError(ConfigError):
    """A run, service or instance name that cannot be one chunk of a key expression."""


class Service(enum.StrEnum):
    """The services of a run, as they name themselves in status, metrics and presence keys."""

    ACTOR = "actor"
    LEARNER = "learner"
    CURRICULUM = "curriculum"
    LAUNCHER = "launcher"


def check_chunk(what: str, value: str) -> str:
    """`value` if it can be one key chunk, else InvalidKeyNameError naming `what` and the allowed characters."""
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise InvalidKeyNameError(
            f"{what} {value!r} cannot be part of a Zenoh key; allowed: {_ALLOWED} "
            "(no '/', '*', '$', '@', '#', '?', spaces or dots)"
        )
    return value


@dataclass(frozen=True)
class Keys:
    """All key expressions of run `run`; building one with an invalid name raises InvalidKeyNameError."""

    run: str

    def __post_init__(self) -> None:
        check_chunk("run name", self.run)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run}"

    @property
    def everything(self) -> str:
        """Every data key of the run (for recorders and debugging subscribers)."""
        return f"{self.root}/**"

    # --- data flow -----------------------------------------------------------------------------------------------

    def episodes(self, actor_id: int) -> str:
        """Where actor `actor_id` publishes its episodes."""
        if isinstance(actor_id, bool) or not isinstance(actor_id, int) or actor_id < 0:
            raise InvalidKeyNameError(f"actor id {actor_id!r}; allowed: an integer >= 0")
        return f"{self.root}/episodes/{actor_id}"

    @property
    def all_episodes(self) -> str:
        """What the learner and the curriculum subscribe to: the episodes of every actor."""
        return f"{self.root}/episodes/*"

    def actor_id_of(self, key: str) -> int:
        """The actor id in a received episodes key; InvalidKeyError if the key is not one of this run's episode keys."""
        prefix = f"{self.root}/episodes/"
        suffix = str(key)[len(prefix) :] if str(key).startswith(prefix) else ""
        if not suffix.isdigit() or not suffix.isascii() or len(suffix) > 18:
            raise InvalidKeyError(f"{key!r} is not an episodes key of run {self.run!r}; allowed: {prefix}<actor_id>")
        return int(suffix)

    @property
    def policy(self) -> str:
        """Learner -> actors: a PolicySnapshot (weights and normalizer statistics) after every broadcast."""
        return f"{self.root}/policy"

    @property
    def curriculum(self) -> str:
        """Curriculum -> actors and learner: exploration goals, epsilon and augmentation goals after every refit."""
        return f"{self.root}/curriculum"

    @property
    def test_results(self) -> str:
        """Learner -> curriculum: test success of the deterministic policy after each epoch (the learner evaluates)."""
        return f"{self.root}/test_results"

    @property
    def credits(self) -> str:
        """Learner -> actors: episodes inserted per actor, the flow control that pauses actors that run ahead."""
        return f"{self.root}/credits"

    # --- late joiners ----------------------------------------------------------------------------------------------

    @property
    def latest_policy(self) -> str:
        """The learner's queryable: replies with its newest PolicySnapshot."""
        return f"{self.root}/latest/policy"

    @property
    def latest_curriculum(self) -> str:
        """The curriculum's queryable: replies with its newest CurriculumState."""
        return f"{self.root}/latest/curriculum"

    @property
    def latest_query(self) -> str:
        """The selector a late joiner `get`s to receive the newest policy and curriculum state in one query."""
        return f"{self.root}/latest/*"

    # --- monitoring and control ----------------------------------------------------------------------------------

    def status(self, service: str, instance: str) -> str:
        return f"{self.root}/status/{check_chunk('service', service)}/{check_chunk('instance', instance)}"

    @property
    def all_status(self) -> str:
        return f"{self.root}/status/**"

    def metrics(self, service: str, instance: str) -> str:
        return f"{self.root}/metrics/{check_chunk('service', service)}/{check_chunk('instance', instance)}"

    @property
    def all_metrics(self) -> str:
        return f"{self.root}/metrics/**"

    def presence(self, service: str, instance: str) -> str:
        """The liveliness token a service instance declares for as long as it runs."""
        return f"{self.root}/presence/{check_chunk('service', service)}/{check_chunk('instance', instance)}"

    @property
    def all_presence(self) -> str:
        return f"{self.root}/presence/**"

    def presence_of(self, key: str) -> tuple[str, str]:
        """(service, instance) of a received presence key; InvalidKeyError if it is not one of this run's."""
        prefix = f"{self.root}/presence/"
        parts = str(key)[len(prefix) :].split("/") if str(key).startswith(prefix) else []
        if len(parts) != 2 or not all(_CHUNK.fullmatch(part) for part in parts):
            raise InvalidKeyError(
                f"{key!r} is not a presence key of run {self.run!r}; allowed: {prefix}<service>/<instance>"
            )
        return parts[0], parts[1]

    def learner_incarnation(self, incarnation: int) -> str:
        """The liveliness token a learner declares for its incarnation `incarnation` for as long as it runs: the
        actors follow the policies of the newest incarnation that is there (protocol/README.md, `policy`)."""
        if isinstance(incarnation, bool) or not isinstance(incarnation, int) or incarnation < 0:
            raise InvalidKeyNameError(f"learner incarnation {incarnation!r}; allowed: an integer >= 0")
        return f"{self.root}/presence/learner/{_INCARNATION_PREFIX}{incarnation}"

    @property
    def learner_presence(self) -> str:
        """Every learner instance's presence and incarnation tokens."""
        return f"{self.root}/presence/learner/*"

    def incarnation_of(self, key: str) -> int | None:
        """The incarnation in a learner incarnation token's key; None for any other key (another presence token)."""
        prefix = f"{self.root}/presence/learner/{_INCARNATION_PREFIX}"
        digits = str(key)[len(prefix) :] if str(key).startswith(prefix) else ""
        if not digits.isdigit() or not digits.isascii() or len(digits) > 18:
            return None
        return int(digits)

    @property
    def stop(self) -> str:
        """Control: a Stop message here ends every service of the run."""
        return f"{self.root}/control/stop"
