"""`dcrl play`: a run's policy loaded from its run folder and played deterministically; `dcrl --version`."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import dcrl
from dcrl.agent.policy import Policy
from dcrl.checkpoint import load_checkpoint, save_atomically, snapshot_from_state
from dcrl.cli import app
from dcrl.data import Episode
from dcrl.envs import make_env
from dcrl.play import PlayError, load_policy, newest_checkpoint, play
from dcrl.runs import load_run_config, read_metrics
from dcrl.services.learner.loop import TrainingLoop

from .harness import ProcessOwner

RATE = re.compile(r"^success rate ([\d.]+) \((\d+)/(\d+)\) on FetchReach-v4$", re.MULTILINE)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny serial FetchReach run, evaluated once, at its end (1,000 env steps: a test success of neither 0 nor 1
    on this machine, so reproducing it is not a coincidence of an untrained policy)."""
    path = tmp_path_factory.mktemp("play") / "run"
    result = CliRunner().invoke(
        app,
        ["train", "--serial", "--preset", "single-worker", "--env", "FetchReach-v4", "--steps", "1000",
         "--eval-every", "1000", "--eval-episodes", "10", "--torch-threads", "1", "--run-dir", str(path)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return path


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


def test_play_prints_one_line_per_episode_and_the_success_rate(run: Path) -> None:
    result = CliRunner().invoke(app, ["play", str(run), "--episodes", "3"])
    assert result.exit_code == 0, result.output
    episodes = [line for line in lines(result.output) if line.startswith("episode ")]
    assert [line.split(":")[0] for line in episodes] == ["episode 1/3", "episode 2/3", "episode 3/3"]
    assert all((" success " in line) != (" failure " in line) for line in episodes)
    rate = RATE.search(result.output)
    assert rate is not None, result.output
    successes = sum(" success " in line for line in episodes)
    assert (int(rate.group(2)), int(rate.group(3))) == (successes, 3)
    assert float(rate.group(1)) == pytest.approx(successes / 3, abs=0.005)
    assert f"{run / 'checkpoints' / 'resume.pt'}" in result.output  # the newest checkpoint, named


def test_play_with_the_runs_seed_and_final_checkpoint_reproduces_its_evaluation(run: Path) -> None:
    """The run was evaluated once, at its end: with its own seed and its eval_episodes (the default), play meets the
    same task goals with the same policy, so its success rate is the test success metrics.csv recorded.

    Only a run's first evaluation can be replayed this way: the evaluation env is seeded once and each later
    evaluation continues its stream where the one before left it.
    """
    result = CliRunner().invoke(app, ["play", str(run)])
    assert result.exit_code == 0, result.output
    rate = RATE.search(result.output)
    assert rate is not None, result.output
    (row,) = read_metrics(run)
    assert int(rate.group(3)) == load_run_config(run).schedule.eval_episodes == 10
    assert int(rate.group(2)) / 10 == row["test_success"]


def test_load_policy_rebuilds_the_policy_the_run_acted_and_was_evaluated_with(run: Path) -> None:
    """Against what the serial trainer kept itself: the snapshot its actors and its evaluation ran, in resume.pt."""
    config, policy = load_policy(run)
    state = load_checkpoint(run / "checkpoints" / "resume.pt")
    kept = Policy.from_snapshot(snapshot_from_state(state["snapshot"]), config.task, config.ddpg)
    rng = np.random.default_rng(0)
    for _ in range(20):
        observation = rng.normal(size=config.task.observation_dim).astype(np.float32)
        goal = rng.normal(1.0, 0.2, size=config.task.goal_dim).astype(np.float32)
        np.testing.assert_array_equal(policy.act(observation, goal), kept.act(observation, goal))
    # And the run's own evaluation code on a fresh evaluation env, seeded as the run's was, gives play's result.
    loop = TrainingLoop(config, None)
    try:
        evaluated = loop.test(policy)
    finally:
        loop.close()
    assert np.mean(play(config, policy, config.schedule.eval_episodes, config.seed)) == evaluated


def played_goals(run: Path, seed: int) -> tuple[list[bool], list[np.ndarray]]:
    config, policy = load_policy(run)
    goals: list[np.ndarray] = []
    successes = play(config, policy, 3, seed, on_episode=lambda index, episode: goals.append(episode.goal))
    return successes, goals


def test_one_seed_plays_the_same_episodes_and_another_seed_other_goals(run: Path) -> None:
    successes, goals = played_goals(run, 7)
    again, goals_again = played_goals(run, 7)
    _, other_goals = played_goals(run, 8)
    assert successes == again
    np.testing.assert_array_equal(np.stack(goals), np.stack(goals_again))
    assert not np.array_equal(np.stack(goals), np.stack(other_goals))
    assert len({tuple(goal) for goal in goals}) == 3  # each episode draws its own goal


class StandStill:
    """A scripted policy that never moves the gripper."""

    version = 0

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.zeros(4, dtype=np.float32)


def test_a_given_goal_is_pursued_and_judged_instead_of_the_tasks(run: Path) -> None:
    config = load_run_config(run)
    env = make_env("FetchReach-v4")
    start = env.reset(seed=0)[0]["achieved_goal"].copy()  # the gripper starts at the same place every episode
    env.close()
    episodes: list[Episode] = []
    at_start = play(config, StandStill(), 2, 0, goal=start, on_episode=lambda i, e: episodes.append(e))
    away = play(config, StandStill(), 2, 0, goal=start + [0.3, 0.0, 0.0])
    assert at_start == [True, True] and away == [False, False]
    for episode in episodes:
        np.testing.assert_allclose(episode.goal, start, atol=1e-6)
        np.testing.assert_allclose(episode.desired_goal, start, atol=1e-6)
    with pytest.raises(ValueError, match="3 finite numbers"):
        play(config, StandStill(), 1, 0, goal=[1.0, 2.0])


def test_play_takes_a_goal_and_a_checkpoint_on_the_command_line(run: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["play", str(run), "--episodes", "2", "--goal", "1.3", "0.75", "0.55", "--seed", "3",
         "--checkpoint", str(run / "checkpoints" / "resume.pt")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    episodes = [line for line in lines(result.output) if line.startswith("episode ")]
    assert len(episodes) == 2 and all("goal 1.300 0.750 0.550" in line for line in episodes)
    assert "seed 3" in result.output


def test_the_newest_checkpoint_is_the_one_furthest_into_training(tmp_path: Path) -> None:
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    save_atomically({"env_steps": 1000}, folder / "resume.pt")
    torch.save({}, folder / "step_000000500.pt")
    assert newest_checkpoint(tmp_path) == folder / "resume.pt"
    torch.save({}, folder / "step_000001000.pt")  # the same env steps: the resume checkpoint, written after
    assert newest_checkpoint(tmp_path) == folder / "resume.pt"
    torch.save({}, folder / "step_000002000.pt")  # a run killed mid-epoch after a step checkpoint
    assert newest_checkpoint(tmp_path) == folder / "step_000002000.pt"


def one_error_line(arguments: list[str]) -> str:
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 2, result.output
    assert len(lines(result.output)) == 1 and "Traceback" not in result.output, result.output
    return result.output


def test_user_errors_give_exit_code_2_and_one_line(run: Path, tmp_path: Path) -> None:
    assert "no run folder at" in one_error_line(["play", str(tmp_path / "missing")])
    assert "no config.json" in one_error_line(["play", str(tmp_path)])
    fresh = tmp_path / "fresh"  # a run that has not finished its first epoch
    (fresh / "checkpoints").mkdir(parents=True)
    (fresh / "config.json").write_text((run / "config.json").read_text())
    assert "no policy checkpoint yet" in one_error_line(["play", str(fresh)])
    assert "no checkpoint at" in one_error_line(["play", str(run), "--checkpoint", str(tmp_path / "nope.pt")])
    not_torch = ["play", str(run), "--checkpoint", str(run / "metrics.csv")]
    assert "not a file torch.save wrote" in one_error_line(not_torch)
    curriculum = tmp_path / "curriculum-resume.pt"
    save_atomically({"format": 1, "strategy": {}}, curriculum)
    assert "holds no policy" in one_error_line(["play", str(run), "--checkpoint", str(curriculum)])
    state = load_checkpoint(run / "checkpoints" / "resume.pt")
    state["learner"]["config"]["env_id"] = "FetchPush-v4"
    other_task = tmp_path / "push.pt"
    save_atomically(state, other_task)
    assert "is a checkpoint of FetchPush-v4" in one_error_line(["play", str(run), "--checkpoint", str(other_task)])
    with pytest.raises(PlayError):
        load_policy(fresh)


def test_version_prints_the_package_version() -> None:
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"dcrl {dcrl.__version__}"


def test_load_policy_is_exported_lazily(processes: ProcessOwner) -> None:
    script = (
        "import sys\n"
        "import dcrl\n"
        "light = not any(name in sys.modules for name in ('torch', 'gymnasium', 'mujoco'))\n"
        "import dcrl.play\n"
        "print(light, dcrl.load_policy is dcrl.play.load_policy)\n"
    )
    result = processes.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["True", "True"]
