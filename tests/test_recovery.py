"""Crashes are recovered: in the embedded default a SIGKILLed learner, curriculum or actor is restarted by the
supervisor (the learner and curriculum from their checkpoints), the actors take the restarted learner's weights at
once, and the run reaches its budget with exit 0 and a learning curve that continues."""

from __future__ import annotations

import csv
import os
import signal
import sys
from pathlib import Path

from .harness import ProcessOwner, descendants, wait_until


def command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def service_pids(launcher: int, marker: str) -> list[int]:
    return sorted(pid for pid in descendants(launcher) if marker in command_line(pid))


def rows(run: Path) -> list[dict[str, str]]:
    metrics = run / "metrics.csv"
    if not metrics.is_file():
        return []
    with metrics.open() as handle:
        return list(csv.DictReader(handle))


def test_killed_services_are_restarted_and_the_run_finishes(processes: ProcessOwner, tmp_path: Path) -> None:
    run, log = tmp_path / "run", tmp_path / "launcher.log"
    budget = 12_000  # 24 epochs: the run outlasts three crashes and their restarts
    launcher = processes.start(
        [sys.executable, "-m", "dcrl", "train", "--preset", "single-worker", "--env", "FetchReach-v4"]
        + ["--steps", str(budget), "--eval-every", "500", "--eval-episodes", "2", "--samples-per-insert", "4"]
        + ["--run-dir", str(run)],
        log=log,
    )

    def output() -> str:
        return log.read_text()

    def epochs_at_least(count: int):
        def check() -> bool:
            assert launcher.poll() is None, output()
            return len(rows(run)) >= count

        return check

    wait_until("the first epoch", epochs_at_least(1), 300, output)
    # The learner and the curriculum are restarted by the launcher's supervisor, a rollout process by the actor
    # group's; each crash must be followed by more epochs.
    for service, marker, epochs in (
        ("learner", "dcrl learner", 3),
        ("curriculum", "dcrl curriculum", 5),
        ("actor", "spawn_main", 7),  # a rollout process the actor group spawned
    ):
        victims = wait_until(f"the {service} process", lambda m=marker: service_pids(launcher.pid, m), 60, output)
        os.kill(victims[0], signal.SIGKILL)

        def replaced(marker: str = marker, before: frozenset[int] = frozenset(victims)) -> bool:
            return bool(set(service_pids(launcher.pid, marker)) - before)

        wait_until(f"a new {service} process", replaced, 120, output)
        wait_until(f"training past the {service} crash", epochs_at_least(epochs), 300, output)
    assert launcher.wait(timeout=600) == 0, output()
    steps = [int(row["env_steps"]) for row in rows(run)]
    assert steps == sorted(steps) and steps[-1] == budget, steps
    lags = [float(row["policy_lag"]) for row in rows(run)]
    assert min(lags) >= 0.0, lags  # the restarted learner's versions were taken at once
    assert "learner crashed: killed by SIGKILL" in output()
    assert "curriculum crashed: killed by SIGKILL" in output()
