"""One attempt at a run, shared by every executor.

A `Ticket` is what a job needs to run one run, in plain values (submitit pickles it). `begin_attempt` locks the run
and decides what to do with it now; `Attempt.launch` starts its `dcrl train` process and `Attempt.end` records how it
ended. `RunJob` is the job function of the submitit executors, with the checkpoint-and-requeue of a Slurm job at
its time limit.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dcrl.app.experiment.folders import (
    Action,
    Decision,
    Executor,
    Outcome,
    decide,
    is_finished,
    outcome_of,
    read_progress,
    train_command,
)
from dcrl.app.experiment.grid import STATE_FILE, Grid, GridRun
from dcrl.app.experiment.state import STAMP, RunLock, StateFile, holder_text, lock_path, outside_holder
from dcrl.core.config import RunConfig
from dcrl.core.errors import ConfigError
from dcrl.core.files import lock_holder
from dcrl.services.supervisor import start_in_own_session


@dataclass(frozen=True)
class Ticket:
    """What a job needs to run one run, in plain values and enums (submitit pickles it to the job)."""

    name: str
    out: str
    folder: str
    serial: bool
    config: dict[str, Any]  # the grid's validated RunConfig of the run, config.json's layout
    executor: Executor
    torch_threads: int | None = None  # for a new run whose config leaves them automatic (runs sharing a machine)

    @classmethod
    def of(cls, grid: Grid, run: GridRun, executor: Executor, torch_threads: int | None = None) -> Ticket:
        return cls(run.name, str(grid.out), str(run.folder), grid.serial, run.config.to_dict(), executor, torch_threads)

    @property
    def run_config(self) -> RunConfig:
        return RunConfig.from_dict(self.config)

    @property
    def log(self) -> Path:
        return Path(self.out) / "logs" / f"{self.name}.log"

    @property
    def config_file(self) -> Path:
        return Path(self.out) / "configs" / f"{self.name}.json"

    @property
    def state_file(self) -> Path:
        return Path(self.out) / STATE_FILE


@dataclass(frozen=True)
class Skipped:
    """Nothing to do for a run now: finished, or held by another process."""

    name: str
    reason: str
    running: bool = False


@dataclass
class Attempt:
    """One attempt at a run: locked, decided, its command; `launch` starts it and `end` records how it ended."""

    ticket: Ticket
    decision: Decision
    command: list[str]
    lock: RunLock
    started: float = field(default_factory=time.time)
    process: subprocess.Popen[bytes] | None = None

    def launch(self, job_id: str | None = None) -> subprocess.Popen[bytes]:
        ticket = self.ticket
        ticket.log.parent.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime(STAMP)
        assert self.lock.fd is not None
        from dcrl.services.runtime import PARENT_PID_VARIABLE

        # A run outlives its queue (its lock tells the next queue it is running), so it must not take the queue's
        # own launcher's pid for its parent: a dcrl train that inherits DCRL_PARENT_PID stops within a second.
        environment = {key: value for key, value in os.environ.items() if key != PARENT_PID_VARIABLE}
        # Its own session: a Ctrl-C at the terminal reaches the queue alone, which stops each run once, cleanly.
        # Unlike a supervised service, a run reads nothing from the terminal it may outlive (stdin: /dev/null).
        self.process = start_in_own_session(
            self.command,
            environment,
            ticket.log,
            f"=== {stamp} {self.decision.action.value} ({self.decision.reason}): {shlex.join(self.command)}",
            (self.lock.fd,),
            stdin=subprocess.DEVNULL,
            preexec_fn=_ignore_time_limit_warning,
        )
        self.lock.describe(self.process.pid)
        StateFile(ticket.state_file).record_start(
            ticket.name,
            action=self.decision.action,
            command=self.command,
            log=ticket.log,
            executor=ticket.executor,
            pid=self.process.pid,
            started=stamp,
            job_id=job_id,
        )
        return self.process

    def end(self, exit_code: int, stopping: bool = False) -> Outcome:
        """Record the attempt's outcome (from the folder and the exit code; `stopping`: the queue stopped it) and
        release the lock; the outcome."""
        ticket = self.ticket
        try:
            finished = is_finished(read_progress(Path(ticket.folder)), ticket.run_config)
            outcome = outcome_of(exit_code, finished, stopping)
            StateFile(ticket.state_file).record_end(
                ticket.name,
                outcome=outcome,
                exit_code=exit_code,
                ended=time.strftime(STAMP),
                minutes=round((time.time() - self.started) / 60, 2),
            )
        finally:
            self.lock.release()
        return outcome


def begin_attempt(ticket: Ticket) -> Attempt | Skipped:
    """Lock the run and decide what to do with it now (the folder may have moved on since the plan was printed)."""
    lock = RunLock(lock_path(Path(ticket.out), ticket.name))
    if not lock.acquire():
        holder = lock_holder(lock.path) or {}
        return Skipped(ticket.name, f"running elsewhere (pid {holder.get('pid')} on {holder.get('host')})", True)
    try:
        config = ticket.run_config
        folder = Path(ticket.folder)
        outside = outside_holder(folder)
        if outside is not None:  # a dcrl train started by hand (or by another grid) writes this folder now
            lock.release()
            return Skipped(ticket.name, f"running ({holder_text(outside)})", True)
        decision = decide(read_progress(folder), config, ticket.serial, folder)
        if decision.action is Action.SKIP:
            lock.release()
            return Skipped(ticket.name, decision.reason)
        if decision.action in (Action.START, Action.RESTART):
            written = ticket.config
            if written.get("torch_threads") is None and ticket.torch_threads is not None:
                written = {**written, "torch_threads": ticket.torch_threads}
            ticket.config_file.parent.mkdir(parents=True, exist_ok=True)
            ticket.config_file.write_text(json.dumps(written, indent=2) + "\n")
        command = train_command(decision, folder, config, ticket.serial, ticket.config_file)
    except BaseException:
        lock.release()
        raise
    return Attempt(ticket, decision, command, lock)


def record_failure(ticket: Ticket, message: str) -> None:
    """A run that could not even start (its folder refused): failed, with why, in the state file and its log."""
    ticket.log.parent.mkdir(parents=True, exist_ok=True)
    with ticket.log.open("a") as log:
        log.write(f"=== {time.strftime(STAMP)} not started: {message}\n")
    StateFile(ticket.state_file).record_refused(ticket.name, error=message, log=ticket.log)


class RunJob:
    """The job function of the submitit executors: one attempt at a run, its exit code.

    A Slurm job nearing its time limit (or preempted) gets submitit's signal: `checkpoint` then stops the run with
    SIGTERM (it writes its checkpoint after its round), records it as interrupted and hands submitit a fresh job of
    the same ticket, which resumes the run when Slurm requeues it. scancel's SIGTERM reaches the run directly (Slurm
    signals every process of the job), so a cancelled run stops with its checkpoint as well.
    """

    def __init__(self) -> None:
        self._attempt: Attempt | None = None
        self._exit_code: int | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {}  # a fresh job on the other side: the process and its lock belong to this one

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__()  # type: ignore[misc]

    def __call__(self, ticket: Ticket) -> int:
        try:
            attempt = begin_attempt(ticket)
        except ConfigError as error:
            record_failure(ticket, str(error))
            return 2
        if isinstance(attempt, Skipped):
            print(f"{ticket.name}: {attempt.reason}", flush=True)
            return 0
        self._attempt = attempt
        process = attempt.launch(_submitit_job_id())

        def reap() -> None:  # in a thread: the signal handler below never waits on a lock the main thread holds
            self._exit_code = process.wait()

        threading.Thread(target=reap, daemon=True).start()
        while self._exit_code is None:
            time.sleep(0.5)
        code = self._exit_code
        if self._attempt is None:  # checkpoint() stopped the run and recorded it
            return code
        self._attempt = None
        print(f"{ticket.name}: {attempt.end(code).value} (exit code {code})", flush=True)
        return code

    def checkpoint(self, ticket: Ticket) -> Any:
        """submitit's hook at a time limit or preemption: stop the run with its checkpoint, then requeue the job."""
        import submitit

        attempt = self._attempt
        if attempt is not None and attempt.process is not None:
            with contextlib.suppress(ProcessLookupError):
                attempt.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 60  # submitit signals 90 s before the limit by default
            while self._exit_code is None and time.monotonic() < deadline:
                time.sleep(0.2)
            attempt.end(self._exit_code if self._exit_code is not None else 130)
            self._attempt = None
        return submitit.helpers.DelayedSubmission(RunJob(), ticket)


def _ignore_time_limit_warning() -> None:
    """In a run's process before it execs: ignore SIGUSR2, which an ignored signal stays across exec (the services
    the run starts inherit it too). Slurm sends it, as submitit asks, to every process of a job near its time limit;
    submitit's handler in the job process then stops the run with SIGTERM (`RunJob.checkpoint`), which writes its
    checkpoint. SIGUSR2's default action would kill the run first, checkpoint unwritten. Not
    `dcrl.core.signals`: a Python handler does not survive exec, and SIG_IGN does, with nothing to restore."""
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def _submitit_job_id() -> str | None:
    """The id submitit knows this job by (an array task's is `<array>_<task>`), None outside a submitit job."""
    try:
        import submitit

        return str(submitit.JobEnvironment().job_id)
    except Exception:  # not in a submitit job
        return None
