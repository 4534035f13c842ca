"""Which policy an actor follows: the rule as a pure function of the policy's order, the one in use, the learner
incarnations that are there and the clock; the actor feeds it at its Zenoh edge.

A policy's (`incarnation`, `version`) orders it (protocol/README.md, `policy`), but a stranger can put any pair on
the policy key of a plain router. Two things bound what a forged pair can do. An incarnation is a learner's start in
milliseconds since the Unix epoch, so one further ahead of this machine's clock than `MAX_CLOCK_SKEW_MS` cannot be
true: it is refused. And a learner declares a liveliness token for its incarnation for as long as it runs
(`Keys.learner_incarnation`): while the newest such incarnation is there, its policies are followed whatever order
another message claimed, and nothing else replaces them, so a forged pair is superseded at that learner's next
broadcast and a restarted learner is followed at its first.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

MAX_CLOCK_SKEW_MS = 10 * 60 * 1000
"""How far a learner's clock may run ahead of an actor's: ten minutes, far beyond what NTP leaves between machines."""


class Verdict(enum.Enum):
    FOLLOW = "follow"
    """Act with it from now on."""
    KEEP = "keep"
    """Keep the policy in use: the new one is older, or not the live learner's while the live learner's is in use."""
    FUTURE = "future"
    """Refuse it: its incarnation lies further in the future than any clock skew explains."""


def credible(incarnation: int, now_ms: int, max_skew_ms: int = MAX_CLOCK_SKEW_MS) -> bool:
    """Whether a learner could have started at `incarnation` (ms since the epoch) by `now_ms` on this clock."""
    return incarnation <= now_ms + max_skew_ms


def live_learner(live: Iterable[int], now_ms: int, max_skew_ms: int = MAX_CLOCK_SKEW_MS) -> int | None:
    """The newest credible incarnation among those whose tokens are there; None when no learner is known to be."""
    credible_ones = [incarnation for incarnation in live if credible(incarnation, now_ms, max_skew_ms)]
    return max(credible_ones) if credible_ones else None


def policy_verdict(
    incoming: tuple[int, int],
    current: tuple[int, int],
    live: Iterable[int],
    now_ms: int,
    max_skew_ms: int = MAX_CLOCK_SKEW_MS,
) -> Verdict:
    """What to do with a policy of order `incoming` (incarnation, version) while `current` is in use ((-1, -1):
    none yet), given the incarnations whose tokens are there (`live`) and this machine's clock `now_ms`."""
    if not credible(incoming[0], now_ms, max_skew_ms):
        return Verdict.FUTURE
    leader = live_learner(live, now_ms, max_skew_ms)
    if leader is not None:
        if incoming[0] == leader:
            # Whatever its version: a stranger's higher version of this incarnation lasts until its next broadcast.
            return Verdict.FOLLOW
        if current[0] == leader:
            return Verdict.KEEP
    # No live learner's policy is at stake (none is known to be there, or it has not broadcast yet): newest first.
    return Verdict.FOLLOW if incoming >= current else Verdict.KEEP
