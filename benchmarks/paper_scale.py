"""Long learning runs under a preset, resumable: test success against env steps and wall time, per strategy and seed.

Each (strategy, seed) is one `dcrl train --serial` process with its own run folder under `--out`. A folder that
already holds a checkpoint is resumed (`--resume`) instead of started again, so the same command, repeated, takes
every run further: runs that stopped at the `--minutes` deadline (SIGTERM: each writes a checkpoint after its current
round) continue where they stopped. At the end it prints, for every run, the env steps and wall time at which test
success first reached each `--targets` value, and the curves' table.

    python benchmarks/paper_scale.py --env FetchPush-v4 --strategies her dcrl --seeds 0 --minutes 100 \\
        --out /work/runs/paper-push
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from dcrl.runs import read_metrics


def command_for(folder: Path, env: str, strategy: str, seed: int, args: argparse.Namespace) -> list[str]:
    dcrl = [sys.executable, "-m", "dcrl", "train", "--serial"]
    if (folder / "checkpoints" / "resume.pt").is_file():
        return [*dcrl, "--resume", str(folder), "--steps", str(args.steps)]
    settings = folder.parent / f"{folder.name}.toml"
    settings.write_text(f"torch_threads = {args.threads}\n")
    return [
        *dcrl,
        *("--preset", args.preset, "--config", str(settings), "--env", env, "--strategy", strategy),
        *("--seed", str(seed), "--steps", str(args.steps), "--run-dir", str(folder)),
        *("--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes)),
    ]


def first_reaching(rows: list[dict[str, float]], target: float) -> dict[str, float] | None:
    return next((row for row in rows if row["test_success"] >= target), None)


def summarize(folders: dict[str, Path], targets: list[float]) -> None:
    header = f"{'run':<24} {'env steps':>10} {'wall min':>8} {'s/1k steps':>10} {'last':>5}  "
    print(header + "  ".join(f"to {t:.2f}" for t in targets))
    for name, folder in folders.items():
        if not (folder / "metrics.csv").is_file():
            print(f"{name:<24} (no metrics yet)")
            continue
        rows = read_metrics(folder)
        if not rows:
            print(f"{name:<24} (no epoch finished yet)")
            continue
        last = rows[-1]
        reached = []
        for target in targets:
            row = first_reaching(rows, target)
            reached.append(f"{int(row['env_steps']):,d} steps / {row['wall_seconds'] / 60:.1f} min" if row else "-")
        minutes = last["wall_seconds"] / 60
        per_thousand = 1000 * last["wall_seconds"] / last["env_steps"]
        cells = f"{int(last['env_steps']):>10,d} {minutes:>8.1f} {per_thousand:>10.2f} {last['test_success']:>5.2f}  "
        print(f"{name:<24} {cells}" + "  ".join(reached))
    print()
    steps = sorted(
        {int(row["env_steps"]) for f in folders.values() if (f / "metrics.csv").is_file() for row in read_metrics(f)}
    )
    print(f"{'env steps':>10}  " + "  ".join(f"{name:>16}" for name in folders))
    for step in steps:
        cells = []
        for folder in folders.values():
            rows = (
                [r for r in read_metrics(folder) if int(r["env_steps"]) == step]
                if (folder / "metrics.csv").is_file()
                else []
            )
            cells.append(f"{rows[0]['test_success']:.2f}" if rows else "")
        print(f"{step:>10,d}  " + "  ".join(f"{cell:>16}" for cell in cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--strategies", nargs="+", default=["her", "dcrl"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--minutes", type=float, default=60.0, help="Wall-time limit of this invocation.")
    parser.add_argument("--eval-every", type=int, default=20_000)
    parser.add_argument("--eval-episodes", type=int, default=40)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (of a new run).")
    parser.add_argument("--targets", nargs="+", type=float, default=[0.5, 0.9])
    parser.add_argument("--summary-only", action="store_true", help="Print the table of what the folders hold.")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/paper_scale"))
    args = parser.parse_args()

    tag = args.env.replace("/", "_")
    folders = {f"{s}/s{seed}": args.out / f"{tag}-{s}-s{seed}" for s in args.strategies for seed in args.seeds}
    if not args.summary_only:
        args.out.mkdir(parents=True, exist_ok=True)
        processes = {}
        for name, folder in folders.items():
            strategy, seed = name.split("/s")
            command = command_for(folder, args.env, strategy, int(seed), args)
            print(" ".join(command), flush=True)
            log = (args.out / f"{folder.name}.log").open("a")
            processes[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + args.minutes * 60
        # SIGTERM to this driver (a `kill`, a job scheduler) stops the runs as the deadline does, with their
        # checkpoints; without the handler Python would exit at once and leave the runs going on their own.
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))
        try:
            while any(p.poll() is None for p in processes.values()) and time.monotonic() < deadline:
                time.sleep(2.0)
        finally:
            for process in processes.values():
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)  # each stops after its round with a checkpoint
            for process in processes.values():
                process.wait()
        print(f"load average at the end: {os.getloadavg()}")
    summarize(folders, args.targets)


if __name__ == "__main__":
    main()
