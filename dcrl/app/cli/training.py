"""`dcrl train`: training on this machine, serially or as services, new or resumed; and `dcrl envs`, the tasks it
can train on."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dcrl.app import api
from dcrl.app.cli.config_flags import as_overrides, build_config, given_settings, takes_config
from dcrl.app.cli.shared_options import ConfigFile, fail
from dcrl.core.errors import ConfigError
from dcrl.core.resume import Intent, Mode, plan_run, refuse_resume_flags, resumed_config, trained_mode


@takes_config
def train(
    ctx: typer.Context,
    config_file: ConfigFile = None,
    serial: Annotated[
        bool | None,
        typer.Option(
            "--serial",
            help="All components in one process, no Zenoh. Default: off: the services as processes; with --resume, "
            "the way the run was trained.",
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Continue the stopped run in this folder with its own config.json (only --steps, --device and "
            "--precision may change). Default: none: a new run."
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace the run already in --run-dir. Default: off: a folder that holds a run is refused.",
        ),
    ] = False,
    progress_interval: Annotated[
        float,
        typer.Option(
            "--progress-interval",
            min=0.0,
            help="Seconds between progress rows (serial: checked after each round, 0 a row after every round). "
            "Default: 2.0.",
            show_default=False,
        ),
    ] = 2.0,
) -> None:
    """Train on this machine: curriculum, learner and actors, with live progress and a run folder.

    Exit code 0 when the run finished, 2 for a setting or folder refused before anything started, 130 when SIGINT
    or SIGTERM stopped it (with a checkpoint: continue with --resume), 1 when a service stopped for good.
    """
    given = given_settings(ctx)
    try:
        if resume is not None:
            given_options = {"--config": config_file is not None, "--overwrite": overwrite}
            refuse_resume_flags(
                {name: entry.flag for name, (entry, _) in given.items()},
                [option for option, is_given in given_options.items() if is_given],
            )
            config = resumed_config(resume, as_overrides(given))
            # The run as it was trained: refuses a folder without any checkpoint. --serial given asks for the serial
            # one, and api.train's own plan refuses a folder that lacks it.
            as_trained = plan_run(resume, trained_mode(resume), Intent.RESUME)
            serial = as_trained.mode is Mode.SERIAL if serial is None else serial
        else:
            serial = bool(serial)  # not given: a new run is distributed
            config = build_config(config_file, as_overrides(given), actors_share_machine=not serial)
    except ConfigError as error:
        raise fail(str(error)) from None
    try:
        result = api.train(
            config, serial=serial, resume=resume is not None, overwrite=overwrite, progress_interval=progress_interval
        )
    except ConfigError as error:
        raise fail(str(error)) from None
    except api.TrainingError:
        raise typer.Exit(code=1) from None  # the launcher said which service, and where its logs are
    if result.stopped:
        raise typer.Exit(code=130)


def envs() -> None:
    """List every task dcrl can train on, its goal space and where it comes from."""
    from dcrl.core.envs import TASKS

    typer.echo(f"{'id':<28} {'obs':>4} {'goal':>4} {'act':>4} {'delta':>6} {'steps':>5}  source: description")
    for spec in sorted(TASKS.values(), key=lambda s: s.env_id):
        typer.echo(
            f"{spec.env_id:<28} {spec.observation_dim:>4} {spec.goal_dim:>4} {spec.action_dim:>4} "
            f"{spec.distance_threshold:>6.3f} {spec.max_episode_steps:>5}  {spec.source}: {spec.description}"
        )
