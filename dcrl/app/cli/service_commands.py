"""The services as commands: `dcrl learner`, `dcrl curriculum`, `dcrl actor`, and `dcrl router` and `dcrl status`
for the network they share.

Each service command takes the run's settings (`takes_config`) and the `ServiceOptions`, builds its config, keys and
Zenoh session (`service_setup`) and runs the service until it stops.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from dcrl.app.cli.config_flags import GivenSettings, as_overrides, build_config, given_settings, takes_config
from dcrl.app.cli.shared_options import (
    ConnectOption,
    ListenOption,
    LogLevel,
    ModeOption,
    PortOption,
    RunName,
    ServiceOptions,
    ZenohConfigOption,
    fail,
)
from dcrl.core.errors import ConfigError
from dcrl.core.resume import Intent, Mode, plan_run, resumes
from dcrl.core.settings import DeclaredSetting

ResumeServiceOption = Annotated[
    bool, typer.Option("--resume", help="Continue from the checkpoint in --run-dir (its versions and counters go on).")
]
ContinueOption = Annotated[
    bool,
    typer.Option(
        "--continue",
        help="Resume if --run-dir holds this service's checkpoint, else start: what a restarted service wants.",
    ),
]


@dataclass(frozen=True)
class ResumeOptions:
    """--resume and --continue, which the learner and the curriculum take: a group of options, as `ServiceOptions`."""

    resume: ResumeServiceOption = False
    continue_run: ContinueOption = False

    def intent(self, run_dir: Path | None) -> Intent:
        """What they ask of a service (--resume first); either needs --run-dir."""
        if (self.resume or self.continue_run) and run_dir is None:
            raise fail("--resume and --continue need --run-dir: the run folder that holds the checkpoint")
        return Intent.asked(self.resume, self.continue_run)


def session_config(
    mode: str | None, connect: list[str] | None, listen: list[str] | None, zenoh_config: Path | None, port: int
):
    from dcrl.protocol.session import SessionConfig

    return SessionConfig(
        mode=mode,  # type: ignore[arg-type]
        connect=tuple(connect or ()),
        listen=tuple(listen or ()),
        config_file=zenoh_config,
        loopback_port=port,
    )


def service_setup(service: ServiceOptions, given: GivenSettings, resume_dir: Path | None = None):
    """The config, keys and session of a service; with `resume_dir`, the config is that run's own (or --config's)."""
    from dcrl.core.logs import configure_logging

    config_file = service.config_file
    if resume_dir is not None:
        config_file = config_file or resume_dir / "config.json"
        # A flag that agrees with the run's own config.json is harmless (a restarted container repeats its command
        # line: compose's `--env ... --continue`); one that would change the run is refused.
        try:
            own = build_config(config_file, {}).to_dict()

            def changes_the_run(name: str, entry: DeclaredSetting, value: Any) -> bool:
                with_flag = build_config(config_file, as_overrides({name: (entry, value)}))
                return name != "run_dir" and with_flag.to_dict() != own

            changed = [entry.flag for name, (entry, value) in given.items() if changes_the_run(name, entry, value)]
        except ConfigError as error:
            raise fail(str(error)) from None
        if changed:
            raise fail(f"--resume continues the run with its own config.json: leave out {', '.join(changed)}")
    try:
        config = build_config(config_file, as_overrides(given))
    except ConfigError as error:
        raise fail(str(error)) from None
    keys, session = network_setup(
        service.run, service.mode, service.connect, service.listen, service.zenoh_config, service.port
    )
    configure_logging(service.log_level)
    return config, keys, session


def network_setup(
    run: str,
    mode: str | None,
    connect: list[str] | None,
    listen: list[str] | None,
    zenoh_config: Path | None,
    port: int,
):
    """The keys of `run` and the session of the network flags; a client's router is checked before anything starts."""
    from dcrl.protocol import Keys
    from dcrl.protocol.session import SessionError, build_zenoh_config, open_session

    try:
        keys = Keys(run)
        session = session_config(mode, connect, listen, zenoh_config, port)
        client = json.loads(build_zenoh_config(session).get_json("mode")) == "client"
    except ConfigError as error:
        raise fail(str(error)) from None
    if client:
        # A client fails at once without its router: say so here, in one line, not in a traceback per process.
        try:
            open_session(session).close()
        except SessionError as error:
            raise fail(f"{error}; start `dcrl router` (or zenohd) there first, or check --connect") from None
    return keys, session


def given_run_dir(given: GivenSettings) -> Path | None:
    """The --run-dir flag: where a service keeps its checkpoint, and the folder --resume and --continue read."""
    return Path(given["run_dir"][1]) if "run_dir" in given else None


@takes_config
def learner(
    ctx: typer.Context,
    service: ServiceOptions,
    resume_options: ResumeOptions,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the run already in --run-dir.")] = False,
) -> None:
    """The DDPG + HER learner: takes episodes, trains at the samples-per-insert ratio, broadcasts weights,
    evaluates every epoch and writes the run folder."""
    from dcrl.core.runs import RunFolder, default_run_dir, holding_run_folder
    from dcrl.services.learner.service import run_learner
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    given = given_settings(ctx)
    run_dir = given_run_dir(given)
    intent = resume_options.intent(run_dir)
    resuming = run_dir is not None and resumes(run_dir, Mode.LEARNER, intent)
    config, keys, session = service_setup(service, given, run_dir if resuming else None)
    path = run_dir or config.run_dir or default_run_dir(config)
    state = None
    with contextlib.ExitStack() as held:
        try:
            # One learner per folder, however it was started: a second one would interleave its checkpoints.
            held.enter_context(holding_run_folder(path, "learner"))
            plan = plan_run(path, Mode.LEARNER, intent, overwrite)
            if plan.resumes:
                from dcrl.core.checkpoint import load_checkpoint

                state = load_checkpoint(plan.checkpoint)  # once: the service resumes from this state
                folder = RunFolder.resume(path, config, int(state["env_steps"]))
            else:
                folder = RunFolder(path, config, overwrite=plan.overwrites)
        except ConfigError as error:
            raise fail(str(error)) from None
        held.callback(folder.close)
        with ServiceRuntime("learner", f"learner-{os.getpid()}", keys, session) as runtime:
            install_signal_handlers(runtime.request_stop)
            run_learner(config, runtime, folder, resume_state=state)


@takes_config
def curriculum(
    ctx: typer.Context,
    service: ServiceOptions,
    resume_options: ResumeOptions,
) -> None:
    """The curriculum: goal buffers, density models, exploration goals and epsilon, published on every change.

    It keeps a checkpoint only where --run-dir says (a run folder named by --config alone is the learner's)."""
    from dcrl.core.runs import holding_run_folder
    from dcrl.services.curriculum.service import run_curriculum
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    given = given_settings(ctx)
    run_dir = given_run_dir(given)
    intent = resume_options.intent(run_dir)
    resuming = run_dir is not None and resumes(run_dir, Mode.CURRICULUM, intent)
    config, keys, session = service_setup(service, given, run_dir if resuming else None)
    with contextlib.ExitStack() as held:
        if run_dir is not None:
            try:  # one curriculum per folder: a second one would interleave its checkpoints
                held.enter_context(holding_run_folder(run_dir, "curriculum"))
                resuming = plan_run(run_dir, Mode.CURRICULUM, intent).resumes
            except ConfigError as error:
                raise fail(str(error)) from None
        with ServiceRuntime("curriculum", "0", keys, session) as runtime:
            install_signal_handlers(runtime.request_stop)
            run_curriculum(config, runtime, run_dir, resume=resuming)


@takes_config
def actor(
    ctx: typer.Context,
    *,
    n: Annotated[int, typer.Option("--n", min=1, help="Rollout processes to start.")] = 1,
    first_id: Annotated[
        int | None, typer.Option("--first-id", min=0, help="Id (and seed stream) of the first; default random.")
    ] = None,
    service: ServiceOptions,
) -> None:
    """N rollout actors: play episodes with the newest policy, pursue exploration goals with probability epsilon,
    publish whole episodes."""
    from dcrl.services.actor.service import random_actor_id, run_actor_group

    config, keys, session = service_setup(service, given_settings(ctx))
    start = first_id if first_id is not None else random_actor_id()
    raise typer.Exit(code=run_actor_group(config, session, keys.run, n, start, service.log_level))


def router(
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
) -> None:
    """A Zenoh router in this Python process, for hosts without the zenohd binary: services connect to it."""
    import threading

    from dcrl.core.logs import configure_logging
    from dcrl.protocol.session import build_zenoh_config, open_session
    from dcrl.services.runtime import install_signal_handlers, watch_parent

    configure_logging(log_level)
    try:
        session = session_config("router", None, listen, zenoh_config, port)
        # What is in force: the flags, else the config file's endpoints (a secured router's tls/...), else loopback.
        endpoints = json.loads(build_zenoh_config(session).get_json("listen/endpoints"))
        if isinstance(endpoints, dict):  # zenoh's per-mode form, {"router": [...], "peer": [...]}
            endpoints = endpoints.get("router", [])
    except ConfigError as error:
        raise fail(str(error)) from None
    stop = threading.Event()
    install_signal_handlers(lambda reason: stop.set())
    watch_parent(lambda reason: stop.set(), stop)  # started by a launcher or a test: stop with it
    with open_session(session):
        typer.echo(f"router listening on {', '.join(map(str, endpoints))}")
        while not stop.is_set():
            stop.wait(0.5)


def status_command(
    run: RunName = "default",
    mode: ModeOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    once: Annotated[
        bool, typer.Option("--once", help="Show the run once, after --wait seconds, and exit. Default: redraw.")
    ] = False,
    as_json: Annotated[
        bool,
        typer.Option("--json", help="One JSON object per view (services, their fields, healthy) instead of a table."),
    ] = False,
    wait: Annotated[
        float,
        typer.Option("--wait", min=0.0, help="Seconds to listen before the first view (services report about 1 Hz)."),
    ] = 5.0,
    interval: Annotated[float, typer.Option("--interval", min=0.1, help="Seconds between redraws.")] = 2.0,
    log_level: LogLevel = "warning",
) -> None:
    """Every service of a run, read only: presence, env steps, rates, policy version and lag, rejected, lost,
    restarts, STALLED. A secured router's run needs --zenoh-config monitor.json5.

    Exit code 0 when the learner, the curriculum and an actor are there and the learner is not stalled, 1 when a
    service is missing or the run stalls (--once; else the last view's, on Ctrl-C), 2 for a bad option or network.
    """
    from dcrl.app.monitor import watch_run
    from dcrl.core.logs import configure_logging

    keys, session = network_setup(run, mode, connect, listen, zenoh_config, port)
    configure_logging(log_level)
    raise typer.Exit(code=watch_run(session, keys, sys.stdout, once, as_json, wait, interval))
