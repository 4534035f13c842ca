"""`dcrl train`, the embedded default: live progress, a run folder, and Ctrl-C leaves no process behind."""

from __future__ import annotations

import signal
import subprocess
import sys

import typer
from typer.testing import CliRunner

from dcrl.app.cli import app

from .harness import alive, descendants, wait_until


def test_ctrl_c_stops_every_process_and_keeps_the_run_folder(processes, tmp_path):
    run, log = tmp_path / "run", tmp_path / "launcher.log"
    launcher = processes.start(
        [
            sys.executable,
            "-m",
            "dcrl",
            "train",
            "--preset",
            "single-worker",
            "--env",
            "FetchReach-v4",
            "--steps",
            "1000000",
            "--eval-every",
            "500",
            "--eval-episodes",
            "2",
            "--samples-per-insert",
            "8",
            "--run-dir",
            str(run),
        ],  # fmt: skip
        log=log,
    )

    def past_step_0(line: str) -> bool:  # a progress row: env steps done/total first, e.g. 1,000/1,000,000
        done, slash, total = (line.split() or [""])[0].replace(",", "").partition("/")
        return slash == "/" and done.isdigit() and total.isdigit() and int(done) > 0

    def first_epoch_done() -> bool:  # a progress row past step 0 and an epoch in the run folder to keep
        assert launcher.poll() is None, log.read_text()
        output = log.read_text()
        progressed = "test success" in output and any(past_step_0(line) for line in output.splitlines())
        metrics = run / "metrics.csv"
        return progressed and metrics.is_file() and len(metrics.read_text().splitlines()) >= 2

    wait_until("the first epoch", first_epoch_done, 300, log.read_text)
    services = descendants(launcher.pid)
    assert len(services) >= 5, services  # curriculum, learner, actor group and its 2 actors
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=180) == 130, log.read_text()
    output = log.read_text()
    assert "interrupted" in output and f"continue with: dcrl train --resume {run}" in output
    # The launcher waited for each service; only the exits of what they started may still be in flight.
    wait_until("every service gone", lambda: not [pid for pid in services if alive(pid)], 10)
    assert (run / "config.json").is_file() and (run / "logs" / "learner.log").is_file()
    assert list(run.glob("events.out.tfevents.*"))


def test_envs_lists_every_task_with_its_goal_space_and_source():
    result = CliRunner().invoke(app, ["envs"])
    assert result.exit_code == 0
    for task in ("FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4",
                 "dcrl/FetchPushObstacle-v0", "dcrl/FetchPnPInAir-v0", "dcrl/FetchPnPObstacle-v0",
                 "dcrl/FetchThrowBall-v0"):  # fmt: skip
        assert task in result.output
    assert "gymnasium-robotics" in result.output and "dcrl (paper Section V.A)" in result.output


def test_every_service_command_says_what_it_does():
    commands = typer.main.get_command(app).commands
    for name in ("train", "actor", "learner", "curriculum", "router", "status", "envs"):
        summary = " ".join((commands[name].help or "").split())
        assert len(summary) > 30, name
        result = CliRunner().invoke(app, [name, "--help"], terminal_width=200)
        assert result.exit_code == 0
        assert summary[:30] in " ".join(result.output.split()), result.output


def test_a_distributed_run_resumes_with_its_versions_and_counters_continuing(processes, tmp_path):
    from dcrl.core.checkpoint import load_checkpoint
    from dcrl.core.runs import CURRICULUM_CHECKPOINT, LEARNER_CHECKPOINT, read_metrics

    def dcrl_train(*args: str) -> subprocess.CompletedProcess:
        return processes.run([sys.executable, "-m", "dcrl", "train", *args], timeout=600)

    run = tmp_path / "run"
    first = dcrl_train(
        *("--preset", "single-worker", "--env", "FetchReach-v4", "--steps", "1000", "--eval-every", "500"),
        *("--eval-episodes", "2", "--samples-per-insert", "8", "--run-dir", str(run)),
    )
    assert first.returncode == 0, first.stdout + first.stderr
    learner_state = load_checkpoint(run / "checkpoints" / LEARNER_CHECKPOINT)
    curriculum_state = load_checkpoint(run / "checkpoints" / CURRICULUM_CHECKPOINT)
    assert learner_state["env_steps"] == 1000 and curriculum_state["episodes_seen"] >= 20
    versions_before = learner_state["learner"]["snapshots_taken"]

    refused = dcrl_train("--preset", "single-worker", "--env", "FetchReach-v4", "--run-dir", str(run))
    assert refused.returncode == 2 and "--resume" in refused.stderr and "--overwrite" in refused.stderr

    second = dcrl_train("--resume", str(run), "--steps", "2000")
    assert second.returncode == 0, second.stdout + second.stderr
    rows = read_metrics(run)
    assert [row["env_steps"] for row in rows] == [500, 1000, 1500, 2000]
    assert rows[2]["updates"] > rows[1]["updates"] and rows[2]["episodes"] == 30  # counters go on, not from 0
    resumed = load_checkpoint(run / "checkpoints" / LEARNER_CHECKPOINT)
    assert resumed["learner"]["snapshots_taken"] > versions_before  # policy versions continue upwards
    assert load_checkpoint(run / "checkpoints" / CURRICULUM_CHECKPOINT)["episodes_seen"] >= 40
    learner_log = (run / "logs" / "learner.log").read_text()
    assert f"resumed at 1000 env steps, policy version {versions_before}" in learner_log  # next broadcast: +1
    assert (run / "checkpoints" / "launches").read_text().strip() == "2"  # the actors took fresh ids and seeds
    assert learner_log.count("--- started") == 1 and learner_log.count("--- resumed") == 1  # logs kept
