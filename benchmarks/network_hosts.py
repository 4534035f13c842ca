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
The deployment is benchmarks/network_deployment.py's (tests/test_netns.py's too), what runs on the hosts
benchmarks/network_roles.py.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from network_deployment import (
    ACTOR_HOSTS,
    HOSTS,
    PROXY_PORT,
    REPOSITORY,
    RUN,
    Deployment,
    Owner,
    Records,
    free_loopback_port,
    netns_hosts,
    run_config,
    wait_for,
)
from network_roles import latency_actor, latency_learner, record, session_for

# --- the measurements -------------------------------------------------------------------------------------------------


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
    from pipeline_throughput import unlimited_settings

    return run_config(unlimited_settings(env, len(ACTOR_HOSTS)), actors_share_machine=True)


def measure_loopback(args: argparse.Namespace, owner: Owner, folder: Path) -> Measured:
    """The embedded run (dcrl train's peers on loopback) and the latency processes as loopback peers."""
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
    actor_connect = deployment.endpoint(PROXY_PORT) if proxy is not None else None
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
