"""Paper-style learning curves: runs grouped by task, strategy and settings; mean and standard error across seeds."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.plots.curves import Curve, curves_from_runs, describe, mean_and_standard_error
from dcrl.app.plots.figure import legend_label, marker_for, panels
from dcrl.app.plots.grouping import EmptyRunError, curve_labels, flat_settings, group_runs, make_run, read_run
from dcrl.core.config import CurriculumConfig, RunConfig, ScheduleConfig, Strategy
from dcrl.core.metrics import METRIC_COLUMNS

HER = RunConfig(curriculum=CurriculumConfig(strategy=Strategy.HER))
ALPHA = RunConfig(curriculum=CurriculumConfig(alpha=0.3))


def rows(successes, every=1000):
    return [{"env_steps": float((index + 1) * every), "test_success": s} for index, s in enumerate(successes)]


def run_of(name, config, successes, every=1000):
    return make_run(Path(name), config.to_dict(), rows(successes, every))


def write_run(folder, config, successes, every=1000):
    """A run folder written by hand: config.json as a run writes it, metrics.csv with the columns of core/metrics.py."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    with (folder / "metrics.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=METRIC_COLUMNS)
        writer.writeheader()
        for index, success in enumerate(successes):
            row = dict.fromkeys(METRIC_COLUMNS, 0)
            row.update(env_steps=(index + 1) * every, test_success=success)
            writer.writerow(row)
    return folder


def the_issues_runs(tmp_path):
    """Two seed-0 runs of different settings, plus seeds 3 and 4 of the first one's settings (one with another
    budget and device, which are not settings of the experiment)."""
    return [
        write_run(tmp_path / "a-s0", RunConfig(seed=0), [0.1, 0.3]),
        write_run(tmp_path / "alpha-s0", dataclasses.replace(ALPHA, seed=0), [0.5, 0.9]),
        write_run(tmp_path / "a-s3", RunConfig(seed=3), [0.3, 0.5]),
        write_run(
            tmp_path / "a-s4",
            RunConfig(seed=4, device="cpu", schedule=ScheduleConfig(total_env_steps=2000), run_dir="elsewhere"),
            [0.5, 0.7],
        ),
    ]


# --- settings, grouping, labels -------------------------------------------------------------------------------------


def test_settings_are_the_config_less_seed_folder_threads_device_and_budget():
    flat = flat_settings(
        {
            "seed": 3,
            "run_dir": "x",
            "device": "cpu",
            "torch_threads": 1,
            "env_id": "FetchPush-v4",
            "schedule": {"total_env_steps": 10, "stop_at_test_success": 0.9, "eval_episodes": 10},
            "curriculum": {"alpha": None, "strategy": "dcrl"},
        }
    )
    assert flat == {
        "env_id": "FetchPush-v4",
        "schedule.eval_episodes": 10,
        "curriculum.alpha": None,
        "curriculum.strategy": "dcrl",
    }


def test_a_run_keeps_its_task_strategy_seed_and_points_apart_from_its_settings():
    run = run_of("r", dataclasses.replace(HER, seed=7), [0.25, 0.5])
    assert (run.env_id, run.strategy, run.seed) == ("FetchPush-v4", "her", 7)
    assert run.points == ((1000, 0.25), (2000, 0.5))
    keys = dict(run.settings)
    assert "seed" not in keys and "env_id" not in keys and "curriculum.strategy" not in keys
    assert keys["curriculum.alpha"] is None and keys["ddpg.gamma"] == 0.98
    with pytest.raises(EmptyRunError, match="no test results"):
        make_run(Path("empty"), HER.to_dict(), [])


def test_runs_that_differ_only_by_seed_budget_or_device_are_one_group():
    a = run_of("a", RunConfig(seed=0), [0.1])
    b = run_of("b", RunConfig(seed=1, device="cpu", torch_threads=2, schedule=ScheduleConfig(total_env_steps=5)), [0.2])
    assert a.settings == b.settings
    assert len(group_runs([a, b])) == 1


def test_two_seed_zero_runs_of_different_settings_plus_seeds_3_and_4_are_two_groups():
    runs = [
        run_of("a-s0", RunConfig(seed=0), [0.1]),
        run_of("alpha-s0", dataclasses.replace(ALPHA, seed=0), [0.5]),
        run_of("a-s3", RunConfig(seed=3), [0.3]),
        run_of("a-s4", RunConfig(seed=4), [0.5]),
    ]
    groups = group_runs(runs)
    assert [group.seeds for group in groups] == [(0,), (0, 3, 4)]  # sorted by settings: alpha "0.3" before "null"
    assert [[str(run.folder) for run in group.runs] for group in groups] == [["alpha-s0"], ["a-s0", "a-s3", "a-s4"]]
    assert [group.merged for group in groups] == [(), ()]
    assert curve_labels(groups) == [
        "FetchPush-v4 dcrl (curriculum.alpha=0.3)",
        "FetchPush-v4 dcrl (curriculum.alpha=null)",
    ]

    (merged,) = group_runs(runs, merge_settings=True)
    assert merged.seeds == (0, 3, 4) and len(merged.runs) == 4  # three distinct seeds in four runs
    assert merged.merged == ("curriculum.alpha",)
    assert dict(merged.settings)["curriculum.alpha"] == (0.3, None)
    assert curve_labels([merged]) == ["FetchPush-v4 dcrl (curriculum.alpha=0.3|null)"]


def test_labels_show_only_what_differs_within_a_task():
    # her and dcrl at the same settings: the strategy tells them apart.
    groups = group_runs([run_of("h", HER, [0.1]), run_of("d", RunConfig(), [0.1])])
    assert curve_labels(groups) == ["FetchPush-v4 dcrl", "FetchPush-v4 her"]
    # Other tasks' settings are not compared with this task's: each task is its own panel.
    reach = dataclasses.replace(ALPHA, env_id="FetchReach-v4")
    groups = group_runs([run_of("h", HER, [0.1]), run_of("r", reach, [0.1])])
    assert curve_labels(groups) == ["FetchPush-v4 her", "FetchReach-v4 dcrl"]
    # A setting that differs across strategies of one task is named on every curve of the task.
    groups = group_runs([run_of("h", HER, [0.1]), run_of("d", ALPHA, [0.1])])
    assert curve_labels(groups) == [
        "FetchPush-v4 dcrl (curriculum.alpha=0.3)",
        "FetchPush-v4 her (curriculum.alpha=null)",
    ]
    ablated = RunConfig(curriculum=CurriculumConfig(goal_exploration=False, ranking="density"))
    groups = group_runs([run_of("d", RunConfig(), [0.1]), run_of("x", ablated, [0.1])])
    assert curve_labels(groups) == [
        "FetchPush-v4 dcrl (curriculum.goal_exploration=false, curriculum.ranking=density)",
        "FetchPush-v4 dcrl (curriculum.goal_exploration=true, curriculum.ranking=entropy)",
    ]


@pytest.mark.parametrize("merge", [False, True])
def test_two_runs_of_one_group_with_one_seed_are_refused_naming_both(merge):
    runs = [run_of("first", RunConfig(seed=2), [0.1]), run_of("second", RunConfig(seed=2), [0.2])]
    with pytest.raises(ValueError, match="first and second are both seed 2 of FetchPush-v4 dcrl"):
        group_runs(runs, merge_settings=merge)


# --- aggregation ----------------------------------------------------------------------------------------------------


def test_mean_and_standard_error_at_the_steps_every_run_reached():
    steps, mean, error = mean_and_standard_error([[(1000, 0.2), (2000, 0.4)], [(1000, 0.4), (2000, 0.8), (3000, 0.9)]])
    np.testing.assert_array_equal(steps, [1000, 2000])  # 3000: only one run got there
    np.testing.assert_allclose(mean, [0.3, 0.6])
    # sample std / sqrt(n): |a - b| / sqrt(2) / sqrt(2) = |a - b| / 2
    np.testing.assert_allclose(error, [0.1, 0.2])
    steps, mean, error = mean_and_standard_error([[(5000, 0.7)]])
    assert steps.tolist() == [5000] and mean.tolist() == [0.7] and error.tolist() == [0.0]  # one run: no error


def reference_mean_and_error(points_by_run):
    tables = [dict(points) for points in points_by_run]
    common = sorted(step for step in tables[0] if all(step in table for table in tables))
    means, errors = [], []
    for step in common:
        values = [table[step] for table in tables]
        n = len(values)
        mean = sum(values) / n
        means.append(mean)
        errors.append(math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) / math.sqrt(n) if n > 1 else 0.0)
    return common, means, errors


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.dictionaries(st.sampled_from([1000, 2000, 3000, 4000]), st.floats(0, 1), min_size=1).map(
            lambda d: sorted(d.items())
        ),
        min_size=1,
        max_size=5,
    )
)
def test_mean_and_standard_error_match_a_plain_reference(points_by_run):
    common, means, errors = reference_mean_and_error(points_by_run)
    if not common:
        with pytest.raises(ValueError, match="share no env-step"):
            mean_and_standard_error(points_by_run)
        return
    steps, mean, error = mean_and_standard_error(points_by_run)
    assert steps.tolist() == common
    np.testing.assert_allclose(mean, means, atol=1e-12)
    np.testing.assert_allclose(error, errors, atol=1e-12)


def test_curves_count_distinct_seeds_and_refuse_runs_that_share_no_step():
    runs = [run_of("a-s0", RunConfig(seed=0), [0.1, 0.3]), run_of("a-s3", RunConfig(seed=3), [0.3, 0.5, 0.6])]
    (curve,) = curves_from_runs(runs)
    assert curve.seeds == (0, 3) and curve.folders == (Path("a-s0"), Path("a-s3"))
    np.testing.assert_allclose(curve.mean, [0.2, 0.4])
    assert curve.longest_run_points == 3
    assert describe(curve) == (
        "FetchPush-v4 dcrl: seeds 0, 3 (2 runs); final 0.40 +- 0.10 at 2,000 env steps "
        "(2 points every run reached, of up to 3); a-s0, a-s3"
    )
    assert legend_label(curve) == "FetchPush-v4 dcrl (2 seeds)"
    apart = [run_of("x-s0", RunConfig(seed=0), [0.1], every=1000), run_of("x-s1", RunConfig(seed=1), [0.1], every=1500)]
    with pytest.raises(
        ValueError, match=r"share no env-step point.*x-s0 \(env steps 1,000\), x-s1 \(env steps 1,500\)"
    ):
        curves_from_runs(apart)
    with pytest.raises(ValueError, match="no runs"):
        curves_from_runs([])


def test_merged_curves_say_so_and_count_runs_apart_from_seeds():
    runs = [run_of("a-s0", RunConfig(seed=0), [0.2]), run_of("b-s0", dataclasses.replace(ALPHA, seed=0), [0.4])]
    (curve,) = curves_from_runs(runs, merge_settings=True)
    assert curve.seeds == (0,) and curve.merged == ("curriculum.alpha",)
    assert legend_label(curve) == "FetchPush-v4 dcrl (curriculum.alpha=0.3|null) (1 seed, 2 runs)"
    assert describe(curve).startswith(
        "FetchPush-v4 dcrl (curriculum.alpha=0.3|null): seed 0 (2 runs; settings merged: curriculum.alpha); final 0.30"
    )


def curve(env_id, points):
    steps = np.arange(1, points + 1) * 1000
    return Curve(env_id, env_id, steps, np.zeros(points), np.zeros(points), (0,), (Path("x"),))


def test_panels_are_one_per_task_and_short_curves_get_markers():
    curves = [curve("FetchReach-v4", 5), curve("FetchPush-v4", 1), curve("FetchReach-v4", 2)]
    assert [(task, len(members)) for task, members in panels(curves)] == [("FetchPush-v4", 1), ("FetchReach-v4", 2)]
    assert [marker_for(curve("t", n)) for n in (1, 2, 3, 10)] == ["o", "o", None, None]


# --- the command ----------------------------------------------------------------------------------------------------


@pytest.fixture
def saved_figures(monkeypatch):
    """The figures `dcrl plot` saves, to look at their panels and lines."""
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    figures = []
    original = Figure.savefig

    def record(self, *args, **kwargs):
        figures.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", record)
    return figures


def invoke(*args):
    return CliRunner().invoke(app, ["plot", *map(str, args)])


def test_plot_groups_by_settings_counts_distinct_seeds_and_says_what_it_grouped(tmp_path, saved_figures):
    folders = the_issues_runs(tmp_path)
    out = tmp_path / "figure.png"
    result = invoke(*folders, "--out", out)
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = result.output.splitlines()
    assert lines[0] == (
        f"FetchPush-v4 dcrl (curriculum.alpha=0.3): seed 0 (1 run); final 0.90 (one run: no standard "
        f"error) at 2,000 env steps; {tmp_path / 'alpha-s0'}"
    )
    assert lines[1] == (
        "FetchPush-v4 dcrl (curriculum.alpha=null): seeds 0, 3, 4 (3 runs); final 0.50 +- 0.12 at 2,000 env steps; "
        + ", ".join(str(tmp_path / name) for name in ("a-s0", "a-s3", "a-s4"))
    )  # mean of 0.3, 0.5, 0.7; standard error 0.2 / sqrt(3) = 0.115
    assert lines[2] == f"wrote {out}" and "4 seeds" not in result.output
    (figure,) = saved_figures
    (axes,) = figure.axes
    assert axes.get_title() == "FetchPush-v4"
    assert [text.get_text() for text in axes.get_legend().get_texts()] == [
        "FetchPush-v4 dcrl (curriculum.alpha=0.3) (1 seed)",
        "FetchPush-v4 dcrl (curriculum.alpha=null) (3 seeds)",
    ]
    assert "s.e." in axes.get_ylabel()


def test_merge_settings_averages_across_settings_and_says_so(tmp_path, saved_figures):
    result = invoke(*the_issues_runs(tmp_path), "--out", tmp_path / "f.png", "--merge-settings")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].startswith("--merge-settings: ")
    assert lines[1].startswith(
        "FetchPush-v4 dcrl (curriculum.alpha=0.3|null): seeds 0, 3, 4 (4 runs; settings merged: curriculum.alpha); "
        "final 0.60 +- 0.13 at 2,000 env steps"  # mean of 0.3, 0.9, 0.5, 0.7; s.e. sqrt(0.2 / 3) / 2 = 0.129
    )
    assert len(lines) == 3


def test_runs_of_different_tasks_are_two_panels(tmp_path, saved_figures):
    push = write_run(tmp_path / "push-s0", HER, [0.1, 0.2, 0.3])
    reach = write_run(tmp_path / "reach-s0", dataclasses.replace(HER, env_id="FetchReach-v4"), [0.5, 0.9, 1.0])
    result = invoke(push, reach, "--out", tmp_path / "f.png", "--title", "two tasks")
    assert result.exit_code == 0, result.output
    assert [line.split(":")[0] for line in result.output.splitlines()[:2]] == ["FetchPush-v4 her", "FetchReach-v4 her"]
    (figure,) = saved_figures
    assert [axes.get_title() for axes in figure.axes] == ["FetchPush-v4", "FetchReach-v4"]
    assert [len(axes.lines) for axes in figure.axes] == [1, 1]
    assert figure.get_suptitle() == "two tasks"


def test_a_single_point_curve_is_drawn_with_a_marker(tmp_path, saved_figures):
    single = write_run(tmp_path / "her-s0", HER, [0.4])
    long = write_run(tmp_path / "dcrl-s0", RunConfig(), [0.1, 0.2, 0.3, 0.4])
    result = invoke(single, long, "--out", tmp_path / "f.png")
    assert result.exit_code == 0, result.output
    (axes,) = saved_figures[0].axes
    (errorbar,) = axes.containers  # the short curve: a marker with its error bar, not a band of no width
    assert errorbar.get_label() == "FetchPush-v4 her (1 seed)"
    point = errorbar.lines[0]
    assert point.get_marker() == "o" and point.get_markersize() > 0 and point.get_xdata().tolist() == [1000]
    (line,) = [line for line in axes.lines if line.get_label() == "FetchPush-v4 dcrl (1 seed)"]
    assert line.get_marker() == "None" and len(line.get_xdata()) == 4


def test_empty_or_missing_metrics_fail_loudly_unless_skipped(tmp_path, saved_figures):
    good = write_run(tmp_path / "good", RunConfig(), [0.1, 0.2])
    empty = write_run(tmp_path / "empty", RunConfig(seed=1), [])  # the header only: no evaluation yet
    missing = write_run(tmp_path / "missing", RunConfig(seed=2), [])
    (missing / "metrics.csv").unlink()
    out = tmp_path / "f.png"
    result = invoke(good, empty, missing, "--out", out)
    assert result.exit_code == 2
    assert f"runs without test results (empty or missing metrics.csv): {empty}, {missing}" in result.output
    assert not out.exists() and not saved_figures

    result = invoke(good, empty, missing, "--out", out, "--skip-empty")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[0] == f"skipped (no test results): {empty}, {missing}"
    assert "seed 0 (1 run)" in result.output and out.exists()

    result = invoke(empty, missing, "--out", out, "--skip-empty")
    assert result.exit_code == 2 and "no run has test results" in result.output


def test_plot_refuses_duplicate_seeds_other_folders_and_no_folders(tmp_path):
    first = write_run(tmp_path / "first", RunConfig(seed=2), [0.1])
    second = write_run(tmp_path / "second", RunConfig(seed=2), [0.2])
    result = invoke(first, second, "--out", tmp_path / "f.png")
    assert result.exit_code == 2 and f"{first} and {second} are both seed 2" in result.output
    result = invoke(tmp_path)
    assert result.exit_code == 2 and "not run folders" in result.output
    assert invoke().exit_code == 2  # no folder at all
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{")
    result = invoke(tmp_path / "broken")
    assert result.exit_code == 2 and "is not a run's config" in result.output


def test_read_run_tells_empty_runs_from_broken_ones(tmp_path):
    folder = write_run(tmp_path / "r", RunConfig(seed=5), [])
    with pytest.raises(EmptyRunError):
        read_run(folder)
    (folder / "metrics.csv").write_text("env_steps,test_success\n1000,\n")
    with pytest.raises(ValueError, match="cannot be read") as caught:
        read_run(folder)
    assert not isinstance(caught.value, EmptyRunError)


def test_epochs_are_those_of_the_runs_preset_and_mixed_epochs_are_refused(tmp_path, saved_figures):
    from dcrl.app.plots.curves import preset_epoch_env_steps

    paper = RunConfig.from_preset("paper", {"schedule": {"eval_every_env_steps": 20_000}})  # tested 4x an epoch
    write_run(tmp_path / "paper-s0", paper, [0.1], every=20_000)
    assert preset_epoch_env_steps([tmp_path / "paper-s0"]) == 80_000  # the paper's 1,600 episodes of 50 steps
    write_run(tmp_path / "single-s0", RunConfig.from_preset("single-worker"), [0.1])
    with pytest.raises(ValueError, match="different epochs"):
        preset_epoch_env_steps([tmp_path / "paper-s0", tmp_path / "single-s0"])
    result = invoke(tmp_path / "paper-s0", "--out", tmp_path / "f.png", "--epochs")
    assert result.exit_code == 0, result.output
    (axes,) = saved_figures[0].axes
    assert axes.get_xlabel() == "epoch (80,000 env steps)"
    assert axes.lines[0].get_xdata().tolist() == [0.25]
    result = invoke(tmp_path / "paper-s0", tmp_path / "single-s0", "--out", tmp_path / "f.png", "--epochs")
    assert result.exit_code == 2 and "different epochs" in result.output


def test_env_step_ticks_are_short_counts():
    from dcrl.app.plots.figure import short_count

    assert [short_count(v) for v in (0, 500, 20_000, 400_000, 1_000_000, 1_500_000)] == [
        "0", "500", "20k", "400k", "1M", "1.5M"
    ]  # fmt: skip


def test_plot_draws_another_metrics_column_on_request_and_refuses_an_unknown_one(tmp_path, saved_figures):
    folder = write_run(tmp_path / "q-s0", HER, [0.1, 0.2, 0.4])
    lines = (folder / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    q = header.index("mean_q")
    rewritten = [lines[0]]
    for value, line in zip((-5.0, -7.5, -6.0), lines[1:], strict=True):
        cells = line.split(",")
        cells[q] = str(value)
        rewritten.append(",".join(cells))
    (folder / "metrics.csv").write_text("\n".join(rewritten) + "\n")
    result = invoke(folder, "--out", tmp_path / "q.png", "--metric", "mean_q")
    assert result.exit_code == 0, result.output
    (figure,) = saved_figures
    (axes,) = figure.axes
    assert list(axes.get_lines()[0].get_ydata()) == [-5.0, -7.5, -6.0]  # the Q column, not the test success
    assert axes.get_ylabel().startswith("mean Q") and axes.get_ylim()[0] < -7.5
    unknown = invoke(folder, "--out", tmp_path / "x.png", "--metric", "q")
    assert unknown.exit_code == 2 and "metric 'q'; allowed: test_success, mean_q" in unknown.output
