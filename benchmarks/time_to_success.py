"""Wall time and env steps to a target test success, serial against distributed, one run each on the same seed.

Both runs use the same resolved config (same seed, same samples-per-insert ratio, same epochs); each stops at the
first epoch whose test success reaches `--target` or at `--steps`. The distributed run is the embedded default
(`dcrl train`: curriculum, learner and the actors as processes over loopback Zenoh).

    python benchmarks/time_to_success.py --env FetchPush-v4 --target 0.9 --steps 300000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from dcrl.cli import build_config
from dcrl.launch import run_local
from dcrl.runs import RunFolder, read_metrics
from dcrl.serial import SerialTrainer


def first_reaching(rows: list[dict[str, float]], target: float) -> dict[str, float] | None:
    return next((row for row in rows if row["test_success"] >= target), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--target", type=float, default=0.9)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/time_to_success"))
    args = parser.parse_args()
    config = build_config(
        None,
        {
            "env_id": args.env,
            "seed": args.seed,
            "schedule": {
                "total_env_steps": args.steps,
                "eval_every_env_steps": args.eval_every,
                "eval_episodes": args.eval_episodes,
                "stop_at_test_success": args.target,
            },
        },
    )
    name = args.env.replace("/", "_")
    serial_folder = args.out / f"{name}-serial"
    run = RunFolder(serial_folder, config)
    trainer = SerialTrainer(config, run)
    started = time.perf_counter()
    trainer.run()
    serial_seconds = time.perf_counter() - started
    trainer.close()
    run.close()

    distributed_folder = args.out / f"{name}-distributed"
    run_local(config, distributed_folder)

    print(f"{args.env}, seed {args.seed}, target test success {args.target} ({args.eval_episodes} test episodes)")
    print(f"{'mode':<12} {'env steps':>10} {'wall s':>8}")
    for mode, folder in (("serial", serial_folder), ("distributed", distributed_folder)):
        reached = first_reaching(read_metrics(folder), args.target)
        if reached is None:
            print(f"{mode:<12} {'not within':>10} {args.steps:,d} env steps")
        else:
            print(f"{mode:<12} {int(reached['env_steps']):>10,d} {reached['wall_seconds']:>8.1f}")
    print(f"(serial run took {serial_seconds:.1f} s in all)")


if __name__ == "__main__":
    main()
