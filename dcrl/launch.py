"""`dcrl train`: the embedded default. Curriculum, learner and N actors as processes on this machine, over loopback.

The launcher writes the resolved config into the run folder, starts each service as a `dcrl` subprocess with that
config and a loopback rendezvous port of its own (so two runs on one machine never share a network), shows live
progress from the services' status messages, and stops everything when the learner reports the step budget reached,
on Ctrl-C, or when a service dies. No process is left behind: stragglers get SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from dcrl.config import RunConfig
from dcrl.errors import ConfigError
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig
from dcrl.runs import CURRICULUM_CHECKPOINT, LEARNER_CHECKPOINT, check_new_run_folder, default_run_dir
from dcrl.services.runtime import PARENT_PID_VARIABLE, Inbox, ServiceRuntime

log = logging.getLogger("dcrl.launch")


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def run_name_for(path: Path) -> str:
    """A key chunk from the run folder's name: the run's namespace on the network."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", path.name)[-64:] or "run"


@dataclass
class Progress:
    """The newest status of every service instance, folded into one progress line."""

    statuses: dict[tuple[str, str], Status] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)
    last_line: float = 0.0
    last_steps: float = 0.0
    last_episodes: float = 0.0
    last_updates: float = 0.0

    def add(self, status: Status) -> None:
        self.statuses[(status.service, status.instance)] = status

    def of(self, service: str) -> list[Status]:
        """The instances of a service that reported within the last 5 s (a crashed actor drops out)."""
        recent = time.time() - 5.0
        return [s for (name, _), s in self.statuses.items() if name == service and s.wall_time >= recent]

    def counter(self, service: str, name: str) -> float:
        return sum(status.counters.get(name, 0.0) for status in self.of(service))

    def line(self) -> str | None:
        now = time.monotonic()
        if not self.of("learner"):
            actors = len(self.of("actor"))
            return f"waiting for the learner ({actors} actors, curriculum {'up' if self.of('curriculum') else 'down'})"
        elapsed = max(now - self.last_line, 1e-9) if self.last_line else max(now - self.started, 1e-9)
        steps = self.counter("learner", "env_steps")
        episodes = self.counter("learner", "episodes")
        updates = self.counter("learner", "updates")
        rates = (episodes - self.last_episodes) / elapsed, (updates - self.last_updates) / elapsed
        self.last_line, self.last_steps, self.last_episodes, self.last_updates = now, steps, episodes, updates
        total = self.counter("learner", "total_env_steps")
        return (
            f"steps {int(steps):>9,d}/{int(total):,d}  episodes/s {rates[0]:6.1f}  updates/s {rates[1]:6.1f}  "
            f"test success {self.counter('learner', 'test_success'):4.2f}  "
            f"epsilon {self.counter('curriculum', 'epsilon'):5.3f}  "
            f"policy lag {self.counter('learner', 'policy_lag'):4.1f}  actors {len(self.of('actor'))}  "
            f"rejected {int(sum(s.counters.get('rejected', 0.0) for s in self.statuses.values()))}  "
            f"[{now - self.started:7.1f} s]"
        )


class LocalRun:
    """The processes of one embedded run and how to stop them."""

    def __init__(self, config: RunConfig, path: Path, log_level: str = "info") -> None:
        self.config = config
        self.path = path
        self.run = run_name_for(path)
        self.port = free_loopback_port()
        self.log_level = log_level
        self.processes: dict[str, subprocess.Popen] = {}

    def service_command(self, service: str, *extra: str) -> list[str]:
        return [
            sys.executable,
            "-m",
            "dcrl",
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
        ]

    def start(self, resume: bool = False) -> None:
        """Start every service; with `resume` the learner and the curriculum continue from their checkpoints."""
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "config.json").write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        environment = {**os.environ, PARENT_PID_VARIABLE: str(os.getpid())}
        logs = self.path / "logs"
        logs.mkdir(exist_ok=True)
        again = ("--resume",) if resume else ()
        # Each launch of a run takes fresh actor ids, and with them fresh seed streams: a resumed run does not
        # replay the first episodes' goals and noise of the run it continues.
        launches_file = self.path / "checkpoints" / "launches"
        launches = int(launches_file.read_text()) if resume and launches_file.is_file() else 0
        launches_file.parent.mkdir(parents=True, exist_ok=True)
        launches_file.write_text(f"{launches + 1}\n")
        first_actor = str(launches * self.config.actor.n_actors)
        commands = {
            "curriculum": self.service_command("curriculum", "--run-dir", str(self.path), *again),
            "learner": self.service_command("learner", "--run-dir", str(self.path), *again),
            "actors": self.service_command("actor", "--n", str(self.config.actor.n_actors), "--first-id", first_actor),
        }
        for name, command in commands.items():
            # Appended: a resumed run keeps the logs of the run it continues (a crash's among them).
            output = (logs / f"{name}.log").open("a")
            output.write(f"--- {'resumed' if resume else 'started'} {time.strftime('%Y-%m-%d %H:%M:%S')} ---\n")
            output.flush()
            # A session of its own: a Ctrl-C in the terminal reaches the launcher only, which stops the services
            # in order instead of every process dying at once.
            self.processes[name] = subprocess.Popen(
                command, stdout=output, stderr=subprocess.STDOUT, env=environment, start_new_session=True
            )

    def exited(self) -> dict[str, int]:
        return {name: code for name, process in self.processes.items() if (code := process.poll()) is not None}

    def stop(self, timeout: float = 15.0) -> None:
        """Wait for a clean exit, then SIGTERM, then SIGKILL; returns when every process is gone."""
        for signum, wait in ((None, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            alive = [p for p in self.processes.values() if p.poll() is None]
            if not alive:
                return
            for process in alive:
                if signum is not None:
                    try:
                        os.killpg(process.pid, signum)
                    except ProcessLookupError:
                        continue
            deadline = time.monotonic() + wait
            for process in alive:
                try:
                    process.wait(timeout=max(deadline - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    continue


def run_local(
    config: RunConfig,
    path: Path | None = None,
    progress_interval: float = 2.0,
    resume: bool = False,
    overwrite: bool = False,
) -> int:
    """Run the whole system on this machine until the step budget, Ctrl-C or a failed service; the exit code.

    A new run refuses a folder that holds one (unless `overwrite`); `resume` continues the run in the folder.
    """
    path = path or config.run_dir or default_run_dir(config)
    if resume:
        checkpoints = (LEARNER_CHECKPOINT, CURRICULUM_CHECKPOINT)
        missing = [name for name in checkpoints if not (path / "checkpoints" / name).is_file()]
        if missing:
            raise ConfigError(f"--resume: {path} has no {', '.join(missing)} (was it a --serial run?)")
    else:
        check_new_run_folder(path, overwrite)
    local = LocalRun(config, path)
    print(
        f"run {local.run}: {config.env_id} ({config.curriculum.strategy.value}), seed {config.seed}, "
        f"{config.actor.n_actors} actors, loopback port {local.port}; folder {path}",
        flush=True,
    )
    session = SessionConfig(loopback_port=local.port)
    code = 0
    local.start(resume)

    # Ctrl-C and SIGTERM only set a flag that the loop reads: an exception raised at an arbitrary point could land
    # inside a queue's lock or the Zenoh session's close and hang the launcher. A second signal stops at once.
    interrupted = threading.Event()

    def request_stop(signum: int, frame: object) -> None:
        if interrupted.is_set():
            raise KeyboardInterrupt
        interrupted.set()

    previous_handlers = {signum: signal.signal(signum, request_stop) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ServiceRuntime("launcher", "0", Keys(local.run), session) as runtime:
            statuses = Inbox("launcher status", capacity=1024)
            runtime.subscribe(runtime.keys.all_status, statuses.callback)
            progress = Progress()
            next_line = time.monotonic() + progress_interval
            try:
                while not runtime.should_stop() and not interrupted.is_set():
                    message = statuses.get(timeout=0.2)
                    while message is not None:
                        status = runtime.rejections.decode(decode_status, message)
                        if status is not None:
                            progress.add(status)
                        message = statuses.get_nowait()
                    if time.monotonic() >= next_line:
                        next_line += progress_interval
                        line = progress.line()
                        if line:
                            print(line, flush=True)
                    failed = local.exited()
                    if failed:
                        code = 0 if set(failed) == {"learner"} and failed["learner"] == 0 else 1
                        if code:
                            print(f"a service exited early: {failed}; logs in {path / 'logs'}", flush=True)
                        runtime.publish_stop("a service exited" if code else "done")
                        break
            except KeyboardInterrupt:
                interrupted.set()
            if interrupted.is_set():
                print("interrupted: stopping every service (each checkpoints as it stops)", flush=True)
                runtime.publish_stop("interrupted by user")
                code = 130
            line = progress.line()
            if line:
                print(line, flush=True)
    finally:
        local.stop()
        for signum, handler in previous_handlers.items():
            signal.signal(signum, handler)
    summary = path / "metrics.csv"
    if summary.is_file():
        print(f"metrics: {summary}", flush=True)
    if code == 130:
        print(f"continue with: dcrl train --resume {path}", flush=True)
    return code
