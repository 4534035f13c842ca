"""Training schedules shipped as files, one TOML per preset, in the style of rl-baselines3-zoo's hyperparameter files.

A preset is a partial config: `[default.<section>]` tables for every task, then `[tasks."<env id>".<section>]` on
top for one task. `dcrl train --preset NAME` layers it between `RunConfig`'s defaults and a `--config` file, and the
name is recorded in config.json (`preset`), so a run folder says which schedule made it.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Any

from dcrl.errors import ConfigError

DEFAULT_PRESET = "paper"
"""What `dcrl train` runs without --preset: the only schedule measured to learn FetchPush (README, docs/results.md)."""


def preset_names() -> list[str]:
    return sorted(
        entry.name.removesuffix(".toml")
        for entry in resources.files(__package__).iterdir()
        if entry.name.endswith(".toml")
    )


def preset_settings(name: str, env_id: str) -> dict[str, Any]:
    """The settings preset `name` gives task `env_id`: its defaults with the task's own table merged on top."""
    names = preset_names()
    if name not in names:
        raise ConfigError(f"preset = {name!r}; allowed: {', '.join(names)}")
    data = tomllib.loads(resources.files(__package__).joinpath(f"{name}.toml").read_text())
    unknown = sorted(set(data) - {"default", "tasks"})
    if unknown:
        raise ConfigError(f"preset {name}: unknown table {unknown[0]!r}; allowed: default, tasks")
    return merge_settings(data.get("default", {}), data.get("tasks", {}).get(env_id, {}))


def merge_settings(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`base` with `overrides` on top, table by table (a nested table merges, any other value replaces)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_settings(merged[key], value)
        else:
            merged[key] = value
    return merged
