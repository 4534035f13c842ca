"""What runs on the hosts of benchmarks/network_hosts.py, each a command of its command line: the recorder of the
run's status and metrics messages (`record`, on the monitor host) and the two sides of the broadcast latency
measurement (`latency-actor` on each actor host, `latency-learner` on the learner host).
"""

from __future__ import annotations

import json
import queue
import signal
import time
from pathlib import Path
from typing import Any

from network_deployment import run_config, wait_for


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
                fields = {"service": status.service, "instance": status.instance, "counters": status.counters}
            else:
                metrics = decode_metrics(payload)
                fields = {"service": metrics.service, "env_steps": metrics.env_steps, "values": metrics.values}
            file.write(json.dumps({"kind": kind, "heard": heard, **fields}) + "\n")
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
