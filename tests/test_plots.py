"""Paper-style learning curves: mean and standard error across seeds, grouped by method."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dcrl.cli import app
from dcrl.config import CurriculumConfig, RunConfig, Strategy
from dcrl.plots import aggregate, load_curves, run_label
from dcrl.runs import EpochMetrics, RunFolder


def test_aggregate_is_the_mean_and_standard_error_at_shared_steps():
    curve = aggregate([[(1000, 0.2), (2000, 0.4)], [(1000, 0.4), (2000, 0.8), (3000, 0.9)]], "x")
    np.testing.assert_array_equal(curve.env_steps, [1000, 2000])  # 3000: only one seed got there
    np.testing.assert_allclose(curve.mean, [0.3, 0.6])
    # sample std / sqrt(n): |a - b| / sqrt(2) / sqrt(2) = |a - b| / 2
    np.testing.assert_allclose(curve.standard_error, [0.1, 0.2])
    assert curve.seeds == 2


def test_labels_name_the_method_and_its_ablations():
    assert run_label(RunConfig(curriculum=CurriculumConfig(strategy=Strategy.HER))) == "her"
    assert run_label(RunConfig()) == "dcrl-entropy"
    ablated = RunConfig(curriculum=CurriculumConfig(goal_exploration=False, transition_augmentation=False))
    assert run_label(ablated) == "dcrl-entropy w/o GE+TA"


def write_run(path, config, successes):
    run = RunFolder(path, config, tensorboard=False)
    for index, success in enumerate(successes):
        fields = {f.name: 0.0 for f in dataclasses.fields(EpochMetrics)}
        fields.update(env_steps=(index + 1) * 1000, episodes=0, updates=0, test_success=success)
        run.log_epoch(EpochMetrics(**fields))
    run.close()


def test_plot_command_groups_seeds_and_writes_the_figure(tmp_path):
    pytest.importorskip("matplotlib")
    her = RunConfig(curriculum=CurriculumConfig(strategy=Strategy.HER))
    write_run(tmp_path / "her-s0", dataclasses.replace(her, seed=0), [0.0, 0.2])
    write_run(tmp_path / "her-s1", dataclasses.replace(her, seed=1), [0.2, 0.4])
    write_run(tmp_path / "dcrl-s0", RunConfig(seed=0), [0.5, 0.9])
    curves = {curve.label: curve for curve in load_curves(sorted(tmp_path.iterdir()))}
    assert curves["her"].seeds == 2 and curves["dcrl-entropy"].seeds == 1
    np.testing.assert_allclose(curves["her"].mean, [0.1, 0.3])
    out = tmp_path / "figure.png"
    result = CliRunner().invoke(app, ["plot", *map(str, sorted(tmp_path.glob("*-s*"))), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "her" in result.output and "2 seeds" in result.output
    assert json.loads((tmp_path / "her-s0" / "config.json").read_text())["seed"] == 0


def test_plot_refuses_folders_that_are_not_runs(tmp_path):
    result = CliRunner().invoke(app, ["plot", str(tmp_path)])
    assert result.exit_code == 2 and "not run folders" in result.output


def test_epochs_are_those_of_the_runs_preset_and_mixed_epochs_are_refused(tmp_path):
    from dcrl.plots import preset_epoch_env_steps

    paper = RunConfig.from_preset("paper", {"schedule": {"eval_every_env_steps": 20_000}})  # tested 4x an epoch
    write_run(tmp_path / "paper-s0", paper, [0.1])
    assert preset_epoch_env_steps([tmp_path / "paper-s0"]) == 80_000  # the paper's 1,600 episodes of 50 steps
    write_run(tmp_path / "single-s0", RunConfig.from_preset("single-worker"), [0.1])
    with pytest.raises(ValueError, match="different epochs"):
        preset_epoch_env_steps([tmp_path / "paper-s0", tmp_path / "single-s0"])
