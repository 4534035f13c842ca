"""The progress table of `dcrl train`: one row per epoch (serial) or per status interval (distributed), drawn by rich.

Two layers. The pure one turns a value into the text of each cell: `epoch_cells` from a serial run's `EpochMetrics`,
`status_cells` from a `StatusSnapshot` (what the launcher folded from the services' status messages; how they got
there is not its business), `stall_note` and `waiting_text` for the rest. `ProgressTable` prints those cells with
rich as a table that grows a row at a time: the header once, above the first row, then each row as its own line,
with the same column widths as the header so the columns line up down a log file.

Why a table printed row by row and not a live display: a run's output goes to a terminal as often as to a CI log or a
file that someone follows with `tail -f`. rich's Console finds out which: on a terminal it colours (bold header, a
stall in red); elsewhere it writes plain text with no escape codes. Nothing is redrawn in place, so a file holds every
row as it was printed. A row is never folded or cut: the console is widened to the row when the terminal (or the 80
columns rich assumes for a file) is narrower, and a wider terminal wraps the line as it would any long line.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

from rich.box import Box
from rich.console import Console, JustifyMethod, RenderableType
from rich.table import Table
from rich.text import Text

from dcrl.runs import EpochMetrics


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
)
"""One row per epoch of `dcrl train --serial`, the cells of `epoch_cells`."""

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


def epoch_cells(metrics: EpochMetrics) -> tuple[str, ...]:
    """The cells of one serial epoch, in the order of `SERIAL_COLUMNS`."""
    return (
        f"{metrics.env_steps:,d}",
        f"{metrics.episodes_per_second:.1f}",
        f"{metrics.updates_per_second:.1f}",
        f"{metrics.test_success:.2f}",
        f"{metrics.epsilon:.3f}",
        f"{metrics.policy_lag:.1f}",
        f"{metrics.critic_loss:.4f}",
        f"{metrics.wall_seconds:.1f}",
    )


@dataclass(frozen=True)
class StatusSnapshot:
    """What the launcher knows of a distributed run at one moment, from the newest status of every service."""

    env_steps: int
    total_env_steps: int
    episodes_per_second: float  # since the previous snapshot
    updates_per_second: float
    test_success: float
    epsilon: float
    policy_lag: float
    critic_loss: float | None  # None while no learner status carries it
    wall_seconds: float  # since the launcher started
    actors: int  # actor instances that reported lately
    rejected: int  # messages every instance refused to decode, summed
    lost: int  # episodes the learner counted as lost
    restarts: int  # restarts of crashed services by the supervisor
    stalled_seconds: float  # 0 unless the learner has inserted nothing for longer than it tolerates


def status_cells(snapshot: StatusSnapshot) -> tuple[str, ...]:
    """The cells of one distributed status row, in the order of `DISTRIBUTED_COLUMNS`."""
    critic = "-" if snapshot.critic_loss is None else f"{snapshot.critic_loss:.4f}"
    return (
        f"{snapshot.env_steps:,d}/{snapshot.total_env_steps:,d}",
        f"{snapshot.episodes_per_second:.1f}",
        f"{snapshot.updates_per_second:.1f}",
        f"{snapshot.test_success:.2f}",
        f"{snapshot.epsilon:.3f}",
        f"{snapshot.policy_lag:.1f}",
        critic,
        f"{snapshot.wall_seconds:.1f}",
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


def table_of(columns: Sequence[Column], cells: Sequence[str] | None, alert: str = "") -> Table:
    """The rich table of one printed piece: the header alone (`cells` None) or one row without the header.

    A non-empty `alert` goes in a last, left-aligned column of its own, in red; a row without one ends at its last
    number (no trailing blanks in a log).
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
            table.add_column("", justify="left", no_wrap=True, style=ALERT_STYLE)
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

    def row(self, cells: Sequence[str], alert: str = "") -> None:
        """One row of cells (the header first, above the first row), `alert` after them in red."""
        if not self.header_printed:
            self._print(table_of(self.columns, None))
            self.header_printed = True
        self._print(table_of(self.columns, cells, alert))

    def note(self, text: str) -> None:
        """A line that is no row (waiting for a service), as plain text."""
        self.console.print(Text(text), soft_wrap=True)
