"""How soon each run's training reached the goals its tests ask for: the paper's "exploration efficiency" (claim 3)
read from the goals the runs explored, not from their test success.

For each goal view a run saved (goals/epoch_NNNN.npz, one per epoch), its coverage: the share of the epoch's task
goals (the env's own desired goals of the sampled training episodes) that some achieved goal of the same episodes
came within the task's success distance of (0.05 m on every Fetch task). A run that has never moved the object to
where the task's goals lie covers none of them, whatever goals it pursued; one whose training reaches them all
covers 1. Beside it, the share of the achieved goals that fell off the table (the paper's "unsafe goals", claim 4).

Per run it prints the coverage and the fallen share every `--every` env steps, then the env steps at which the
coverage first reached each level, and each level's env steps over the first run's (give DCRL first):

    python benchmarks/goal_coverage.py runs/paper-hard/dcrl_FetchPnPInAir-v0-{dcrl,her}-s0 \
        --out benchmarks/results/paper_hard/goal_coverage_pnp_inair_s0.txt

The views hold a sample (at most 200 episodes of an epoch, 10 achieved goals of each), so a coverage is an
estimate; the levels use the first epoch at or above them, as the claims' test levels do.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from common import save
from scipy.spatial.distance import cdist

from dcrl.core.envs import task_spec
from dcrl.core.goal_scatter import GoalView, load_goal_views

LEVELS = (0.1, 0.3, 0.5, 0.9)


def coverage(view: GoalView, distance: float) -> float:
    """The share of the view's desired goals within `distance` (inclusive) of one of its achieved goals, on or off
    the table; 0 for a view without achieved goals or without desired goals."""
    achieved = np.concatenate([view.achieved_goals, view.below_table_goals]).astype(np.float64)
    desired = view.desired_goals.astype(np.float64)
    if len(achieved) == 0 or len(desired) == 0:
        return 0.0
    nearest = cdist(desired, achieved).min(axis=1)  # at most 200 x 2,000 distances a view
    return float(np.mean(nearest <= distance))


def fallen_share(view: GoalView) -> float:
    """The share of the view's achieved goals that lie below the table's top (the object off the table)."""
    total = len(view.achieved_goals) + len(view.below_table_goals)
    return len(view.below_table_goals) / total if total else 0.0


@dataclass(frozen=True)
class CoverageCurve:
    """One run's coverage and fallen share, epoch by epoch."""

    name: str
    task: str
    env_steps: tuple[int, ...]
    coverage: tuple[float, ...]
    fallen: tuple[float, ...]

    def first_reaching(self, level: float) -> int | None:
        """The env steps of the first epoch whose coverage is `level` or more; None if none is."""
        return next((steps for steps, value in zip(self.env_steps, self.coverage, strict=True) if value >= level), None)


def coverage_curve(name: str, views: Sequence[GoalView]) -> CoverageCurve:
    ordered = sorted(views, key=lambda view: view.env_steps)
    return CoverageCurve(
        name=name,
        task=ordered[0].env_id,
        env_steps=tuple(view.env_steps for view in ordered),
        coverage=tuple(coverage(view, task_spec(view.env_id).distance_threshold) for view in ordered),
        fallen=tuple(fallen_share(view) for view in ordered),
    )


def level_table(curves: Sequence[CoverageCurve], levels: Sequence[float] = LEVELS) -> list[str]:
    """Per run, the env steps at which its coverage first reached each level, and those over the first run's. A level
    that only one of the two reached gives a bound: `>` (the other run's last env steps over the first run's) when
    the first run reached it, `<` (the other run's over the first run's last) when only the other did."""
    reference = curves[0]
    lines = [f"{'run':<44}" + "".join(f"{f'to {level:.1f}':>12}" for level in levels) + "  (over the first run's)"]
    for curve in curves:
        reached, ratios = [], []
        for level in levels:
            steps, base = curve.first_reaching(level), reference.first_reaching(level)
            reached.append("-" if steps is None else f"{steps:,d}")
            if curve is reference or (steps is None and base is None):
                continue
            if steps is not None and base is not None:
                ratio = f"{steps / base:.2f}x"
            elif base is not None:
                ratio = f">{curve.env_steps[-1] / base:.2f}x"
            else:
                ratio = f"<{steps / reference.env_steps[-1]:.2f}x"
            ratios.append(f"{level:.1f}: {ratio}")
        lines.append(f"{curve.name:<44}" + "".join(f"{cell:>12}" for cell in reached) + "  " + ", ".join(ratios))
    return lines


def series_table(curve: CoverageCurve, every: int) -> list[str]:
    lines = [f"{curve.name}", f"{'env steps':>11} {'coverage':>9} {'fallen':>7}"]
    for steps, value, fallen in zip(curve.env_steps, curve.coverage, curve.fallen, strict=True):
        if steps % every == 0 or steps == curve.env_steps[-1]:
            lines.append(f"{steps:>11,d} {value:>9.3f} {fallen:>7.3f}")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="run folders with goal views; the first is the reference")
    parser.add_argument("--every", type=int, default=200_000, help="print the curves every this many env steps")
    parser.add_argument("--out", type=Path, help="also write the output to this file")
    args = parser.parse_args(argv)
    curves = []
    for folder in args.runs:
        views = load_goal_views(folder)
        if not views:
            raise SystemExit(f"{folder} holds no goal views (goals/epoch_NNNN.npz): pass run folders, not copies")
        tasks = {view.env_id for view in views} | {curve.task for curve in curves}
        if len(tasks) > 1:
            raise SystemExit(f"the runs are of {sorted(tasks)}: compare runs of one task ({folder} differs)")
        curves.append(coverage_curve(folder.name, views))
    lines = level_table(curves)
    for curve in curves:
        lines += ["", *series_table(curve, args.every)]
    text = "\n".join(lines)
    print(text)
    save(args.out, text)


if __name__ == "__main__":
    main()
