"""One typed configuration for a run: every service and the serial trainer are built from a `RunConfig`.

Defaults hold the paper's setup (Section V.B) with one worker's schedule (the `single-worker` preset, README
"Presets"). `validate` refuses a bad value at start with a message that names it and says what is allowed;
`from_dict` refuses unknown keys the same way, so a typo in a config file is an error, not a silently ignored
setting.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from dcrl.envs.tasks import TaskSpec, task_spec
from dcrl.errors import ConfigError
from dcrl.presets import merge_settings, preset_names, preset_settings


class Strategy(enum.StrEnum):
    """How exploration goals are chosen and how replay batches are augmented."""

    DCRL = "dcrl"  # the paper's density-based curriculum (Section IV)
    HER = "her"  # no curriculum at all: DDPG + HER on the task's own goals


class Ranking(enum.StrEnum):
    """How B_ag u B_aug is ranked for exploration goals (Section IV.B)."""

    ENTROPY = "entropy"  # Ours_E: normalized element-wise entropy, Eq. 6
    DENSITY = "density"  # Ours_D: desired-goal density, Eq. 5


class BandwidthRule(enum.StrEnum):
    """A rule of thumb for the KDE bandwidth, resolved at each refit from the number and dimension of the goals."""

    SCOTT = "scott"  # n^(-1/(d+4))
    SILVERMAN = "silverman"  # (n (d+2) / 4)^(-1/(d+4))


@dataclass(frozen=True)
class DDPGConfig:
    hidden_size: int = 256
    hidden_layers: int = 3
    gamma: float = 0.98
    polyak: float = 0.95
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    action_l2: float = 1.0
    batch_size: int = 256
    """Transitions per update from the replay buffer (HER-relabeled); augmented transitions come on top."""
    clip_observation: float = 200.0
    normalizer_clip: float = 5.0
    normalizer_eps: float = 0.01
    """Lower bound of the normalizers' standard deviation."""
    target_update_interval: int = 40
    """Updates between target-network updates (target <- polyak target + (1 - polyak) online): baselines applies
    it once per cycle of 40 updates, the timing polyak 0.95 was tuned for; 1 updates after every step."""


@dataclass(frozen=True)
class ReplayConfig:
    capacity: int = 1_000_000
    """Transitions; whole old episodes are overwritten when it is full."""
    her_k: int = 4
    """HER future strategy ratio: a transition is relabeled with probability 1 - 1 / (1 + k) (0.8 for k = 4)."""

    @property
    def relabel_probability(self) -> float:
        return 1.0 - 1.0 / (1.0 + self.her_k)


@dataclass(frozen=True)
class CurriculumConfig:
    strategy: Strategy = Strategy.DCRL
    ranking: Ranking = Ranking.ENTROPY
    alpha: float | None = None
    """Explore ratio of epsilon = alpha * exp(-2 p_s); None takes the task's default (0.2 FetchSlide, else 0.5)."""
    achieved_buffer_size: int = 1000
    desired_buffer_size: int = 1000
    selected_goals: int = 256
    """|B_ag|: achieved goals drawn by Eq. 4."""
    augmented_goals: int = 128
    """|B_aug|: goals drawn within radius Delta of members of B_ag."""
    exploration_goals: int = 100
    """Top-ranked goals of B_ag u B_aug kept as exploration goals."""
    augmentation_radius: float = 0.03
    """Delta (metres); must not exceed the task's success threshold delta."""
    bandwidth: float | BandwidthRule = BandwidthRule.SCOTT
    """Gaussian KDE bandwidth on z-scored goals: a number > 0, or a rule of thumb (`BandwidthRule`) resolved at each
    refit from the number of goals and the dimensions they spread over. Scott's rule (0.25-0.32 for 1000 goals on
    a table) ranks the edge of the desired distribution first; 0.1 is so narrow that KDE noise ranks interior goals
    alongside it (benchmarks/ranking_bandwidth.py, docs/results.md)."""
    refit_every_episodes: int = 20
    test_success_window: int = 160
    """Test episodes p_s is measured on for epsilon (Section IV.C): the latest this many, across test results. 160
    is the paper's test episodes per epoch: one epoch of the paper preset, 16 epochs of 10 (TestSuccessWindow in
    services/curriculum/success.py says why)."""
    achieved_goals_per_episode: int = 10
    """Evenly spaced achieved goals of each episode (first and last included) added to the achieved-goal buffer,
    so that its 1000 goals span about 100 episodes instead of the last 20 (services/curriculum/strategy.py)."""
    augmented_transitions: int = 128
    """Transitions per update relabeled with goals from B_ag u B_aug (transition augmentation)."""
    goal_exploration: bool = True
    """Ablation switch GE: replace the task's goal by an exploration goal with probability epsilon."""
    goal_augmentation: bool = True
    """Ablation switch GA: add B_aug to B_ag."""
    transition_augmentation: bool = True
    """Ablation switch TA: add augmented transitions to each update batch."""


@dataclass(frozen=True)
class ActorConfig:
    n_actors: int = 2
    noise_scale: float = 0.2
    """Gaussian action noise (fraction of the action range) while training."""
    random_action_probability: float = 0.3


@dataclass(frozen=True)
class ScheduleConfig:
    total_env_steps: int = 200_000
    samples_per_insert: float = 102.4
    """Replay samples drawn per transition inserted: the paper's 40 updates x 256 per 2 x 50 env steps per worker."""
    min_replay_transitions: int = 100
    """The learner waits for this many transitions before its first update."""
    eval_every_env_steps: int = 5000
    """An "epoch": test success of the deterministic policy on the task's own goals after this many env steps."""
    eval_episodes: int = 10
    broadcast_every_updates: int = 40
    """The learner publishes new weights every this many updates."""
    checkpoint_every_env_steps: int = 50_000
    stall_after_seconds: float = 120.0
    """No env step inserted for this long (and the run not done) is a stall: reported in status, progress and the
    learner's log until episodes flow again."""
    stop_at_test_success: float | None = None
    """End the run early at the first epoch whose test success reaches this (None: run the whole budget)."""


@dataclass(frozen=True)
class RunConfig:
    env_id: str = "FetchPush-v4"
    seed: int = 0
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    run_dir: Path | None = None
    """Where the run folder goes; None means runs/<env>-<strategy>-s<seed>-<time>."""
    preset: str = "single-worker"
    """The shipped schedule (dcrl/presets/<name>.toml) these settings started from; the defaults above are
    `single-worker`. `RunConfig.from_preset` and `dcrl train --preset` layer a preset's settings and record its name."""
    torch_threads: int | None = None
    """The learner's intra-op torch threads; None (the default) picks them from the cores this process may use:
    all of them in a serial run, else those the actor processes leave (cores - n_actors, at least 1).
    `resolved` writes the number into config.json."""
    device: str = "auto"
    """Where the learner trains: cpu, cuda (cuda:N), or auto (cuda when torch sees a GPU, else cpu), resolved into
    config.json as the concrete device. Actors always act on the CPU."""

    @classmethod
    def from_preset(cls, name: str, settings: dict[str, Any] | None = None) -> RunConfig:
        """The defaults, then preset `name` for the task, then `settings` (a partial config.json layout) on top.

        The task is `settings["env_id"]` when given, so a preset's per-task table applies to the task it will run.
        """
        settings = settings or {}
        env_id = settings.get("env_id", cls.env_id)
        data = merge_settings(cls().to_dict(), preset_settings(name, env_id))
        data = merge_settings(data, settings)
        data["preset"] = name
        return cls.from_dict(data)

    @property
    def task(self) -> TaskSpec:
        return task_spec(self.env_id)

    @property
    def alpha(self) -> float:
        """The explore ratio in force: the configured one, else the task's default."""
        return self.curriculum.alpha if self.curriculum.alpha is not None else self.task.default_alpha

    def resolved(self, actors_share_machine: bool = False) -> RunConfig:
        """A validated copy with every task- and machine-dependent default filled in.

        Automatic torch threads take every core of the learner's machine, less one per actor process when
        `actors_share_machine` (the embedded `dcrl train`, which starts them beside the learner). A serial run's
        actors act between updates, and a standalone `dcrl learner`'s actors may be anywhere, so both take every core.
        """
        self.validate()
        threads = self.torch_threads
        if threads is None:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
            threads = max(1, cores - self.actor.n_actors) if actors_share_machine else cores
        return dataclasses.replace(
            self,
            curriculum=dataclasses.replace(self.curriculum, alpha=self.alpha),
            torch_threads=threads,
            device=_resolve_device(self.device),
        )

    def check_device(self) -> None:
        """Refuse a CUDA device that this machine lacks; only where the learner runs (actors never need one)."""
        device = _resolve_device(self.device)
        if device.startswith("cuda"):
            import torch

            count = torch.cuda.device_count() if torch.cuda.is_available() else 0
            index = int(device.partition(":")[2] or 0)
            if index >= count:
                have = f"GPUs cuda:0 to cuda:{count - 1}" if count else "no GPU that torch can use"
                raise ConfigError(f"device = {self.device!r}; this machine has {have}; allowed: auto, cpu")

    def validate(self) -> None:
        spec = self.task  # raises ConfigError naming the known ids
        ddpg, replay, cur, actor, sched = self.ddpg, self.replay, self.curriculum, self.actor, self.schedule
        _positive_int("ddpg.batch_size", ddpg.batch_size)
        _positive_int("ddpg.hidden_size", ddpg.hidden_size)
        _positive_int("ddpg.hidden_layers", ddpg.hidden_layers)
        _positive_int("ddpg.target_update_interval", ddpg.target_update_interval)
        _open_interval("ddpg.gamma", ddpg.gamma, 0.0, 1.0)
        _closed_interval("ddpg.polyak", ddpg.polyak, 0.0, 1.0)
        _positive("ddpg.actor_lr", ddpg.actor_lr)
        _positive("ddpg.critic_lr", ddpg.critic_lr)
        _non_negative("ddpg.action_l2", ddpg.action_l2)
        _positive("ddpg.clip_observation", ddpg.clip_observation)
        _positive("ddpg.normalizer_clip", ddpg.normalizer_clip)
        _positive("ddpg.normalizer_eps", ddpg.normalizer_eps)
        _positive_int("replay.capacity", replay.capacity)
        if replay.capacity < spec.max_episode_steps:
            raise ConfigError(
                f"replay.capacity = {replay.capacity} holds less than one episode; "
                f"allowed: at least {spec.max_episode_steps} transitions for {spec.env_id}"
            )
        if replay.her_k < 0:
            raise ConfigError(f"replay.her_k = {replay.her_k}; allowed: an integer >= 0 (0 turns HER off)")
        if cur.alpha is not None:
            _open_interval("curriculum.alpha", cur.alpha, 0.0, 1.0)
        _positive_int("curriculum.achieved_buffer_size", cur.achieved_buffer_size)
        _positive_int("curriculum.desired_buffer_size", cur.desired_buffer_size)
        _positive_int("curriculum.selected_goals", cur.selected_goals)
        _positive_int("curriculum.augmented_goals", cur.augmented_goals)
        _positive_int("curriculum.exploration_goals", cur.exploration_goals)
        _positive_int("curriculum.refit_every_episodes", cur.refit_every_episodes)
        _positive_int("curriculum.test_success_window", cur.test_success_window)
        _positive_int("curriculum.achieved_goals_per_episode", cur.achieved_goals_per_episode)
        _positive_int("curriculum.augmented_transitions", cur.augmented_transitions)
        _bandwidth("curriculum.bandwidth", cur.bandwidth)
        if not (math.isfinite(cur.augmentation_radius) and 0.0 <= cur.augmentation_radius <= spec.distance_threshold):
            raise ConfigError(
                f"curriculum.augmentation_radius = {cur.augmentation_radius}; allowed: 0 <= Delta <= delta = "
                f"{spec.distance_threshold} m, the success threshold of {spec.env_id} (Section IV.E)"
            )
        _positive_int("actor.n_actors", actor.n_actors)
        _closed_interval("actor.noise_scale", actor.noise_scale, 0.0, 1.0)
        _closed_interval("actor.random_action_probability", actor.random_action_probability, 0.0, 1.0)
        _positive_int("schedule.total_env_steps", sched.total_env_steps)
        _positive("schedule.samples_per_insert", sched.samples_per_insert)
        _positive_int("schedule.min_replay_transitions", sched.min_replay_transitions)
        _positive_int("schedule.eval_every_env_steps", sched.eval_every_env_steps)
        _positive_int("schedule.eval_episodes", sched.eval_episodes)
        _positive_int("schedule.broadcast_every_updates", sched.broadcast_every_updates)
        _positive_int("schedule.checkpoint_every_env_steps", sched.checkpoint_every_env_steps)
        _positive("schedule.stall_after_seconds", sched.stall_after_seconds)
        if sched.stop_at_test_success is not None:
            _closed_interval("schedule.stop_at_test_success", sched.stop_at_test_success, 0.0, 1.0)
        if self.torch_threads is not None and (
            isinstance(self.torch_threads, bool) or not isinstance(self.torch_threads, int) or self.torch_threads <= 0
        ):
            raise ConfigError(
                f"torch_threads = {self.torch_threads!r}; allowed: an integer > 0, or leave it out for automatic"
            )
        if re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is None:
            raise ConfigError(f"device = {self.device!r}; allowed: auto, cpu, cuda (or cuda:N for GPU N)")
        if self.preset not in preset_names():
            raise ConfigError(f"preset = {self.preset!r}; allowed: {', '.join(preset_names())}")
        if self.seed < 0:
            raise ConfigError(f"seed = {self.seed}; allowed: an integer >= 0")

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        return _from_plain(cls, data, "")


def _resolve_device(device: str) -> str:
    """The device that `auto` stands for on this machine (cuda when torch sees a GPU, else cpu); others as given."""
    if device != "auto":
        return device
    import torch  # here, not at the top: the launcher and the config tools need no torch until a learner does

    return "cuda" if torch.cuda.is_available() else "cpu"


def _positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{name} = {value!r}; allowed: an integer > 0")


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} = {value!r}; allowed: a finite number > 0")


def _bandwidth(name: str, value: float | BandwidthRule) -> None:
    allowed = f"a finite number > 0 or one of {', '.join(repr(r.value) for r in BandwidthRule)}"
    if isinstance(value, str):
        if value not in set(BandwidthRule):
            raise ConfigError(f"{name} = {value!r}; allowed: {allowed}")
    elif isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} = {value!r}; allowed: {allowed}")


def _non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} = {value!r}; allowed: a finite number >= 0")


def _open_interval(name: str, value: float, low: float, high: float) -> None:
    if not (math.isfinite(value) and low < value < high):
        raise ConfigError(f"{name} = {value!r}; allowed: strictly between {low} and {high}")


def _closed_interval(name: str, value: float, low: float, high: float) -> None:
    if not (math.isfinite(value) and low <= value <= high):
        raise ConfigError(f"{name} = {value!r}; allowed: {low} to {high} inclusive")


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    return value


T = TypeVar("T")


def _from_plain(cls: type[T], data: Any, where: str) -> T:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'} must be a table of settings, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        place = where.rstrip(".") or "the top level"
        raise ConfigError(f"unknown setting {where}{unknown[0]!r}; allowed in {place}: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    values = {name: _coerce(hints[name], raw, f"{where}{name}") for name, raw in data.items()}
    return cls(**values)


def _coerce(hint: Any, raw: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        enums = [a for a in options if isinstance(a, type) and issubclass(a, enum.Enum)]
        if isinstance(raw, str) and enums and len(options) > 1:
            # A name (such as a bandwidth rule) goes to the union's enum, a number to its number type.
            try:
                return enums[0](raw)
            except ValueError:
                others = " or ".join(a.__name__ for a in options if a not in enums)
                values = ", ".join(repr(m.value) for m in enums[0])
                raise ConfigError(f"{name} = {raw!r}; allowed: a {others} or one of {values}") from None
        return None if raw is None else _coerce(options[0], raw, name)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _from_plain(hint, raw, name + ".")
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(raw)
        except ValueError:
            raise ConfigError(f"{name} = {raw!r}; allowed: {', '.join(m.value for m in hint)}") from None
    if hint is Path:
        if not isinstance(raw, str | Path) or not str(raw):
            raise ConfigError(f"{name} = {raw!r}; allowed: a path, as a non-empty string")
        return Path(raw)
    if hint is float and isinstance(raw, int) and not isinstance(raw, bool):
        return float(raw)
    if hint in (int, float, bool, str) and not (isinstance(raw, hint) and not (hint is int and isinstance(raw, bool))):
        raise ConfigError(f"{name} = {raw!r}; allowed: a value of type {hint.__name__}")
    return raw
