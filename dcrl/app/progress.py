"""The progress table of `dcrl train`: a row every progress interval (2 s) in both modes, and a row per epoch in a
serial run, with the time left to the env-step budget; drawn by rich.

Three layers. The pure one turns a value into the text of each cell: `epoch_cells` from a serial run's
`EpochMetrics`, `interval_cells` from a `SerialSnapshot` (a serial run between two epochs), `status_cells` from a
`StatusSnapshot` (what the launcher folded from the services' status messages; how they got there is not its
business), `format_eta` from `eta_seconds`, and `stall_note`, `epoch_note` and `waiting_text` for the rest.
`RateWindow` measures the recent env-step rate that the ETA divides by, and `SerialProgress` decides after each round of
a serial run whether a row is due. `ProgressTable` prints the cells with rich as a table that grows a row at a time:
the header once, above the first row, then each row as its own line, with the same column widths as the header so
the columns line up down a log file.

A serial run's two kinds of row share one set of columns, so its table reads as one time line: the rows every 2 s
show the run at that moment (rates since the previous row, the latest test success, the open epoch's policy lag and
critic loss so far), and an epoch's row, labelled `epoch N` after its last column, shows that epoch's metrics.csv
row (rates over the epoch, its test). One table rather than two: the env steps, the wall time and the ETA run down
one column each, whichever kind of row they are on, and the label marks the epochs for the eye and for grep.

Why a table printed row by row and not a live display: a run's output goes to a terminal as often as to a CI log or a
file that someone follows with `tail -f`. rich's Console finds out which: on a terminal it colours (bold header, a
stall in red); elsewhere it writes plain text with no escape codes. Nothing is redrawn in place, so a file holds every
row as it was printed. A row is never folded or cut: the console is widened to the row when the terminal (or the 80
columns rich assumes for a file) is narrower, and a wider terminal wraps the line as it would any long line.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TextIO

from rich.box import Box
from rich.console import Console, JustifyMethod, RenderableType
from rich.table import Table
from rich.text import Text

from dcrl.core.metrics import EpochMetrics


@dataclass(frozen=True)
class Column:
    """A column of the progress table: its header and the width its cells take at least (the header's at least)."""

    header: str
    min_width: int
    justify: JustifyMethod = "right"

    def __post_init__(self) -> None:
        if self.min_width < len(self.header):
            raise ValueError(f"column {self.header!r}: min_width {self.min_width} < the header's {len(self.header)}")


SERIAL_COLUMNS: tuple[Column, ...] = (
    Column("env steps", 11),
    Column("episodes/s", 10),
    Column("updates/s", 9),
    Column("test success", 12),
    Column("epsilon", 7),
    Column("policy lag", 10),
    Column("critic loss", 11),
    Column("wall s", 9),
    Column("ETA", 6),  # 4m10s, 59m59s, 1h02m, 2d03h
)
"""The rows of `dcrl train --serial`: an epoch's (`epoch_cells`, labelled `epoch_note`) and every progress interval's
between them (`interval_cells`)."""

DISTRIBUTED_COLUMNS: tuple[Column, ...] = (
    Column("env steps", 21),  # done/total, e.g. 1,000,000/10,000,000
    *SERIAL_COLUMNS[1:],
    Column("actors", 6),
    Column("rejected", 8),
    Column("lost", 6),
    Column("restarts", 8),
)
"""One row per status interval of `dcrl train`, the cells of `status_cells`; a stall goes after them (`stall_note`)."""

# rich's SIMPLE_HEAD (no frame, a rule under the header) drawn in ASCII: a log stays greppable, and an ASCII-only
# stream (LANG=C) gets the same table instead of rich's substitute with vertical bars.
ASCII_SIMPLE_HEAD = Box("    \n    \n -- \n    \n    \n    \n    \n    \n", ascii=True)

ALERT_STYLE = "bold red"
EPOCH_STYLE = "bold"

ETA_WINDOW_SECONDS = 60.0
"""The span of the env-step rate the ETA divides by. The rate since the start would carry the start's slow minutes
(the services' imports and the first weights, a replay that has not begun to train) for the whole run, and every
slow spell after them; the rate over the latest minute spans several rounds and an evaluation at the demo's rates and
follows a change of pace (training starting, a restarted service, a machine that got busy) within that minute."""


# --- the time left ----------------------------------------------------------------------------------------------------


class RateWindow:
    """The rate of a rising count (env steps) over the latest `seconds`, from samples `(time, count)`.

    The rate is (newest count - oldest count) / (newest time - oldest time) over the samples the window keeps: those
    within `seconds` of the newest and the newest one before them, so the window spans `seconds` once the samples
    reach that far back, and the two newest samples when they are further apart than that. A count that falls (a
    learner restarted from a checkpoint counts from it again) starts the window afresh at that sample.
    """

    def __init__(self, seconds: float = ETA_WINDOW_SECONDS) -> None:
        if not seconds > 0:
            raise ValueError(f"seconds = {seconds}; allowed: > 0")
        self.seconds = seconds
        self.samples: deque[tuple[float, float]] = deque()

    def add(self, at: float, count: float) -> None:
        """The count at time `at` (seconds on any clock that does not go back)."""
        if self.samples and at < self.samples[-1][0]:
            raise ValueError(f"time {at} is before the previous sample's {self.samples[-1][0]}; allowed: >= it")
        if self.samples and count < self.samples[-1][1]:
            self.samples.clear()
        self.samples.append((at, count))
        while len(self.samples) > 2 and self.samples[1][0] <= at - self.seconds:
            self.samples.popleft()

    def rate(self) -> float | None:
        """Counts per second over the window; None with fewer than two samples or none apart in time."""
        if len(self.samples) < 2:
            return None
        (first_time, first_count), (last_time, last_count) = self.samples[0], self.samples[-1]
        if last_time <= first_time:
            return None
        return (last_count - first_count) / (last_time - first_time)


def eta_seconds(done: int, total: int, rate: float | None) -> float | None:
    """Seconds until `done` env steps reach `total` at `rate` per second: 0 once there, None when the rate is unknown
    or not positive (nothing moves: no time can be told)."""
    if done < 0 or total < 0:
        raise ValueError(f"done = {done}, total = {total}; allowed: >= 0")
    if done >= total:
        return 0.0
    if rate is None or not math.isfinite(rate) or rate <= 0:
        return None
    return (total - done) / rate


def format_eta(seconds: float | None) -> str:
    """A time left as the two largest units it needs: 42s, 4m10s, 1h02m, 2d03h; '-' when unknown (None).

    Rounded to the nearest unit shown, so 3,599.6 s is 1h00m, not 59m60s.
    """
    if seconds is None:
        return "-"
    if not seconds >= 0 or math.isinf(seconds):
        raise ValueError(f"seconds = {seconds}; allowed: a finite number >= 0, or None when unknown")
    whole = round(seconds)
    if whole < 60:
        return f"{whole}s"
    if whole < 3600:
        return f"{whole // 60}m{whole % 60:02d}s"
    minutes = round(whole / 60)
    if minutes < 24 * 60:
        return f"{minutes // 60}h{minutes % 60:02d}m"
    hours = round(minutes / 60)
    return f"{hours // 24}d{hours % 24:02d}h"


# --- cells ------------------------------------------------------------------------------------------------------------


def _or_dash(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def epoch_cells(metrics: EpochMetrics, eta: float | None = None) -> tuple[str, ...]:
    """The cells of one serial epoch, in the order of `SERIAL_COLUMNS` (`eta`: seconds left, None unknown)."""
    return (
        f"{metrics.env_steps:,d}",
        f"{metrics.episodes_per_second:.1f}",
        f"{metrics.updates_per_second:.1f}",
        f"{metrics.test_success:.2f}",
        f"{metrics.epsilon:.3f}",
        f"{metrics.policy_lag:.1f}",
        f"{metrics.critic_loss:.4f}",
        f"{metrics.wall_seconds:.1f}",
        format_eta(eta),
    )


def epoch_note(number: int) -> str:
    """The label after an epoch's row: its number in the run, the first epoch 1."""
    if number < 1:
        raise ValueError(f"epoch number {number}; allowed: >= 1")
    return f"epoch {number}"


@dataclass(frozen=True)
class SerialSnapshot:
    """A serial run between two rounds, as a progress row shows it (None: not known yet, shown as '-')."""

    env_steps: int
    episodes_per_second: float  # since the previous row
    updates_per_second: float
    test_success: float | None  # the latest epoch's; None before the first
    epsilon: float
    policy_lag: float | None  # the open epoch's mean so far; None before its first episode
    critic_loss: float | None  # the open epoch's mean so far; None before its first update
    wall_seconds: float  # the run's, the time before a resume included (as metrics.csv's)
    eta_seconds: float | None


def interval_cells(snapshot: SerialSnapshot) -> tuple[str, ...]:
    """The cells of one serial progress row between epochs, in the order of `SERIAL_COLUMNS`."""
    return (
        f"{snapshot.env_steps:,d}",
        f"{snapshot.episodes_per_second:.1f}",
        f"{snapshot.updates_per_second:.1f}",
        _or_dash(snapshot.test_success, 2),
        f"{snapshot.epsilon:.3f}",
        _or_dash(snapshot.policy_lag, 1),
        _or_dash(snapshot.critic_loss, 4),
        f"{snapshot.wall_seconds:.1f}",
        format_eta(snapshot.eta_seconds),
    )


@dataclass(frozen=True)
class StatusSnapshot:
    """What the launcher knows of a distributed run at one moment, from the newest status of every service."""

    env_steps: int
    total_env_steps: int
    episodes_per_second: float | None  # since the previous snapshot; None when the count fell (a restarted learner)
    updates_per_second: float | None
    test_success: float
    epsilon: float | None  # None while no curriculum reports it (one restarting loads its checkpoint)
    policy_lag: float
    critic_loss: float | None  # None while no learner status carries it
    wall_seconds: float  # since the launcher started
    actors: int  # actor instances that reported lately
    rejected: int  # messages every instance refused to decode, summed
    lost: int  # episodes the learner counted as lost
    restarts: int  # restarts of crashed services by the launcher's supervisor and of rollout processes by theirs
    stalled_seconds: float  # 0 unless the learner has inserted nothing for longer than it tolerates
    eta_seconds: float | None = None  # to the env-step budget at the recent rate; None unknown


def status_cells(snapshot: StatusSnapshot) -> tuple[str, ...]:
    """The cells of one distributed status row, in the order of `DISTRIBUTED_COLUMNS`."""
    return (
        f"{snapshot.env_steps:,d}/{snapshot.total_env_steps:,d}",
        _or_dash(snapshot.episodes_per_second, 1),
        _or_dash(snapshot.updates_per_second, 1),
        f"{snapshot.test_success:.2f}",
        _or_dash(snapshot.epsilon, 3),
        f"{snapshot.policy_lag:.1f}",
        _or_dash(snapshot.critic_loss, 4),
        f"{snapshot.wall_seconds:.1f}",
        format_eta(snapshot.eta_seconds),
        f"{snapshot.actors:d}",
        f"{snapshot.rejected:d}",
        f"{snapshot.lost:d}",
        f"{snapshot.restarts:d}",
    )


def stall_note(stalled_seconds: float) -> str:
    """The alert of a stalled learner ('' when it is not stalled)."""
    if stalled_seconds < 0:
        raise ValueError(f"stalled_seconds = {stalled_seconds}; allowed: >= 0 (0: not stalled)")
    return f"STALLED {stalled_seconds:.0f} s: no episode inserted" if stalled_seconds > 0 else ""


def waiting_text(actors: int, curriculum_up: bool) -> str:
    """What the launcher shows until the learner's first status arrives."""
    return f"waiting for the learner ({actors} actors, curriculum {'up' if curriculum_up else 'down'})"


# --- rendering --------------------------------------------------------------------------------------------------------


def table_of(
    columns: Sequence[Column], cells: Sequence[str] | None, alert: str = "", alert_style: str = ALERT_STYLE
) -> Table:
    """The rich table of one printed piece: the header alone (`cells` None) or one row without the header.

    A non-empty `alert` (a stall, an epoch's label) goes in a last, left-aligned column of its own, in `alert_style`;
    a row without one ends at its last number (no trailing blanks in a log).
    """
    if cells is not None and len(cells) != len(columns):
        raise ValueError(f"{len(cells)} cells for {len(columns)} columns ({[c.header for c in columns]})")
    if alert and cells is None:
        raise ValueError("an alert belongs to a row, not to the header (cells None)")
    table = Table(
        box=ASCII_SIMPLE_HEAD, show_header=cells is None, show_edge=False, pad_edge=False, header_style="bold"
    )
    for column in columns:
        table.add_column(column.header, justify=column.justify, min_width=column.min_width, no_wrap=True)
    if cells is not None:
        row: list[RenderableType] = [Text(cell) for cell in cells]
        if alert:
            table.add_column("", justify="left", no_wrap=True, style=alert_style)
            row.append(Text(alert))
        table.add_row(*row)
    return table


class ProgressTable:
    """Prints progress rows under one header, to `file` (sys.stdout as it is at each print when None).

    `force_terminal` and `width` are rich's own: None lets it find out from `file` whether it writes to a terminal
    (colour) or not (plain text, no escape codes), and how wide that is (a file: $COLUMNS or 80). A row wider than
    `width` widens the console rather than being folded.
    """

    def __init__(
        self,
        columns: Sequence[Column],
        file: TextIO | None = None,
        force_terminal: bool | None = None,
        width: int | None = None,
    ) -> None:
        self.columns = tuple(columns)
        self.console = Console(
            file=file,
            force_terminal=force_terminal,
            width=width,
            highlight=False,
            markup=False,
            emoji=False,
            soft_wrap=False,
        )
        self.detected_width = self.console.width
        self.header_printed = False

    def _print(self, table: Table) -> None:
        # Widen the console to the table: rich would otherwise shrink the columns and fold or cut the numbers.
        needed = self.console.measure(table, options=self.console.options.update_width(10_000)).maximum
        self.console.width = max(self.detected_width, needed)
        self.console.print(table)  # rich flushes the file after each print: a followed log sees every row at once

    def row(self, cells: Sequence[str], alert: str = "", alert_style: str = ALERT_STYLE) -> None:
        """One row of cells (the header first, above the first row), `alert` after them in `alert_style`."""
        if not self.header_printed:
            self._print(table_of(self.columns, None))
            self.header_printed = True
        self._print(table_of(self.columns, cells, alert, alert_style))

    def note(self, text: str) -> None:
        """A line that is no row (waiting for a service), as plain text."""
        self.console.print(Text(text), soft_wrap=True)


# --- a serial run's rows ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundCounts:
    """What a serial trainer reads between two rounds for its progress row (read only: showing it changes nothing)."""

    env_steps: int
    episodes: int
    updates: int
    wall_seconds: float
    epsilon: float
    policy_lag: float | None  # the open epoch's mean so far; None before its first episode
    critic_loss: float | None  # the open epoch's mean so far; None before its first update


class SerialProgress:
    """The rows of a serial run: an epoch's row after each epoch, and between them a row whenever `interval` seconds
    have passed since the previous row (checked after each round: a round is never cut for a row, so rounds longer
    than `interval` give a row per round; 0 gives a row after every round).

    `start` is the run as it begins (a resumed run's counts), `test_success` its latest test (None before any) and
    `epochs` the epochs it has done; the ETA divides the env steps left to `total_env_steps` by the rate of a
    `RateWindow` over the latest `window` seconds. `clock` is time.monotonic, or a test's.
    """

    def __init__(
        self,
        table: ProgressTable,
        total_env_steps: int,
        start: RoundCounts,
        test_success: float | None = None,
        epochs: int = 0,
        interval: float = 2.0,
        window: float = ETA_WINDOW_SECONDS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not interval >= 0 or math.isinf(interval):
            raise ValueError(f"progress interval = {interval}; allowed: a finite number of seconds >= 0")
        self.table = table
        self.total_env_steps = total_env_steps
        self.interval = interval
        self.clock = clock
        self.rate = RateWindow(window)
        self.test_success = test_success
        self.epochs = epochs
        now = clock()
        self.rate.add(now, start.env_steps)
        self._previous = (now, start)
        self._next_row = now + interval

    def eta(self, env_steps: int) -> float | None:
        return eta_seconds(env_steps, self.total_env_steps, self.rate.rate())

    def after_round(self, counts: RoundCounts, epoch: EpochMetrics | None = None) -> None:
        """After a round: the epoch's row if it closed one (`epoch`), else a progress row if one is due."""
        now = self.clock()
        self.rate.add(now, counts.env_steps)
        if epoch is not None:
            self.epochs += 1
            self.test_success = epoch.test_success
            self.table.row(epoch_cells(epoch, self.eta(counts.env_steps)), epoch_note(self.epochs), EPOCH_STYLE)
        elif now >= self._next_row:
            self.table.row(interval_cells(self.snapshot(counts, now)))
        else:
            return
        self._previous = (now, counts)
        self._next_row = now + self.interval

    def snapshot(self, counts: RoundCounts, now: float) -> SerialSnapshot:
        """The run at `now`, its rates since the previous row."""
        then, before = self._previous
        elapsed = max(now - then, 1e-9)
        return SerialSnapshot(
            env_steps=counts.env_steps,
            episodes_per_second=(counts.episodes - before.episodes) / elapsed,
            updates_per_second=(counts.updates - before.updates) / elapsed,
            test_success=self.test_success,
            epsilon=counts.epsilon,
            policy_lag=counts.policy_lag,
            critic_loss=counts.critic_loss,
            wall_seconds=counts.wall_seconds,
            eta_seconds=self.eta(counts.env_steps),
        )
