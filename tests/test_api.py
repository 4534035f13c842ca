"""The Python API: `dcrl.train` does what `dcrl train` does (one path: the command calls it), the example in
docs/usage.md runs as written, logs/ holds INFO logs in both modes, and `import dcrl` stays light."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import dcrl
from dcrl.app.api import TrainResult, checked_resume_config
from dcrl.app.cli import app
from dcrl.core.config import CurriculumConfig
from dcrl.core.logs import LOG_FORMAT, record_logs

from .harness import ProcessOwner

USAGE = Path(__file__).parent.parent / "docs" / "usage.md"
USAGE_MARKER = "<!-- python api example: tests/test_api.py runs it -->"

EXAMPLE = """\
import dcrl
from dcrl.app.play import play

config = dcrl.RunConfig.from_preset(
    "single-worker",
    {
        "env_id": "FetchReach-v4",
        "run_dir": "runs/reach-api",
        "schedule": {"total_env_steps": 6000, "eval_every_env_steps": 2000},
    },
)
result = dcrl.train(config)  # serial; serial=False runs the services over loopback
print([(epoch.env_steps, epoch.test_success) for epoch in result.epochs])
run_config, policy = dcrl.load_policy(result.run_dir)
successes = play(run_config, policy, episodes=10, seed=run_config.seed)
print(f"success rate {sum(successes) / len(successes):.2f}")
"""
"""docs/usage.md's example, verbatim; the test shrinks only its budget."""

TINY_BUDGET = '"schedule": {"total_env_steps": 600, "eval_every_env_steps": 300, "eval_episodes": 2}'

# Wall time and rates differ between any two runs; everything else in metrics.csv must match exactly.
TIMING_COLUMNS = {"wall_seconds", "episodes_per_second", "updates_per_second"}


def tiny(run_dir: Path, steps: int = 600, **settings: object) -> dcrl.RunConfig:
    """A FetchReach run of a few seconds, exactly reproducible (one torch thread)."""
    return dcrl.RunConfig.from_preset(
        "single-worker",
        {
            "env_id": "FetchReach-v4",
            "run_dir": str(run_dir),
            "ddpg": {"batch_size": 64, "hidden_size": 32},
            "schedule": {"total_env_steps": steps, "eval_every_env_steps": 300, "eval_episodes": 2},
            "torch_threads": 1,
            **settings,
        },
    )


def test_the_usage_example_runs_as_written(tmp_path, monkeypatch, capsys):
    assert EXAMPLE.count('"schedule": {"total_env_steps": 6000, "eval_every_env_steps": 2000}') == 1
    monkeypatch.chdir(tmp_path)  # its run folder, runs/reach-api, goes there
    exec(compile(EXAMPLE.replace('"schedule": {"total_env_steps": 6000, "eval_every_env_steps": 2000}', TINY_BUDGET),
                 "usage example", "exec"), {})  # fmt: skip
    output = capsys.readouterr().out
    assert "serial run of FetchReach-v4 (dcrl), seed 0: runs/reach-api" in output
    assert re.search(r"^\[\(300, [01]\.\d+\), \(600, [01]\.\d+\)\]$", output, re.MULTILINE), output
    assert re.search(r"^success rate [01]\.\d\d$", output, re.MULTILINE), output
    run = tmp_path / "runs" / "reach-api"
    assert [row["env_steps"] for row in dcrl.read_metrics(run)] == [300, 600]
    assert [path.name for path in (run / "logs").iterdir()] == ["serial.log"]


def test_the_usage_doc_shows_the_example_that_is_tested():
    text = USAGE.read_text()
    assert USAGE_MARKER in text, "docs/usage.md lost the marker above its Python API example"
    block = text.split(USAGE_MARKER, 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert block == EXAMPLE


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> tuple[dcrl.RunConfig, TrainResult]:
    """One tiny serial run through the API, quiet, for the tests that look at it or build on it."""
    config = tiny(tmp_path_factory.mktemp("api") / "run")
    return config, dcrl.train(config, progress=False)


def test_train_returns_the_run_folder_and_every_epoch(finished_run, capsys):
    config, result = finished_run
    assert result.run_dir == config.run_dir and not result.stopped
    assert [epoch.env_steps for epoch in result.epochs] == [300, 600]
    assert [dataclasses.asdict(epoch) for epoch in result.epochs] == [
        dataclasses.asdict(dcrl.EpochMetrics.from_row(row)) for row in dcrl.read_metrics(result.run_dir)
    ]
    assert result.final_test_success == result.epochs[-1].test_success
    assert TrainResult(Path("x"), ()).final_test_success is None
    assert dcrl.load_run_config(result.run_dir).env_id == "FetchReach-v4"


def test_a_serial_run_logs_every_dcrl_logger_at_info_into_one_file(finished_run):
    _, result = finished_run
    assert [path.name for path in (result.run_dir / "logs").iterdir()] == ["serial.log"]
    log = (result.run_dir / "logs" / "serial.log").read_text()
    assert "INFO dcrl.app.api" in log and "serial run of FetchReach-v4" in log
    assert log.count("INFO dcrl.app.serial") == 3  # each epoch, then the end
    assert "epoch at 300 env steps: test success" in log and "finished at 600 env steps: total_env_steps" in log
    assert all(re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} [A-Z]+ dcrl[.\w]*\[\d+\]: ", line) for line in
               log.splitlines())  # fmt: skip


def test_a_folder_that_holds_a_run_is_refused_with_the_message_of_dcrl_train(finished_run):
    config, result = finished_run
    with pytest.raises(dcrl.RunFolderExistsError) as refused:
        dcrl.train(config, progress=False)
    assert "--resume" in str(refused.value) and "--overwrite" in str(refused.value)
    command = CliRunner().invoke(
        app,
        ["train", "--serial", "--preset", "single-worker", "--env", "FetchReach-v4", "--run-dir", str(config.run_dir)],
    )
    assert command.exit_code == 2 and command.output == f"error: {refused.value}\n"


def test_a_bad_setting_is_refused_with_the_message_of_dcrl_train(tmp_path):
    config = dcrl.RunConfig(env_id="FetchReach-v4", curriculum=CurriculumConfig(alpha=1.5), run_dir=tmp_path / "run")
    with pytest.raises(dcrl.ConfigError) as refused:
        dcrl.train(config)
    assert str(refused.value).startswith("curriculum.alpha = 1.5; allowed: strictly between 0.0 and 1.0")
    command = CliRunner().invoke(app, ["train", "--serial", "--env", "FetchReach-v4", "--alpha", "1.5"])
    assert command.exit_code == 2 and command.output == f"error: {refused.value}\n"
    assert not (tmp_path / "run").exists()  # refused before anything was written
    with pytest.raises(dcrl.ConfigError, match="progress interval"):
        dcrl.train(config, progress_interval=-1.0)


def test_resume_continues_the_run_with_its_own_config_and_refuses_another(finished_run):
    config, result = finished_run
    saved = dcrl.load_run_config(result.run_dir)
    with pytest.raises(dcrl.ConfigError, match=r"not: seed \(0 there, 3 here\)"):
        dcrl.train(dataclasses.replace(saved, seed=3), resume=True, progress=False)
    with pytest.raises(dcrl.ConfigError, match="config.run_dir is unset"):
        dcrl.train(dataclasses.replace(saved, run_dir=None), resume=True)
    longer = dataclasses.replace(saved, schedule=dataclasses.replace(saved.schedule, total_env_steps=900))
    resumed = dcrl.train(longer, resume=True, progress=False)
    assert [epoch.env_steps for epoch in resumed.epochs] == [300, 600, 900]
    assert [dataclasses.asdict(e) for e in resumed.epochs[:2]] == [dataclasses.asdict(e) for e in result.epochs]
    assert "resuming at 600 env steps" in (result.run_dir / "logs" / "serial.log").read_text()  # appended to


def test_checked_resume_config_lets_only_the_budget_and_the_device_change(tmp_path):
    config = tiny(tmp_path).resolved()
    (tmp_path / "config.json").write_text(json.dumps(config.to_dict()))
    more = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, total_env_steps=5000))
    assert checked_resume_config(dataclasses.replace(more, device="cpu"), tmp_path).schedule.total_env_steps == 5000
    other = dataclasses.replace(config, ddpg=dataclasses.replace(config.ddpg, gamma=0.9), seed=2)
    with pytest.raises(dcrl.ConfigError, match=r"not: seed \(0 there, 2 here\); ddpg.gamma \(0.98 there, 0.9 here\)"):
        checked_resume_config(other, tmp_path)


def test_progress_rows_do_not_change_what_a_run_computes(tmp_path, capsys):
    shown = dcrl.train(tiny(tmp_path / "shown"), progress_interval=0.0)  # a row after every round
    assert capsys.readouterr().out.count("epoch ") == 2
    quiet = dcrl.train(tiny(tmp_path / "quiet"), progress=False)
    assert capsys.readouterr().out == ""
    rows = [
        [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in dcrl.read_metrics(run.run_dir)]
        for run in (shown, quiet)
    ]
    assert rows[0] == rows[1] and len(rows[0]) == 2


@pytest.mark.process
def test_a_distributed_run_through_the_api_writes_an_info_log_per_service(tmp_path):
    with ProcessOwner(adopt_children=True):  # the services are children of this process: none is left behind
        schedule = {"total_env_steps": 1000, "eval_every_env_steps": 500, "eval_episodes": 2, "samples_per_insert": 8.0}
        config = dataclasses.replace(tiny(tmp_path / "run", schedule=schedule), torch_threads=None)
        result = dcrl.train(config, serial=False, progress=False)
    assert not result.stopped and [epoch.env_steps for epoch in result.epochs] == [500, 1000]
    logs = {path.name: path.read_text() for path in (tmp_path / "run" / "logs").iterdir()}
    assert set(logs) == {"launcher.log", "learner.log", "curriculum.log", "actors.log"}
    assert "INFO dcrl.learner" in logs["learner.log"] and "epoch at 1000 env steps" in logs["learner.log"]
    assert "INFO dcrl.curriculum" in logs["curriculum.log"] and "test success" in logs["curriculum.log"]
    assert "INFO dcrl[" in logs["actors.log"] and "actor/0 stopping" in logs["actors.log"]
    assert "INFO dcrl.app.launch" in logs["launcher.log"] and "exit code 0" in logs["launcher.log"]


def test_record_logs_takes_info_into_its_file_for_the_block_only(tmp_path):
    logger = logging.getLogger("dcrl")
    level, handlers = logger.level, list(logger.handlers)
    with record_logs(tmp_path / "logs" / "x.log"):
        logging.getLogger("dcrl.test").info("kept %d", 1)
        logging.getLogger("dcrl.test").debug("below INFO")
        logging.getLogger("other").warning("not a dcrl logger")
    logging.getLogger("dcrl.test").info("after the block")
    text = (tmp_path / "logs" / "x.log").read_text()
    assert text.endswith("INFO dcrl.test[" + str(os.getpid()) + "]: kept 1\n") and text.count("\n") == 1
    assert (logger.level, logger.handlers) == (level, handlers)
    assert LOG_FORMAT.startswith("%(asctime)s %(levelname)s %(name)s")


@pytest.mark.process
def test_record_logs_keeps_warnings_on_stderr_where_nothing_else_handles_them(tmp_path):
    script = (
        "import logging, pathlib, sys\n"
        "from dcrl.core.logs import record_logs\n"
        f"with record_logs(pathlib.Path({str(tmp_path / 'x.log')!r})):\n"
        "    logging.getLogger('dcrl.x').info('to the file only')\n"
        "    logging.getLogger('dcrl.x').warning('to both')\n"
    )
    with ProcessOwner() as owner:
        result = owner.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr == "to both\n"  # as Python's last-resort handler printed it before
    assert "INFO dcrl.x" in (tmp_path / "x.log").read_text() and "to both" in (tmp_path / "x.log").read_text()


@pytest.mark.process
def test_import_dcrl_stays_light_and_exports_a_documented_api():
    script = (
        "import inspect, sys\n"
        "import dcrl\n"
        "light = not any(name in sys.modules for name in ('torch', 'gymnasium', 'mujoco'))\n"
        "names = [name for name in dcrl.__all__ if name != '__version__']\n"
        "missing = [name for name in names if name not in dir(dcrl)]\n"
        "undocumented = [name for name in ('train', 'TrainResult', 'TrainingError', 'load_policy', 'RunConfig',\n"
        "    'Strategy', 'preset_settings', 'load_run_config', 'read_metrics')\n"
        "    if not (inspect.getdoc(getattr(dcrl, name)) or '').strip()]\n"
        "import dcrl.app.api, dcrl.core.config, dcrl.app.play\n"
        "same = dcrl.train is dcrl.app.api.train and dcrl.RunConfig is dcrl.core.config.RunConfig\n"
        "print(light, missing, undocumented, same, len(names))\n"
    )
    with ProcessOwner() as owner:
        result = owner.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    light, missing, undocumented, same, count = result.stdout.split(maxsplit=4)[:5]
    assert (light, missing, undocumented, same) == ("True", "[]", "[]", "True"), result.stdout
    assert int(count) >= 10
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dcrl.nope  # noqa: B018
