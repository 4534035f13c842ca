"""`dcrl learner`: the Learner behind Zenoh.

It takes episodes from every actor, inserts them only as fast as the samples-per-insert limiter allows (an episode
that must wait stays in the bounded inbox, and the actors' credit windows pause them, so nothing is dropped and the
ratio never drifts), trains, broadcasts weights every `broadcast_every_updates` updates, evaluates the deterministic
policy after every epoch of env steps, and writes the run folder (metrics, TensorBoard, checkpoints).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import torch

from dcrl.agent.policy import Policy
from dcrl.agent.rollout import evaluate
from dcrl.checkpoint import save_atomically
from dcrl.config import RunConfig
from dcrl.data import CurriculumState, PolicySnapshot, TestResult
from dcrl.envs import make_env, make_reward_function
from dcrl.protocol import (
    CURRICULUM_QOS,
    METRICS_QOS,
    POLICY_QOS,
    TEST_RESULT_QOS,
    Keys,
    Metrics,
    ProtocolError,
    decode_curriculum,
    decode_episode,
    encode_credits,
    encode_metrics,
    encode_policy,
    encode_test_result,
)
from dcrl.runs import LEARNER_CHECKPOINT, EpochMetrics, EpochTally, RunFolder, next_evaluation
from dcrl.seeding import evaluation_env_seed, evaluation_rng
from dcrl.services.runtime import KeyedInbox, Received, ServiceRuntime

from .learner import Learner
from .ledger import MAX_ACTORS, EpisodeLedger
from .rate_limiter import run_rate_limiter

log = logging.getLogger("dcrl.learner")

LEARNER_SERVICE_CHECKPOINT_FORMAT = 1


class LearnerService:
    def __init__(self, config: RunConfig, runtime: ServiceRuntime, run: RunFolder | None) -> None:
        self.config = config
        self.runtime = runtime
        self.run_folder = run
        self.keys: Keys = runtime.keys
        self.task = config.task
        self.learner = Learner(config, make_reward_function(self.task.env_id))
        self.limiter = run_rate_limiter(config)
        # One queue per actor key, read in turn, and one ledger queue per actor: a flood on one key drops only
        # that key's messages, and the sequence numbers in the credits let the actors recover from the loss.
        self.episodes = KeyedInbox("learner episodes", capacity_per_key=64, max_keys=MAX_ACTORS)
        self.ledger = EpisodeLedger()
        self.curriculum_updates = runtime.latest_slot()
        # This start of the learner: its snapshots supersede any earlier start's, whatever their versions.
        self.incarnation = time.time_ns() // 1_000_000
        self.env_steps = 0
        self.episodes_inserted = 0
        self.curriculum: CurriculumState | None = None
        self.eval_env = make_env(self.task.env_id)
        self.eval_env.reset(seed=evaluation_env_seed(config.seed))
        self.eval_rng = evaluation_rng(config.seed)
        self.test_success = 0.0
        self.tally = EpochTally()
        self.last_eval_steps = -1
        self.next_checkpoint = config.schedule.checkpoint_every_env_steps
        self._saved_at: tuple[int, int, int] | None = None
        self.started = time.perf_counter()
        self._credits_sent = 0.0
        self.last_insert = time.monotonic()
        self._stall_warned = 0.0

    # --- wiring ----------------------------------------------------------------------------------------------------

    def declare(self) -> None:
        runtime, keys = self.runtime, self.keys
        self.policy_publisher = runtime.declare_publisher(keys.policy, POLICY_QOS)
        self.credits_publisher = runtime.declare_publisher(keys.credits, CURRICULUM_QOS)
        self.test_publisher = runtime.declare_publisher(keys.test_results, TEST_RESULT_QOS)
        self.metrics_publisher = runtime.declare_publisher(keys.metrics(runtime.service, runtime.instance), METRICS_QOS)
        runtime.subscribe(keys.all_episodes, self.episodes.callback)
        runtime.subscribe(keys.curriculum, self.curriculum_updates.callback)
        self.curriculum_departures = runtime.watch_departures("curriculum")
        self.snapshot_payload: bytes | None = None
        runtime.serve_latest(keys.latest_policy, lambda: self.snapshot_payload)
        for reply in runtime.query_latest(keys.latest_curriculum, timeout=1.0):
            self.curriculum_updates.put(reply)
        self.broadcast(self.learner.snapshot())

    def broadcast(self, snapshot: PolicySnapshot) -> None:
        snapshot = dataclasses.replace(snapshot, incarnation=self.incarnation)
        self.snapshot = snapshot
        self.snapshot_payload = encode_policy(snapshot)
        self.policy_publisher.put(self.snapshot_payload)

    # --- one pass of the loop --------------------------------------------------------------------------------------

    def receive(self, wait: float) -> None:
        """Move arrived episodes into the pending queue, validated; block up to `wait` s when there is nothing to do."""
        message = self.episodes.get(timeout=wait) if wait > 0 else None
        if message is not None:
            self._accept(message)
        self.drain_episodes()
        if self.curriculum_departures.take() and self.curriculum is not None:
            # No augmentation with goals the curriculum may no longer hold; the next state it publishes restores it.
            log.warning("the curriculum is gone: no transition augmentation until it returns")
            self.curriculum = None
            self.learner.set_augmentation_goals(np.zeros((0, self.task.goal_dim), np.float32))
        update = self.curriculum_updates.take()
        if update is not None:
            state = self.runtime.rejections.decode(lambda payload: decode_curriculum(payload, self.task), update)
            if state is not None:
                self.curriculum = state
                self.learner.set_augmentation_goals(state.augmentation_goals)

    def _accept(self, message: Received) -> None:
        try:
            actor_id = self.keys.actor_id_of(message.key)
        except ProtocolError as error:
            self.runtime.rejections.reject(message.key, type(error).__name__, str(error))
            return
        episode = self.runtime.rejections.decode(lambda payload: decode_episode(payload, self.task), message)
        if episode is None:
            return
        if episode.actor_id != actor_id or episode.length != self.task.max_episode_steps:
            detail = f"claims actor {episode.actor_id} and {episode.length} steps; the replay takes whole episodes"
            self.runtime.rejections.reject(message.key, "EpisodeMismatch", detail)
            return
        self.ledger.receive(episode, time.monotonic())

    def insert_allowed(self) -> bool:
        """Insert pending episodes while the limiter allows; True if any was inserted."""
        inserted_any = False
        # An epoch's evaluation sees exactly its env steps: later episodes wait until it is done.
        while (
            self.ledger.peek() is not None
            and self.env_steps < self.next_eval
            and self.limiter.can_insert(self.task.max_episode_steps)
        ):
            episode = self.ledger.pop()
            self.learner.add_episode(episode)
            self.limiter.insert(episode.length)
            same_learner = episode.policy_incarnation == self.incarnation
            lag = self.snapshot.version - episode.policy_version if same_learner else None
            self.tally.add_episode(episode.success, episode.exploration, lag)
            self.env_steps += episode.length
            self.episodes_inserted += 1
            self.last_insert = time.monotonic()
            inserted_any = True
        if inserted_any or time.monotonic() - self._credits_sent > 1.0:
            self.send_credits()
        return inserted_any

    def drain_episodes(self) -> None:
        message = self.episodes.get_nowait()
        while message is not None:
            self._accept(message)
            message = self.episodes.get_nowait()

    def send_credits(self) -> None:
        # Everything that arrived is in the ledger first: after a long evaluation the inbox holds episodes that the
        # actors would otherwise take for lost.
        self.drain_episodes()
        self._credits_sent = time.monotonic()
        self.credits_publisher.put(encode_credits(self.ledger.credits(self.incarnation, self._credits_sent)))

    def train_allowed(self, max_updates: int) -> int:
        """Up to max_updates of the updates the inserted transitions are owed; returns how many were done.

        Never ahead of the samples-per-insert line, exactly as the serial trainer: when the actors lag, the learner
        waits, so a learning curve in env steps does not depend on which side is faster.
        """
        batch = self.config.ddpg.batch_size
        every = self.config.schedule.broadcast_every_updates
        done = 0
        while done < max_updates and (owed := self.limiter.updates_owed(batch)) > 0:
            # Updates in bulk (one host synchronization each), a bulk ending at the next broadcast at the latest.
            bulk = min(owed, max_updates - done, every - self.learner.updates % every)
            metrics = self.learner.update_many(bulk)
            self.tally.add_update(metrics.critic_loss, metrics.actor_loss, metrics.mean_q, metrics.updates)
            self.limiter.sample(bulk * batch)
            done += bulk
            if self.learner.updates % every == 0:
                self.broadcast(self.learner.snapshot())
        return done

    def evaluate(self) -> EpochMetrics:
        # The epoch's policy is the learner's current one (as in the serial trainer): broadcast it, then test it.
        self.broadcast(self.learner.snapshot())
        policy = Policy.from_snapshot(self.snapshot, self.task, self.config.ddpg)
        episodes = self.config.schedule.eval_episodes
        self.test_success = evaluate(self.eval_env, policy, episodes, self.eval_rng)
        self.test_publisher.put(
            encode_test_result(TestResult(self.env_steps, self.test_success, episodes, self.snapshot.version))
        )
        metrics = self.tally.close(
            self.env_steps,
            self.episodes_inserted,
            self.learner.updates,
            time.perf_counter() - self.started,
            self.test_success,
            self.curriculum.epsilon if self.curriculum is not None else 0.0,
        )
        self.last_eval_steps = self.env_steps
        self.tally = EpochTally()
        if self.run_folder is not None:
            self.run_folder.log_epoch(metrics)
        values = {name: float(value) for name, value in dataclasses.asdict(metrics).items() if name != "env_steps"}
        self.metrics_publisher.put(
            encode_metrics(Metrics(self.runtime.service, self.runtime.instance, self.env_steps, values))
        )
        log.info("epoch at %d env steps: test success %.2f", self.env_steps, self.test_success)
        return metrics

    @property
    def next_eval(self) -> int:
        schedule = self.config.schedule
        return next_evaluation(self.last_eval_steps, schedule.eval_every_env_steps, schedule.total_env_steps)

    def status(self) -> dict[str, float]:
        return {
            "env_steps": float(self.env_steps),
            "episodes": float(self.episodes_inserted),
            "updates": float(self.learner.updates),
            "samples_per_insert": self.limiter.samples / max(self.limiter.inserts, 1),
            "policy_version": float(self.snapshot.version),
            "policy_lag": self.tally.mean_policy_lag,
            "test_success": self.test_success,
            "epsilon": self.curriculum.epsilon if self.curriculum is not None else 0.0,
            "pending_episodes": float(self.ledger.pending_count() + len(self.episodes)),
            "overflowed": float(self.episodes.overflowed + self.ledger.overflowed),
            "episodes_lost": float(self.ledger.lost),
            "stalled_seconds": self.stalled_seconds(),
            "incarnation": float(self.incarnation),
            "total_env_steps": float(self.config.schedule.total_env_steps),
        }

    def stalled_seconds(self) -> float:
        """Seconds without an inserted env step, once that exceeds `stall_after_seconds` (else 0: not stalled).

        Waiting on the actors is normal for a moment; for minutes it means they are gone or their episodes are lost.
        While an evaluation or the limiter holds the episodes back, the learner is busy, not stalled.
        """
        idle = time.monotonic() - self.last_insert
        waiting_for_actors = self.ledger.peek() is None
        return idle if waiting_for_actors and idle > self.config.schedule.stall_after_seconds else 0.0

    def warn_if_stalled(self) -> None:
        stalled = self.stalled_seconds()
        if stalled and time.monotonic() - self._stall_warned > 30.0:
            self._stall_warned = time.monotonic()
            log.error(
                "STALLED: no episode inserted for %.0f s at %d of %d env steps (episodes lost so far: %d, "
                "overflowed: %d); are the actors running and on this run's network?",
                stalled, self.env_steps, self.config.schedule.total_env_steps, self.ledger.lost,
                self.episodes.overflowed + self.ledger.overflowed,
            )  # fmt: skip

    # --- the loop --------------------------------------------------------------------------------------------------

    def done(self) -> bool:
        """The budget is spent and evaluated, or an evaluation reached stop_at_test_success."""
        target = self.config.schedule.stop_at_test_success
        reached = target is not None and self.last_eval_steps >= 0 and self.test_success >= target
        budget = self.config.schedule.total_env_steps
        return (self.env_steps >= budget and self.last_eval_steps == self.env_steps) or reached

    def done_reason(self) -> str:
        if self.env_steps >= self.config.schedule.total_env_steps:
            return f"total_env_steps {self.config.schedule.total_env_steps} reached"
        return f"test success {self.test_success:.2f} reached stop_at_test_success"

    def run_until_done(self) -> None:
        schedule = self.config.schedule
        batch = self.config.ddpg.batch_size
        while not self.runtime.should_stop() and not self.done():
            inserted = self.insert_allowed()
            trained = self.train_allowed(max_updates=8)
            # Nothing to do means the actors are behind: wait for an episode instead of spinning.
            self.receive(wait=0.0 if inserted or trained else 0.02)
            if self.env_steps >= self.next_eval and self.limiter.updates_owed(batch) == 0:
                self.evaluate()
                self.save_resume_checkpoint()
            if self.run_folder is not None and self.env_steps >= self.next_checkpoint:
                self.next_checkpoint += schedule.checkpoint_every_env_steps
                self.learner.save(self.run_folder.checkpoint_path(self.env_steps), include_replay=False)
            self.warn_if_stalled()
            self.runtime.publish_status(self.status())
        if self.done():
            self.broadcast(self.learner.snapshot())
            self.runtime.publish_status(self.status(), force=True)
            self.runtime.publish_stop(self.done_reason())
        self.save_resume_checkpoint()

    # --- resume ----------------------------------------------------------------------------------------------------

    def save_resume_checkpoint(self) -> None:
        """The whole learner (replay included) and every counter, so `dcrl learner --resume` continues the run.

        Episodes waiting in the inbox are not saved: they were never inserted, so no counter has seen them.
        """
        moment = (self.env_steps, self.learner.updates, self.last_eval_steps)
        if self.run_folder is not None and moment != self._saved_at:  # the replay is big: never write it twice
            save_atomically(self.state_dict(), self.run_folder.checkpoints / LEARNER_CHECKPOINT)
            self._saved_at = moment

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": LEARNER_SERVICE_CHECKPOINT_FORMAT,
            "learner": self.learner.state_dict(include_replay=True),
            "limiter": self.limiter.state_dict(),
            "env_steps": self.env_steps,
            "episodes_inserted": self.episodes_inserted,
            "test_success": self.test_success,
            "last_eval_steps": self.last_eval_steps,
            "next_checkpoint": self.next_checkpoint,
            "tally": self.tally.state_dict(),
            "eval_env_rng": self.eval_env.unwrapped.np_random.bit_generator.state,  # type: ignore[attr-defined]
            "eval_rng": self.eval_rng.bit_generator.state,
            "wall_seconds": time.perf_counter() - self.started,
            "incarnation": self.incarnation,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from `state_dict`, before `declare`: the first broadcast then carries the next policy version."""
        if state.get("format") != LEARNER_SERVICE_CHECKPOINT_FORMAT:
            raise ValueError(f"not a learner-service checkpoint of format {LEARNER_SERVICE_CHECKPOINT_FORMAT}")
        self.learner.load_state_dict(state["learner"])
        self.limiter.load_state_dict(state["limiter"])
        self.env_steps = int(state["env_steps"])
        self.episodes_inserted = int(state["episodes_inserted"])
        self.test_success = float(state["test_success"])
        self.last_eval_steps = int(state["last_eval_steps"])
        self.next_checkpoint = int(state["next_checkpoint"])
        self.tally = EpochTally.from_state(state["tally"])
        self.eval_env.unwrapped.np_random.bit_generator.state = state["eval_env_rng"]  # type: ignore[attr-defined]
        self.eval_rng.bit_generator.state = state["eval_rng"]
        self.started = time.perf_counter() - float(state["wall_seconds"])
        # Later than the checkpoint's even if this machine's clock is behind the one that wrote it.
        self.incarnation = max(self.incarnation, int(state.get("incarnation", 0)) + 1)
        self._saved_at = (self.env_steps, self.learner.updates, self.last_eval_steps)

    def close(self) -> None:
        self.eval_env.close()


def run_learner(
    config: RunConfig, runtime: ServiceRuntime, run: RunFolder | None, resume_state: dict[str, Any] | None = None
) -> None:
    """Serve the learner until the run is done or stopped; with `resume_state` (its checkpoint), continue the run."""
    config = config.resolved()  # automatic torch threads and device become concrete here
    assert config.torch_threads is not None
    torch.set_num_threads(config.torch_threads)
    service = LearnerService(config, runtime, run)
    try:
        if resume_state is not None:
            service.load_state_dict(resume_state)
            log.info("resumed at %d env steps, policy version %d", service.env_steps, service.learner.snapshots_taken)
        service.declare()
        # At once, so a learner that crashes before its first epoch can be restarted from a checkpoint too.
        service.save_resume_checkpoint()
        service.run_until_done()
    finally:
        service.close()
