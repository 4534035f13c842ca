"""A run as its services' status messages tell it: which services are there, what they count, and whether the run is
healthy. Pure: statuses in, rows and a verdict out; how the statuses arrived (Zenoh) is the caller's business.

`dcrl train`'s progress rows (dcrl/app/launch.py) and `dcrl status` (dcrl/app/monitor.py) both read a run through the
functions here, so they agree on what "there" means (`present`), which learner counts (`newest`, never a sum of a
crashed learner and its successor), what a restart is (`restarts`), what is rejected, lost and stalled.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from dcrl.protocol import Service, Status

PRESENT_SECONDS = 5.0
"""An instance is there while its newest status is at most this old: services report about once a second, so an
instance that missed five reports is gone (a crashed actor drops out of the count)."""

RATE_SECONDS = 10.0
"""The span the rates of `dcrl status` are measured over: the oldest status of an instance within it to the newest."""

REQUIRED_SERVICES: tuple[str, ...] = (Service.LEARNER.value, Service.CURRICULUM.value, Service.ACTOR.value)
"""A run needs all three; a launcher is there only in an embedded run (`dcrl train`)."""

SERVICE_ORDER: tuple[str, ...] = (*REQUIRED_SERVICES, Service.LAUNCHER.value)

State = Literal["ok", "missing", "stalled"]

ByInstance = Mapping[tuple[str, str], Status]
"""Kept statuses by (service, instance): the newest of each, or the oldest."""


# --- the rules the launcher and `dcrl status` share ----------------------------------------------------------------


def present(statuses: Iterable[Status], service: str, now: float) -> list[Status]:
    """The instances of `service` whose newest status (`statuses` holds one per instance) is recent at `now`."""
    recent = now - PRESENT_SECONDS
    return [status for status in statuses if status.service == service and status.wall_time >= recent]


def newest(statuses: Iterable[Status]) -> Status | None:
    """The most recent of `statuses`. For the learner: a crashed learner's last status stays recent for a while after
    its successor reports, and the two count from different points (the successor from the checkpoint), so the
    newest one alone is the learner, never their sum."""
    return max(statuses, key=lambda status: status.wall_time, default=None)


def replaced_actors(statuses: Iterable[Status]) -> int:
    """Rollout processes that their actor group's supervisor restarted after a crash: each reports under an id of its
    own with `restarted` set, so every such instance ever seen is one restart."""
    return sum(1 for status in statuses if status.service == Service.ACTOR and status.counters.get("restarted"))


def restarts(statuses: Iterable[Status], supervised: int | None = None) -> int:
    """Restarts of the run: of crashed services by the launcher's supervisor (`supervised`, else what the newest
    launcher status reports; 0 without a launcher) plus the replaced rollout processes."""
    seen = list(statuses)
    if supervised is None:
        launcher = newest(status for status in seen if status.service == Service.LAUNCHER)
        supervised = int(launcher.counters.get("restarts", 0.0)) if launcher is not None else 0
    return supervised + replaced_actors(seen)


def rejected(statuses: Iterable[Status]) -> int:
    """Messages that the instances refused to decode, each instance's own count summed."""
    return int(sum(status.counters.get("rejected", 0.0) for status in statuses))


def lost_episodes(learner: Status | None) -> int:
    """The learner counts every gap in an actor's sequence numbers, the written-off episodes too once the actor
    publishes again: its count alone is the number lost."""
    return int(learner.counters.get("episodes_lost", 0.0)) if learner is not None else 0


def stalled_seconds(learner: Status | None) -> float:
    """How long the learner has inserted nothing beyond what it tolerates (its own verdict); 0: not stalled."""
    return max(float(learner.counters.get("stalled_seconds", 0.0)), 0.0) if learner is not None else 0.0


def per_second(count: float, previous: float, elapsed: float) -> float | None:
    """The rate of a count since `previous`; None when it fell (a learner restarted from its checkpoint counts from
    there again) or no time passed, so a restart shows as unknown rather than as a negative rate."""
    return None if count < previous or elapsed <= 0 else (count - previous) / elapsed


# --- the statuses `dcrl status` keeps ------------------------------------------------------------------------------


@dataclass
class StatusLog:
    """Per instance, its statuses of the latest `RATE_SECONDS`: the newest says what it is, the oldest what the
    rates are measured from. An instance that stops reporting keeps its newest status, so it shows as gone."""

    seconds: float = RATE_SECONDS
    by_instance: dict[tuple[str, str], deque[Status]] = field(default_factory=dict)

    def add(self, status: Status) -> None:
        kept = self.by_instance.setdefault((status.service, status.instance), deque())
        if kept and status.wall_time < kept[-1].wall_time:
            return  # an older report arriving late says nothing new
        kept.append(status)
        while len(kept) > 2 and kept[1].wall_time <= status.wall_time - self.seconds:
            kept.popleft()

    def newest(self) -> dict[tuple[str, str], Status]:
        return {key: kept[-1] for key, kept in self.by_instance.items()}

    def oldest(self) -> dict[tuple[str, str], Status]:
        return {key: kept[0] for key, kept in self.by_instance.items()}


# --- rows and verdict ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServiceRow:
    """One service of a run, all its instances together (None: not known, shown as '-')."""

    service: str
    instances: int  # reporting now (`present`)
    seen: int  # every instance heard from
    last_seen_seconds: float | None  # since the newest status of any instance; None never heard from
    env_steps: int | None  # the learner's (inserted), or the actors' summed (played)
    env_steps_per_second: float | None
    policy_version: int | None  # the learner's newest, or the oldest an actor acts with
    policy_lag: float | None  # the learner's mean over the open epoch, or versions the oldest actor is behind
    rejected: int  # summed over every instance heard from
    lost: int | None  # episodes the learner counts lost (the learner's row only)
    restarts: int  # the launcher's supervisor's (its row), or the replaced rollout processes (the actors')
    stalled_seconds: float  # the learner's; 0 not stalled
    state: State

    @property
    def present(self) -> bool:
        return self.instances > 0


@dataclass(frozen=True)
class RunView:
    """Every service of a run, and the verdict: healthy when every needed service is there and nothing stalls."""

    run: str
    services: tuple[ServiceRow, ...]
    restarts: int
    problems: tuple[str, ...]  # "learner missing", "learner stalled 42 s: no episode inserted"

    @property
    def healthy(self) -> bool:
        return not self.problems

    def to_json(self) -> dict[str, Any]:
        """The view as one JSON object: `healthy`, `problems`, `restarts` and a `services` list of their fields."""
        rows = [{"service": row.service, "present": row.present, **_row_fields(row)} for row in self.services]
        return {"run": self.run, "healthy": self.healthy, "problems": list(self.problems),
                "restarts": self.restarts, "services": rows}  # fmt: skip


def _row_fields(row: ServiceRow) -> dict[str, Any]:
    fields = dict(row.__dict__)
    del fields["service"]
    return fields


def _rate(newest: Status, oldest: Status | None) -> float | None:
    if oldest is None or oldest is newest:
        return None
    steps = newest.counters.get("env_steps", 0.0), oldest.counters.get("env_steps", 0.0)
    return per_second(*steps, newest.wall_time - oldest.wall_time)


Counts = tuple[int | None, float | None, int | None, float | None]
"""A row's env steps, env steps per second, policy version and policy lag (None: not known)."""


def learner_counts(learner: Status, oldest: Status | None) -> Counts:
    """The learner's inserted env steps and their rate, its newest policy version and mean lag over the open epoch."""
    version = int(learner.counters["policy_version"]) if "policy_version" in learner.counters else None
    return (
        int(learner.counters.get("env_steps", 0.0)),
        _rate(learner, oldest),
        version,
        learner.counters.get("policy_lag"),
    )


def actor_counts(here: list[Status], oldest: ByInstance, learner: Status | None) -> Counts:
    """The actors' played env steps and rate summed, and the oldest policy one acts with and how far behind it is."""
    env_steps = int(sum(status.counters.get("env_steps", 0.0) for status in here))
    rates = [rate for status in here if (rate := _rate(status, oldest.get((status.service, status.instance))))
             is not None]  # fmt: skip
    # -1: an actor still waiting for its first policy.
    versions = [int(s.counters["policy_version"]) for s in here if s.counters.get("policy_version", -1.0) >= 0]
    version = min(versions) if versions else None
    newest_version = learner.counters.get("policy_version") if learner is not None else None
    lag = max(newest_version - version, 0.0) if newest_version is not None and version is not None else None
    return env_steps, sum(rates) if rates else None, version, lag


def service_row(service: str, newest_by_instance: ByInstance, oldest_by_instance: ByInstance, now: float) -> ServiceRow:
    """The row of `service` from the newest and the oldest kept status of each instance."""
    everyone = list(newest_by_instance.values())
    heard = [status for status in everyone if status.service == service]
    here = present(heard, service, now)
    latest = newest(heard)
    learner = newest(present(everyone, Service.LEARNER, now))
    counts: Counts = (None, None, None, None)
    if service == Service.LEARNER and learner is not None:
        counts = learner_counts(learner, oldest_by_instance.get((learner.service, learner.instance)))
    elif service == Service.ACTOR and here:
        counts = actor_counts(here, oldest_by_instance, learner)
    env_steps, rate, version, lag = counts
    stalled = stalled_seconds(learner) if service == Service.LEARNER else 0.0
    missing = not here and (service in REQUIRED_SERVICES or bool(heard))
    state: State = "missing" if missing else "stalled" if stalled > 0 else "ok"
    if service == Service.ACTOR:
        service_restarts = replaced_actors(heard)
    elif service == Service.LAUNCHER and latest is not None:
        service_restarts = int(latest.counters.get("restarts", 0.0))
    else:
        service_restarts = 0
    return ServiceRow(
        service=service,
        instances=len(here),
        seen=len(heard),
        last_seen_seconds=max(now - latest.wall_time, 0.0) if latest is not None else None,
        env_steps=env_steps,
        env_steps_per_second=rate,
        policy_version=version,
        policy_lag=lag,
        rejected=rejected(heard),
        lost=lost_episodes(learner) if service == Service.LEARNER and learner is not None else None,
        restarts=service_restarts,
        stalled_seconds=stalled,
        state=state,
    )


def run_view(run: str, newest_by_instance: ByInstance, oldest_by_instance: ByInstance, now: float) -> RunView:
    """The run at `now`: a row for each needed service and for every other service heard from, then the verdict."""
    heard = {status.service for status in newest_by_instance.values()}
    names = [*SERVICE_ORDER, *sorted(heard - set(SERVICE_ORDER))]
    rows = tuple(
        service_row(name, newest_by_instance, oldest_by_instance, now)
        for name in names
        if name in REQUIRED_SERVICES or name in heard
    )
    problems = [f"{row.service} missing" for row in rows if row.state == "missing"]
    problems += [f"{row.service} stalled {row.stalled_seconds:.0f} s: no episode inserted"
                 for row in rows if row.state == "stalled"]  # fmt: skip
    return RunView(run, rows, restarts(newest_by_instance.values()), tuple(problems))
