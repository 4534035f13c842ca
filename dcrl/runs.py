"""The run folder: resolved config, metrics CSV, TensorBoard events and checkpoints, all in one place.

Layout of `<run_dir>/`:
    config.json        the resolved RunConfig (every default filled in), enough to repeat the run
    metrics.csv        one row per evaluation epoch, columns in `METRIC_COLUMNS`
    events.out.tfevents.*  the same scalars for TensorBoard (`tensorboard --logdir runs/`)
    checkpoints/       learner checkpoints, `step_<env_steps>.pt`, and `latest.pt`
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from dcrl.config import RunConfig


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


METRIC_COLUMNS = [f.name for f in fields(EpochMetrics)]


@dataclass
class EpochTally:
    """Running sums over one epoch, turned into an `EpochMetrics` row at its evaluation."""

    started: float = field(default_factory=time.perf_counter)
    episodes: int = 0
    successes: int = 0
    explorations: int = 0
    policy_lag: int = 0
    updates: int = 0
    critic_loss: float = 0.0
    actor_loss: float = 0.0
    mean_q: float = 0.0

    def add_episode(self, success: bool, exploration: bool, policy_lag: int) -> None:
        self.episodes += 1
        self.successes += int(success)
        self.explorations += int(exploration)
        self.policy_lag += policy_lag

    def add_update(self, critic_loss: float, actor_loss: float, mean_q: float, updates: int = 1) -> None:
        """Add a block of `updates` updates whose losses and Q have these means (`Learner.update_many`'s result)."""
        self.updates += updates
        self.critic_loss += critic_loss * updates
        self.actor_loss += actor_loss * updates
        self.mean_q += mean_q * updates

    @property
    def mean_policy_lag(self) -> float:
        return _mean(self.policy_lag, self.episodes)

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


def default_run_dir(config: RunConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = config.env_id.replace("/", "_")
    return Path("runs") / f"{name}-{config.curriculum.strategy.value}-s{config.seed}-{stamp}"


class RunFolder:
    """Writes a run's artefacts; created once by whoever wires the run (serial trainer or `dcrl train`)."""

    def __init__(self, path: Path, config: RunConfig, tensorboard: bool = True) -> None:
        self.path = path
        self.checkpoints = path / "checkpoints"
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        (path / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        self._csv_file = (path / "metrics.csv").open("w", newline="")
        self._csv = csv.DictWriter(self._csv_file, fieldnames=METRIC_COLUMNS)
        self._csv.writeheader()
        self._csv_file.flush()
        self._tensorboard = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tensorboard = SummaryWriter(log_dir=str(path))

    def log_epoch(self, metrics: EpochMetrics) -> None:
        row = {name: getattr(metrics, name) for name in METRIC_COLUMNS}
        self._csv.writerow(row)
        self._csv_file.flush()
        if self._tensorboard is not None:
            for name, value in row.items():
                if name != "env_steps":
                    self._tensorboard.add_scalar(f"dcrl/{name}", value, global_step=metrics.env_steps)
            self._tensorboard.flush()

    def checkpoint_path(self, env_steps: int) -> Path:
        return self.checkpoints / f"step_{env_steps:09d}.pt"

    def close(self) -> None:
        self._csv_file.close()
        if self._tensorboard is not None:
            self._tensorboard.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    """metrics.csv of a run folder as rows of floats (for tests, benchmarks and plots)."""
    with (path / "metrics.csv").open() as handle:
        return [{key: float(value) for key, value in row.items()} for row in csv.DictReader(handle)]
