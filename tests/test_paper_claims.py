"""benchmarks/paper_claims.py: the verdicts that docs/results.md reports for the paper's claims, on curves small enough
to check by hand."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

from dcrl.core.config import RunConfig
from dcrl.core.metrics import METRIC_COLUMNS

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))  # the script imports `common` as the benchmarks do
spec = importlib.util.spec_from_file_location("paper_claims", BENCHMARKS / "paper_claims.py")
assert spec is not None and spec.loader is not None
claims = importlib.util.module_from_spec(spec)
sys.modules["paper_claims"] = claims  # dataclasses look their module up there
spec.loader.exec_module(claims)

PNP, PUSH = claims.PNP_OBSTACLE, claims.PUSH_OBSTACLE


def run(task: str, strategy: str, curve: dict[int, float], refit: int = 1600, budget: int | None = None):
    """A run's curve of tests; its budget, unless given, is its last test's env steps."""
    points = tuple(sorted(curve.items()))
    budget = points[-1][0] if budget is None else budget
    return claims.RecordedRun(Path(strategy), task, strategy, 0, "bf16", refit, points, budget)


def verdict(lines: list[str]) -> str:
    return lines[-1].removeprefix("  verdict: ")


DCRL_PNP = run(PNP, "dcrl", {100: 0.0, 200: 0.2, 300: 0.5, 400: 0.4})


def test_claim_2_is_reproduced_when_every_baseline_stays_at_or_below_0_1_as_long_as_dcrl_took_to_0_5():
    baselines = [run(PNP, s, {100: 0.0, 200: 0.1, 300: 0.0}) for s in ("her", "cher", "mep")]
    assert verdict(claims.claim_2([DCRL_PNP, *baselines])) == "reproduced"


def test_claim_2_is_not_reproduced_by_a_baseline_above_0_1_before_dcrl_solved_it_and_not_yet_by_a_short_one():
    her = run(PNP, "her", {100: 0.0, 200: 0.15, 300: 0.0})
    others = [run(PNP, s, {100: 0.0, 200: 0.0, 300: 0.0}) for s in ("cher", "mep")]
    assert verdict(claims.claim_2([DCRL_PNP, her, *others])) == "not reproduced"
    # A success after DCRL's 0.5 (at 300) does not count against the claim.
    late = run(PNP, "her", {100: 0.0, 200: 0.0, 300: 0.0, 400: 0.6})
    assert verdict(claims.claim_2([DCRL_PNP, late, *others])) == "reproduced"
    short = run(PNP, "her", {100: 0.0, 200: 0.0})
    assert verdict(claims.claim_2([DCRL_PNP, short, *others])) == "not yet"
    assert verdict(claims.claim_2([DCRL_PNP, *others])) == "not yet"  # no HER run


def test_claim_2_waits_for_a_baseline_without_a_test_by_the_env_steps_dcrl_took():
    sparse = run(PNP, "her", {310: 0.0, 620: 0.0})  # tested less often: nothing by 300
    others = [run(PNP, s, {100: 0.0, 200: 0.0, 300: 0.0}) for s in ("cher", "mep")]
    lines = claims.claim_2([DCRL_PNP, sparse, *others])
    assert "  her: no test by 300 env steps (its first at 310)" in lines and verdict(lines) == "not yet"


def test_claim_2_waits_for_dcrl_to_solve_the_task():
    unsolved = run(PNP, "dcrl", {100: 0.0, 200: 0.45})
    lines = claims.claim_2([unsolved])
    assert lines[-1].endswith("not yet") and "best 0.45" in lines[-1]


DCRL_PUSH = run(PUSH, "dcrl", {100: 0.0, 200: 0.1, 300: 0.3, 400: 0.5})


def test_claim_3_divides_the_baselines_env_steps_to_each_level_by_dcrls():
    # DCRL: 0.1 at 200, 0.3 at 300, 0.5 at 400. HGG: 0.1 at 600 (3x), 0.3 at 900 (3x), 0.5 at 1200 (3x).
    hgg = run(PUSH, "hgg", {300: 0.0, 600: 0.1, 900: 0.3, 1200: 0.5})
    omega = run(PUSH, "omega", {300: 0.0, 800: 0.2, 1000: 0.4, 1600: 0.9})
    lines = claims.claim_3([DCRL_PUSH, hgg, omega], PUSH)
    assert "0.1: 3.00x, 0.3: 3.00x, 0.5: 3.00x" in lines[1]
    assert "0.1: 4.00x, 0.3: 3.33x, 0.5: 4.00x" in lines[3]
    assert verdict(lines) == "reproduced"
    quicker = run(PUSH, "omega", {300: 0.0, 400: 0.1, 1600: 0.5})  # 0.1 in 2x DCRL's env steps
    assert verdict(claims.claim_3([DCRL_PUSH, hgg, quicker], PUSH)) == "not reproduced"


def test_claim_3_takes_a_level_a_baseline_has_not_reached_as_a_lower_bound_that_decides_only_from_3x():
    unreached = run(PUSH, "hgg", {500: 0.0})  # 500 env steps without 0.1: more than 2.5x DCRL's 200
    omega = run(PUSH, "omega", {300: 0.0, 600: 0.1, 900: 0.3, 1200: 0.5})
    lines = claims.claim_3([DCRL_PUSH, unreached, omega], PUSH)
    assert "0.1: >2.50x, 0.3: >1.67x, 0.5: >1.25x" in lines[1]
    assert verdict(lines) == "not yet"
    far = run(PUSH, "hgg", {1200: 0.0})  # 1200 without 0.1: over 6x at 0.1, over 3x at 0.5
    assert verdict(claims.claim_3([DCRL_PUSH, far, omega], PUSH)) == "reproduced"


def test_claim_3_is_undecided_when_a_baseline_s_run_ended_with_a_level_open_under_3x():
    # DCRL: 0.1 at 200, 0.3 at 300, 0.5 at 400. HGG at 3x on each; OMEGA's run ends at 1000 without 0.3 or 0.5.
    hgg = run(PUSH, "hgg", {300: 0.0, 600: 0.1, 900: 0.3, 1200: 0.5})
    ended = dataclasses.replace(run(PUSH, "omega", {600: 0.1, 1000: 0.2}), ended=True)
    lines = claims.claim_3([DCRL_PUSH, hgg, ended], PUSH)
    assert "0.1: 3.00x, 0.3: >3.33x, 0.5: >2.50x" in lines[3]
    assert lines[5] == "    its run ended at 1,000 env steps without 0.5: deciding needs a run of 1,200 env steps"
    assert verdict(lines) == "undecided within the budget"
    going = dataclasses.replace(ended, ended=False)  # the same curve with env steps still to run
    assert verdict(claims.claim_3([DCRL_PUSH, hgg, going], PUSH)) == "not yet"
    quicker = run(PUSH, "hgg", {400: 0.1})  # 2x at 0.1: against the claim, whatever OMEGA's run does
    assert verdict(claims.claim_3([DCRL_PUSH, quicker, ended], PUSH)) == "not reproduced"


def test_claim_3_waits_while_a_level_is_open_under_3x_even_if_the_others_are_decided():
    # 0.1 and 0.3 at 3x and more; 0.5 not reached in 1500 env steps: over 3.75x... only once 1200 is passed at 3x.
    dcrl = run(PUSH, "dcrl", {100: 0.1, 200: 0.3, 1000: 0.5})
    hgg = run(PUSH, "hgg", {300: 0.1, 600: 0.3, 1500: 0.4})
    omega = run(PUSH, "omega", {300: 0.1, 600: 0.3, 3000: 0.5})
    lines = claims.claim_3([dcrl, hgg, omega], PUSH)
    assert "0.1: 3.00x, 0.3: 3.00x, 0.5: >1.50x" in lines[1]
    assert verdict(lines) == "not yet"


def test_the_paper_refit_interval_is_the_dcrl_run_a_claim_reads_even_when_another_went_further():
    paper = run(PUSH, "dcrl", {100: 0.1}, refit=1600)
    frequent = run(PUSH, "dcrl", {100: 0.0, 200: 0.0, 300: 0.1}, refit=20)
    assert claims.pick([frequent, paper], PUSH, "dcrl") is paper


def write_run(folder: Path, settings: dict, curve: dict[int, float], precision_saved: bool = True) -> None:
    config = RunConfig.from_preset("paper", {"env_id": "dcrl/FetchPushObstacle-v0", **settings}).to_dict()
    if not precision_saved:
        del config["ddpg"]["precision"]
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    with (folder / "metrics.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=METRIC_COLUMNS)
        writer.writeheader()
        for steps, success in curve.items():
            writer.writerow({**dict.fromkeys(METRIC_COLUMNS, 0), "env_steps": steps, "test_success": success})


def test_run_folders_are_read_with_ours_d_apart_and_a_config_from_before_precision_marked_fp32(tmp_path):
    ours_d = {"curriculum": {"strategy": "dcrl", "ranking": "density"}, "ddpg": {"precision": "bf16"}}
    write_run(tmp_path / "a" / "ours_d", ours_d, {100: 0.0, 200: 0.25})
    write_run(tmp_path / "b", {"curriculum": {"strategy": "her"}}, {100: 0.0}, precision_saved=False)
    # A grid's variant is in its folder's name: an ablation is not the DCRL run the claims read.
    write_run(tmp_path / "dcrl_FetchPushObstacle-v0-dcrl-no-GE-s0", {}, {100: 0.5})
    (tmp_path / "not-a-run").mkdir()
    broken = tmp_path / "broken"
    write_run(broken, {}, {100: 0.0})
    (broken / "config.json").write_text("{not json")
    runs, skipped = claims.read_runs([tmp_path])
    by_method = {r.strategy: r for r in runs}
    assert set(by_method) == {"dcrl-density", "her", "dcrl-no-GE"}
    assert by_method["dcrl-density"].points == ((100, 0.0), (200, 0.25))
    assert by_method["dcrl-density"].precision == "bf16" and by_method["her"].precision == "fp32*"
    assert (
        by_method["dcrl-density"].first_reaching(0.2) == 200 and by_method["dcrl-density"].first_reaching(0.3) is None
    )
    assert claims.pick(runs, PUSH, "dcrl") is None
    assert len(skipped) == 1 and skipped[0].startswith(f"left out {broken}:")


def test_a_run_has_ended_at_its_folder_s_budget_or_its_stop_at_test_success(tmp_path):
    schedule = {"total_env_steps": 200, "stop_at_test_success": 0.95}
    write_run(tmp_path / "budget", {"schedule": schedule}, {100: 0.0, 200: 0.1})
    write_run(tmp_path / "stopped", {"schedule": schedule}, {100: 0.96})
    write_run(tmp_path / "going", {"schedule": schedule}, {100: 0.5})
    runs, _ = claims.read_runs([tmp_path])
    assert {r.folder.name: r.ended for r in runs} == {"budget": True, "stopped": True, "going": False}
    states = {r.folder.name: r.state for r in runs}
    assert states == {"budget": "ended", "stopped": "at target", "going": "unfinished"}
    rows = {row.rsplit("/", 1)[-1]: row for row in claims.runs_table(runs)[1 : len(runs) + 1]}
    assert all(f" {states[name]}  " in rows[name] for name in states)  # the table shows each run's state


def test_a_level_is_reached_where_a_mean_of_tests_in_a_row_first_reaches_it():
    lucky = run(PUSH, "hgg", {100: 0.2, 200: 0.0, 300: 0.0, 400: 0.1, 500: 0.1, 600: 0.15})
    assert lucky.first_reaching(0.1) == 100  # one test
    assert lucky.first_reaching(0.1, window=3) == 600  # (0.0 + 0.1 + 0.1) / 3 < 0.1 <= (0.1 + 0.1 + 0.15) / 3
    assert lucky.first_reaching(0.2, window=3) is None
    exact = run(PUSH, "hgg", {100: 0.0, 200: 0.0, 300: 0.3})  # a mean of exactly 0.1, whatever the float rounding
    assert exact.first_reaching(0.1, window=3) == 300
    lines = claims.claim_3([DCRL_PUSH, lucky], PUSH)
    # DCRL's 3-test means first reach 0.1 at 300 and 0.3 at 400, HGG's 0.1 at 600 and 0.3 not in its 600 env steps.
    assert lines[2] == "    the same on means of 3 tests in a row: 0.1: 2.00x, 0.3: >1.50x"


INAIR, SLIDE, THROW = "dcrl/FetchPnPInAir-v0", "FetchSlide-v4", "dcrl/FetchThrowBall-v0"


def test_a_runs_mean_success_weighs_each_test_by_the_env_steps_since_the_one_before_and_bounds_what_is_still_to_run():
    # Tests at 100 (0.0), 200 (0.4) and 400 (0.6): (0.0 * 100 + 0.4 * 100 + 0.6 * 200) / 400 = 0.4.
    going = run(PUSH, "her", {100: 0.0, 200: 0.4, 400: 0.6}, budget=800)
    assert going.mean_success(400) == (0.4, 0.4)
    assert going.mean_success(300) == ((0.4 * 100 + 0.6 * 100) / 300,) * 2  # a test cut at the horizon
    # To its budget of 800: 400 env steps to run, which may score anything from 0 to 1.
    assert going.mean_success(800) == (160 / 800, 560 / 800)
    # A run that stopped at its target keeps its last test for the env steps it skipped.
    stopped = dataclasses.replace(going, ended=True)
    assert stopped.stopped_at_target and stopped.reach == float("inf")
    assert stopped.mean_success(800) == ((160 + 400 * 0.6) / 800,) * 2
    at_budget = dataclasses.replace(run(PUSH, "her", {100: 0.0, 200: 0.4}, budget=200), ended=True)
    assert not at_budget.stopped_at_target and at_budget.reach == 200


def five_tasks(dcrl: dict[int, float], her: dict[int, float], budget: int = 400) -> list:
    """DCRL and HER on every task, each run ended at its budget."""
    return [
        dataclasses.replace(run(task, strategy, curve, budget=budget), ended=True)
        for task in claims.TASKS
        for strategy, curve in (("dcrl", dcrl), ("her", her))
    ]


def test_claim_1_compares_dcrl_with_every_baseline_on_every_task_and_waits_for_the_missing_ones():
    runs = five_tasks({200: 0.2, 400: 0.6}, {200: 0.0, 400: 0.5})  # 0.4 against 0.25 on each task
    lines = claims.claim_1(runs)
    assert "    her: 0.400 against 0.250 over 400 env steps: reproduced" in lines
    assert "    no run: cher, mep, hgg, omega, dcrl-density" in lines
    assert verdict(lines) == "not yet"  # four baselines and Ours_D have not run
    others = [
        dataclasses.replace(run(task, rival, {200: 0.1, 400: 0.1}, budget=400), ended=True)
        for task in claims.TASKS
        for rival in ("cher", "mep", "hgg", "omega", "dcrl-density")
    ]
    assert verdict(claims.claim_1(runs + others)) == "reproduced"
    # One task where HER scores as well as DCRL refutes it: a tie is not "best".
    tie = [r for r in runs if not (r.task == SLIDE and r.strategy == "her")]
    tie.append(dataclasses.replace(run(SLIDE, "her", {200: 0.4, 400: 0.4}, budget=400), ended=True))
    lines = claims.claim_1(tie + others)
    assert "    her: 0.400 against 0.400 over 400 env steps: not reproduced" in lines
    assert verdict(lines) == "not reproduced"


def test_claim_1_decides_a_pair_with_runs_still_going_only_once_no_remaining_test_can_change_it():
    # HGG stopped at its target (0.9 at 200): it stands at 0.9 to 400. DCRL has 200 of its 400 env steps to run.
    hgg = dataclasses.replace(run(PUSH, "hgg", {100: 0.5, 200: 0.9}, budget=400), ended=True)
    behind = run(PUSH, "dcrl", {100: 0.0, 200: 0.2}, budget=400)  # at most (0 + 20 + 200) / 400 = 0.55 < 0.8
    assert claims.outscores(behind, hgg) == ("0.050-0.550 against 0.800 over 400 env steps", "not reproduced")
    close = run(PUSH, "dcrl", {100: 0.8, 200: 0.9}, budget=400)  # 0.425 to 0.925: could still beat 0.8
    assert claims.outscores(close, hgg)[1] == "not yet"
    ahead = run(PUSH, "dcrl", {100: 1.0, 200: 1.0, 300: 1.0}, budget=400)  # 0.75 to 1.0: it may still fall below
    assert claims.outscores(ahead, hgg)[1] == "not yet"
    # Both stopped at their targets, at 200: compared over those env steps, HGG at (0.5 + 0.9) / 2.
    done = dataclasses.replace(run(PUSH, "dcrl", {100: 1.0, 200: 1.0}, budget=400), ended=True)
    assert claims.outscores(done, hgg) == ("1.000 against 0.700 over 200 env steps", "reproduced")


def test_a_pair_is_compared_over_the_env_steps_the_shorter_of_its_runs_stands_for():
    # HER ended at its budget of 300; DCRL has 100 of its 400 env steps to run: compared over 300, where both are known.
    her = dataclasses.replace(run(PUSH, "her", {100: 0.0, 200: 0.0, 300: 0.3}, budget=300), ended=True)
    dcrl = run(PUSH, "dcrl", {100: 0.0, 200: 0.3, 300: 0.3}, budget=400)
    assert claims.outscores(dcrl, her) == ("0.200 against 0.100 over 300 env steps", "reproduced")
    assert claims.outscores(her, dcrl) == ("0.100 against 0.200 over 300 env steps", "not reproduced")
    # Both stopped at their targets, at 200 and 300: over 300, the first keeping its last test for its last 100.
    early = dataclasses.replace(run(PUSH, "hgg", {100: 0.4, 200: 0.95}, budget=400), ended=True)
    late = dataclasses.replace(run(PUSH, "dcrl", {100: 0.0, 200: 0.5, 300: 0.95}, budget=400), ended=True)
    assert claims.outscores(late, early) == ("0.483 against 0.767 over 300 env steps", "not reproduced")


def test_claim_4_is_reproduced_when_every_other_baseline_outscores_omega_on_slide_and_throwball():
    def ended(task: str, strategy: str, curve: dict[int, float]):
        return dataclasses.replace(run(task, strategy, curve, budget=400), ended=True)

    baselines = [ended(t, s, {200: 0.2, 400: 0.4}) for t in (SLIDE, THROW) for s in ("her", "cher", "mep", "hgg")]
    omega = [ended(t, "omega", {200: 0.0, 400: 0.2}) for t in (SLIDE, THROW)]
    lines = claims.claim_4(baselines + omega)
    assert "    her: 0.300 against 0.100 over 400 env steps: reproduced" in lines
    assert verdict(lines) == "reproduced"
    assert verdict(claims.claim_4(baselines)) == "not yet"  # no OMEGA run
    assert verdict(claims.claim_4([r for r in baselines if r.strategy != "mep"] + omega)) == "not yet"
    strong = [ended(t, "omega", {200: 0.5, 400: 0.5}) for t in (SLIDE, THROW)]
    assert verdict(claims.claim_4(baselines + strong)) == "not reproduced"
