"""Errors a user can act on."""

from pathlib import Path


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the value and what is allowed."""


def not_a_readable_file(what: str, path: Path, hint: str) -> str | None:
    """None where `path` is a regular file; else one sentence saying what `path` is instead, then `hint`.

    A directory is named as one (and its `config.json`, where it holds one, e.g. a run folder, offered), not said
    not to exist.
    """
    if path.is_file():
        return None
    if path.is_dir():
        inside = path / "config.json"
        offer = f" (did you mean {inside}?)" if inside.is_file() else ""
        return f"{what} {path} is a directory, not a file{offer}; {hint}"
    if path.exists():
        return f"{what} {path} is not a regular file; {hint}"
    return f"{what} {path} does not exist; {hint}"
