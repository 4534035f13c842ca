"""Errors a user can act on."""


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the value and what is allowed."""
