"""bf16 against fp32 over seeds: env steps to each test-success level, per run and per precision, with an exact
permutation test of the difference in means.

Each argument is a run folder (or a folder of run folders); a run's precision is the one its config.json records
(`ddpg.precision`; fp32 where it records none, as before the setting existed), so fp32 and bf16 runs may sit in any
folders. Runs that have not yet reached a level are shown with how far they got and are left out of that level's
comparison (the line says how many). The permutation test relabels the runs between the two precisions in every
possible way and counts how often the difference of means is at least as large as the one measured: with 5 runs a
side there are 252 relabelings, so the smallest two-sided p-value it can give is about 0.008.

    python benchmarks/precision_seeds.py runs/precision-seeds benchmarks/results/precision/FetchPush-v4-her-s{0,1} \
        benchmarks/results/fast_learners/FetchPush-v4-her-target1-s{0,1} --strategy her
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from dcrl.core.runs import read_metrics


@dataclass(frozen=True)
class SeedRun:
    """One run's tests, as its metrics.csv rows, with the precision and seed its config.json records."""

    name: str
    precision: str
    seed: int
    rows: tuple[dict[str, float], ...]

    def first_reaching(self, level: float) -> float | None:
        return next((row["env_steps"] for row in self.rows if row["test_success"] >= level), None)

    def at(self, column: str, env_steps: float) -> float | None:
        return next((row[column] for row in self.rows if row["env_steps"] == env_steps), None)


def load_run(folder: Path) -> SeedRun | None:
    config_file = folder / "config.json"
    if not config_file.is_file() or not (folder / "metrics.csv").is_file():
        return None
    config = json.loads(config_file.read_text())
    # A config.json from before the setting existed records no precision: fp32 was the only one.
    precision = config["ddpg"].get("precision", "fp32")
    return SeedRun(folder.name, precision, int(config["seed"]), tuple(read_metrics(folder)))


def find_runs(paths: Sequence[Path], strategy: str | None) -> list[SeedRun]:
    folders: list[Path] = []
    for path in paths:
        folders.extend([path] if (path / "config.json").is_file() else sorted(p for p in path.iterdir() if p.is_dir()))
    runs = []
    for folder in folders:
        run = load_run(folder)
        if run is None:
            continue
        if (
            strategy is not None
            and json.loads((folder / "config.json").read_text())["curriculum"]["strategy"] != strategy
        ):
            continue
        runs.append(run)
    return sorted(runs, key=lambda run: (run.precision, run.seed))


def permutation_p_value(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided exact p-value of mean(b) - mean(a) over every split of the pooled values into groups of len(a)
    and len(b)."""
    pooled = [*a, *b]
    observed = abs(statistics.fmean(b) - statistics.fmean(a))
    splits = 0
    as_large = 0
    for chosen in itertools.combinations(range(len(pooled)), len(a)):
        group_a = [pooled[i] for i in chosen]
        group_b = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        splits += 1
        as_large += abs(statistics.fmean(group_b) - statistics.fmean(group_a)) >= observed - 1e-9
    return as_large / splits


def report(runs: list[SeedRun], levels: Sequence[float], checkpoints: Sequence[float]) -> None:
    print(
        f"{'run':<28} {'precision':>9} {'seed':>4} {'env steps':>10} {'last':>5}  "
        + "  ".join(f"{'to ' + format(level, '.2f'):>9}" for level in levels)
    )
    for run in runs:
        reached = [run.first_reaching(level) for level in levels]
        cells = "  ".join(f"{int(steps):>9,d}" if steps is not None else f"{'-':>9}" for steps in reached)
        print(
            f"{run.name:<28} {run.precision:>9} {run.seed:>4} {int(run.rows[-1]['env_steps']):>10,d} "
            f"{run.rows[-1]['test_success']:>5.3f}  {cells}"
        )
    print()
    precisions = sorted({run.precision for run in runs})
    for level in levels:
        reached = {
            precision: [
                s for run in runs if run.precision == precision and (s := run.first_reaching(level)) is not None
            ]
            for precision in precisions
        }
        missing = {
            precision: sum(run.precision == precision for run in runs) - len(reached[precision])
            for precision in precisions
        }
        parts = []
        for precision in precisions:
            steps = reached[precision]
            if steps:
                parts.append(
                    f"{precision}: n={len(steps)} mean {statistics.fmean(steps):,.0f} "
                    f"[{min(steps):,.0f}, {max(steps):,.0f}]"
                    + (f" ({missing[precision]} not yet)" if missing[precision] else "")
                )
            else:
                parts.append(f"{precision}: none yet")
        line = f"to {level:.2f}: " + "; ".join(parts)
        if set(precisions) == {"fp32", "bf16"} and len(reached["fp32"]) >= 2 and len(reached["bf16"]) >= 2:
            difference = statistics.fmean(reached["bf16"]) - statistics.fmean(reached["fp32"])
            line += (
                f"; bf16 - fp32 = {difference:+,.0f} env steps "
                f"({difference / statistics.fmean(reached['fp32']):+.0%}), permutation p = "
                f"{permutation_p_value(reached['fp32'], reached['bf16']):.3f}"
            )
        print(line)
    print()
    for name, column in (("mean Q", "mean_q"), ("critic loss", "critic_loss")):
        for precision in precisions:
            cells = []
            for steps in checkpoints:
                values = [v for run in runs if run.precision == precision and (v := run.at(column, steps)) is not None]
                cells.append(f"{statistics.fmean(values):7.3f} (n={len(values)})" if values else f"{'-':>7}")
            print(
                f"{name:<11} {precision:>5} at "
                + ", ".join(f"{int(s):,d}: {c}" for s, c in zip(checkpoints, cells, strict=True))
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", type=Path, nargs="+", help="run folders, or folders holding run folders")
    parser.add_argument("--strategy", default=None, help="only runs of this strategy (config.json's)")
    parser.add_argument("--levels", type=float, nargs="+", default=[0.5, 0.9])
    parser.add_argument(
        "--at", type=float, nargs="+", default=[100_000, 200_000, 300_000], help="env steps of the Q table"
    )
    args = parser.parse_args()
    runs = find_runs(args.paths, args.strategy)
    if not runs:
        parser.error("no run folder with config.json and metrics.csv under the paths given")
    report(runs, args.levels, args.at)


if __name__ == "__main__":
    main()
