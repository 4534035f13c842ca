"""Presets, run folders that refuse to be overwritten, and runs that resume exactly where they stopped."""

from __future__ import annotations

import dataclasses
import json
import os
import types
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import dcrl.app.api
from dcrl.app.cli import app
from dcrl.app.cli.config_flags import build_config
from dcrl.app.serial import SerialTrainer
from dcrl.core.checkpoint import load_checkpoint, save_atomically
from dcrl.core.config import RunConfig, Strategy
from dcrl.core.device import Precision, resolve_precision
from dcrl.core.errors import ConfigError
from dcrl.core.presets import preset_names, preset_settings
from dcrl.core.runs import RunFolder, RunFolderExistsError, read_metrics, trained_serially

from .harness import wait_until

# Wall time and rates differ between any two runs; everything else in metrics.csv must match exactly.
TIMING_COLUMNS = {"wall_seconds", "episodes_per_second", "updates_per_second"}


def test_the_paper_preset_is_the_paper_regime_of_16_workers():
    config = RunConfig.from_preset("paper", {"env_id": "FetchPush-v4"})
    assert config.preset == "paper"
    assert config.ddpg.batch_size == 16 * 256 and config.curriculum.augmented_transitions == 16 * 128
    # 40 updates of 4,096 per cycle of 16 workers x 2 rollouts x 50 steps.
    assert config.schedule.samples_per_insert == pytest.approx(40 * 4096 / (16 * 2 * 50))
    assert config.schedule.eval_every_env_steps == 1600 * 50 and config.schedule.eval_episodes == 160
    assert config.alpha == 0.5
    assert RunConfig.from_preset("paper", {"env_id": "FetchSlide-v4"}).alpha == 0.2
    # Exploration goals set once per epoch of 1,600 episodes; 16 rings of 10^6 transitions, one per worker.
    assert config.curriculum.refit_every_episodes == 1600 == config.schedule.eval_every_env_steps // 50
    assert config.replay.capacity == 16 * 10**6
    assert config.mega.refit_every_episodes == RunConfig().mega.refit_every_episodes  # MEGA's is its own


def test_the_paper_preset_is_the_built_in_defaults():
    assert (
        RunConfig.from_preset("paper", {"env_id": "FetchSlide-v4"}).resolved()
        == RunConfig(env_id="FetchSlide-v4").resolved()
    )


def test_presets_layer_under_the_config_file_and_the_flags(tmp_path):
    file = tmp_path / "run.toml"
    file.write_text('preset = "paper"\n[ddpg]\nbatch_size = 1024\n')
    config = build_config(file, {"schedule": {"eval_episodes": 7}})
    assert config.preset == "paper" and config.ddpg.batch_size == 1024  # the file beats the preset
    assert config.schedule.eval_episodes == 7 and config.schedule.samples_per_insert == 102.4
    assert build_config(file, {}, preset="single-worker").preset == "single-worker"  # the flag beats the file
    assert build_config(None, {}).preset == "paper"  # dcrl train's default


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "FetchSlide-v4", "dcrl/FetchPushObstacle-v0"])
def test_the_fast_preset_is_the_paper_preset_with_the_target_networks_moved_after_every_update(env_id):
    fast = RunConfig.from_preset("fast", {"env_id": env_id})
    paper = RunConfig.from_preset("paper", {"env_id": env_id})
    assert fast.preset == "fast" and fast.ddpg.target_update_interval == 1 != paper.ddpg.target_update_interval
    paper_target = dataclasses.replace(fast.ddpg, target_update_interval=paper.ddpg.target_update_interval)
    as_paper = dataclasses.replace(fast, preset="paper", ddpg=paper_target)
    assert as_paper == paper  # everything else, the per-task alpha included, is the paper's


def test_a_preset_extends_another_and_a_bad_extension_is_refused(tmp_path, monkeypatch):
    (tmp_path / "base.toml").write_text('[default.ddpg]\nbatch_size = 64\n[tasks."FetchSlide-v4".ddpg]\ngamma = 0.9\n')
    (tmp_path / "child.toml").write_text(
        'extends = "base"\n[default.ddpg]\ngamma = 0.5\n[tasks."FetchSlide-v4".ddpg]\nbatch_size = 8\n'
    )
    (tmp_path / "loop.toml").write_text('extends = "loop2"\n')
    (tmp_path / "loop2.toml").write_text('extends = "loop"\n')
    (tmp_path / "typo.toml").write_text('extends = "bsae"\n')
    # The presets module reads its files through `resources`: a stand-in there, not in importlib for everyone.
    monkeypatch.setattr("dcrl.core.presets.resources", types.SimpleNamespace(files=lambda package: tmp_path))
    # The child's own defaults go on top of everything the base gives the task, the base's task table included.
    assert preset_settings("child", "FetchPush-v4") == {"ddpg": {"batch_size": 64, "gamma": 0.5}}
    # On FetchSlide the child's defaults beat the base's task table (gamma), and its own task table goes on top.
    assert preset_settings("child", "FetchSlide-v4") == {"ddpg": {"batch_size": 8, "gamma": 0.5}}
    assert preset_settings("base", "FetchSlide-v4") == {"ddpg": {"batch_size": 64, "gamma": 0.9}}
    with pytest.raises(ConfigError, match="extends itself .loop -> loop2 -> loop"):
        preset_settings("loop", "FetchPush-v4")
    with pytest.raises(ConfigError, match="preset typo: extends = 'bsae'; allowed: base, child"):
        preset_settings("typo", "FetchPush-v4")
    (tmp_path / "listed.toml").write_text('extends = ["base"]\n')
    with pytest.raises(ConfigError, match=r"preset listed: extends = \['base'\]; allowed: base, child"):
        preset_settings("listed", "FetchPush-v4")


def test_an_unknown_preset_is_refused_with_the_known_ones():
    with pytest.raises(ConfigError, match="allowed: fast, paper, single-worker"):
        preset_settings("papr", "FetchPush-v4")
    assert {"fast", "paper", "single-worker"} <= set(preset_names())
    result = CliRunner().invoke(app, ["train", "--preset", "nope", "--serial"])
    assert result.exit_code == 2 and "allowed: fast, paper, single-worker" in result.output


def tiny(path: Path, strategy: Strategy = Strategy.DCRL, steps: int = 1200) -> RunConfig:
    return RunConfig.from_preset(
        "single-worker",
        {
            "env_id": "FetchPush-v4",
            "seed": 3,
            "run_dir": str(path),
            "curriculum": {"strategy": strategy.value, "refit_every_episodes": 4},
            "ddpg": {"batch_size": 64, "hidden_size": 32},
            "replay": {"capacity": 5000},
            # A quarter of the preset's updates per env step: the resume is as exact, the test 2x quicker.
            "schedule": {
                "total_env_steps": steps,
                "eval_every_env_steps": 300,
                "eval_episodes": 2,
                "samples_per_insert": 25.6,
            },
            "torch_threads": 1,
        },
    ).resolved()


def train(config: RunConfig, stop_at: int | None = None) -> SerialTrainer:
    assert config.run_dir is not None
    trainer = SerialTrainer(config, RunFolder(config.run_dir, config, tensorboard=False))
    try:
        trainer.run(stop_early=(lambda: trainer.env_steps >= stop_at) if stop_at is not None else None)
    finally:
        trainer.close()
        trainer.run_folder.close()  # type: ignore[union-attr]
    return trainer


def resume(config: RunConfig) -> SerialTrainer:
    assert config.run_dir is not None
    trainer = SerialTrainer(config)
    try:
        trainer.resume(config.run_dir / "checkpoints" / "resume.pt")
        trainer.run_folder = RunFolder.resume(config.run_dir, config, trainer.env_steps, tensorboard=False)
        trainer.run()
    finally:
        trainer.close()
        if trainer.run_folder is not None:
            trainer.run_folder.close()
    return trainer


def without_timing(rows: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


@pytest.mark.parametrize("strategy", [Strategy.DCRL, Strategy.HER])
def test_a_serial_run_stopped_mid_epoch_and_resumed_has_the_metrics_of_an_uninterrupted_one(tmp_path, strategy):
    torch.set_num_threads(1)
    whole = train(tiny(tmp_path / "whole", strategy))
    cut = tiny(tmp_path / "cut", strategy)
    stopped = train(cut, stop_at=500)  # mid-epoch: the open epoch's tally goes into the checkpoint
    assert stopped.env_steps == 500 and [r["env_steps"] for r in read_metrics(cut.run_dir)] == [300]
    resumed = resume(cut)
    rows = read_metrics(cut.run_dir)
    assert [r["env_steps"] for r in rows] == [300, 600, 900, 1200]
    assert without_timing(rows) == without_timing(read_metrics(whole.run_folder.path))  # type: ignore[union-attr]
    assert resumed.learner.updates == whole.learner.updates
    for name, tensor in whole.learner.ddpg.actor.state_dict().items():
        torch.testing.assert_close(resumed.learner.ddpg.actor.state_dict()[name], tensor, rtol=0, atol=0)
    assert resumed.snapshot.version == whole.snapshot.version  # policy versions continue


def test_resume_drops_metrics_rows_written_after_the_checkpoint(tmp_path):
    config = tiny(tmp_path / "run", steps=600)
    train(config)
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "resume.pt")
    # A crash between an epoch's row and its checkpoint: the row of a later epoch is on disk, its checkpoint not.
    with (tmp_path / "run" / "metrics.csv").open("a") as handle:
        handle.write(",".join(["900"] + ["0"] * (len(read_metrics(config.run_dir)[0]) - 1)) + "\n")
    folder = RunFolder.resume(config.run_dir, config, int(state["env_steps"]), tensorboard=False)
    folder.close()
    assert [r["env_steps"] for r in read_metrics(config.run_dir)] == [300, 600]


def test_a_new_run_refuses_a_folder_that_holds_one_and_names_resume_and_overwrite(tmp_path):
    config = tiny(tmp_path / "run", steps=300)
    train(config)
    with pytest.raises(RunFolderExistsError, match="--resume .*--overwrite"):
        RunFolder(config.run_dir, config, tensorboard=False)  # type: ignore[arg-type]
    RunFolder(config.run_dir, config, tensorboard=False, overwrite=True).close()  # type: ignore[arg-type]
    assert read_metrics(config.run_dir) == [] and not (config.run_dir / "checkpoints" / "resume.pt").exists()


def test_an_interrupted_checkpoint_write_leaves_the_previous_one_whole(tmp_path, monkeypatch):
    path = tmp_path / "state.pt"
    save_atomically({"step": torch.tensor(1)}, path)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        save_atomically({"step": torch.tensor(2)}, path)
    assert int(load_checkpoint(path)["step"]) == 1


def test_a_checkpoint_holding_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"payload": Path("x")}, path)  # any object beyond tensors and plain values
    with pytest.raises(Exception, match="(?i)weights_only|unsupported|global"):
        load_checkpoint(path)


def test_dcrl_train_resume_continues_the_run_and_refuses_other_settings(tmp_path):
    run = tmp_path / "run"
    common = ["--env", "FetchReach-v4", "--eval-episodes", "2", "--eval-every", "300", "--run-dir", str(run)]
    runner = CliRunner()
    first = runner.invoke(
        app, ["train", "--serial", "--preset", "single-worker", "--steps", "300", "--precision", "fp32", *common]
    )
    assert first.exit_code == 0, first.output
    again = runner.invoke(app, ["train", "--serial", "--preset", "single-worker", "--steps", "300", *common])
    assert again.exit_code == 2 and "--resume" in again.output and "--overwrite" in again.output
    mixed = runner.invoke(app, ["train", "--serial", "--resume", str(run), "--seed", "4"])
    assert mixed.exit_code == 2 and "only --steps" in mixed.output
    assert json.loads((run / "config.json").read_text())["ddpg"]["precision"] == "fp32"
    # No --serial: a resume continues the run the way it was trained (its folder holds the serial checkpoint); its
    # precision may change (checkpoints are fp32), and config.json says which one trained from then on.
    resumed = runner.invoke(app, ["train", "--resume", str(run), "--steps", "600", "--precision", "auto"])
    assert resumed.exit_code == 0, resumed.output
    assert "resuming at 300 env steps" in resumed.output
    assert [r["env_steps"] for r in read_metrics(run)] == [300, 600]
    saved = json.loads((run / "config.json").read_text())
    assert saved["schedule"]["total_env_steps"] == 600
    assert saved["ddpg"]["precision"] == resolve_precision(Precision.AUTO, "cpu").value
    not_serial = runner.invoke(app, ["train", "--resume", str(tmp_path / "nothing")])
    assert not_serial.exit_code == 2 and "no config.json" in not_serial.output


def stopped_run_folder(path: Path, checkpoints: tuple[str, ...]) -> Path:
    """A run folder as a stopped run leaves it: its config.json and the (here empty) checkpoint files named."""
    (path / "checkpoints").mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(RunConfig(env_id="FetchReach-v4").resolved().to_dict()))
    for name in checkpoints:
        (path / "checkpoints" / name).write_bytes(b"")
    return path


@pytest.mark.parametrize(
    ("checkpoints", "serially"),
    [
        ((), False),
        (("resume.pt",), True),
        (("learner-resume.pt", "curriculum-resume.pt"), False),
        (("resume.pt", "learner-resume.pt"), False),
    ],
)
def test_dcrl_train_resume_without_serial_continues_the_run_in_the_mode_of_its_checkpoint(
    tmp_path, monkeypatch, checkpoints, serially
):
    run = stopped_run_folder(tmp_path / "run", checkpoints)
    assert trained_serially(run) is serially
    modes = []

    def recorded(config, serial, **kwargs):
        modes.append(serial)
        return dcrl.app.api.TrainResult(run, (), stopped=False)

    monkeypatch.setattr(dcrl.app.api, "train", recorded)
    inferred = CliRunner().invoke(app, ["train", "--resume", str(run)])
    explicit = CliRunner().invoke(app, ["train", "--serial", "--resume", str(run)])
    if checkpoints:
        assert inferred.exit_code == explicit.exit_code == 0, (inferred.output, explicit.output)
        assert modes == [serially, True]  # --serial given is taken as given
    else:  # neither mode's checkpoint: refused before either mode is asked, and told how to start again
        for result in (inferred, explicit):
            assert result.exit_code == 2 and "holds no checkpoint to continue from" in result.output, result.output
            assert "--overwrite" in result.output
        assert modes == []


def test_dcrl_train_serial_resume_of_a_distributed_run_is_refused_before_anything_trains(tmp_path):
    run = stopped_run_folder(tmp_path / "run", ("learner-resume.pt", "curriculum-resume.pt"))
    result = CliRunner().invoke(app, ["train", "--serial", "--resume", str(run)])
    assert result.exit_code == 2 and "has no serial checkpoint" in result.output, result.output
    assert "without --serial" in result.output
    left = sorted(path.name for path in (run / "checkpoints").iterdir())
    assert left == ["curriculum-resume.pt", "learner-resume.pt"]


def test_sigterm_stops_a_serial_run_after_its_round_with_a_checkpoint_that_resumes(processes, tmp_path):
    import signal
    import sys

    run, log = tmp_path / "run", tmp_path / "train.log"
    process = processes.start(
        [sys.executable, "-m", "dcrl", "train", "--serial", "--preset", "single-worker", "--env", "FetchReach-v4"]
        + ["--steps", "1000000", "--eval-every", "200", "--eval-episodes", "1", "--run-dir", str(run)],
        log=log,
    )

    def checkpointed() -> bool:  # the first epoch is done and checkpointed
        assert process.poll() is None, log.read_text()
        return (run / "checkpoints" / "resume.pt").is_file()

    wait_until("the first checkpoint", checkpointed, 300, log.read_text)
    process.send_signal(signal.SIGTERM)
    process.wait(timeout=180)
    output = log.read_text()
    assert process.returncode == 130, output  # stopped, not finished: a queue tells the two apart by it
    assert "SIGTERM" in output and f"dcrl train --serial --resume {run}" in output
    state = load_checkpoint(run / "checkpoints" / "resume.pt")
    rows = read_metrics(run)
    assert state["env_steps"] >= rows[-1]["env_steps"] >= 200  # saved at the round it stopped after
    assert state["env_steps"] < 1_000_000
    target = int(state["env_steps"]) + 200
    resumed = CliRunner().invoke(app, ["train", "--serial", "--resume", str(run), "--steps", str(target)])
    assert resumed.exit_code == 0, resumed.output
    assert read_metrics(run)[-1]["env_steps"] == target and read_metrics(run)[: len(rows)] == rows


def test_a_run_extended_past_its_budget_goes_back_onto_the_epoch_grid(tmp_path):
    from dcrl.core.metrics import next_evaluation

    assert [next_evaluation(at, 300, 1000) for at in (-1, 0, 300, 900)] == [300, 300, 600, 1000]
    assert next_evaluation(1000, 300, 1500) == 1200  # after an off-grid evaluation at the old budget
    config = tiny(tmp_path / "run", steps=1000)
    train(config)
    assert [r["env_steps"] for r in read_metrics(config.run_dir)] == [300, 600, 900, 1000]
    longer = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, total_env_steps=1500))
    resume(longer)
    assert [r["env_steps"] for r in read_metrics(config.run_dir)] == [300, 600, 900, 1000, 1200, 1500]


def test_a_metrics_row_cut_by_a_crash_mid_write_is_no_epoch_and_goes_on_resume(tmp_path):
    from dcrl.core.metrics import METRIC_COLUMNS, EpochMetrics

    config = RunConfig(env_id="FetchReach-v4", run_dir=str(tmp_path))
    folder = RunFolder(tmp_path, config, tensorboard=False)
    for env_steps in (100, 200):
        row = {**dict.fromkeys(METRIC_COLUMNS, 0.0), "env_steps": env_steps, "test_success": env_steps / 1000}
        folder.log_epoch(EpochMetrics.from_row(row))
    folder.close()
    with (tmp_path / "metrics.csv").open("a") as handle:
        handle.write("300,0.3")  # the crash: a row of two cells, no newline
    assert [row["env_steps"] for row in read_metrics(tmp_path)] == [100, 200]
    folder = RunFolder.resume(tmp_path, config, env_steps=300, tensorboard=False)
    folder.close()
    assert [row["env_steps"] for row in read_metrics(tmp_path)] == [100, 200]
    assert read_metrics(tmp_path / "nowhere") == []


def test_a_run_folder_has_one_writer_and_the_lock_goes_with_its_process(processes, tmp_path):
    """Two `dcrl train` of one folder (a resume started twice) would interleave checkpoints and metrics: the second
    is refused naming the first's pid, and a killed holder leaves nothing behind that refuses the next."""
    import signal
    import sys

    from dcrl.core.runs import RUN_LOCK, RunFolderBusyError, holding_run_folder, lock_holder

    run = tmp_path / "run"
    with holding_run_folder(run):
        assert lock_holder(run / RUN_LOCK)["pid"] == os.getpid()
        busy = rf"being written by another run \(pid {os.getpid()} on "
        with pytest.raises(RunFolderBusyError, match=busy), holding_run_folder(run):
            pass
    assert lock_holder(run / RUN_LOCK) is None
    with holding_run_folder(run):  # free again once the block is left
        pass
    assert not run.exists()  # a folder the lock created and nothing else wrote into (a failed start) is gone again

    holder = processes.start(
        [sys.executable, "-c", "import sys, time; from pathlib import Path\n"
         "from dcrl.core.runs import holding_run_folder\n"
         f"with holding_run_folder(Path({str(run)!r})):\n    print('held', flush=True); time.sleep(600)"],
        log=tmp_path / "holder.log",
    )  # fmt: skip
    wait_until("the other process to hold the folder", lambda: lock_holder(run / RUN_LOCK) is not None, 120)
    assert lock_holder(run / RUN_LOCK)["pid"] == holder.pid
    refused = CliRunner().invoke(app, ["train", "--serial", "--env", "FetchReach-v4", "--steps", "100",
                                       "--run-dir", str(run)])  # fmt: skip
    assert refused.exit_code == 2 and f"pid {holder.pid}" in refused.output, refused.output
    assert not (run / "metrics.csv").exists()  # refused before it wrote anything
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=60)
    assert lock_holder(run / RUN_LOCK) is None  # the kernel let go with the process
    with holding_run_folder(run):
        pass


def test_one_learner_and_one_curriculum_per_folder_however_they_were_started(tmp_path):
    """A learner or curriculum started by hand (or a second compose project) on a folder whose own service lives
    would interleave its checkpoints with the living one's: it is refused before it writes, naming the holder; the
    learner and the curriculum of one run share the folder, and `dcrl train`'s run lock sits beside them."""
    from dcrl.core.runs import SERVICE_LOCKS, RunFolderBusyError, holding_run_folder, lock_holder

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(RunConfig(env_id="FetchReach-v4").to_dict()))
    with holding_run_folder(run, "learner"), holding_run_folder(run, "curriculum"), holding_run_folder(run):
        assert lock_holder(run / SERVICE_LOCKS["learner"])["pid"] == os.getpid()
        for service in ("learner", "curriculum"):
            busy = rf"another {service} \(pid {os.getpid()} on "
            with pytest.raises(RunFolderBusyError, match=busy), holding_run_folder(run, service):
                pass
        learner = CliRunner().invoke(app, ["learner", "--resume", "--run-dir", str(run)])
        assert learner.exit_code == 2 and f"another learner (pid {os.getpid()}" in learner.output, learner.output
        assert not (run / "metrics.csv").exists() and not (run / "checkpoints").exists()  # refused before writing
        curriculum = CliRunner().invoke(app, ["curriculum", "--resume", "--run-dir", str(run)])
        assert curriculum.exit_code == 2 and "another curriculum (pid" in curriculum.output, curriculum.output
    assert all(lock_holder(run / name) is None for name in SERVICE_LOCKS.values())
    with pytest.raises(ValueError, match="allowed: learner, curriculum"), holding_run_folder(run, "actor"):  # type: ignore[arg-type]
        pass


@pytest.mark.process
def test_the_services_of_a_distributed_run_hold_its_folder_while_they_live(tmp_path):
    """The launcher passes the folder's lock to the services it starts: a learner still writing its checkpoint after
    its launcher died (SIGKILL) keeps the folder held, and the kernel frees it with the last of them."""
    import sys

    from dcrl.core.runs import RUN_LOCK, RunFolderBusyError, holding_run_folder, lock_holder
    from dcrl.services.supervisor import command_starter

    run = tmp_path / "run"
    with holding_run_folder(run) as folder_lock:
        (run / "config.json").write_text("{}")  # the run started: the folder is no longer removed on the way out
        start = command_starter(
            lambda restarts: [sys.executable, "-c", "import time; time.sleep(600)"], dict(os.environ),
            pass_fds=(folder_lock,),
        )  # fmt: skip
        service = start(0)
    try:
        assert lock_holder(run / RUN_LOCK) is not None  # the launcher let go; its service has not
        with pytest.raises(RunFolderBusyError), holding_run_folder(run):
            pass
    finally:
        service.kill()
        service.wait(timeout=60)
    assert lock_holder(run / RUN_LOCK) is None
