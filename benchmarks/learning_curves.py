"""Learning curves in serial mode: test success against env steps, for several strategies and seeds.

Each (strategy, seed) is one `SerialTrainer` run in its own process; `--jobs` of them run at once. A run ends at
`--steps` env steps or after `--minutes` of wall time, whichever comes first, so the curves go "as far as the
machine allows". Each run writes its run folder (metrics.csv, TensorBoard events) under `--out`; the script then
prints one table of test success by env steps and writes `summary.csv` and `curves.png`.

    python benchmarks/learning_curves.py --env FetchPush-v4 --strategies her dcrl --seeds 0 1 --minutes 55
"""

from __future__ import annotations

import csv
import multiprocessing
import time
from pathlib import Path

from common import add_schedule_arguments, env_parser, schedule_settings

from dcrl.app.cli.config_flags import build_config
from dcrl.app.plots.curves import load_curves
from dcrl.app.plots.figure import plot_curves
from dcrl.core.config import RunConfig
from dcrl.core.runs import RunFolder, read_metrics


def run_one(config: RunConfig, folder: Path, minutes: float) -> None:
    # One process per run, so the runs share nothing but the CPUs.
    import torch

    from dcrl.app.serial import SerialTrainer

    torch.set_num_threads(1)
    deadline = time.monotonic() + minutes * 60
    run = RunFolder(folder, config)
    trainer = SerialTrainer(config, run)
    try:
        # Cut at the deadline between epochs: an epoch is never left half evaluated.
        trainer.run(stop_early=lambda: time.monotonic() >= deadline)
    finally:
        trainer.close()
        run.close()


def main() -> None:
    parser = env_parser(__doc__)
    parser.add_argument("--strategies", nargs="+", default=["her", "dcrl"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    add_schedule_arguments(parser, steps=1_000_000, eval_every=5000)
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/learning_curves"))
    args = parser.parse_args()

    runs = {}
    for strategy in args.strategies:
        for seed in args.seeds:
            config = build_config(
                None,
                {
                    "env_id": args.env,
                    "seed": seed,
                    "curriculum": {"strategy": strategy},
                    "schedule": schedule_settings(args),
                },
            )
            runs[(strategy, seed)] = (config, args.out / f"{args.env.replace('/', '_')}-{strategy}-s{seed}")

    started = time.monotonic()
    context = multiprocessing.get_context("spawn")
    pending = list(runs.items())
    active: list[multiprocessing.Process] = []
    while pending or active:
        while pending and len(active) < args.jobs:
            (_, (config, folder)) = pending.pop(0)
            process = context.Process(target=run_one, args=(config, folder, args.minutes))
            process.start()
            active.append(process)
        time.sleep(1.0)
        active = [process for process in active if process.is_alive()]
    print(f"{len(runs)} runs of {args.env} in {(time.monotonic() - started) / 60:.1f} min")
    summarize(runs, args.out)


def summarize(runs: dict, out: Path) -> None:
    curves = {key: read_metrics(folder) for key, (_, folder) in runs.items() if (folder / "metrics.csv").is_file()}
    steps = sorted({int(row["env_steps"]) for rows in curves.values() for row in rows})
    names = [f"{strategy}/s{seed}" for strategy, seed in curves]
    with (out / "summary.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["env_steps", *names])
        print(f"{'env steps':>10}  " + "  ".join(f"{name:>9}" for name in names))
        for step in steps:
            values = []
            for rows in curves.values():
                match = [row["test_success"] for row in rows if int(row["env_steps"]) == step]
                values.append(f"{match[0]:.2f}" if match else "")
            writer.writerow([step, *values])
            print(f"{step:>10}  " + "  ".join(f"{value:>9}" for value in values))
    folders = [folder for _, folder in runs.values() if (folder / "metrics.csv").is_file()]
    config = next(iter(runs.values()))[0]
    plot_curves(load_curves(folders, skip_empty=True), config.env_id, out / "curves.png")
    print(f"wrote {out / 'curves.png'}")


if __name__ == "__main__":
    main()
