"""Training schedules shipped as files, one TOML per preset, in the style of rl-baselines3-zoo's hyperparameter files.

A preset is a partial config: `[default.<section>]` tables for every task, then `[tasks."<env id>".<section>]` on
top for one task. `extends = "<preset>"` starts from another preset's settings for the task, so a preset that
changes one setting of another declares only that one. `dcrl train --preset NAME` layers it between `RunConfig`'s
defaults and a `--config` file, and the name is recorded in config.json (`preset`), so a run folder says which
schedule made it.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Any

from dcrl.core.errors import ConfigError

DEFAULT_PRESET = "paper"
"""What `dcrl train` runs without --preset: the paper's schedule, measured to learn FetchPush (docs/usage.md,
docs/results.md); `fast` learns it in fewer env steps but is not the paper's algorithm, so it is opt-in."""


def preset_names() -> list[str]:
    return sorted(
        entry.name.removesuffix(".toml")
        for entry in resources.files(__package__).iterdir()
        if entry.name.endswith(".toml")
    )


def preset_settings(name: str, env_id: str) -> dict[str, Any]:
    """The settings preset `name` gives task `env_id`: the preset it extends (if any), then its defaults, then the
    task's own table, each merged on top of the one before."""
    return _preset_settings(name, env_id, ())


def _preset_settings(name: str, env_id: str, extending: tuple[str, ...]) -> dict[str, Any]:
    names = preset_names()
    if name not in names:
        where = f"preset {extending[-1]}: extends" if extending else "preset"
        raise ConfigError(f"{where} = {name!r}; allowed: {', '.join(names)}")
    if name in extending:
        raise ConfigError(f"preset {name}: extends itself ({' -> '.join((*extending, name))})")
    data = tomllib.loads(resources.files(__package__).joinpath(f"{name}.toml").read_text())
    unknown = sorted(set(data) - {"extends", "default", "tasks"})
    if unknown:
        raise ConfigError(f"preset {name}: unknown key {unknown[0]!r}; allowed: extends, default, tasks")
    base = _preset_settings(data["extends"], env_id, (*extending, name)) if "extends" in data else {}
    own = merge_settings(data.get("default", {}), data.get("tasks", {}).get(env_id, {}))
    return merge_settings(base, own)


def merge_settings(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`base` with `overrides` on top, table by table (a nested table merges, any other value replaces)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_settings(merged[key], value)
        else:
            merged[key] = value
    return merged
