"""Malformed messages on every key of a running embedded run: no service crashes, every message is accounted for.

Starts `dcrl train`'s services (curriculum, learner, 2 actors) on FetchReach, lets them train, then a rogue session
publishes `--per-key` malformed messages on each data key the services subscribe to (random bytes, truncated valid
messages, wrong schema version or kind, unknown fields, hostile array shapes such as [0, 2**63], NaN, out-of-range
values), cycling through a pool. For each receiving service it reads the counters of its status before and after:
`rejected` (failed decoding), `superseded` (a latest-value key's message replaced before it was read, so never
decoded) and `overflowed` (a bounded queue was full). Every malformed message reaches each subscriber once, so

    rejected + superseded + overflowed  (deltas)  =  messages x subscribers  (+ normal traffic superseded)

where the last term is measured in a control window of the same length before the fuzz. It also reports crashes
(supervisor restarts: must be 0) and that training went on (the learner's env steps after the fuzz).

    python benchmarks/fuzz.py --per-key 10000
"""

from __future__ import annotations

import argparse
import json
import random
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from common import StatusBoard, resting_episode

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import LocalRun
from dcrl.core.data import CurriculumState, DensityGoals, NormalizerStats, PolicySnapshot, TestResult
from dcrl.core.envs import TASKS
from dcrl.protocol import (
    Credits,
    Keys,
    Stop,
    encode_credits,
    encode_curriculum,
    encode_episode,
    encode_policy,
    encode_stop,
    encode_test_result,
)
from dcrl.protocol.session import SessionConfig, open_session

COUNTED = ("rejected", "superseded", "overflowed")


def valid_payloads(env_id: str) -> dict[str, bytes]:
    """One valid message per kind, for the mutations to start from."""
    task = TASKS[env_id]
    stats = NormalizerStats(np.zeros(task.observation_dim, np.float32), np.ones(task.observation_dim, np.float32))
    goal_stats = NormalizerStats(np.zeros(task.goal_dim, np.float32), np.ones(task.goal_dim, np.float32))
    goal = np.array([1.3, 0.7, 0.5], np.float32)
    episode = resting_episode(task, goal, policy_version=1, actor_id=0, sequence=1)
    weights = {"net.0.weight": np.zeros((4, 4), np.float32)}
    return {
        "episode": encode_episode(episode),
        "policy": encode_policy(PolicySnapshot(1, weights, stats, goal_stats)),
        "curriculum": encode_curriculum(CurriculumState(1, 0.5, 0.1, DensityGoals(goal[None], goal[None]))),
        "test_result": encode_test_result(TestResult(100, 0.5, 10, 1)),
        "credits": encode_credits(Credits(1, {0: 1}, {})),
        "stop": encode_stop(Stop("forged")),
    }


def malformed_pool(valid: bytes, rng: random.Random, size: int = 64) -> list[bytes]:
    """Malformed variants of one valid message: every one must be refused by its decoder."""
    message = msgpack.unpackb(valid)
    pool: list[bytes] = []

    def changed(**fields: object) -> bytes:
        return msgpack.packb({**message, **fields}, use_bin_type=True)

    pool += [changed(schema_version=1), changed(schema_version="2"), changed(kind="nonsense"), changed(extra=1)]
    pool += [msgpack.packb({k: v for k, v in message.items() if k != "kind"}, use_bin_type=True)]
    arrays = [k for k, v in message.items() if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}]
    for name in arrays:
        for shape in ([0, 2**63], [0, 2**64 - 1], [2**64 - 1, 0], [0, 2**40, 2**40], [3], []):
            pool.append(changed(**{name: {"dtype": "<f4", "shape": shape, "data": b""}}))
        nan = np.full(len(message[name]["data"]) // 4, np.nan, "<f4").tobytes()
        pool.append(changed(**{name: {**message[name], "data": nan}}))
        pool.append(changed(**{name: {**message[name], "dtype": "<f8"}}))
    for name, value in message.items():
        if isinstance(value, int | float) and not isinstance(value, bool) and name != "schema_version":
            pool += [changed(**{name: -5}), changed(**{name: float("nan")}), changed(**{name: "x"})]
    while len(pool) < size:
        cut = rng.randrange(1, len(valid))
        pool.append(valid[:cut] if rng.random() < 0.5 else bytes(rng.randrange(256) for _ in range(cut % 200 + 1)))
    return pool


def counters(statuses: dict[tuple[str, str], dict[str, float]], service: str) -> dict[str, float]:
    mine = [c for (name, _), c in statuses.items() if name == service]
    return {name: sum(c.get(name, 0.0) for c in mine) for name in (*COUNTED, "env_steps")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchReach-v4")
    parser.add_argument("--per-key", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/fuzz"))
    args = parser.parse_args()
    rng = random.Random(args.seed)
    schedule = {"total_env_steps": 10_000_000, "eval_every_env_steps": 2000, "eval_episodes": 5}
    config = build_config(None, {"env_id": args.env, "schedule": schedule}, preset="single-worker")
    local = LocalRun(config, args.out / "run", log_level="error")
    local.start()
    keys = Keys(local.run)
    valid = valid_payloads(args.env)
    # key -> (kind of message, services that subscribe to it, how many instances of each)
    targets = {
        keys.episodes(0): ("episode", {"learner": 1, "curriculum": 1}),
        keys.episodes(987_654): ("episode", {"learner": 1, "curriculum": 1}),
        keys.policy: ("policy", {"actor": 2}),
        keys.curriculum: ("curriculum", {"actor": 2, "learner": 1}),
        keys.test_results: ("test_result", {"curriculum": 1}),
        keys.credits: ("credits", {"actor": 2}),
        keys.stop: ("stop", {"actor": 2, "learner": 1, "curriculum": 1}),
    }
    board = StatusBoard()

    def totals(service: str) -> dict[str, float]:
        return counters(board.copy(), service)

    results: dict[str, object] = {}
    try:
        with open_session(SessionConfig(loopback_port=local.port)) as session:
            subscriber = session.declare_subscriber(keys.all_status, board.on_status)

            def settle(seconds: float) -> dict[str, dict[str, float]]:
                deadline = time.monotonic() + seconds
                while time.monotonic() < deadline:
                    for event in local.supervisor.poll():
                        print(f"  {event.child} {event.what}: {event.detail}", flush=True)
                    time.sleep(0.2)
                return {service: totals(service) for service in ("learner", "curriculum", "actor")}

            while totals("learner")["env_steps"] < 2000:
                settle(1.0)
            before_control = settle(3.0)
            publishers = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                          for key in targets}  # fmt: skip
            started = time.monotonic()
            expected = {"learner": 0, "curriculum": 0, "actor": 0}
            for key, (kind, receivers) in targets.items():
                pool = malformed_pool(valid[kind], rng)
                for index in range(args.per_key):
                    publishers[key].put(pool[index % len(pool)])
                for service, instances in receivers.items():
                    expected[service] += args.per_key * instances
            fuzz_seconds = time.monotonic() - started
            after = settle(10.0)  # the services' next status reports count what arrived
            # The control window: normal traffic supersedes too; measured before the fuzz for as long as it lasted.
            control_start = settle(0.0)
            control_end = settle(fuzz_seconds + 10.0)
            subscriber.undeclare()
        steps_after = totals("learner")["env_steps"]
    finally:
        local.stop()
    print(f"sent {args.per_key} malformed messages on each of {len(targets)} keys in {fuzz_seconds:.1f} s")
    print(f"{'service':<11} {'expected':>9} {'rejected':>9} {'superseded':>10} {'overflowed':>10} {'normal':>7}")
    for service, want in expected.items():
        delta = {name: after[service][name] - before_control[service][name] for name in COUNTED}
        normal = control_end[service]["superseded"] - control_start[service]["superseded"]
        print(f"{service:<11} {want:>9} {delta['rejected']:>9.0f} {delta['superseded']:>10.0f} "
              f"{delta['overflowed']:>10.0f} {normal:>7.0f}")  # fmt: skip
        results[service] = {"expected": want, **delta, "normal_superseded": normal}
    restarts = local.supervisor.restarts
    print(f"crashes (supervisor restarts): {restarts}; learner env steps {before_control['learner']['env_steps']:.0f}"
          f" before the fuzz, {steps_after:.0f} at the end")  # fmt: skip
    results["restarts"] = restarts
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fuzz.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
