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
"""

from __future__ import annotations

import re
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dcrl.agent.goals import ActingPolicy
from dcrl.agent.policy import Policy
from dcrl.agent.rollout import run_episode
from dcrl.config import RunConfig
from dcrl.data import Episode
from dcrl.envs import make_env
from dcrl.errors import ConfigError
from dcrl.runs import CURRICULUM_CHECKPOINT, LEARNER_CHECKPOINT, SERIAL_CHECKPOINT, load_run_config
from dcrl.seeding import evaluation_env_seed, evaluation_rng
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
    if saved.ddpg != config.ddpg:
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
) -> list[bool]:
    """Each of `episodes` deterministic episodes of `policy` on the run's task: whether it ended at its goal.

    The env is seeded as a run's evaluation env (`evaluation_env_seed(seed)`, then one unseeded reset per episode),
    so `seed` = the run's replays the goals of its first evaluation. `goal` (goal_dim,): pursue this goal in every
    episode instead of the one the reset drew; the env then judges success against it. `on_episode(i, episode)` is
    called after each episode, to report it as it ends.
    """
    if episodes < 1:
        raise ValueError(f"episodes = {episodes}; it must be an integer >= 1")
    task = config.task
    env = make_env(config.env_id)
    if goal is not None:
        env = PursueGoal(env, checked_goal(goal, task.goal_dim))
    try:
        env.reset(seed=evaluation_env_seed(seed))  # as TrainingLoop seeds its evaluation env, once
        rng = evaluation_rng(seed)  # a test episode draws nothing from it; passed as the evaluation passes it
        successes = []
        for index in range(episodes):
            episode = run_episode(env, policy, rng, noise=None)
            successes.append(episode.success)
            if on_episode is not None:
                on_episode(index, episode)
    finally:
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
