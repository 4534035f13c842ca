"""The grid's figures: curves of test success (`draw_curves_figure`), the wall-time table as markdown
(`draw_wall_time`, the paper's Table I) and the curriculum's goals (`draw_goals`); `DRAWERS` by figure kind."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dcrl.app.experiment.folders import read_progress
from dcrl.app.experiment.grid import FigureKind, FigureSpec, Grid, GridRun, XAxis, figure_methods, figure_runs

if TYPE_CHECKING:
    from dcrl.app.plots.grouping import Run


class FigureError(ValueError):
    """A figure that cannot be drawn now (nothing to draw yet, or its drawing module is missing)."""


def _read_runs(runs: Sequence[GridRun]) -> tuple[dict[str, Run], list[GridRun]]:
    """The runs with at least one epoch, by name, and those without (not started, or no finished epoch yet)."""
    from dcrl.app.plots.grouping import EmptyRunError, read_run

    read: dict[str, Run] = {}
    empty: list[GridRun] = []
    for run in runs:
        if not (run.folder / "config.json").is_file():
            empty.append(run)
            continue
        try:
            read[run.name] = read_run(run.folder)
        except EmptyRunError:
            empty.append(run)
    return read, empty


def draw_curves_figure(grid: Grid, spec: FigureSpec, out_dir: Path) -> tuple[list[Path], list[str]]:
    """A curves figure: a panel per task, a curve per method (mean +- s.e. over seeds); files written, notes."""
    from dcrl.app.plots.curves import describe, labelled_curves, preset_epoch_env_steps
    from dcrl.app.plots.figure import draw_curves, save_figure

    selected = figure_runs(grid, spec)
    read, empty = _read_runs(selected)
    methods = figure_methods(grid, spec)
    by_label: dict[str, list[Run]] = {}
    for method in methods:
        label = grid.label(method, spec.labels)
        by_label[label] = [read[run.name] for run in selected if run.method == method and run.name in read]
    curves = labelled_curves(by_label)
    notes = []
    drawn = {(curve.label, curve.env_id) for curve in curves}
    missing = [
        f"{grid.label(m, spec.labels)} on {t}"
        for t in spec.tasks
        for m in methods
        if any(r.method == m and r.task == t for r in selected) and (grid.label(m, spec.labels), t) not in drawn
    ]
    if missing:
        notes.append(f"left out (no finished epoch yet): {'; '.join(missing)}")
    waiting = [run.name for run in empty if (grid.label(run.method, spec.labels), run.task) in drawn]
    if waiting:
        notes.append(f"runs without an epoch yet, not in their curves: {', '.join(waiting)}")
    if not curves:
        raise FigureError("nothing to draw yet (no selected run has a finished epoch)")
    notes += [describe(curve) for curve in curves]
    folders = [Path(folder) for curve in curves for folder in curve.folders]
    epoch = preset_epoch_env_steps(folders) if spec.x is XAxis.EPOCHS else None
    colors = {grid.label(method, spec.labels): f"C{index % 10}" for index, method in enumerate(methods)}
    figure = draw_curves(curves, spec.title, epoch, task_order=spec.tasks, colors=colors)
    return save_figure(figure, out_dir / spec.name), notes


@dataclass(frozen=True)
class WallTime:
    """One cell of the wall-time table: a method's runs of a task at their last epochs."""

    hours: float  # mean over seeds
    seconds_per_step: float  # mean over seeds
    min_steps: int
    max_steps: int
    seeds: int


def wall_times(runs: Sequence[tuple[str, str, float, int]]) -> dict[tuple[str, str], WallTime]:
    """(method, task, wall seconds, env steps) of each run with an epoch -> the cell of each method and task."""
    cells: dict[tuple[str, str], list[tuple[float, int]]] = {}
    for method, task, seconds, steps in runs:
        cells.setdefault((method, task), []).append((seconds, steps))
    return {
        key: WallTime(
            hours=sum(s for s, _ in values) / len(values) / 3600,
            seconds_per_step=sum(s / max(n, 1) for s, n in values) / len(values),
            min_steps=min(n for _, n in values),
            max_steps=max(n for _, n in values),
            seeds=len(values),
        )
        for key, values in cells.items()
    }


def wall_time_table(
    methods: Sequence[str],
    tasks: Sequence[str],
    cells: Mapping[tuple[str, str], WallTime],
    labels: Mapping[str, str],
    baseline: str | None,
) -> str:
    """The markdown table: rows methods, columns tasks, mean wall hours at the env steps reached, each cell's ratio
    of seconds per env step to the baseline's on the task, and each method's mean ratio over the tasks."""
    base = labels.get(baseline, baseline) if baseline else None
    header = ["method", *tasks, *([f"vs {base}"] if base else [])]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method in methods:
        row = [labels.get(method, method)]
        ratios = []
        for task in tasks:
            cell = cells.get((method, task))
            if cell is None:
                row.append("-")
                continue
            steps = (
                f"{cell.max_steps:,d}"
                if cell.min_steps == cell.max_steps
                else f"{cell.min_steps:,d}-{cell.max_steps:,d}"
            )
            reference = cells.get((baseline, task)) if baseline else None
            ratio = ""
            if reference is not None and reference.seconds_per_step > 0:
                ratios.append(cell.seconds_per_step / reference.seconds_per_step)
                ratio = f" ({ratios[-1]:.2f}x)"
            seeds = f"{cell.seeds} seed" + ("s" if cell.seeds != 1 else "")
            row.append(f"{_duration(cell.hours)}{ratio} at {steps} steps, {seeds}")
        if base:
            row.append(f"{sum(ratios) / len(ratios):.2f}x" if ratios else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _duration(hours: float) -> str:
    """Hours with two decimals; minutes below a tenth of an hour, which would read 0.0x h."""
    return f"{hours:.2f} h" if hours >= 0.1 else f"{hours * 60:.1f} min"


def draw_wall_time(grid: Grid, spec: FigureSpec, out_dir: Path) -> tuple[list[Path], list[str]]:
    """The wall-time table (the paper's Table I) as markdown: printed by the caller and written to `<name>.md`."""
    selected = figure_runs(grid, spec)
    methods = figure_methods(grid, spec)
    measured = []
    notes = []
    missing = []
    for run in selected:  # each folder read once: a run may add an epoch between two reads
        progress = read_progress(run.folder)
        if progress.epochs:
            measured.append((run.method, run.task, progress.wall_seconds, progress.env_steps))
        else:
            missing.append(run.name)
    if not measured:
        raise FigureError("nothing to tabulate yet (no selected run has a finished epoch)")
    if missing:
        notes.append(f"runs without an epoch yet, left out: {', '.join(missing)}")
    labels = {method: grid.label(method, spec.labels) for method in methods}
    table = wall_time_table(methods, spec.tasks, wall_times(measured), labels, spec.baseline)
    base = (
        f"; in brackets the ratio of seconds per env step to {labels[spec.baseline]}'s on the task"
        if (spec.baseline)
        else ""
    )
    text = (
        f"# {spec.title or spec.name}\n\nMean wall hours over seeds at each run's last epoch (metrics.csv's "
        f"wall_seconds), at the env steps shown{base} (the ratio of hours where the env steps agree).\n\n{table}"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{spec.name}.md"
    path.write_text(text)
    return [path], [*notes, text]


def draw_goals(grid: Grid, spec: FigureSpec, out_dir: Path) -> tuple[list[Path], list[str]]:
    """Fig. 6: the goals of each strategy's run of one task and seed at some epochs, by dcrl.core.goal_scatter."""
    from dcrl.app.plots.figure import save_figure
    from dcrl.core import goal_scatter

    run_dirs = {}
    notes = []
    for run in grid.runs:
        if (
            run.task == spec.tasks[0]
            and run.variant is None
            and run.seed == spec.seed
            and run.strategy in spec.strategies
        ):
            if (run.folder / "config.json").is_file():
                run_dirs[grid.label(run.method, spec.labels)] = run.folder
            else:
                notes.append(f"left out (not started): {run.name}")
    if not run_dirs:
        raise FigureError("nothing to draw yet (no selected run has started)")
    figure = goal_scatter.draw_goal_figure(run_dirs, list(spec.epochs))
    return save_figure(figure, out_dir / spec.name), notes


DRAWERS = {FigureKind.CURVES: draw_curves_figure, FigureKind.WALL_TIME: draw_wall_time, FigureKind.GOALS: draw_goals}
