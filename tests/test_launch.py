"""`dcrl train`, the embedded default: live progress, a run folder, and Ctrl-C leaves no process behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import typer
from typer.testing import CliRunner

from dcrl.cli import app


def descendants(pid: int) -> set[int]:
    found: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if parent == pid:
            child = int(stat.parent.name)
            found |= {child} | descendants(child)
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = Path(f"/proc/{pid}/status")
    return status.exists() and "zombie" not in status.read_text()


def test_ctrl_c_stops_every_process_and_keeps_the_run_folder(tmp_path):
    run = tmp_path / "run"
    launcher = subprocess.Popen(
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
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    deadline = time.monotonic() + 120
    assert launcher.stdout is not None
    while time.monotonic() < deadline:
        line = launcher.stdout.readline()
        lines.append(line)
        if "steps" in line and "test success" in line and not line.startswith("steps         0"):
            break
    # Wait for the first epoch so the run folder has something to keep.
    while not (run / "metrics.csv").is_file() or len((run / "metrics.csv").read_text().splitlines()) < 2:
        assert time.monotonic() < deadline, "".join(lines)
        time.sleep(0.5)
    services = descendants(launcher.pid)
    assert len(services) >= 5, services  # curriculum, learner, actor group and its 2 actors
    launcher.send_signal(signal.SIGINT)
    output, _ = launcher.communicate(timeout=60)
    assert launcher.returncode == 130, "".join(lines) + output
    assert "interrupted" in output
    time.sleep(1.0)
    assert not [pid for pid in services if alive(pid)]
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
    for name in ("train", "actor", "learner", "curriculum", "router", "envs"):
        summary = " ".join((commands[name].help or "").split())
        assert len(summary) > 30, name
        result = CliRunner().invoke(app, [name, "--help"], terminal_width=200)
        assert result.exit_code == 0
        assert summary[:30] in " ".join(result.output.split()), result.output
