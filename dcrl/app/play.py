"""`dcrl play`: a run's trained policy, loaded from its run folder and played deterministically on its task.

Three kinds of checkpoint hold a policy, all with the learner's state inside (`Learner.state_dict`: its "ddpg" part
holds the actor's weights and the observation and goal normalizers):
    checkpoints/resume.pt          the serial trainer's whole state, the learner under "learner"
    checkpoints/learner-resume.pt  the learner service's whole state, the learner under "learner"
    checkpoints/step_<env_steps>.pt  the learner alone, without its replay, every checkpoint_every_env_steps
(checkpoints/curriculum-resume.pt is the curriculum's and holds no policy). The newest is the one furthest into
training: a resume checkpoint is rewritten after every epoch and at stop, so it is usually the newest, but a run
killed mid-epoch can leave a later step checkpoint behind.

Playing reseeds the test episodes as a run's evaluation does: the env is reset once with `evaluation_env_seed(seed)`
and every episode resets it again without a seed, so the episodes continue the env's own stream. With the run's seed
the episodes meet the task goals of the run's first evaluation; a run's later evaluations came after the earlier
ones in that stream and are not replayed (the resume checkpoint holds the stream's state after the last evaluation,
not before it).

Recording (`Video`, `dcrl play --video out.mp4`): the same episodes, rendered offscreen and encoded into one H.264 mp4,
episode after episode. Each episode contributes T+1 frames for its T steps: the scene right after its reset, then
after each step (51 frames, 2.04 s at the env's 25 fps, for a 50-step Fetch episode); the target sphere marks the
goal pursued. Rendering reads the simulation and never steps it, so the episodes, their goals and their successes
are those of a play without a video. The file appears under its name only once complete (ffmpeg writes
`<name>.tmp` first, `dcrl.core.files.temporary_beside`), so a play cut short leaves no truncated video behind.

MuJoCo's offscreen renderer needs an OpenGL backend, named by MUJOCO_GL, which mujoco reads once, when it is first
imported: `select_gl_backend` must run before anything in the process imports mujoco or gymnasium_robotics (this
module imports neither; `make_env` imports them on the first env). It keeps the user's MUJOCO_GL when set, else takes
EGL (a GPU's driver, or Mesa's software device) if it works, else OSMesa (software) if it works, and raises a
`PlayError` naming what to install when neither does. "Works" is tried, not guessed: the backend's library must load
(ctypes, a millisecond), then a fresh interpreter must make MuJoCo's own 8x8 context with it (under a second). Not
in this process: trying EGL here would import mujoco and PyOpenGL with EGL as their backend, and a failed EGL could
then not give way to OSMesa.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import re
import subprocess
import sys
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dcrl.core.agent.goals import ActingPolicy
from dcrl.core.agent.policy import Policy
from dcrl.core.agent.rollout import run_episode
from dcrl.core.config import RunConfig
from dcrl.core.data import Episode
from dcrl.core.envs import make_env
from dcrl.core.errors import ConfigError
from dcrl.core.files import replace_durably, temporary_beside
from dcrl.core.runs import CURRICULUM_CHECKPOINT, LEARNER_CHECKPOINT, SERIAL_CHECKPOINT, load_run_config
from dcrl.core.seeding import evaluation_env_seed, evaluation_rng
from dcrl.services.learner.ddpg import DDPG
from dcrl.services.learner.learner import CHECKPOINT_FORMAT

RESUME_CHECKPOINTS = (SERIAL_CHECKPOINT, LEARNER_CHECKPOINT)
"""The resume checkpoints that hold a learner, hence a policy (the curriculum's holds none)."""

STEP_CHECKPOINT = re.compile(r"step_(\d+)\.pt")
"""The name of a learner checkpoint without replay (`RunFolder.checkpoint_path`): its env steps in the name."""


class PlayError(ConfigError):
    """What a user can get wrong when playing a run: no run folder, no checkpoint yet, a checkpoint of another kind."""


def load_policy(run_dir: Path, checkpoint: Path | None = None) -> tuple[RunConfig, Policy]:
    """The config of the run in `run_dir` and the deterministic policy of `checkpoint` (default its newest).

    The policy is rebuilt through the learner's own model: a `DDPG` of the run's config loads the actor and the two
    normalizers from the checkpoint and takes a snapshot, exactly what the learner hands its actors and evaluation.
    Raises `PlayError` (a ValueError) with one line a user can act on.
    """
    if not run_dir.is_dir():
        raise PlayError(f"no run folder at {run_dir}")
    try:
        config = load_run_config(run_dir)
    except ConfigError as error:
        raise PlayError(str(error)) from None
    path = checkpoint if checkpoint is not None else newest_checkpoint(run_dir)
    learner = learner_state(read_checkpoint(path), path)
    check_learner_config(learner, config, path)
    ddpg = DDPG(config.task, config.ddpg, config.seed)
    try:
        # Only the policy's part: the critic, the targets and the optimizers play no part in acting.
        ddpg.actor.load_state_dict(learner["ddpg"]["actor"])
        ddpg.observation_normalizer.load_state_dict(learner["ddpg"]["observation_normalizer"])
        ddpg.goal_normalizer.load_state_dict(learner["ddpg"]["goal_normalizer"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:  # torch's strict load raises RuntimeError
        raise PlayError(f"{path} does not hold this run's policy: {first_line(error)}") from None
    snapshot = ddpg.snapshot(int(learner.get("snapshots_taken", 0)))
    return config, Policy.from_snapshot(snapshot, config.task, config.ddpg)


def newest_checkpoint(run_dir: Path) -> Path:
    """The checkpoint of `run_dir` furthest into training (most env steps); at a tie the resume checkpoint, which
    was written after the epoch's evaluation."""
    folder = run_dir / "checkpoints"
    candidates: list[tuple[int, int, Path]] = []  # (env steps, resume checkpoints first at a tie, path)
    for name in RESUME_CHECKPOINTS:
        if (folder / name).is_file():
            candidates.append((resume_env_steps(folder / name), 1, folder / name))
    if folder.is_dir():
        for path in folder.iterdir():
            match = STEP_CHECKPOINT.fullmatch(path.name)
            if match is not None and path.is_file():
                candidates.append((int(match.group(1)), 0, path))
    if not candidates:
        only_curriculum = (folder / CURRICULUM_CHECKPOINT).is_file()
        raise PlayError(
            f"{run_dir} has no policy checkpoint yet"
            + (" (only the curriculum's)" if only_curriculum else "")
            + ": a run writes checkpoints/resume.pt or learner-resume.pt after its first epoch"
        )
    return max(candidates, key=lambda candidate: candidate[:2])[2]


def resume_env_steps(path: Path) -> int:
    """The env steps a resume checkpoint was taken at (cheap: `read_checkpoint` maps the file, reads no replay)."""
    env_steps = read_checkpoint(path).get("env_steps")
    if not isinstance(env_steps, int):
        raise PlayError(f"{path} is not a dcrl resume checkpoint: it has no env_steps")
    return env_steps


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint file as `load_checkpoint` reads it (weights only: a stranger's file cannot run code)."""
    if not path.is_file():
        raise PlayError(f"no checkpoint at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; mmap below reads nothing else
        raise PlayError(f"{path} is not a dcrl checkpoint: not a file torch.save wrote")
    try:
        # mmap: a resume checkpoint's replay (hundreds of MB in a long run) is mapped, never read.
        state = torch.load(path, weights_only=True, map_location="cpu", mmap=True)
    except Exception as error:  # torch raises UnpicklingError, RuntimeError or OSError, by what is wrong
        raise PlayError(f"{path} is not a readable dcrl checkpoint: {first_line(error)}") from None
    if not isinstance(state, dict):
        raise PlayError(f"{path} is not a dcrl checkpoint: it holds a {type(state).__name__}, not a dict")
    return state


def learner_state(state: dict[str, Any], path: Path) -> dict[str, Any]:
    """The learner's state in a checkpoint: the checkpoint itself (step_*.pt) or its "learner" (a resume one)."""
    learner = state.get("learner", state)
    if not isinstance(learner, dict) or "ddpg" not in learner:
        raise PlayError(
            f"{path} holds no policy (no learner state: a curriculum checkpoint?); "
            f"give a run's {SERIAL_CHECKPOINT}, {LEARNER_CHECKPOINT} or step_<env_steps>.pt"
        )
    if learner.get("format") != CHECKPOINT_FORMAT:
        raise PlayError(
            f"{path} holds a learner of format {learner.get('format')!r}; this dcrl reads format {CHECKPOINT_FORMAT}"
        )
    return learner


def check_learner_config(learner: dict[str, Any], config: RunConfig, path: Path) -> None:
    """Refuse a checkpoint of another task or other networks than the run's, naming both."""
    try:
        saved = RunConfig.from_dict(learner["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise PlayError(f"{path} has no valid config of its learner: {first_line(error)}") from None
    if saved.env_id != config.env_id:
        raise PlayError(f"{path} is a checkpoint of {saved.env_id}; the run plays {config.env_id}")
    if dataclasses.replace(saved.ddpg, precision=config.ddpg.precision) != config.ddpg:  # any precision plays
        raise PlayError(f"{path} was saved with ddpg = {saved.ddpg}; the run has {config.ddpg}")


def first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def play(
    config: RunConfig,
    policy: ActingPolicy,
    episodes: int,
    seed: int,
    goal: Sequence[float] | np.ndarray | None = None,
    on_episode: Callable[[int, Episode], None] | None = None,
    video: Video | None = None,
    on_video: Callable[[RecordedVideo], None] | None = None,
) -> list[bool]:
    """Each of `episodes` deterministic episodes of `policy` on the run's task: whether it ended at its goal.

    The env is seeded as a run's evaluation env (`evaluation_env_seed(seed)`, then one unseeded reset per episode),
    so `seed` = the run's replays the goals of its first evaluation. `goal` (goal_dim,): pursue this goal in every
    episode instead of the one the reset drew; the env then judges success against it. `on_episode(i, episode)` is
    called after each episode, to report it as it ends.

    `video`: also record the episodes into one mp4 (T+1 frames an episode: its reset, then each step) and call
    `on_video` with what was written once the file is complete. Call `select_gl_backend` first, before mujoco is
    imported. The episodes are the same with and without a video.
    """
    if episodes < 1:
        raise ValueError(f"episodes = {episodes}; it must be an integer >= 1")
    task = config.task
    if video is None:
        env = make_env(config.env_id)
    else:
        env = make_env(config.env_id, render_mode="rgb_array", width=video.width, height=video.height)
    if goal is not None:
        env = PursueGoal(env, checked_goal(goal, task.goal_dim))
    writer: VideoWriter | None = None
    try:
        # As TrainingLoop seeds its evaluation env, once; before the recorder, so the video holds no seeding reset.
        env.reset(seed=evaluation_env_seed(seed))
        if video is not None:
            fps = video.fps if video.fps is not None else env_fps(env, config.env_id)
            writer = VideoWriter(video.path, video.width, video.height, fps)
            env = RecordFrames(env, writer.write)  # outermost: a frame shows the goal PursueGoal set
        rng = evaluation_rng(seed)  # a test episode draws nothing from it; passed as the evaluation passes it
        successes = []
        for index in range(episodes):
            episode = run_episode(env, policy, rng, noise=None)
            successes.append(episode.success)
            if on_episode is not None:
                on_episode(index, episode)
        if writer is not None:
            recorded = writer.finish()
            writer = None
            if on_video is not None:
                on_video(recorded)
    finally:
        if writer is not None:  # an episode failed or was interrupted: no partial video left behind
            writer.abort()
        env.close()
    return successes


def checked_goal(goal: Sequence[float] | np.ndarray, goal_dim: int) -> np.ndarray:
    array = np.asarray(goal, dtype=np.float64)
    if array.shape != (goal_dim,) or not np.all(np.isfinite(array)):
        raise ValueError(f"goal = {list(np.ravel(array))}; it must be {goal_dim} finite numbers (x y z, metres)")
    return array


class PursueGoal(gym.Wrapper):
    """An env whose every reset pursues `goal` instead of the goal it drew.

    As the rollout points the env at an exploration goal: the Fetch env computes reward and success against its
    `goal`, and each observation's desired_goal is a copy of it. The reset still draws its goal, so the initial
    states follow the same random stream as without the wrapper.
    """

    def __init__(self, env: gym.Env, goal: np.ndarray) -> None:
        super().__init__(env)
        self._goal = np.asarray(goal, dtype=np.float64).copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        self.env.unwrapped.goal = self._goal.copy()  # type: ignore[attr-defined]
        observation = dict(observation)
        observation["desired_goal"] = self._goal.astype(observation["desired_goal"].dtype)
        return observation, info


# --- Recording -----------------------------------------------------------------------------------------------------

DEFAULT_VIDEO_SIZE = (480, 360)
"""Width and height of a recorded frame, in pixels (the 4:3 view of the task pictures `dcrl.core.envs.render` draws)."""

MAX_VIDEO_SIDE = 4096
"""The largest frame side accepted: MuJoCo allocates its offscreen buffer at the frame's size."""


@dataclass(frozen=True)
class Video:
    """Where and how to record the played episodes: an H.264 mp4 of `width` x `height` frames at `fps` (None: the
    env's `render_fps`, real time). The pixel format yuv420p halves the colour resolution, so both sides are even."""

    path: Path
    width: int = DEFAULT_VIDEO_SIZE[0]
    height: int = DEFAULT_VIDEO_SIZE[1]
    fps: float | None = None

    def __post_init__(self) -> None:
        if self.path.suffix.lower() != ".mp4":
            raise PlayError(f"video = {self.path}; it must be a .mp4 file (H.264)")
        if self.path.is_dir():
            raise PlayError(f"video = {self.path} is a folder; give a .mp4 file")
        for name, side in (("width", self.width), ("height", self.height)):
            if not 16 <= side <= MAX_VIDEO_SIDE or side % 2:
                raise PlayError(
                    f"video {name} = {side}; it must be an even number of pixels from 16 to {MAX_VIDEO_SIDE} "
                    "(H.264 in yuv420p needs even sides)"
                )
        if self.fps is not None and not (np.isfinite(self.fps) and self.fps > 0):
            raise PlayError(f"video fps = {self.fps}; it must be a positive number of frames per second")


@dataclass(frozen=True)
class RecordedVideo:
    """A video written: its file, its frames (T+1 for each episode of T steps), their rate and size."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int


def env_fps(env: gym.Env, env_id: str) -> float:
    """The env's real-time frame rate, its `render_fps` (25 for the Fetch tasks: one frame per 0.04 s step)."""
    fps = env.metadata.get("render_fps")
    if not isinstance(fps, int | float) or not fps > 0:
        raise PlayError(f"{env_id} declares no render_fps; give the video's frame rate (--fps)")
    return float(fps)


class RecordFrames(gym.Wrapper):
    """An env that renders after every reset and every step and hands each frame (H, W, 3 uint8) to `sink`.

    Rendering a Fetch env moves the target sphere to the env's goal and recomputes the derived quantities of the
    current state (mj_forward); it steps nothing, so the episode is the one an unrecorded env plays.
    """

    def __init__(self, env: gym.Env, sink: Callable[[np.ndarray], None]) -> None:
        super().__init__(env)
        self._sink = sink

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        result = self.env.reset(seed=seed, options=options)
        self._record()
        return result

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        result = self.env.step(action)
        self._record()
        return result

    def _record(self) -> None:
        self._sink(np.asarray(self.env.render()))


class VideoWriter:
    """Frames into an H.264 mp4 through the ffmpeg binary imageio-ffmpeg ships.

    ffmpeg writes `<path>.tmp`; `finish` puts it in the place of `path` once every frame is encoded
    (`dcrl.core.files.replace_durably`), `abort` deletes it.
    """

    def __init__(self, path: Path, width: int, height: int, fps: float) -> None:
        import imageio_ffmpeg  # only a recording needs it

        self.path, self.width, self.height, self.fps = path, width, height, fps
        self.temporary = temporary_beside(path)
        self.frames = 0
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise PlayError(f"cannot write the video {path}: {first_line(error)}") from None
        self._encoder = imageio_ffmpeg.write_frames(
            str(self.temporary),
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=1,  # Video checked the sides are even; never let ffmpeg rescale the frames
            ffmpeg_log_level="error",
            output_params=["-f", "mp4"],  # the container by name, not by the file's .tmp suffix
        )
        self._encoder.send(None)  # starts ffmpeg

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise RuntimeError(
                f"the env rendered a {frame.dtype} frame of shape {frame.shape}, not ({self.height}, {self.width}, 3)"
                " uint8"
            )
        try:
            self._encoder.send(np.ascontiguousarray(frame))  # a rendered frame is a flipped view; ffmpeg reads bytes
        except OSError as error:  # ffmpeg quit: a full disk, a folder it cannot write
            raise PlayError(f"cannot write the video {self.path}: {first_line(error)}") from None
        self.frames += 1

    def finish(self) -> RecordedVideo:
        """Close the encoder (ffmpeg writes the file's index) and put the file in place."""
        self._encoder.close()
        if not self.temporary.is_file() or self.temporary.stat().st_size == 0:
            raise PlayError(f"ffmpeg wrote no video at {self.temporary}")
        replace_durably(self.temporary, self.path)
        return RecordedVideo(self.path, self.frames, self.fps, self.width, self.height)

    def abort(self) -> None:
        self._encoder.close()
        self.temporary.unlink(missing_ok=True)


# --- The OpenGL backend ----------------------------------------------------------------------------------------------

GL_BACKENDS = ("egl", "osmesa")
"""The offscreen backends tried, in order, when MUJOCO_GL is unset: EGL (hardware, or Mesa's software device) first."""

USER_GL_BACKENDS = ("egl", "osmesa", "glfw")
"""The MUJOCO_GL values gymnasium's MuJoCo renderer accepts (glfw: a window system's context)."""

GL_LIBRARIES = {
    "egl": ("libEGL.so.1", "libEGL.so"),
    "osmesa": ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"),
    "glfw": (),  # the glfw package brings its own library
}
"""The shared libraries whose loading is each backend's cheap first check (any one of them)."""

NO_GL_BACKEND = (
    "cannot render a video: neither EGL nor OSMesa works here (MUJOCO_GL is unset); install libegl1 (EGL, with a GPU "
    "driver or Mesa) or libosmesa6 (OSMesa, software rendering), or set MUJOCO_GL to a backend that works"
)

GL_PROBE_TIMEOUT = 60.0
"""Seconds a backend's probe may take (under one on an idle machine: most of it importing mujoco)."""


def choose_gl_backend(environ: Mapping[str, str], works: Callable[[str], bool], platform: str = sys.platform) -> str:
    """The MUJOCO_GL backend to render with: the user's MUJOCO_GL if set, else the first of `GL_BACKENDS` that
    `works`. Off Linux (no EGL nor OSMesa there) glfw, the window system's context. Raises `PlayError`."""
    user = environ.get("MUJOCO_GL", "").strip().lower()
    if user:
        if user not in USER_GL_BACKENDS:
            raise PlayError(f"MUJOCO_GL = {user!r}; rendering needs one of {', '.join(USER_GL_BACKENDS)}, or unset it")
        if not works(user):
            raise PlayError(
                f"cannot render a video with MUJOCO_GL={user}: it does not work here; unset MUJOCO_GL to let dcrl "
                "play try EGL then OSMesa, or install its library (libegl1 for egl, libosmesa6 for osmesa)"
            )
        return user
    if not platform.startswith("linux"):
        return "glfw"
    for backend in GL_BACKENDS:
        if works(backend):
            return backend
    raise PlayError(NO_GL_BACKEND)


def select_gl_backend() -> str:
    """Choose the backend (`choose_gl_backend` with `gl_backend_works`) and set MUJOCO_GL (and PYOPENGL_PLATFORM,
    unless set, which PyOpenGL reads on its import) in this process. Run it before mujoco is imported."""
    backend = choose_gl_backend(os.environ, gl_backend_works)
    os.environ["MUJOCO_GL"] = backend
    if backend in GL_BACKENDS:
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def gl_backend_works(backend: str) -> bool:
    """Whether MuJoCo can make an offscreen context with `backend` here: one of its libraries loads, then a fresh
    interpreter (with this process's environment and MUJOCO_GL=backend) makes and frees an 8x8 context."""
    names = GL_LIBRARIES.get(backend, ())
    if names and not any(library_loads(name) for name in names):
        return False  # the common "not installed": a millisecond, no interpreter started
    environment = {**os.environ, "MUJOCO_GL": backend}
    if backend in GL_BACKENDS:
        environment.setdefault("PYOPENGL_PLATFORM", backend)  # a different one set by the user fails the probe
    script = (
        f"from mujoco.{backend} import GLContext\ncontext = GLContext(8, 8)\ncontext.make_current()\ncontext.free()\n"
    )
    try:
        probe = subprocess.run(
            [sys.executable, "-c", script],
            env=environment,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=GL_PROBE_TIMEOUT,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return probe.returncode == 0


def library_loads(name: str) -> bool:
    try:
        ctypes.CDLL(name)
    except OSError:
        return False
    return True
