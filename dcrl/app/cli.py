"""The `dcrl` command line: `dcrl train`, the services, `dcrl envs`.

Settings come from, in rising precedence: the defaults of `RunConfig`, a preset, a `--config` file (TOML or JSON, the
layout of `config.json` in a run folder), then the flags. Every command that takes a config (`train`, `learner`,
`curriculum`, `actor`) has a flag for every setting, made from the setting's declaration (dcrl/core/settings.py) by
`takes_config`. Every bad value is refused before anything starts.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import os
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from dcrl.app import api
from dcrl.app.experiment import experiment_app
from dcrl.core.config import RunConfig, shown_defaults
from dcrl.core.errors import ConfigError, not_a_readable_file
from dcrl.core.presets import DEFAULT_PRESET, merge_settings, preset_names
from dcrl.core.runs import LEARNER_CHECKPOINT, SERIAL_CHECKPOINT, trained_serially
from dcrl.core.settings import DeclaredSetting, declared_settings, to_plain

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


ConfigFile = Annotated[
    Path | None,
    typer.Option(
        "--config",
        help="TOML or JSON file of settings (layout of a run's config.json). Default: none: the preset's settings.",
    ),
]


def setting_parameter(entry: DeclaredSetting, default: str) -> inspect.Parameter:
    """The flag of one setting, as the keyword parameter typer would read from a command's signature.

    Its default is None (not given), so only the flags a user gives override the preset and the --config file;
    the help shows the default the command line really starts from.
    """
    allowed = entry.declaration.allowed
    flag = entry.flag
    declarations = [f"{flag}/--no-{flag.removeprefix('--')}"] if allowed.flag_type is bool else [flag]
    option = typer.Option(
        *declarations,
        help=f"{entry.declaration.help} Allowed: {entry.declaration.words}. Default: {default}.",
        show_default=False,
        rich_help_panel="Settings (config.json: " + (entry.section or "top level") + ")",
    )
    annotation = Annotated[allowed.flag_type | None, option]  # type: ignore[name-defined]  # a type known at run time
    return inspect.Parameter(option_name(entry), inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation)


def option_name(entry: DeclaredSetting) -> str:
    """The name a flag's value has among a command's parameters: unique, and unlike any command's own."""
    return "setting__" + entry.name.replace(".", "__")


SETTINGS = list(declared_settings(RunConfig))
_SHOWN_DEFAULTS = shown_defaults()
SETTING_PARAMETERS = [setting_parameter(entry, _SHOWN_DEFAULTS[entry.name]) for entry in SETTINGS]

GivenSettings = dict[str, tuple[DeclaredSetting, Any]]
"""The settings a command line gave, by name (`curriculum.alpha`): each with its declaration and plain value."""


def takes_config(command: Callable[..., None]) -> Callable[..., None]:
    """`command`, plus one flag per setting after its own options, for a command that takes a config.

    typer reads a command's options from its signature, so the flags are parameters of the returned function's
    signature: parsed and shown in --help like the command's own. Before `command` runs, their values move out of
    its keyword arguments into `given_settings(ctx)`, so its own signature holds only its own options and a `ctx`.
    """
    own = inspect.signature(command, eval_str=True)
    if "ctx" not in own.parameters:
        raise TypeError(f"{command.__name__} takes a config, so it must take `ctx: typer.Context` for the settings")

    @functools.wraps(command)
    def with_settings(**arguments: Any) -> None:
        given: GivenSettings = {}
        for entry in SETTINGS:
            value = arguments.pop(option_name(entry))
            if value is not None:
                given[entry.name] = (entry, to_plain(value))
        arguments["ctx"].meta[GIVEN_SETTINGS] = given
        command(**arguments)

    parameters = [*own.parameters.values(), *SETTING_PARAMETERS]
    with_settings.__signature__ = own.replace(parameters=parameters)  # type: ignore[attr-defined]
    with_settings.__annotations__ = {parameter.name: parameter.annotation for parameter in parameters}
    return with_settings


GIVEN_SETTINGS = "dcrl.given_settings"


def given_settings(ctx: typer.Context) -> GivenSettings:
    given: GivenSettings = ctx.meta[GIVEN_SETTINGS]
    return given


def as_overrides(given: GivenSettings) -> dict[str, Any]:
    """The given settings in config.json's layout, to merge on top of the preset and the --config file."""
    overrides: dict[str, Any] = {}
    for entry, value in given.values():
        if entry.section:
            overrides.setdefault(entry.section, {})[entry.key] = value
        else:
            overrides[entry.key] = value
    return overrides


def load_config_file(path: Path) -> dict[str, Any]:
    problem = not_a_readable_file("config file", path, "pass a TOML or JSON file of settings with --config")
    if problem is not None:
        raise ConfigError(problem)
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        kind = "JSON" if path.suffix == ".json" else "TOML"
        raise ConfigError(f"config file {path} is not valid {kind}: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a table of settings")
    return data


def build_config(
    config_file: Path | None, overrides: dict[str, Any], preset: str | None = None, actors_share_machine: bool = False
) -> RunConfig:
    """The defaults, then the preset, then the file, then the flags (only those given); validated.

    The preset is the `--preset` flag, else the file's `preset`, else `DEFAULT_PRESET`.
    """
    file_settings = load_config_file(config_file) if config_file is not None else {}
    flags = {section: values for section, values in overrides.items() if values is not None}
    for section, values in list(flags.items()):
        if isinstance(values, dict):
            flags[section] = {key: value for key, value in values.items() if value is not None}
    settings = merge_settings(file_settings, flags)
    name = preset or settings.pop("preset", None) or DEFAULT_PRESET
    settings.pop("preset", None)
    if not isinstance(name, str):
        raise ConfigError(f"preset = {name!r}; allowed: {', '.join(preset_names())}")
    return RunConfig.from_preset(name, settings).resolved(actors_share_machine)


def fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    return typer.Exit(code=2)


@app.command()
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
    if serial is None:  # not given: a resumed run goes on the way it was trained, a new one distributed
        serial = resume is not None and trained_serially(resume)
    if resume is not None:
        refused = [entry.flag for name, (entry, _) in given.items() if name not in RESUME_MAY_CHANGE]
        if config_file is not None:
            refused.append("--config")
        if overwrite:
            refused.append("--overwrite")
        if refused:
            raise fail(
                f"--resume continues a run with its own config.json; it takes only --steps, --device and --precision, "
                f"not {refused}"
            )
    try:
        if resume is not None:
            config = resumed_config(resume, as_overrides(given))
            # Neither mode's own refusal fits a folder without any checkpoint (each asks about the other mode).
            checkpoints = resume / "checkpoints"
            if not any((checkpoints / name).is_file() for name in (SERIAL_CHECKPOINT, LEARNER_CHECKPOINT)):
                raise ConfigError(
                    f"--resume: {resume}/checkpoints holds no checkpoint to continue from ({SERIAL_CHECKPOINT} of a "
                    f"serial run, {LEARNER_CHECKPOINT} of a distributed one; a run that ended before its first has "
                    "none): start it again with --overwrite"
                )
        else:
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


RESUME_MAY_CHANGE = api.RESUME_MAY_CHANGE
"""What --resume takes on top of the run's own config.json: a further step budget, the learner's device and its
precision; the API's rule (`dcrl.app.api.train(..., resume=True)` checks it again)."""


def resumed_config(run_dir: Path, overrides: dict[str, Any]) -> RunConfig:
    """The config of the run in `run_dir`, with `overrides` (config.json's layout, `RESUME_MAY_CHANGE`) on top."""
    from dcrl.core.runs import load_run_config

    data = merge_settings(load_run_config(run_dir).to_dict(), overrides)
    data["run_dir"] = str(run_dir)
    return RunConfig.from_dict(data).resolved()


@app.command()
def envs() -> None:
    """List every task dcrl can train on, its goal space and where it comes from."""
    from dcrl.core.envs import TASKS

    typer.echo(f"{'id':<28} {'obs':>4} {'goal':>4} {'act':>4} {'delta':>6} {'steps':>5}  source: description")
    for spec in sorted(TASKS.values(), key=lambda s: s.env_id):
        typer.echo(
            f"{spec.env_id:<28} {spec.observation_dim:>4} {spec.goal_dim:>4} {spec.action_dim:>4} "
            f"{spec.distance_threshold:>6.3f} {spec.max_episode_steps:>5}  {spec.source}: {spec.description}"
        )


def main() -> None:
    from dcrl.protocol.session import SessionError

    try:
        app()
    except (ConfigError, SessionError) as error:
        typer.secho(f"error: {error}", fg=typer.colors.RED, err=True)
        sys.exit(2)


# --- the services -----------------------------------------------------------------------------------------------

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


def resume_wanted(resume: bool, continue_run: bool, run_dir: Path | None, checkpoint: str) -> bool:
    """--resume as given, or with --continue whether the run folder holds the service's checkpoint."""
    if (resume or continue_run) and run_dir is None:
        raise fail("--resume and --continue need --run-dir: the run folder that holds the checkpoint")
    if continue_run:
        assert run_dir is not None
        return (run_dir / "checkpoints" / checkpoint).is_file()
    return resume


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


def service_setup(
    config_file: Path | None,
    given: GivenSettings,
    run: str,
    mode: str | None,
    connect: list[str] | None,
    listen: list[str] | None,
    zenoh_config: Path | None,
    port: int,
    log_level: str,
    resume_dir: Path | None = None,
):
    """The config, keys and session of a service; with `resume_dir`, the config is that run's own (or --config's)."""
    from dcrl.services.runtime import configure_logging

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
    keys, session = network_setup(run, mode, connect, listen, zenoh_config, port)
    configure_logging(log_level)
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


@app.command()
@takes_config
def learner(
    ctx: typer.Context,
    config_file: ConfigFile = None,
    run: RunName = "default",
    mode: ModeOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
    resume: ResumeServiceOption = False,
    continue_run: ContinueOption = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the run already in --run-dir.")] = False,
) -> None:
    """The DDPG + HER learner: takes episodes, trains at the samples-per-insert ratio, broadcasts weights,
    evaluates every epoch and writes the run folder."""
    from dcrl.core.runs import LEARNER_CHECKPOINT, RunFolder, default_run_dir, holding_run_folder
    from dcrl.services.learner.service import run_learner
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    given = given_settings(ctx)
    run_dir = given_run_dir(given)
    resume = resume_wanted(resume, continue_run, run_dir, LEARNER_CHECKPOINT)
    config, keys, session = service_setup(
        config_file, given, run, mode, connect, listen, zenoh_config, port, log_level, run_dir if resume else None
    )
    path = run_dir or config.run_dir or default_run_dir(config)
    state = None
    with contextlib.ExitStack() as held:
        try:
            # One learner per folder, however it was started: a second one would interleave its checkpoints.
            held.enter_context(holding_run_folder(path, "learner"))
            if resume:
                from dcrl.core.checkpoint import load_checkpoint

                checkpoint = path / "checkpoints" / LEARNER_CHECKPOINT
                if not checkpoint.is_file():
                    raise ConfigError(f"--resume: {path} has no learner checkpoint ({checkpoint})")
                state = load_checkpoint(checkpoint)  # once: the service resumes from this state
                folder = RunFolder.resume(path, config, int(state["env_steps"]))
            else:
                folder = RunFolder(path, config, overwrite=overwrite)
        except ConfigError as error:
            raise fail(str(error)) from None
        held.callback(folder.close)
        with ServiceRuntime("learner", f"learner-{os.getpid()}", keys, session) as runtime:
            install_signal_handlers(runtime.request_stop)
            run_learner(config, runtime, folder, resume_state=state)


@app.command()
@takes_config
def curriculum(
    ctx: typer.Context,
    config_file: ConfigFile = None,
    run: RunName = "default",
    mode: ModeOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
    resume: ResumeServiceOption = False,
    continue_run: ContinueOption = False,
) -> None:
    """The curriculum: goal buffers, density models, exploration goals and epsilon, published on every change.

    It keeps a checkpoint only where --run-dir says (a run folder named by --config alone is the learner's)."""
    from dcrl.core.runs import CURRICULUM_CHECKPOINT, holding_run_folder
    from dcrl.services.curriculum.service import run_curriculum
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    given = given_settings(ctx)
    run_dir = given_run_dir(given)
    resume = resume_wanted(resume, continue_run, run_dir, CURRICULUM_CHECKPOINT)
    config, keys, session = service_setup(
        config_file, given, run, mode, connect, listen, zenoh_config, port, log_level, run_dir if resume else None
    )
    with contextlib.ExitStack() as held:
        if run_dir is not None:
            try:  # one curriculum per folder: a second one would interleave its checkpoints
                held.enter_context(holding_run_folder(run_dir, "curriculum"))
            except ConfigError as error:
                raise fail(str(error)) from None
        with ServiceRuntime("curriculum", "0", keys, session) as runtime:
            install_signal_handlers(runtime.request_stop)
            run_curriculum(config, runtime, run_dir, resume=resume)


@app.command()
@takes_config
def actor(
    ctx: typer.Context,
    n: Annotated[int, typer.Option("--n", min=1, help="Rollout processes to start.")] = 1,
    first_id: Annotated[
        int | None, typer.Option("--first-id", min=0, help="Id (and seed stream) of the first; default random.")
    ] = None,
    config_file: ConfigFile = None,
    run: RunName = "default",
    mode: ModeOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
) -> None:
    """N rollout actors: play episodes with the newest policy, pursue exploration goals with probability epsilon,
    publish whole episodes."""
    from dcrl.services.actor.service import random_actor_id, run_actor_group

    config, keys, session = service_setup(
        config_file, given_settings(ctx), run, mode, connect, listen, zenoh_config, port, log_level
    )
    start = first_id if first_id is not None else random_actor_id()
    raise typer.Exit(code=run_actor_group(config, session, keys.run, n, start, log_level))


@app.command()
def router(
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
) -> None:
    """A Zenoh router in this Python process, for hosts without the zenohd binary: services connect to it."""
    import threading

    from dcrl.protocol.session import build_zenoh_config, open_session
    from dcrl.services.runtime import configure_logging, install_signal_handlers, watch_parent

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


@app.command("status")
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
    from dcrl.services.runtime import configure_logging

    keys, session = network_setup(run, mode, connect, listen, zenoh_config, port)
    configure_logging(log_level)
    raise typer.Exit(code=watch_run(session, keys, sys.stdout, once, as_json, wait, interval))


@app.command("play")
def play_command(
    run_dir: Annotated[Path, typer.Argument(help="Run folder (config.json and checkpoints/).")],
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="Episodes to play. Default: the run's eval_episodes.")
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--checkpoint",
            help="Checkpoint file: a run's resume.pt, learner-resume.pt or step_<env_steps>.pt. "
            "Default: the run folder's newest, by env steps.",
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed",
            min=0,
            help="Seed of the episodes' env, seeded as the run's evaluation env. Default: the run's seed, which "
            "replays the task goals of the run's first evaluation (a run evaluated once, played from its final "
            "checkpoint with its eval_episodes, shows the test success its metrics.csv recorded; later "
            "evaluations continued that env's stream and are not replayed).",
        ),
    ] = None,
    goal: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--goal", help="Pursue this goal X Y Z (metres) in every episode instead of the task's."),
    ] = None,
    video: Annotated[
        Path | None,
        typer.Option(
            "--video",
            help="Also record the episodes into this .mp4 (H.264), one file, episode after episode: T+1 frames for "
            "an episode of T steps (its reset, then each step; 51 for a 50-step episode). The episodes and their "
            "successes are those played without --video. Renders offscreen with MUJOCO_GL if set, else EGL, else "
            "OSMesa.",
        ),
    ] = None,
    video_size: Annotated[
        tuple[int, int],
        typer.Option("--video-size", help="Frame width and height W H of the video, in pixels, both even."),
    ] = (480, 360),
    fps: Annotated[
        float | None,
        typer.Option("--fps", help="Video frame rate, > 0. Default: the env's, real time (25 for Fetch)."),
    ] = None,
) -> None:
    """Play a run's deterministic policy on its task: each episode's success, then the success rate; with --video,
    record the episodes into an mp4."""
    import numpy as np

    from dcrl.app.play import PlayError, RecordedVideo, Video, load_policy, newest_checkpoint, play, select_gl_backend
    from dcrl.core.data import Episode

    recording: Video | None = None
    backend = ""
    try:
        if video is not None:
            recording = Video(video, *video_size, fps=fps)
            backend = select_gl_backend()  # before anything imports mujoco, which reads MUJOCO_GL once
        config, policy = load_policy(run_dir, checkpoint)
        played = checkpoint if checkpoint is not None else newest_checkpoint(run_dir)
    except PlayError as error:
        raise fail(str(error)) from None
    count = episodes if episodes is not None else config.schedule.eval_episodes
    seed = config.seed if seed is None else seed
    typer.echo(f"playing {played} on {config.env_id}, seed {seed}")
    width = len(str(count))

    def report(index: int, episode: Episode) -> None:
        distance = float(np.linalg.norm(episode.achieved_goal[-1] - episode.goal))
        goal_text = " ".join(f"{x:.3f}" for x in episode.goal)
        typer.echo(
            f"episode {index + 1:>{width}}/{count}: {'success' if episode.success else 'failure'}  "
            f"goal {goal_text}  final distance {distance:.3f}"
        )

    def report_video(written: RecordedVideo) -> None:
        typer.echo(
            f"video {written.path}: {written.frames} frames, {written.width}x{written.height} at {written.fps:g} fps, "
            f"rendered with {backend}"
        )

    try:
        successes = play(config, policy, count, seed, goal, on_episode=report, video=recording, on_video=report_video)
    except ValueError as error:
        raise fail(str(error)) from None
    typer.echo(f"success rate {sum(successes) / count:.2f} ({sum(successes)}/{count}) on {config.env_id}")


@app.command()
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run folders (each with config.json and metrics.csv).")],
    out: Annotated[Path, typer.Option("--out", help="Figure file: .png or .pdf.")] = Path("curves.png"),
    title: Annotated[str, typer.Option(help="Figure title; default the task id (one panel per task).")] = "",
    epochs: Annotated[
        bool, typer.Option("--epochs", help="x axis in epochs of the runs' preset (the paper's: 80,000 env steps).")
    ] = False,
    merge_settings: Annotated[
        bool,
        typer.Option(
            "--merge-settings",
            help="Average runs of one task and strategy across their settings too (default: a curve per settings).",
        ),
    ] = False,
    skip_empty: Annotated[
        bool,
        typer.Option("--skip-empty", help="Leave out runs without test results (default: refuse them) and list them."),
    ] = False,
    metric: Annotated[
        str,
        typer.Option(
            "--metric",
            help="The metrics.csv column to draw: test_success, mean_q, critic_loss, actor_loss or train_success. "
            "Default: test_success.",
            show_default=False,
        ),
    ] = "test_success",
) -> None:
    """Plot learning curves of run folders: mean test success (or --metric) +- standard error across seeds.

    One curve per task, strategy and settings (runs that differ only by seed), one panel per task; prints what each
    curve grouped. Runs of different settings are never averaged unless --merge-settings.
    """
    from dcrl.app.plots import EmptyRunError, curves_from_runs, describe, plot_curves, preset_epoch_env_steps, read_run

    not_runs = [str(d) for d in run_dirs if not (d / "config.json").is_file()]
    if not_runs:
        raise fail(f"not run folders (no config.json): {', '.join(not_runs)}")
    runs, empty = [], []
    for run_dir in run_dirs:
        try:
            runs.append(read_run(run_dir, metric))
        except EmptyRunError:
            empty.append(str(run_dir))
        except ValueError as error:
            raise fail(str(error)) from None
    if empty and not runs:
        raise fail(f"no run has test results (empty or missing metrics.csv): {', '.join(empty)}")
    if empty and not skip_empty:
        raise fail(
            f"runs without test results (empty or missing metrics.csv): {', '.join(empty)}; "
            "--skip-empty plots the others"
        )
    try:
        curves = curves_from_runs(runs, merge_settings)
        epoch_env_steps = preset_epoch_env_steps([run.folder for run in runs]) if epochs else None
    except ValueError as error:
        raise fail(str(error)) from None
    if empty:
        typer.echo(f"skipped (no test results): {', '.join(empty)}")
    if merge_settings:
        typer.echo("--merge-settings: runs of one task and strategy are averaged across their settings")
    for curve in curves:
        typer.echo(describe(curve))
    plot_curves(curves, title, out, epoch_env_steps, metric)
    typer.echo(f"wrote {out}")


# --- a secured deployment ---------------------------------------------------------------------------------------

secure_app = typer.Typer(
    no_args_is_help=True, help="A secured deployment: mutual TLS, passwords and access control on the router."
)
app.add_typer(secure_app, name="secure")
app.add_typer(experiment_app, name="experiment")


@secure_app.command("init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="Folder for the files; created, readable by its owner only.")],
    router: Annotated[
        list[str],
        typer.Option(
            "--router", help="Endpoint the services dial, tls/HOST:PORT; repeat for more names of the router."
        ),
    ],
    run: RunName = "default",
    listen: Annotated[
        list[str] | None, typer.Option("--listen", help="The router's listen endpoint [default: tls/0.0.0.0:PORT].")
    ] = None,
    ca_cert: Annotated[
        Path | None,
        typer.Option("--ca-cert", help="An existing CA's PEM certificate, with --ca-key [default: a new CA]."),
    ] = None,
    ca_key: Annotated[Path | None, typer.Option("--ca-key", help="That CA's unencrypted PEM private key.")] = None,
    files_at: Annotated[
        str | None,
        typer.Option(
            "--files-at",
            help="Where the services will find the folder, e.g. /run/secrets in a container [default: its path].",
        ),
    ] = None,
    days: Annotated[int, typer.Option("--days", min=1, help="Days the certificates are valid.")] = 365,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the secrets already in the folder.")] = False,
) -> None:
    """Write a CA, a certificate and password per role and the Zenoh configs of a secured run's router and services."""
    from pathlib import PurePosixPath

    from dcrl.app import security

    if (ca_cert is None) != (ca_key is None):
        raise fail("--ca-cert and --ca-key go together: give both to use an existing CA, or neither to make one")
    try:
        ca = security.load_ca(ca_cert, ca_key) if ca_cert is not None and ca_key is not None else None
        written = security.init_secrets(
            directory, run, router, listen or (), PurePosixPath(files_at) if files_at else None, ca, days, overwrite
        )
    except ConfigError as error:
        raise fail(str(error)) from None
    typer.echo(f"secured run {run!r}: wrote {directory}, private files readable by their owner only")
    if written.new_ca:
        typer.echo(f"{directory / 'ca.key'} signs certificates for any role: keep it off the service machines")
    typer.echo("copy to each machine only what it needs:")
    for line in security.host_files(written):
        typer.echo(f"  {line}")
    typer.echo("start:")
    for line in security.start_commands(written):
        typer.echo(f"  {line}")
