"""How a setting is declared once and what is derived from that declaration.

A setting is a field of one of `RunConfig`'s frozen dataclasses, declared with `setting(default, help, allowed)`:
its default, one line of help and an `Allowed` (the values it admits, in words and as a test). From that one
declaration come the check of a value (`check_setting`), the parsing of a config file's plain value (`Allowed.parse`),
the command-line flag of every command that takes a config (dcrl/app/cli/config_flags.py) and the settings table of
docs/settings.md (`settings_table`).

Why not pydantic (installed, and it would validate well): the section dataclasses are built, copied with
`dataclasses.replace` and only then validated all over the code and the tests (an actor host may read a learner's
config whose device it lacks), while a pydantic model validates as it is built; pydantic's own messages would have to
be rewritten into this project's "name = value; allowed: ..." form anyway, which `Allowed.words` already says; and the
checks that matter most need the task (the augmentation radius against its success threshold), which no per-field
validator has. What remains per field (a type and a range) is a dozen small `Allowed` constructors below.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from dcrl.core.errors import ConfigError

SETTING = "dcrl.setting"
"""The key of a field's metadata that holds its `Setting`."""


def _unchanged(raw: Any) -> Any:
    return raw


@dataclass(frozen=True)
class Allowed:
    """The values a setting admits.

    `words` say it in an error ("allowed: ..."), in --help and in docs/settings.md; `admits` tests a value of the
    setting's type; `parse` turns a config file's or a flag's plain value (a string for an enum or a path, an int for
    a float) into that type and leaves anything it cannot parse as it is, for `admits` to refuse; `flag_type` is what
    the command line parses a flag's text into.
    """

    words: str
    admits: Callable[[Any], bool]
    flag_type: type
    parse: Callable[[Any], Any] = _unchanged


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)  # True is an int to Python, not to a config


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _int_to_float(raw: Any) -> Any:
    return float(raw) if _is_int(raw) else raw  # TOML and JSON write 1.0 as 1


def integer_at_least(minimum: int, note: str = "") -> Allowed:
    words = f"an integer > {minimum - 1}" if minimum > 0 else f"an integer >= {minimum}"
    return Allowed(words + note, lambda v: _is_int(v) and v >= minimum, int)


def number_above(bound: float) -> Allowed:
    return Allowed(f"a finite number > {bound:g}", lambda v: _is_number(v) and v > bound, float, _int_to_float)


def number_at_least(bound: float) -> Allowed:
    return Allowed(f"a finite number >= {bound:g}", lambda v: _is_number(v) and v >= bound, float, _int_to_float)


def any_number(words: str) -> Allowed:
    """A finite number whose range depends on more than the setting (RunConfig.validate checks it against the task)."""
    return Allowed(words, _is_number, float, _int_to_float)


def strictly_between(low: float, high: float) -> Allowed:
    return Allowed(
        f"strictly between {low} and {high}", lambda v: _is_number(v) and low < v < high, float, _int_to_float
    )


def inclusive(low: float, high: float) -> Allowed:
    return Allowed(f"{low} to {high} inclusive", lambda v: _is_number(v) and low <= v <= high, float, _int_to_float)


def one_of(choices: type[enum.StrEnum]) -> Allowed:
    values = {member.value: member for member in choices}
    return Allowed(
        ", ".join(values),
        lambda v: isinstance(v, choices),
        choices,
        lambda raw: values.get(raw, raw) if isinstance(raw, str) else raw,
    )


def number_or_one_of(choices: type[enum.StrEnum]) -> Allowed:
    """A number > 0 or a named rule; on the command line both arrive as text, so a numeral parses to a float."""
    values = {member.value: member for member in choices}

    def parse(raw: Any) -> Any:
        if isinstance(raw, str) and raw not in values:
            try:
                return float(raw)
            except ValueError:
                return raw
        return values.get(raw, raw) if isinstance(raw, str) else _int_to_float(raw)

    return Allowed(
        f"a finite number > 0 or one of {', '.join(repr(value) for value in values)}",
        lambda v: isinstance(v, choices) or (_is_number(v) and v > 0),
        str,
        parse,
    )


def text_of(words: str, admits: Callable[[str], bool]) -> Allowed:
    return Allowed(words, lambda v: isinstance(v, str) and admits(v), str)


def boolean() -> Allowed:
    return Allowed("true or false", lambda v: isinstance(v, bool), bool)


def a_path() -> Allowed:
    return Allowed(
        "a path, as a non-empty string",
        lambda v: isinstance(v, Path) and str(v) != "",
        Path,
        lambda raw: Path(raw) if isinstance(raw, str) and raw else raw,
    )


@dataclass(frozen=True)
class Setting:
    """What a field of a config section is, beyond its type: one line of help, what it admits, and its flag.

    `flag` is the command-line name when it is not the field's own (`--env` for `env_id`); `unset` says what leaving
    an optional setting out (None) means, and makes None allowed.
    """

    help: str
    allowed: Allowed
    flag: str | None = None
    unset: str | None = None

    @property
    def words(self) -> str:
        return self.allowed.words if self.unset is None else f"{self.allowed.words}, or leave it out for {self.unset}"


def setting(
    default: Any, help: str, allowed: Allowed, *, flag: str | None = None, unset: str | None = None
) -> Any:  # Any, as dataclasses.field's own result is, so that the field keeps its declared type
    """A dataclass field with its declaration: `batch_size: int = setting(256, "Per update.", integer_at_least(1))`."""
    return field(default=default, metadata={SETTING: Setting(help, allowed, flag, unset)})


@dataclass(frozen=True)
class DeclaredSetting:
    """One setting where it sits: its section (empty at the top level), its key, and its declaration."""

    section: str
    key: str
    declaration: Setting
    default: Any

    @property
    def name(self) -> str:
        """The name in config.json's layout and in error messages: `curriculum.alpha`, `seed`."""
        return f"{self.section}.{self.key}" if self.section else self.key

    @property
    def flag(self) -> str:
        return self.declaration.flag or "--" + self.key.replace("_", "-")


def declared_settings(config_class: type) -> Iterator[DeclaredSetting]:
    """Every setting of a config class: its own fields with a declaration, then each section's (a field whose default
    is a dataclass), in declaration order."""
    for config_field in dataclasses.fields(config_class):
        if SETTING in config_field.metadata:
            yield DeclaredSetting("", config_field.name, config_field.metadata[SETTING], config_field.default)
    for config_field in dataclasses.fields(config_class):
        section = config_field.default_factory
        if SETTING not in config_field.metadata and isinstance(section, type) and dataclasses.is_dataclass(section):
            for section_field in dataclasses.fields(section):
                declaration = section_field.metadata[SETTING]  # a section field without one is a bug: fail loudly
                yield DeclaredSetting(config_field.name, section_field.name, declaration, section_field.default)


def check_setting(name: str, declaration: Setting, value: Any) -> None:
    """Refuse a value its declaration does not admit, naming it and what is allowed."""
    if value is None and declaration.unset is not None:
        return
    if not declaration.allowed.admits(value):
        shown = value.value if isinstance(value, enum.Enum) else str(value) if isinstance(value, Path) else value
        raise ConfigError(f"{name} = {shown!r}; allowed: {declaration.words}")


def check_fields(config: Any, where: str = "") -> None:
    """Check every declared field of a config, and of each of its sections, against its declaration."""
    for config_field in dataclasses.fields(config):
        value = getattr(config, config_field.name)
        if SETTING in config_field.metadata:
            check_setting(where + config_field.name, config_field.metadata[SETTING], value)
        else:
            check_fields(value, f"{where}{config_field.name}.")


T = TypeVar("T")


def from_plain(config_class: type[T], data: Any, where: str = "") -> T:
    """A config section from its plain (JSON or TOML) table: unknown keys refused, values parsed and checked."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where.rstrip('.') or 'config'} must be a table of settings, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(config_class)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        place = where.rstrip(".") or "the top level"
        raise ConfigError(f"unknown setting {where}{unknown[0]!r}; allowed in {place}: {', '.join(sorted(fields))}")
    values: dict[str, Any] = {}
    for key, raw in data.items():
        config_field = fields[key]
        if SETTING in config_field.metadata:
            declaration: Setting = config_field.metadata[SETTING]
            values[key] = declaration.allowed.parse(raw)
            check_setting(where + key, declaration, values[key])
        else:
            section = config_field.default_factory
            assert isinstance(section, type), f"{key} is neither a setting nor a section"
            values[key] = from_plain(section, raw, f"{where}{key}.")
    return config_class(**values)


def to_plain(value: Any) -> Any:
    """A config as plain values (the layout of config.json): enums by value, paths as strings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    return value


def shown_default(entry: DeclaredSetting, per_preset: dict[str, Any]) -> str:
    """A setting's default as --help and docs/settings.md show it: its plain value under each preset (the command line's
    default preset first), the presets that agree named together, or one value where all of them agree."""

    def words(value: Any) -> str:
        if value is None:
            return f"unset: {entry.declaration.unset}"
        return str(value).lower() if isinstance(value, bool) else str(value)

    presets_by_value: dict[str, list[str]] = {}  # in order of first appearance: the default preset's value first
    for name, value in per_preset.items():
        presets_by_value.setdefault(words(value), []).append(name)
    if len(presets_by_value) == 1:
        return next(iter(presets_by_value))
    return ", ".join(f"{value} ({', '.join(names)})" for value, names in presets_by_value.items())


def settings_table(entries: list[DeclaredSetting], defaults: dict[str, str]) -> str:
    """docs/settings.md's table (Markdown), one row per setting; `defaults` maps a name to its shown default."""

    def cell(text: str) -> str:  # a | would end the cell, and <env> would read as an HTML tag
        return text.replace("|", "\\|").replace("<", "&lt;")

    rows = ["| setting | flag | default | allowed | what it is |", "|---|---|---|---|---|"]
    for entry in entries:
        cells = (f"`{entry.name}`", f"`{entry.flag}`", defaults[entry.name], entry.declaration.words)
        rows.append("| " + " | ".join(cell(text) for text in (*cells, entry.declaration.help)) + " |")
    return "\n".join(rows) + "\n"
