"""The training loop of a run, written once: the serial trainer and the learner service are two ways of feeding it.

`TrainingLoop` owns the `Learner`, the samples-per-insert limiter, the open epoch's tally, the evaluation schedule
with its env and generator, the stop rule and the resume state of all of these, and writes the epochs and learner
checkpoints into the run folder. It never plays an episode and never talks to anyone: its caller hands it episodes
and policies. `dcrl train --serial` (`dcrl/app/serial.py`) plays a round of episodes with its own actors' envs, inserts
them all, trains every update they are owed at once and hands its actors the new policy; the learner service
(`service.py`) inserts the episodes its ledger received over Zenoh one at a time as `may_insert` allows, trains the
updates owed in bulks that end at each broadcast, and publishes weights, test results and metrics. Both evaluate on
`evaluation_due` and stop on `finished`, so a learning curve in env steps follows the same rules in either mode.

Besides each epoch's row, the run folder gets the means of every window of `broadcast_every_updates` updates (the
paper's cycle of 40 updates, and the learner service's bulks end at its broadcasts, so each window is one broadcast
interval): a view of training between two evaluations, which are minutes or hours apart.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dcrl.core.agent.policy import Policy
from dcrl.core.agent.rollout import evaluate
from dcrl.core.checkpoint import save_atomically
from dcrl.core.config import RunConfig
from dcrl.core.data import Episode
from dcrl.core.envs import make_env, make_reward_function
from dcrl.core.metrics import EpochMetrics, EpochTally, UpdateWindowTally, next_evaluation
from dcrl.core.runs import RunFolder
from dcrl.core.seeding import evaluation_env_seed, evaluation_rng

from .learner import Learner
from .rate_limiter import run_rate_limiter
from .segments import ReplaySegments, segment_folder


class TrainingLoop:
    def __init__(self, config: RunConfig, run_folder: RunFolder | None) -> None:
        self.config = config.resolved()
        self.task = self.config.task
        self.run_folder = run_folder
        self.learner = Learner(self.config, make_reward_function(self.task.env_id))
        self.limiter = run_rate_limiter(self.config)
        self.eval_env = make_env(self.task.env_id)
        self.eval_env.reset(seed=evaluation_env_seed(self.config.seed))
        self.eval_rng = evaluation_rng(self.config.seed)
        self.env_steps = 0
        self.episodes = 0
        self.test_success = 0.0
        self.last_eval_steps = -1
        self.next_checkpoint = self.config.schedule.checkpoint_every_env_steps
        self.next_resume_checkpoint = self.config.schedule.resume_every_env_steps
        self.replay_segments = ReplaySegments()
        self.tally = EpochTally()
        self.update_window = UpdateWindowTally(0, self.config.schedule.broadcast_every_updates)
        self.seconds_before = 0.0  # wall time of the run before this process resumed it
        self._started = time.perf_counter()
        self._saved_at: tuple[int, int, int] | None = None

    @property
    def wall_seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self._started

    # --- insert and train ------------------------------------------------------------------------------------------

    @property
    def next_eval(self) -> int:
        schedule = self.config.schedule
        return next_evaluation(self.last_eval_steps, schedule.eval_every_env_steps, schedule.total_env_steps)

    def may_insert(self) -> bool:
        """Whether one more episode may go in now: the limiter has room for it and the open epoch wants env steps.

        An epoch's evaluation sees exactly its env steps, so later episodes wait until it is done. The serial trainer
        inserts its whole round without asking: its actors waited for the updates of the previous one already.
        """
        return self.env_steps < self.next_eval and self.limiter.can_insert(self.task.max_episode_steps)

    def insert(self, episode: Episode, policy_lag: int | None) -> None:
        """Put a finished episode into the replay and count it; `policy_lag` None: unknown (see `EpochTally`)."""
        self.learner.add_episode(episode)
        self.limiter.insert(episode.length)
        self.tally.add_episode(episode.success, episode.exploration, policy_lag)
        self.env_steps += episode.length
        self.episodes += 1

    @property
    def updates_owed(self) -> int:
        """Updates the inserted transitions are owed at the samples-per-insert ratio, and not yet done."""
        return self.limiter.updates_owed(self.config.ddpg.batch_size)

    def train(self, updates: int) -> None:
        """Do `updates` of the updates owed, in one bulk (its batches are drawn together: a bulk of n is not n bulks
        of 1 in the random stream, so each caller keeps its own split to stay reproducible)."""
        owed = self.updates_owed
        if not 1 <= updates <= owed:
            raise ValueError(f"train({updates}) with {owed} updates owed: the learner never trains ahead of the ratio")
        metrics = self.learner.update_many(updates)
        self.tally.add_update(metrics.critic_loss, metrics.actor_loss, metrics.mean_q, metrics.updates)
        self.limiter.sample(updates * self.config.ddpg.batch_size)
        window = self.update_window.add(metrics.critic_loss, metrics.actor_loss, metrics.mean_q, metrics.updates)
        if window is not None and self.run_folder is not None:
            self.run_folder.log_update_window(window)

    # --- evaluate and stop -----------------------------------------------------------------------------------------

    @property
    def evaluation_due(self) -> bool:
        """The epoch's env steps are in and every update they are owed is done."""
        return self.env_steps >= self.next_eval and self.updates_owed == 0

    def test(self, policy: Policy) -> float:
        """The epoch's test success: `policy` (the learner's current one) on the task's own goals, deterministic."""
        self.test_success = evaluate(self.eval_env, policy, self.config.schedule.eval_episodes, self.eval_rng)
        return self.test_success

    def close_epoch(self, epsilon: float) -> EpochMetrics:
        """The epoch's metrics after its `test` (`epsilon`: the curriculum's, as the caller knows it), written to the
        run folder; the next epoch starts."""
        metrics = self.tally.close(
            self.env_steps, self.episodes, self.learner.updates, self.wall_seconds, self.test_success, epsilon
        )
        self.last_eval_steps = self.env_steps
        self.tally = EpochTally()
        if self.run_folder is not None:
            self.run_folder.log_epoch(metrics)
        return metrics

    @property
    def finished(self) -> bool:
        """The budget is spent and evaluated, or an evaluation reached stop_at_test_success."""
        schedule = self.config.schedule
        target = schedule.stop_at_test_success
        reached = target is not None and self.last_eval_steps >= 0 and self.test_success >= target
        return (self.env_steps >= schedule.total_env_steps and self.last_eval_steps == self.env_steps) or reached

    def finish_reason(self) -> str:
        if self.env_steps >= self.config.schedule.total_env_steps:
            return f"total_env_steps {self.config.schedule.total_env_steps} reached"
        return f"test success {self.test_success:.2f} reached stop_at_test_success"

    # --- checkpoints -----------------------------------------------------------------------------------------------

    def save_learner_checkpoint_if_due(self) -> None:
        """Every checkpoint_every_env_steps, the learner without its replay (`step_<env_steps>.pt`), to keep."""
        if self.run_folder is not None and self.env_steps >= self.next_checkpoint:
            self.learner.save(self.run_folder.checkpoint_path(self.env_steps), include_replay=False)
            self.next_checkpoint += self.config.schedule.checkpoint_every_env_steps

    @property
    def resume_checkpoint_due(self) -> bool:
        """`resume_every_env_steps` have gone in since the last resume checkpoint: the most a crash may lose."""
        return self.env_steps >= self.next_resume_checkpoint

    def save_resume_checkpoint(self, file_name: str, state: Callable[[], dict[str, Any]]) -> None:
        """Write `state()` (the caller's whole state, this loop's `state_dict` in it) as the run folder's resume
        checkpoint `file_name`, unless the one written last holds this very moment.

        The replay goes first, incrementally: the episodes inserted since the last resume checkpoint into a segment
        file, which the checkpoint lists with the older segments the ring still holds (`segments.py`); segments no
        longer listed are deleted once the checkpoint is on disk."""
        moment = (self.env_steps, self.learner.updates, self.last_eval_steps)
        if self.run_folder is None or moment == self._saved_at:
            return
        path = self.run_folder.checkpoints / file_name
        folder = segment_folder(path)
        manifest = self.replay_segments.write(self.learner.buffer, folder)
        save_atomically({**state(), "replay_segments": manifest}, path)
        self.replay_segments.commit(manifest, folder)
        self._saved_at = moment
        self.next_resume_checkpoint = self.env_steps + self.config.schedule.resume_every_env_steps

    def state_dict(self) -> dict[str, Any]:
        """The learner (its replay aside), the limiter, every counter, the open epoch's tally and the evaluation's
        generators: tensors and plain values, loadable with torch.load(weights_only=True). The replay is not in it:
        `save_resume_checkpoint` writes it as segment files and adds their list."""
        return {
            "learner": self.learner.state_dict(include_replay=False),
            "limiter": self.limiter.state_dict(),
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "test_success": self.test_success,
            "last_eval_steps": self.last_eval_steps,
            "next_checkpoint": self.next_checkpoint,
            "tally": self.tally.state_dict(),
            "eval_env_rng": self.eval_env.unwrapped.np_random.bit_generator.state,  # type: ignore[attr-defined]
            "eval_rng": self.eval_rng.bit_generator.state,
            "wall_seconds": self.wall_seconds,
        }

    def load_state_dict(self, state: dict[str, Any], checkpoints: Path | None = None) -> None:
        """Continue from a resume checkpoint's `state`; its replay segments are read from beside it, in the folder
        `checkpoints` (default: the run folder's). A checkpoint that holds its whole replay in the learner's state
        (written before segments) loads as well; the next resume checkpoint then writes that replay as a segment."""
        self.learner.load_state_dict(state["learner"])
        if "replay_segments" in state:
            if checkpoints is None:
                if self.run_folder is None:
                    raise ValueError("the checkpoint's replay is in segment files: give the folder they are in")
                checkpoints = self.run_folder.checkpoints
            self.replay_segments.load(self.learner.buffer, state["replay_segments"], checkpoints)
        self.limiter.load_state_dict(state["limiter"])
        self.env_steps = int(state["env_steps"])
        self.episodes = int(state["episodes"])
        self.test_success = float(state["test_success"])
        self.last_eval_steps = int(state["last_eval_steps"])
        self.next_checkpoint = int(state["next_checkpoint"])
        self.tally = EpochTally.from_state(state["tally"])
        self.eval_env.unwrapped.np_random.bit_generator.state = state["eval_env_rng"]  # type: ignore[attr-defined]
        self.eval_rng.bit_generator.state = state["eval_rng"]
        self.seconds_before = float(state["wall_seconds"])
        self._started = time.perf_counter()
        # Windows are for TensorBoard only, so not saved: the first one of a resumed run starts at the checkpoint.
        self.update_window = UpdateWindowTally(self.learner.updates, self.config.schedule.broadcast_every_updates)
        self._saved_at = (self.env_steps, self.learner.updates, self.last_eval_steps)
        self.next_resume_checkpoint = self.env_steps + self.config.schedule.resume_every_env_steps

    def close(self) -> None:
        self.eval_env.close()
