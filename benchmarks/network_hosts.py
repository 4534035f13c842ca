"""Env steps/s and weight-broadcast latency across hosts on a network, against the embedded run on loopback.

The hosts are network namespaces (scripts/netns_hosts.py): `router`, `learner` (the learner and the curriculum),
`actor0`, `actor1` (one actor each) and `monitor`, each with an address of its own on one switch. The run is the
secured deployment of docs/deployment.md: `dcrl secure init` with certificates naming the router's address,
mutual TLS, a password per role and the router's access control; every service a client of `dcrl router`, each
started with `ip netns exec <host>`. Then again with the actors' links to the router through a delaying TCP proxy
(scripts/delay_proxy.py, on the router host) at each `--delays` ms of added one-way latency, and once as the
embedded run on loopback (`dcrl train`'s peers, no TLS, no router) for comparison.

For each setting:

- env steps/s: the learner's inserted env steps per second over `--seconds`, after `--warmup`, with the rate limit
  lifted (0.001 samples per insert, as benchmarks/pipeline_throughput.py): what the transport and the actors' credit
  window let through, not the learner's training speed;
- broadcast latency: real policy messages (the learner's encoding and QoS) published on the learner host every
  `--interval` s until each actor host's process has decoded it and built a `Policy` from it (as
  benchmarks/weight_latency.py); one machine, one clock, so latency = the later actor's holding time - the publish
  time; median and 95th percentile over `--broadcasts`.

    sudo python benchmarks/network_hosts.py --env FetchPush-v4 --seconds 45 --warmup 15 --broadcasts 50

Needs root and `ip`. Every namespace, link and process it made is gone when it ends, also on failure or Ctrl-C.
tests/test_netns.py uses the `Deployment` here for the training and fault tests.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import json
import os
import queue
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

REPOSITORY = Path(__file__).resolve().parents[1]
HOSTS = ("router", "learner", "actor0", "actor1", "monitor")
ACTOR_HOSTS = ("actor0", "actor1")
ROUTER_PORT = 7447
PROXY_PORT = 7448
RUN = "net"


def load_script(name: str) -> ModuleType:
    """scripts/<name>.py as a module (scripts/ is no package), registered under `name`."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPOSITORY / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


netns_hosts = load_script("netns_hosts")

Starter = Callable[..., subprocess.Popen]
"""Starts a command in a process group of its own: `start(command, log=path)` (tests.harness.ProcessOwner.start)."""


class Owner:
    """The benchmark's processes: each in a group of its own; close() sends SIGTERM, then SIGKILL, to every group."""

    def __init__(self) -> None:
        self.processes: list[subprocess.Popen] = []

    def start(self, command: list[str], log: Path | None = None, **popen: Any) -> subprocess.Popen:
        if log is not None:
            with log.open("w") as output:
                process = subprocess.Popen(
                    command, stdout=output, stderr=subprocess.STDOUT, start_new_session=True, **popen
                )
        else:
            process = subprocess.Popen(command, start_new_session=True, **popen)
        self.processes.append(process)
        return process

    def __enter__(self) -> Owner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for signum, grace in ((signal.SIGTERM, 15.0), (signal.SIGKILL, 5.0)):
            running = [p for p in self.processes if p.poll() is None]
            for process in running:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(process.pid, signum)
            deadline = time.monotonic() + grace
            for process in running:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=max(0.1, deadline - time.monotonic()))


def run_config(settings: dict[str, Any], preset: str = "paper", actors_share_machine: bool = False) -> Any:
    """A resolved RunConfig as `dcrl train` builds it: the defaults, the preset, then `settings` (config.json's
    layout); `actors_share_machine` as the embedded run, which starts the actors beside the learner."""
    from dcrl import RunConfig

    return RunConfig.from_preset(preset, settings).resolved(actors_share_machine)


def free_loopback_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(description: str, condition: Callable[[], Any], timeout: float, details: Callable[[], str] = str) -> Any:
    """The first true value of condition(), polled every 0.2 s; TimeoutError after `timeout` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {description}\n{details()}")
        time.sleep(0.2)


# --- what runs on the hosts ------------------------------------------------------------------------------------------


def record(zenoh_config: Path, run: str, out: Path) -> None:
    """On the monitor host: every status and metrics message of the run, with the time it was heard, as JSON lines
    (what `dcrl status` reads, kept whole for a test or a benchmark to look back on)."""
    from dcrl.protocol import Keys, decode_metrics, decode_status
    from dcrl.protocol.session import SessionConfig, open_session

    keys = Keys(run)
    inbox: queue.Queue[tuple[str, float, bytes]] = queue.Queue()
    stop: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda number, _frame: stop.append(number))
    # Waits for the router for ever: a router restarted meanwhile is joined again by zenoh itself.
    with open_session(SessionConfig(config_file=zenoh_config, connect_timeout_ms=-1)) as session, out.open("a") as file:
        session.declare_subscriber(keys.all_status, lambda s: inbox.put(("status", time.time(), s.payload.to_bytes())))
        session.declare_subscriber(
            keys.all_metrics, lambda s: inbox.put(("metrics", time.time(), s.payload.to_bytes()))
        )
        file.write(json.dumps({"kind": "ready", "heard": time.time()}) + "\n")
        file.flush()
        while not stop:
            try:
                kind, heard, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "status":
                status = decode_status(payload)
                line = {
                    "kind": kind,
                    "heard": heard,
                    "service": status.service,
                    "instance": status.instance,
                    "counters": status.counters,
                }
            else:
                metrics = decode_metrics(payload)
                line = {
                    "kind": kind,
                    "heard": heard,
                    "service": metrics.service,
                    "env_steps": metrics.env_steps,
                    "values": metrics.values,
                }
            file.write(json.dumps(line) + "\n")
            file.flush()


def session_for(zenoh_config: Path | None, port: int | None, connect: str | None) -> Any:
    from dcrl.protocol.session import SessionConfig

    if zenoh_config is not None:
        return SessionConfig(config_file=zenoh_config, connect=(connect,) if connect else ())
    assert port is not None
    return SessionConfig(loopback_port=port)


def latency_actor(env: str, session: Any, run: str, index: int, folder: Path) -> None:
    """On an actor host: hold every policy message (decode, validate, build a `Policy`), write when, exit at
    version 0 (the publisher's last) or after 10 minutes."""
    import torch

    from dcrl.core.agent.policy import Policy, weight_templates
    from dcrl.protocol import Keys, decode_policy
    from dcrl.protocol.session import open_session

    torch.set_num_threads(1)
    config = run_config({"env_id": env})
    template, _ = weight_templates(config.task, config.ddpg, with_critic=False)
    inbox: queue.Queue[bytes] = queue.Queue()
    with open_session(session) as opened, (folder / f"held-{index}.jsonl").open("w") as out:
        opened.declare_subscriber(Keys(run).policy, lambda sample: inbox.put(sample.payload.to_bytes()))
        (folder / f"ready-{index}").touch()
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            try:
                payload = inbox.get(timeout=1.0)
            except queue.Empty:
                continue
            snapshot = decode_policy(payload, config.task, template)
            Policy.from_snapshot(snapshot, config.task, config.ddpg)
            out.write(json.dumps({"version": snapshot.version, "held": time.time()}) + "\n")
            out.flush()
            if snapshot.version == 0:
                return


def latency_learner(
    env: str, session: Any, run: str, actors: int, broadcasts: int, interval: float, folder: Path
) -> None:
    """On the learner host: once every actor is ready, `broadcasts` real policy messages, then version 0."""
    import torch

    from dcrl.core.envs import make_reward_function
    from dcrl.protocol import POLICY_QOS, Keys, declare_publisher, encode_policy
    from dcrl.protocol.session import open_session
    from dcrl.services.learner import Learner

    torch.set_num_threads(1)
    config = run_config({"env_id": env})
    learner = Learner(config, make_reward_function(env))
    with open_session(session) as opened, (folder / "published.jsonl").open("w") as out:
        publisher = declare_publisher(opened, Keys(run).policy, POLICY_QOS)
        wait_for("the actors' subscribers", lambda: all((folder / f"ready-{i}").exists() for i in range(actors)), 120)
        time.sleep(2.0)  # the subscribers' declarations reach the publisher (through the router)
        for _ in range(broadcasts):
            snapshot = learner.snapshot()
            payload = encode_policy(snapshot)
            published = time.time()
            publisher.put(payload)
            out.write(json.dumps({"version": snapshot.version, "published": published, "bytes": len(payload)}) + "\n")
            out.flush()
            time.sleep(interval)
        last = learner.snapshot()
        publisher.put(encode_policy(type(last)(0, last.actor_weights, last.observation_stats, last.goal_stats)))
        time.sleep(1.0)


# --- the deployment across the hosts ---------------------------------------------------------------------------------


class Records:
    """The recorder's JSON lines, read as they grow: the newest status of each service instance, and all of them."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lines: list[dict[str, Any]] = []
        self._offset = 0
        self._partial = b""

    def poll(self) -> list[dict[str, Any]]:
        if self.path.exists():
            with self.path.open("rb") as file:
                file.seek(self._offset)
                data = file.read()
            self._offset += len(data)
            data = self._partial + data
            *complete, self._partial = data.split(b"\n")
            self.lines.extend(json.loads(line) for line in complete if line.strip())
        return self.lines

    def statuses(self, service: str, instance: str | None = None, since: float = 0.0) -> list[dict[str, Any]]:
        """Status lines of `service` (one instance, or any) heard at or after `since` (time.time())."""
        return [
            line
            for line in self.poll()
            if line["kind"] == "status"
            and line["service"] == service
            and line["heard"] >= since
            and (instance is None or line["instance"] == instance)
        ]

    def newest(self, service: str, instance: str | None = None, since: float = 0.0) -> dict[str, Any] | None:
        found = self.statuses(service, instance, since)
        return found[-1] if found else None

    def counter(self, service: str, name: str, instance: str | None = None, since: float = 0.0) -> float | None:
        newest = self.newest(service, instance, since)
        return None if newest is None else newest["counters"].get(name)


@dataclass
class Deployment:
    """The secured run across `hosts`: its secrets, config, router, services and monitor; `start` owns the
    processes."""

    hosts: Any  # netns_hosts.Hosts
    folder: Path
    start: Starter
    run: str = RUN
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)
    starts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.logs = self.folder / "logs"
        self.logs.mkdir(exist_ok=True)
        self.secrets = self.folder / "secrets"
        self.records = Records(self.folder / "records.jsonl")

    @property
    def router_address(self) -> str:
        return str(self.hosts.address("router"))

    @property
    def router_endpoint(self) -> str:
        return f"tls/{self.router_address}:{ROUTER_PORT}"

    @property
    def proxy_endpoint(self) -> str:
        return f"tls/{self.router_address}:{PROXY_PORT}"

    def secure(self) -> None:
        """`dcrl secure init` with the router's address in its certificate and every client's endpoint."""
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "dcrl",
                "secure",
                "init",
                str(self.secrets),
                "--run",
                self.run,
                "--router",
                self.router_endpoint,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if done.returncode != 0:
            raise RuntimeError(f"dcrl secure init failed:\n{done.stdout}\n{done.stderr}")

    def role_config(self, role: str) -> Path:
        return self.secrets / f"{role}.json5"

    def write_config(self, config: Any) -> Path:
        path = self.folder / "config.json"
        path.write_text(json.dumps(config.to_dict()))
        return path

    # --- processes ---------------------------------------------------------------------------------------------

    def spawn(self, host: str, name: str, command: Sequence[str]) -> subprocess.Popen:
        """`command` on `host`; its output in logs/<name>.log (a restart's in <name>-2.log, ...)."""
        self.starts[name] = self.starts.get(name, 0) + 1
        suffix = "" if self.starts[name] == 1 else f"-{self.starts[name]}"
        process = self.start(self.hosts.command(host, list(command)), log=self.logs / f"{name}{suffix}.log")
        self.processes[name] = process
        return process

    def dcrl(self, host: str, name: str, *arguments: str) -> subprocess.Popen:
        return self.spawn(host, name, [sys.executable, "-m", "dcrl", *arguments])

    def service(self, host: str, name: str, role: str, *arguments: str) -> subprocess.Popen:
        common = ["--config", str(self.folder / "config.json"), "--run", self.run]
        return self.dcrl(host, name, role, *common, "--zenoh-config", str(self.role_config(role)), *arguments)

    def start_router(self) -> subprocess.Popen:
        router = self.dcrl("router", "router", "router", "--zenoh-config", str(self.role_config("router")))
        self.wait_listening("monitor", self.router_address, ROUTER_PORT, router)
        return router

    def wait_listening(
        self, host: str, address: str, port: int, process: subprocess.Popen, timeout: float = 120.0
    ) -> None:
        """Until something accepts on address:port, dialled from `host` (over the switch); `process` must live."""
        probe = (
            "import socket, sys, time\n"
            f"deadline = time.monotonic() + {timeout}\n"
            "while time.monotonic() < deadline:\n"
            "    try:\n"
            f"        socket.create_connection(({address!r}, {port}), timeout=1).close()\n"
            "        sys.exit(0)\n"
            "    except OSError:\n"
            "        time.sleep(0.2)\n"
            "sys.exit(1)\n"
        )
        prober = self.start(self.hosts.command(host, [sys.executable, "-c", probe]))
        deadline = time.monotonic() + timeout + 10
        while prober.poll() is None and time.monotonic() < deadline:
            if process.poll() is not None:
                prober.kill()
                raise RuntimeError(f"{process.args} exited with {process.returncode}\n{self.log_tails()}")
            time.sleep(0.2)
        if prober.poll() != 0:
            prober.kill()
            raise TimeoutError(
                f"nothing accepts on {address}:{port} from {host} in {timeout:.0f} s\n{self.log_tails()}"
            )

    def start_recorder(self) -> subprocess.Popen:
        recorder = self.spawn(
            "monitor",
            "recorder",
            [
                sys.executable,
                str(Path(__file__).resolve()),
                "record",
                "--zenoh-config",
                str(self.role_config("monitor")),
                "--run",
                self.run,
                "--out",
                str(self.records.path),
            ],
        )
        wait_for(
            "the recorder", lambda: any(line["kind"] == "ready" for line in self.records.poll()), 120, self.log_tails
        )
        return recorder

    def start_services(self, run_dir: Path, actor_connect: str | None = None) -> None:
        """Curriculum and learner on the learner host, one actor on each actor host (`actor_connect`: the endpoint
        the actors dial instead of the router's, a proxy's)."""
        self.service("learner", "curriculum", "curriculum")
        self.service("learner", "learner", "learner", "--run-dir", str(run_dir), "--overwrite")
        via = ["--connect", actor_connect] if actor_connect else []
        for index, host in enumerate(ACTOR_HOSTS):
            self.service(host, host, "actor", "--n", "1", "--first-id", str(index), *via)

    def start_proxy(self, delay_ms: float) -> subprocess.Popen:
        """On the router host: PROXY_PORT forwarded to the router, each chunk `delay_ms` later each way."""
        address = self.router_address
        proxy = self.spawn(
            "router",
            f"proxy-{delay_ms:g}ms",
            [
                sys.executable,
                str(REPOSITORY / "scripts" / "delay_proxy.py"),
                "--listen",
                f"{address}:{PROXY_PORT}",
                "--target",
                f"{address}:{ROUTER_PORT}",
                "--delay-ms",
                f"{delay_ms:g}",
            ],
        )
        self.wait_listening("actor0", address, PROXY_PORT, proxy)
        return proxy

    def status_once(self, timeout: float = 60.0) -> tuple[int, dict[str, Any]]:
        """`dcrl status --once --json` on the monitor host: its exit code and its JSON view."""
        command = self.hosts.command(
            "monitor",
            [
                sys.executable,
                "-m",
                "dcrl",
                "status",
                "--run",
                self.run,
                "--zenoh-config",
                str(self.role_config("monitor")),
                "--once",
                "--json",
            ],
        )
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
        if not lines:
            raise RuntimeError(f"dcrl status printed no view (exit {done.returncode}):\n{done.stdout}\n{done.stderr}")
        return done.returncode, json.loads(lines[-1])

    def interrupt(self, names: Sequence[str], timeout: float = 90.0) -> dict[str, int | None]:
        """SIGINT (a Ctrl-C) to each named process's group, then wait; the exit codes (None: killed after
        `timeout`)."""
        for name in names:
            process = self.processes[name]
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGINT)
        codes: dict[str, int | None] = {}
        deadline = time.monotonic() + timeout
        for name in names:
            process = self.processes[name]
            try:
                codes[name] = process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
                codes[name] = None
        return codes

    def kill(self, name: str) -> None:
        process = self.processes[name]
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)

    def log_tails(self, characters: int = 2500) -> str:
        return "\n".join(
            f"--- {log.name}\n{log.read_text(errors='replace')[-characters:]}"
            for log in sorted(self.logs.glob("*.log"))
        )


def metrics_rows(run_dir: Path) -> list[dict[str, float]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as file:
        return [
            {key: float(value) for key, value in row.items() if value not in ("", None)} for row in csv.DictReader(file)
        ]


# --- the measurements ------------------------------------------------------------------------------------------------


@dataclass
class Measured:
    setting: str
    env_steps_per_second: float
    latencies_ms: list[float]
    broadcasts: int
    message_bytes: int
    rejected: float = 0.0
    to_actor_hosts_mb: float | None = None
    """Megabytes the switch delivered to the actor hosts over the setting (None: loopback): the broadcasts crossed
    the network, not shared memory."""

    def summary(self) -> str:
        held = len(self.latencies_ms)
        median = statistics.median(self.latencies_ms) if held else float("nan")
        sent = "" if self.to_actor_hosts_mb is None else f"; {self.to_actor_hosts_mb:.0f} MB to the actor hosts"
        return (
            f"{self.env_steps_per_second:.0f} env steps/s; broadcasts held by every actor {held}/{self.broadcasts}, "
            f"median {median:.1f} ms, p95 {self.percentile(0.95):.1f} ms (every latency in results.json){sent}"
        )

    def percentile(self, share: float) -> float:
        ordered = sorted(self.latencies_ms)
        return ordered[min(len(ordered) - 1, int(share * len(ordered)))] if ordered else float("nan")


def broadcast_latencies(folder: Path, actors: int) -> tuple[list[float], int]:
    """Per broadcast that every actor held: the later holding time - the publish time, in ms; and the message size."""
    published = {}
    size = 0
    for line in (folder / "published.jsonl").read_text().splitlines():
        record = json.loads(line)
        published[record["version"]] = record["published"]
        size = record["bytes"]
    held: dict[int, list[float]] = {}
    for index in range(actors):
        path = folder / f"held-{index}.jsonl"
        for line in path.read_text().splitlines() if path.exists() else []:
            record = json.loads(line)
            held.setdefault(record["version"], []).append(record["held"])
    latencies = [
        (max(times) - published[version]) * 1000
        for version, times in held.items()
        if version in published and len(times) == actors
    ]
    return sorted(latencies), size


def env_steps_rate(records: Records, since: float, warmup: float, seconds: float) -> float:
    """The learner's inserted env steps per second over `seconds`, from its first status with steps + `warmup`."""
    first = wait_for(
        "the learner's first env steps",
        lambda: next(
            (s for s in records.statuses("learner", since=since) if s["counters"].get("env_steps", 0) > 0), None
        ),
        300,
    )
    start = first["heard"] + warmup
    wait_for(
        "the measuring window",
        lambda: records.newest("learner", since=start + seconds) is not None,
        warmup + seconds + 120,
    )
    window = [s for s in records.statuses("learner", since=start) if s["heard"] <= start + seconds + 1.5]
    (t0, s0), (t1, s1) = [(s["heard"], s["counters"]["env_steps"]) for s in (window[0], window[-1])]
    return (s1 - s0) / (t1 - t0)


def throughput_config(env: str) -> Any:
    """The paper preset (dcrl train's default) with the rate limit lifted, as benchmarks/pipeline_throughput.py."""
    return run_config(
        {
            "env_id": env,
            "actor": {"n_actors": len(ACTOR_HOSTS)},
            "schedule": {
                "total_env_steps": 100_000_000,
                "samples_per_insert": 0.001,
                "eval_every_env_steps": 100_000_000,
            },
        },
        actors_share_machine=True,
    )


def measure_loopback(args: argparse.Namespace, owner: Owner, folder: Path) -> Measured:
    """The embedded run (dcrl train's peers on loopback) and the latency processes as loopback peers."""
    sys.path.insert(0, str(REPOSITORY / "benchmarks"))
    from pipeline_throughput import pipeline_rate

    folder.mkdir(parents=True, exist_ok=True)
    rate, rejected = pipeline_rate(throughput_config(args.env), args.seconds, args.warmup, folder / "run")
    session = ["--port", str(free_loopback_port())]
    latency = folder / "latency"
    latency.mkdir(exist_ok=True)
    run_latency(
        args,
        latency,
        lambda index: owner.start(
            latency_command(args, "latency-actor", session, latency, "--index", str(index)),
            log=latency / f"actor{index}.log",
        ),
        lambda: owner.start(latency_command(args, "latency-learner", session, latency), log=latency / "learner.log"),
    )
    latencies, size = broadcast_latencies(latency, len(ACTOR_HOSTS))
    return Measured("embedded, loopback", rate, latencies, args.broadcasts, size, rejected)


def latency_command(args: argparse.Namespace, role: str, session: list[str], folder: Path, *extra: str) -> list[str]:
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        role,
        "--env",
        args.env,
        "--run",
        RUN,
        "--folder",
        str(folder),
        *session,
        *extra,
    ]
    if role == "latency-learner":
        command += [
            "--actors",
            str(len(ACTOR_HOSTS)),
            "--broadcasts",
            str(args.broadcasts),
            "--interval",
            str(args.interval),
        ]
    return command


def run_latency(
    args: argparse.Namespace,
    folder: Path,
    actor: Callable[[int], subprocess.Popen],
    learner: Callable[[], subprocess.Popen],
) -> None:
    actors = [actor(index) for index in range(len(ACTOR_HOSTS))]
    publisher = learner()
    timeout = 180 + args.broadcasts * args.interval
    try:
        publisher.wait(timeout=timeout)
        for process in actors:
            process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"the latency processes ran past {timeout:.0f} s; logs in {folder}") from None
    if publisher.returncode != 0:
        raise RuntimeError(f"the latency publisher failed; logs in {folder}")


def measure_hosts(args: argparse.Namespace, deployment: Deployment, delay_ms: float | None, folder: Path) -> Measured:
    """Across the hosts, the actors direct to the router or through a proxy adding `delay_ms`."""
    folder.mkdir(parents=True, exist_ok=True)
    sent_before = sum(deployment.hosts.traffic(host)[0] for host in ACTOR_HOSTS)
    proxy = deployment.start_proxy(delay_ms) if delay_ms is not None else None
    actor_connect = deployment.proxy_endpoint if proxy is not None else None
    try:
        latency = folder / "latency"
        latency.mkdir(exist_ok=True)

        def secured(role: str) -> list[str]:
            connect = ["--connect", actor_connect] if role == "actor" and actor_connect else []
            return ["--zenoh-config", str(deployment.role_config(role)), *connect]

        hosts = deployment.hosts
        run_latency(
            args,
            latency,
            lambda index: deployment.start(
                hosts.command(
                    ACTOR_HOSTS[index],
                    latency_command(args, "latency-actor", secured("actor"), latency, "--index", str(index)),
                ),
                log=latency / f"actor{index}.log",
            ),
            lambda: deployment.start(
                hosts.command("learner", latency_command(args, "latency-learner", secured("learner"), latency)),
                log=latency / "learner.log",
            ),
        )
        latencies, size = broadcast_latencies(latency, len(ACTOR_HOSTS))
        since = time.time()
        deployment.start_services(folder / "run", actor_connect)
        try:
            rate = env_steps_rate(deployment.records, since, args.warmup, args.seconds)
            rejected = deployment.records.counter("learner", "rejected", since=since) or 0.0
        finally:
            codes = deployment.interrupt(["actor0", "actor1", "learner", "curriculum"])
            print(f"  services stopped: {codes}", flush=True)
    finally:
        if proxy is not None:
            deployment.interrupt([f"proxy-{delay_ms:g}ms"], timeout=30)
            log = (deployment.logs / f"proxy-{delay_ms:g}ms.log").read_text()
            print(f"  proxy {' '.join(line for line in log.splitlines() if line.startswith('stopped'))}", flush=True)
    name = "namespaces, secured" if delay_ms is None else f"namespaces, +{delay_ms:g} ms one-way (actors)"
    sent = sum(deployment.hosts.traffic(host)[0] for host in ACTOR_HOSTS) - sent_before
    return Measured(name, rate, latencies, args.broadcasts, size, rejected, sent / 1e6)


def report(results: list[Measured]) -> None:
    print()
    print(
        f"{'setting':<40} {'env steps/s':>11} {'bcast p50 ms':>12} {'p95 ms':>8} {'max ms':>8} {'held':>7} "
        f"{'MB to actors':>12}"
    )
    for result in results:
        held = f"{len(result.latencies_ms)}/{result.broadcasts}"
        top = max(result.latencies_ms) if result.latencies_ms else float("nan")
        median = statistics.median(result.latencies_ms) if result.latencies_ms else float("nan")
        sent = "-" if result.to_actor_hosts_mb is None else f"{result.to_actor_hosts_mb:.0f}"
        print(
            f"{result.setting:<40} {result.env_steps_per_second:11.0f} {median:12.1f} "
            f"{result.percentile(0.95):8.1f} {top:8.1f} {held:>7} {sent:>12}"
        )
    sizes = {result.message_bytes for result in results}
    print(
        f"policy message: {', '.join(f'{size / 1e6:.2f} MB' for size in sorted(sizes))}; rejected at the learner: "
        f"{', '.join(f'{result.rejected:.0f}' for result in results)}"
    )


def benchmark(args: argparse.Namespace) -> None:
    reason = netns_hosts.unavailable()
    if reason is not None:
        raise SystemExit(f"error: {reason}")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="dcrl-network-hosts-"))
    print(f"work folder (logs, run folders, secrets): {work}", flush=True)
    print(
        f"{args.env}: {len(ACTOR_HOSTS)} actors, {args.seconds:.0f} s measured after {args.warmup:.0f} s, "
        f"{args.broadcasts} broadcasts every {args.interval} s; load {os.getloadavg()}",
        flush=True,
    )
    results = []
    with netns_hosts.Hosts(HOSTS) as hosts, Owner() as owner:
        if "loopback" in args.settings:
            started = time.time()
            results.append(measure_loopback(args, owner, work / "loopback"))
            print(f"loopback done in {time.time() - started:.0f} s: {results[-1].summary()}", flush=True)
        deployment = Deployment(hosts, work / "hosts", owner.start)
        deployment.secure()
        deployment.write_config(throughput_config(args.env))
        deployment.start_router()
        deployment.start_recorder()
        delays: list[float | None] = ([None] if "hosts" in args.settings else []) + [float(d) for d in args.delays]
        for delay in delays:
            started = time.time()
            name = "direct" if delay is None else f"delay-{delay:g}ms"
            results.append(measure_hosts(args, deployment, delay, work / name))
            print(f"{name} done in {time.time() - started:.0f} s: {results[-1].summary()}", flush=True)
        deployment.interrupt(["recorder", "router"], timeout=30)
    print(f"load at the end {os.getloadavg()}")
    report(results)
    (out / "results.json").write_text(json.dumps([result.__dict__ for result in results], indent=1))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command")
    run = commands.add_parser("run", help="the benchmark (the default)")
    for sub in (parser, run):
        sub.add_argument("--env", default="FetchPush-v4")
        sub.add_argument("--seconds", type=float, default=45.0)
        sub.add_argument("--warmup", type=float, default=15.0)
        sub.add_argument("--broadcasts", type=int, default=50)
        sub.add_argument("--interval", type=float, default=0.2)
        sub.add_argument("--delays", type=float, nargs="*", default=[20.0, 100.0], help="one-way ms through the proxy")
        sub.add_argument("--settings", nargs="*", default=["loopback", "hosts"], choices=("loopback", "hosts"))
        sub.add_argument(
            "--out",
            type=Path,
            default=REPOSITORY / "benchmarks" / "results" / "network_hosts",
            help="where results.json goes",
        )
        sub.add_argument(
            "--work", type=Path, default=None, help="logs, run folders, secrets (default: a new /tmp folder)"
        )
    recorder = commands.add_parser("record", help="(on the monitor host) status and metrics as JSON lines")
    recorder.add_argument("--zenoh-config", type=Path, required=True)
    recorder.add_argument("--run", required=True)
    recorder.add_argument("--out", type=Path, required=True)
    for role in ("latency-actor", "latency-learner"):
        sub = commands.add_parser(role, help=f"(on a host) the {role.split('-')[1]} side of the latency measurement")
        sub.add_argument("--env", required=True)
        sub.add_argument("--run", required=True)
        sub.add_argument("--folder", type=Path, required=True)
        sub.add_argument("--zenoh-config", type=Path)
        sub.add_argument("--connect")
        sub.add_argument("--port", type=int)
        if role == "latency-actor":
            sub.add_argument("--index", type=int, required=True)
        else:
            sub.add_argument("--actors", type=int, required=True)
            sub.add_argument("--broadcasts", type=int, required=True)
            sub.add_argument("--interval", type=float, required=True)
    args = parser.parse_args(argv)
    if args.command == "record":
        record(args.zenoh_config, args.run, args.out)
    elif args.command == "latency-actor":
        latency_actor(
            args.env, session_for(args.zenoh_config, args.port, args.connect), args.run, args.index, args.folder
        )
    elif args.command == "latency-learner":
        latency_learner(
            args.env,
            session_for(args.zenoh_config, args.port, args.connect),
            args.run,
            args.actors,
            args.broadcasts,
            args.interval,
            args.folder,
        )
    else:
        benchmark(args)


if __name__ == "__main__":
    main()
