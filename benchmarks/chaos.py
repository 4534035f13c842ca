"""Chaos around a real embedded run: SIGKILL each kind of service again and again, and measure the recovery.

Starts `dcrl train`'s services (curriculum, learner, actor group with its rollout processes) under the launcher's
supervisor, as `dcrl train` does, and watches their status messages. Then, `--kills` times for each kind (learner,
curriculum, one rollout process), in random order at random moments, it SIGKILLs one and measures:
- recovered: the kind reported again (a new learner instance training on, the curriculum's status back, a new
  rollout process publishing episodes) within `--recover-timeout` seconds;
- time to recover: from the kill to that first report;
- env steps lost (learner kills): the env steps the learner had inserted before the kill minus those it resumed at
  (it resumes from its checkpoint of the last epoch, or of its start).
At the end the run gets its remaining budget and must finish by itself; the report says whether it did and the
test success of its epochs after the chaos, so the learning curve is seen to continue.

    python benchmarks/chaos.py --env FetchReach-v4 --kills 10 --out benchmarks/results/chaos
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import LocalRun
from dcrl.core.runs import read_metrics
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig
from dcrl.services.runtime import Inbox, ServiceRuntime

KINDS = ("learner", "curriculum", "actor")


def command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def descendants(pid: int) -> list[int]:
    table: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            table[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        kids = [child for child, ppid in table.items() if ppid == parent]
        found += kids
        frontier += kids
    return found


@dataclass
class Watch:
    """The newest status of every service instance, as the launcher's progress sees them."""

    latest: dict[tuple[str, str], Status] = field(default_factory=dict)
    first_seen: dict[tuple[str, str], float] = field(default_factory=dict)

    def add(self, status: Status) -> None:
        key = (status.service, status.instance)
        self.latest[key] = status
        self.first_seen.setdefault(key, time.monotonic())

    def learner(self) -> Status | None:
        learners = [s for (name, _), s in self.latest.items() if name == "learner"]
        return max(learners, key=lambda s: s.wall_time) if learners else None


@dataclass
class Kill:
    kind: str
    at: float
    wall: float
    steps_before: float
    learner_instance: str = ""
    recovered_after: float | None = None
    steps_lost: float | None = None


def victim(local: LocalRun, kind: str) -> int | None:
    pids = local.pids()
    if kind == "actor":
        rollouts = [p for p in descendants(pids["actors"]) if "spawn_main" in command_line(p)]
        return random.choice(rollouts) if rollouts else None
    return pids.get(kind)


def recovered(kill: Kill, watch: Watch) -> bool:
    """Whether the killed kind reports again, as a new process, since the kill."""
    if kill.kind == "learner":
        status = watch.learner()
        if status is None or status.instance == kill.learner_instance or status.wall_time < kill.wall:
            return False
        if kill.steps_lost is None:
            kill.steps_lost = max(kill.steps_before - status.counters.get("env_steps", 0.0), 0.0)
        return True
    if kill.kind == "curriculum":
        # The same instance name comes back: a status sent after the kill can only come from the new process.
        return any(s.wall_time > kill.wall for (name, _), s in watch.latest.items() if name == "curriculum")
    # A restarted rollout process takes a new random actor id: a new instance that has played an episode.
    return any(
        name == "actor" and watch.first_seen[(name, instance)] > kill.at and s.counters.get("episodes", 0.0) > 0
        for (name, instance), s in watch.latest.items()
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchReach-v4")
    parser.add_argument("--kills", type=int, default=10, help="SIGKILLs of each kind of service.")
    parser.add_argument(
        "--steps", type=int, default=30_000, help="Budget of the run: enough to outlast the chaos, not much more."
    )
    parser.add_argument("--recover-timeout", type=float, default=90.0)
    parser.add_argument("--seed", type=int, default=0, help="Seeds the order and moments of the kills.")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/chaos"))
    args = parser.parse_args()
    random.seed(args.seed)

    schedule = {"total_env_steps": args.steps, "eval_every_env_steps": 1000, "eval_episodes": 10}
    config = build_config(None, {"env_id": args.env, "schedule": schedule}, preset="single-worker")
    folder = args.out / "run"
    if folder.exists():
        import shutil

        shutil.rmtree(folder)
    local = LocalRun(config, folder, log_level="warning")
    local.start()
    kills: list[Kill] = []
    plan = [kind for kind in KINDS for _ in range(args.kills)]
    random.shuffle(plan)
    watch = Watch()
    finished = False
    chaos_ended_at = 0.0
    started = time.monotonic()
    try:
        with ServiceRuntime("launcher", "chaos", Keys(local.run), SessionConfig(loopback_port=local.port)) as runtime:
            statuses = Inbox("chaos status", 4096)
            runtime.subscribe(runtime.keys.all_status, statuses.callback)

            def pump(seconds: float) -> None:
                deadline = time.monotonic() + seconds
                while time.monotonic() < deadline:
                    message = statuses.get(timeout=0.1)
                    while message is not None:
                        watch.add(decode_status(message.payload))
                        message = statuses.get_nowait()
                    for event in local.supervisor.poll():
                        print(f"  [{time.monotonic() - started:6.1f} s] {event.child} {event.what}: {event.detail}")

            def learner_steps() -> float:
                status = watch.learner()
                return status.counters.get("env_steps", 0.0) if status is not None else 0.0

            while learner_steps() < 1000 and time.monotonic() - started < 300:  # the first epoch, then chaos
                pump(0.5)
            for number, kind in enumerate(plan, 1):
                pump(random.uniform(2.0, 8.0))
                pid = victim(local, kind)
                learner = watch.learner()
                if pid is None or learner is None:
                    print(f"kill {number}: no {kind} process to kill", flush=True)
                    continue
                kill = Kill(kind, time.monotonic(), time.time(), learner.counters.get("env_steps", 0.0))
                kill.learner_instance = learner.instance
                os.kill(pid, signal.SIGKILL)
                kills.append(kill)
                while kill.recovered_after is None and time.monotonic() - kill.at < args.recover_timeout:
                    pump(0.2)
                    if recovered(kill, watch):
                        kill.recovered_after = time.monotonic() - kill.at
                lost = f", {kill.steps_lost:.0f} env steps lost" if kill.steps_lost is not None else ""
                result = f"recovered in {kill.recovered_after:.1f} s" if kill.recovered_after else "NOT recovered"
                where = f"at {kill.steps_before:>7.0f} env steps"
                print(f"kill {number:>2}: {kind:<10} {where}: {result}{lost}", flush=True)
            chaos_ended_at = max((k.steps_before for k in kills), default=0.0)
            print("chaos over: the run goes on to its budget by itself", flush=True)
            while not local.supervisor.finished("learner") and not local.supervisor.failed:
                pump(1.0)
            finished = local.supervisor.finished("learner")
    except KeyboardInterrupt:
        print("interrupted: reporting what was measured", flush=True)
    finally:
        local.stop()
        report(kills, finished, chaos_ended_at, folder, args.out, time.monotonic() - started)


def report(kills: list[Kill], finished: bool, chaos_ended_at: float, folder: Path, out: Path, seconds: float) -> None:
    print(f"\n{'service':<11} {'kills':>5} {'recovered':>9} {'median s':>8} {'max s':>6} {'env steps lost':>22}")
    summary = {}
    for kind in KINDS:
        mine = [k for k in kills if k.kind == kind]
        times = [k.recovered_after for k in mine if k.recovered_after is not None]
        lost = [k.steps_lost for k in mine if k.steps_lost is not None]
        lost_text = f"median {statistics.median(lost):.0f}, max {max(lost):.0f}" if lost else "-"
        median = f"{statistics.median(times):.1f}" if times else "-"
        longest = f"{max(times):.1f}" if times else "-"
        print(f"{kind:<11} {len(mine):>5} {len(times):>9} {median:>8} {longest:>6} {lost_text:>22}")
        summary[kind] = {"kills": len(mine), "recovered": len(times), "seconds": times, "env_steps_lost": lost}
    rows = read_metrics(folder) if (folder / "metrics.csv").is_file() else []
    after = [row for row in rows if row["env_steps"] > chaos_ended_at]
    steps = [int(row["env_steps"]) for row in rows]
    ending = "finished by itself" if finished else "did NOT finish"
    print(f"\nthe run {ending} at {steps[-1] if steps else 0} env steps after {seconds / 60:.1f} min; "
          f"env steps of the epochs in order: {steps == sorted(steps)}")  # fmt: skip
    if after:
        print("test success of the epochs after the chaos: " + " ".join(f"{r['test_success']:.2f}" for r in after))
    out.mkdir(parents=True, exist_ok=True)
    summary["finished"] = finished  # type: ignore[assignment]
    summary["test_success_after"] = [r["test_success"] for r in after]  # type: ignore[assignment]
    (out / "chaos.json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
