"""The metrics of a run: the row metrics.csv holds for each evaluation epoch, the running sums an epoch's row is
made from, the windows of updates TensorBoard plots, and the env steps at which the next epoch ends.

`dcrl.core.runs.RunFolder` writes the rows and the windows; `dcrl.core.runs.read_metrics` reads the rows back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from typing import Any


@dataclass(frozen=True)
class EpochMetrics:
    """What a user watches: one row of metrics.csv per evaluation."""

    env_steps: int
    episodes: int
    updates: int
    wall_seconds: float
    test_success: float
    train_success: float
    epsilon: float
    exploration_fraction: float
    policy_lag: float
    critic_loss: float
    actor_loss: float
    mean_q: float
    episodes_per_second: float
    updates_per_second: float

    def as_row(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in METRIC_COLUMNS}

    @classmethod
    def from_row(cls, row: dict[str, float]) -> EpochMetrics:
        integers = {"env_steps", "episodes", "updates"}
        values: dict[str, Any] = {
            name: int(row[name]) if name in integers else float(row[name]) for name in METRIC_COLUMNS
        }
        return cls(**values)


METRIC_COLUMNS = [f.name for f in fields(EpochMetrics)]


@dataclass
class EpochTally:
    """Running sums over one epoch, turned into an `EpochMetrics` row at its evaluation."""

    started: float = field(default_factory=time.perf_counter)
    episodes: int = 0
    successes: int = 0
    explorations: int = 0
    policy_lag: int = 0
    lag_episodes: int = 0  # episodes whose lag is known: acted on weights of the current learner incarnation
    updates: int = 0
    critic_loss: float = 0.0
    actor_loss: float = 0.0
    mean_q: float = 0.0

    def add_episode(self, success: bool, exploration: bool, policy_lag: int | None) -> None:
        """`policy_lag` None: unknown (the weights came from an earlier learner incarnation: versions incomparable)."""
        self.episodes += 1
        self.successes += int(success)
        self.explorations += int(exploration)
        if policy_lag is not None:
            self.policy_lag += policy_lag
            self.lag_episodes += 1

    def add_update(self, critic_loss: float, actor_loss: float, mean_q: float, updates: int = 1) -> None:
        """Add a block of `updates` updates whose losses and Q have these means (`Learner.update_many`'s result)."""
        self.updates += updates
        self.critic_loss += critic_loss * updates
        self.actor_loss += actor_loss * updates
        self.mean_q += mean_q * updates

    def state_dict(self) -> dict[str, float]:
        """The sums so far and the epoch's elapsed seconds (a resumed epoch's rates count only time spent on it)."""
        sums = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "started"}
        return {**sums, "elapsed": time.perf_counter() - self.started}

    @classmethod
    def from_state(cls, state: dict[str, float]) -> EpochTally:
        # Checkpoints written before lag_episodes existed knew the lag of every episode.
        state = {"lag_episodes": state["episodes"], **state}
        values = {f.name: state[f.name] for f in fields(cls) if f.name != "started"}
        integers = {"episodes", "successes", "explorations", "policy_lag", "lag_episodes", "updates"}
        typed: dict[str, Any] = {name: int(v) if name in integers else float(v) for name, v in values.items()}
        tally = cls(**typed)
        tally.started = time.perf_counter() - float(state["elapsed"])
        return tally

    @property
    def mean_policy_lag(self) -> float:
        return _mean(self.policy_lag, self.lag_episodes)

    def close(
        self, env_steps: int, episodes: int, updates: int, run_seconds: float, test_success: float, epsilon: float
    ) -> EpochMetrics:
        epoch_seconds = max(time.perf_counter() - self.started, 1e-9)
        return EpochMetrics(
            env_steps=env_steps,
            episodes=episodes,
            updates=updates,
            wall_seconds=round(run_seconds, 3),
            test_success=test_success,
            train_success=_mean(self.successes, self.episodes),
            epsilon=epsilon,
            exploration_fraction=_mean(self.explorations, self.episodes),
            policy_lag=self.mean_policy_lag,
            critic_loss=_mean(self.critic_loss, self.updates),
            actor_loss=_mean(self.actor_loss, self.updates),
            mean_q=_mean(self.mean_q, self.updates),
            episodes_per_second=self.episodes / epoch_seconds,
            updates_per_second=self.updates / epoch_seconds,
        )


def _mean(total: float, count: int) -> float:
    return total / count if count else 0.0


@dataclass(frozen=True)
class UpdateWindow:
    """The means of a window of consecutive updates, for TensorBoard (`updates/...` at global step `last_update`)."""

    first_update: int
    """The learner's updates before the window."""
    last_update: int
    """The learner's updates at its end."""
    critic_loss: float
    actor_loss: float
    mean_q: float
    updates_per_second: float
    """The window's updates per wall second from its start to its end (everything in between counted, as in
    metrics.csv's updates_per_second: the rate a run progresses at, not the bare rate of the updates)."""

    def scalars(self) -> dict[str, float]:
        return {
            "critic_loss": self.critic_loss,
            "actor_loss": self.actor_loss,
            "mean_q": self.mean_q,
            "updates_per_second": self.updates_per_second,
        }


class UpdateWindowTally:
    """Sums over the open window of updates; `add` closes it once it holds `every` updates or more.

    The windows end only between two bulks of updates (a bulk's losses reach the host as one mean), so a window
    holds at least `every` updates: at most one log per `every` updates, whatever the bulks' sizes.
    """

    def __init__(self, first_update: int, every: int) -> None:
        if every < 1:
            raise ValueError(f"an update window needs every >= 1 updates, got {every}")
        self.every = every
        self._start(first_update)

    def _start(self, first_update: int) -> None:
        self.first_update = first_update
        self.started = time.perf_counter()
        self.tally = EpochTally(started=self.started)

    def add(self, critic_loss: float, actor_loss: float, mean_q: float, updates: int) -> UpdateWindow | None:
        """Add a bulk of `updates` updates with these means; the window it closes, if it closes one."""
        tally = self.tally
        tally.add_update(critic_loss, actor_loss, mean_q, updates)
        if tally.updates < self.every:
            return None
        last = self.first_update + tally.updates
        window = UpdateWindow(
            first_update=self.first_update,
            last_update=last,
            critic_loss=_mean(tally.critic_loss, tally.updates),
            actor_loss=_mean(tally.actor_loss, tally.updates),
            mean_q=_mean(tally.mean_q, tally.updates),
            updates_per_second=tally.updates / max(time.perf_counter() - self.started, 1e-9),
        )
        self._start(last)
        return window


def next_evaluation(last_evaluated_at: int, every: int, budget: int) -> int:
    """The env steps of the next evaluation: the next multiple of `every` after the last one, or the budget's end.

    Derived from the last evaluation rather than counted forward, so a run extended past its old budget (evaluated
    off the grid at its old end) goes back onto the grid of epochs that other seeds' curves share.
    `last_evaluated_at` is -1 before the first evaluation.
    """
    return min((max(last_evaluated_at, 0) // every + 1) * every, budget)
