"""The `dcrl` command line: the app, its commands in the order --help lists them, and `main`, the console entry point.

The commands live by what they do: `training` (`train`, `envs`), `service_commands` (`learner`, `curriculum`,
`actor`, `router`, `status`), `results` (`play`, `plot`), `secure` (`secure init`) and dcrl/app/experiment
(`experiment`). `config_flags` makes a flag of every setting for the commands that take a config, and
`shared_options` declares the options several commands share.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from dcrl.app.cli.results import play_command, plot
from dcrl.app.cli.secure import secure_app
from dcrl.app.cli.service_commands import actor, curriculum, learner, router, status_command
from dcrl.app.cli.training import envs, train
from dcrl.app.experiment import experiment_app
from dcrl.core.errors import ConfigError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="dcrl: density-based curriculum for multi-goal RL with sparse rewards (DDPG + HER, Fetch tasks).",
)


def show_version(value: bool) -> None:
    if value:
        from dcrl import __version__

        typer.echo(f"dcrl {__version__}")
        raise typer.Exit()


@app.callback()
def options(
    version: Annotated[
        bool, typer.Option("--version", callback=show_version, is_eager=True, help="Print dcrl's version and exit.")
    ] = False,
) -> None:
    # The app's own options (typer takes a command group's options from its callback); its help is the app's.
    pass


app.command()(train)
app.command()(envs)
app.command()(learner)
app.command()(curriculum)
app.command()(actor)
app.command()(router)
app.command("status")(status_command)
app.command("play")(play_command)
app.command()(plot)
app.add_typer(secure_app, name="secure")
app.add_typer(experiment_app, name="experiment")


def main() -> None:
    from dcrl.protocol.session import SessionError

    try:
        app()
    except (ConfigError, SessionError) as error:
        typer.secho(f"error: {error}", fg=typer.colors.RED, err=True)
        sys.exit(2)
