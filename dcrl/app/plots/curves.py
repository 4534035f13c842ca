"""Curves: the mean of a group's runs at the env steps all of them reached, with its standard error; what each
curve grouped, in a line; and the epoch of the runs' preset, for an x axis in epochs."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcrl.app.plots.grouping import EmptyRunError, Run, curve_labels, group_runs, read_run
from dcrl.core.config import RunConfig


@dataclass(frozen=True)
class Curve:
    label: str
    env_id: str
    env_steps: np.ndarray  # (S,): the env steps every run of the curve reached
    mean: np.ndarray  # (S,)
    standard_error: np.ndarray  # (S,): zero when the curve has one run
    seeds: tuple[int, ...]  # distinct, sorted
    folders: tuple[Path, ...]
    merged: tuple[str, ...] = ()  # settings averaged over (`merge_settings`)
    longest_run_points: int = 0  # points of the curve's longest run: more than len(env_steps) if runs were cut


def mean_and_standard_error(
    points_by_run: Sequence[Sequence[tuple[int, float]]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, standard error) across runs at each env step that every run reached.

    The standard error is the sample standard deviation (ddof=1) over sqrt(runs); zero for a single run, whose error
    is unknown. Runs that share no env step are refused (ValueError).
    """
    if not points_by_run:
        raise ValueError("no runs to average")
    steps = [{step for step, _ in points} for points in points_by_run]
    common = sorted(set.intersection(*steps))
    if not common:
        raise ValueError("the runs share no env-step point to average at")
    table = np.array([[dict(points)[step] for step in common] for points in points_by_run], dtype=np.float64)
    runs = table.shape[0]
    mean = table.mean(axis=0)
    error = table.std(axis=0, ddof=1) / np.sqrt(runs) if runs > 1 else np.zeros_like(mean)
    return np.array(common, dtype=np.int64), mean, error


def curves_from_runs(runs: Sequence[Run], merge_settings: bool = False) -> list[Curve]:
    """One curve per group of `runs` (`group_runs`), labelled by `curve_labels`, sorted by task, strategy, settings."""
    if not runs:
        raise ValueError("no runs to plot")
    groups = group_runs(runs, merge_settings)
    curves = []
    for group, label in zip(groups, curve_labels(groups), strict=True):
        try:
            steps, mean, error = mean_and_standard_error([run.points for run in group.runs])
        except ValueError:
            folders = ", ".join(f"{run.folder} ({_steps_range(run)})" for run in group.runs)
            raise ValueError(f"the runs of {label} share no env-step point to average at: {folders}") from None
        curves.append(
            Curve(
                label,
                group.env_id,
                steps,
                mean,
                error,
                group.seeds,
                tuple(run.folder for run in group.runs),
                group.merged,
                max(len(run.points) for run in group.runs),
            )
        )
    return curves


def _steps_range(run: Run) -> str:
    steps = [step for step, _ in run.points]
    return f"env steps {min(steps):,d}-{max(steps):,d}" if len(steps) > 1 else f"env steps {steps[0]:,d}"


def describe(curve: Curve) -> str:
    """One line of what a curve grouped: label, distinct seeds, runs, where it ends, and its folders."""
    runs = len(curve.folders)
    seeds = f"seeds {', '.join(map(str, curve.seeds))}" if len(curve.seeds) > 1 else f"seed {curve.seeds[0]}"
    count = f"{runs} run" + ("s" if runs > 1 else "")
    merged = f"; settings merged: {', '.join(curve.merged)}" if curve.merged else ""
    error = f" +- {curve.standard_error[-1]:.2f}" if runs > 1 else " (one run: no standard error)"
    cut = (
        f" ({len(curve.env_steps)} points every run reached, of up to {curve.longest_run_points})"
        if curve.longest_run_points > len(curve.env_steps)
        else ""
    )
    return (
        f"{curve.label}: {seeds} ({count}{merged}); final {curve.mean[-1]:.2f}{error} "
        f"at {int(curve.env_steps[-1]):,d} env steps{cut}; {', '.join(map(str, curve.folders))}"
    )


def labelled_curves(runs_by_label: Mapping[str, Sequence[Run]]) -> list[Curve]:
    """One curve per label and task: the mean and standard error of that label's runs of the task, named `label`.

    For a caller that decides itself which runs a curve averages (an experiment grid's strategy and variant), so the
    label is its name for them and carries no settings. Curves come in the order of the labels, then by task. Two runs
    of one label and task with the same seed are refused, naming both folders, as `group_runs` refuses them; runs of
    one label and task that share no env step are refused (ValueError naming them). A label without runs has no
    curve.
    """
    curves = []
    for label, runs in runs_by_label.items():
        by_task: dict[str, list[Run]] = {}
        for run in runs:
            by_task.setdefault(run.env_id, []).append(run)
        for env_id in sorted(by_task):
            members = sorted(by_task[env_id], key=lambda run: (run.seed, str(run.folder)))
            for first, second in zip(members, members[1:], strict=False):
                if first.seed == second.seed:
                    raise ValueError(
                        f"{first.folder} and {second.folder} are both seed {first.seed} of {label} on {env_id}: "
                        "pass only one of them"
                    )
            try:
                steps, mean, error = mean_and_standard_error([run.points for run in members])
            except ValueError:
                folders = ", ".join(f"{run.folder} ({_steps_range(run)})" for run in members)
                raise ValueError(
                    f"the runs of {label} on {env_id} share no env-step point to average at: {folders}"
                ) from None
            curves.append(
                Curve(
                    label,
                    env_id,
                    steps,
                    mean,
                    error,
                    tuple(run.seed for run in members),
                    tuple(run.folder for run in members),
                    (),
                    max(len(run.points) for run in members),
                )
            )
    return curves


def load_curves(run_dirs: Sequence[Path], merge_settings: bool = False, skip_empty: bool = False) -> list[Curve]:
    """The curves of run folders (`read_run`, `curves_from_runs`).

    A run without test results is an `EmptyRunError` unless `skip_empty` (then it is left out; when none is left,
    ValueError all the same).
    """
    runs = []
    for folder in run_dirs:
        try:
            runs.append(read_run(folder))
        except EmptyRunError:
            if not skip_empty:
                raise
    if not runs:
        raise ValueError("no run with test results to plot")
    return curves_from_runs(runs, merge_settings)


def preset_epoch_env_steps(run_dirs: Sequence[Path]) -> int:
    """The env steps of one epoch of the runs' preset (the paper's: 1,600 episodes = 80,000 env steps).

    The runs may have been tested more often than once an epoch (`--eval-every`); their epoch is the preset's.
    """
    epochs = set()
    for run_dir in run_dirs:
        config = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        epochs.add(RunConfig.from_preset(config.preset, {"env_id": config.env_id}).schedule.eval_every_env_steps)
    if len(epochs) != 1:
        raise ValueError(f"the runs come from presets with different epochs ({sorted(epochs)} env steps)")
    return epochs.pop()
