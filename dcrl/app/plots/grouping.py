"""Run folders read into `Run`s (their task, strategy, seed, settings and points) and grouped into the runs one
curve averages, with each group's label (dcrl/app/plots/__init__.py says how runs are grouped)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dcrl.core.config import RunConfig
from dcrl.core.runs import read_metrics

# Settings that say nothing about how a run learns, so runs that differ in them are seeds of one experiment: the seed
# itself, where the run was written, its threads and device, and how long it may go (its budget and its early stop:
# a shorter run is a shorter curve of the same experiment, cut where the seeds stop sharing env steps).
IGNORED_SETTINGS = frozenset(
    {"seed", "run_dir", "torch_threads", "device", "schedule.total_env_steps", "schedule.stop_at_test_success"}
)
# The settings that name a group before its other settings: a curve's task (its panel) and its strategy.
TASK_KEY = "env_id"
STRATEGY_KEY = "curriculum.strategy"


class EmptyRunError(ValueError):
    """A run folder without test results: metrics.csv missing or holding no row."""


@dataclass(frozen=True)
class Run:
    """One run folder: its task, strategy, seed, the settings that make it comparable, and its test success."""

    folder: Path
    env_id: str
    strategy: str
    seed: int
    settings: tuple[tuple[str, Any], ...]  # (dotted key, value), sorted by key; IGNORED_SETTINGS and the key left out
    points: tuple[tuple[int, float], ...]  # (env_steps, the metric: test success unless asked), one per evaluation


@dataclass(frozen=True)
class Group:
    """Runs of one task and strategy that a curve averages; each setting with its distinct values among the runs.

    Every setting has one value unless the group merged runs of different settings (`merge_settings`).
    """

    env_id: str
    strategy: str
    settings: tuple[tuple[str, tuple[Any, ...]], ...]
    runs: tuple[Run, ...]

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(sorted({run.seed for run in self.runs}))

    @property
    def merged(self) -> tuple[str, ...]:
        """The settings whose values differ among the runs (none unless settings were merged)."""
        return tuple(key for key, values in self.settings if len(values) > 1)


def flat_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """config.json's layout as dotted keys ("curriculum.alpha": 0.3), less `IGNORED_SETTINGS`."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key, inner in value.items():
                walk(f"{prefix}.{key}" if prefix else str(key), inner)
        else:
            flat[prefix] = tuple(value) if isinstance(value, list) else value  # hashable, for grouping

    walk("", config)
    return {key: value for key, value in flat.items() if key not in IGNORED_SETTINGS}


METRICS = {
    "test_success": "test success rate",
    "mean_q": "mean Q of the epoch's batches",
    "critic_loss": "critic loss (epoch mean)",
    "actor_loss": "actor loss (epoch mean)",
    "train_success": "training success rate",
}
"""The metrics.csv columns a figure can draw, with the axis label of each; test success is the learning curve."""


def make_run(
    folder: Path, config: Mapping[str, Any], rows: Sequence[Mapping[str, float]], metric: str = "test_success"
) -> Run:
    """A run from its config (config.json's layout) and its metrics rows, its points the `metric` column's values;
    `EmptyRunError` when it has no row."""
    if not rows:
        raise EmptyRunError(f"{folder} has no test results yet (metrics.csv holds no row)")
    if metric not in METRICS:
        raise ValueError(f"metric {metric!r}; allowed: {', '.join(METRICS)}")
    settings = flat_settings(config)
    env_id = str(settings.pop(TASK_KEY))
    strategy = str(settings.pop(STRATEGY_KEY))
    points = tuple((int(row["env_steps"]), float(row[metric])) for row in rows)
    return Run(folder, env_id, strategy, int(config["seed"]), tuple(sorted(settings.items())), points)


def read_run(folder: Path, metric: str = "test_success") -> Run:
    """The run in `folder`; `EmptyRunError` when it has no test results, ValueError when a file is not a run's."""
    config_file = folder / "config.json"
    if not config_file.is_file():
        raise ValueError(f"{folder} is not a run folder: it has no config.json")
    try:
        # Through RunConfig, so a config.json written before a setting existed gets the setting's default and groups
        # with runs written after it.
        config = RunConfig.from_dict(json.loads(config_file.read_text())).to_dict()
    except ValueError as error:  # json.JSONDecodeError and ConfigError are ValueErrors
        raise ValueError(f"{config_file} is not a run's config: {error}") from None
    if not (folder / "metrics.csv").is_file():
        raise EmptyRunError(f"{folder} has no test results yet (no metrics.csv)")
    try:
        rows = read_metrics(folder)
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{folder / 'metrics.csv'} cannot be read: {error!r}") from None
    return make_run(folder, config, rows, metric)


def group_runs(runs: Iterable[Run], merge_settings: bool = False) -> list[Group]:
    """The runs grouped by task, strategy and settings (with `merge_settings`: by task and strategy only).

    Two runs with the same task, strategy, settings and seed are refused with a ValueError naming both folders (see
    the package's docstring, dcrl/app/plots/__init__.py). Groups come sorted by task, strategy and settings.
    """
    exact: dict[tuple[str, str, tuple[tuple[str, Any], ...]], list[Run]] = {}
    for run in runs:
        exact.setdefault((run.env_id, run.strategy, run.settings), []).append(run)
    for (env_id, strategy, _), members in exact.items():
        by_seed: dict[int, Run] = {}
        for run in members:
            if run.seed in by_seed:
                raise ValueError(
                    f"{by_seed[run.seed].folder} and {run.folder} are both seed {run.seed} of {env_id} {strategy} "
                    "with the same settings: pass only one of them"
                )
            by_seed[run.seed] = run
    collected: dict[tuple[Any, ...], list[Run]] = {}
    for (env_id, strategy, settings), members in exact.items():
        key = (env_id, strategy) if merge_settings else (env_id, strategy, settings)
        collected.setdefault(key, []).extend(members)
    groups = []
    for members in collected.values():
        keys = sorted({key for run in members for key, _ in run.settings})
        values = {key: _distinct([dict(run.settings).get(key) for run in members]) for key in keys}
        ordered = tuple(sorted(members, key=lambda run: (run.seed, str(run.folder))))
        groups.append(Group(members[0].env_id, members[0].strategy, tuple(values.items()), ordered))
    return sorted(groups, key=lambda g: (g.env_id, g.strategy, [(k, render_values(v)) for k, v in g.settings]))


def _distinct(values: Iterable[Any]) -> tuple[Any, ...]:
    unique: dict[str, Any] = {}
    for value in values:
        unique.setdefault(render_value(value), value)
    return tuple(unique[text] for text in sorted(unique))


def render_value(value: Any) -> str:
    """A setting's value as config.json writes it (null, true, 0.3), strings without quotes."""
    if isinstance(value, str):
        return value
    return json.dumps(list(value) if isinstance(value, tuple) else value)


def render_values(values: Sequence[Any]) -> str:
    """One value, or a merged setting's values joined by "|"."""
    return "|".join(render_value(value) for value in values)


def curve_labels(groups: Sequence[Group]) -> list[str]:
    """Each group's label: task and strategy, then the settings that tell it from the other groups of its task.

    A setting goes into the labels of a task's groups when its value is not the same in all of them, or when a
    group merged several values of it (shown joined by "|"): `FetchPush-v4 dcrl (curriculum.alpha=0.3)`.
    """
    shown_by_task: dict[str, list[str]] = {}
    for env_id in {group.env_id for group in groups}:
        panel = [dict(group.settings) for group in groups if group.env_id == env_id]
        keys = sorted({key for settings in panel for key in settings})
        shown_by_task[env_id] = [
            key
            for key in keys
            if len({render_values(settings.get(key, (None,))) for settings in panel}) > 1
            or any(len(settings.get(key, ())) > 1 for settings in panel)
        ]
    labels = []
    for group in groups:
        settings = dict(group.settings)
        shown = [f"{key}={render_values(settings[key])}" for key in shown_by_task[group.env_id] if key in settings]
        labels.append(f"{group.env_id} {group.strategy}" + (f" ({', '.join(shown)})" if shown else ""))
    return labels
