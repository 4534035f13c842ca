"""`dcrl experiment run --executor slurm` through sbatch for real, on a cluster that answers here.

scripts/slurm-cluster.sh starts a one-node cluster (docs/experiments.md, "A Slurm cluster here"); without `sbatch` on
PATH or with a `sinfo` that fails, every test here is skipped. Each job takes one CPU and a run of a few hundred (or
thousand) env steps of FetchReach; the module takes about 3 minutes.
"""

from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dcrl.app.experiment.folders import Executor, Outcome, read_progress
from dcrl.app.experiment.queue import squeue_listing
from dcrl.app.experiment.state import StateFile, StateRecord, lock_path
from dcrl.core.runs import lock_holder

EVAL_EVERY = 500


def cluster_answers() -> bool:
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return False
    try:
        return subprocess.run(["sinfo"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


pytestmark = [
    pytest.mark.process,
    pytest.mark.skipif(not cluster_answers(), reason="no Slurm cluster here (scripts/slurm-cluster.sh starts one)"),
]


def write_grid(folder: Path, env_steps: int, eval_every: int, slurm: dict[str, int]) -> Path:
    """A grid of two FetchReach HER runs (seeds 0 and 1), serial, one torch thread, one CPU per job."""
    table = "\n".join(f"{key} = {value}" for key, value in {"cpus_per_task": 1, **slurm}.items())
    grid = folder / "grid.toml"
    grid.write_text(
        f"""out = "out"
parallel = 2
serial = true
tasks = ["FetchReach-v4"]
strategies = ["her"]
seeds = [0, 1]

[settings]
preset = "single-worker"
torch_threads = 1

[settings.schedule]
total_env_steps = {env_steps}
eval_every_env_steps = {eval_every}
eval_episodes = 2

[slurm]
{table}
"""
    )
    return grid


RUNS = ("FetchReach-v4-her-s0", "FetchReach-v4-her-s1")


def experiment(*args: str | Path, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "dcrl", "experiment", *map(str, args)]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def records(grid: Path) -> dict[str, StateRecord]:
    return StateFile(grid.parent / "out" / "experiment-state.json").read()


def array_of(grid: Path) -> str:
    """The id of the Slurm array the grid's runs were submitted as (each run's job is `<array>_<task>`)."""
    (array,) = {record.job_id.split("_")[0] for record in records(grid).values() if record.job_id}
    return array


def queued(array: str) -> dict[str, tuple[str, str]]:
    """The array's tasks that squeue lists among this user's jobs: id -> (state, reason)."""
    lines = squeue_listing("%i %T %r").splitlines()
    tasks = (line.split(maxsplit=2) for line in lines)
    return {task: (state, reason) for task, state, reason in tasks if task.startswith(f"{array}_")}


def release_requeued(array: str) -> None:
    """Start at once the array's requeued tasks: Slurm holds a requeued job back for two minutes (BeginTime)."""
    for task, (state, reason) in queued(array).items():
        if state == "PENDING" and reason == "BeginTime":
            subprocess.run(["scontrol", "update", f"JobId={task}", "StartTime=now"], check=False, timeout=60)


def follow(array: str, description: str, condition: Callable[[], bool], timeout: float) -> None:
    """Poll `condition` every 2 s, starting requeued tasks at once; AssertionError after `timeout` s."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {description}; squeue: {queued(array)}")
        release_requeued(array)
        time.sleep(2)


def status_rows(output: str) -> dict[str, list[str]]:
    return {line.split()[0]: line.split() for line in output.splitlines() if line.startswith("FetchReach")}


def metric_steps(folder: Path) -> list[int]:
    with (folder / "metrics.csv").open() as file:
        return [int(row["env_steps"]) for row in csv.DictReader(file)]


@pytest.fixture
def cancel_at_end() -> Iterator[list[str]]:
    """The arrays a test submitted: scancelled when it ends, however it ends."""
    arrays: list[str] = []
    yield arrays
    for array in arrays:
        subprocess.run(["scancel", array], check=False, timeout=60)


def test_an_array_runs_every_run_to_its_end_and_status_shows_it(tmp_path: Path, cancel_at_end: list[str]) -> None:
    grid = write_grid(tmp_path, env_steps=200, eval_every=100, slurm={"timeout_min": 10})
    started = time.monotonic()
    result = experiment("run", grid, "--executor", "slurm", "--wait", cwd=tmp_path)
    if records(grid):
        cancel_at_end.append(array_of(grid))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 runs: 2 finished" in result.stdout, result.stdout
    array = array_of(grid)
    assert {name: record.job_id for name, record in records(grid).items()} == {
        name: f"{array}_{task}" for task, name in enumerate(RUNS)
    }
    for record in records(grid).values():
        assert (record.outcome, record.executor, record.attempts, record.exit_code) == (
            Outcome.FINISHED,
            Executor.SLURM,
            1,
            0,
        )
    rows = status_rows(experiment("status", grid, cwd=tmp_path).stdout)
    assert {name: row[1:3] for name, row in rows.items()} == {name: ["finished", "200/200"] for name in RUNS}
    print(f"array of 2 runs to the end: {time.monotonic() - started:.0f} s")


def test_a_time_limit_requeues_each_run_which_resumes_and_scancel_stops_them_with_checkpoints(
    tmp_path: Path, cancel_at_end: list[str]
) -> None:
    """A 2-minute limit and submitit's signal 30 s before it: Slurm sends it up to 60 s early, so 30 to 90 s into a
        job, past a run's start (its SIGTERM handler). Each job then stops its run with its checkpoint and requeues
        itself; the requeued job resumes the run. scancel of the array then stops every run with its checkpoint, and the
    `run --wait` that submitted them reports them interrupted."""
    slurm = {"timeout_min": 2, "signal_delay_s": 30, "max_num_timeout": 3}
    grid = write_grid(tmp_path, env_steps=200_000, eval_every=EVAL_EVERY, slurm=slurm)
    started = time.monotonic()
    command = [sys.executable, "-m", "dcrl", "experiment", "run", str(grid), "--executor", "slurm", "--wait"]
    waiting = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        follow_time_limit_and_scancel(grid, started, cancel_at_end)
        output, _ = waiting.communicate(timeout=60)  # --wait ends when squeue no longer lists the jobs
    finally:
        if waiting.poll() is None:
            waiting.kill()
            waiting.wait()
    assert waiting.returncode == 0 and "2 runs: 2 interrupted" in output, output


def follow_time_limit_and_scancel(grid: Path, started: float, cancel_at_end: list[str]) -> None:
    """The array submitted by a `run --wait`: not submitted twice, requeued at its time limit, resumed, cancelled."""
    deadline = time.monotonic() + 120
    while not records(grid) and time.monotonic() < deadline:
        time.sleep(1)
    array = array_of(grid)
    cancel_at_end.append(array)
    again = experiment("run", grid, "--executor", "slurm", cwd=grid.parent, timeout=120)
    assert "nothing to submit" in again.stdout, again.stdout  # each job waits or runs (squeue says so)
    out = grid.parent / "out"
    logs = {name: out / "logs" / f"{name}.log" for name in RUNS}

    def resumed_past_its_stop(name: str) -> bool:
        """A time limit stopped the run with its checkpoint, a later attempt resumed it and tested past there."""
        text = logs[name].read_text() if logs[name].is_file() else ""
        stop = re.search(r"stopped at ([\d,]+) env steps", text)
        if stop is None or re.search(r"^=== .* resume \(", text[stop.end() :], re.MULTILINE) is None:
            return False
        return max(metric_steps(out / name), default=0) > int(stop.group(1).replace(",", ""))

    follow(array, "each run to resume after its time limit", lambda: all(map(resumed_past_its_stop, RUNS)), 480)
    requeued = time.monotonic() - started
    rows = status_rows(experiment("status", grid, cwd=grid.parent).stdout)
    assert all(int(rows[name][6]) >= 2 for name in RUNS), rows  # tries: the first job and its requeued one

    subprocess.run(["scancel", array], check=True, timeout=60)
    follow(array, "scancel to stop the array", lambda: not queued(array), 120)
    for name in RUNS:
        folder = out / name
        assert lock_holder(lock_path(out, name)) is None, name  # its dcrl train is gone
        assert read_progress(folder).serial_checkpoint, name
        steps = metric_steps(folder)
        assert steps == list(range(EVAL_EVERY, EVAL_EVERY * len(steps) + 1, EVAL_EVERY)), (name, steps)
        record = records(grid)[name]
        assert record.outcome is Outcome.INTERRUPTED and record.attempts >= 2, record
    rows = status_rows(experiment("status", grid, cwd=grid.parent).stdout)
    assert {name: rows[name][1] for name in RUNS} == dict.fromkeys(RUNS, "interrupted"), rows
    assert all(row[-1].startswith(f"{array}_") for row in rows.values()), rows  # the note: the job that ran it
    print(f"time limit, requeue, resume of 2 runs: {requeued:.0f} s; scancel: {time.monotonic() - started:.0f} s")
