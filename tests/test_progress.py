"""The progress table of `dcrl train`: the cells of a row, its rendering by rich, and the launcher's status fold."""

from __future__ import annotations

import io
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.color import Color
from rich.text import Text

from dcrl.launch import Progress
from dcrl.progress import (
    DISTRIBUTED_COLUMNS,
    SERIAL_COLUMNS,
    Column,
    ProgressTable,
    StatusSnapshot,
    epoch_cells,
    stall_note,
    status_cells,
    table_of,
    waiting_text,
)
from dcrl.protocol import Status
from dcrl.runs import EpochMetrics

# What makes rich colour a file, or take its width from the environment: none of it may leak into a test.
RICH_ENVIRONMENT = ("FORCE_COLOR", "NO_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "COLUMNS", "JUPYTER_COLUMNS")


@pytest.fixture
def plain_environment(monkeypatch):
    for name in RICH_ENVIRONMENT:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def metrics(**values: float) -> EpochMetrics:
    defaults = dict(
        env_steps=12_345,
        episodes=100,
        updates=2_000,
        wall_seconds=61.04,
        test_success=0.5,
        train_success=0.25,
        epsilon=0.3,
        exploration_fraction=0.2,
        policy_lag=1.5,
        critic_loss=0.012_34,
        actor_loss=-0.5,
        mean_q=-1.0,
        episodes_per_second=12.34,
        updates_per_second=56.78,
    )
    defaults.update(values)
    return EpochMetrics(**defaults)  # type: ignore[arg-type]


def snapshot(**values: object) -> StatusSnapshot:
    defaults: dict[str, object] = dict(
        env_steps=1_000,
        total_env_steps=1_000_000,
        episodes_per_second=1.5,
        updates_per_second=2.25,
        test_success=0.5,
        epsilon=0.3,
        policy_lag=1.0,
        critic_loss=None,
        wall_seconds=12.0,
        actors=2,
        rejected=0,
        lost=1,
        restarts=3,
        stalled_seconds=0.0,
    )
    defaults.update(values)
    return StatusSnapshot(**defaults)  # type: ignore[arg-type]


def reference_row(columns: tuple[Column, ...], cells: tuple[str, ...]) -> str:
    """The layout written plainly: each cell right-aligned in its column's width, 3 blanks between columns."""
    return "   ".join(cell.rjust(max(column.min_width, len(cell))) for column, cell in zip(columns, cells, strict=True))


# --- cells ------------------------------------------------------------------------------------------------------------


def test_epoch_cells_format_each_metric():
    assert epoch_cells(metrics()) == ("12,345", "12.3", "56.8", "0.50", "0.300", "1.5", "0.0123", "61.0")
    assert len(epoch_cells(metrics())) == len(SERIAL_COLUMNS)


def test_status_cells_show_done_over_total_and_the_counters():
    cells = status_cells(snapshot(env_steps=250_000, total_env_steps=5_000_000, rejected=7, critic_loss=0.5))
    assert cells == (
        "250,000/5,000,000", "1.5", "2.2", "0.50", "0.300", "1.0", "0.5000", "12.0", "2", "7", "1", "3",
    )  # fmt: skip
    assert len(cells) == len(DISTRIBUTED_COLUMNS)
    assert [c.header for c in DISTRIBUTED_COLUMNS[1 : len(SERIAL_COLUMNS)]] == [c.header for c in SERIAL_COLUMNS[1:]]


def test_a_critic_loss_no_status_carries_shows_a_dash_not_zero():
    assert status_cells(snapshot(critic_loss=None))[6] == "-"
    assert status_cells(snapshot(critic_loss=0.0))[6] == "0.0000"


def test_stall_note_only_when_stalled():
    assert stall_note(0.0) == ""
    assert stall_note(12.4) == "STALLED 12 s: no episode inserted"
    with pytest.raises(ValueError, match="stalled_seconds"):
        stall_note(-1.0)


def test_waiting_text_says_what_is_up():
    assert waiting_text(2, True) == "waiting for the learner (2 actors, curriculum up)"
    assert waiting_text(0, False) == "waiting for the learner (0 actors, curriculum down)"


def test_a_column_narrower_than_its_header_and_a_row_of_the_wrong_length_are_refused():
    with pytest.raises(ValueError, match="min_width"):
        Column("test success", 4)
    with pytest.raises(ValueError, match="2 cells for 8 columns"):
        table_of(SERIAL_COLUMNS, ("1", "2"))
    with pytest.raises(ValueError, match="alert belongs to a row"):
        table_of(SERIAL_COLUMNS, None, "STALLED")


# --- rendering --------------------------------------------------------------------------------------------------------


def test_a_file_gets_plain_aligned_rows_under_one_header(plain_environment):
    out = io.StringIO()  # not a terminal, like a CI log or `> file`
    table = ProgressTable(SERIAL_COLUMNS, file=out)
    rows = [epoch_cells(metrics(env_steps=steps, test_success=steps / 3000)) for steps in (1000, 2000, 3000)]
    for cells in rows:
        table.row(cells)
    text = out.getvalue()
    assert "\x1b" not in text and "\r" not in text  # no colour, no cursor movement, nothing redrawn
    lines = text.splitlines()
    assert lines[0] == reference_row(SERIAL_COLUMNS, tuple(c.header for c in SERIAL_COLUMNS))
    assert set(lines[1]) == {"-"} and len(lines[1]) == len(lines[0])
    assert lines[2:] == [reference_row(SERIAL_COLUMNS, cells) for cells in rows]
    assert text.count("test success") == 1


def test_a_distributed_row_wider_than_the_console_stays_one_line(plain_environment):
    plain_environment.setenv("COLUMNS", "40")  # rich's width for a file; the row is about 150 wide
    out = io.StringIO()
    table = ProgressTable(DISTRIBUTED_COLUMNS, file=out)
    assert table.detected_width == 40
    table.row(status_cells(snapshot()))
    table.row(status_cells(snapshot(stalled_seconds=30.0)), stall_note(30.0))
    lines = out.getvalue().splitlines()
    assert len(lines) == 4
    assert lines[2] == reference_row(DISTRIBUTED_COLUMNS, status_cells(snapshot()))
    assert lines[3] == reference_row(DISTRIBUTED_COLUMNS, status_cells(snapshot())) + "   " + stall_note(30.0)
    assert "\x1b" not in out.getvalue()


def test_a_terminal_gets_the_stall_in_red_and_nothing_else_in_red(plain_environment):
    out = io.StringIO()
    table = ProgressTable(DISTRIBUTED_COLUMNS, file=out, force_terminal=True)
    table.row(status_cells(snapshot()))
    table.row(status_cells(snapshot(stalled_seconds=30.0)), stall_note(30.0))
    assert "\x1b[" in out.getvalue()
    rendered = Text.from_ansi(out.getvalue())  # rich reads its own escape codes back into styled spans
    stall = rendered.plain.index("STALLED")
    red = Color.parse("red")
    red_spans = [
        span for span in rendered.spans if span.style.color is not None and span.style.color.number == red.number
    ]
    assert any(span.start <= stall < span.end for span in red_spans)
    assert all(span.start >= rendered.plain.rindex("\n", 0, stall) for span in red_spans)  # only on the stalled row
    header_end = rendered.plain.index("\n")
    assert any(span.style.bold and span.end <= header_end for span in rendered.spans)  # a bold header
    assert rendered.plain.splitlines()[2] == reference_row(DISTRIBUTED_COLUMNS, status_cells(snapshot()))


def test_a_note_is_one_plain_line_and_does_not_print_the_header(plain_environment):
    out = io.StringIO()
    table = ProgressTable(DISTRIBUTED_COLUMNS, file=out, width=20)
    table.note(waiting_text(2, False))
    assert out.getvalue() == "waiting for the learner (2 actors, curriculum down)\n"
    table.row(status_cells(snapshot()))
    assert out.getvalue().count("env steps") == 1


finite = st.floats(min_value=0.0, max_value=1e9, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.integers(0, 10**12),
    rates=st.tuples(finite, finite),
    fractions=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)),
    lag=finite,
    loss=finite,
    wall=finite,
    width=st.integers(10, 200),
)
def test_any_epoch_is_one_row_holding_every_cell_whatever_the_width(steps, rates, fractions, lag, loss, wall, width):
    row = epoch_cells(
        metrics(
            env_steps=steps,
            episodes_per_second=rates[0],
            updates_per_second=rates[1],
            test_success=fractions[0],
            epsilon=fractions[1],
            policy_lag=lag,
            critic_loss=loss,
            wall_seconds=wall,
        )
    )
    out = io.StringIO()
    ProgressTable(SERIAL_COLUMNS, file=out, force_terminal=False, width=width).row(row)
    lines = out.getvalue().splitlines()
    assert len(lines) == 3  # header, rule, the row: nothing folded onto a second line
    assert lines[2] == reference_row(SERIAL_COLUMNS, row)  # nothing cut either


# --- the launcher's fold of status messages ---------------------------------------------------------------------------


def status(service: str, instance: str, **counters: float) -> Status:
    return Status(service, instance, time.time(), counters)


def test_the_fold_waits_for_the_learner_then_sums_the_counters():
    progress = Progress()
    progress.add(status("actor", "0", rejected=1.0))
    progress.add(status("curriculum", "0", epsilon=0.25, rejected=2.0))
    assert progress.snapshot() is None
    progress.add(status("actor", "1"))
    progress.add(status("launcher", "0", rejected=4.0))
    progress.add(
        status(
            "learner",
            "0",
            env_steps=3000.0,
            episodes=60.0,
            updates=900.0,
            total_env_steps=10_000.0,
            test_success=0.75,
            policy_lag=2.0,
            episodes_lost=5.0,
            stalled_seconds=0.0,
            rejected=8.0,
        )  # fmt: skip
    )
    progress.restarts = 2
    progress.last_line = time.monotonic() - 10.0  # the previous row: at least 10 s ago
    now = progress.snapshot()
    assert now is not None
    assert (now.env_steps, now.total_env_steps, now.test_success, now.epsilon, now.policy_lag) == (
        3000, 10_000, 0.75, 0.25, 2.0,
    )  # fmt: skip
    assert (now.actors, now.rejected, now.lost, now.restarts) == (2, 1 + 2 + 4 + 8, 5, 2)
    assert now.critic_loss is None and now.stalled_seconds == 0.0
    assert 0.0 < now.episodes_per_second <= 60.0 / 10.0 and 0.0 < now.updates_per_second <= 900.0 / 10.0
    progress.add(status("learner", "0", env_steps=3000.0, episodes=60.0, updates=900.0, critic_loss=0.125))
    again = progress.snapshot()
    assert again is not None and again.critic_loss == 0.125
    assert again.episodes_per_second == 0.0  # nothing new since the previous row


def test_the_fold_shows_a_note_then_rows_with_the_stall_after_them(plain_environment):
    out = io.StringIO()
    table = ProgressTable(DISTRIBUTED_COLUMNS, file=out)
    progress = Progress()
    progress.add(status("curriculum", "0"))
    progress.show(table)
    assert out.getvalue() == "waiting for the learner (0 actors, curriculum up)\n"
    progress.add(status("learner", "0", env_steps=500.0, total_env_steps=1000.0, stalled_seconds=42.0))
    progress.show(table)
    header, rule, row = out.getvalue().splitlines()[1:]
    assert "rejected" in header and "restarts" in header and set(rule) == {"-"}
    assert row.split()[0] == "500/1,000" and row.endswith("   STALLED 42 s: no episode inserted")
