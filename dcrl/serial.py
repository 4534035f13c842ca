"""`dcrl train --serial`: every component of a run in one process, without Zenoh.

For debugging, reproducible runs and tests. The distributed services wire the same classes: actors run
`run_episode`, the learner service drives `Learner` through the same samples-per-insert limiter, the curriculum
service feeds the same `GoalStrategy`. One round here is what the distributed system does concurrently: each actor
plays one episode, the episodes reach learner and curriculum, the learner catches up to the samples-per-insert ratio,
and the actors get the new weights and the new curriculum.

A serial run is resumable exactly: `state_dict` holds every piece of state that the next round reads (learner with
its replay, curriculum, limiter, every random generator including each env's, the counters and the open epoch's
tally), taken between rounds, so a run stopped at N env steps and resumed produces the same metrics as one that was
never stopped.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from dcrl import seeding
from dcrl.agent.policy import Policy
from dcrl.agent.rollout import ExplorationNoise, evaluate, run_episode
from dcrl.checkpoint import load_checkpoint, save_atomically, snapshot_from_state, snapshot_state
from dcrl.config import RunConfig
from dcrl.data import CurriculumState, Episode
from dcrl.envs import make_env, make_reward_function
from dcrl.runs import EpochMetrics, EpochTally, RunFolder, next_evaluation
from dcrl.services.curriculum import make_goal_strategy
from dcrl.services.learner import Learner, run_rate_limiter

SERIAL_CHECKPOINT_FORMAT = 1


class SerialTrainer:
    def __init__(self, config: RunConfig, run: RunFolder | None = None) -> None:
        self.config = config.resolved()
        self.run_folder = run
        assert self.config.torch_threads is not None  # resolved() chose them
        torch.set_num_threads(self.config.torch_threads)
        task = self.config.task
        self.task = task
        self.learner = Learner(self.config, make_reward_function(task.env_id))
        self.strategy = make_goal_strategy(self.config)
        self.limiter = run_rate_limiter(self.config)
        actors = self.config.actor.n_actors
        self.envs = [make_env(task.env_id) for _ in range(actors)]
        self.actor_rngs = [seeding.actor_rng(self.config.seed, i) for i in range(actors)]
        self.reset_seeds: list[int | None] = [seeding.actor_env_seed(self.config.seed, i) for i in range(actors)]
        self.noise = ExplorationNoise.from_config(self.config.actor)
        self.eval_env = make_env(task.env_id)
        self.eval_env.reset(seed=seeding.evaluation_env_seed(self.config.seed))
        self.eval_rng = seeding.evaluation_rng(self.config.seed)
        self.snapshot = self.learner.snapshot()
        self.policy = Policy.from_snapshot(self.snapshot, task, self.config.ddpg)
        self.curriculum: CurriculumState = self.strategy.state()
        schedule = self.config.schedule
        self.env_steps = 0
        self.episodes = 0
        self.test_success = 0.0
        self.last_eval_steps = -1
        self.next_checkpoint = schedule.checkpoint_every_env_steps
        self.tally = EpochTally()
        self.seconds_before = 0.0  # wall time of the run before this process resumed it
        self._started = time.perf_counter()
        self.history: list[EpochMetrics] = []
        self._between_rounds = True
        self._saved_at: tuple[int, int, int] | None = None

    @property
    def next_eval(self) -> int:
        schedule = self.config.schedule
        return next_evaluation(self.last_eval_steps, schedule.eval_every_env_steps, schedule.total_env_steps)

    @property
    def wall_seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self._started

    def collect_round(self) -> list[Episode]:
        """Each actor plays one training episode with the current policy and curriculum."""
        episodes = []
        for actor_id, env in enumerate(self.envs):
            episode = run_episode(
                env,
                self.policy,
                self.actor_rngs[actor_id],
                self.noise,
                self.curriculum,
                actor_id=actor_id,
                reset_seed=self.reset_seeds[actor_id],
            )
            self.reset_seeds[actor_id] = None  # seed the first reset only; the env's stream continues
            episodes.append(episode)
        return episodes

    def insert(self, episodes: list[Episode], tally: EpochTally) -> None:
        for episode in episodes:
            self.learner.add_episode(episode)
            self.strategy.observe_episode(episode)
            self.limiter.insert(episode.length)
            tally.add_episode(episode.success, episode.exploration, self.snapshot.version - episode.policy_version)
            self.env_steps += episode.length
            self.episodes += 1
        self.curriculum = self.strategy.state()
        self.learner.set_augmentation_goals(self.curriculum.augmentation_goals)

    def train(self, tally: EpochTally) -> None:
        """Update until the samples-per-insert ratio is met, then hand the actors the new policy."""
        batch = self.config.ddpg.batch_size
        owed = self.limiter.updates_owed(batch)
        if owed:
            metrics = self.learner.update_many(owed)
            tally.add_update(metrics.critic_loss, metrics.actor_loss, metrics.mean_q, metrics.updates)
            self.limiter.sample(owed * batch)
            self.snapshot = self.learner.snapshot()
            self.policy = Policy.from_snapshot(self.snapshot, self.task, self.config.ddpg)

    def evaluate(self) -> float:
        self.test_success = evaluate(self.eval_env, self.policy, self.config.schedule.eval_episodes, self.eval_rng)
        self.strategy.observe_test_success(self.test_success, self.config.schedule.eval_episodes)
        self.curriculum = self.strategy.state()
        return self.test_success

    def finished(self) -> bool:
        """The budget is spent, or the last epoch reached stop_at_test_success."""
        target = self.config.schedule.stop_at_test_success
        reached = target is not None and bool(self.history) and self.test_success >= target
        return self.env_steps >= self.config.schedule.total_env_steps or reached

    def step(self) -> EpochMetrics | None:
        """One round (collect, insert, train), then the epoch's evaluation when one is due; its metrics if so."""
        schedule = self.config.schedule
        self._between_rounds = False  # stays False if the round is cut short, so no half round is saved
        self.insert(self.collect_round(), self.tally)
        self.train(self.tally)
        if self.run_folder is not None and self.env_steps >= self.next_checkpoint:
            self.learner.save(self.run_folder.checkpoint_path(self.env_steps), include_replay=False)
            self.next_checkpoint += schedule.checkpoint_every_env_steps
        if self.env_steps < self.next_eval:
            self._between_rounds = True
            return None
        self.last_eval_steps = self.env_steps
        self.evaluate()
        metrics = self.tally.close(
            self.env_steps,
            self.episodes,
            self.learner.updates,
            self.wall_seconds,
            self.test_success,
            self.curriculum.epsilon,
        )
        self.tally = EpochTally()
        self.history.append(metrics)
        self._between_rounds = True
        if self.run_folder is not None:
            self.run_folder.log_epoch(metrics)
            self.save_resume_checkpoint()
        return metrics

    def run(
        self,
        on_epoch: Callable[[EpochMetrics], None] | None = None,
        stop_early: Callable[[], bool] | None = None,
    ) -> list[EpochMetrics]:
        """Train until `finished`, or until `stop_early()` says so between rounds; the epochs' metrics.

        A run folder gets a resume checkpoint after every epoch and when the loop ends, however it ends between
        rounds (budget, target, `stop_early`), so `dcrl train --resume` continues from exactly there.
        """
        try:
            while not self.finished():
                if stop_early is not None and stop_early():
                    break
                metrics = self.step()
                if metrics is not None and on_epoch is not None:
                    on_epoch(metrics)
        finally:
            # Also on an exception between rounds; a round cut in the middle (a second Ctrl-C) is not saved, so
            # the checkpoint on disk stays the last consistent one.
            if self.run_folder is not None and self._between_rounds:
                self.save_resume_checkpoint()
        return self.history

    # --- resume ----------------------------------------------------------------------------------------------------

    def save_resume_checkpoint(self) -> Path:
        """Write the resume checkpoint, unless the one on disk already holds this very state (the replay is big)."""
        assert self.run_folder is not None
        path = self.run_folder.resume_checkpoint
        moment = (self.env_steps, self.learner.updates, self.last_eval_steps)
        if moment != self._saved_at:
            save_atomically(self.state_dict(), path)
            self._saved_at = moment
        return path

    def state_dict(self) -> dict[str, Any]:
        """Everything the next round reads, between two rounds (tensors and plain values: weights-only loadable)."""
        return {
            "format": SERIAL_CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "learner": self.learner.state_dict(include_replay=True),
            "strategy": self.strategy.state_dict(),
            "limiter": self.limiter.state_dict(),
            "snapshot": snapshot_state(self.snapshot),
            "actor_rngs": [rng.bit_generator.state for rng in self.actor_rngs],
            "reset_seeds": list(self.reset_seeds),
            "env_rngs": [env.unwrapped.np_random.bit_generator.state for env in self.envs],  # type: ignore[attr-defined]
            "eval_env_rng": self.eval_env.unwrapped.np_random.bit_generator.state,  # type: ignore[attr-defined]
            "eval_rng": self.eval_rng.bit_generator.state,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "test_success": self.test_success,
            "last_eval_steps": self.last_eval_steps,
            "next_checkpoint": self.next_checkpoint,
            "tally": self.tally.state_dict(),
            "wall_seconds": self.wall_seconds,
            "history": [metrics.as_row() for metrics in self.history],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != SERIAL_CHECKPOINT_FORMAT:
            raise ValueError(f"not a serial-trainer checkpoint of format {SERIAL_CHECKPOINT_FORMAT}")
        saved = RunConfig.from_dict(state["config"])
        if saved.env_id != self.config.env_id or saved.actor.n_actors != self.config.actor.n_actors:
            raise ValueError(
                f"the checkpoint is of {saved.env_id} with {saved.actor.n_actors} actors; this trainer runs "
                f"{self.config.env_id} with {self.config.actor.n_actors}: resume with the run's own config.json"
            )
        self.learner.load_state_dict(state["learner"])
        self.strategy.load_state_dict(state["strategy"])
        self.limiter.load_state_dict(state["limiter"])
        self.snapshot = snapshot_from_state(state["snapshot"])
        self.policy = Policy.from_snapshot(self.snapshot, self.task, self.config.ddpg)
        for rng, rng_state in zip(self.actor_rngs, state["actor_rngs"], strict=True):
            rng.bit_generator.state = rng_state
        self.reset_seeds = list(state["reset_seeds"])
        for env, rng_state in zip(self.envs, state["env_rngs"], strict=True):
            env.unwrapped.np_random.bit_generator.state = rng_state  # type: ignore[attr-defined]
        self.eval_env.unwrapped.np_random.bit_generator.state = state["eval_env_rng"]  # type: ignore[attr-defined]
        self.eval_rng.bit_generator.state = state["eval_rng"]
        self.env_steps = int(state["env_steps"])
        self.episodes = int(state["episodes"])
        self.test_success = float(state["test_success"])
        self.last_eval_steps = int(state["last_eval_steps"])
        self.next_checkpoint = int(state["next_checkpoint"])
        self.tally = EpochTally.from_state(state["tally"])
        self.seconds_before = float(state["wall_seconds"])
        self._started = time.perf_counter()
        self.history = [EpochMetrics.from_row(row) for row in state["history"]]
        self._saved_at = (self.env_steps, self.learner.updates, self.last_eval_steps)
        # The curriculum state is a pure function of the strategy's, and both it and the policy were current
        # when the checkpoint was taken.
        self.curriculum = self.strategy.state()

    def resume(self, path: Path) -> None:
        """Continue from the checkpoint file `path` (a run folder's checkpoints/resume.pt)."""
        try:
            self.load_state_dict(load_checkpoint(path))
        except (KeyError, ValueError, TypeError) as error:
            raise ValueError(f"cannot resume from {path}: {error}") from error

    def close(self) -> None:
        for env in [*self.envs, self.eval_env]:
            env.close()
