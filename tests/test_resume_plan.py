"""The resume plan (dcrl/core/resume.py): whether a run starts or resumes in its folder, from which checkpoint, and
what it refuses; each case on a folder of empty files, as a stopped run leaves them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dcrl.core.config import RunConfig
from dcrl.core.errors import ConfigError
from dcrl.core.resume import (
    Intent,
    Mode,
    ResumePlan,
    checked_resume_config,
    plan_run,
    refuse_resume_flags,
    resumed_config,
    resumes,
    trained_mode,
)
from dcrl.core.runs import RunFolderExistsError

WHOLE_RUN = (Mode.SERIAL, Mode.DISTRIBUTED)


def run_folder(path: Path, *files: str) -> Path:
    """A run folder holding a config.json and the (empty) files named, relative to it."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(RunConfig(env_id="FetchReach-v4").resolved().to_dict()))
    for name in files:
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_bytes(b"")
    return path


def listing(path: Path) -> list[str]:
    return sorted(str(entry.relative_to(path)) for entry in path.rglob("*"))


# --- a new run ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", list(Mode))
def test_a_new_run_in_an_empty_folder_starts_and_clears_nothing(tmp_path, mode):
    plan = plan_run(tmp_path, mode, Intent.NEW)
    assert plan == ResumePlan(tmp_path, mode, resumes=False, overwrites=False)
    plan.clear_replaced_run()
    assert listing(tmp_path) == []


@pytest.mark.parametrize("mode", [Mode.SERIAL, Mode.DISTRIBUTED, Mode.LEARNER])
@pytest.mark.parametrize("held", ["metrics.csv", "checkpoints/resume.pt", "checkpoints/curriculum-resume.pt"])
def test_a_new_run_in_a_folder_that_holds_one_is_refused_and_told_how_to_go_on(tmp_path, mode, held):
    run = run_folder(tmp_path / "run", held)
    with pytest.raises(RunFolderExistsError) as refused:
        plan_run(run, mode, Intent.NEW)
    assert str(refused.value) == (
        f"{run} already holds a run: continue it with --resume {run}, replace it with --overwrite, "
        "or choose another --run-dir"
    )


def test_the_curriculum_starts_anew_in_its_learners_folder_and_never_replaces_that_run(tmp_path):
    run = run_folder(tmp_path / "run", "metrics.csv", "checkpoints/learner-resume.pt")
    assert not plan_run(run, Mode.CURRICULUM, Intent.NEW).resumes
    with pytest.raises(ValueError, match="only the learner replaces"):
        plan_run(run, Mode.CURRICULUM, Intent.NEW, overwrite=True)


@pytest.mark.parametrize("mode", [Mode.SERIAL, Mode.DISTRIBUTED, Mode.LEARNER])
def test_overwrite_plans_a_new_run_that_clears_what_the_old_one_wrote_and_only_that(tmp_path, mode):
    run = run_folder(tmp_path / "run", "metrics.csv", "checkpoints/resume.pt", "logs/serial.log", "notes.txt")
    before = listing(run)
    plan = plan_run(run, mode, Intent.NEW, overwrite=True)
    assert plan.overwrites and not plan.resumes
    assert listing(run) == before  # the plan only reads
    plan.clear_replaced_run()
    assert listing(run) == ["notes.txt"]  # the user's own file stays


# --- a resume ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", WHOLE_RUN)
def test_a_whole_run_without_any_checkpoint_is_refused_with_the_way_out(tmp_path, mode):
    run = run_folder(tmp_path / "run", "metrics.csv", "checkpoints/curriculum-resume.pt")
    with pytest.raises(ConfigError) as refused:
        plan_run(run, mode, Intent.RESUME)
    assert str(refused.value) == (
        f"--resume: {run}/checkpoints holds no checkpoint to continue from (resume.pt of a serial run, "
        "learner-resume.pt of a distributed one; a run that ended before its first has none): start it again with "
        "--overwrite"
    )


@pytest.mark.parametrize(
    ("mode", "message"),
    [
        (Mode.LEARNER, "has no learner checkpoint ({checkpoints}/learner-resume.pt)"),
        (Mode.CURRICULUM, "has no curriculum checkpoint ({checkpoints}/curriculum-resume.pt)"),
    ],
)
def test_a_service_resumed_without_its_checkpoint_is_refused(tmp_path, mode, message):
    run = run_folder(tmp_path / "run", "metrics.csv")
    with pytest.raises(ConfigError) as refused:
        plan_run(run, mode, Intent.RESUME)
    assert str(refused.value) == f"--resume: {run} " + message.format(checkpoints=run / "checkpoints")


def test_a_serial_checkpoint_resumes_serially_and_refuses_a_distributed_resume(tmp_path):
    run = run_folder(tmp_path / "run", "metrics.csv", "checkpoints/resume.pt")
    assert trained_mode(run) is Mode.SERIAL
    plan = plan_run(run, Mode.SERIAL, Intent.RESUME, overwrite=True)
    assert plan == ResumePlan(run, Mode.SERIAL, resumes=True, overwrites=False)  # a resume never overwrites
    assert plan.checkpoint == run / "checkpoints" / "resume.pt"
    with pytest.raises(ConfigError) as refused:
        plan_run(run, Mode.DISTRIBUTED, Intent.RESUME)
    checkpoint = run / "checkpoints" / "learner-resume.pt"
    assert (
        str(refused.value) == f"--resume: {run} has no learner checkpoint ({checkpoint}); was it started with --serial?"
    )
    with pytest.raises(ConfigError, match="has no learner checkpoint"):
        plan_run(run, Mode.LEARNER, Intent.RESUME)


def test_a_learner_checkpoint_resumes_distributed_and_refuses_a_serial_resume(tmp_path):
    run = run_folder(tmp_path / "run", "metrics.csv", "checkpoints/learner-resume.pt")
    assert trained_mode(run) is Mode.DISTRIBUTED
    for mode in (Mode.DISTRIBUTED, Mode.LEARNER):
        plan = plan_run(run, mode, Intent.RESUME)
        assert plan.resumes and plan.checkpoint == run / "checkpoints" / "learner-resume.pt"
    with pytest.raises(ConfigError) as refused:
        plan_run(run, Mode.SERIAL, Intent.RESUME)
    checkpoint = run / "checkpoints" / "resume.pt"
    assert (
        str(refused.value)
        == f"--resume: {run} has no serial checkpoint ({checkpoint}); was it started without --serial?"
    )


def test_a_folder_with_both_checkpoints_counts_as_distributed(tmp_path):
    run = run_folder(tmp_path / "run", "checkpoints/resume.pt", "checkpoints/learner-resume.pt")
    assert trained_mode(run) is Mode.DISTRIBUTED
    assert plan_run(run, trained_mode(run), Intent.RESUME).checkpoint.name == "learner-resume.pt"


# --- --continue --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mode", "checkpoint"),
    [(Mode.LEARNER, "learner-resume.pt"), (Mode.CURRICULUM, "curriculum-resume.pt"), (Mode.SERIAL, "resume.pt")],
)
def test_continue_resumes_where_the_folder_holds_the_modes_checkpoint(tmp_path, mode, checkpoint):
    run = run_folder(tmp_path / "run", "metrics.csv", f"checkpoints/{checkpoint}")
    assert resumes(run, mode, Intent.CONTINUE)
    assert plan_run(run, mode, Intent.CONTINUE, overwrite=mode is not Mode.CURRICULUM) == ResumePlan(
        run, mode, resumes=True, overwrites=False
    )


def test_continue_without_the_checkpoint_is_a_new_run_with_a_new_runs_refusal(tmp_path):
    empty = tmp_path / "empty"
    assert not resumes(empty, Mode.LEARNER, Intent.CONTINUE)
    assert plan_run(empty, Mode.LEARNER, Intent.CONTINUE) == ResumePlan(empty, Mode.LEARNER, False, False)
    # The curriculum's checkpoint is not the learner's: a learner continued beside it starts, in a folder with no run.
    beside = run_folder(tmp_path / "beside", "checkpoints/curriculum-resume.pt")
    with pytest.raises(RunFolderExistsError):
        plan_run(beside, Mode.LEARNER, Intent.CONTINUE)
    assert plan_run(beside, Mode.LEARNER, Intent.CONTINUE, overwrite=True).overwrites
    # A curriculum restarted before its first checkpoint starts again from empty buffers in its learner's folder.
    learners = run_folder(tmp_path / "learners", "metrics.csv", "checkpoints/learner-resume.pt")
    assert not plan_run(learners, Mode.CURRICULUM, Intent.CONTINUE).resumes


def test_the_flags_ask_resume_first_then_continue_then_a_new_run():
    assert Intent.asked(resume=True, continue_run=True) is Intent.RESUME
    assert Intent.asked(resume=False, continue_run=True) is Intent.CONTINUE
    assert Intent.asked(resume=False) is Intent.NEW
    assert not resumes(Path("/nowhere"), Mode.LEARNER, Intent.NEW)
    assert resumes(Path("/nowhere"), Mode.LEARNER, Intent.RESUME)  # asked for: plan_run refuses it, not this


# --- what a resume may change ------------------------------------------------------------------------------------


def test_a_resume_takes_the_budget_the_device_and_the_precision_and_refuses_the_rest():
    refuse_resume_flags({"schedule.total_env_steps": "--steps", "device": "--device", "ddpg.precision": "--precision"})
    with pytest.raises(ConfigError) as refused:
        refuse_resume_flags({"seed": "--seed", "schedule.total_env_steps": "--steps"}, ["--config", "--overwrite"])
    assert str(refused.value) == (
        "--resume continues a run with its own config.json; it takes only --steps, --device and --precision, "
        "not ['--seed', '--config', '--overwrite']"
    )


def test_the_resumed_config_is_the_runs_own_with_what_a_resume_may_change(tmp_path):
    run = run_folder(tmp_path / "run")
    config = resumed_config(run, {"schedule": {"total_env_steps": 5000}})
    assert config.schedule.total_env_steps == 5000 and config.run_dir == run and config.env_id == "FetchReach-v4"
    assert checked_resume_config(config, run) == config
    with pytest.raises(ConfigError, match=r"not: seed \(0 there, 3 here\)$"):
        checked_resume_config(resumed_config(run, {"seed": 3}), run)
    with pytest.raises(ConfigError, match="no config.json"):
        resumed_config(tmp_path / "nothing", {})
