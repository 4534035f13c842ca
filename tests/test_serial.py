"""`dcrl train --serial`: one process, reproducible, writes its run folder."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.serial import SerialTrainer
from dcrl.core.config import RunConfig, Strategy
from dcrl.core.metrics import METRIC_COLUMNS
from dcrl.core.runs import read_metrics

from .harness import single_worker


def small_config(env_id: str = "FetchPush-v4", seed: int = 5) -> RunConfig:
    return single_worker(env_id=env_id, seed=seed, schedule={"total_env_steps": 1000, "eval_episodes": 2})


def first_transitions_and_weights(config: RunConfig):
    trainer = SerialTrainer(config)
    episodes = []
    while sum(e.length for e in episodes) < 1000:
        episodes.extend(trainer.collect_round())
    for episode in episodes:
        trainer.learner.add_episode(episode)
        trainer.strategy.observe_episode(episode)
    trainer.learner.use_curriculum(trainer.strategy.state())
    for _ in range(10):
        trainer.learner.update()
    weights = {name: tensor.clone() for name, tensor in trainer.learner.ddpg.actor.state_dict().items()}
    trainer.close()
    return episodes, weights


def test_two_serial_runs_with_one_seed_are_identical():
    torch.set_num_threads(1)
    episodes_a, weights_a = first_transitions_and_weights(small_config())
    episodes_b, weights_b = first_transitions_and_weights(small_config())
    assert sum(e.length for e in episodes_a) >= 1000
    for a, b in zip(episodes_a, episodes_b, strict=True):
        for name in ("observation", "achieved_goal", "action", "goal", "desired_goal"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in weights_a:
        torch.testing.assert_close(weights_a[name], weights_b[name], rtol=0, atol=0)


def test_another_seed_gives_another_run():
    episodes_a, _ = first_transitions_and_weights(small_config(seed=5))
    episodes_b, _ = first_transitions_and_weights(small_config(seed=6))
    assert not np.array_equal(episodes_a[0].action, episodes_b[0].action)


def test_the_actors_of_one_run_play_different_episodes():
    trainer = SerialTrainer(small_config())
    first, second = trainer.collect_round()
    trainer.close()
    assert not np.array_equal(first.desired_goal, second.desired_goal)
    assert not np.array_equal(first.action, second.action)


def test_serial_run_holds_the_samples_per_insert_ratio_and_writes_the_run_folder(tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "train",
            "--serial",
            "--preset",
            "single-worker",
            "--env",
            "FetchReach-v4",
            "--steps",
            "600",
            "--eval-every",
            "300",
            "--eval-episodes",
            "2",
            "--run-dir",
            str(tmp_path / "run"),
        ],  # fmt: skip
    )
    assert result.exit_code == 0, result.output
    first_cells = [line.split()[0] for line in result.output.splitlines() if line.strip()]
    assert "test success" in result.output and {"300", "600"} <= set(first_cells)  # the header, a row per epoch
    run = tmp_path / "run"
    config = RunConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert config.env_id == "FetchReach-v4" and config.curriculum.alpha == 0.5  # resolved
    rows = read_metrics(run)
    assert [row["env_steps"] for row in rows] == [300, 600]
    assert set(rows[0]) == set(METRIC_COLUMNS)
    # Reverb's zero-error line: (inserted - min_size) * ratio samples, in whole batches of 256.
    expected_updates = int((600 - config.schedule.min_replay_transitions) * config.schedule.samples_per_insert // 256)
    assert rows[-1]["updates"] == pytest.approx(expected_updates, abs=1)
    assert (run / "checkpoints" / "resume.pt").is_file()
    assert list(run.glob("events.out.tfevents.*"))


def test_her_strategy_never_replaces_goals():
    config = small_config()
    config = dataclasses.replace(config, curriculum=dataclasses.replace(config.curriculum, strategy=Strategy.HER))
    trainer = SerialTrainer(config)
    for _ in range(15):
        trainer.insert(trainer.collect_round())
    tally = trainer.loop.tally
    state = trainer.strategy.state()
    trainer.close()
    assert tally.episodes == 30 and tally.explorations == 0
    assert state.epsilon == 0.0 and state.payload is None
