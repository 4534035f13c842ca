"""Where the entropy ranking (Eq. 6) puts its top goals, for several KDE bandwidths, and what each bandwidth costs.

    python benchmarks/ranking_bandwidth.py [--desired 1000] [--candidates 384] [--top 100] [--seeds 3]

The paper says Ours_E puts "high priority on goals at the boundary of the desired distribution" and ignores the
very dense and the very sparse ones. This measures it. M_dg is fitted (as the curriculum fits it: z-scored goals,
each dimension's spread floored at the task's delta) on `--desired` desired goals, `--candidates` candidates (as
many as B_ag u B_aug) are ranked by Eq. 6, and the `--top` best are sorted by where they lie relative to the box
that holds the desired goals. In box coordinates u = (g - centre) / half-width on each dimension the desired goals
spread over (a constant one, such as the table height of a table-top goal, is left out), r = max |u| is 1 on the
box's boundary, and a goal is

    interior   r < 0.8     (inside the edge band: the dense part the ranking should skip)
    deep       r < 0.5     (the part of the interior farther inside, a subset of it)
    edge       0.8 <= r <= 1.2
    outside    r > 1.2     (far outside: the near-zero density the ranking should skip)

Candidates are uniform on the box scaled 2x about its centre (constant dimensions keep their value), so in two
spread dimensions 16% of them are interior (6% deep), 20% in the edge band and 64% outside (in three: 6%, 2%, 15%,
78%). Task (i) is the square [-1, 1]^2, uniform; the tasks (ii) use the desired goals of each task's resets
(`dcrl.core.envs.make_env`), and their boxes are the range of the goals drawn. Where the goals do not fill their box
evenly (the pick-and-place tasks put half of them on the table, so the box's floor is its densest part and its
airborne interior is sparse) these bands say less about density than on the square.

Bandwidths: the fixed 0.1 (the earlier default), Scott's and Silverman's rules of thumb for n goals in d dimensions
(d = the dimensions the desired goals spread over; `services/curriculum/density.py`), and the bandwidth of highest
cross-validated likelihood (scikit-learn's GridSearchCV over KernelDensity, `--folds` folds, 20 bandwidths from
0.02 to 1). Fractions are means over `--seeds` draws of goals and candidates; "fit ms" is the wall time of fitting
M_dg once (for CV: the whole search), the cost paid at each refit (every 20 episodes).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from sklearn.model_selection import GridSearchCV
from sklearn.neighbors import KernelDensity

from dcrl.core.config import BandwidthRule
from dcrl.core.envs import make_env, task_spec
from dcrl.services.curriculum import GoalDensityModel, rank_by_entropy

TASK_IDS = (
    "FetchPush-v4",
    "FetchPickAndPlace-v4",
    "FetchSlide-v4",
    "dcrl/FetchPushObstacle-v0",
    "dcrl/FetchPnPInAir-v0",
    "dcrl/FetchPnPObstacle-v0",
    "dcrl/FetchThrowBall-v0",
)
CV_GRID = np.geomspace(0.02, 1.0, 20)
DEEP, INTERIOR, EDGE_OUTER = 0.5, 0.8, 1.2


def desired_goals_of(env_id: str, n: int, seed: int) -> np.ndarray:
    env = make_env(env_id)
    goals = []
    for episode in range(n):
        observation, _ = env.reset(seed=seed * 100_003 + episode)
        goals.append(np.asarray(observation["desired_goal"], dtype=np.float64))
    env.close()
    return np.stack(goals)


def cross_validated_bandwidth(standardized: np.ndarray, folds: int) -> float:
    search = GridSearchCV(KernelDensity(kernel="gaussian"), {"bandwidth": CV_GRID}, cv=folds)
    search.fit(standardized)
    return float(search.best_params_["bandwidth"])


class Box:
    """The axis-aligned box of the desired goals, over the dimensions they spread over."""

    def __init__(self, desired: np.ndarray, min_spread: float) -> None:
        low, high = desired.min(axis=0), desired.max(axis=0)
        self.centre = (low + high) / 2
        self.half = (high - low) / 2
        self.spread = self.half > min_spread / 2

    def radius(self, goals: np.ndarray) -> np.ndarray:
        u = (goals[:, self.spread] - self.centre[self.spread]) / self.half[self.spread]
        return np.abs(u).max(axis=1)

    def uniform(self, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
        goals = np.tile(self.centre, (n, 1))
        dims = int(self.spread.sum())
        offsets = rng.uniform(-scale, scale, size=(n, dims)) * self.half[self.spread]
        goals[:, self.spread] += offsets
        return goals


Row = tuple[float, float, float, float, float, float]


def measure(sample_desired: Callable[[int], np.ndarray], min_std: float, args: argparse.Namespace) -> dict[str, Row]:
    """For each bandwidth: mean (interior, deep, edge, outside) fraction of the top goals, the bandwidth, fit ms."""
    rows: dict[str, list[Row]] = {}
    for seed in range(args.seeds):
        rng = np.random.default_rng(seed)
        desired = sample_desired(seed)
        box = Box(desired, min_std)
        candidates = box.uniform(args.candidates, 2.0, rng)
        radius = box.radius(candidates)
        bandwidths: dict[str, float | BandwidthRule] = {
            "0.1": 0.1,
            "scott": BandwidthRule.SCOTT,
            "silverman": BandwidthRule.SILVERMAN,
        }
        timings: dict[str, float] = {}
        probe = GoalDensityModel(0.1, min_std=min_std)
        probe.fit(desired)
        start = time.perf_counter()
        cv = cross_validated_bandwidth(probe.standardize(desired), args.folds)
        timings["cv"] = time.perf_counter() - start
        bandwidths["cv"] = cv
        for name, bandwidth in bandwidths.items():
            model = GoalDensityModel(bandwidth, min_std=min_std)
            start = time.perf_counter()
            model.fit(desired)
            elapsed = time.perf_counter() - start
            timings[name] = timings.get(name, 0.0) + elapsed
            top = rank_by_entropy(model.density(candidates), model.peak_density)[: args.top]
            r = radius[top]
            rows.setdefault(name, []).append(
                (
                    float((r < INTERIOR).mean()),
                    float((r < DEEP).mean()),
                    float(((r >= INTERIOR) & (r <= EDGE_OUTER)).mean()),
                    float((r > EDGE_OUTER).mean()),
                    model.fitted_bandwidth,
                    1000 * timings[name],
                )
            )
    return {name: tuple(float(v) for v in np.mean(values, axis=0)) for name, values in rows.items()}  # type: ignore[misc]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--desired", type=int, default=1000, help="desired goals M_dg is fitted on")
    parser.add_argument("--candidates", type=int, default=384, help="candidates ranked (|B_ag| + |B_aug|)")
    parser.add_argument("--top", type=int, default=100, help="exploration goals kept")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--folds", type=int, default=3, help="cross-validation folds")
    parser.add_argument("--tasks", nargs="*", default=list(TASK_IDS))
    args = parser.parse_args()

    print(
        f"top {args.top} of {args.candidates} candidates (uniform on the desired box x2) by Eq. 6, M_dg on "
        f"{args.desired} desired goals, mean of {args.seeds} seeds; in 2 spread dims the candidates are 16% interior "
        "(6% deep), 20% edge, 64% outside"
    )
    columns = ("h", "interior", "deep", "edge", "outside", "fit ms")
    widths = (6, 9, 5, 5, 8, 7)
    print(f"{'goals':<26} {'bandwidth':<10} " + " ".join(f"{c:>{w}}" for c, w in zip(columns, widths, strict=True)))

    def report(label: str, results: dict[str, Row]) -> None:
        for name, (interior, deep, edge, outside, h, ms) in results.items():
            print(f"{label:<26} {name:<10} {h:6.3f} {interior:9.2f} {deep:5.2f} {edge:5.2f} {outside:8.2f} {ms:7.1f}")

    def square(seed: int) -> np.ndarray:
        return np.random.default_rng(1000 + seed).uniform(-1.0, 1.0, size=(args.desired, 2))

    report("square (uniform, 2-D)", measure(square, 1e-6, args))
    for env_id in args.tasks:
        goals = {seed: desired_goals_of(env_id, args.desired, seed) for seed in range(args.seeds)}
        report(env_id, measure(goals.__getitem__, task_spec(env_id).distance_threshold, args))


if __name__ == "__main__":
    main()
