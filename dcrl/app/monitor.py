"""`dcrl status`: one view of a run from anywhere on its network, read only.

It opens a plain Zenoh session (no presence token, no status of its own, no stop: all the `monitor` role of a secured
router may do is read `status/**`), keeps the statuses it hears in a `StatusLog`, and shows `dcrl.app.run_view.run_view`
of them: a table redrawn every interval, or with `once` a single verdict after `wait` seconds. The rows and the
verdict are the pure part (dcrl/app/run_view.py); this module is the edge: the session, the clock and the printing.

A status counts from when it was heard here, not by its sender's clock: a monitor on another host needs no clock in
step with the services' for a service to count as there.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from typing import TextIO

from dcrl.app.progress import Column, ProgressTable
from dcrl.app.run_view import RunView, ServiceRow, StatusLog, run_view
from dcrl.protocol import Keys, Status, decode_status
from dcrl.protocol.session import SessionConfig, open_session
from dcrl.services.runtime import Inbox, Rejections

STATUS_COLUMNS: tuple[Column, ...] = (
    Column("service", 10, justify="left"),
    Column("there", 5),
    Column("env steps", 11),
    Column("steps/s", 8),
    Column("policy", 6),
    Column("lag", 5),
    Column("rejected", 8),
    Column("lost", 6),
    Column("restarts", 8),
    Column("heard s ago", 11),
)
"""One row per service of `dcrl status`; MISSING or STALLED goes after the row."""


def _or_dash(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def row_cells(row: ServiceRow) -> tuple[str, ...]:
    """The cells of one service's row, in the order of `STATUS_COLUMNS`."""
    return (
        row.service,
        f"{row.instances:d}",
        _or_dash(row.env_steps, ",d"),
        _or_dash(row.env_steps_per_second, ".1f"),
        _or_dash(row.policy_version, "d"),
        _or_dash(row.policy_lag, ".1f"),
        f"{row.rejected:d}",
        _or_dash(row.lost, "d"),
        f"{row.restarts:d}",
        _or_dash(row.last_seen_seconds, ".1f"),
    )


def row_alert(row: ServiceRow) -> str:
    """What goes after a row in red: '' for a service that is fine."""
    if row.state == "missing":
        return "MISSING" if row.seen else "MISSING: never heard from"
    if row.state == "stalled":
        return f"STALLED {row.stalled_seconds:.0f} s: no episode inserted"
    return ""


def verdict_text(view: RunView) -> str:
    if view.healthy:
        return f"run {view.run}: healthy ({view.restarts} restarts)"
    return f"run {view.run}: UNHEALTHY: {'; '.join(view.problems)}"


def show_table(view: RunView, out: TextIO | None, clear: bool) -> None:
    """The view as a table under one header, then the verdict; `clear` first clears a terminal (a redraw)."""
    table = ProgressTable(STATUS_COLUMNS, file=out)
    if clear and table.console.is_terminal:
        table.console.clear()
    for row in view.services:
        table.row(row_cells(row), row_alert(row))
    table.note(verdict_text(view))


def show_json(view: RunView, out: TextIO) -> None:
    print(json.dumps(view.to_json()), file=out, flush=True)


def watch_run(
    session: SessionConfig,
    keys: Keys,
    out: TextIO,
    once: bool,
    as_json: bool,
    wait: float = 5.0,
    interval: float = 2.0,
    clock: Callable[[], float] = time.time,
) -> int:
    """Show the run of `keys` until Ctrl-C, or with `once` after `wait` seconds; the exit code of the last view: 0
    healthy, 1 a needed service missing or the learner stalled."""
    log = StatusLog()
    rejections = Rejections("dcrl status")
    inbox = Inbox("status", capacity=4096)
    view = run_view(keys.run, {}, {}, clock())
    with open_session(session) as opened:
        opened.declare_subscriber(keys.all_status, inbox.callback)
        started = time.monotonic()
        next_view = started + (wait if once else min(wait, interval))  # the first reports heard
        try:
            while True:
                message = inbox.get(timeout=max(min(next_view - time.monotonic(), 0.2), 0.0))
                while message is not None:
                    status: Status | None = rejections.decode(decode_status, message)
                    if status is not None:
                        log.add(dataclasses.replace(status, wall_time=clock()))
                    message = inbox.get_nowait()
                if time.monotonic() < next_view:
                    continue
                view = run_view(keys.run, log.newest(), log.oldest(), clock())
                if as_json:
                    show_json(view, out)
                else:
                    show_table(view, out, clear=not once)
                if once:
                    break
                next_view += interval
        except KeyboardInterrupt:
            pass
    return 0 if view.healthy else 1
