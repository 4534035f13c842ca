"""Resident memory of every service over a long embedded run, once the replay buffer is full.

Starts `dcrl train`'s processes (curriculum, learner, actor group and its actors) with a replay buffer small enough
to fill early, samples each process's VmRSS from /proc every `--interval` seconds, and reports for each process its
RSS when the buffer first filled, at the end, the largest, and the change from full to end (aim: within 10%).
Linux only (/proc).

    python benchmarks/memory_soak.py --minutes 30 --capacity 20000
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import LocalRun
from dcrl.protocol import Keys, decode_status
from dcrl.protocol.session import SessionConfig
from dcrl.services.runtime import Inbox, ServiceRuntime


def children_of(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            child = int(stat.parent.name)
            found.append(child)
            found.extend(children_of(child))
    return found


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--capacity", type=int, default=20_000, help="Replay transitions: small, to fill early.")
    parser.add_argument("--interval", type=float, default=15.0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/memory_soak"))
    args = parser.parse_args()

    config = build_config(
        None,
        {
            "env_id": args.env,
            "replay": {"capacity": args.capacity},
            "schedule": {"total_env_steps": 100_000_000, "eval_every_env_steps": 5000, "eval_episodes": 10},
        },
    )
    local = LocalRun(config, args.out / "run")
    local.start()
    samples: list[dict[str, float]] = []
    full_at: float | None = None
    started = time.monotonic()
    try:
        with ServiceRuntime("launcher", "soak", Keys(local.run), SessionConfig(loopback_port=local.port)) as runtime:
            statuses = Inbox("soak status", 1024)
            runtime.subscribe(runtime.keys.all_status, statuses.callback)
            env_steps = 0.0
            next_sample = time.monotonic()
            while time.monotonic() - started < args.minutes * 60 and not local.supervisor.all_exited:
                local.supervisor.poll()  # restarts a crashed service, as the launcher does
                message = statuses.get(timeout=0.5)
                while message is not None:
                    status = decode_status(message.payload)
                    if status.service == "learner":
                        env_steps = status.counters.get("env_steps", 0.0)
                    message = statuses.get_nowait()
                if full_at is None and env_steps >= args.capacity:
                    full_at = time.monotonic() - started
                if time.monotonic() >= next_sample:
                    next_sample += args.interval
                    row = {"seconds": round(time.monotonic() - started, 1), "env_steps": env_steps}
                    for name, pid in local.pids().items():
                        row[name] = rss_mib(pid) or 0.0
                        for index, child in enumerate(children_of(pid)):
                            row[f"{name}.{index}"] = rss_mib(child) or 0.0
                    samples.append(row)
                    print(" ".join(f"{k}={v:.0f}" for k, v in row.items()), flush=True)
            runtime.publish_stop("soak finished")
    finally:
        local.stop()
    report(samples, full_at, args.out)


def report(samples: list[dict[str, float]], full_at: float | None, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    names = sorted({key for row in samples for key in row} - {"seconds", "env_steps"})
    with (out / "rss.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["seconds", "env_steps", *names])
        writer.writeheader()
        writer.writerows(samples)
    if full_at is None:
        print("the replay buffer never filled: run longer or with a smaller --capacity")
        return
    after = [row for row in samples if row["seconds"] >= full_at]
    print(f"replay full after {full_at:.0f} s; {len(after)} samples after that, to {samples[-1]['seconds']:.0f} s")
    print(f"{'process':<14} {'RSS full MiB':>12} {'RSS end MiB':>12} {'max MiB':>9} {'change':>8}")
    for name in names:
        values = [row.get(name, 0.0) for row in after if row.get(name, 0.0) > 0]
        if len(values) < 2:
            continue
        change = (values[-1] - values[0]) / values[0]
        print(f"{name:<14} {values[0]:>12.0f} {values[-1]:>12.0f} {max(values):>9.0f} {change:>+8.1%}")


if __name__ == "__main__":
    main()
