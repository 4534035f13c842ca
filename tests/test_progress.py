"""The progress table of `dcrl train`: the cells of a row, its rendering by rich, and the launcher's status fold."""

from __future__ import annotations

import io
import math
import re
import signal
import sys
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.color import Color
from rich.text import Text
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.launch import Progress
from dcrl.app.progress import (
    DISTRIBUTED_COLUMNS,
    SERIAL_COLUMNS,
    Column,
    ProgressTable,
    RateWindow,
    RoundCounts,
    SerialProgress,
    SerialSnapshot,
    StatusSnapshot,
    epoch_cells,
    epoch_note,
    eta_seconds,
    format_eta,
    interval_cells,
    stall_note,
    status_cells,
    table_of,
    waiting_text,
)
from dcrl.core.config import RunConfig, shown_defaults
from dcrl.core.metrics import EpochMetrics
from dcrl.core.runs import read_metrics
from dcrl.core.settings import declared_settings
from dcrl.protocol import Status

from .harness import wait_until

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


def serial_snapshot(**values: object) -> SerialSnapshot:
    defaults: dict[str, object] = dict(
        env_steps=1_200,
        episodes_per_second=2.5,
        updates_per_second=40.0,
        test_success=0.75,
        epsilon=0.25,
        policy_lag=0.0,
        critic_loss=0.05,
        wall_seconds=30.0,
        eta_seconds=80.0,
    )
    defaults.update(values)
    return SerialSnapshot(**defaults)  # type: ignore[arg-type]


def reference_row(columns: tuple[Column, ...], cells: tuple[str, ...]) -> str:
    """The layout written plainly: each cell right-aligned in its column's width, 3 blanks between columns."""
    return "   ".join(cell.rjust(max(column.min_width, len(cell))) for column, cell in zip(columns, cells, strict=True))


# --- cells ------------------------------------------------------------------------------------------------------------


def test_epoch_cells_format_each_metric():
    assert epoch_cells(metrics()) == ("12,345", "12.3", "56.8", "0.50", "0.300", "1.5", "0.0123", "61.0", "-")
    assert epoch_cells(metrics(), eta=250.0)[-1] == "4m10s"
    assert len(epoch_cells(metrics())) == len(SERIAL_COLUMNS)


def test_interval_cells_show_what_is_not_known_yet_as_a_dash():
    known = serial_snapshot()
    assert interval_cells(known) == ("1,200", "2.5", "40.0", "0.75", "0.250", "0.0", "0.0500", "30.0", "1m20s")
    unknown = serial_snapshot(test_success=None, policy_lag=None, critic_loss=None, eta_seconds=None)
    assert interval_cells(unknown) == ("1,200", "2.5", "40.0", "-", "0.250", "-", "-", "30.0", "-")
    assert len(interval_cells(known)) == len(SERIAL_COLUMNS)


def test_status_cells_show_done_over_total_and_the_counters():
    cells = status_cells(snapshot(env_steps=250_000, total_env_steps=5_000_000, rejected=7, critic_loss=0.5))
    assert cells == (
        "250,000/5,000,000", "1.5", "2.2", "0.50", "0.300", "1.0", "0.5000", "12.0", "-", "2", "7", "1", "3",
    )  # fmt: skip
    assert status_cells(snapshot(eta_seconds=3720.0))[8] == "1h02m"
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
    with pytest.raises(ValueError, match="2 cells for 9 columns"):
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


def test_after_a_learner_restart_the_fold_reads_the_new_learner_alone_and_shows_its_rates_as_unknown():
    progress = Progress()
    progress.add(status("curriculum", "0", epsilon=0.25))
    old = Status("learner", "learner-11", time.time() - 2.0, {"env_steps": 5000.0, "episodes": 100.0, "updates": 900.0})
    progress.add(old)
    progress.last_line = time.monotonic() - 2.0
    assert progress.snapshot() is not None
    # Killed; its successor resumed from the checkpoint at 4,000 env steps, and the old status is still recent.
    progress.add(status("learner", "learner-12", env_steps=4000.0, episodes=80.0, updates=700.0))
    restarted = progress.snapshot()
    assert restarted is not None and restarted.env_steps == 4000  # not 9,000: the two are never summed
    assert restarted.episodes_per_second is None and restarted.updates_per_second is None
    assert status_cells(restarted)[1:3] == ("-", "-")  # not -6.3 episodes/s
    progress.add(status("learner", "learner-12", env_steps=4100.0, episodes=82.0, updates=710.0))
    after = progress.snapshot()
    assert after is not None and after.episodes_per_second is not None and after.episodes_per_second > 0


def test_a_restarted_rollout_process_counts_as_a_restart_and_a_missing_epsilon_as_unknown():
    progress = Progress()
    progress.add(status("learner", "learner-1", env_steps=100.0))
    progress.add(status("actor", "0", restarted=0.0))
    progress.restarts = 2  # the launcher's supervisor's
    assert progress.snapshot().restarts == 2  # type: ignore[union-attr]
    # Actor 1 crashed; its group's supervisor started a replacement under a fresh id.
    progress.add(Status("actor", "1", time.time() - 60.0, {"restarted": 0.0}))
    progress.add(status("actor", "1873311", restarted=1.0))
    progress.add(status("actor", "942113", restarted=1.0))  # and another
    now = progress.snapshot()
    assert now is not None and now.restarts == 4 and now.actors == 3
    # No curriculum status yet (a restarted one loads its checkpoint): epsilon is unknown, not 0.000.
    assert now.epsilon is None and status_cells(now)[4] == "-"
    progress.add(status("curriculum", "0", epsilon=0.125))
    assert progress.snapshot().epsilon == 0.125  # type: ignore[union-attr]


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


def test_the_fold_tells_the_time_left_from_the_recent_env_step_rate():
    progress = Progress()
    progress.add(status("learner", "0", env_steps=3000.0, total_env_steps=10_000.0))
    progress.env_step_rate.add(time.monotonic() - 10.0, 1000.0)  # 10 s ago the learner was at 1,000
    now = progress.snapshot()
    assert now is not None and now.eta_seconds == pytest.approx((10_000 - 3000) / (2000 / 10.0), rel=0.01)
    progress = Progress()
    progress.add(status("learner", "0", env_steps=3000.0))  # a status without its budget: no time left to tell
    first = progress.snapshot()
    assert first is not None and first.eta_seconds is None and status_cells(first)[8] == "-"


# --- the time left ----------------------------------------------------------------------------------------------------


def test_eta_is_the_env_steps_left_over_the_rate():
    assert eta_seconds(1000, 5000, 10.0) == 400.0
    assert eta_seconds(5000, 5000, None) == 0.0  # there already: no rate needed
    assert eta_seconds(6000, 5000, 10.0) == 0.0
    assert eta_seconds(1000, 5000, None) is None  # no rate yet
    assert eta_seconds(1000, 5000, 0.0) is None  # nothing moves: no time can be told
    assert eta_seconds(1000, 5000, -3.0) is None
    assert eta_seconds(1000, 5000, math.nan) is None
    with pytest.raises(ValueError, match="allowed: >= 0"):
        eta_seconds(-1, 5000, 1.0)


@pytest.mark.parametrize(
    ("seconds", "text"),
    [
        (None, "-"), (0.0, "0s"), (0.4, "0s"), (42.0, "42s"), (59.4, "59s"), (59.6, "1m00s"), (250.0, "4m10s"),
        (3599.0, "59m59s"), (3599.6, "1h00m"), (3720.0, "1h02m"), (3749.0, "1h02m"), (3751.0, "1h03m"),
        (86_399.0, "1d00h"), (2 * 86_400 + 3 * 3600, "2d03h"), (100 * 86_400, "100d00h"),
    ],
)  # fmt: skip
def test_format_eta_shows_the_two_largest_units(seconds, text):
    assert format_eta(seconds) == text


@pytest.mark.parametrize("seconds", [-1.0, math.nan, math.inf])
def test_format_eta_refuses_what_is_no_time_left(seconds):
    with pytest.raises(ValueError, match="allowed: a finite number >= 0"):
        format_eta(seconds)


def parsed_eta(text: str) -> tuple[float, float, int]:
    """The seconds an ETA text stands for, how far it may be from the seconds it was made from (half of each unit
    rounded to on the way down to the one shown), and the value of its second unit."""
    for pattern, big, small, slack in (
        (r"(\d+)d(\d\d)h", 86_400, 3600, 0.5 + 30 + 1800),
        (r"(\d+)h(\d\d)m", 3600, 60, 0.5 + 30),
        (r"(\d+)m(\d\d)s", 60, 1, 0.5),
        (r"()(\d+)s", 0, 1, 0.5),
    ):
        match = re.fullmatch(pattern, text)
        if match:
            return int(match.group(1) or 0) * big + int(match.group(2)) * small, slack, int(match.group(2))
    raise AssertionError(f"not an ETA: {text!r}")


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=0.0, max_value=1e8, allow_nan=False))
def test_an_eta_text_stands_for_its_seconds_within_its_rounding(seconds):
    text = format_eta(seconds)
    value, slack, second_unit = parsed_eta(text)
    assert abs(value - seconds) <= slack + 1e-6, text
    if re.fullmatch(r"\d+[dhm]\d\d[hms]", text):
        assert second_unit < {"h": 24, "m": 60, "s": 60}[text[-1]]  # 1h60m is 2h00m


def test_the_rate_is_over_the_latest_window_not_since_the_start():
    window = RateWindow(seconds=20.0)
    # A slow start (nothing for 20 s, the services starting), then 10 env steps/s.
    for at, count in [(0, 0), (10, 0), (20, 0), (30, 100), (40, 200), (50, 300)]:
        window.add(at, count)
    assert list(window.samples) == [(30, 100), (40, 200), (50, 300)]  # the oldest: 20 s before the newest
    assert window.rate() == 10.0  # the average since the start, 300 / 50 = 6/s, would still carry the start


def test_the_rate_window_keeps_two_samples_further_apart_than_it_and_restarts_when_the_count_falls():
    window = RateWindow(seconds=10.0)
    assert window.rate() is None
    window.add(0.0, 0.0)
    assert window.rate() is None  # one sample: no rate
    window.add(0.0, 5.0)
    assert window.rate() is None  # none apart in time
    window.add(100.0, 55.0)
    assert window.rate() == 0.5  # a slow round: the two newest samples, 100 s apart
    window.add(110.0, 20.0)  # a restarted learner counts from its checkpoint again
    assert list(window.samples) == [(110.0, 20.0)] and window.rate() is None
    window.add(120.0, 120.0)
    assert window.rate() == 10.0
    with pytest.raises(ValueError, match="before the previous sample"):
        window.add(119.0, 130.0)
    with pytest.raises(ValueError, match="allowed: > 0"):
        RateWindow(seconds=0.0)


def reference_rate(samples: list[tuple[float, float]], seconds: float) -> float | None:
    """The window's rule written plainly, from every sample at once."""
    start = 0
    for i in range(1, len(samples)):
        if samples[i][1] < samples[i - 1][1]:
            start = i  # a fall: the window starts again there
    kept = samples[start:]
    if len(kept) < 2:
        return None
    newest = kept[-1][0]
    # The oldest sample kept: the newest one at least `seconds` before the newest sample, never the newest itself.
    before = [i for i in range(len(kept) - 1) if kept[i][0] <= newest - seconds]
    first = kept[before[-1]] if before else kept[0]
    if newest <= first[0]:
        return None
    return (kept[-1][1] - first[1]) / (newest - first[0])


@settings(max_examples=200, deadline=None)
@given(
    steps=st.lists(st.tuples(st.integers(0, 30), st.integers(-50, 500)), min_size=1, max_size=40),
    seconds=st.integers(1, 60),
)
def test_the_rate_window_agrees_with_the_rule_written_plainly(steps, seconds):
    samples, at, count = [], 0.0, 0.0
    window = RateWindow(seconds=float(seconds))
    for dt, dcount in steps:
        at, count = at + dt, max(count + dcount, 0.0)
        samples.append((at, count))
        window.add(at, count)
        assert window.rate() == pytest.approx(reference_rate(samples, float(seconds)))


# --- a serial run's rows ----------------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def counts(env_steps: int) -> RoundCounts:
    """A run of 2 episodes and 20 updates per 100 env steps, 100 env steps a second."""
    return RoundCounts(
        env_steps=env_steps,
        episodes=env_steps // 50,
        updates=env_steps // 5,
        wall_seconds=env_steps / 100,
        epsilon=0.5,
        policy_lag=0.0,
        critic_loss=0.1,
    )


def test_a_serial_run_prints_a_row_every_interval_between_its_epoch_rows(plain_environment):
    out, clock = io.StringIO(), FakeClock()
    progress = SerialProgress(ProgressTable(SERIAL_COLUMNS, file=out), 1000, counts(0), interval=2.0, clock=clock)
    epoch = metrics(env_steps=500, test_success=0.4)
    for second in range(1, 8):  # a round of 100 env steps a second; the 5th closes the first epoch
        clock.now = float(second)
        progress.after_round(counts(100 * second), epoch if second == 5 else None)
    lines = out.getvalue().splitlines()
    assert lines[0] == reference_row(SERIAL_COLUMNS, tuple(c.header for c in SERIAL_COLUMNS))
    # At 2 s and 4 s (rates since the row before: 4 episodes and 40 updates in 2 s), the epoch at 5 s, then 2 s on.
    assert lines[2:] == [
        reference_row(SERIAL_COLUMNS, ("200", "2.0", "20.0", "-", "0.500", "0.0", "0.1000", "2.0", "8s")),
        reference_row(SERIAL_COLUMNS, ("400", "2.0", "20.0", "-", "0.500", "0.0", "0.1000", "4.0", "6s")),
        reference_row(SERIAL_COLUMNS, epoch_cells(epoch, 5.0)) + "   epoch 1",
        reference_row(SERIAL_COLUMNS, ("700", "2.0", "20.0", "0.40", "0.500", "0.0", "0.1000", "7.0", "3s")),
    ]


def test_interval_0_gives_a_row_after_every_round_and_a_resumed_run_counts_its_epochs_on(plain_environment):
    out, clock = io.StringIO(), FakeClock()
    clock.now = 100.0
    table = ProgressTable(SERIAL_COLUMNS, file=out)
    progress = SerialProgress(table, 1000, counts(600), test_success=0.5, epochs=2, interval=0.0, clock=clock)
    for second, epoch in ((101, None), (102, None), (103, metrics(env_steps=900))):
        clock.now = float(second)
        progress.after_round(counts(100 * (second - 94)), epoch)
    rows = out.getvalue().splitlines()[2:]
    assert [row.split()[0] for row in rows] == ["700", "800", "900"]
    assert rows[0].split()[3] == "0.50" and rows[-1].endswith("   epoch 3")
    with pytest.raises(ValueError, match="progress interval"):
        SerialProgress(table, 1000, counts(0), interval=-1.0)
    with pytest.raises(ValueError, match="epoch number"):
        epoch_note(0)


def test_an_epoch_row_is_labelled_in_bold_not_in_the_alert_red(plain_environment):
    out = io.StringIO()
    table = ProgressTable(SERIAL_COLUMNS, file=out, force_terminal=True)
    SerialProgress(table, 1000, counts(0), clock=FakeClock()).after_round(counts(100), metrics(env_steps=100))
    rendered = Text.from_ansi(out.getvalue())
    label = rendered.plain.index("epoch 1")
    styles = [span.style for span in rendered.spans if span.start <= label < span.end]
    assert any(style.bold for style in styles)
    assert not any(style.color is not None and style.color.number == Color.parse("red").number for style in styles)


SERIAL_TINY = ["train", "--serial", "--preset", "single-worker", "--env", "FetchReach-v4", "--torch-threads", "1"]


def test_dcrl_train_serial_shows_a_row_after_each_round_between_its_epoch_rows(tmp_path, plain_environment):
    # --progress-interval 0: a row after every round (2 actors: 100 env steps), whatever the machine's speed.
    run = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        [*SERIAL_TINY, "--steps", "600", "--eval-every", "300", "--eval-episodes", "1", "--progress-interval", "0",
         "--run-dir", str(run)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    header = next(i for i, line in enumerate(lines) if "test success" in line)
    assert lines[header].split()[-1] == "ETA"
    rows = [line for line in lines[header + 2 :] if line.split() and line.split()[0].replace(",", "").isdigit()]
    assert [row.split()[0] for row in rows] == ["100", "200", "300", "400", "500", "600"]
    assert [row.endswith(f"   epoch {n}") for row, n in zip(rows, (0, 0, 1, 0, 0, 2), strict=True)] == [
        False, False, True, False, False, True,
    ]  # fmt: skip
    assert rows[0].split()[3] == "-" and rows[3].split()[3] == rows[2].split()[3]  # the latest test, once there is one
    assert rows[-1].split()[8] == "0s"
    assert [row["env_steps"] for row in read_metrics(run)] == [300, 600]  # one metrics.csv row per epoch row


def test_sigint_stops_a_serial_run_with_a_checkpoint_and_exit_code_130(processes, tmp_path):
    from dcrl.core.checkpoint import load_checkpoint

    run, log = tmp_path / "run", tmp_path / "train.log"
    process = processes.start(
        [sys.executable, "-m", "dcrl", *SERIAL_TINY, "--steps", "1000000", "--eval-every", "200"]
        + ["--eval-episodes", "1", "--run-dir", str(run)],
        log=log,
    )

    def checkpointed() -> bool:  # the first epoch is done and checkpointed: the signal handlers are in place
        assert process.poll() is None, log.read_text()
        return (run / "checkpoints" / "resume.pt").is_file()

    wait_until("the first checkpoint", checkpointed, 300, log.read_text)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=180) == 130, log.read_text()  # stopped, not finished (0)
    output = log.read_text()
    assert "SIGINT: stopping after this round with a checkpoint" in output
    assert f"continue with: dcrl train --serial --resume {run}" in output
    state, rows = load_checkpoint(run / "checkpoints" / "resume.pt"), read_metrics(run)
    assert 1_000_000 > state["env_steps"] >= rows[-1]["env_steps"] >= 200  # saved at the round it stopped after
    serial_log = (run / "logs" / "serial.log").read_text()
    assert "INFO dcrl.app.serial" in serial_log and "stopped early at" in serial_log and "SIGINT" in serial_log


# --- dcrl train --help ------------------------------------------------------------------------------------------------


def help_entries(output: str) -> dict[str, str]:
    """Each option of a rich --help page, by flag: its row's text, with the wrapped lines joined."""
    text = " ".join(re.sub(r"[\u2500-\u257f]", " ", output).split())  # no box drawing, one line
    starts = list(re.finditer(r"(?<!\S)(--[a-z0-9-]+)(?: --no-[a-z0-9-]+)? <[^>]*>", text))
    ends = [match.start() for match in starts[1:]] + [len(text)]
    return {match.group(1): text[match.start() : end] for match, end in zip(starts, ends, strict=True)}


def test_train_help_shows_every_setting_and_every_option_with_its_default():
    result = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    entries = help_entries(result.output)
    shown = shown_defaults()
    settings_seen = 0
    for entry in declared_settings(RunConfig):
        assert entry.flag in entries, entry.flag
        assert f"Default: {shown[entry.name]}." in entries[entry.flag], (entry.name, entries[entry.flag])
        settings_seen += 1
    assert settings_seen == len(shown) > 50
    alpha = "Default: unset: the task's (0.2 FetchSlide, else 0.5)."  # the task decides it under every preset
    assert alpha in entries["--alpha"]
    for own in ("--config", "--serial", "--resume", "--overwrite", "--progress-interval"):
        assert "Default: " in entries[own], entries[own]
    assert "Default: 2.0." in entries["--progress-interval"]
