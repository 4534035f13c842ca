"""The `dcrl` command line: `dcrl train`, the services, `dcrl envs`.

Settings come from, in rising precedence: the defaults of `RunConfig`, a `--config` file (TOML or JSON, the layout of
`config.json` in a run folder), then the flags. Every bad value is refused before anything starts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any

import typer

from dcrl.config import Ranking, RunConfig, Strategy
from dcrl.errors import ConfigError
from dcrl.presets import DEFAULT_PRESET, merge_settings, preset_names
from dcrl.runs import EpochMetrics

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="dcrl: density-based curriculum for multi-goal RL with sparse rewards (DDPG + HER, Fetch tasks).",
)

ConfigFile = Annotated[
    Path | None, typer.Option("--config", help="TOML or JSON file of settings (layout of a run's config.json).")
]
EnvOption = Annotated[str | None, typer.Option("--env", help="Task id; `dcrl envs` lists them.")]
SeedOption = Annotated[int | None, typer.Option("--seed", help="Seed of every random stream of the run.")]


def load_config_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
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


def format_progress(metrics: EpochMetrics) -> str:
    return (
        f"steps {metrics.env_steps:>9,d}  episodes/s {metrics.episodes_per_second:6.1f}  "
        f"updates/s {metrics.updates_per_second:6.1f}  test success {metrics.test_success:5.2f}  "
        f"epsilon {metrics.epsilon:5.3f}  policy lag {metrics.policy_lag:4.1f}  "
        f"critic {metrics.critic_loss:7.4f}  [{metrics.wall_seconds:7.1f} s]"
    )


@app.command()
def train(
    config_file: ConfigFile = None,
    env: EnvOption = None,
    seed: SeedOption = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Env-step budget of the run.")] = None,
    strategy: Annotated[Strategy | None, typer.Option(help="dcrl: the paper's curriculum; her: none.")] = None,
    ranking: Annotated[Ranking | None, typer.Option(help="entropy (Ours_E, Eq. 6) or density (Ours_D, Eq. 5).")] = None,
    alpha: Annotated[float | None, typer.Option(help="Explore ratio in (0, 1); default 0.2 Slide, 0.5 others.")] = None,
    n_actors: Annotated[int | None, typer.Option("--n-actors", help="Rollout actors.")] = None,
    goal_exploration: Annotated[bool | None, typer.Option(help="Ablation GE: exploration goals.")] = None,
    goal_augmentation: Annotated[bool | None, typer.Option(help="Ablation GA: B_aug.")] = None,
    transition_augmentation: Annotated[bool | None, typer.Option(help="Ablation TA: augmented transitions.")] = None,
    eval_every: Annotated[int | None, typer.Option("--eval-every", help="Env steps per epoch.")] = None,
    eval_episodes: Annotated[int | None, typer.Option("--eval-episodes", help="Test episodes per epoch.")] = None,
    samples_per_insert: Annotated[float | None, typer.Option(help="Replay samples per inserted transition.")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Replay transitions per update.")] = None,
    run_dir: Annotated[Path | None, typer.Option(help="Run folder; default under runs/.")] = None,
    serial: Annotated[bool, typer.Option("--serial", help="All components in one process, no Zenoh.")] = False,
    device: Annotated[str | None, typer.Option(help="Learner's device: auto, cpu or cuda [default: auto].")] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            help=f"Training schedule, a file in dcrl/presets/: paper or single-worker [default: {DEFAULT_PRESET}]."
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Continue the stopped run in this folder with its own config.json (only --steps may change)."
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the run already in --run-dir.")] = False,
) -> None:
    """Train on this machine: curriculum, learner and actors, with live progress and a run folder."""
    if resume is not None:
        given = {
            name: value
            for name, value in locals().items()
            if name not in ("resume", "steps", "serial", "device") and value is not None and value is not False
        }
        if given:
            raise fail(
                "--resume continues a run with its own config.json; it takes only --steps and --device, "
                f"not {sorted(given)}"
            )
        try:
            config = resumed_config(resume, steps, device)
        except ConfigError as error:
            raise fail(str(error)) from None
        if serial:
            run_serial(config, resume=True)
            return
        from dcrl.launch import run_local

        try:
            code = run_local(config, resume=True)
        except ConfigError as error:
            raise fail(str(error)) from None
        raise typer.Exit(code=code)
    try:
        config = build_config(
            config_file,
            {
                "env_id": env,
                "seed": seed,
                "run_dir": str(run_dir) if run_dir is not None else None,
                "device": device,
                "curriculum": {
                    "strategy": strategy.value if strategy is not None else None,
                    "ranking": ranking.value if ranking is not None else None,
                    "alpha": alpha,
                    "goal_exploration": goal_exploration,
                    "goal_augmentation": goal_augmentation,
                    "transition_augmentation": transition_augmentation,
                },
                "actor": {"n_actors": n_actors},
                "ddpg": {"batch_size": batch_size},
                "schedule": {
                    "total_env_steps": steps,
                    "eval_every_env_steps": eval_every,
                    "eval_episodes": eval_episodes,
                    "samples_per_insert": samples_per_insert,
                },
            },
            preset=preset,
            actors_share_machine=not serial,
        )
        config.check_device()  # all of this run's services start on this machine, the learner among them
    except ConfigError as error:
        raise fail(str(error)) from None
    if config.run_dir is None:
        from dcrl.runs import default_run_dir

        config = dataclasses.replace(config, run_dir=default_run_dir(config))
    if serial:
        run_serial(config, overwrite=overwrite)
    else:
        from dcrl.launch import run_local

        try:
            code = run_local(config, overwrite=overwrite)
        except ConfigError as error:
            raise fail(str(error)) from None
        raise typer.Exit(code=code)


def resumed_config(run_dir: Path, steps: int | None, device: str | None = None) -> RunConfig:
    """The config of the run in `run_dir`, with a new step budget and a new device if they are given.

    The device may change (a run started on a GPU continues on a CPU): checkpoints hold host tensors.
    """
    from dcrl.runs import load_run_config

    config = dataclasses.replace(load_run_config(run_dir), run_dir=run_dir)
    if steps is not None:
        config = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, total_env_steps=steps))
    if device is not None:
        config = dataclasses.replace(config, device=device)
    return config.resolved()


def run_serial(config: RunConfig, resume: bool = False, overwrite: bool = False) -> None:
    """A serial run in config.run_dir; SIGINT or SIGTERM stop it after the current round with a checkpoint."""
    import signal

    from dcrl.runs import SERIAL_CHECKPOINT, RunFolder
    from dcrl.serial import SerialTrainer

    assert config.run_dir is not None
    path = config.run_dir
    trainer = SerialTrainer(config)
    try:
        if resume:
            checkpoint = path / "checkpoints" / SERIAL_CHECKPOINT
            if not checkpoint.is_file():
                raise fail(f"{path} has no serial checkpoint ({checkpoint}); was it started without --serial?")
            try:
                trainer.resume(checkpoint)
            except ValueError as error:
                raise fail(str(error)) from None
            run = RunFolder.resume(path, trainer.config, trainer.env_steps)
            verb = f"resuming at {trainer.env_steps:,d} env steps"
        else:
            run = RunFolder(path, trainer.config, overwrite=overwrite)
            verb = "serial run"
    except ConfigError as error:
        trainer.close()
        raise fail(str(error)) from None
    except BaseException:
        trainer.close()
        raise
    trainer.run_folder = run
    typer.echo(f"{verb} of {config.env_id} ({config.curriculum.strategy.value}), seed {config.seed}: {path}")
    stopping: list[str] = []

    def request_stop(signum: int, frame: object) -> None:
        if stopping:  # a second signal: stop now, keeping the last checkpoint on disk
            raise KeyboardInterrupt
        stopping.append(signal.Signals(signum).name)
        typer.echo(f"{stopping[0]}: stopping after this round with a checkpoint (again to stop at once)", err=True)

    previous = {signum: signal.signal(signum, request_stop) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        trainer.run(on_epoch=lambda metrics: typer.echo(format_progress(metrics)), stop_early=lambda: bool(stopping))
    except KeyboardInterrupt:
        typer.echo("interrupted: the run folder holds every finished epoch and the last checkpoint", err=True)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        trainer.close()
        run.close()
    history = trainer.history
    if stopping:
        typer.echo(f"stopped at {trainer.env_steps:,d} env steps; continue with: dcrl train --serial --resume {path}")
    if history:
        typer.echo(f"final test success {history[-1].test_success:.2f} after {history[-1].env_steps:,d} env steps")


@app.command()
def envs() -> None:
    """List every task dcrl can train on, its goal space and where it comes from."""
    from dcrl.envs import TASKS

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
    env: str | None,
    seed: int | None,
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
    from dcrl.protocol import Keys
    from dcrl.protocol.session import SessionError, build_zenoh_config, open_session
    from dcrl.services.runtime import configure_logging

    if resume_dir is not None:
        if env is not None or seed is not None:
            raise fail("--resume continues the run with its own config.json: leave out --env and --seed")
        config_file = config_file or resume_dir / "config.json"
    try:
        config = build_config(config_file, {"env_id": env, "seed": seed})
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
    configure_logging(log_level)
    return config, keys, session


@app.command()
def learner(
    config_file: ConfigFile = None,
    env: EnvOption = None,
    seed: SeedOption = None,
    run: RunName = "default",
    run_dir: Annotated[Path | None, typer.Option(help="Run folder for metrics and checkpoints.")] = None,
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
    from dcrl.runs import LEARNER_CHECKPOINT, RunFolder, default_run_dir
    from dcrl.services.learner.service import run_learner
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    resume = resume_wanted(resume, continue_run, run_dir, LEARNER_CHECKPOINT)
    config, keys, session = service_setup(
        config_file, env, seed, run, mode, connect, listen, zenoh_config, port, log_level, run_dir if resume else None
    )
    path = run_dir or config.run_dir or default_run_dir(config)
    state = None
    try:
        if resume:
            from dcrl.checkpoint import load_checkpoint

            checkpoint = path / "checkpoints" / LEARNER_CHECKPOINT
            if not checkpoint.is_file():
                raise ConfigError(f"--resume: {path} has no learner checkpoint ({checkpoint})")
            state = load_checkpoint(checkpoint)  # once: the service resumes from this state
            folder = RunFolder.resume(path, config, int(state["env_steps"]))
        else:
            folder = RunFolder(path, config, overwrite=overwrite)
    except ConfigError as error:
        raise fail(str(error)) from None
    try:
        with ServiceRuntime("learner", f"learner-{os.getpid()}", keys, session) as runtime:
            install_signal_handlers(runtime.request_stop)
            run_learner(config, runtime, folder, resume_state=state)
    finally:
        folder.close()


@app.command()
def curriculum(
    config_file: ConfigFile = None,
    env: EnvOption = None,
    seed: SeedOption = None,
    run: RunName = "default",
    mode: ModeOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    port: PortOption = 7447,
    log_level: LogLevel = "info",
    run_dir: Annotated[Path | None, typer.Option(help="Run folder for the curriculum's checkpoint.")] = None,
    resume: ResumeServiceOption = False,
    continue_run: ContinueOption = False,
) -> None:
    """The curriculum: goal buffers, density models, exploration goals and epsilon, published on every change."""
    from dcrl.runs import CURRICULUM_CHECKPOINT
    from dcrl.services.curriculum.service import run_curriculum
    from dcrl.services.runtime import ServiceRuntime, install_signal_handlers

    resume = resume_wanted(resume, continue_run, run_dir, CURRICULUM_CHECKPOINT)
    config, keys, session = service_setup(
        config_file, env, seed, run, mode, connect, listen, zenoh_config, port, log_level, run_dir if resume else None
    )
    with ServiceRuntime("curriculum", "0", keys, session) as runtime:
        install_signal_handlers(runtime.request_stop)
        run_curriculum(config, runtime, run_dir, resume=resume)


@app.command()
def actor(
    n: Annotated[int, typer.Option("--n", min=1, help="Rollout processes to start.")] = 1,
    first_id: Annotated[
        int | None, typer.Option("--first-id", min=0, help="Id (and seed stream) of the first; default random.")
    ] = None,
    config_file: ConfigFile = None,
    env: EnvOption = None,
    seed: SeedOption = None,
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
        config_file, env, seed, run, mode, connect, listen, zenoh_config, port, log_level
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


@app.command()
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run folders (each with config.json and metrics.csv).")],
    out: Annotated[Path, typer.Option("--out", help="Figure file: .png or .pdf.")] = Path("curves.png"),
    title: Annotated[str, typer.Option(help="Figure title; default the task id.")] = "",
    epochs: Annotated[
        bool, typer.Option("--epochs", help="x axis in epochs of the runs' preset (the paper's: 80,000 env steps).")
    ] = False,
) -> None:
    """Plot learning curves of run folders: mean test success and standard error across seeds, per method."""
    from dcrl.plots import load_curves, plot_curves, preset_epoch_env_steps

    missing = [str(d) for d in run_dirs if not (d / "config.json").is_file() or not (d / "metrics.csv").is_file()]
    if missing:
        raise fail(f"not run folders (no config.json and metrics.csv): {', '.join(missing)}")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise fail("plotting needs matplotlib: pip install -e '.[plot]'") from None
    curves = load_curves(run_dirs)
    if not title:
        title = json.loads((run_dirs[0] / "config.json").read_text())["env_id"]
    try:
        epoch_env_steps = preset_epoch_env_steps(run_dirs) if epochs else None
    except ValueError as error:
        raise fail(str(error)) from None
    plot_curves(curves, title, out, epoch_env_steps)
    for curve in curves:
        typer.echo(
            f"{curve.label:<28} {curve.seeds} seeds, final {curve.mean[-1]:.2f} +- {curve.standard_error[-1]:.2f} "
            f"at {int(curve.env_steps[-1]):,d} env steps"
        )
    typer.echo(f"wrote {out}")


# --- a secured deployment ---------------------------------------------------------------------------------------

secure_app = typer.Typer(
    no_args_is_help=True, help="A secured deployment: mutual TLS, passwords and access control on the router."
)
app.add_typer(secure_app, name="secure")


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

    from dcrl import security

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
