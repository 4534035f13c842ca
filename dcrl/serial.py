"""`dcrl train --serial`: every component of a run in one process, without Zenoh.

For debugging, reproducible runs and tests. The distributed services wire the same classes: actors run
`run_episode`, the learner service drives `Learner` through the same samples-per-insert limiter, the curriculum
service feeds the same `GoalStrategy`. One round here is what the distributed system does concurrently: each actor
plays one episode, the episodes reach learner and curriculum, the learner catches up to the samples-per-insert ratio,
and the actors get the new weights and the new curriculum.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch

from dcrl import seeding
from dcrl.config import RunConfig
from dcrl.data import CurriculumState, Episode
from dcrl.envs import make_env, make_reward_function
from dcrl.runs import EpochMetrics, EpochTally, RunFolder
from dcrl.services.actor.policy import Policy
from dcrl.services.actor.rollout import ExplorationNoise, evaluate, run_episode
from dcrl.services.curriculum import make_goal_strategy
from dcrl.services.learner import Learner, run_rate_limiter


class SerialTrainer:
    def __init__(self, config: RunConfig, run: RunFolder | None = None) -> None:
        self.config = config.resolved(serial=True)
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
        self.env_steps = 0
        self.episodes = 0
        self.test_success = 0.0
        self.history: list[EpochMetrics] = []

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

    def run(
        self,
        on_epoch: Callable[[EpochMetrics], None] | None = None,
        stop_early: Callable[[], bool] | None = None,
    ) -> list[EpochMetrics]:
        """Train to the step budget, or until `stop_early()` says so after an epoch; the epochs' metrics."""
        schedule = self.config.schedule
        start = time.perf_counter()
        next_eval = schedule.eval_every_env_steps
        next_checkpoint = schedule.checkpoint_every_env_steps
        tally = EpochTally()
        while self.env_steps < schedule.total_env_steps:
            self.insert(self.collect_round(), tally)
            self.train(tally)
            if self.run_folder is not None and self.env_steps >= next_checkpoint:
                self.learner.save(self.run_folder.checkpoint_path(self.env_steps))
                next_checkpoint += schedule.checkpoint_every_env_steps
            if self.env_steps >= next_eval or self.env_steps >= schedule.total_env_steps:
                next_eval += schedule.eval_every_env_steps
                self.evaluate()
                metrics = tally.close(
                    self.env_steps,
                    self.episodes,
                    self.learner.updates,
                    time.perf_counter() - start,
                    self.test_success,
                    self.curriculum.epsilon,
                )
                tally = EpochTally()
                self.history.append(metrics)
                if self.run_folder is not None:
                    self.run_folder.log_epoch(metrics)
                if on_epoch is not None:
                    on_epoch(metrics)
                if stop_early is not None and stop_early():
                    break
                target = schedule.stop_at_test_success
                if target is not None and self.test_success >= target:
                    break
        if self.run_folder is not None:
            self.learner.save(self.run_folder.checkpoints / "latest.pt")
        return self.history

    def close(self) -> None:
        for env in [*self.envs, self.eval_env]:
            env.close()
