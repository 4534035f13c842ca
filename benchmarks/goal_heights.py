"""Where a run's goals are, epoch by epoch, from its saved goal views (goals/epoch_NNNN.npz): for the achieved,
exploration and desired goals, the height (z) at its 50th and 90th percentiles and at its highest, the share above
a height, and the farthest y. On FetchPnP-Obstacle the block must pass over a wall whose top is at z = 0.5 and
whose near face is at y = 0.78: this says whether a run's goals ever went up and over it.

    python benchmarks/goal_heights.py runs/paper-hard/dcrl_FetchPnPObstacle-v0-dcrl-s0 --epochs 10 30 50 70 --above 0.5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dcrl.core.goal_scatter import load_goal_views

KINDS = ("achieved_goals", "exploration_goals", "desired_goals")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder with goal views")
    parser.add_argument("--epochs", type=int, nargs="+", help="epochs to show (default: every tenth and the last)")
    parser.add_argument("--above", type=float, default=0.5, help="the height whose share is counted (m)")
    args = parser.parse_args()
    views = {view.epoch: view for view in load_goal_views(args.run)}
    if not views:
        raise SystemExit(f"{args.run} holds no goal views (goals/epoch_NNNN.npz)")
    epochs = args.epochs or sorted({*range(10, max(views) + 1, 10), max(views)})
    missing = [epoch for epoch in epochs if epoch not in views]
    if missing:
        raise SystemExit(f"{args.run} has no view of epoch {missing}; it has {min(views)} to {max(views)}")
    print(f"{'epoch':>5} {'env steps':>10}  {'goals':18} {'n':>5} {'z p50':>6} {'z p90':>6} {'z max':>6}"
          f" {'> ' + str(args.above):>7} {'y max':>6}")  # fmt: skip
    for epoch in epochs:
        view = views[epoch]
        for kind in KINDS:
            goals = np.asarray(getattr(view, kind))
            if len(goals) == 0:
                continue
            z = goals[:, 2]
            print(
                f"{epoch:5d} {view.env_steps:10,d}  {kind:18} {len(goals):5d} {np.percentile(z, 50):6.3f}"
                f" {np.percentile(z, 90):6.3f} {z.max():6.3f} {np.mean(z > args.above):7.3f} {goals[:, 1].max():6.3f}"
            )


if __name__ == "__main__":
    main()
