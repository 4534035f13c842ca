"""Samples-per-insert rate limiting with the semantics of Reverb's `SampleToInsertRatio`, as pure counting.

Reverb's limiter has two stages. While fewer than `min_size_to_sample` items have been inserted, inserts are free and
sampling is blocked. After that it holds the "error"

    error = (inserts - min_size_to_sample) * samples_per_insert - samples

within +-error_buffer: an insert that would push the error above +error_buffer must wait (the learner is behind),
a sample that would push it below -error_buffer must wait (the actors are behind). In Reverb's own terms, with
diff = inserts * samples_per_insert - samples and offset = min_size_to_sample * samples_per_insert:

    can_sample(n): inserts >= min_size_to_sample and diff - n >= offset - error_buffer
    can_insert(n): inserts + n <= min_size_to_sample or diff + n * samples_per_insert <= offset + error_buffer

Here nothing blocks: the caller asks `can_insert`/`can_sample`, waits however it likes, and reports what it did
with `insert`/`sample`. Items are transitions; Reverb's deletes are not counted, since the replay ring never holds
fewer than `min_size_to_sample` transitions once it has held them (its capacity must be at least that).

Calls move in chunks (an episode of T inserts, a batch of B samples), so the window must fit one chunk of each or
the two sides can block each other: choose error_buffer >= (B + T * samples_per_insert) / 2 in that case.
"""

from __future__ import annotations

import math

from dcrl.core.config import RunConfig


class SamplesPerInsertLimiter:
    def __init__(self, samples_per_insert: float, min_size_to_sample: int, error_buffer: float) -> None:
        if not (math.isfinite(samples_per_insert) and samples_per_insert > 0):
            raise ValueError(f"samples_per_insert = {samples_per_insert}; it must be a finite number > 0")
        if min_size_to_sample < 1:
            raise ValueError(f"min_size_to_sample = {min_size_to_sample}; it must be an integer >= 1")
        # Reverb refuses windows narrower than one item's worth of samples on either side: they can deadlock.
        smallest = max(1.0, samples_per_insert)
        if not error_buffer >= smallest:
            raise ValueError(
                f"error_buffer = {error_buffer} is too small for samples_per_insert = {samples_per_insert}: "
                f"it must be >= max(1, samples_per_insert) = {smallest}, or inserts and samples can block each other"
            )
        self.samples_per_insert = samples_per_insert
        self.min_size_to_sample = min_size_to_sample
        self.error_buffer = error_buffer
        offset = samples_per_insert * min_size_to_sample
        self.min_diff = offset - error_buffer
        self.max_diff = offset + error_buffer
        self.inserts = 0
        self.samples = 0

    @property
    def error(self) -> float:
        """(inserts - min_size_to_sample) * samples_per_insert - samples: > 0 the learner is behind, < 0 ahead."""
        return (self.inserts - self.min_size_to_sample) * self.samples_per_insert - self.samples

    def can_insert(self, n: int = 1) -> bool:
        _check_count("can_insert", n)
        if self.inserts + n <= self.min_size_to_sample:
            return True  # stage 1: filling up to the minimum size is never limited
        return (self.inserts + n) * self.samples_per_insert - self.samples <= self.max_diff

    def can_sample(self, n: int = 1) -> bool:
        _check_count("can_sample", n)
        if self.inserts < self.min_size_to_sample:
            return False
        return self.inserts * self.samples_per_insert - self.samples - n >= self.min_diff

    def insert(self, n: int = 1) -> None:
        """Record n inserted items (the caller checked `can_insert` or chose to exceed the window)."""
        _check_count("insert", n)
        self.inserts += n

    def sample(self, n: int = 1) -> None:
        """Record n sampled items (the caller checked `can_sample` or chose to exceed the window)."""
        _check_count("sample", n)
        self.samples += n

    def updates_owed(self, batch_size: int) -> int:
        """Updates of batch_size samples that bring the error to [0, batch_size): the serial trainer's schedule.

        Zero before min_size_to_sample items are in. Afterwards total samples track
        (inserts - min_size_to_sample) * samples_per_insert, Reverb's zero-error line, so the warm-up inserts are
        never "owed" samples (with the defaults, 100 x 102.4 samples = 40 updates of 256 fewer over a run) and
        sampling that many is always allowed by `can_sample`.
        """
        _check_count("updates_owed", batch_size)
        if self.inserts < self.min_size_to_sample:
            return 0
        # The tiny slack absorbs rounding in products like 50 * 102.4 so an exactly owed update is not lost.
        return max(0, math.floor(self.error / batch_size + 1e-9))

    def state_dict(self) -> dict[str, int | float]:
        return {
            "samples_per_insert": self.samples_per_insert,
            "min_size_to_sample": self.min_size_to_sample,
            "error_buffer": self.error_buffer,
            "inserts": self.inserts,
            "samples": self.samples,
        }

    def load_state_dict(self, state: dict[str, int | float]) -> None:
        settings = (state["samples_per_insert"], state["min_size_to_sample"], state["error_buffer"])
        if settings != (self.samples_per_insert, self.min_size_to_sample, self.error_buffer):
            raise ValueError(
                f"rate limiter checkpoint has samples_per_insert, min_size_to_sample, error_buffer = {settings}; "
                f"this limiter has {(self.samples_per_insert, self.min_size_to_sample, self.error_buffer)}"
            )
        self.inserts = int(state["inserts"])
        self.samples = int(state["samples"])


def _check_count(what: str, n: int) -> None:
    if n < 1:
        raise ValueError(f"{what}({n}): the count of items must be >= 1")


def run_rate_limiter(config: RunConfig) -> SamplesPerInsertLimiter:
    """The limiter of a run, serial or distributed alike.

    Its error buffer is one episode's samples plus one batch. The learner trains only the updates it is owed (never
    ahead of the samples-per-insert line), and the limiter lets an episode in once the learner is within one batch of
    that line, so the error stays in [0, one episode's samples + one batch): the ratio never drifts by more than one
    episode, whatever the speeds of actors and learner.
    """
    ratio = config.schedule.samples_per_insert
    window = config.task.max_episode_steps * ratio + config.ddpg.batch_size
    return SamplesPerInsertLimiter(ratio, config.schedule.min_replay_transitions, window)
