"""Processes for the tests: `ProcessOwner` starts and always kills them; `Services` and `Monitor` run real dcrl
services over loopback Zenoh for the multi-process tests; `quick_config` is the run they start most, `still_episode`
an episode for tests that only carry one, `import_script` a module of scripts/ or benchmarks/.

Every process a test starts goes through a `ProcessOwner` (the `processes` fixture, or `with ProcessOwner()`): each
in a session and process group of its own, and on teardown, passed or failed, every group is sent SIGTERM, then
SIGKILL. Waits poll for a condition until a deadline (`wait_until`), never sleep and hope; the deadlines are
minutes, for a loaded machine, so that a failing test fails instead of hanging.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

import numpy as np
import zenoh

from dcrl.app.launch import free_loopback_port
from dcrl.core.config import RunConfig
from dcrl.core.data import Episode
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig, open_session
from dcrl.services.runtime import PARENT_PID_VARIABLE

T = TypeVar("T")

REPOSITORY = Path(__file__).resolve().parents[1]


def import_script(folder: str, name: str) -> ModuleType:
    """`<folder>/<name>.py` of this repository (scripts/ and benchmarks/ are no packages) as the module `name`; its
    folder joins sys.path, so that it imports its neighbours as it does when run."""
    path = str(REPOSITORY / folder)
    if path not in sys.path:
        sys.path.append(path)
    return importlib.import_module(name)


# --- what the tests run --------------------------------------------------------------------------------------------

QUICK_SCHEDULE: dict[str, Any] = {
    "total_env_steps": 1_000_000,
    "samples_per_insert": 8.0,
    "eval_every_env_steps": 2000,
    "eval_episodes": 3,
    "broadcast_every_updates": 10,
}
"""The schedule of `quick_config`: a low samples-per-insert ratio, frequent tests and broadcasts."""


def single_worker(**settings: Any) -> RunConfig:
    """The `single-worker` preset with `settings` (config.json's layout: a section as a dict) on top: batches of 256,
    epochs of 5,000 env steps, what a test trains in seconds where `RunConfig()`'s paper schedule would take hours."""
    return RunConfig.from_preset("single-worker", settings)


def reproducible_reach(run_dir: Path, **settings: Any) -> RunConfig:
    """`single_worker` on FetchReach-v4 writing into `run_dir`, exactly reproducible (one torch thread), with
    `settings` on top."""
    return single_worker(env_id="FetchReach-v4", run_dir=str(run_dir), torch_threads=1, **settings)


def quick_config(seed: int = 3, alpha: float = 0.5, **schedule: Any) -> RunConfig:
    """FetchReach with `QUICK_SCHEDULE` and refits every 2 episodes: a run whose services are under way in seconds;
    `schedule` replaces settings of the schedule."""
    return single_worker(
        env_id="FetchReach-v4",
        seed=seed,
        curriculum={"alpha": alpha, "refit_every_episodes": 2},
        schedule={**QUICK_SCHEDULE, **schedule},
    )


def still_episode(observation_dim: int, action_dim: int, steps: int = 2, goal_dim: int = 3, **fields: Any) -> Episode:
    """An episode of `steps` steps in which nothing moves: every observation, action and goal zero, no success, no
    exploration, policy version 0; `fields` replace any of the Episode's fields."""
    zeros = {
        "observation": np.zeros((steps + 1, observation_dim), np.float32),
        "achieved_goal": np.zeros((steps + 1, goal_dim), np.float32),
        "action": np.zeros((steps, action_dim), np.float32),
        "goal": np.zeros(goal_dim, np.float32),
        "desired_goal": np.zeros(goal_dim, np.float32),
    }
    return Episode(**{**zeros, "success": False, "exploration": False, "policy_version": 0, **fields})


# --- processes -----------------------------------------------------------------------------------------------------


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name: state, ppid, pgrp, ...; None once the pid is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def process_table() -> dict[int, list[str]]:
    """Every process now: pid -> its /proc stat fields (state, ppid, pgrp, ...)."""
    table = {}
    for entry in Path("/proc").glob("[0-9]*"):
        fields = _stat(int(entry.name))
        if fields is not None:
            table[int(entry.name)] = fields
    return table


def alive(pid: int) -> bool:
    """Whether pid runs (a zombie has exited and counts as gone)."""
    fields = _stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")


def children(pid: int, table: dict[int, list[str]] | None = None) -> list[int]:
    """Direct child processes of pid."""
    return [child for child, fields in (table or process_table()).items() if fields[1] == str(pid)]


def descendants(pid: int, table: dict[int, list[str]] | None = None) -> set[int]:
    """Children of pid, their children and so on."""
    table = table or process_table()
    found: set[int] = set()
    for child in children(pid, table):
        found |= {child} | descendants(child, table)
    return found


def wait_until(
    description: str, condition: Callable[[], T], timeout: float, details: Callable[[], str] = lambda: ""
) -> T:
    """The first true value of condition(), polled every 0.1 s; AssertionError after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {description}\n{details()}")
        time.sleep(0.1)


class ProcessOwner:
    """Owns the processes it starts, and whatever those start: close() kills them all, whatever the test did.

    Each process starts in a session (so a process group) of its own, with DCRL_PARENT_PID set to this process, so
    dcrl services stop by themselves should the test process die without a teardown (a SIGKILL). close() sends
    SIGTERM to the group of every owned process and of every descendant (the launcher puts each service in a group
    of its own), waits up to `grace` seconds, then sends SIGKILL to the groups and to every descendant seen.
    With `adopt_children`, close() also kills the children this process itself starts meanwhile (a launcher
    called in-process, `run_local`).
    """

    def __init__(self, grace: float = 10.0, adopt_children: bool = False) -> None:
        self.grace = grace
        self.processes: list[subprocess.Popen] = []
        self._children_before = set(children(os.getpid())) if adopt_children else None

    def __enter__(self) -> ProcessOwner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, command: list[str], log: Path | None = None, **popen: Any) -> subprocess.Popen:
        """Popen(command) in a group of its own; with `log`, stdout and stderr go to that file."""
        popen.setdefault("env", os.environ)
        popen["env"] = {**popen["env"], PARENT_PID_VARIABLE: str(os.getpid())}
        if log is not None:
            with log.open("w") as output:  # the child has its own copy of the descriptor
                process = subprocess.Popen(
                    command, stdout=output, stderr=subprocess.STDOUT, start_new_session=True, **popen
                )
        else:
            process = subprocess.Popen(command, start_new_session=True, **popen)
        self.processes.append(process)
        return process

    def run(self, command: list[str], timeout: float, **popen: Any) -> subprocess.CompletedProcess[str]:
        """subprocess.run(command, capture_output=True, text=True), owned: past `timeout` its group is killed and
        AssertionError raised."""
        process = self.start(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)
        try:
            stdout, stderr = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill([process.pid])
            stdout, stderr = process.communicate()
            raise AssertionError(f"{command} ran past {timeout} s\n{stdout}\n{stderr}") from None
        return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)

    def close(self) -> None:
        # Pids are reused (quickly on a busy machine): a process already reaped is not signalled by its pid, only
        # through its group, which can outlive it (its children may still be in it).
        roots = [process.pid for process in self.processes if process.returncode is None]
        if self._children_before is not None:
            roots += [pid for pid in children(os.getpid()) if pid not in self._children_before and pid not in roots]
        self.kill(roots, groups={process.pid for process in self.processes})
        for process in self.processes:
            process.wait(timeout=self.grace)  # killed: reaps it

    def kill(self, roots: list[int], groups: set[int] | None = None) -> None:
        """SIGTERM roots, their descendants, their groups and `groups`; after `grace` s, SIGKILL what is left."""
        seen: set[int] = set()
        for signum in (signal.SIGTERM, signal.SIGKILL):
            table = process_table()
            seen |= {*roots, *(pid for root in roots for pid in descendants(root, table))}
            # Only groups that still have a process in them (an empty group's id may be a new process's), and
            # never this process's own (an adopted child may share it).
            in_use = {int(fields[2]) for fields in table.values()} - {os.getpgrp()}
            targets = {*(groups or ()), *roots, *(int(table[pid][2]) for pid in seen if pid in table)} & in_use
            seen |= {pid for pid, fields in table.items() if int(fields[2]) in targets}
            for send, target in [*((os.killpg, group) for group in targets), *((os.kill, pid) for pid in seen)]:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    send(target, signum)
            deadline = time.monotonic() + self.grace
            while any(alive(pid) for pid in seen) and time.monotonic() < deadline:
                time.sleep(0.05)
            if not any(alive(pid) for pid in seen):
                return


def port_is_bound(port: int) -> bool:
    """Whether a socket still listens on the loopback port (connections left in TIME_WAIT do not count)."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return True
    return accepts(port)


def accepts(port: int) -> bool:
    """Whether something accepts connections on the loopback port."""
    with socket.socket() as probe:
        probe.settimeout(1.0)
        return probe.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class Services:
    """Curriculum, learner and an actor group (and optionally a router) as `dcrl` subprocesses of `owner`."""

    config: RunConfig
    folder: Path
    owner: ProcessOwner
    run: str = "test"
    router: bool = False
    port: int = field(default_factory=free_loopback_port)
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        return Keys(self.run)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def network_flags(self) -> list[str]:
        if self.router:
            return ["--mode", "client", "--connect", self.endpoint]
        return ["--port", str(self.port)]

    def session_config(self) -> SessionConfig:
        if self.router:
            return SessionConfig(mode="client", connect=(self.endpoint,))
        return SessionConfig(loopback_port=self.port)

    def command(self, service: str, *extra: str) -> list[str]:
        config = self.folder / "config.json"
        return [sys.executable, "-m", "dcrl", service, "--config", str(config), "--run", self.run,
                *self.network_flags(), "--log-level", "info", *extra]  # fmt: skip

    def start(self, actors: int = 2) -> None:
        self.start_router()
        self.spawn("curriculum", self.command("curriculum"))
        self.spawn("learner", self.command("learner", "--run-dir", str(self.folder)))
        self.spawn("actors", self.command("actor", "--n", str(actors), "--first-id", "0"))

    def start_router(self) -> None:
        """The run folder with its config.json, and with `router` the router, listening: services may start."""
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "config.json").write_text(json.dumps(self.config.to_dict()))
        if self.router:
            router = self.spawn("router", [sys.executable, "-m", "dcrl", "router", "--listen", self.endpoint])
            # The services and the monitor are clients: each fails at once if the router does not listen yet.
            wait_until("the router to listen", lambda: router.poll() is not None or accepts(self.port), 120)
            assert router.poll() is None, self.logs()

    def spawn(self, name: str, command: list[str]) -> subprocess.Popen:
        self.processes[name] = self.owner.start(command, log=self.folder / f"{name}.log")
        return self.processes[name]

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.folder.glob("*.log")))

    def stop(self, timeout: float = 60.0) -> dict[str, int | None]:
        """SIGINT every service (as Ctrl-C would), wait; what each exited with (None: had to be killed)."""
        codes: dict[str, int | None] = {}
        for name, process in self.processes.items():
            if process.poll() is None and name != "router":
                os.killpg(process.pid, signal.SIGINT)
        for name in [n for n in self.processes if n != "router"] + (["router"] if self.router else []):
            process = self.processes[name]
            if name == "router" and process.poll() is None:
                os.killpg(process.pid, signal.SIGINT)
            try:
                codes[name] = process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
                codes[name] = None
        return codes


class Monitor:
    """A test's own Zenoh session: the newest status of every service, and raw samples of chosen keys."""

    def __init__(self, services: Services, watch: tuple[str, ...] = ()) -> None:
        self.keys = services.keys
        self.session: zenoh.Session | None = open_session(services.session_config())
        self.statuses: dict[tuple[str, str], Status] = {}
        self._status_queue: queue.Queue[bytes] = queue.Queue()
        self.samples: dict[str, queue.Queue[tuple[str, bytes]]] = {key: queue.Queue() for key in watch}
        self._subscribers = [
            self.session.declare_subscriber(
                self.keys.all_status, lambda s: self._status_queue.put(s.payload.to_bytes())
            )
        ]
        for key, inbox in self.samples.items():
            self._subscribers.append(
                self.session.declare_subscriber(
                    key, lambda s, inbox=inbox: inbox.put((str(s.key_expr), s.payload.to_bytes()))
                )
            )

    def poll(self) -> None:
        while True:
            try:
                status = decode_status(self._status_queue.get_nowait())
            except queue.Empty:
                return
            self.statuses[(status.service, status.instance)] = status

    def counter(self, service: str, name: str, instance: str | None = None) -> float | None:
        self.poll()
        values = [s.counters.get(name) for (svc, inst), s in self.statuses.items()
                  if svc == service and (instance is None or inst == instance)]  # fmt: skip
        values = [v for v in values if v is not None]
        return min(values) if values else None

    def wait_for(self, description: str, condition, timeout: float, services: Services | None = None):
        def details() -> str:
            logs = services.logs() if services is not None else ""
            return f"statuses: { {k: v.counters for k, v in self.statuses.items()} }\n{logs}"

        def polled():
            self.poll()
            return condition()

        return wait_until(description, polled, timeout, details)

    def close(self) -> None:
        """Idempotent: the session (and every subscriber with it) is closed once."""
        if self.session is None:
            return
        self.session.close()
        self.session = None
