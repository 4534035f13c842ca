"""The paper's claims (Section V) against recorded runs: each claim's runs, how far they got, and a verdict.

Reads run folders (each with config.json and metrics.csv: a grid's own folders, or the copies kept under
benchmarks/results/), groups them by task and strategy (Ours_D: DCRL with `curriculum.ranking = "density"`), and
prints, per task, every run's env steps, learner precision, best and last test success and the env steps at which
its test success first reached each level; then each claim with its verdict:

- claim 2, FetchPnP-Obstacle: DCRL solves it (a test at 0.5 or more) and HER, CHER and MEP fail (no test above 0.1
  in as many env steps as DCRL took to 0.5);
- claim 3, "over 3x speedup in exploration efficiency" against HGG and OMEGA: at each level that DCRL reached, the
  baseline's env steps to it over DCRL's. A baseline that has not reached a level gives a lower bound (its env steps
  so far over DCRL's), which decides the claim only once it is 3 or more; a baseline whose run ended (its folder's
  env-step budget or stop_at_test_success) with a level unreached under 3x cannot decide it, and says how many env
  steps would;
- claim 1, "Ours_E achieves state-of-the-art performances in all environments" and beats Ours_D in all, and claim 4,
  "OMEGA has lower sample efficiency than other baselines" on FetchSlide and FetchThrowBall: on each task, one run's
  mean test success over the env steps both runs cover against the other's (the area under its curve, each test
  standing for the env steps since the one before). A run still going may yet score anything from 0 to 1 on its
  remaining env steps, up to its budget: the pair is decided once the worst that one run can still do beats the
  best the other can. A run that stopped at stop_at_test_success keeps its last test for the env steps it skipped.
  Both claims name every baseline, so a missing run leaves them "not yet" unless a decided pair refutes them.

A verdict is "reproduced", "not reproduced", "not yet" (a run missing or too short to decide) or, for claim 3,
"undecided within the budget" (every run that could decide it has ended).

    python benchmarks/paper_claims.py benchmarks/results/paper_hard benchmarks/results/paper_scale_obstacle
    python benchmarks/paper_claims.py runs/paper-hard --out benchmarks/results/paper_hard/claims.txt
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from common import save

from dcrl.app.experiment.folders import is_finished, read_progress
from dcrl.core.config import RunConfig
from dcrl.core.runs import load_run_config, read_metrics

LEVELS = (0.1, 0.3, 0.5, 0.9)
SOLVED = 0.5  # a test at this success or above: the task is solved (claim 2)
FAILED = 0.1  # no test above this: the strategy fails (claim 2)
SPEEDUP = 3.0  # claim 3
UNDECIDED = "undecided within the budget"
SMOOTHING = 3  # tests in a row whose mean claim 3's second reading takes
PAPER_REFIT = 1600  # episodes: the paper selects exploration goals once per epoch
PNP_OBSTACLE = "dcrl/FetchPnPObstacle-v0"
PUSH_OBSTACLE = "dcrl/FetchPushObstacle-v0"
TASKS = (PNP_OBSTACLE, PUSH_OBSTACLE, "dcrl/FetchPnPInAir-v0", "dcrl/FetchThrowBall-v0", "FetchSlide-v4")


@dataclass(frozen=True)
class RecordedRun:
    """One run folder's curve of test success, as the claims read it."""

    folder: Path
    task: str
    strategy: str  # a strategy's name; "dcrl-density" for Ours_D
    seed: int
    precision: str
    refit_every_episodes: int
    points: tuple[tuple[int, float], ...]  # (env steps, test success), one per test
    budget: int  # the env steps its folder's config gives it
    ended: bool = False  # at its folder's budget or stop_at_test_success: it will not test again

    @property
    def stopped_at_target(self) -> bool:
        """Ended before its budget: a test reached its stop_at_test_success."""
        return self.ended and self.env_steps < self.budget

    @property
    def state(self) -> str:
        """Ended (at its budget), at target (stopped at its stop_at_test_success) or unfinished (it tests again if
        resumed)."""
        return "at target" if self.stopped_at_target else "ended" if self.ended else "unfinished"

    @property
    def reach(self) -> float:
        """The env steps its curve stands for once it ends: its budget, or without end if it stopped at its target
        (its last test stands for the rest)."""
        if self.stopped_at_target:
            return math.inf
        return self.env_steps if self.ended else max(self.budget, self.env_steps)

    def mean_success(self, horizon: int) -> tuple[float, float]:
        """The least and most its mean test success over env steps (0, horizon] can be: each test stands for the env
        steps since the one before; past its last test, the last one if it stopped at its target, else anything
        from 0 to 1 (a run still going)."""
        total, before = 0.0, 0
        for steps, success in self.points:
            if before >= horizon:
                break
            total += success * (min(steps, horizon) - before)
            before = steps
        rest = max(horizon - before, 0)
        if self.stopped_at_target and self.points:
            carried = (total + rest * self.points[-1][1]) / horizon
            return carried, carried
        return total / horizon, (total + rest) / horizon

    @property
    def env_steps(self) -> int:
        return self.points[-1][0] if self.points else 0

    @property
    def best(self) -> float:
        return max((success for _, success in self.points), default=math.nan)

    def first_reaching(self, level: float, window: int = 1) -> int | None:
        """The env steps of the first test at `level` or above (with `window`, of the last of the first `window`
        consecutive tests whose mean is); None if none reached it."""
        successes = [success for _, success in self.points]
        for end in range(window - 1, len(self.points)):
            if sum(successes[end - window + 1 : end + 1]) >= level * window - 1e-9:  # a mean of exactly `level` too
                return self.points[end][0]
        return None

    def best_within(self, env_steps: int) -> float:
        return max((success for steps, success in self.points if steps <= env_steps), default=math.nan)


def read_runs(roots: Iterable[Path]) -> tuple[list[RecordedRun], list[str]]:
    """Every run folder in or under `roots` (a folder with config.json and metrics.csv), and a note for each folder
    that could not be read (it is left out)."""
    runs, skipped = [], []
    for root in roots:
        for config_file in sorted(root.rglob("config.json")):
            folder = config_file.parent
            if not (folder / "metrics.csv").is_file():
                continue
            try:
                runs.append(read_run(folder))
            except (ValueError, KeyError, TypeError) as error:  # ConfigError and JSONDecodeError are ValueErrors
                skipped.append(f"left out {folder}: {error}")
    return runs, skipped


def read_run(folder: Path) -> RecordedRun:
    config = load_run_config(folder)
    # A config.json from before `ddpg.precision` existed reads as its default; those runs were all fp32.
    saved = json.loads((folder / "config.json").read_text()).get("ddpg", {})
    precision = config.ddpg.precision.value if "precision" in saved else "fp32*"
    return RecordedRun(
        folder=folder,
        task=config.env_id,
        strategy=method_of(folder.name, config),
        seed=config.seed,
        precision=precision,
        refit_every_episodes=config.curriculum.refit_every_episodes,
        points=tuple((int(row["env_steps"]), row["test_success"]) for row in read_metrics(folder)),
        budget=config.schedule.total_env_steps,
        ended=is_finished(read_progress(folder), config),
    )


def method_of(name: str, config: RunConfig) -> str:
    """The strategy, with a grid's variant as its folder name gives it (`<task>-<strategy>[-<variant>]-s<seed>`,
    e.g. dcrl-density for Ours_D, dcrl-no-GE for an ablation); a folder named otherwise: the strategy, and
    `-density` for DCRL with the density ranking."""
    strategy = config.curriculum.strategy.value
    prefix, suffix = f"{config.env_id.replace('/', '_')}-", f"-s{config.seed}"
    if name.startswith(prefix + strategy) and name.endswith(suffix):
        return name[len(prefix) : -len(suffix)]
    return "dcrl-density" if strategy == "dcrl" and config.curriculum.ranking.value == "density" else strategy


def runs_table(runs: list[RecordedRun]) -> list[str]:
    levels = "".join(f"{f'to {level:.1f}':>11}" for level in LEVELS)
    header = f"{'task':<26}{'run':<18}{'env steps':>11}{'state':>12}{'precision':>10}{'best':>6}{'last':>6}{levels}"
    lines = [f"{header}  folder"]
    for run in sorted(runs, key=lambda r: (TASKS.index(r.task) if r.task in TASKS else 99, r.strategy, r.seed)):
        reached = "".join(f"{format_steps(run.first_reaching(level)):>11}" for level in LEVELS)
        name = f"{run.strategy} s{run.seed}" + (
            f" r{run.refit_every_episodes}" if run.strategy.startswith("dcrl") else ""
        )
        last = run.points[-1][1] if run.points else math.nan
        lines.append(
            f"{run.task:<26}{name:<18}{run.env_steps:>11,d}{run.state:>12}{run.precision:>10}{run.best:>6.2f}"
            f"{last:>6.2f}{reached}  "
            f"{run.folder}"
        )
    lines.append("(rN: DCRL's refit interval in episodes; state: ended (at its budget), at target (stopped at its")
    lines.append(" stop_at_test_success) or unfinished (it tests again if resumed); precision: the learner's at the")
    lines.append(" run's end, fp32* from before the setting existed, when fp32 was the only one)")
    return lines


def format_steps(steps: int | None) -> str:
    return "-" if steps is None else f"{steps:,d}"


def pick(runs: list[RecordedRun], task: str, strategy: str, seed: int = 0) -> RecordedRun | None:
    """The run of `task`, `strategy`, `seed` that the claims read: one with the paper's refit interval (once per
    epoch) before one without, then the one that got furthest."""
    matching = [r for r in runs if r.task == task and r.strategy == strategy and r.seed == seed]
    return max(matching, key=lambda r: (r.refit_every_episodes == PAPER_REFIT, r.env_steps), default=None)


def claim_2(runs: list[RecordedRun]) -> list[str]:
    """DCRL solves FetchPnP-Obstacle; HER, CHER and MEP fail in as many env steps."""
    lines = ["claim 2: on FetchPnP-Obstacle HER, CHER and MEP fail and DCRL solves it"]
    dcrl = pick(runs, PNP_OBSTACLE, "dcrl")
    solved_at = dcrl.first_reaching(SOLVED) if dcrl else None
    if dcrl is None or solved_at is None:
        state = "no DCRL run" if dcrl is None else f"DCRL best {dcrl.best:.2f} in {dcrl.env_steps:,d} env steps"
        return [*lines, f"  {state}: not yet"]
    lines.append(f"  DCRL s0: {SOLVED} first at {solved_at:,d} env steps (best {dcrl.best:.2f} in {dcrl.env_steps:,d})")
    verdicts = []
    for strategy in ("her", "cher", "mep"):
        run = pick(runs, PNP_OBSTACLE, strategy)
        if run is None:
            lines.append(f"  {strategy}: no run")
            verdicts.append("not yet")
        elif math.isnan(run.best_within(solved_at)):
            first = f"its first at {run.points[0][0]:,d}" if run.points else "none yet"
            lines.append(f"  {strategy}: no test by {solved_at:,d} env steps ({first})")
            verdicts.append("not yet")
        elif run.best_within(solved_at) > FAILED:
            lines.append(f"  {strategy}: best {run.best_within(solved_at):.2f} by {solved_at:,d}: it does not fail")
            verdicts.append("not reproduced")
        elif run.env_steps < solved_at:
            lines.append(
                f"  {strategy}: best {run.best:.2f} so far, {run.env_steps:,d} of the {solved_at:,d} env steps"
            )
            verdicts.append("not yet")
        else:
            best = run.best_within(solved_at)
            lines.append(
                f"  {strategy}: best {best:.2f} by {solved_at:,d} (run to {run.env_steps:,d}, best {run.best:.2f})"
            )
            verdicts.append("reproduced")
    return [*lines, f"  verdict: {combine(verdicts)}"]


def claim_3(runs: list[RecordedRun], task: str) -> list[str]:
    """Against HGG and OMEGA, DCRL's env steps to each level are a third of theirs or less."""
    lines = [f"claim 3 on {task}: over {SPEEDUP:g}x faster than HGG and OMEGA (baseline env steps / DCRL's)"]
    dcrl = pick(runs, task, "dcrl")
    if dcrl is None:
        return [*lines, "  no DCRL run: not yet"]
    verdicts = []
    for strategy in ("hgg", "omega"):
        run = pick(runs, task, strategy)
        if run is None:
            lines.append(f"  {strategy}: no run")
            verdicts.append("not yet")
            continue
        ratios, bounds = level_ratios(dcrl, run)
        smoothed = ", ".join(cells(*level_ratios(dcrl, run, SMOOTHING))) or "no level reached by DCRL"
        lines.append(
            f"  {strategy} ({run.env_steps:,d} env steps, best {run.best:.2f}): " + ", ".join(cells(ratios, bounds))
        )
        lines.append(f"    the same on means of {SMOOTHING} tests in a row: {smoothed}")
        open_levels = [level for level, bound in bounds.items() if bound < SPEEDUP]
        if any(ratio < SPEEDUP for ratio in ratios.values()):
            verdicts.append("not reproduced")
        elif not (ratios or bounds):
            verdicts.append("not yet")
        elif open_levels and run.ended:  # it will never test again: the bound stays under 3x
            needed = SPEEDUP * run.env_steps / min(bounds[level] for level in open_levels)  # 3x DCRL's furthest
            unreached = ", ".join(f"{level}" for level in open_levels)
            lines.append(
                f"    its run ended at {run.env_steps:,d} env steps without {unreached}: deciding needs a run of "
                f"{needed:,.0f} env steps"
            )
            verdicts.append(UNDECIDED)
        elif open_levels:
            verdicts.append("not yet")  # a level still open may yet come in under 3x
        else:
            verdicts.append("reproduced")
    return [*lines, f"  verdict: {combine(verdicts)}"]


def level_ratios(dcrl: RecordedRun, run: RecordedRun, window: int = 1) -> tuple[dict[float, float], dict[float, float]]:
    """At each level DCRL reached, the baseline's env steps to it over DCRL's where it reached it too (ratios), else
    its env steps so far over DCRL's (lower bounds); with `window`, levels are reached by means of that many tests in
    a row, less at the mercy of one lucky test of 40 episodes (claim 3 prints both; its verdict reads single tests)."""
    ratios, bounds = {}, {}
    for level in LEVELS:
        ours = dcrl.first_reaching(level, window)
        if ours is None:
            continue
        theirs = run.first_reaching(level, window)
        if theirs is not None:
            ratios[level] = theirs / ours
        else:
            bounds[level] = run.env_steps / ours
    return ratios, bounds


def cells(ratios: dict[float, float], bounds: dict[float, float]) -> list[str]:
    """`level: ratio` for each level in order, a lower bound written `>ratio`."""
    shown = {
        **{level: f"{r:.2f}x" for level, r in ratios.items()},
        **{level: f">{b:.2f}x" for level, b in bounds.items()},
    }
    return [f"{level:.1f}: {shown[level]}" for level in sorted(shown)]


BASELINES = ("her", "cher", "mep", "hgg", "omega")
OMEGAS_RIVALS = ("her", "cher", "mep", "hgg")  # claim 4: "the other baselines"
CLAIM_4_TASKS = ("dcrl/FetchThrowBall-v0", "FetchSlide-v4")


def outscores(run: RecordedRun, other: RecordedRun) -> tuple[str, str]:
    """Whether `run`'s mean test success beats `other`'s over the env steps both stand for: the comparison written
    out, and "reproduced" (it beats it whatever their remaining tests score), "not reproduced" (it cannot) or
    "not yet"."""
    horizon = min(run.reach, other.reach)
    if math.isinf(horizon):  # both stopped at their target: the longer run's env steps
        horizon = max(run.env_steps, other.env_steps)
    if horizon <= 0:
        return "no env steps to compare", "not yet"
    ours, theirs = run.mean_success(int(horizon)), other.mean_success(int(horizon))
    if ours[0] > theirs[1]:
        verdict = "reproduced"
    elif ours[1] <= theirs[0]:
        verdict = "not reproduced"
    else:
        verdict = "not yet"
    shown = [f"{low:.3f}" if high - low < 5e-4 else f"{low:.3f}-{high:.3f}" for low, high in (ours, theirs)]
    return f"{shown[0]} against {shown[1]} over {int(horizon):,d} env steps", verdict


def claim_1(runs: list[RecordedRun]) -> list[str]:
    """On every task DCRL's mean test success beats every baseline's and Ours_D's."""
    title = "claim 1: Ours_E performs best on every task and better than Ours_D (mean test success, Ours_E first)"
    return against_each(runs, title, TASKS, "dcrl", (*BASELINES, "dcrl-density"), subject_best=True)


def claim_4(runs: list[RecordedRun]) -> list[str]:
    """On FetchSlide and FetchThrowBall every other baseline's mean test success beats OMEGA's."""
    title = "claim 4: OMEGA is less sample-efficient than the other baselines (mean test success, the baseline first)"
    return against_each(runs, title, CLAIM_4_TASKS, "omega", OMEGAS_RIVALS, subject_best=False)


def against_each(
    runs: list[RecordedRun], title: str, tasks: Iterable[str], subject: str, rivals: Iterable[str], subject_best: bool
) -> list[str]:
    """On each task, `subject`'s run against each rival's (`outscores`): the claim is that it beats them all
    (`subject_best`), or that they all beat it, so a pair's "reproduced" means the claimed winner won. A task without
    the subject's run, or without a rival's, leaves the claim "not yet"."""
    lines, verdicts = [title], []
    for task in tasks:
        ours = pick(runs, task, subject)
        if ours is None:
            lines.append(f"  {task}: no {subject} run")
            verdicts.append("not yet")
            continue
        lines.append(f"  {task}, {subject} s{ours.seed} ({ours.env_steps:,d} env steps):")
        missing = []
        for rival in rivals:
            theirs = pick(runs, task, rival)
            if theirs is None:
                missing.append(rival)
                continue
            comparison, verdict = outscores(ours, theirs) if subject_best else outscores(theirs, ours)
            lines.append(f"    {rival}: {comparison}: {verdict}")
            verdicts.append(verdict)
        if missing:
            lines.append(f"    no run: {', '.join(missing)}")
            verdicts.append("not yet")
    return [*lines, f"  verdict: {combine(verdicts)}"]


def combine(verdicts: list[str]) -> str:
    """One claim's verdict from its runs': a run against it decides it; else a run that can still decide it waits."""
    if not verdicts:
        return "not yet"
    for verdict in ("not reproduced", "not yet", UNDECIDED):
        if verdict in verdicts:
            return verdict
    return "reproduced"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", type=Path, help="Folders holding run folders (searched recursively).")
    parser.add_argument("--out", type=Path, help="Also write the report to this file.")
    args = parser.parse_args()
    runs, skipped = read_runs(args.roots)
    for note in skipped:
        print(note)
    if not runs:
        parser.error(f"no run folder (config.json and metrics.csv) under {', '.join(map(str, args.roots))}")
    sections = [
        runs_table(runs),
        claim_1(runs),
        claim_2(runs),
        claim_3(runs, PUSH_OBSTACLE),
        claim_3(runs, PNP_OBSTACLE),
        claim_4(runs),
    ]
    text = "\n\n".join("\n".join(section) for section in sections)
    print(text)
    save(args.out, text)


if __name__ == "__main__":
    main()
