"""The options several commands share, and how a command refuses what it was given.

`ServiceOptions` is the one declaration of what every service (`learner`, `curriculum`, `actor`) takes besides the
settings: its config file, the run's namespace, the Zenoh network and the log level. A command takes it as one
parameter, which `takes_config` (config_flags.py) turns into one flag per field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer


def fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    return typer.Exit(code=2)


ConfigFile = Annotated[
    Path | None,
    typer.Option(
        "--config",
        help="TOML or JSON file of settings (layout of a run's config.json). Default: none: the preset's settings.",
    ),
]
RunName = Annotated[str, typer.Option("--run", help="Run namespace: every key lives under dcrl/<run>/.")]
ModeOption = Annotated[str | None, typer.Option("--mode", help="Zenoh mode: peer (default), client or router.")]
ConnectOption = Annotated[
    list[str] | None, typer.Option("--connect", help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447; repeat.")
]
ListenOption = Annotated[
    list[str] | None, typer.Option("--listen", help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447; repeat.")
]
ZenohConfigOption = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="Zenoh json5 config file (TLS, auth, ...); default $ZENOH_CONFIG."),
]
PortOption = Annotated[
    int, typer.Option("--port", help="Loopback rendezvous port when no endpoint is given (one machine).")
]
LogLevel = Annotated[str, typer.Option("--log-level", help="debug, info, warning or error.")]


@dataclass(frozen=True)
class ServiceOptions:
    """What every service takes besides the settings: each field an option, in the order --help shows them."""

    config_file: ConfigFile = None
    run: RunName = "default"
    mode: ModeOption = None
    connect: ConnectOption = None
    listen: ListenOption = None
    zenoh_config: ZenohConfigOption = None
    port: PortOption = 7447
    log_level: LogLevel = "info"
