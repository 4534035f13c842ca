"""`dcrl train`: the embedded default. Curriculum, learner and N actors as processes on this machine, over loopback.

The launcher writes the resolved config into the run folder, starts each service as a `dcrl` subprocess with that
config and a loopback rendezvous port of its own (so two runs on one machine never share a network), shows live
progress from the services' status messages, and stops everything when the learner reports the step budget reached
or on Ctrl-C. A service that crashes is restarted by the supervisor (services/supervisor.py) with backoff, from its
checkpoint; one that keeps crashing ends the run. No process is left behind: stragglers get SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from dcrl.app.progress import (
    DISTRIBUTED_COLUMNS,
    ProgressTable,
    RateWindow,
    StatusSnapshot,
    eta_seconds,
    stall_note,
    status_cells,
    waiting_text,
)
from dcrl.app.run_view import lost_episodes, newest, per_second, present, rejected, restarts, stalled_seconds
from dcrl.core.config import RunConfig
from dcrl.core.logs import LAUNCHER_LOG, record_logs
from dcrl.core.resume import Intent, Mode, plan_run
from dcrl.core.runs import default_run_dir, holding_run_folder
from dcrl.core.signals import StopRequest, handling_stop_signals
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig
from dcrl.services.runtime import PARENT_PID_VARIABLE, Inbox, ServiceRuntime
from dcrl.services.supervisor import RestartPolicy, Supervisor, command_starter, dcrl_command

log = logging.getLogger("dcrl.app.launch")


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def run_name_for(path: Path) -> str:
    """A key chunk from the run folder's name: the run's namespace on the network."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", path.name)[-64:] or "run"


@dataclass
class Progress:
    """The newest status of every service instance, folded into one `StatusSnapshot` per progress row."""

    statuses: dict[tuple[str, str], Status] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)
    last_line: float = 0.0
    last_steps: float = 0.0
    last_episodes: float = 0.0
    last_updates: float = 0.0
    restarts: int = 0  # the launcher's supervisor's
    env_step_rate: RateWindow = field(default_factory=RateWindow)  # of the learner's env steps, for the ETA

    def add(self, status: Status) -> None:
        self.statuses[(status.service, status.instance)] = status

    def of(self, service: str) -> list[Status]:
        """The instances of a service that are there now (`dcrl.app.run_view.present`: a crashed actor drops out)."""
        return present(self.statuses.values(), service, time.time())

    def counter(self, service: str, name: str) -> float:
        return sum(status.counters.get(name, 0.0) for status in self.of(service))

    def learner(self) -> Status | None:
        """The newest learner's status (`run_view.newest`: a crashed learner and its successor are never summed)."""
        return newest(self.of("learner"))

    def snapshot(self) -> StatusSnapshot | None:
        """The run now, with the rates since the previous snapshot; None while no learner reports."""
        now = time.monotonic()
        learner = self.learner()
        if learner is None:
            return None
        counters = learner.counters
        elapsed = max(now - self.last_line, 1e-9) if self.last_line else max(now - self.started, 1e-9)
        steps = counters.get("env_steps", 0.0)
        episodes = counters.get("episodes", 0.0)
        updates = counters.get("updates", 0.0)
        rates = (
            per_second(episodes, self.last_episodes, elapsed),
            per_second(updates, self.last_updates, elapsed),
        )
        self.last_line, self.last_steps, self.last_episodes, self.last_updates = now, steps, episodes, updates
        total = int(counters.get("total_env_steps", 0.0))
        self.env_step_rate.add(now, steps)
        # A status without a budget (total 0) has no time left to tell.
        eta = eta_seconds(int(steps), total, self.env_step_rate.rate()) if total > 0 else None
        # No curriculum reporting its epsilon (one restarting loads its checkpoint first) shows "-", not a made-up 0.
        epsilon = [s for s in self.of("curriculum") if "epsilon" in s.counters]
        return StatusSnapshot(
            env_steps=int(steps),
            total_env_steps=total,
            episodes_per_second=rates[0],
            updates_per_second=rates[1],
            test_success=counters.get("test_success", 0.0),
            epsilon=max(epsilon, key=lambda status: status.wall_time).counters["epsilon"] if epsilon else None,
            policy_lag=counters.get("policy_lag", 0.0),
            # A learner status without critic_loss shows "-" rather than a made-up 0.
            critic_loss=counters.get("critic_loss"),
            wall_seconds=now - self.started,
            actors=len(self.of("actor")),
            # Every instance's own count, the launcher's among them (it publishes a status like every service).
            rejected=rejected(self.statuses.values()),
            lost=lost_episodes(learner),
            restarts=restarts(self.statuses.values(), supervised=self.restarts),
            stalled_seconds=stalled_seconds(learner),
            eta_seconds=eta,
        )

    def show(self, table: ProgressTable) -> None:
        """One progress row on `table` (a stall in red after it), or what the launcher waits for."""
        snapshot = self.snapshot()
        if snapshot is None:
            table.note(waiting_text(len(self.of("actor")), bool(self.of("curriculum"))))
        else:
            table.row(status_cells(snapshot), stall_note(snapshot.stalled_seconds))


class LocalRun:
    """The services of one embedded run, under the supervisor: a crashed service is restarted with backoff, the
    learner and the curriculum from their latest checkpoints, the actor group with fresh actor ids."""

    def __init__(
        self,
        config: RunConfig,
        path: Path,
        log_level: str = "info",
        restart: bool = True,
        folder_lock: int | None = None,
    ) -> None:
        self.config = config
        self.path = path
        # The run folder's lock (`holding_run_folder`), inherited by every service: a learner still writing its
        # checkpoint after the launcher died keeps the folder held.
        self.folder_lock = folder_lock
        self.run = run_name_for(path)
        self.port = free_loopback_port()
        self.log_level = log_level
        self.supervisor = Supervisor(RestartPolicy(enabled=restart))

    def service_command(self, service: str, *extra: str) -> list[str]:
        return dcrl_command(
            service,
            "--config",
            str(self.path / "config.json"),
            "--run",
            self.run,
            "--port",
            str(self.port),
            "--log-level",
            self.log_level,
            *extra,
        )

    def checkpoint(self, name: str) -> Path:
        return self.path / "checkpoints" / name

    def actors_command(self) -> list[str]:
        # Each start of the actors takes fresh actor ids, and with them fresh seed streams: a resumed or restarted
        # group does not replay the goals and noise of the episodes it played before.
        launches_file = self.checkpoint("launches")
        launches = int(launches_file.read_text()) if launches_file.is_file() else 0
        launches_file.write_text(f"{launches + 1}\n")
        first_actor = str(launches * self.config.actor.n_actors)
        return self.service_command("actor", "--n", str(self.config.actor.n_actors), "--first-id", first_actor)

    def start(self, resume: bool = False) -> None:
        """Start every service; with `resume` the learner and the curriculum continue from their checkpoints."""
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "config.json").write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        # Unbuffered: whatever a service prints reaches its log as it happens, not at exit (or never, if killed).
        environment = {**os.environ, PARENT_PID_VARIABLE: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        logs = self.path / "logs"
        logs.mkdir(exist_ok=True)
        self.checkpoint("launches").parent.mkdir(parents=True, exist_ok=True)
        if not resume:
            self.checkpoint("launches").unlink(missing_ok=True)
        # `--continue`: each service resumes exactly when the folder holds its checkpoint (a new run's holds none:
        # `run_local`'s plan refused or cleared the folder): on `--resume`, and on every restart after a crash. The
        # learner checkpoints as it starts, so a restarted learner always continues; a curriculum that crashed before
        # its first epoch has no checkpoint yet and starts again from empty buffers.
        run_dir = ("--run-dir", str(self.path), "--continue")
        commands: dict[str, Callable[[int], list[str]]] = {
            "curriculum": lambda restarts: self.service_command("curriculum", *run_dir),
            "learner": lambda restarts: self.service_command("learner", *run_dir),
            "actors": lambda restarts: self.actors_command(),
        }
        for name, command in commands.items():
            first_start = "resumed" if resume else "started"
            inherited = () if self.folder_lock is None else (self.folder_lock,)
            starter = command_starter(command, environment, logs / f"{name}.log", first_start, pass_fds=inherited)
            self.supervisor.add(name, starter)
        self.supervisor.start_all()

    def pids(self) -> dict[str, int]:
        """The process of each service now (a restarted service has a new one)."""
        children = self.supervisor.children.items()
        return {name: child.process.pid for name, child in children if child.process is not None}

    def stop(self, timeout: float = 15.0) -> None:
        """Wait for a clean exit, then SIGTERM, then SIGKILL; returns when every process is gone."""
        self.supervisor.stop(timeout)


def run_local(
    config: RunConfig,
    path: Path | None = None,
    progress_interval: float = 2.0,
    resume: bool = False,
    overwrite: bool = False,
    out: TextIO | None = None,
) -> int:
    """Run the whole system on this machine until the step budget, Ctrl-C or a failed service; the exit code: 0 done,
    1 a service stopped for good, 130 stopped by SIGINT or SIGTERM (continue with `resume`).

    A new run refuses a folder that holds one (unless `overwrite`); `resume` continues the run in the folder. The
    progress table and the launcher's messages go to `out` (stdout when None); logs/ gets each service's output and
    its log at INFO (curriculum.log, learner.log, actors.log) and the launcher's own (launcher.log).
    """
    path = path or config.run_dir or default_run_dir(config)
    # One writer per run folder; the services get the lock's descriptor, so it lasts as long as the last of them.
    with holding_run_folder(path) as folder_lock:
        plan = plan_run(path, Mode.DISTRIBUTED, Intent.asked(resume), overwrite)
        plan.clear_replaced_run()  # before the log opens: --overwrite clears logs/
        with record_logs(path / "logs" / LAUNCHER_LOG):
            shown = out if out is not None else sys.stdout
            return _run_local(config, path, progress_interval, plan.resumes, shown, folder_lock)


def _run_local(
    config: RunConfig, path: Path, progress_interval: float, resume: bool, out: TextIO, folder_lock: int
) -> int:
    def say(text: str) -> None:
        log.info("%s", text)
        print(text, file=out, flush=True)

    local = LocalRun(config, path, folder_lock=folder_lock)
    say(
        f"run {local.run}: {config.env_id} ({config.curriculum.strategy.value}), seed {config.seed}, "
        f"{config.actor.n_actors} actors, loopback port {local.port}; folder {path}"
    )
    session = SessionConfig(loopback_port=local.port)
    code = 0

    # Ctrl-C and SIGTERM only set a flag that the loop reads: an exception raised at an arbitrary point could land
    # inside a queue's lock or the Zenoh session's close and hang the launcher. A second signal stops at once.
    interrupted = StopRequest()
    with handling_stop_signals(interrupted):
        try:
            local.start(resume)  # inside the try: whatever happens from here on, `finally` stops every service
            with ServiceRuntime("launcher", "0", Keys(local.run), session) as runtime:
                statuses = Inbox("launcher status", capacity=1024)
                runtime.subscribe(runtime.keys.all_status, statuses.callback)
                progress = Progress()
                table = ProgressTable(DISTRIBUTED_COLUMNS, file=out)  # coloured on a terminal, plain text in a log
                next_line = time.monotonic() + progress_interval
                try:
                    while not runtime.should_stop() and not interrupted.requested:
                        message = statuses.get(timeout=0.2)
                        while message is not None:
                            status = runtime.rejections.decode(decode_status, message)
                            if status is not None:
                                progress.add(status)
                            message = statuses.get_nowait()
                        if time.monotonic() >= next_line:
                            next_line += progress_interval
                            progress.show(table)
                        for event in local.supervisor.poll():
                            say(f"{event.child} {event.what}: {event.detail}")
                            progress.restarts = local.supervisor.restarts
                        # Its own rejections (status messages it could not decode) and the restarts, for monitors.
                        runtime.publish_status({"restarts": float(local.supervisor.restarts)})
                        if local.supervisor.finished("learner"):
                            log.info("the learner finished: stopping the run")
                            runtime.publish_stop("done")
                            break
                        early = [c.name for c in local.supervisor.children.values() if c.finished or c.gave_up]
                        if early:
                            code = 1
                            say(f"{', '.join(early)} stopped for good; logs in {path / 'logs'}")
                            runtime.publish_stop("a service exited")
                            break
                except KeyboardInterrupt:
                    interrupted.request("KeyboardInterrupt")
                if interrupted.requested:
                    say("interrupted: stopping every service (each checkpoints as it stops)")
                    runtime.publish_stop("interrupted by user")
                    code = 130
                progress.show(table)
        finally:
            local.stop()
    summary = path / "metrics.csv"
    if summary.is_file():
        say(f"metrics: {summary}")
    if code == 130:
        say(f"continue with: dcrl train --resume {path}")
    log.info("exit code %d", code)
    return code
