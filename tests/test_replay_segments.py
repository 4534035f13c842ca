"""Resume checkpoints that write the replay incrementally, as segment files, and lose at most
`schedule.resume_every_env_steps` to a crash."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

import dcrl.services.learner.loop as loop_module
from dcrl.app.serial import SerialTrainer
from dcrl.core.checkpoint import load_checkpoint, save_atomically
from dcrl.core.config import RunConfig
from dcrl.core.runs import RunFolder

from .harness import reproducible_reach

ARRAYS = ("observation", "achieved_goal", "action", "goal")


def tiny(path: Path, capacity_episodes: int = 100, resume_every: int = 15_000) -> RunConfig:
    """FetchReach (50-step episodes), one actor: each round inserts one episode of 50 env steps."""
    return reproducible_reach(
        path,
        seed=1,
        curriculum={"strategy": "her"},
        actor={"n_actors": 1},
        ddpg={"batch_size": 32, "hidden_size": 16},
        replay={"capacity": 50 * capacity_episodes},
        schedule={
            "total_env_steps": 5000,
            "eval_every_env_steps": 5000,
            "eval_episodes": 1,
            "samples_per_insert": 3.2,
            "min_replay_transitions": 50,
            "resume_every_env_steps": resume_every,
        },
    ).resolved()


@contextlib.contextmanager
def started(config: RunConfig) -> Iterator[SerialTrainer]:
    """A new run's trainer, with its run folder; closed, both, when the block ends."""
    assert config.run_dir is not None
    with closing(SerialTrainer(config, RunFolder(config.run_dir, config, tensorboard=False))) as trainer:
        yield trainer


@contextlib.contextmanager
def resumed(config: RunConfig) -> Iterator[SerialTrainer]:
    """The trainer resumed from the run's resume checkpoint, without a run folder (unless the block gives it one)."""
    assert config.run_dir is not None
    with closing(SerialTrainer(config)) as trainer:
        trainer.resume(config.run_dir / "checkpoints" / "resume.pt")
        yield trainer


@contextlib.contextmanager
def closing(trainer: SerialTrainer) -> Iterator[SerialTrainer]:
    try:
        yield trainer
    finally:
        trainer.close()
        if trainer.run_folder is not None:
            trainer.run_folder.close()


def rounds(trainer: SerialTrainer, n: int) -> None:
    for _ in range(n):
        assert trainer.step() is None  # no epoch closes in these tests' few rounds


def segment_files(config: RunConfig) -> list[str]:
    assert config.run_dir is not None
    folder = config.run_dir / "checkpoints" / "resume-replay"
    return sorted(path.name for path in folder.iterdir()) if folder.is_dir() else []


def stored(trainer: SerialTrainer) -> dict[str, np.ndarray]:
    """The ring's rows that hold episodes, by slot, and its position."""
    buffer = trainer.learner.buffer
    rows = {name: getattr(buffer, name)[: buffer.episodes_stored].copy() for name in ARRAYS}
    return {**rows, "inserted": np.array(buffer.episodes_inserted)}


def assert_same_replay(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


class CheckpointCrashError(OSError):
    pass


def crash_on_checkpoint_write(monkeypatch: pytest.MonkeyPatch) -> None:
    """The next write of resume.pt fails (the process dies there); segment writes still go through."""

    def save(state: dict, path: Path) -> None:
        if path.name == "resume.pt":
            raise CheckpointCrashError(f"crash before {path} was written")
        save_atomically(state, path)

    monkeypatch.setattr(loop_module, "save_atomically", save)


def killed_mid_write(*args: object, **kwargs: object) -> None:
    raise OSError("killed")


def test_a_resume_checkpoint_writes_only_the_episodes_inserted_since_the_last_one(tmp_path):
    config = tiny(tmp_path / "run")
    with started(config) as trainer:
        rounds(trainer, 3)
        trainer.save_resume_checkpoint()
        assert segment_files(config) == ["000000000000-000000000003.pt"]
        folder = tmp_path / "run" / "checkpoints" / "resume-replay"
        first_bytes = (folder / "000000000000-000000000003.pt").read_bytes()
        rounds(trainer, 2)
        trainer.save_resume_checkpoint()
        assert segment_files(config) == ["000000000000-000000000003.pt", "000000000003-000000000005.pt"]
        assert (folder / "000000000000-000000000003.pt").read_bytes() == first_bytes  # not written again
        new = load_checkpoint(folder / "000000000003-000000000005.pt")
        assert (int(new["first"]), int(new["end"])) == (3, 5)
        assert {name: new[name].shape[0] for name in ARRAYS} == dict.fromkeys(ARRAYS, 2)  # the two new episodes
        np.testing.assert_array_equal(new["observation"].numpy(), trainer.learner.buffer.observation[3:5])
        state = load_checkpoint(tmp_path / "run" / "checkpoints" / "resume.pt")
        assert state["learner"]["replay"] is None  # the replay is in the segments only
        assert state["replay_segments"]["segments"] == [[0, 3], [3, 5]]
        assert state["replay_segments"]["episodes_inserted"] == 5
        expected = stored(trainer)
    with resumed(config) as again:
        assert again.env_steps == 250
        assert_same_replay(stored(again), expected)


def test_a_crash_between_the_segment_and_the_checkpoint_resumes_from_the_previous_checkpoint(tmp_path, monkeypatch):
    config = tiny(tmp_path / "run")
    with started(config) as trainer:
        rounds(trainer, 2)
        trainer.save_resume_checkpoint()
        at_checkpoint = stored(trainer)
        rounds(trainer, 2)
        with monkeypatch.context() as patch:
            crash_on_checkpoint_write(patch)
            with pytest.raises(CheckpointCrashError):
                trainer.save_resume_checkpoint()
        # The segment of the checkpoint that never was is on disk; the previous checkpoint and its segment too.
        assert segment_files(config) == ["000000000000-000000000002.pt", "000000000002-000000000004.pt"]
        # A crash mid-write of the next segment leaves a cut temporary file. (A write that fails with an error
        # removes its own, tests/test_files.py; a killed process removes nothing, hence the unlink that does not.)
        rounds(trainer, 1)
        with monkeypatch.context() as patch:
            patch.setattr(torch, "save", killed_mid_write)
            patch.setattr(Path, "unlink", lambda path, missing_ok=False: None)
            with pytest.raises(OSError, match="killed"):
                trainer.save_resume_checkpoint()
        assert "000000000002-000000000005.pt.tmp" in segment_files(config)
    with resumed(config) as again:
        assert again.env_steps == 100
        assert_same_replay(stored(again), at_checkpoint)
        assert config.run_dir is not None
        again.run_folder = RunFolder.resume(config.run_dir, config, again.env_steps, tensorboard=False)
        rounds(again, 1)
        again.save_resume_checkpoint()
        # What the crashes left is gone once a checkpoint that does not list it is on disk.
        assert segment_files(config) == ["000000000000-000000000002.pt", "000000000002-000000000003.pt"]


def test_segments_the_ring_overwrote_go_only_after_a_newer_checkpoint_is_on_disk(tmp_path, monkeypatch):
    config = tiny(tmp_path / "run", capacity_episodes=3)
    with started(config) as trainer:
        for _ in range(3):  # one segment of one episode per checkpoint, the ring full after the third
            rounds(trainer, 1)
            trainer.save_resume_checkpoint()
        assert segment_files(config) == ["000000000000-000000000001.pt", "000000000001-000000000002.pt",
                                         "000000000002-000000000003.pt"]  # fmt: skip
        at_checkpoint = stored(trainer)
        rounds(trainer, 2)  # episodes 3 and 4 overwrite 0 and 1
        with monkeypatch.context() as patch:
            crash_on_checkpoint_write(patch)
            with pytest.raises(CheckpointCrashError):
                trainer.save_resume_checkpoint()
        # The checkpoint on disk still lists the overwritten segments: they stay.
        assert "000000000000-000000000001.pt" in segment_files(config)
        assert "000000000001-000000000002.pt" in segment_files(config)
        trainer.save_resume_checkpoint()
        assert segment_files(config) == ["000000000002-000000000003.pt", "000000000003-000000000005.pt"]
        state = load_checkpoint(tmp_path / "run" / "checkpoints" / "resume.pt")
        assert state["replay_segments"]["segments"] == [[2, 3], [3, 5]]
        # Episodes 5 and 6 overwrite 2 and 3 (slots 2 and 0: the new segment wraps around the ring): segment 2-3
        # is no longer needed, 3-5 only its episode 4.
        rounds(trainer, 2)
        trainer.save_resume_checkpoint()
        assert segment_files(config) == ["000000000003-000000000005.pt", "000000000005-000000000007.pt"]
        expected = stored(trainer)
    assert not np.array_equal(expected["observation"], at_checkpoint["observation"])
    with resumed(config) as again:
        assert again.learner.buffer.episodes_inserted == 7
        assert_same_replay(stored(again), expected)  # the ring, slot by slot, from a segment read in part


def test_a_resume_checkpoint_is_written_every_resume_every_env_steps_between_the_epochs(tmp_path):
    config = tiny(tmp_path / "run", resume_every=100)  # epochs of 5,000 env steps, resume checkpoints every 100
    checkpoint = tmp_path / "run" / "checkpoints" / "resume.pt"
    with started(config) as trainer:
        rounds(trainer, 1)
        assert not checkpoint.exists()
        rounds(trainer, 1)
        assert int(load_checkpoint(checkpoint)["env_steps"]) == 100
        rounds(trainer, 1)
        assert int(load_checkpoint(checkpoint)["env_steps"]) == 100
        rounds(trainer, 1)
        assert int(load_checkpoint(checkpoint)["env_steps"]) == 200
        assert trainer.loop.last_eval_steps == -1  # no epoch closed: these are the periodic ones
        assert segment_files(config) == ["000000000000-000000000002.pt", "000000000002-000000000004.pt"]
