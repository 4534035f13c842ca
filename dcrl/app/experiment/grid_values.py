"""The checks of a grid file's values: each returns the value it was given, of the type asked for, or raises a
ConfigError naming the key and what is allowed."""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from dcrl.core.errors import ConfigError

ChoiceT = TypeVar("ChoiceT", bound=enum.StrEnum)
# Settings the grid itself gives each run; in [settings] or a variant's settings they would be overridden anyway.
GRID_OWNED = {
    "env_id": "tasks",
    "seed": "seeds",
    "run_dir": "out (the grid names each run's folder)",
    "curriculum.strategy": "strategies",
}


def check_keys(data: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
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


def as_choice(kind: type[ChoiceT], value: Any, key: str) -> ChoiceT:
    """`value` as a member of the string enum `kind`; ConfigError naming `key` and the allowed values."""
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"{key} = {value!r}; allowed: {', '.join(kind)}") from None


def as_text(value: Any, key: str, empty: bool = False) -> str:
    if not isinstance(value, str) or (not value and not empty):
        raise ConfigError(f"{key} = {value!r}; allowed: a{'' if empty else ' non-empty'} string")
    return value


def as_integer(value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{key} = {value!r}; allowed: an integer >= {minimum}")
    return value


def as_boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{key} = {value!r}; allowed: true or false")
    return value


def as_names(value: Any, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(item, str) and item for item in value):
        raise ConfigError(f"{key} = {value!r}; allowed: a non-empty list of strings")
    repeated = sorted({item for item in value if value.count(item) > 1})
    if repeated:
        raise ConfigError(f"{key}: {repeated[0]!r} is listed twice; allowed: each once")
    return tuple(value)


def as_subset(value: Any, allowed: Sequence[str], key: str, of: str) -> tuple[str, ...]:
    names = as_names(value, key)
    for name in names:
        if name not in allowed:
            raise ConfigError(f"{key}: {name!r} is not in {of}; allowed: {', '.join(allowed)}")
    return names


def as_seeds(value: Any) -> tuple[int, ...]:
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


def as_settings(value: Any, key: str) -> dict[str, Any]:
    """A table in config.json's layout; the settings the grid owns (GRID_OWNED) are refused, naming where they go."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key} must be a table of settings in the layout of config.json")
    for owned, instead in GRID_OWNED.items():
        section, _, name = owned.rpartition(".")
        table = value.get(section, {}) if section else value
        if isinstance(table, Mapping) and name in table:
            raise ConfigError(f"{key}.{owned}: set by the grid's {instead}; allowed: every other setting")
    return dict(value)
