"""Locks and the state file.

`RunLock` is a run's exclusive flock, held by the run's own process while it lives; `run_holder` says who runs a
run now (a queue's run, or a `dcrl train` started outside the grid). `StateFile` is `<out>/experiment-state.json`,
one `StateRecord` per run: what a folder cannot say (attempts, exit codes, job ids, logs).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dcrl.app.experiment.folders import Action, Executor, Outcome
from dcrl.app.experiment.grid import Grid, GridRun
from dcrl.core.files import LockFile, lock_holder, write_bytes_atomically
from dcrl.core.runs import RUN_LOCK


class RunLock:
    """The exclusive flock of one run; `fd` is passed to the run's process, which holds the lock while it lives."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = LockFile(path)

    @property
    def fd(self) -> int | None:
        return self._lock.fd

    def acquire(self) -> bool:
        """Take the lock, or False when another process holds it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self._lock.acquire():
            return False
        self.describe(None)
        return True

    def describe(self, pid: int | None) -> None:
        """Write who holds the lock into the file (for `status`): the queue's pid and host, then the run's pid."""
        self._lock.describe({"queue_pid": os.getpid(), "pid": pid, "host": os.uname().nodename, "since": time.time()})

    def release(self) -> None:
        """Close this process's descriptor; the lock goes when the run's process, which shares it, is gone too."""
        self._lock.release()


def run_holder(grid: Grid, run: GridRun) -> dict[str, Any] | None:
    """Who runs `run` now: the holder of its grid lock (a queue's run), else of its folder's own lock (a `dcrl
    train` started outside this grid, marked `outside`), else None."""
    holder = lock_holder(lock_path(grid.out, run.name))
    return holder if holder is not None else outside_holder(run.folder)


def outside_holder(folder: Path) -> dict[str, Any] | None:
    """Who holds the run folder's own lock (any `dcrl train` of it), marked `outside`; None when nobody does."""
    holder = lock_holder(folder / RUN_LOCK)
    return None if holder is None else {**holder, "outside": True}


def holder_text(holder: Mapping[str, Any]) -> str:
    where = f"pid {holder.get('pid')} on {holder.get('host')}"
    return f"{where}, outside this grid" if holder.get("outside") else where


def lock_path(out: Path, name: str) -> Path:
    return out / "locks" / f"{name}.lock"


STAMP = "%Y-%m-%d %H:%M:%S"
"""How the state file and the runs' logs write a local time."""


@dataclass(frozen=True)
class StateRecord:
    """One run's record in the state file: what its folder cannot say.

    Every field but `outcome` is optional, as each write sets only what it knows: a run refused before it started has
    no command or pid, a submitted one no attempts yet. In the file a field at its default is left out, so the keys
    are those that were written.
    """

    outcome: Outcome
    attempts: int = 0  # processes started for the run, by any executor
    exit_code: int | None = None  # of the last attempt that ended (2: its folder was refused)
    action: Action | None = None  # of the last attempt started
    command: tuple[str, ...] | None = None
    log: Path | None = None  # the run's log (every attempt appends to it)
    executor: Executor | None = None
    pid: int | None = None  # of the last attempt's `dcrl train`
    job_id: str | None = None  # the submitit job that runs or ran it
    started: str | None = None  # local time (`STAMP`) the last attempt started
    ended: str | None = None  # and the last one ended
    minutes: float | None = None  # the last ended attempt's wall minutes
    error: str | None = None  # why its folder was refused, until an attempt starts

    def to_json(self) -> dict[str, Any]:
        """The record as the file holds it: the fields not at their default, enums as their values, paths as text."""
        data: dict[str, Any] = {}
        for record_field in dataclasses.fields(self):
            value = getattr(self, record_field.name)
            if value == record_field.default:
                continue
            if isinstance(value, enum.Enum):
                value = value.value
            elif isinstance(value, Path):
                value = str(value)
            elif isinstance(value, tuple):
                value = list(value)
            data[record_field.name] = value
        return data

    @classmethod
    def from_json(cls, data: Any) -> StateRecord:
        """A record as the file holds it. Keys it does not know are ignored (and so left out when the file is next
        written); ValueError when a key it knows holds what no writer writes."""
        if not isinstance(data, Mapping) or "outcome" not in data:
            raise ValueError(f"a run's record is a table with an outcome, got {data!r}")
        command = _read(data, "command", list)
        if command is not None and not all(isinstance(word, str) for word in command):
            raise ValueError(f"command = {command!r}; allowed: a list of strings")
        log = _read(data, "log", str)
        action = _read(data, "action", str)
        executor = _read(data, "executor", str)
        minutes = _read(data, "minutes", (int, float))
        return cls(
            outcome=Outcome(data["outcome"]),
            attempts=_read(data, "attempts", int) or 0,
            exit_code=_read(data, "exit_code", int),
            action=None if action is None else Action(action),
            command=None if command is None else tuple(command),
            log=None if log is None else Path(log),
            executor=None if executor is None else Executor(executor),
            pid=_read(data, "pid", int),
            job_id=_read(data, "job_id", str),
            started=_read(data, "started", str),
            ended=_read(data, "ended", str),
            minutes=None if minutes is None else float(minutes),
            error=_read(data, "error", str),
        )


def _read(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    """`data[key]` if it is a `kind` (never a bool for a number), None when absent or null."""
    value = data.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, kind):
        raise ValueError(f"{key} = {value!r} in a run's record")
    return value


class StateFile:
    """`<out>/experiment-state.json`: per run, its `StateRecord` (`{"runs": {name: record}}`).

    Read-modify-write under a flock of its own and replaced atomically, so queues and jobs that record at once
    lose nothing. A missing or unreadable file reads as empty, and a record no writer wrote as absent; keys a record
    does not know are ignored. Either is gone once the file is written again: nothing in it decides whether a run is
    finished, and every key dcrl writes is a field of `StateRecord`.
    """

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self) -> dict[str, StateRecord]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
        runs = data.get("runs", {}) if isinstance(data, dict) else {}
        records = {}
        for name, record in runs.items() if isinstance(runs, dict) else ():
            with contextlib.suppress(ValueError):
                records[name] = StateRecord.from_json(record)
        return records

    def record_start(
        self,
        name: str,
        action: Action,
        command: Sequence[str],
        log: Path,
        executor: Executor,
        pid: int,
        started: str,
        job_id: str | None = None,
    ) -> StateRecord:
        """An attempt's process started: one attempt more, running; its action, command, log, executor, pid, start
        time and, in a submitit job, the job's id. A refusal recorded before is over: the folder was accepted."""

        def start(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.RUNNING)
            return dataclasses.replace(
                record,
                outcome=Outcome.RUNNING,
                attempts=record.attempts + 1,
                action=action,
                command=tuple(command),
                log=log,
                executor=executor,
                pid=pid,
                started=started,
                job_id=record.job_id if job_id is None else job_id,
                error=None,
            )

        return self._change(name, start)

    def record_end(self, name: str, outcome: Outcome, exit_code: int, ended: str, minutes: float) -> StateRecord:
        """An attempt ended: its outcome, exit code, end time and wall minutes."""

        def end(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(outcome)
            return dataclasses.replace(record, outcome=outcome, exit_code=exit_code, ended=ended, minutes=minutes)

        return self._change(name, end)

    def record_outcome(self, name: str, outcome: Outcome, exit_code: int) -> StateRecord:
        """An attempt's end known only by its outcome and exit code (a submitit job whose process died before it
        recorded its run's end)."""

        def end(record: StateRecord | None) -> StateRecord:
            return dataclasses.replace(record or StateRecord(outcome), outcome=outcome, exit_code=exit_code)

        return self._change(name, end)

    def record_refused(self, name: str, error: str, log: Path) -> StateRecord:
        """A run that could not start (its folder refused): failed, exit code 2, with why, and its log."""

        def refuse(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.FAILED)
            return dataclasses.replace(record, outcome=Outcome.FAILED, exit_code=2, error=error, log=log)

        return self._change(name, refuse)

    def record_submitted(self, name: str, job_id: str, executor: Executor) -> StateRecord:
        """A submitit job will run it: the job's id and executor; submitted."""

        def submit(record: StateRecord | None) -> StateRecord:
            record = record or StateRecord(Outcome.SUBMITTED)
            return dataclasses.replace(record, outcome=Outcome.SUBMITTED, job_id=job_id, executor=executor)

        return self._change(name, submit)

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with LockFile(self.path.with_name(self.path.name + ".lock")).holding():
            yield

    def _change(self, name: str, change: Callable[[StateRecord | None], StateRecord]) -> StateRecord:
        """Replace run `name`'s record by `change(record)` (None when it has none); the new record."""
        with self._locked():
            records = self.read()
            record = change(records.get(name))
            records[name] = record
            runs = {run: each.to_json() for run, each in records.items()}
            write_bytes_atomically(self.path, (json.dumps({"runs": runs}, indent=2, sort_keys=True) + "\n").encode())
            return record
