"""`dcrl play`: a run's policy loaded from its run folder and played deterministically, and recorded into an mp4
(`--video`); `dcrl --version`."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import dcrl
import dcrl.app.play
from dcrl.app.cli import app
from dcrl.app.play import (
    GL_BACKENDS,
    PlayError,
    RecordedVideo,
    Video,
    choose_gl_backend,
    gl_backend_works,
    load_policy,
    newest_checkpoint,
    play,
)
from dcrl.core.agent.policy import Policy
from dcrl.core.checkpoint import load_checkpoint, save_atomically, snapshot_from_state
from dcrl.core.config import RunConfig
from dcrl.core.data import Episode
from dcrl.core.envs import make_env
from dcrl.core.runs import load_run_config, read_metrics
from dcrl.services.learner.loop import TrainingLoop

from .harness import ProcessOwner

RATE = re.compile(r"^success rate ([\d.]+) \((\d+)/(\d+)\) on FetchReach-v4$", re.MULTILINE)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny serial FetchReach run, evaluated once, at its end (1,000 env steps: a test success of neither 0 nor 1
    on this machine, so reproducing it is not a coincidence of an untrained policy)."""
    path = tmp_path_factory.mktemp("play") / "run"
    result = CliRunner().invoke(
        app,
        ["train", "--serial", "--preset", "single-worker", "--env", "FetchReach-v4", "--steps", "1000",
         "--eval-every", "1000", "--eval-episodes", "10", "--torch-threads", "1", "--run-dir", str(path)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return path


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


def test_play_prints_one_line_per_episode_and_the_success_rate(run: Path) -> None:
    result = CliRunner().invoke(app, ["play", str(run), "--episodes", "3"])
    assert result.exit_code == 0, result.output
    episodes = [line for line in lines(result.output) if line.startswith("episode ")]
    assert [line.split(":")[0] for line in episodes] == ["episode 1/3", "episode 2/3", "episode 3/3"]
    assert all((" success " in line) != (" failure " in line) for line in episodes)
    rate = RATE.search(result.output)
    assert rate is not None, result.output
    successes = sum(" success " in line for line in episodes)
    assert (int(rate.group(2)), int(rate.group(3))) == (successes, 3)
    assert float(rate.group(1)) == pytest.approx(successes / 3, abs=0.005)
    assert f"{run / 'checkpoints' / 'resume.pt'}" in result.output  # the newest checkpoint, named


def test_play_with_the_runs_seed_and_final_checkpoint_reproduces_its_evaluation(run: Path) -> None:
    """The run was evaluated once, at its end: with its own seed and its eval_episodes (the default), play meets the
    same task goals with the same policy, so its success rate is the test success metrics.csv recorded.

    Only a run's first evaluation can be replayed this way: the evaluation env is seeded once and each later
    evaluation continues its stream where the one before left it.
    """
    result = CliRunner().invoke(app, ["play", str(run)])
    assert result.exit_code == 0, result.output
    rate = RATE.search(result.output)
    assert rate is not None, result.output
    (row,) = read_metrics(run)
    assert int(rate.group(3)) == load_run_config(run).schedule.eval_episodes == 10
    assert int(rate.group(2)) / 10 == row["test_success"]


def test_load_policy_rebuilds_the_policy_the_run_acted_and_was_evaluated_with(run: Path) -> None:
    """Against what the serial trainer kept itself: the snapshot its actors and its evaluation ran, in resume.pt."""
    config, policy = load_policy(run)
    state = load_checkpoint(run / "checkpoints" / "resume.pt")
    kept = Policy.from_snapshot(snapshot_from_state(state["snapshot"]), config.task, config.ddpg)
    rng = np.random.default_rng(0)
    for _ in range(20):
        observation = rng.normal(size=config.task.observation_dim).astype(np.float32)
        goal = rng.normal(1.0, 0.2, size=config.task.goal_dim).astype(np.float32)
        np.testing.assert_array_equal(policy.act(observation, goal), kept.act(observation, goal))
    # And the run's own evaluation code on a fresh evaluation env, seeded as the run's was, gives play's result.
    loop = TrainingLoop(config, None)
    try:
        evaluated = loop.test(policy)
    finally:
        loop.close()
    assert np.mean(play(config, policy, config.schedule.eval_episodes, config.seed)) == evaluated


def played_goals(run: Path, seed: int) -> tuple[list[bool], list[np.ndarray]]:
    config, policy = load_policy(run)
    goals: list[np.ndarray] = []
    successes = play(config, policy, 3, seed, on_episode=lambda index, episode: goals.append(episode.goal))
    return successes, goals


def test_one_seed_plays_the_same_episodes_and_another_seed_other_goals(run: Path) -> None:
    successes, goals = played_goals(run, 7)
    again, goals_again = played_goals(run, 7)
    _, other_goals = played_goals(run, 8)
    assert successes == again
    np.testing.assert_array_equal(np.stack(goals), np.stack(goals_again))
    assert not np.array_equal(np.stack(goals), np.stack(other_goals))
    assert len({tuple(goal) for goal in goals}) == 3  # each episode draws its own goal


class StandStill:
    """A scripted policy that never moves the gripper."""

    version = 0

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.zeros(4, dtype=np.float32)


def test_a_given_goal_is_pursued_and_judged_instead_of_the_tasks(run: Path) -> None:
    config = load_run_config(run)
    env = make_env("FetchReach-v4")
    start = env.reset(seed=0)[0]["achieved_goal"].copy()  # the gripper starts at the same place every episode
    env.close()
    episodes: list[Episode] = []
    at_start = play(config, StandStill(), 2, 0, goal=start, on_episode=lambda i, e: episodes.append(e))
    away = play(config, StandStill(), 2, 0, goal=start + [0.3, 0.0, 0.0])
    assert at_start == [True, True] and away == [False, False]
    for episode in episodes:
        np.testing.assert_allclose(episode.goal, start, atol=1e-6)
        np.testing.assert_allclose(episode.desired_goal, start, atol=1e-6)
    with pytest.raises(ValueError, match="3 finite numbers"):
        play(config, StandStill(), 1, 0, goal=[1.0, 2.0])


def test_play_takes_a_goal_and_a_checkpoint_on_the_command_line(run: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["play", str(run), "--episodes", "2", "--goal", "1.3", "0.75", "0.55", "--seed", "3",
         "--checkpoint", str(run / "checkpoints" / "resume.pt")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    episodes = [line for line in lines(result.output) if line.startswith("episode ")]
    assert len(episodes) == 2 and all("goal 1.300 0.750 0.550" in line for line in episodes)
    assert "seed 3" in result.output


def test_the_newest_checkpoint_is_the_one_furthest_into_training(tmp_path: Path) -> None:
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    save_atomically({"env_steps": 1000}, folder / "resume.pt")
    torch.save({}, folder / "step_000000500.pt")
    assert newest_checkpoint(tmp_path) == folder / "resume.pt"
    torch.save({}, folder / "step_000001000.pt")  # the same env steps: the resume checkpoint, written after
    assert newest_checkpoint(tmp_path) == folder / "resume.pt"
    torch.save({}, folder / "step_000002000.pt")  # a run killed mid-epoch after a step checkpoint
    assert newest_checkpoint(tmp_path) == folder / "step_000002000.pt"


def one_error_line(arguments: list[str]) -> str:
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 2, result.output
    assert len(lines(result.output)) == 1 and "Traceback" not in result.output, result.output
    return result.output


def test_user_errors_give_exit_code_2_and_one_line(run: Path, tmp_path: Path) -> None:
    assert "no run folder at" in one_error_line(["play", str(tmp_path / "missing")])
    assert "no config.json" in one_error_line(["play", str(tmp_path)])
    fresh = tmp_path / "fresh"  # a run that has not finished its first epoch
    (fresh / "checkpoints").mkdir(parents=True)
    (fresh / "config.json").write_text((run / "config.json").read_text())
    assert "no policy checkpoint yet" in one_error_line(["play", str(fresh)])
    assert "no checkpoint at" in one_error_line(["play", str(run), "--checkpoint", str(tmp_path / "nope.pt")])
    not_torch = ["play", str(run), "--checkpoint", str(run / "metrics.csv")]
    assert "not a file torch.save wrote" in one_error_line(not_torch)
    curriculum = tmp_path / "curriculum-resume.pt"
    save_atomically({"format": 1, "strategy": {}}, curriculum)
    assert "holds no policy" in one_error_line(["play", str(run), "--checkpoint", str(curriculum)])
    state = load_checkpoint(run / "checkpoints" / "resume.pt")
    state["learner"]["config"]["env_id"] = "FetchPush-v4"
    other_task = tmp_path / "push.pt"
    save_atomically(state, other_task)
    assert "is a checkpoint of FetchPush-v4" in one_error_line(["play", str(run), "--checkpoint", str(other_task)])
    with pytest.raises(PlayError):
        load_policy(fresh)


def test_version_prints_the_package_version() -> None:
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"dcrl {dcrl.__version__}"


def test_load_policy_is_exported_lazily(processes: ProcessOwner) -> None:
    script = (
        "import sys\n"
        "import dcrl\n"
        "light = not any(name in sys.modules for name in ('torch', 'gymnasium', 'mujoco'))\n"
        "import dcrl.app.play\n"
        "import dcrl.app.cli\n"
        "no_simulator = not any(name in sys.modules for name in ('mujoco', 'gymnasium_robotics', 'OpenGL'))\n"
        "print(light, dcrl.load_policy is dcrl.app.play.load_policy, no_simulator)\n"
    )
    result = processes.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    # No simulator either: play_command chooses MUJOCO_GL after importing dcrl.app.play, before mujoco reads it.
    assert result.stdout.split() == ["True", "True", "True"]


# --- The OpenGL backend --------------------------------------------------------------------------------------------


class Probe:
    """A stand-in for `gl_backend_works`: the backends that work, and the order they were tried in."""

    def __init__(self, *working: str) -> None:
        self.working = set(working)
        self.tried: list[str] = []

    def __call__(self, backend: str) -> bool:
        self.tried.append(backend)
        return backend in self.working


def test_without_mujoco_gl_egl_is_chosen_if_it_works_else_osmesa() -> None:
    both = Probe("egl", "osmesa")
    assert choose_gl_backend({}, both, "linux") == "egl" and both.tried == ["egl"]  # OSMesa not even tried
    software = Probe("osmesa")
    assert choose_gl_backend({"MUJOCO_GL": ""}, software, "linux") == "osmesa" and software.tried == ["egl", "osmesa"]
    assert choose_gl_backend({}, Probe(), "darwin") == "glfw"  # no EGL nor OSMesa off Linux: the window system's


def test_the_users_mujoco_gl_is_kept_when_it_works() -> None:
    probe = Probe("egl", "osmesa")
    assert choose_gl_backend({"MUJOCO_GL": "osmesa"}, probe, "linux") == "osmesa" and probe.tried == ["osmesa"]
    assert choose_gl_backend({"MUJOCO_GL": " EGL "}, probe, "linux") == "egl"
    with pytest.raises(PlayError, match="MUJOCO_GL=osmesa: it does not work here; unset MUJOCO_GL"):
        choose_gl_backend({"MUJOCO_GL": "osmesa"}, Probe("egl"), "linux")  # never replaced behind the user's back
    with pytest.raises(PlayError, match="MUJOCO_GL = 'vulkan'; rendering needs one of egl, osmesa, glfw"):
        choose_gl_backend({"MUJOCO_GL": "vulkan"}, probe, "linux")


def test_neither_backend_names_what_to_install() -> None:
    with pytest.raises(PlayError) as error:
        choose_gl_backend({}, Probe(), "linux")
    message = str(error.value)
    assert "\n" not in message and "libegl1" in message and "libosmesa6" in message


def test_a_backend_whose_library_does_not_load_is_refused_without_starting_an_interpreter(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    started: list[object] = []
    monkeypatch.setattr(dcrl.app.play, "library_loads", lambda name: False)
    monkeypatch.setattr(dcrl.app.play.subprocess, "run", lambda *args, **kwargs: started.append(args))
    assert not gl_backend_works("egl") and not gl_backend_works("osmesa")
    assert started == []


@pytest.fixture(scope="module")
def gl_backend() -> str:
    """The backend `dcrl play --video` renders with here (the user's MUJOCO_GL, else EGL, else OSMesa); the video
    tests are skipped, saying why, only where none works."""
    try:
        return choose_gl_backend(os.environ, gl_backend_works)
    except PlayError as error:
        pytest.skip(f"no OpenGL backend renders offscreen here, so no video can be recorded: {error}")


@pytest.fixture
def rendering(gl_backend: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """This process set up to render with `gl_backend`, as `select_gl_backend` sets it; undone after the test."""
    monkeypatch.setenv("MUJOCO_GL", gl_backend)
    if gl_backend in GL_BACKENDS and "PYOPENGL_PLATFORM" not in os.environ:
        monkeypatch.setenv("PYOPENGL_PLATFORM", gl_backend)
    yield gl_backend


def test_no_backend_gives_exit_code_2_and_one_line_naming_what_to_install(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(dcrl.app.play, "gl_backend_works", lambda backend: False)
    output = one_error_line(["play", str(run), "--episodes", "1", "--video", str(tmp_path / "out.mp4")])
    assert "neither EGL nor OSMesa works here" in output and "libegl1" in output and "libosmesa6" in output
    monkeypatch.setenv("MUJOCO_GL", "egl")
    output = one_error_line(["play", str(run), "--episodes", "1", "--video", str(tmp_path / "out.mp4")])
    assert "MUJOCO_GL=egl: it does not work here" in output
    assert not (tmp_path / "out.mp4").exists()


# --- Recording -----------------------------------------------------------------------------------------------------


def test_video_options_are_checked_before_anything_is_played(run: Path, tmp_path: Path) -> None:
    mp4 = str(tmp_path / "out.mp4")
    assert "it must be a .mp4 file" in one_error_line(["play", str(run), "--video", str(tmp_path / "out.avi")])
    odd = one_error_line(["play", str(run), "--video", mp4, "--video-size", "481", "360"])
    assert "video width = 481; it must be an even number of pixels from 16 to 4096" in odd
    assert "video height = 8" in one_error_line(["play", str(run), "--video", mp4, "--video-size", "480", "8"])
    assert "video fps = 0.0" in one_error_line(["play", str(run), "--video", mp4, "--fps", "0"])
    (tmp_path / "folder.mp4").mkdir()
    assert "is a folder" in one_error_line(["play", str(run), "--video", str(tmp_path / "folder.mp4")])
    for wrong in (dict(width=0), dict(height=4098), dict(fps=float("nan")), dict(fps=-25.0)):
        with pytest.raises(PlayError):
            Video(tmp_path / "out.mp4", **wrong)  # type: ignore[arg-type]


def first_episode(run: Path) -> Episode:
    """The episode `dcrl play RUN --episodes 1` plays (the run's seed), played here without a video."""
    config, policy = load_policy(run)
    episodes: list[Episode] = []
    play(config, policy, 1, config.seed, on_episode=lambda index, episode: episodes.append(episode))
    return episodes[0]


def test_the_cli_writes_a_video_of_the_episodes_frames(
    run: Path, tmp_path: Path, gl_backend: str, processes: ProcessOwner
) -> None:
    """Through the real command, in a fresh process: the backend is chosen before anything imports mujoco."""
    steps = len(first_episode(run).action)
    out = tmp_path / "videos" / "out.mp4"  # a folder that does not exist yet
    result = processes.run(
        [sys.executable, "-m", "dcrl", "play", str(run), "--episodes", "1", "--video", str(out)], timeout=300
    )
    assert result.returncode == 0, result.stdout + result.stderr
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert frames == steps + 1 == 51  # the reset, then each of FetchReach's 50 steps
    assert seconds == pytest.approx(51 / 25, abs=0.05)  # real time: the env's render_fps
    assert f"video {out}: 51 frames, 480x360 at 25 fps, rendered with {gl_backend}" in result.stdout
    assert sorted(path.name for path in out.parent.iterdir()) == ["out.mp4"]  # no .tmp left


@pytest.mark.process
def test_recording_does_not_change_the_episodes(run: Path, tmp_path: Path, rendering: str) -> None:
    plain = CliRunner().invoke(app, ["play", str(run), "--episodes", "3"])
    recorded = CliRunner().invoke(
        app, ["play", str(run), "--episodes", "3", "--video", str(tmp_path / "three.mp4"), "--video-size", "96", "64"]
    )
    assert plain.exit_code == 0 and recorded.exit_code == 0, plain.output + recorded.output
    video_lines = [line for line in lines(recorded.output) if line.startswith("video ")]
    assert video_lines == [f"video {tmp_path / 'three.mp4'}: 153 frames, 96x64 at 25 fps, rendered with {rendering}"]
    assert [line for line in lines(recorded.output) if not line.startswith("video ")] == lines(plain.output)
    # And to the last bit, with a given goal too (PursueGoal under the recorder).
    config, policy = load_policy(run)
    for goal in (None, np.array([1.3, 0.75, 0.55])):
        successes, without, _ = played(config, policy, goal, None)
        again, with_video, videos = played(config, policy, goal, Video(tmp_path / "two.mp4", 64, 48, fps=10.0))
        assert successes == again
        for a, b in zip(without, with_video, strict=True):
            np.testing.assert_array_equal(a.observation, b.observation)
            np.testing.assert_array_equal(a.achieved_goal, b.achieved_goal)
            np.testing.assert_array_equal(a.goal, b.goal)
        (video,) = videos
        assert video.frames == sum(len(episode.observation) for episode in without) == 102
        assert imageio_ffmpeg.count_frames_and_secs(str(video.path)) == (102, pytest.approx(102 / 10, abs=0.1))


def played(
    config: RunConfig, policy: Policy, goal: np.ndarray | None, video: Video | None
) -> tuple[list[bool], list[Episode], list[RecordedVideo]]:
    """Two episodes of seed 5: their successes, the episodes, and the video written (if any)."""
    episodes: list[Episode] = []
    videos: list[RecordedVideo] = []
    successes = play(
        config, policy, 2, 5, goal, on_episode=lambda i, e: episodes.append(e), video=video, on_video=videos.append
    )
    return successes, episodes, videos


@pytest.mark.process
def test_the_video_shows_the_scene_moving(run: Path, tmp_path: Path, rendering: str) -> None:
    config, policy = load_policy(run)
    path = tmp_path / "one.mp4"
    play(config, policy, 1, config.seed, video=Video(path, 64, 48))
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    assert meta["size"] == (64, 48)
    frames = np.stack([np.frombuffer(frame, np.uint8).reshape(48, 64, 3) for frame in reader])
    assert frames.shape == (51, 48, 64, 3)
    assert frames[0].std() > 10  # a picture, not a blank frame
    moved = np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean()
    assert moved > 1  # the trained arm reached away from where it started


class Breaks:
    """A policy that fails on its 10th action: a play cut short."""

    version = 0

    def __init__(self) -> None:
        self.actions = 0

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        self.actions += 1
        if self.actions == 10:
            raise RuntimeError("cut short")
        return np.zeros(4, dtype=np.float32)


@pytest.mark.process
def test_a_play_cut_short_leaves_no_video(run: Path, tmp_path: Path, rendering: str) -> None:
    config = load_run_config(run)
    with pytest.raises(RuntimeError, match="cut short"):
        play(config, Breaks(), 1, 0, video=Video(tmp_path / "cut.mp4", 32, 32))
    assert list(tmp_path.iterdir()) == []
