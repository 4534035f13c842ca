"""Weight broadcast latency at the real policy size: publish on the learner side until every actor holds it.

A publisher process sends real `policy` messages (a 3 x 256 actor and its normalizer statistics, encoded exactly as
the learner does) with the learner's QoS; `--actors` subscriber processes each decode and validate the message and
build a `Policy` from it ("holding it"), then report the wall-clock time. One machine, one clock: latency of a
broadcast = the last actor's holding time - the publish time. Reports median, 95th percentile and maximum
(aim: under 50 ms on loopback). An actor adopts new weights between episodes, which this does not include.

    python benchmarks/weight_latency.py --actors 2 --broadcasts 50
"""

from __future__ import annotations

import multiprocessing
import queue
import statistics
import time

import msgpack
from common import env_parser

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import free_loopback_port
from dcrl.core.config import RunConfig
from dcrl.protocol import POLICY_QOS, Keys, declare_publisher, decode_policy, encode_policy
from dcrl.protocol.session import SessionConfig, open_session


def actor_side(config: RunConfig, port: int, index: int, ready: multiprocessing.Event) -> None:
    import torch

    from dcrl.core.agent.policy import Policy, weight_templates

    torch.set_num_threads(1)
    keys = Keys("latency")
    template, _ = weight_templates(config.task, config.ddpg, with_critic=False)
    inbox: queue.Queue[bytes] = queue.Queue()
    with open_session(SessionConfig(loopback_port=port)) as session:
        session.declare_subscriber(keys.policy, lambda sample: inbox.put(sample.payload.to_bytes()))
        acks = session.declare_publisher(f"{keys.root}/bench/ack/{index}")
        ready.set()
        while True:
            payload = inbox.get()
            snapshot = decode_policy(payload, config.task, template)
            Policy.from_snapshot(snapshot, config.task, config.ddpg)
            held = time.time()
            acks.put(msgpack.packb({"version": snapshot.version, "held": held}))
            if snapshot.version == 0:  # the publisher's last message
                return


def main() -> None:
    parser = env_parser(__doc__)
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--broadcasts", type=int, default=50)
    parser.add_argument("--interval", type=float, default=0.2)
    args = parser.parse_args()

    import torch

    from dcrl.core.envs import make_reward_function
    from dcrl.services.learner import Learner

    torch.set_num_threads(1)
    config = build_config(None, {"env_id": args.env})
    learner = Learner(config, make_reward_function(args.env))
    port = free_loopback_port()
    keys = Keys("latency")
    context = multiprocessing.get_context("spawn")
    readies = [context.Event() for _ in range(args.actors)]
    actors = [context.Process(target=actor_side, args=(config, port, i, readies[i])) for i in range(args.actors)]
    for process in actors:
        process.start()
    held: dict[int, list[float]] = {}
    acks: queue.Queue[bytes] = queue.Queue()
    with open_session(SessionConfig(loopback_port=port)) as session:
        session.declare_subscriber(f"{keys.root}/bench/ack/*", lambda sample: acks.put(sample.payload.to_bytes()))
        publisher = declare_publisher(session, keys.policy, POLICY_QOS)
        for ready in readies:
            ready.wait(timeout=60)
        time.sleep(2.0)  # let the mesh settle: every subscriber reachable
        published: dict[int, float] = {}
        size = 0
        for _ in range(args.broadcasts):
            snapshot = learner.snapshot()
            payload = encode_policy(snapshot)
            size = len(payload)
            published[snapshot.version] = time.time()
            publisher.put(payload)
            time.sleep(args.interval)
        last = learner.snapshot()
        publisher.put(encode_policy(type(last)(0, last.actor_weights, last.observation_stats, last.goal_stats)))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and sum(len(v) for v in held.values()) < args.broadcasts * args.actors:
            try:
                ack = msgpack.unpackb(acks.get(timeout=0.5))
            except queue.Empty:
                continue
            if ack["version"] in published:
                held.setdefault(ack["version"], []).append(ack["held"])
    for process in actors:
        process.join(timeout=10)
        if process.is_alive():
            process.terminate()
    complete = {v: times for v, times in held.items() if len(times) == args.actors}
    latencies = sorted((max(times) - published[v]) * 1000 for v, times in complete.items())
    print(f"{args.env}: policy message of {size / 1e6:.2f} MB, {args.actors} actors, {len(latencies)} broadcasts")
    print(f"received by every actor: {len(complete)} of {args.broadcasts}")
    if latencies:
        p95 = latencies[min(len(latencies) - 1, int(0.95 * len(latencies)))]
        print(f"latency to every actor holding it (ms): median {statistics.median(latencies):.1f}  p95 {p95:.1f}  "
              f"max {latencies[-1]:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
