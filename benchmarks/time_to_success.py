"""Wall time and env steps to a target test success, serial and/or distributed, one run each on the same seed.

The runs use the same resolved config (same seed, same samples-per-insert ratio, same epochs), built as `dcrl
train` builds it: the defaults, `--preset`, the settings file `--config` (a partial config.json, TOML or JSON), then
the flags here; each stops at the first epoch whose test success reaches `--target` or at `--steps`. The
distributed run is the embedded `dcrl train` (curriculum, learner and the actors as processes over loopback Zenoh).
Run it with nothing else on the machine when its minutes are the point.

    python benchmarks/time_to_success.py --env FetchPush-v4 --target 0.9 --steps 300000
    python benchmarks/time_to_success.py --env FetchPush-v4 --preset paper --config benchmarks/configs/target1.toml \\
        --modes distributed --n-actors 1 --torch-threads 1 --steps 1000000 --eval-every 20000 --eval-episodes 40
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from common import add_schedule_arguments, env_parser, schedule_settings

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import run_local
from dcrl.app.serial import SerialTrainer
from dcrl.core.runs import RunFolder, read_metrics


def first_reaching(rows: list[dict[str, float]], target: float) -> dict[str, float] | None:
    return next((row for row in rows if row["test_success"] >= target), None)


def main() -> None:
    parser = env_parser(__doc__)
    parser.add_argument("--strategy", default="her")
    parser.add_argument("--preset", default=None, help="a preset of dcrl/presets (default: dcrl train's)")
    parser.add_argument("--config", type=Path, default=None, help="a settings file, as dcrl train --config")
    parser.add_argument("--modes", nargs="+", choices=("serial", "distributed"), default=["serial", "distributed"])
    parser.add_argument("--n-actors", type=int, default=None)
    parser.add_argument("--torch-threads", type=int, default=None)
    parser.add_argument("--target", type=float, default=0.9)
    add_schedule_arguments(parser, steps=300_000, eval_every=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/time_to_success"))
    args = parser.parse_args()
    settings = {
        "env_id": args.env,
        "seed": args.seed,
        "torch_threads": args.torch_threads,
        "actor": {"n_actors": args.n_actors},
        "curriculum": {"strategy": args.strategy},
        "schedule": {**schedule_settings(args), "stop_at_test_success": args.target},
    }
    config = build_config(args.config, settings, preset=args.preset, actors_share_machine="serial" not in args.modes)
    name = args.env.replace("/", "_")
    print(f"load at the start {os.getloadavg()}", flush=True)
    folders = {}
    for mode in args.modes:
        folder = args.out / f"{name}-{args.strategy}-{mode}"
        folders[mode] = folder
        started = time.perf_counter()
        if mode == "serial":
            run = RunFolder(folder, config, overwrite=True)
            trainer = SerialTrainer(config, run)
            trainer.run()
            trainer.close()
            run.close()
        else:
            run_local(config, folder, overwrite=True)
        print(f"({mode} run took {time.perf_counter() - started:.1f} s in all)", flush=True)

    print(f"{args.env}, {args.strategy}, preset {config.preset}, seed {args.seed}, target test success {args.target} "
          f"({args.eval_episodes} test episodes every {args.eval_every:,d} env steps)")  # fmt: skip
    print(f"{'mode':<12} {'env steps':>10} {'wall s':>8} {'wall min':>8}")
    for mode, folder in folders.items():
        reached = first_reaching(read_metrics(folder), args.target)
        if reached is None:
            print(f"{mode:<12} {'not within':>10} {args.steps:,d} env steps")
        else:
            seconds = reached["wall_seconds"]
            print(f"{mode:<12} {int(reached['env_steps']):>10,d} {seconds:>8.1f} {seconds / 60:>8.1f}")
    print(f"load at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()
