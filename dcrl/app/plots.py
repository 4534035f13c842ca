"""Learning-curve figures from run folders, in the paper's style: mean test success with its standard error.

A curve is one *group* of runs: the runs of one task and strategy whose settings are the same, so that they differ
only by their seed. A run's settings are its config.json (every default filled in) less what says nothing about how
it learns (`IGNORED_SETTINGS`: the seed, where it was written, threads and device, and how long it may go). Runs of
the same task and strategy with different settings are separate curves, never averaged, unless `merge_settings`
says to (then the curve says which settings it averaged over); runs of different tasks are drawn in separate
panels, one per task, never in one curve.

Each curve is the mean across its runs at the env steps every one of them reached, and its band is the standard
error of that mean (sample standard deviation / sqrt(runs)), as in Fig. 3 of the paper ("the solid line indicates
the average success rate and the shaded area is the standard error over 5 different random seeds"). A curve counts
its distinct seeds. Two runs of one group with the same seed are refused, naming both folders: they are a copy or a
rerun of one experiment, and averaging both would count that seed twice and understate the error; keeping one of
them silently (the longer, say) would hide that the folders disagree, so the user chooses which to pass.

The pure part (reading a run into a `Run`, grouping, labels, aggregation) is separate from the figure
(`plot_curves`) with matplotlib.

A caller that knows which runs make a curve (an experiment grid: a strategy and a named variant of its settings,
experiment/figures.py) groups them itself and names the curve: `labelled_curves` takes the runs by label, averages them
per task the same way, and `draw_curves` keeps the caller's order of panels and one colour per label across panels;
`save_figure` writes a figure in several formats at once (PNG to look at, PDF for a paper).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcrl.core.config import RunConfig
from dcrl.core.presets import preset_settings
from dcrl.core.runs import read_metrics

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# Settings that say nothing about how a run learns, so runs that differ in them are seeds of one experiment: the seed
# itself, where the run was written, its threads and device, and how long it may go (its budget and its early stop:
# a shorter run is a shorter curve of the same experiment, cut where the seeds stop sharing env steps).
IGNORED_SETTINGS = frozenset(
    {"seed", "run_dir", "torch_threads", "device", "schedule.total_env_steps", "schedule.stop_at_test_success"}
)
# The settings that name a group before its other settings: a curve's task (its panel) and its strategy.
TASK_KEY = "env_id"
STRATEGY_KEY = "curriculum.strategy"
# A curve with fewer env-step points than this is drawn with markers (a single point draws no line at all).
MIN_POINTS_WITHOUT_MARKERS = 3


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


# --- settings and grouping ------------------------------------------------------------------------------------------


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
    the module's docstring). Groups come sorted by task, strategy and settings.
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


# --- aggregation ----------------------------------------------------------------------------------------------------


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


def panels(curves: Sequence[Curve], task_order: Sequence[str] | None = None) -> list[tuple[str, list[Curve]]]:
    """The curves by task, one panel each: tasks in `task_order` (then any others, sorted), else in sorted order."""
    by_task: dict[str, list[Curve]] = {}
    for curve in curves:
        by_task.setdefault(curve.env_id, []).append(curve)
    order = list(dict.fromkeys(task_order or ()))
    rank = {task: index for index, task in enumerate(order)}
    return sorted(by_task.items(), key=lambda item: (rank.get(item[0], len(rank)), item[0]))


def marker_for(curve: Curve) -> str | None:
    """A marker for a curve with few points (a single point draws no line at all), none for a longer one."""
    return "o" if len(curve.env_steps) < MIN_POINTS_WITHOUT_MARKERS else None


def legend_label(curve: Curve) -> str:
    seeds = f"{len(curve.seeds)} seed" + ("s" if len(curve.seeds) != 1 else "")
    runs = f", {len(curve.folders)} runs" if len(curve.folders) != len(curve.seeds) else ""
    return f"{curve.label} ({seeds}{runs})"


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
        epochs.add(int(preset_settings(config.preset, config.env_id)["schedule"]["eval_every_env_steps"]))
    if len(epochs) != 1:
        raise ValueError(f"the runs come from presets with different epochs ({sorted(epochs)} env steps)")
    return epochs.pop()


# --- the figure -----------------------------------------------------------------------------------------------------


def draw_curves(
    curves: Sequence[Curve],
    title: str = "",
    epoch_env_steps: int | None = None,
    task_order: Sequence[str] | None = None,
    colors: Mapping[str, str] | None = None,
    metric: str = "test_success",
) -> Figure:
    """The figure of the curves: one panel per task, each curve its mean and a band of +- one standard error.

    A curve with fewer than `MIN_POINTS_WITHOUT_MARKERS` points is drawn with markers and error bars instead of a
    band (a band over one point has no width). With one panel, `title` (default the task) titles it; with several,
    each panel is titled by its task and `title`, if any, titles the figure. With `epoch_env_steps` the x axis counts
    epochs of that many env steps, as the paper's figures do. Panels follow `task_order` (`panels`); `colors` gives
    a curve's colour by its label, so that one method has one colour in every panel even where another method has
    no curve (without it, each panel takes matplotlib's colour cycle from its first curve).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    by_task = panels(curves, task_order)
    figure, grid = plt.subplots(1, len(by_task), figsize=(5.0 * len(by_task), 3.6), sharey=True, squeeze=False)
    for axes, (env_id, panel) in zip(grid[0], by_task, strict=True):
        for curve in panel:
            x = curve.env_steps / epoch_env_steps if epoch_env_steps else curve.env_steps
            marker = marker_for(curve)
            color = (colors or {}).get(curve.label)
            if marker is None:
                line = axes.plot(x, curve.mean, label=legend_label(curve), color=color)[0]
                axes.fill_between(
                    x,
                    curve.mean - curve.standard_error,
                    curve.mean + curve.standard_error,
                    color=line.get_color(),
                    alpha=0.25,
                    linewidth=0,
                )
            else:
                axes.errorbar(
                    x,
                    curve.mean,
                    yerr=curve.standard_error,
                    marker=marker,
                    markersize=4,
                    capsize=3,
                    label=legend_label(curve),
                    color=color,
                )
        axes.set_title(title if title and len(by_task) == 1 else env_id)
        axes.set_xlabel(f"epoch ({epoch_env_steps:,d} env steps)" if epoch_env_steps else "env steps")
        if not epoch_env_steps:  # 1,000,000 as "1M", 400,000 as "400k": whole numbers of env steps overlap
            axes.xaxis.set_major_formatter(FuncFormatter(lambda value, _position: short_count(value)))
        if metric.endswith("success"):
            axes.set_ylim(-0.02, 1.02)
        axes.grid(alpha=0.3)
        axes.legend(loc="upper left", fontsize="small")
    grid[0][0].set_ylabel(f"{METRICS[metric]} (mean ± s.e.)")
    if title and len(by_task) > 1:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def short_count(value: float) -> str:
    """A count for an axis tick: 0, 500, 20k, 400k, 1M, 1.5M."""
    for size, suffix in ((1_000_000, "M"), (1_000, "k")):
        if abs(value) >= size:
            return f"{value / size:g}{suffix}"
    return f"{value:g}"


def plot_curves(
    curves: Sequence[Curve], title: str, out: Path, epoch_env_steps: int | None = None, metric: str = "test_success"
) -> None:
    """A PNG or PDF (by `out`'s suffix) of `draw_curves`."""
    figure = draw_curves(curves, title, epoch_env_steps, metric=metric)
    import matplotlib.pyplot as plt  # after draw_curves chose the Agg backend

    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=150)
    plt.close(figure)


def save_figure(figure: Figure, out: Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """`figure` as one file per format, `out` with each format's suffix (`fig3` -> fig3.png, fig3.pdf); then closed.

    PNG to look at, PDF (vector) for a paper: the same drawing, so they never disagree.
    """
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        for suffix in formats:
            path = out.with_name(f"{out.name}.{suffix}")
            figure.savefig(path, dpi=150)
            written.append(path)
    finally:
        plt.close(figure)
    return written
