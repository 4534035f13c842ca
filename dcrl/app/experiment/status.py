"""Status: each run's state from its folder, its lock and its record (`run_state`, `status_of`), and the table of
`dcrl experiment status` (`print_status`)."""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from dcrl.app.experiment.folders import Executor, FolderProgress, Outcome, is_finished, read_progress
from dcrl.app.experiment.grid import Grid, GridRun
from dcrl.app.experiment.state import StateFile, StateRecord, holder_text, run_holder


class RunState(enum.StrEnum):
    FINISHED = "finished"
    RUNNING = "running"
    INTERRUPTED = "interrupted"
    FAILED = "failed"
    PENDING = "pending"


@dataclass(frozen=True)
class RunStatus:
    run: GridRun
    state: RunState
    progress: FolderProgress
    note: str
    attempts: int


def run_state(
    progress: FolderProgress, finished: bool, holder: Mapping[str, Any] | None, record: StateRecord | None
) -> tuple[RunState, str]:
    """A run's state: finished (its folder), running (a process holds its lock), failed (its last attempt, per the
    state file), interrupted (progress or a checkpoint, not running), else pending; with a note saying more (the
    Slurm job that last ran an interrupted run: requeued after its time limit, or cancelled)."""
    if finished:
        return RunState.FINISHED, ""
    if holder is not None:
        return RunState.RUNNING, holder_text(holder)
    if record is not None and record.outcome is Outcome.FAILED:
        return RunState.FAILED, f"{failure_reason(record)}; log {record.log or ''}"
    if progress.epochs or progress.serial_checkpoint or progress.learner_checkpoint:
        return RunState.INTERRUPTED, slurm_job_note(record)
    if record is not None and record.outcome is Outcome.SUBMITTED:
        return RunState.PENDING, f"job {record.job_id}"
    return RunState.PENDING, ""


def slurm_job_note(record: StateRecord | None) -> str:
    """`job <id>` for a run that a Slurm job ran last (requeued after its time limit, or cancelled), else empty."""
    if record is None or record.executor is not Executor.SLURM or not record.job_id:
        return ""
    return f"job {record.job_id}"


def failure_reason(record: StateRecord | None) -> str:
    """Why a run failed, as its record says: the refusal of its folder, else its exit code."""
    if record is not None and record.error:
        return record.error
    return f"exit code {None if record is None else record.exit_code}"


def status_of(grid: Grid, run: GridRun, records: Mapping[str, StateRecord] | None = None) -> RunStatus:
    progress = read_progress(run.folder)
    record = (records if records is not None else StateFile(grid.state_file).read()).get(run.name)
    state, note = run_state(progress, is_finished(progress, run.config), run_holder(grid, run), record)
    return RunStatus(run, state, progress, note, 0 if record is None else record.attempts)


STATE_STYLES = {
    RunState.FINISHED: "green",
    RunState.RUNNING: "cyan",
    RunState.INTERRUPTED: "yellow",
    RunState.FAILED: "bold red",
    RunState.PENDING: "",
}


def print_status(grid: Grid, runs: Sequence[GridRun]) -> dict[RunState, int]:
    """The table of every run, then the totals per state; the totals."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    from dcrl.app.progress import ASCII_SIMPLE_HEAD

    records = StateFile(grid.state_file).read()
    statuses = [status_of(grid, run, records) for run in runs]
    table = Table(box=ASCII_SIMPLE_HEAD, show_edge=False, pad_edge=False, header_style="bold")
    for header, justify in (
        ("run", "left"),
        ("state", "left"),
        ("env steps", "right"),
        ("last", "right"),
        ("best", "right"),
        ("wall min", "right"),
        ("tries", "right"),
        *([("note", "left")] if any(status.note for status in statuses) else []),
    ):
        table.add_column(header, justify=justify, no_wrap=True)  # type: ignore[arg-type]
    for status in statuses:
        progress = status.progress
        budget = status.run.config.schedule.total_env_steps
        table.add_row(
            status.run.name,
            Text(status.state.value, style=STATE_STYLES[status.state]),
            f"{progress.env_steps:,d}/{budget:,d}",
            "-" if progress.last_success is None else f"{progress.last_success:.2f}",
            "-" if progress.best_success is None else f"{progress.best_success:.2f}",
            f"{progress.wall_seconds / 60:.1f}",
            str(status.attempts),
            *([status.note] if any(status.note for status in statuses) else []),
        )
    console = Console(highlight=False, markup=False, emoji=False, soft_wrap=False)
    needed = console.measure(table, options=console.options.update_width(10_000)).maximum
    console.width = max(console.width, needed)  # a row is never folded: a log stays one run per line
    console.print(table)
    totals = {state: sum(1 for status in statuses if status.state is state) for state in RunState}
    summary = ", ".join(f"{count} {state.value}" for state, count in totals.items() if count)
    console.print(Text(f"{counted_runs(len(statuses))}: {summary}"))
    return totals


def counted_runs(count: int) -> str:
    """`count` runs in words: "1 run", "3 runs"."""
    return f"{count} run" + ("s" if count != 1 else "")
