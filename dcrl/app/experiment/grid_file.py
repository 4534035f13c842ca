"""The grid file: a grid of runs from one TOML file, validated whole before anything starts (`load_grid`).

Every run's `RunConfig` is built and validated as the grid is read, and every [[figures]] entry is checked against
the grid's tasks, strategies and variants; an error names the key and what is allowed. docs/experiments.md has the
format.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from dcrl.app.experiment.grid import (
    BASE,
    FigureKind,
    FigureSpec,
    Grid,
    GridRun,
    Variant,
    XAxis,
    figure_methods,
    run_folder_name,
)
from dcrl.app.experiment.grid_values import (
    as_boolean,
    as_choice,
    as_integer,
    as_names,
    as_seeds,
    as_settings,
    as_subset,
    as_text,
    check_keys,
)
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
FIGURE_KEYS = {
    FigureKind.CURVES: ("name", "kind", "title", "tasks", "strategies", "variants", "labels", "x"),
    FigureKind.WALL_TIME: ("name", "kind", "title", "tasks", "strategies", "variants", "labels", "baseline"),
    FigureKind.GOALS: ("name", "kind", "title", "task", "strategies", "seed", "epochs", "labels"),
}
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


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
    check_keys(data, GRID_KEYS, "")
    if "out" not in data:
        raise ConfigError("out is missing; allowed: the folder of the grid's runs, relative to the grid file")
    out_text = as_text(data["out"], "out")
    out = Path(os.path.abspath(path.parent / out_text))
    parallel = as_integer(data.get("parallel", 1), "parallel", minimum=1)
    serial = as_boolean(data.get("serial", True), "serial")
    tasks = as_names(data.get("tasks"), "tasks")
    strategies = as_names(data.get("strategies"), "strategies")
    seeds = as_seeds(data.get("seeds"))
    settings = as_settings(data.get("settings", {}), "settings")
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
        description=as_text(data.get("description", ""), "description", empty=True),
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
        check_keys(body, VARIANT_KEYS, key)
        settings = as_settings(body.get("settings", {}), f"{key}.settings")
        if not settings:
            raise ConfigError(f"{key}.settings is missing or empty; allowed: the settings that differ from the base")
        own_strategies = as_subset(
            body.get("strategies", list(strategies)), strategies, f"{key}.strategies", "strategies"
        )
        own_tasks = as_subset(body.get("tasks", list(tasks)), tasks, f"{key}.tasks", "tasks")
        label = as_text(body["label"], f"{key}.label") if "label" in body else None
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
            parameters["slurm_max_num_timeout"] = as_integer(value, "slurm.max_num_timeout", minimum=0)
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
        kind = as_choice(FigureKind, entry.get("kind"), f"{where}.kind")
        if "name" not in entry:
            raise ConfigError(f"{where}.name is missing; allowed: a file name without suffix (letters, digits, _.+-)")
        name = as_text(entry["name"], f"{where}.name")
        if not NAME.fullmatch(name):
            raise ConfigError(f"{where}.name = {name!r}; allowed: letters, digits and _ . + - (it names the files)")
        if name in {figure.name for figure in figures}:
            raise ConfigError(f"{where}.name = {name!r} is the name of an earlier figure; allowed: a new name")
        where = f"figures[{index}] ({name})"
        check_keys(entry, FIGURE_KEYS[kind], where)
        title = as_text(entry.get("title", ""), f"{where}.title", empty=True)
        strategies = as_subset(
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
            task = as_text(entry["task"], f"{where}.task")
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
        tasks = as_subset(entry.get("tasks", list(grid.tasks)), grid.tasks, f"{where}.tasks", "tasks")
        variants = as_subset(
            entry.get("variants", list(variant_names)),
            variant_names,
            f"{where}.variants",
            f"variants ({BASE} for the base settings)",
        )
        x = as_choice(XAxis, entry.get("x", XAxis.EPOCHS), f"{where}.x")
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
