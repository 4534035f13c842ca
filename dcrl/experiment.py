"""`dcrl experiment`: a grid of runs from one TOML file, run as a resumable queue, followed, and drawn as figures.

A grid names tasks, strategies and seeds, the settings every run shares, and optional *variants* (extra runs with
settings on top, for ablations and parameter studies). Each (task, strategy, variant, seed) is one run folder
`<out>/<task with / -> _>-<strategy>[-<variant>]-s<seed>`, trained by its own `python -m dcrl train` subprocess.
docs/experiments.md has the format and what each command prints.

Three rules make the queue safe to stop, restart and run twice:

- **The folder is the truth.** A run is *finished* when its metrics.csv says so (its last epoch reached the budget
  the grid gives it, or the run's stop_at_test_success); a run with a resume checkpoint is *continued* with
  `--resume`; one with neither starts (with `--overwrite` only when the folder holds a partial run without a
  checkpoint). `experiment-state.json` only adds what a folder cannot say (attempts, exit codes, job ids, logs), so
  losing it loses no progress and never makes a finished run run again.
- **One process per run.** A run is started only under an exclusive `flock` on `<out>/locks/<run>.lock`, and the
  `dcrl train` process inherits the locked descriptor: the lock is held exactly as long as the run's process lives
  (even if the queue that started it is killed) and the kernel drops it when that process dies, so a lock is never
  stale. `status` tells running from stopped by trying the lock; a second queue skips a locked run. Every `dcrl
  train` also holds its own folder's run.lock (`dcrl.runs.holding_run_folder`), so a run started outside the grid
  shows as running and is skipped too.
- **Stopping is not failing.** SIGINT or SIGTERM to the queue sends SIGTERM to every run it started (each writes a
  checkpoint after its current round and stops), waits for them and exits 130 with the command that continues. A run
  that exits after a signal is *interrupted*; any other non-zero exit is *failed*, recorded, and retried the next time
  the queue runs.

Everything is validated before anything starts: every run's `RunConfig` is built from the grid (so a typo in a
task, a strategy or a setting fails at once, with dcrl.config's own message prefixed by the grid key), and a run
folder that already holds a run with other settings than the grid gives it is refused.

The executors: `local` (this module's queue, N runs at a time), `submitit-local` (the same runs as submitit jobs on
this machine, N at a time, through the job function the Slurm path uses) and `slurm` (one Slurm array through
submitit, parameters from the grid's [slurm] table; a job that reaches its time limit checkpoints its run and is
requeued, and the requeued job resumes it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import fcntl
import fnmatch
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from dcrl.api import RESUME_MAY_DIFFER
from dcrl.config import RunConfig
from dcrl.errors import ConfigError
from dcrl.presets import DEFAULT_PRESET, merge_settings
from dcrl.runs import RUN_LOCK, lock_holder, take_flock

if TYPE_CHECKING:
    from dcrl.plots import Run

# --- the grid file --------------------------------------------------------------------------------------------------

GRID_KEYS = (
    "out",
    "description",
    "parallel",
    "serial",
    "tasks",
    "strategies",
    "seeds",
    "settings",
    "variants",
    "slurm",
    "figures",
)
VARIANT_KEYS = ("settings", "strategies", "tasks", "label")


class FigureKind(enum.StrEnum):
    """What a [[figures]] entry draws."""

    CURVES = "curves"  # test success against epochs or env steps, a panel per task (the paper's Fig. 3, 4, 5)
    WALL_TIME = "wall_time"  # wall time per env step against a baseline method (Table I)
    GOALS = "goals"  # the curriculum's goals over the scene at some epochs (Fig. 6)


class XAxis(enum.StrEnum):
    """A curves figure's x axis."""

    EPOCHS = "epochs"  # the runs' preset's epochs (the paper's: 80,000 env steps)
    ENV_STEPS = "env_steps"


ChoiceT = TypeVar("ChoiceT", bound=enum.StrEnum)

FIGURE_KEYS = {
    FigureKind.CURVES: ("name", "kind", "title", "tasks", "strategies", "variants", "labels", "x"),
    FigureKind.WALL_TIME: ("name", "kind", "title", "tasks", "strategies", "variants", "labels", "baseline"),
    FigureKind.GOALS: ("name", "kind", "title", "task", "strategies", "seed", "epochs", "labels"),
}
BASE = "base"
"""The name of the base settings (no variant) in a figure's `variants`."""
# Settings the grid itself gives each run; in [settings] or a variant's settings they would be overridden anyway.
GRID_OWNED = {
    "env_id": "tasks",
    "seed": "seeds",
    "run_dir": "out (the grid names each run's folder)",
    "curriculum.strategy": "strategies",
}
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
# submitit's LocalExecutor stops a job after 2 minutes unless told otherwise; a run of the grid may take days.
LOCAL_TIMEOUT_MIN = 60 * 24 * 30


@dataclass(frozen=True)
class Variant:
    """Extra runs: the grid's settings with `settings` on top, for `strategies` and `tasks` of the grid only."""

    name: str
    settings: dict[str, Any]
    strategies: tuple[str, ...]
    tasks: tuple[str, ...]
    label: str | None = None


@dataclass(frozen=True)
class GridRun:
    """One run of the grid: its coordinates, its folder and its validated config (run_dir = folder)."""

    name: str
    task: str
    strategy: str
    variant: str | None
    seed: int
    folder: Path
    config: RunConfig

    @property
    def method(self) -> str:
        """What a figure calls a curve: the strategy, and the variant's name when it is not the base."""
        return method_name(self.strategy, self.variant)


@dataclass(frozen=True)
class FigureSpec:
    """One [[figures]] entry, validated against the grid (its selections name tasks, strategies, variants of it)."""

    name: str
    kind: FigureKind
    title: str
    tasks: tuple[str, ...]
    strategies: tuple[str, ...]
    variants: tuple[str, ...]  # BASE for the base settings
    labels: dict[str, str]  # method -> label
    x: XAxis = XAxis.EPOCHS
    baseline: str | None = None  # wall_time: the method the ratios compare with
    seed: int | None = None  # goals
    epochs: tuple[int, ...] = ()  # goals


@dataclass(frozen=True)
class Grid:
    path: Path
    out: Path  # absolute
    parallel: int
    serial: bool
    tasks: tuple[str, ...]
    strategies: tuple[str, ...]
    seeds: tuple[int, ...]
    settings: dict[str, Any]
    variants: tuple[Variant, ...]
    slurm: dict[str, Any]
    figures: tuple[FigureSpec, ...]
    runs: tuple[GridRun, ...]
    description: str = ""

    @property
    def methods(self) -> list[str]:
        """Every method of the grid, in the grid's order: each strategy, then each variant of it."""
        return list(dict.fromkeys(run.method for run in sorted(self.runs, key=self._method_order)))

    def _method_order(self, run: GridRun) -> tuple[int, int]:
        variants = [variant.name for variant in self.variants]
        return self.strategies.index(run.strategy), -1 if run.variant is None else variants.index(run.variant)

    def label(self, method: str, labels: Mapping[str, str] | None = None) -> str:
        """A method's label: the figure's, else its variant's `label`, else its name."""
        if labels and method in labels:
            return labels[method]
        for variant in self.variants:
            for strategy in variant.strategies:
                if method == method_name(strategy, variant.name) and variant.label:
                    return variant.label
        return method

    @property
    def state_file(self) -> Path:
        return self.out / STATE_FILE

    def log_of(self, run: GridRun) -> Path:
        return self.out / "logs" / f"{run.name}.log"


def method_name(strategy: str, variant: str | None) -> str:
    return strategy if variant is None else f"{strategy}-{variant}"


def run_folder_name(task: str, strategy: str, variant: str | None, seed: int) -> str:
    """`<task with / -> _>-<strategy>[-<variant>]-s<seed>`, e.g. dcrl_FetchPushObstacle-v0-dcrl-no-GE-s3."""
    return f"{task.replace('/', '_')}-{method_name(strategy, variant)}-s{seed}"


def load_grid(path: Path) -> Grid:
    """The grid in the TOML file `path`, validated whole; ConfigError naming the key and what is allowed."""
    if not path.is_file():
        raise ConfigError(f"grid file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    try:
        return parse_grid(data, path)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def parse_grid(data: Mapping[str, Any], path: Path) -> Grid:
    """The grid of a parsed file (`path` places `out`, relative to the file's folder); every run's config built."""
    _check_keys(data, GRID_KEYS, "")
    if "out" not in data:
        raise ConfigError("out is missing; allowed: the folder of the grid's runs, relative to the grid file")
    out_text = _text(data["out"], "out")
    out = Path(os.path.abspath(path.parent / out_text))
    parallel = _integer(data.get("parallel", 1), "parallel", minimum=1)
    serial = _boolean(data.get("serial", True), "serial")
    tasks = _names(data.get("tasks"), "tasks")
    strategies = _names(data.get("strategies"), "strategies")
    seeds = _seeds(data.get("seeds"))
    settings = _settings(data.get("settings", {}), "settings")
    for index, task in enumerate(tasks):  # dcrl.config's own checks and messages, before any combination
        _config_or_error(f"tasks[{index}]", RunConfig(env_id=task).validate)
    for index, strategy in enumerate(strategies):
        _config_or_error(f"strategies[{index}]", partial(RunConfig.from_dict, {"curriculum": {"strategy": strategy}}))
    variants = _variants(data.get("variants", {}), tasks, strategies)
    runs = _expand(out, tasks, strategies, seeds, settings, variants)
    slurm = _slurm(data.get("slurm", {}))
    grid = Grid(
        path=path,
        out=out,
        parallel=parallel,
        serial=serial,
        tasks=tasks,
        strategies=strategies,
        seeds=seeds,
        settings=settings,
        variants=variants,
        slurm=slurm,
        figures=(),
        runs=runs,
        description=_text(data.get("description", ""), "description", empty=True),
    )
    return dataclasses.replace(grid, figures=_figures(data.get("figures", []), grid))


def _expand(
    out: Path,
    tasks: Sequence[str],
    strategies: Sequence[str],
    seeds: Sequence[int],
    settings: dict[str, Any],
    variants: Sequence[Variant],
) -> tuple[GridRun, ...]:
    """Every run, seed by seed (so a first figure of every method comes early), then task, strategy, variant."""
    configs: dict[tuple[str, str, str | None], RunConfig] = {}
    for task in tasks:
        for strategy in strategies:
            configs[task, strategy, None] = _run_config(settings, task, strategy, "settings")
            for variant in variants:
                if strategy in variant.strategies and task in variant.tasks:
                    merged = merge_settings(settings, variant.settings)
                    key = f"variants.{variant.name}.settings"
                    configs[task, strategy, variant.name] = _run_config(merged, task, strategy, key)
    runs = []
    for seed in seeds:
        for (task, strategy, variant_name), config in configs.items():
            name = run_folder_name(task, strategy, variant_name, seed)
            folder = out / name
            run_config = dataclasses.replace(config, seed=seed, run_dir=folder)
            runs.append(GridRun(name, task, strategy, variant_name, seed, folder, run_config))
    return tuple(runs)


def _run_config(settings: dict[str, Any], task: str, strategy: str, key: str) -> RunConfig:
    """The validated config of one run's settings (before its seed and folder); the error names `key` and the run."""
    settings = dict(settings)
    preset = settings.pop("preset", DEFAULT_PRESET)
    if not isinstance(preset, str):
        raise ConfigError(f"{key}.preset = {preset!r}; allowed: a preset's name (dcrl/presets/)")
    layout = merge_settings(settings, {"env_id": task, "curriculum": {"strategy": strategy}})

    def build() -> RunConfig:
        config = RunConfig.from_preset(preset, layout)
        config.validate()
        return config

    return _config_or_error(f"{key} ({task}, {strategy})", build)


def _config_or_error(key: str, build: Callable[[], Any]) -> Any:
    try:
        return build()
    except ConfigError as error:
        raise ConfigError(f"{key}: {error}") from None


def _variants(data: Any, tasks: tuple[str, ...], strategies: tuple[str, ...]) -> tuple[Variant, ...]:
    if not isinstance(data, Mapping):
        raise ConfigError("variants must be a table of variants ([variants.NAME]); got " + type(data).__name__)
    variants = []
    for name, body in data.items():
        key = f"variants.{name}"
        if not NAME.fullmatch(name) or name == BASE:
            raise ConfigError(
                f"{key}: a variant's name goes into folder names; allowed: letters, digits and _ . + - "
                f"(not starting with one of those signs), and not {BASE!r} (the base settings' name in figures)"
            )
        if not isinstance(body, Mapping):
            raise ConfigError(f"{key} must be a table with settings (and optionally strategies, tasks, label)")
        _check_keys(body, VARIANT_KEYS, key)
        settings = _settings(body.get("settings", {}), f"{key}.settings")
        if not settings:
            raise ConfigError(f"{key}.settings is missing or empty; allowed: the settings that differ from the base")
        own_strategies = _subset(
            body.get("strategies", list(strategies)), strategies, f"{key}.strategies", "strategies"
        )
        own_tasks = _subset(body.get("tasks", list(tasks)), tasks, f"{key}.tasks", "tasks")
        label = _text(body["label"], f"{key}.label") if "label" in body else None
        variants.append(Variant(name, settings, own_strategies, own_tasks, label))
    return tuple(variants)


def _slurm(data: Any) -> dict[str, Any]:
    """The [slurm] table as submitit.AutoExecutor's parameters: its generic names as they are, Slurm's own with the
    `slurm_` prefix (`partition` or `slurm_partition` alike); `max_num_timeout` goes to the executor itself."""
    if not isinstance(data, Mapping):
        raise ConfigError("slurm must be a table of submitit parameters")
    if not data:
        return {}
    from submitit.auto.auto import AutoExecutor
    from submitit.slurm.slurm import SlurmExecutor

    generic = AutoExecutor._valid_parameters()
    own = SlurmExecutor._valid_parameters()
    parameters: dict[str, Any] = {}
    for key, value in data.items():
        bare = key.removeprefix("slurm_")
        if key == "max_num_timeout":
            parameters["slurm_max_num_timeout"] = _integer(value, "slurm.max_num_timeout", minimum=0)
        elif key in generic:
            parameters[key] = value
        elif bare in own:
            parameters[f"slurm_{bare}"] = value
        else:
            allowed = ", ".join(sorted(generic | own | {"max_num_timeout"}))
            raise ConfigError(f"slurm.{key}: not a submitit parameter; allowed: {allowed}")
    return parameters


def _figures(data: Any, grid: Grid) -> tuple[FigureSpec, ...]:
    if not isinstance(data, list):
        raise ConfigError("figures must be an array of tables ([[figures]])")
    figures: list[FigureSpec] = []
    methods = grid.methods
    variant_names = (BASE, *(variant.name for variant in grid.variants))
    for index, entry in enumerate(data):
        where = f"figures[{index}]"
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where} must be a table")
        kind = _choice(FigureKind, entry.get("kind"), f"{where}.kind")
        if "name" not in entry:
            raise ConfigError(f"{where}.name is missing; allowed: a file name without suffix (letters, digits, _.+-)")
        name = _text(entry["name"], f"{where}.name")
        if not NAME.fullmatch(name):
            raise ConfigError(f"{where}.name = {name!r}; allowed: letters, digits and _ . + - (it names the files)")
        if name in {figure.name for figure in figures}:
            raise ConfigError(f"{where}.name = {name!r} is the name of an earlier figure; allowed: a new name")
        where = f"figures[{index}] ({name})"
        _check_keys(entry, FIGURE_KEYS[kind], where)
        title = _text(entry.get("title", ""), f"{where}.title", empty=True)
        strategies = _subset(
            entry.get("strategies", list(grid.strategies)), grid.strategies, f"{where}.strategies", "strategies"
        )
        labels = entry.get("labels", {})
        if not isinstance(labels, Mapping) or not all(isinstance(v, str) for v in labels.values()):
            raise ConfigError(f'{where}.labels must be a table of method = "label"')
        for method in labels:
            if method not in methods:
                raise ConfigError(f"{where}.labels.{method}: not a method of this grid; allowed: {', '.join(methods)}")
        if kind is FigureKind.GOALS:
            if "task" not in entry:
                raise ConfigError(f"{where}.task is missing; allowed: one of tasks ({', '.join(grid.tasks)})")
            task = _text(entry["task"], f"{where}.task")
            if task not in grid.tasks:
                raise ConfigError(f"{where}.task = {task!r}; allowed: one of tasks ({', '.join(grid.tasks)})")
            seed = entry.get("seed", grid.seeds[0])
            if isinstance(seed, bool) or seed not in grid.seeds:
                raise ConfigError(f"{where}.seed = {seed!r}; allowed: one of seeds ({', '.join(map(str, grid.seeds))})")
            epochs = entry.get("epochs")
            if (
                not isinstance(epochs, list)
                or not epochs
                or not all(isinstance(e, int) and not isinstance(e, bool) and e >= 0 for e in epochs)
            ):
                raise ConfigError(f"{where}.epochs = {epochs!r}; allowed: a non-empty list of epochs (integers >= 0)")
            figures.append(
                FigureSpec(
                    name, kind, title, (task,), strategies, (BASE,), dict(labels), seed=seed, epochs=tuple(epochs)
                )
            )
            continue
        tasks = _subset(entry.get("tasks", list(grid.tasks)), grid.tasks, f"{where}.tasks", "tasks")
        variants = _subset(
            entry.get("variants", list(variant_names)),
            variant_names,
            f"{where}.variants",
            f"variants ({BASE} for the base settings)",
        )
        x = _choice(XAxis, entry.get("x", XAxis.EPOCHS), f"{where}.x")
        spec = FigureSpec(name, kind, title, tasks, strategies, variants, dict(labels), x=x)
        chosen = figure_methods(grid, spec)
        if not chosen:
            raise ConfigError(f"{where}: its tasks, strategies and variants select no run of the grid")
        if kind is FigureKind.WALL_TIME:
            default = "her" if "her" in chosen else None
            baseline = entry.get("baseline", default)
            if baseline is not None and baseline not in chosen:
                raise ConfigError(
                    f"{where}.baseline = {baseline!r}; allowed: a method of the table ({', '.join(chosen)})"
                )
            spec = dataclasses.replace(spec, baseline=baseline)
        figures.append(spec)
    return tuple(figures)


def figure_runs(grid: Grid, spec: FigureSpec) -> list[GridRun]:
    """The runs a figure selects (its tasks, strategies and variants), in the grid's order."""
    return [
        run
        for run in grid.runs
        if run.task in spec.tasks and run.strategy in spec.strategies and (run.variant or BASE) in spec.variants
    ]


def figure_methods(grid: Grid, spec: FigureSpec) -> list[str]:
    """The methods of a figure's runs, in the grid's order (strategies, each followed by its variants)."""
    chosen = {run.method for run in figure_runs(grid, spec)}
    return [method for method in grid.methods if method in chosen]


def _check_keys(data: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    for key in data:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            # [variants.alpha-0.2] is the table 2 inside the table alpha-0: a name with a dot needs quotes.
            hint = (
                f'; a name with a dot in it is quoted in TOML: "{where.rpartition(".")[2]}.{key}"'
                if (where and isinstance(data[key], Mapping))
                else ""
            )
            raise ConfigError(
                f"unknown key {name}; allowed{' in ' + where if where else ''}: {', '.join(allowed)}{hint}"
            )


def _choice(kind: type[ChoiceT], value: Any, key: str) -> ChoiceT:
    """`value` as a member of the string enum `kind`; ConfigError naming `key` and the allowed values."""
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"{key} = {value!r}; allowed: {', '.join(kind)}") from None


def _text(value: Any, key: str, empty: bool = False) -> str:
    if not isinstance(value, str) or (not value and not empty):
        raise ConfigError(f"{key} = {value!r}; allowed: a{'' if empty else ' non-empty'} string")
    return value


def _integer(value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{key} = {value!r}; allowed: an integer >= {minimum}")
    return value


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{key} = {value!r}; allowed: true or false")
    return value


def _names(value: Any, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(item, str) and item for item in value):
        raise ConfigError(f"{key} = {value!r}; allowed: a non-empty list of strings")
    repeated = sorted({item for item in value if value.count(item) > 1})
    if repeated:
        raise ConfigError(f"{key}: {repeated[0]!r} is listed twice; allowed: each once")
    return tuple(value)


def _subset(value: Any, allowed: Sequence[str], key: str, of: str) -> tuple[str, ...]:
    names = _names(value, key)
    for name in names:
        if name not in allowed:
            raise ConfigError(f"{key}: {name!r} is not in {of}; allowed: {', '.join(allowed)}")
    return names


def _seeds(value: Any) -> tuple[int, ...]:
    """A list of distinct seeds, or a count N for seeds 0 to N-1."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 1:
        return tuple(range(value))
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0 for seed in value)
    ):
        raise ConfigError(
            f"seeds = {value!r}; allowed: a non-empty list of integers >= 0, or a count N (seeds 0 to N-1)"
        )
    repeated = sorted({seed for seed in value if value.count(seed) > 1})
    if repeated:
        raise ConfigError(f"seeds: {repeated[0]} is listed twice; allowed: each seed once")
    return tuple(value)


def _settings(value: Any, key: str) -> dict[str, Any]:
    """A table in config.json's layout; the settings the grid owns (GRID_OWNED) are refused, naming where they go."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key} must be a table of settings in the layout of config.json")
    for owned, instead in GRID_OWNED.items():
        section, _, name = owned.rpartition(".")
        table = value.get(section, {}) if section else value
        if isinstance(table, Mapping) and name in table:
            raise ConfigError(f"{key}.{owned}: set by the grid's {instead}; allowed: every other setting")
    return dict(value)


# --- what a run folder says -----------------------------------------------------------------------------------------

STATE_FILE = "experiment-state.json"


class Action(enum.StrEnum):
    SKIP = "skip"  # finished
    START = "start"  # a new run
    RESUME = "resume"  # continued from its resume checkpoint
    RESTART = "restart"  # a partial run without checkpoint: started again with --overwrite


class Outcome(enum.StrEnum):
    """What the state file says of a run's last attempt (its values are the file's words).

    Not the state `status` shows (`RunState`): that one reads the folder and the run's lock first, and takes the
    outcome only for what they cannot say (a failure, a job submitted but not started).
    """

    SUBMITTED = "submitted"  # a job to run it is submitted and has not started it yet
    RUNNING = "running"  # its process was started
    FINISHED = "finished"  # its folder says so
    INTERRUPTED = "interrupted"  # stopped by a signal, with its checkpoint
    FAILED = "failed"  # exited otherwise, or its folder was refused before it started

    @property
    def ended(self) -> bool:
        """Whether the attempt is over (finished, interrupted or failed)."""
        return self in (Outcome.FINISHED, Outcome.INTERRUPTED, Outcome.FAILED)


class Executor(enum.StrEnum):
    """Where the runs of `dcrl experiment run` go (its --executor)."""

    LOCAL = "local"  # this module's queue, N runs at a time
    SUBMITIT_LOCAL = "submitit-local"  # submitit jobs on this machine, N at a time
    SLURM = "slurm"  # one Slurm array through submitit


@dataclass(frozen=True)
class FolderProgress:
    """What a run folder holds: its epochs so far, its config.json and whether it has a resume checkpoint."""

    epochs: int
    env_steps: int  # of the last epoch; 0 before the first
    last_success: float | None
    best_success: float | None
    wall_seconds: float  # at the last epoch
    config: dict[str, Any] | None  # config.json, None when absent
    serial_checkpoint: bool
    learner_checkpoint: bool
    has_files: bool  # metrics.csv or config.json: a run was started in it

    def resume_checkpoint(self, serial: bool) -> bool:
        return self.serial_checkpoint if serial else self.learner_checkpoint


def read_progress(folder: Path) -> FolderProgress:
    """The folder's state from its files alone (a missing folder is an empty one)."""
    from dcrl.runs import LEARNER_CHECKPOINT, SERIAL_CHECKPOINT, read_metrics

    metrics = folder / "metrics.csv"
    rows = read_metrics(folder)  # whole epochs only: a row cut by a crash mid-write is none
    config = None
    if (folder / "config.json").is_file():
        try:
            config = json.loads((folder / "config.json").read_text())
        except json.JSONDecodeError:
            config = None
    successes = [row["test_success"] for row in rows]
    return FolderProgress(
        epochs=len(rows),
        env_steps=int(rows[-1]["env_steps"]) if rows else 0,
        last_success=successes[-1] if rows else None,
        best_success=max(successes) if rows else None,
        wall_seconds=rows[-1]["wall_seconds"] if rows else 0.0,
        config=config,
        serial_checkpoint=(folder / "checkpoints" / SERIAL_CHECKPOINT).is_file(),
        learner_checkpoint=(folder / "checkpoints" / LEARNER_CHECKPOINT).is_file(),
        has_files=metrics.is_file() or config is not None,
    )


def is_finished(progress: FolderProgress, config: RunConfig) -> bool:
    """Whether the run reached the budget `config` gives it, or its stop_at_test_success, at its last epoch.

    The budget is the grid's, not the folder's config.json: a grid whose budget was raised continues its runs.
    """
    if progress.epochs == 0:
        return False
    target = config.schedule.stop_at_test_success
    reached = target is not None and progress.last_success is not None and progress.last_success >= target
    return progress.env_steps >= config.schedule.total_env_steps or reached


@dataclass(frozen=True)
class Decision:
    action: Action
    reason: str


GRID_MAY_DIFFER = (*RESUME_MAY_DIFFER, "torch_threads")
"""The settings in which a folder's config.json may differ from the grid's config of its run and still hold that run
(`dcrl.runs.config_differences`): what a resume may change or find elsewhere (`dcrl.api.RESUME_MAY_DIFFER`: the
budget moves with the grid, the device may change, the folder may have moved), and unlike a resume, torch_threads.
The queue gives a new run threads by how many runs share the machine (`threads_per_run`), so the folder of a run
started 4 at a time holds other threads than a queue run 2 at a time, or the grid's automatic ones, would give it;
threads say how fast a run goes, not what it learns, and the queue's resume (`train_command`) keeps the folder's."""


def differences_from_grid(folder_config: Mapping[str, Any], config: RunConfig) -> list[str]:
    """How a folder's config.json differs from the grid's config of its run, outside `GRID_MAY_DIFFER`: a note per
    setting, `key = there / in the grid`, by name.

    The folder's config went through `RunConfig.resolved`, so the grid's is compared with the task's alpha filled
    in; a config.json written before a setting existed is read with its default.
    """
    from dcrl.runs import config_differences

    try:
        saved = RunConfig.from_dict(dict(folder_config))
    except ConfigError as error:
        return [f"its config.json is not a run's ({error})"]
    wanted = dataclasses.replace(config, curriculum=dataclasses.replace(config.curriculum, alpha=config.alpha))
    differences = config_differences(saved, wanted, GRID_MAY_DIFFER)
    return [difference.as_grid_note() for difference in sorted(differences, key=lambda d: d.name)]


def decide(progress: FolderProgress, config: RunConfig, serial: bool, folder: Path) -> Decision:
    """Skip, resume, start or restart the run in `folder` (what `progress` read there); ConfigError when the folder
    holds something the grid must not touch: a run with other settings, or a run of the other mode."""
    if progress.config is not None:
        differences = differences_from_grid(progress.config, config)
        if differences:
            raise ConfigError(
                f"{folder} holds a run with other settings than the grid gives it ({'; '.join(differences)}): "
                "move the folder away, or give the grid its settings back"
            )
    budget = config.schedule.total_env_steps
    if is_finished(progress, config):
        return Decision(Action.SKIP, f"finished: {progress.env_steps:,d}/{budget:,d} env steps")
    if progress.resume_checkpoint(serial):
        return Decision(Action.RESUME, f"at {progress.env_steps:,d}/{budget:,d} env steps")
    if progress.resume_checkpoint(not serial):
        kind = "distributed" if serial else "serial"
        raise ConfigError(f"{folder} holds a {kind} run; the grid says serial = {'true' if serial else 'false'}")
    if progress.has_files:
        lost = f", {progress.epochs} epochs lost" if progress.epochs else ""
        return Decision(Action.RESTART, f"a partial run without checkpoint: started again{lost}")
    return Decision(Action.START, "new run")


def train_command(decision: Decision, folder: Path, config: RunConfig, serial: bool, config_file: Path) -> list[str]:
    """The `python -m dcrl train` command of a decision (none for SKIP)."""
    train = [sys.executable, "-m", "dcrl", "train", *(["--serial"] if serial else [])]
    if decision.action is Action.RESUME:
        steps = str(config.schedule.total_env_steps)
        return [*train, "--resume", str(folder), "--steps", steps, "--device", config.device]
    if decision.action is Action.SKIP:
        return []
    return [*train, "--config", str(config_file), *(["--overwrite"] if decision.action is Action.RESTART else [])]


def _ignore_time_limit_warning() -> None:
    """In a run's process before it execs: ignore SIGUSR2, which an ignored signal stays across exec (the services
    the run starts inherit it too). Slurm sends it, as submitit asks, to every process of a job near its time limit;
    submitit's handler in the job process then stops the run with SIGTERM (`RunJob.checkpoint`), which writes its
    checkpoint. SIGUSR2's default action would kill the run first, checkpoint unwritten."""
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def outcome_of(exit_code: int, finished: bool, stopping: bool = False) -> Outcome:
    """finished (the folder says so, whatever the exit), interrupted (stopped by a signal, with or without its
    handler: 0 or 130 from dcrl train, 143, -SIGTERM, -SIGINT; or any exit while the queue stops its runs, the
    SIGKILL of a third Ctrl-C included), or failed."""
    if finished:
        return Outcome.FINISHED
    if stopping or exit_code in (0, 130, 143, -signal.SIGINT, -signal.SIGTERM):
        return Outcome.INTERRUPTED
    return Outcome.FAILED


# --- locks and the state file ---------------------------------------------------------------------------------------


class RunLock:
    """The exclusive flock of one run; `fd` is passed to the run's process, which holds the lock while it lives."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def acquire(self) -> bool:
        """Take the lock, or False when another process holds it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if not take_flock(fd):
            os.close(fd)
            return False
        self.fd = fd
        self.describe(None)
        return True

    def describe(self, pid: int | None) -> None:
        """Write who holds the lock into the file (for `status`): the queue's pid and host, then the run's pid."""
        assert self.fd is not None
        text = json.dumps({"queue_pid": os.getpid(), "pid": pid, "host": os.uname().nodename, "since": time.time()})
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, text.encode(), 0)

    def release(self) -> None:
        """Close this process's descriptor; the lock goes when the run's process, which shares it, is gone too."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def run_holder(grid: Grid, run: GridRun) -> dict[str, Any] | None:
    """Who runs `run` now: the holder of its grid lock (a queue's run), else of its folder's own lock (a `dcrl
    train` started outside this grid, marked `outside`), else None."""
    holder = lock_holder(lock_path(grid.out, run.name))
    return holder if holder is not None else outside_holder(run.folder)


def outside_holder(folder: Path) -> dict[str, Any] | None:
    """Who holds the run folder's own lock (any `dcrl train` of it), marked `outside`; None when nobody does."""
    holder = lock_holder(folder / RUN_LOCK)
    return None if holder is None else {**holder, "outside": True}


def _holder_text(holder: Mapping[str, Any]) -> str:
    where = f"pid {holder.get('pid')} on {holder.get('host')}"
    return f"{where}, outside this grid" if holder.get("outside") else where


def lock_path(out: Path, name: str) -> Path:
    return out / "locks" / f"{name}.lock"


STAMP = "%Y-%m-%d %H:%M:%S"
"""How the state file and the runs' logs write a local time."""


@dataclass(frozen=True)
class StateRecord:
    """One run's record in the state file: what its folder cannot say.

    Every field but `outcome` is optional, as each write sets only what it knows: a run refused before it started has
    no command or pid, a submitted one no attempts yet. In the file a field at its default is left out, so the keys
    are those that were written.
    """

    outcome: Outcome
    attempts: int = 0  # processes started for the run, by any executor
    exit_code: int | None = None  # of the last attempt that ended (2: its folder was refused)
    action: Action | None = None  # of the last attempt started
    command: tuple[str, ...] | None = None
    log: Path | None = None  # the run's log (every attempt appends to it)
    executor: Executor | None = None
    pid: int | None = None  # of the last attempt's `dcrl train`
    job_id: str | None = None  # the submitit job that runs or ran it
    started: str | None = None  # local time (`STAMP`) the last attempt started
    ended: str | None = None  # and the last one ended
    minutes: float | None = None  # the last ended attempt's wall minutes
    error: str | None = None  # why its folder was refused, until an attempt starts

    def to_json(self) -> dict[str, Any]:
        """The record as the file holds it: the fields not at their default, enums as their values, paths as text."""
        data: dict[str, Any] = {}
        for record_field in dataclasses.fields(self):
            value = getattr(self, record_field.name)
            if value == record_field.default:
                continue
            if isinstance(value, enum.Enum):
                value = value.value
            elif isinstance(value, Path):
                value = str(value)
            elif isinstance(value, tuple):
                value = list(value)
            data[record_field.name] = value
        return data

    @classmethod
    def from_json(cls, data: Any) -> StateRecord:
        """A record as the file holds it. Keys it does not know are ignored (and so left out when the file is next
        written); ValueError when a key it knows holds what no writer writes."""
        if not isinstance(data, Mapping) or "outcome" not in data:
            raise ValueError(f"a run's record is a table with an outcome, got {data!r}")
        command = _read(data, "command", list)
        if command is not None and not all(isinstance(word, str) for word in command):
            raise ValueError(f"command = {command!r}; allowed: a list of strings")
        log = _read(data, "log", str)
        action = _read(data, "action", str)
        executor = _read(data, "executor", str)
        minutes = _read(data, "minutes", (int, float))
        return cls(
            outcome=Outcome(data["outcome"]),
            attempts=_read(data, "attempts", int) or 0,
            exit_code=_read(data, "exit_code", int),
            action=None if action is None else Action(action),
            command=None if command is None else tuple(command),
            log=None if log is None else Path(log),
            executor=None if executor is None else Executor(executor),
            pid=_read(data, "pid", int),
            job_id=_read(data, "job_id", str),
            started=_read(data, "started", str),
            ended=_read(data, "ended", str),
            minutes=None if minutes is None else float(minutes),
            error=_read(data, "error", str),
        )


def _read(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    """`data[key]` if it is a `kind` (never a bool for a number), None when absent or null."""
    value = data.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, kind):
        raise ValueError(f"{key} = {value!r} in a run's record")
    return value


class StateFile:
    """`<out>/experiment-state.json`: per run, its `StateRecord` (`{"runs": {name: record}}`).

    Read-modify-write under a flock of its own and replaced atomically, so queues and jobs that record at once
    lose nothing. A missing or unreadable file reads as empty, and a record no writer wrote as absent; keys a record
    does not know are ignored. Either is gone once the file is written again: nothing in it decides whether a run is
    finished, and every key dcrl writes is a field of `StateRecord`.
    """

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self) -> dict[str, StateRecord]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
        runs = data.get("runs", {}) if isinstance(data, dict) else {}
        records = {}
        for name, record in runs.items() if isinstance(runs, dict) else ():
            with contextlib.suppress(ValueError):
                records[name] = StateRecord.from_json(record)
        return records

    def record_start(
        self,
        name: str,
        action: Action,
        command: Sequence[str],
        log: Path,
        executor: Executor,
        pid: int,
        started: str,
        job_id: str | None = None,
    ) -> StateRecord:
        """An attempt's process started: one attempt more, running; its action, command, log, executor, pid, start
        time and, in a submitit job, the job's id. A refusal recorded before is over: the folder was accepted."""

        def start(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.RUNNING)
            return dataclasses.replace(
                record,
                outcome=Outcome.RUNNING,
                attempts=record.attempts + 1,
                action=action,
                command=tuple(command),
                log=log,
                executor=executor,
                pid=pid,
                started=started,
                job_id=record.job_id if job_id is None else job_id,
                error=None,
            )

        return self._change(name, start)

    def record_end(self, name: str, outcome: Outcome, exit_code: int, ended: str, minutes: float) -> StateRecord:
        """An attempt ended: its outcome, exit code, end time and wall minutes."""

        def end(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(outcome)
            return dataclasses.replace(record, outcome=outcome, exit_code=exit_code, ended=ended, minutes=minutes)

        return self._change(name, end)

    def record_outcome(self, name: str, outcome: Outcome, exit_code: int) -> StateRecord:
        """An attempt's end known only by its outcome and exit code (a submitit job whose process died before it
        recorded its run's end)."""

        def end(record: StateRecord | None) -> StateRecord:
            return dataclasses.replace(record or StateRecord(outcome), outcome=outcome, exit_code=exit_code)

        return self._change(name, end)

    def record_refused(self, name: str, error: str, log: Path) -> StateRecord:
        """A run that could not start (its folder refused): failed, exit code 2, with why, and its log."""

        def refuse(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.FAILED)
            return dataclasses.replace(record, outcome=Outcome.FAILED, exit_code=2, error=error, log=log)

        return self._change(name, refuse)

    def record_submitted(self, name: str, job_id: str, executor: Executor) -> StateRecord:
        """A submitit job will run it: the job's id and executor; submitted."""

        def submit(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.SUBMITTED)
            return dataclasses.replace(record, outcome=Outcome.SUBMITTED, job_id=job_id, executor=executor)

        return self._change(name, submit)

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _change(self, name: str, change: Callable[[StateRecord | None], StateRecord]) -> StateRecord:
        """Replace run `name`'s record by `change(record)` (None when it has none); the new record."""
        with self._locked():
            records = self.read()
            record = change(records.get(name))
            records[name] = record
            temporary = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
            runs = {run: each.to_json() for run, each in records.items()}
            temporary.write_text(json.dumps({"runs": runs}, indent=2, sort_keys=True) + "\n")
            os.replace(temporary, self.path)
            return record


# --- one attempt at a run: shared by every executor -----------------------------------------------------------------


@dataclass(frozen=True)
class Ticket:
    """What a job needs to run one run, in plain values and enums (submitit pickles it to the job)."""

    name: str
    out: str
    folder: str
    serial: bool
    config: dict[str, Any]  # the grid's validated RunConfig of the run, config.json's layout
    executor: Executor
    torch_threads: int | None = None  # for a new run whose config leaves them automatic (runs sharing a machine)

    @classmethod
    def of(cls, grid: Grid, run: GridRun, executor: Executor, torch_threads: int | None = None) -> Ticket:
        return cls(run.name, str(grid.out), str(run.folder), grid.serial, run.config.to_dict(), executor, torch_threads)

    @property
    def run_config(self) -> RunConfig:
        return RunConfig.from_dict(self.config)

    @property
    def log(self) -> Path:
        return Path(self.out) / "logs" / f"{self.name}.log"

    @property
    def config_file(self) -> Path:
        return Path(self.out) / "configs" / f"{self.name}.json"

    @property
    def state_file(self) -> Path:
        return Path(self.out) / STATE_FILE


@dataclass(frozen=True)
class Skipped:
    """Nothing to do for a run now: finished, or held by another process."""

    name: str
    reason: str
    running: bool = False


@dataclass
class Attempt:
    """One attempt at a run: locked, decided, its command; `launch` starts it and `end` records how it ended."""

    ticket: Ticket
    decision: Decision
    command: list[str]
    lock: RunLock
    started: float = field(default_factory=time.time)
    process: subprocess.Popen[bytes] | None = None

    def launch(self, job_id: str | None = None) -> subprocess.Popen[bytes]:
        ticket = self.ticket
        ticket.log.parent.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime(STAMP)
        with ticket.log.open("a") as log:
            log.write(
                f"=== {stamp} {self.decision.action.value} ({self.decision.reason}): {shlex.join(self.command)}\n"
            )
            log.flush()
            assert self.lock.fd is not None
            from dcrl.services.runtime import PARENT_PID_VARIABLE

            # A run outlives its queue (its lock tells the next queue it is running), so it must not take the queue's
            # own launcher's pid for its parent: a dcrl train that inherits DCRL_PARENT_PID stops within a second.
            environment = {key: value for key, value in os.environ.items() if key != PARENT_PID_VARIABLE}
            # Its own session: a Ctrl-C at the terminal reaches the queue alone, which stops each run once, cleanly.
            self.process = subprocess.Popen(
                self.command,
                env=environment,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=(self.lock.fd,),
                start_new_session=True,
                preexec_fn=_ignore_time_limit_warning,
            )
        self.lock.describe(self.process.pid)
        StateFile(ticket.state_file).record_start(
            ticket.name,
            action=self.decision.action,
            command=self.command,
            log=ticket.log,
            executor=ticket.executor,
            pid=self.process.pid,
            started=stamp,
            job_id=job_id,
        )
        return self.process

    def end(self, exit_code: int, stopping: bool = False) -> Outcome:
        """Record the attempt's outcome (from the folder and the exit code; `stopping`: the queue stopped it) and
        release the lock; the outcome."""
        ticket = self.ticket
        try:
            finished = is_finished(read_progress(Path(ticket.folder)), ticket.run_config)
            outcome = outcome_of(exit_code, finished, stopping)
            StateFile(ticket.state_file).record_end(
                ticket.name,
                outcome=outcome,
                exit_code=exit_code,
                ended=time.strftime(STAMP),
                minutes=round((time.time() - self.started) / 60, 2),
            )
        finally:
            self.lock.release()
        return outcome


def begin_attempt(ticket: Ticket) -> Attempt | Skipped:
    """Lock the run and decide what to do with it now (the folder may have moved on since the plan was printed)."""
    lock = RunLock(lock_path(Path(ticket.out), ticket.name))
    if not lock.acquire():
        holder = lock_holder(lock.path) or {}
        return Skipped(ticket.name, f"running elsewhere (pid {holder.get('pid')} on {holder.get('host')})", True)
    try:
        config = ticket.run_config
        folder = Path(ticket.folder)
        outside = outside_holder(folder)
        if outside is not None:  # a dcrl train started by hand (or by another grid) writes this folder now
            lock.release()
            return Skipped(ticket.name, f"running ({_holder_text(outside)})", True)
        decision = decide(read_progress(folder), config, ticket.serial, folder)
        if decision.action is Action.SKIP:
            lock.release()
            return Skipped(ticket.name, decision.reason)
        if decision.action in (Action.START, Action.RESTART):
            written = ticket.config
            if written.get("torch_threads") is None and ticket.torch_threads is not None:
                written = {**written, "torch_threads": ticket.torch_threads}
            ticket.config_file.parent.mkdir(parents=True, exist_ok=True)
            ticket.config_file.write_text(json.dumps(written, indent=2) + "\n")
        command = train_command(decision, folder, config, ticket.serial, ticket.config_file)
    except BaseException:
        lock.release()
        raise
    return Attempt(ticket, decision, command, lock)


def record_failure(ticket: Ticket, message: str) -> None:
    """A run that could not even start (its folder refused): failed, with why, in the state file and its log."""
    ticket.log.parent.mkdir(parents=True, exist_ok=True)
    with ticket.log.open("a") as log:
        log.write(f"=== {time.strftime(STAMP)} not started: {message}\n")
    StateFile(ticket.state_file).record_refused(ticket.name, error=message, log=ticket.log)


class RunJob:
    """The job function of the submitit executors: one attempt at a run, its exit code.

    A Slurm job nearing its time limit (or preempted) gets submitit's signal: `checkpoint` then stops the run with
    SIGTERM (it writes its checkpoint after its round), records it as interrupted and hands submitit a fresh job of
    the same ticket, which resumes the run when Slurm requeues it. scancel's SIGTERM reaches the run directly (Slurm
    signals every process of the job), so a cancelled run stops with its checkpoint as well.
    """

    def __init__(self) -> None:
        self._attempt: Attempt | None = None
        self._exit_code: int | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {}  # a fresh job on the other side: the process and its lock belong to this one

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__()  # type: ignore[misc]

    def __call__(self, ticket: Ticket) -> int:
        try:
            attempt = begin_attempt(ticket)
        except ConfigError as error:
            record_failure(ticket, str(error))
            return 2
        if isinstance(attempt, Skipped):
            print(f"{ticket.name}: {attempt.reason}", flush=True)
            return 0
        self._attempt = attempt
        process = attempt.launch(_submitit_job_id())

        def reap() -> None:  # in a thread: the signal handler below never waits on a lock the main thread holds
            self._exit_code = process.wait()

        threading.Thread(target=reap, daemon=True).start()
        while self._exit_code is None:
            time.sleep(0.5)
        code = self._exit_code
        if self._attempt is None:  # checkpoint() stopped the run and recorded it
            return code
        self._attempt = None
        print(f"{ticket.name}: {attempt.end(code).value} (exit code {code})", flush=True)
        return code

    def checkpoint(self, ticket: Ticket) -> Any:
        """submitit's hook at a time limit or preemption: stop the run with its checkpoint, then requeue the job."""
        import submitit

        attempt = self._attempt
        if attempt is not None and attempt.process is not None:
            with contextlib.suppress(ProcessLookupError):
                attempt.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 60  # submitit signals 90 s before the limit by default
            while self._exit_code is None and time.monotonic() < deadline:
                time.sleep(0.2)
            attempt.end(self._exit_code if self._exit_code is not None else 130)
            self._attempt = None
        return submitit.helpers.DelayedSubmission(RunJob(), ticket)


# --- the queue on this machine --------------------------------------------------------------------------------------


def selected_runs(grid: Grid, only: Sequence[str] | None) -> list[GridRun]:
    """The grid's runs whose name matches one of the `only` globs (all without); ConfigError when none does."""
    if not only:
        return list(grid.runs)
    runs = [run for run in grid.runs if any(fnmatch.fnmatchcase(run.name, pattern) for pattern in only)]
    if not runs:
        raise ConfigError(
            f"--only {' '.join(only)} matches no run of the grid; runs are named like {grid.runs[0].name}"
        )
    return runs


def plan(grid: Grid, runs: Sequence[GridRun]) -> list[tuple[GridRun, Decision | Skipped]]:
    """What the queue would do with each run now (a run held by a process is Skipped as running); ConfigError when a
    folder holds what the grid must not touch, before anything starts."""
    planned: list[tuple[GridRun, Decision | Skipped]] = []
    for run in runs:
        decision = decide(read_progress(run.folder), run.config, grid.serial, run.folder)
        holder = run_holder(grid, run)
        if holder is not None and decision.action is not Action.SKIP:
            planned.append((run, Skipped(run.name, f"running ({_holder_text(holder)})", True)))
        else:
            planned.append((run, decision))
    return planned


def threads_per_run(grid: Grid, parallel: int) -> int:
    """torch threads of each of `parallel` runs sharing this machine's cores (a run's actors take theirs first)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    actors = 0 if grid.serial else max(run.config.actor.n_actors for run in grid.runs)
    return max(1, cores // parallel - actors)


def _runs(count: int) -> str:
    return f"{count} run" + ("s" if count != 1 else "")


def shown(path: Path) -> str:
    """A path as the user gave it: relative to the working directory when under it."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def say(text: str) -> None:
    typer.echo(f"{time.strftime('%H:%M:%S')} {text}")


class _Launched:
    """A run started by the queue: through a Popen (local) or a submitit job (submitit-local)."""

    def __init__(self, run: GridRun, attempt: Attempt | None = None, job: Any = None) -> None:
        self.run = run
        self.attempt = attempt
        self.job = job
        self.started = time.monotonic()
        self.stopped = False  # sent its SIGTERM

    def exit_code(self) -> int | None:
        if self.attempt is not None:
            assert self.attempt.process is not None
            return self.attempt.process.poll()
        if not self.job.done():
            return None
        # A job process killed under its run (a Ctrl-C reaches submitit's controller too) leaves the run going: it
        # is done when it lets go of its lock.
        if lock_holder(lock_path(self.run.folder.parent, self.run.name)) is not None:
            return None
        try:
            return int(self.job.result())
        except Exception:  # the job process itself died (its log is submitit's)
            return 1

    def run_pid(self, out: Path) -> int | None:
        """The pid of the run's `dcrl train` process."""
        if self.attempt is not None and self.attempt.process is not None:
            return self.attempt.process.pid
        holder = lock_holder(lock_path(out, self.run.name))
        return int(holder["pid"]) if holder and holder.get("pid") else None


def run_queue(
    grid: Grid, runs: Sequence[GridRun], parallel: int, executor: Executor, summarized: Sequence[GridRun] = ()
) -> int:
    """The local queue (local or submitit-local): `parallel` runs at a time until every run is done or a signal
    stops it; 0 when every run finished, 1 when one failed, 130 when interrupted. The summary at the end counts
    the states of `summarized` (default `runs`)."""
    threads = threads_per_run(grid, parallel)
    pending = list(runs)
    running: list[_Launched] = []
    outcomes: dict[str, Outcome] = {}
    elsewhere: list[str] = []
    signals: list[int] = []
    submitit_executor = _submitit_local_executor(grid) if executor is Executor.SUBMITIT_LOCAL else None

    def on_signal(signum: int, frame: object) -> None:
        signals.append(signum)
        if len(signals) == 1:
            return  # the loop stops the runs
        # Again: each run stops at once (its second signal), keeping its last checkpoint; a third kills them.
        for launched in running:
            pid = launched.run_pid(grid.out)
            if pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGTERM if len(signals) == 2 else signal.SIGKILL)

    previous = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
    stopping = False
    try:
        while pending or running:
            if signals and not stopping:
                stopping = True
                name = signal.Signals(signals[0]).name
                say(
                    f"{name}: stopping {_runs(len(running))}, each with a checkpoint after its round "
                    "(again to stop them at once)"
                )
                pending.clear()
            # Each run once; a submitit job that had not started its run yet is stopped as soon as it has.
            for launched in running if stopping else []:
                pid = None if launched.stopped else launched.run_pid(grid.out)
                if pid is not None:
                    launched.stopped = True
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGTERM)
            while not stopping and pending and len(running) < parallel:
                run = pending.pop(0)
                ticket = Ticket.of(grid, run, executor, threads)
                started = _start(grid, run, ticket, submitit_executor, outcomes, elsewhere)
                if started is not None:
                    running.append(started)
            for launched in list(running):
                code = launched.exit_code()
                if code is None:
                    continue
                running.remove(launched)
                if launched.attempt is not None:
                    outcome = launched.attempt.end(code, stopping)
                else:
                    outcome = _job_outcome(grid, launched.run, code, stopping)
                outcomes[launched.run.name] = outcome
                _report(grid, launched.run, outcome, code, time.monotonic() - launched.started)
            time.sleep(0.2)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return _summary(grid, summarized or runs, outcomes, elsewhere, interrupted=stopping)


def _submitit_job_id() -> str | None:
    """The id submitit knows this job by (an array task's is `<array>_<task>`), None outside a submitit job."""
    try:
        import submitit

        return str(submitit.JobEnvironment().job_id)
    except Exception:  # not in a submitit job
        return None


def _job_outcome(grid: Grid, run: GridRun, code: int, stopping: bool) -> Outcome:
    """How a submitit job's run ended: as the job recorded it, else (the job process died first) from its folder."""
    state = StateFile(grid.state_file)
    record = state.read().get(run.name)
    if record is not None and record.outcome.ended:
        return record.outcome
    if is_finished(read_progress(run.folder), run.config):
        outcome = Outcome.FINISHED
    else:
        outcome = Outcome.INTERRUPTED if stopping else Outcome.FAILED
    state.record_outcome(run.name, outcome, exit_code=code)
    return outcome


def _start(
    grid: Grid,
    run: GridRun,
    ticket: Ticket,
    submitit_executor: Any,
    outcomes: dict[str, Outcome],
    elsewhere: list[str],
) -> _Launched | None:
    if submitit_executor is not None:
        holder = run_holder(grid, run)
        if holder is not None:
            elsewhere.append(run.name)
            say(f"skip    {run.name}: running elsewhere ({_holder_text(holder)})")
            return None
        if is_finished(read_progress(run.folder), run.config):
            return None
        job = submitit_executor.submit(RunJob(), ticket)
        StateFile(grid.state_file).record_submitted(run.name, job_id=str(job.job_id), executor=ticket.executor)
        say(f"submit  {run.name}: job {job.job_id}; log {shown(grid.log_of(run))}")
        return _Launched(run, job=job)
    try:
        attempt = begin_attempt(ticket)
    except ConfigError as error:
        record_failure(ticket, str(error))
        outcomes[run.name] = Outcome.FAILED
        say(f"failed  {run.name}: {error}")
        return None
    if isinstance(attempt, Skipped):
        if attempt.running:
            elsewhere.append(run.name)
            say(f"skip    {run.name}: {attempt.reason}")
        return None
    attempt.launch()
    say(f"{attempt.decision.action.value:<7} {run.name}: {attempt.decision.reason}; log {shown(grid.log_of(run))}")
    return _Launched(run, attempt=attempt)


def _report(grid: Grid, run: GridRun, outcome: Outcome, code: int, seconds: float) -> None:
    progress = read_progress(run.folder)
    success = f", test success {progress.last_success:.2f}" if progress.last_success is not None else ""
    where = f"{progress.env_steps:,d}/{run.config.schedule.total_env_steps:,d} env steps{success}"
    if outcome is Outcome.FAILED:
        log = shown(grid.log_of(run))
        say(f"failed  {run.name}: exit code {code} after {seconds / 60:.1f} min at {where}; log {log}")
    else:
        say(f"{outcome.value:<7} {run.name} after {seconds / 60:.1f} min: {where}")


def _summary(
    grid: Grid, runs: Sequence[GridRun], outcomes: Mapping[str, Outcome], elsewhere: Sequence[str], interrupted: bool
) -> int:
    """The totals per state, the failures with their logs; the queue's exit code."""
    states = {run.name: status_of(grid, run).state for run in runs}
    counts = {state: sum(1 for s in states.values() if s == state) for state in RunState}
    totals = ", ".join(f"{count} {state.value}" for state, count in counts.items() if count)
    typer.echo(f"{grid.path}: {_runs(len(runs))}: {totals}")
    failed = [name for name, outcome in outcomes.items() if outcome is Outcome.FAILED]
    records = StateFile(grid.state_file).read()
    for name in failed:
        record = records.get(name)
        why = _failure(record)
        log = record.log if record is not None and record.log is not None else grid.out / "logs" / name
        typer.echo(f"  failed: {name}: {why}; log {shown(log)}")
    if elsewhere:
        names = ", ".join(elsewhere)
        typer.echo(f"  running elsewhere (another queue, or a dcrl train outside this grid), not started here: {names}")
    again = f"dcrl experiment run {shlex.quote(str(grid.path))}"
    if interrupted:
        typer.echo(f"interrupted: every stopped run keeps its checkpoint; continue with: {again}")
        return 130
    if failed:
        typer.echo(f"{len(failed)} failed; `{again}` retries them (and continues the rest)")
        return 1
    return 0


def _submitit_local_executor(grid: Grid) -> Any:
    import submitit

    executor = submitit.LocalExecutor(folder=grid.out / "submitit")
    timeout = grid.slurm.get("timeout_min", LOCAL_TIMEOUT_MIN)
    executor.update_parameters(timeout_min=timeout)
    return executor


def submit_slurm(grid: Grid, runs: Sequence[GridRun], wait: bool) -> int:
    """Every unfinished run not running now, as one Slurm array through submitit; job ids into the state file."""
    import submitit

    records = StateFile(grid.state_file).read()
    tickets = []
    for run in runs:
        progress = read_progress(run.folder)
        decision = decide(progress, run.config, grid.serial, run.folder)
        if decision.action is Action.SKIP:
            continue
        if run_holder(grid, run) is not None:
            typer.echo(f"skip    {run.name}: running")
            continue
        record = records.get(run.name)
        if (
            record is not None
            and record.job_id
            and record.executor is Executor.SLURM
            and _slurm_job_waiting(grid, record.job_id)
        ):
            typer.echo(f"skip    {run.name}: already submitted as job {record.job_id}")
            continue
        tickets.append(Ticket.of(grid, run, Executor.SLURM))
    if not tickets:
        typer.echo("nothing to submit: every run is finished, running or submitted")
        return 0
    parameters = dict(grid.slurm)
    constructor = {}
    if "slurm_max_num_timeout" in parameters:  # how many time limits a job may be requeued after
        constructor["slurm_max_num_timeout"] = parameters.pop("slurm_max_num_timeout")
    executor = submitit.AutoExecutor(folder=grid.out / "submitit", cluster="slurm", **constructor)
    executor.update_parameters(name=f"dcrl-{grid.path.stem}", **parameters)
    jobs = executor.map_array(RunJob(), tickets)
    state = StateFile(grid.state_file)
    for ticket, job in zip(tickets, jobs, strict=True):
        state.record_submitted(ticket.name, job_id=str(job.job_id), executor=Executor.SLURM)
        typer.echo(f"submit  {ticket.name}: job {job.job_id}")
    typer.echo(f"submitted {_runs(len(jobs))}; follow them with: dcrl experiment status {shlex.quote(str(grid.path))}")
    if not wait:
        return 0
    try:
        while not all(job.done() for job in jobs):
            time.sleep(30)
    except KeyboardInterrupt:
        typer.echo("stopped waiting; the jobs go on (scancel stops them, each with a checkpoint)")
        return 130
    records = StateFile(grid.state_file).read()
    outcomes = {
        ticket.name: records[ticket.name].outcome if ticket.name in records else Outcome.FAILED for ticket in tickets
    }
    return _summary(grid, runs, outcomes, [], interrupted=False)


def _slurm_job_waiting(grid: Grid, job_id: str) -> bool:
    """Whether a recorded Slurm job is still queued or running (sacct); unknown counts as not."""
    try:
        import submitit

        state = submitit.SlurmJob(folder=grid.out / "submitit", job_id=job_id).state
    except Exception:
        return False
    return state in ("PENDING", "RUNNING", "REQUEUED", "CONFIGURING", "RESIZING", "SUSPENDED")


# --- status ---------------------------------------------------------------------------------------------------------


class RunState(enum.StrEnum):
    FINISHED = "finished"
    RUNNING = "running"
    INTERRUPTED = "interrupted"
    FAILED = "failed"
    PENDING = "pending"


@dataclass(frozen=True)
class RunStatus:
    run: GridRun
    state: RunState
    progress: FolderProgress
    note: str
    attempts: int


def run_state(
    progress: FolderProgress, finished: bool, holder: Mapping[str, Any] | None, record: StateRecord | None
) -> tuple[RunState, str]:
    """A run's state: finished (its folder), running (a process holds its lock), failed (its last attempt, per the
    state file), interrupted (progress or a checkpoint, not running), else pending; with a note saying more."""
    if finished:
        return RunState.FINISHED, ""
    if holder is not None:
        return RunState.RUNNING, _holder_text(holder)
    if record is not None and record.outcome is Outcome.FAILED:
        return RunState.FAILED, f"{_failure(record)}; log {record.log or ''}"
    if progress.epochs or progress.serial_checkpoint or progress.learner_checkpoint:
        return RunState.INTERRUPTED, ""
    if record is not None and record.outcome is Outcome.SUBMITTED:
        return RunState.PENDING, f"job {record.job_id}"
    return RunState.PENDING, ""


def _failure(record: StateRecord | None) -> str:
    """Why a run failed, as its record says: the refusal of its folder, else its exit code."""
    if record is not None and record.error:
        return record.error
    return f"exit code {None if record is None else record.exit_code}"


def status_of(grid: Grid, run: GridRun, records: Mapping[str, StateRecord] | None = None) -> RunStatus:
    progress = read_progress(run.folder)
    record = (records if records is not None else StateFile(grid.state_file).read()).get(run.name)
    state, note = run_state(progress, is_finished(progress, run.config), run_holder(grid, run), record)
    return RunStatus(run, state, progress, note, 0 if record is None else record.attempts)


STATE_STYLES = {
    RunState.FINISHED: "green",
    RunState.RUNNING: "cyan",
    RunState.INTERRUPTED: "yellow",
    RunState.FAILED: "bold red",
    RunState.PENDING: "",
}


def print_status(grid: Grid, runs: Sequence[GridRun]) -> dict[RunState, int]:
    """The table of every run, then the totals per state; the totals."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    from dcrl.progress import ASCII_SIMPLE_HEAD

    records = StateFile(grid.state_file).read()
    statuses = [status_of(grid, run, records) for run in runs]
    table = Table(box=ASCII_SIMPLE_HEAD, show_edge=False, pad_edge=False, header_style="bold")
    for header, justify in (
        ("run", "left"),
        ("state", "left"),
        ("env steps", "right"),
        ("last", "right"),
        ("best", "right"),
        ("wall min", "right"),
        ("tries", "right"),
        *([("note", "left")] if any(status.note for status in statuses) else []),
    ):
        table.add_column(header, justify=justify, no_wrap=True)  # type: ignore[arg-type]
    for status in statuses:
        progress = status.progress
        budget = status.run.config.schedule.total_env_steps
        table.add_row(
            status.run.name,
            Text(status.state.value, style=STATE_STYLES[status.state]),
            f"{progress.env_steps:,d}/{budget:,d}",
            "-" if progress.last_success is None else f"{progress.last_success:.2f}",
            "-" if progress.best_success is None else f"{progress.best_success:.2f}",
            f"{progress.wall_seconds / 60:.1f}",
            str(status.attempts),
            *([status.note] if any(status.note for status in statuses) else []),
        )
    console = Console(highlight=False, markup=False, emoji=False, soft_wrap=False)
    needed = console.measure(table, options=console.options.update_width(10_000)).maximum
    console.width = max(console.width, needed)  # a row is never folded: a log stays one run per line
    console.print(table)
    totals = {state: sum(1 for status in statuses if status.state is state) for state in RunState}
    summary = ", ".join(f"{count} {state.value}" for state, count in totals.items() if count)
    console.print(Text(f"{_runs(len(statuses))}: {summary}"))
    return totals


# --- figures --------------------------------------------------------------------------------------------------------


class FigureError(ValueError):
    """A figure that cannot be drawn now (nothing to draw yet, or its drawing module is missing)."""


def _read_runs(runs: Sequence[GridRun]) -> tuple[dict[str, Run], list[GridRun]]:
    """The runs with at least one epoch, by name, and those without (not started, or no finished epoch yet)."""
    from dcrl.plots import EmptyRunError, read_run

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
    from dcrl.plots import describe, draw_curves, labelled_curves, preset_epoch_env_steps, save_figure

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
    """Fig. 6: the goals of each strategy's run of one task and seed at some epochs, by dcrl.goal_scatter."""
    from dcrl import goal_scatter
    from dcrl.plots import save_figure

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


# --- the command line -----------------------------------------------------------------------------------------------

experiment_app = typer.Typer(
    no_args_is_help=True,
    help="A grid of runs from a TOML file (docs/experiments.md): run it as a resumable queue, follow it, draw it.",
)

GridArgument = Annotated[Path, typer.Argument(help="The grid file (TOML; docs/experiments.md).")]
OnlyOption = Annotated[
    list[str] | None, typer.Option("--only", help="Only the runs whose name matches this glob; repeat for more.")
]


def _fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    return typer.Exit(code=2)


def _load(grid_file: Path) -> Grid:
    try:
        return load_grid(grid_file)
    except ConfigError as error:
        raise _fail(str(error)) from None


@experiment_app.command("run")
def run_command(
    grid_file: GridArgument,
    parallel: Annotated[
        int | None,
        typer.Option("--parallel", min=1, help="Runs at a time on this machine. Default: the grid's parallel."),
    ] = None,
    executor: Annotated[
        Executor,
        typer.Option("--executor", help="local: this queue; submitit-local: submitit jobs here; slurm: a Slurm array."),
    ] = Executor.LOCAL,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print what would run (start, resume, skip) and stop.")
    ] = False,
    only: OnlyOption = None,
    wait: Annotated[
        bool, typer.Option("--wait", help="slurm: wait for the jobs and report like the local queue.")
    ] = False,
) -> None:
    """Run every unfinished run of the grid: finished runs are skipped, stopped ones resumed, failed ones retried.

    Ctrl-C (or SIGTERM) stops every running run with its checkpoint and exits 130; the same command continues.
    """
    grid = _load(grid_file)
    try:
        runs = selected_runs(grid, only)
        planned = plan(grid, runs)
    except ConfigError as error:
        raise _fail(str(error)) from None
    parallel = parallel or grid.parallel
    mode = "serial" if grid.serial else "distributed"
    where = f"{parallel} at a time" if executor is not Executor.SLURM else "as Slurm jobs"
    typer.echo(f"{grid_file}: {_runs(len(runs))} in {shown(grid.out)} ({mode}, {where}, executor {executor.value})")
    if dry_run:
        counts: dict[str, int] = {}
        threads = threads_per_run(grid, parallel) if executor is not Executor.SLURM else None
        for run, decision in planned:
            if isinstance(decision, Skipped):
                counts[RunState.RUNNING.value] = counts.get(RunState.RUNNING.value, 0) + 1
                typer.echo(f"  {RunState.RUNNING.value:<8} {run.name}: {decision.reason}")
                continue
            counts[decision.action.value] = counts.get(decision.action.value, 0) + 1
            typer.echo(f"  {decision.action.value:<8} {run.name}: {decision.reason}")
            ticket = Ticket.of(grid, run, executor, threads)
            command = train_command(decision, run.folder, run.config, grid.serial, ticket.config_file)
            if command:
                typer.echo(f"           {shlex.join(command)}")
        typer.echo("would " + ", ".join(f"{verb} {count}" for verb, count in counts.items()))
        return
    if executor is Executor.SLURM:
        raise typer.Exit(code=submit_slurm(grid, runs, wait))
    todo = [run for run, decision in planned if not (isinstance(decision, Decision) and decision.action is Action.SKIP)]
    finished = len(runs) - len(todo)
    if finished:
        typer.echo(f"{_runs(finished)} already finished: skipped")
    if not todo:
        raise typer.Exit(code=_summary(grid, runs, {}, [], interrupted=False))
    raise typer.Exit(code=run_queue(grid, todo, parallel, executor, summarized=runs))


@experiment_app.command("status")
def status_command(grid_file: GridArgument, only: OnlyOption = None) -> None:
    """Every run of the grid: its state, env steps done of its budget, last and best test success, wall minutes."""
    grid = _load(grid_file)
    try:
        runs = selected_runs(grid, only)
    except ConfigError as error:
        raise _fail(str(error)) from None
    typer.echo(f"{grid_file}: {_runs(len(runs))} in {shown(grid.out)}")
    print_status(grid, runs)


@experiment_app.command("figures")
def figures_command(
    grid_file: GridArgument,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder of the figures. Default: the grid's out/figures.")
    ] = None,
    figure: Annotated[
        list[str] | None, typer.Option("--figure", help="Only the figures entry of this name; repeat for more.")
    ] = None,
) -> None:
    """Draw the grid's figures entries: curves (PNG and PDF), wall_time (a markdown table), goals (PNG and PDF)."""
    grid = _load(grid_file)
    specs = [spec for spec in grid.figures if not figure or spec.name in figure]
    unknown = sorted(set(figure or ()) - {spec.name for spec in grid.figures})
    if unknown:
        names = ", ".join(spec.name for spec in grid.figures) or "none"
        raise _fail(f"--figure {unknown[0]}: no such [[figures]] entry; allowed: {names}")
    if not specs:
        raise _fail(f"{grid_file} has no [[figures]] entry to draw")
    out_dir = out if out is not None else grid.out / "figures"
    failed = 0
    for spec in specs:
        try:
            paths, notes = DRAWERS[spec.kind](grid, spec, out_dir)
        except (FigureError, ValueError) as error:
            failed += 1
            typer.secho(f"{spec.name}: {error}", fg=typer.colors.RED, err=True)
            continue
        for note in notes:
            typer.echo(note)
        typer.echo(f"{spec.name}: wrote {', '.join(shown(path) for path in paths)}")
    if failed:
        raise typer.Exit(code=1)
