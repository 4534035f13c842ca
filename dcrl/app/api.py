"""dcrl from Python: `train` a `RunConfig` as `dcrl train` does, and get the run folder and its epochs back.

`dcrl train` is a thin layer over `train`: it turns its flags into a `RunConfig`, calls `train`, and turns what comes
back into an exit code (a `ConfigError` is exit 2 with its message, a run stopped by a signal exit 130). So a script,
a notebook or an experiment grid runs exactly what the command line runs: the same run folder (config.json,
metrics.csv, TensorBoard events, checkpoints/, logs/), the same progress table on stdout, the same resume.

    from dcrl import RunConfig, load_policy, train
    config = RunConfig.from_preset("single-worker", {"env_id": "FetchReach-v4"})
    result = train(config)                       # serial: one process, reproducible
    config, policy = load_policy(result.run_dir)

This module imports nothing heavy until `train` runs: `import dcrl` stays light.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from dcrl.core.errors import ConfigError
from dcrl.core.logs import SERIAL_LOG, record_logs
from dcrl.core.resume import RESUME_MAY_DIFFER as RESUME_MAY_DIFFER  # the rule `train(resume=True)` applies
from dcrl.core.resume import Intent, Mode, checked_resume_config, plan_run
from dcrl.core.signals import StopRequest, handling_stop_signals

if TYPE_CHECKING:
    from dcrl.app.progress import RoundCounts
    from dcrl.app.serial import SerialTrainer
    from dcrl.core.config import RunConfig
    from dcrl.core.metrics import EpochMetrics

log = logging.getLogger("dcrl.app.api")


@dataclass(frozen=True)
class TrainResult:
    """What `train` leaves: the run folder, every epoch of the run (a resumed run's earlier ones first), and whether
    a signal stopped it before it finished (continue it with `train(config, resume=True)`)."""

    run_dir: Path
    epochs: tuple[EpochMetrics, ...]
    stopped: bool = False

    @property
    def final_test_success(self) -> float | None:
        """The test success of the last epoch; None when the run stopped before its first."""
        return self.epochs[-1].test_success if self.epochs else None


class TrainingError(RuntimeError):
    """A distributed run ended because one of its services stopped for good; the run folder's logs/ say why."""


def train(
    config: RunConfig,
    *,
    serial: bool = True,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    progress_interval: float = 2.0,
) -> TrainResult:
    """Train `config` on this machine, as `dcrl train` does, until its budget (or stop_at_test_success) or a signal.

    `serial`: every component in this process, no network, reproducible (a serial run resumed gives exactly the
    metrics of one never stopped); else the embedded system: curriculum, learner and actors as processes over
    loopback Zenoh, as `dcrl train` without --serial. The run folder is `config.run_dir`, or
    runs/<env>-<strategy>-s<seed>-<time> when unset; a folder that holds a run is refused
    (`dcrl.core.runs.RunFolderExistsError`) unless `overwrite` replaces it or `resume` continues it. `resume` continues
    the run in `config.run_dir` with the config in its config.json: pass that one (`dcrl.core.runs.load_run_config`),
    changing at most `dcrl.core.resume.RESUME_MAY_CHANGE`.

    `progress`: the progress table and the run's messages on stdout, a row every `progress_interval` seconds (and a
    row per epoch when serial). Either way logs/ gets every dcrl logger's INFO records: logs/serial.log, or
    logs/launcher.log and a log per service. SIGINT and SIGTERM (when called from the main thread) stop the run
    after its current round with a checkpoint, and `TrainResult.stopped` says so; a second one stops it at once.

    Raises `ConfigError` (a ValueError) with the message `dcrl train` prints for a bad setting, a folder that holds
    a run, a folder that another living process is training (`dcrl.core.runs.RunFolderBusyError`: each run holds an
    flock on its folder's run.lock while it writes it), or a resume that cannot be, before anything trains;
    `TrainingError` when a service of a distributed run stopped for good.
    """
    from dcrl.core.runs import default_run_dir

    if not (math.isfinite(progress_interval) and progress_interval >= 0):
        raise ConfigError(f"progress interval = {progress_interval}; allowed: a finite number of seconds >= 0")
    if resume:
        if config.run_dir is None:
            raise ConfigError("resume: config.run_dir is unset; allowed: the folder of the run to continue")
        config = checked_resume_config(config, config.run_dir)
    else:
        # The embedded run's actors share the machine with the learner and leave it their cores.
        config = config.resolved(actors_share_machine=not serial)
    config.check_device()  # every service of this run starts on this machine, the learner among them
    if config.run_dir is None:
        config = dataclasses.replace(config, run_dir=default_run_dir(config))
    assert config.run_dir is not None
    out = sys.stdout if progress else None
    if serial:
        return _train_serial(config, config.run_dir, resume, overwrite, out, progress_interval)
    return _train_distributed(config, config.run_dir, resume, overwrite, out, progress_interval)


def _echo(out: TextIO | None, text: str, error: bool = False) -> None:
    """A message of the run: to `out` (stdout; stderr for a signal's) when showing progress, and always to the log."""
    log.info("%s", text)
    if out is not None:
        print(text, file=sys.stderr if error else out, flush=True)


def _train_serial(
    config: RunConfig, path: Path, resume: bool, overwrite: bool, out: TextIO | None, interval: float
) -> TrainResult:
    from dcrl.core.runs import holding_run_folder

    with holding_run_folder(path):  # one writer per run folder: a second train of it is refused
        return _train_serial_holding(config, path, resume, overwrite, out, interval)


def _train_serial_holding(
    config: RunConfig, path: Path, resume: bool, overwrite: bool, out: TextIO | None, interval: float
) -> TrainResult:
    from dcrl.app.progress import SERIAL_COLUMNS, ProgressTable, SerialProgress
    from dcrl.app.serial import SerialTrainer
    from dcrl.core.runs import RunFolder

    # Refused before the trainer builds its envs and networks: a mistake costs no waiting.
    plan = plan_run(path, Mode.SERIAL, Intent.asked(resume), overwrite)
    plan.clear_replaced_run()
    trainer = SerialTrainer(config)
    try:
        if plan.resumes:
            try:
                trainer.resume(plan.checkpoint)
            except ValueError as error:
                raise ConfigError(str(error)) from None
            run = RunFolder.resume(path, trainer.config, trainer.env_steps)
            verb = f"resuming at {trainer.env_steps:,d} env steps"
        else:
            run = RunFolder(path, trainer.config, overwrite=plan.overwrites)
            verb = "serial run"
    except BaseException:
        trainer.close()
        raise
    trainer.run_folder = run
    with record_logs(path / "logs" / SERIAL_LOG), open(os.devnull, "w") as discard:
        _echo(out, f"{verb} of {config.env_id} ({config.curriculum.strategy.value}), seed {config.seed}: {path}")

        def say_stopping(name: str) -> None:
            _echo(out, f"{name}: stopping after this round with a checkpoint (again to stop at once)", True)

        stopping = StopRequest(say_stopping)  # a second signal: stop now, keeping the last checkpoint on disk
        try:
            with handling_stop_signals(stopping):
                try:
                    table = ProgressTable(SERIAL_COLUMNS, file=out if out is not None else discard)
                    shown = SerialProgress(
                        table,
                        trainer.config.schedule.total_env_steps,
                        _round_counts(trainer),
                        test_success=trainer.history[-1].test_success if trainer.history else None,
                        epochs=len(trainer.history),
                        interval=interval,
                    )
                    trainer.run(
                        stop_early=lambda: stopping.requested,
                        after_round=lambda epoch: shown.after_round(_round_counts(trainer), epoch),
                    )
                except KeyboardInterrupt:
                    stopping.request("KeyboardInterrupt")
                    _echo(out, "interrupted: the run folder holds every finished epoch and the last checkpoint", True)
        finally:
            trainer.close()
            run.close()
        history = trainer.history
        if stopping.requested:
            _echo(
                out, f"stopped at {trainer.env_steps:,d} env steps; continue with: dcrl train --serial --resume {path}"
            )
        if history:
            _echo(out, f"final test success {history[-1].test_success:.2f} after {history[-1].env_steps:,d} env steps")
    return TrainResult(path, tuple(history), stopped=stopping.requested)


def _round_counts(trainer: SerialTrainer) -> RoundCounts:
    """What a progress row shows of a serial trainer between rounds; read only."""
    from dcrl.app.progress import RoundCounts

    tally = trainer.loop.tally
    return RoundCounts(
        env_steps=trainer.env_steps,
        episodes=trainer.loop.episodes,
        updates=trainer.learner.updates,
        wall_seconds=trainer.loop.wall_seconds,
        epsilon=trainer.curriculum.epsilon,
        policy_lag=tally.mean_policy_lag if tally.lag_episodes else None,
        critic_loss=tally.critic_loss / tally.updates if tally.updates else None,
    )


def _train_distributed(
    config: RunConfig, path: Path, resume: bool, overwrite: bool, out: TextIO | None, interval: float
) -> TrainResult:
    from dcrl.app.launch import run_local
    from dcrl.core.metrics import EpochMetrics
    from dcrl.core.runs import read_metrics

    with contextlib.ExitStack() as stack:
        shown = out if out is not None else stack.enter_context(open(os.devnull, "w"))
        code = run_local(config, path, interval, resume=resume, overwrite=overwrite, out=shown)
    if code == 1:
        raise TrainingError(f"a service of the run in {path} stopped for good; its logs are in {path / 'logs'}")
    epochs = tuple(EpochMetrics.from_row(row) for row in read_metrics(path)) if (path / "metrics.csv").is_file() else ()
    return TrainResult(path, epochs, stopped=code == 130)
