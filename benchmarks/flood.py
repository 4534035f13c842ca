"""A rogue publisher floods the learner with valid episodes: memory stays flat, the real actors keep their share.

Starts `dcrl train`'s services (curriculum, learner, 2 actors) on FetchReach and measures, in a baseline window,
the learner's rate of inserted episodes. Then a rogue session publishes valid episodes at `--factor` times that
rate for `--seconds`, on the key of an actor id nobody uses (`--target fake`) or on a real actor's key
(`--target real`). It reports, for the baseline, the flood and the time after it: the real actors' episodes per
second (from their status), the learner's samples per insert (the ratio must hold), the learner's resident memory,
episodes the learner counted as lost and those the actors wrote off (both 0 means every real episode was inserted),
and the episodes that overflowed. Only authentication keeps a rogue's valid episodes out of the replay (see
docs/security.md); what flow control promises is that one publisher cannot crowd out the others, exhaust memory or
stall the run.

    python benchmarks/flood.py --target fake --factor 10 --seconds 60
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from common import StatusBoard, resting_episode

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import LocalRun
from dcrl.core.envs import TASKS
from dcrl.protocol import Keys, encode_episode
from dcrl.protocol.session import SessionConfig, open_session

ROGUE_ID = 987_654


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def rogue_episode(env_id: str, actor_id: int, sequence: int) -> bytes:
    goal = np.array([1.3, 0.75, 0.5], np.float32)
    return encode_episode(resting_episode(TASKS[env_id], goal, policy_version=0, actor_id=actor_id, sequence=sequence))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchReach-v4")
    parser.add_argument("--target", choices=("fake", "real"), default="fake")
    parser.add_argument("--factor", type=float, default=10.0, help="The rogue's rate over the learner's.")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/flood"))
    args = parser.parse_args()
    schedule = {"total_env_steps": 10_000_000, "eval_every_env_steps": 5000, "eval_episodes": 5}
    config = build_config(None, {"env_id": args.env, "schedule": schedule}, preset="single-worker")
    local = LocalRun(config, args.out / f"run-{args.target}", log_level="error")
    local.start()
    keys = Keys(local.run)
    board = StatusBoard()

    def snapshot() -> dict[str, float]:
        statuses = board.copy()
        actors = [c for (name, _), c in statuses.items() if name == "actor"]
        learner = next((c for (name, _), c in statuses.items() if name == "learner"), {})
        return {
            "time": time.monotonic(),
            "actor_episodes": sum(c.get("episodes", 0.0) for c in actors),
            "actor_written_off": sum(c.get("episodes_written_off", 0.0) for c in actors),
            "learner_episodes": learner.get("episodes", 0.0),
            "learner_lost": learner.get("episodes_lost", 0.0),
            "overflowed": learner.get("overflowed", 0.0),
            "samples_per_insert": learner.get("samples_per_insert", 0.0),
            "rss_mib": rss_mib(local.pids()["learner"]),
        }

    def wait(seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            local.supervisor.poll()
            time.sleep(0.2)

    phases: dict[str, dict[str, float]] = {}
    try:
        with open_session(SessionConfig(loopback_port=local.port)) as session:
            subscriber = session.declare_subscriber(keys.all_status, board.on_status)
            while snapshot()["learner_episodes"] < 40:
                wait(1.0)
            start = snapshot()
            wait(args.seconds / 2)
            base = snapshot()
            learner_rate = (base["learner_episodes"] - start["learner_episodes"]) / (base["time"] - start["time"])
            rate = max(args.factor * learner_rate, 1.0)
            rogue_id = ROGUE_ID if args.target == "fake" else 0
            publisher = session.declare_publisher(keys.episodes(rogue_id))
            payloads = [rogue_episode(args.env, rogue_id, sequence) for sequence in range(1, 1001)]
            target = keys.episodes(rogue_id)
            print(f"baseline: learner {learner_rate:.1f} episodes/s; flooding {target} at {rate:.0f}/s", flush=True)
            sent, began = 0, time.monotonic()
            next_report = began + 5.0
            while time.monotonic() - began < args.seconds:
                due = int((time.monotonic() - began) * rate)
                while sent < due:
                    publisher.put(payloads[sent % len(payloads)] if args.target == "fake" else payloads[0])
                    sent += 1
                local.supervisor.poll()
                if time.monotonic() >= next_report:
                    next_report += 5.0
                    now = snapshot()
                    print(f"  flood {time.monotonic() - began:4.0f} s: sent {sent}, learner RSS {now['rss_mib']:.0f} "
                          f"MiB, samples/insert {now['samples_per_insert']:.1f}")  # fmt: skip
                time.sleep(0.005)
            flood = snapshot()
            wait(args.seconds)  # what the flood left queued drains at the learner's pace
            after = snapshot()
            subscriber.undeclare()
    finally:
        local.stop()

    def per_second(a: dict[str, float], b: dict[str, float], name: str) -> float:
        return (b[name] - a[name]) / (b["time"] - a["time"])

    phases = {"baseline": base, "flood": flood, "after": after}
    print(f"\nrogue sent {sent} valid episodes in {args.seconds:.0f} s ({sent / args.seconds:.0f}/s) on the "
          f"{args.target} actor key")  # fmt: skip
    print(f"{'window':<9} {'real actors ep/s':>16} {'learner ep/s':>12} {'samples/insert':>14} {'RSS MiB':>8} "
          f"{'lost':>5} {'written off':>11} {'overflowed':>10}")  # fmt: skip
    for name, (a, b) in {"baseline": (start, base), "flood": (base, flood), "after": (flood, after)}.items():
        print(f"{name:<9} {per_second(a, b, 'actor_episodes'):>16.1f} {per_second(a, b, 'learner_episodes'):>12.1f} "
              f"{b['samples_per_insert']:>14.2f} {b['rss_mib']:>8.0f} {b['learner_lost']:>5.0f} "
              f"{b['actor_written_off']:>11.0f} {b['overflowed']:>10.0f}")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"flood-{args.target}.json").write_text(json.dumps({"sent": sent, **phases}, indent=2) + "\n")


if __name__ == "__main__":
    main()
