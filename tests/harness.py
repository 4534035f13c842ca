"""Start real dcrl services as processes over loopback Zenoh, watch them, stop them: for the multi-process tests."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from dcrl.config import RunConfig
from dcrl.launch import free_loopback_port
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig, open_session


def children(pid: int) -> list[int]:
    """Direct child processes of pid (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(stat.parent.name))
        except (OSError, IndexError, ValueError):
            continue
    return found


def port_is_bound(port: int) -> bool:
    """Whether a socket still listens on the loopback port (connections left in TIME_WAIT do not count)."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return True
    with socket.socket() as probe:
        probe.settimeout(1.0)
        return probe.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class Services:
    """Curriculum, learner and an actor group (and optionally a router) as `dcrl` subprocesses."""

    config: RunConfig
    folder: Path
    run: str = "test"
    router: bool = False
    port: int = field(default_factory=free_loopback_port)
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        return Keys(self.run)

    def network_flags(self) -> list[str]:
        if self.router:
            return ["--mode", "client", "--connect", f"tcp/127.0.0.1:{self.port}"]
        return ["--port", str(self.port)]

    def session_config(self) -> SessionConfig:
        if self.router:
            return SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{self.port}",))
        return SessionConfig(loopback_port=self.port)

    def command(self, service: str, *extra: str) -> list[str]:
        config = self.folder / "config.json"
        return [sys.executable, "-m", "dcrl", service, "--config", str(config), "--run", self.run,
                *self.network_flags(), "--log-level", "info", *extra]  # fmt: skip

    def start(self, actors: int = 2) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "config.json").write_text(json.dumps(self.config.to_dict()))
        if self.router:
            self.spawn("router", [sys.executable, "-m", "dcrl", "router", "--listen", f"tcp/127.0.0.1:{self.port}"])
            time.sleep(1.0)
        self.spawn("curriculum", self.command("curriculum"))
        self.spawn("learner", self.command("learner", "--run-dir", str(self.folder)))
        self.spawn("actors", self.command("actor", "--n", str(actors), "--first-id", "0"))

    def spawn(self, name: str, command: list[str]) -> None:
        log = (self.folder / f"{name}.log").open("w")
        self.processes[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.folder.glob("*.log")))

    def stop(self, timeout: float = 20.0) -> dict[str, int | None]:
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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            value = condition()
            if value:
                return value
            time.sleep(0.1)
        logs = services.logs() if services is not None else ""
        raise AssertionError(f"timed out after {timeout} s waiting for {description}; statuses: "
                             f"{ {k: v.counters for k, v in self.statuses.items()} }\n{logs}")  # fmt: skip

    def close(self) -> None:
        """Idempotent: the session (and every subscriber with it) is closed once."""
        if self.session is None:
            return
        self.session.close()
        self.session = None
