"""`dcrl status`'s pure part: status messages -> one row per service and the verdict, on hand-made statuses."""

from __future__ import annotations

import io
import json

import pytest
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.monitor import STATUS_COLUMNS, row_alert, row_cells, show_json, show_table
from dcrl.app.run_view import PRESENT_SECONDS, RunView, StatusLog, run_view
from dcrl.protocol import Status

NOW = 1_000_000.0


def status(service: str, instance: str, age: float = 0.5, **counters: float) -> Status:
    return Status(service, instance, NOW - age, counters)


def view_of(*statuses: Status) -> RunView:
    log = StatusLog()
    for each in sorted(statuses, key=lambda s: s.wall_time):
        log.add(each)
    return run_view("exp1", log.newest(), log.oldest(), NOW)


def healthy_run() -> list[Status]:
    return [
        status("learner", "learner-7", age=4.5, env_steps=1000.0, policy_version=10.0, policy_lag=1.5),
        status(
            "learner",
            "learner-7",
            env_steps=1400.0,
            policy_version=12.0,
            policy_lag=1.5,
            episodes_lost=3.0,
            stalled_seconds=0.0,
            rejected=2.0,
        ),
        status("curriculum", "0", epsilon=0.25, rejected=1.0),
        status("actor", "0", age=2.5, env_steps=500.0, policy_version=11.0),
        status("actor", "0", env_steps=600.0, policy_version=11.0),
        status("actor", "1", env_steps=700.0, policy_version=9.0),
        status("launcher", "0", restarts=2.0),
    ]


def row(view: RunView, service: str):
    return next(each for each in view.services if each.service == service)


def test_a_whole_run_is_healthy_with_a_row_per_service_and_rates_from_the_kept_statuses():
    view = view_of(*healthy_run())
    assert view.healthy and view.problems == ()
    assert [each.service for each in view.services] == ["learner", "curriculum", "actor", "launcher"]
    learner, curriculum, actors = row(view, "learner"), row(view, "curriculum"), row(view, "actor")
    assert (learner.env_steps, learner.policy_version, learner.policy_lag, learner.lost) == (1400, 12, 1.5, 3)
    assert learner.env_steps_per_second == pytest.approx(400 / 4.0)
    assert (actors.instances, actors.env_steps, actors.policy_version, actors.policy_lag) == (2, 1300, 9, 3.0)
    assert actors.env_steps_per_second == pytest.approx(100 / 2.0)  # actor 1 was heard once: no rate of its own
    assert curriculum.env_steps is None and curriculum.rejected == 1 and learner.rejected == 2
    assert view.restarts == 2 and row(view, "launcher").restarts == 2
    assert all(each.state == "ok" and each.present for each in view.services)


def test_a_service_never_heard_from_or_gone_quiet_is_missing():
    view = view_of(*[each for each in healthy_run() if each.service != "learner"])
    assert view.problems == ("learner missing",)
    learner = row(view, "learner")
    assert (learner.present, learner.seen, learner.last_seen_seconds, learner.state) == (False, 0, None, "missing")
    assert row_alert(learner) == "MISSING: never heard from"
    gone = view_of(*[each for each in healthy_run() if each.service != "curriculum"],
                   status("curriculum", "0", age=PRESENT_SECONDS + 1.0))  # fmt: skip
    assert gone.problems == ("curriculum missing",) and row_alert(row(gone, "curriculum")) == "MISSING"
    assert row(gone, "curriculum").last_seen_seconds == pytest.approx(PRESENT_SECONDS + 1.0)


def test_without_a_launcher_a_run_is_still_whole_but_a_launcher_that_went_away_is_missing():
    without = view_of(*[each for each in healthy_run() if each.service != "launcher"])
    assert without.healthy and "launcher" not in [each.service for each in without.services]
    left = view_of(*[each for each in healthy_run() if each.service != "launcher"],
                   status("launcher", "0", age=30.0))  # fmt: skip
    assert left.problems == ("launcher missing",)


def test_a_stalled_learner_makes_the_run_unhealthy():
    run = healthy_run()
    run[1] = status("learner", "learner-7", env_steps=1400.0, stalled_seconds=42.0)
    view = view_of(*run)
    assert view.problems == ("learner stalled 42 s: no episode inserted",)
    assert row(view, "learner").state == "stalled"
    assert row_alert(row(view, "learner")) == "STALLED 42 s: no episode inserted"


def test_a_restarted_learner_is_read_alone_and_replaced_actors_count_as_restarts():
    run = healthy_run()
    # learner-7 crashed; its successor resumed from the checkpoint at 1,200 env steps.
    run.append(status("learner", "learner-8", age=0.1, env_steps=1200.0, policy_version=13.0))
    run.append(status("actor", "5551", restarted=1.0, env_steps=10.0, policy_version=13.0))
    view = view_of(*run)
    learner = row(view, "learner")
    assert (learner.instances, learner.env_steps, learner.env_steps_per_second) == (2, 1200, None)  # never summed
    assert row(view, "actor").restarts == 1 and view.restarts == 2 + 1


def test_an_actor_without_a_policy_yet_has_no_version_and_a_falling_count_no_rate():
    view = view_of(
        status("learner", "0", age=3.0, env_steps=500.0),
        status("learner", "0", env_steps=100.0),  # a restarted instance of the same name counts from its checkpoint
        status("curriculum", "0"),
        status("actor", "0", policy_version=-1.0),
    )
    assert row(view, "actor").policy_version is None and row(view, "actor").policy_lag is None
    assert row(view, "learner").env_steps_per_second is None and row(view, "learner").policy_version is None


def test_the_status_log_keeps_the_window_the_rates_span():
    log = StatusLog(seconds=10.0)
    for age in (30.0, 20.0, 12.0, 8.0, 1.0):
        log.add(status("learner", "0", age=age, env_steps=100.0 - age))
    log.add(status("learner", "0", age=5.0, env_steps=0.0))  # arrived late: older than the newest
    kept = log.by_instance[("learner", "0")]
    assert [round(NOW - each.wall_time) for each in kept] == [12, 8, 1]  # the newest 10 s and the one before
    assert log.newest()[("learner", "0")].counters["env_steps"] == 99.0


def test_the_json_is_one_object_with_every_service_and_the_verdict():
    out = io.StringIO()
    show_json(view_of(*healthy_run()[2:]), out)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1
    data = json.loads(lines[0])
    assert data["healthy"] is False and data["problems"] == ["learner missing"] and data["run"] == "exp1"
    services = {each["service"]: each for each in data["services"]}
    assert list(services) == ["learner", "curriculum", "actor", "launcher"]
    assert services["learner"]["present"] is False and services["actor"]["instances"] == 2
    expected = {"present", "instances", "env_steps", "env_steps_per_second", "policy_version", "policy_lag",
                "rejected", "lost", "restarts", "stalled_seconds", "state", "last_seen_seconds"}  # fmt: skip
    assert expected <= set(services["actor"])


def test_the_table_has_a_row_per_service_the_alerts_after_them_and_the_verdict(monkeypatch):
    for name in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "COLUMNS"):  # rich would colour or narrow it
        monkeypatch.delenv(name, raising=False)
    view = view_of(*healthy_run()[2:])
    out = io.StringIO()
    show_table(view, out, clear=True)  # not a terminal: nothing is cleared
    header, rule, *rows, verdict = out.getvalue().splitlines()
    assert header.split()[:2] == ["service", "there"] and set(rule) == {"-"}
    assert [line.split()[0] for line in rows] == ["learner", "curriculum", "actor", "launcher"]
    assert rows[0].endswith("MISSING: never heard from") and rows[2].split()[1:3] == ["2", "1,300"]
    assert verdict == "run exp1: UNHEALTHY: learner missing"
    assert all(len(row_cells(each)) == len(STATUS_COLUMNS) for each in view.services)


def test_status_refuses_a_bad_run_name_before_opening_a_session():
    result = CliRunner().invoke(app, ["status", "--run", "a/b", "--once"])
    assert result.exit_code == 2 and "cannot be part of a Zenoh key" in result.output
