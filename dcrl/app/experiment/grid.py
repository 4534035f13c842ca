"""The grid file: a grid of runs from one TOML file, validated whole before anything starts (`load_grid`).

Each (task, strategy, variant, seed) is one `GridRun` with its folder and its validated `RunConfig`; a `FigureSpec`
is one [[figures]] entry, checked against the grid's tasks, strategies and variants (`figure_runs` selects its runs).
docs/experiments.md has the format.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

from dcrl.core.config import RunConfig
from dcrl.core.errors import ConfigError, not_a_readable_file
from dcrl.core.presets import DEFAULT_PRESET, merge_settings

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


STATE_FILE = "experiment-state.json"
"""The state file's name, in the grid's out folder (dcrl.app.experiment.state.StateFile)."""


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
    problem = not_a_readable_file("grid file", path, "pass the TOML file of the grid (e.g. one in experiments/)")
    if problem is not None:
        raise ConfigError(problem)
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
    for index, task in enumerate(tasks):  # dcrl.core.config's own checks and messages, before any combination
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
        raise ConfigError(f"{key}.preset = {preset!r}; allowed: a preset's name (dcrl/core/presets/)")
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
