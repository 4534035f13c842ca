"""`dcrl learner`: the training loop behind Zenoh.

The loop (`TrainingLoop`: learner, limiter, tally, evaluation schedule, stop rule, resume state) is the serial
trainer's; this service feeds it from the network. It takes episodes from every actor, inserts them only as fast as
`may_insert` allows (an episode that must wait stays in the bounded inbox, and the actors' credit windows pause
them, so nothing is dropped and the ratio never drifts), trains the updates owed in bulks that end at each
broadcast of weights (every `broadcast_every_updates` updates), evaluates after every epoch of env steps, and
publishes what the other services need: weights, credits, test results, metrics, status and the stop.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import torch

from dcrl.core.agent.policy import Policy
from dcrl.core.config import RunConfig
from dcrl.core.data import CurriculumState, PolicySnapshot, TestResult
from dcrl.core.metrics import EpochMetrics
from dcrl.core.runs import LEARNER_CHECKPOINT, RunFolder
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
from dcrl.services.runtime import KeyedInbox, Recall, Received, ServiceRuntime

from .ledger import MAX_ACTORS, EpisodeLedger
from .loop import TrainingLoop

log = logging.getLogger("dcrl.learner")

LEARNER_SERVICE_CHECKPOINT_FORMAT = 2
"""2: the loop's counters under the serial trainer's names (format 1 named the episode count `episodes_inserted`)."""


class LearnerService:
    def __init__(self, config: RunConfig, runtime: ServiceRuntime, run: RunFolder | None) -> None:
        self.config = config
        self.runtime = runtime
        self.keys: Keys = runtime.keys
        self.task = config.task
        self.loop = TrainingLoop(config, run)
        # One queue per actor key, read in turn, and one ledger queue per actor: a flood on one key drops only
        # that key's messages, and the sequence numbers in the credits let the actors recover from the loss.
        self.episodes = KeyedInbox("learner episodes", capacity_per_key=64, max_keys=MAX_ACTORS)
        self.ledger = EpisodeLedger()
        self.curriculum_updates = runtime.latest_slot()
        # This start of the learner: its snapshots supersede any earlier start's, whatever their versions.
        self.incarnation = time.time_ns() // 1_000_000
        self.curriculum: CurriculumState | None = None
        self.curriculum_recall = Recall()  # asks `latest/curriculum` after a departure, until a state arrives
        self._credits_sent = 0.0
        self.last_insert = time.monotonic()
        self._stall_warned = 0.0

    # --- wiring ----------------------------------------------------------------------------------------------------

    def declare(self) -> None:
        runtime, keys = self.runtime, self.keys
        # Before the first broadcast: the actors follow this incarnation's policies while its token is there.
        runtime.declare_token(keys.learner_incarnation(self.incarnation))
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
        self.broadcast(self.loop.learner.snapshot())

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
        if self.curriculum_departures.take():
            self.curriculum_recall.departed(time.monotonic())
            if self.curriculum is not None:
                # No augmentation with goals the curriculum may no longer hold; its next state restores it.
                log.warning("the curriculum is gone: no transition augmentation until it returns")
                self.curriculum = None
                self.loop.learner.set_augmentation_goals(np.zeros((0, self.task.goal_dim), np.float32))
        if self.curriculum_recall.due(time.monotonic()):
            # It may never have left (this learner lost its link to the router): its state at once, if it is there.
            for reply in self.runtime.query_latest(self.keys.latest_curriculum, timeout=0.5):
                self.curriculum_updates.put(reply)
        update = self.curriculum_updates.take()
        if update is not None:
            state = self.runtime.rejections.decode(lambda payload: decode_curriculum(payload, self.task), update)
            if state is not None:
                self.curriculum = state
                self.curriculum_recall.arrived()
                self.loop.learner.use_curriculum(state)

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
        """Insert pending episodes while the loop allows; True if any was inserted."""
        inserted_any = False
        while self.ledger.peek() is not None and self.loop.may_insert():
            episode = self.ledger.pop()
            # A lag between versions of another learner incarnation means nothing: it is not counted.
            same_learner = episode.policy_incarnation == self.incarnation
            self.loop.insert(episode, self.snapshot.version - episode.policy_version if same_learner else None)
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
        learner = self.loop.learner
        every = self.config.schedule.broadcast_every_updates
        done = 0
        while done < max_updates and (owed := self.loop.updates_owed) > 0:
            # Updates in bulk (one host synchronization each), a bulk ending at the next broadcast at the latest.
            bulk = min(owed, max_updates - done, every - learner.updates % every)
            self.loop.train(bulk)
            done += bulk
            if learner.updates % every == 0:
                self.broadcast(learner.snapshot())
        return done

    def evaluate(self) -> EpochMetrics:
        # The epoch's policy is the learner's current one (as in the serial trainer): broadcast it, then test it.
        loop = self.loop
        self.broadcast(loop.learner.snapshot())
        test_success = loop.test(Policy.from_snapshot(self.snapshot, self.task, self.config.ddpg))
        episodes = self.config.schedule.eval_episodes
        self.test_publisher.put(
            encode_test_result(TestResult(loop.env_steps, test_success, episodes, self.snapshot.version))
        )
        # The curriculum's epsilon as it last published it: the test result above has not reached it yet.
        metrics = loop.close_epoch(self.curriculum.epsilon if self.curriculum is not None else 0.0)
        values = {name: float(value) for name, value in dataclasses.asdict(metrics).items() if name != "env_steps"}
        self.metrics_publisher.put(
            encode_metrics(Metrics(self.runtime.service, self.runtime.instance, loop.env_steps, values))
        )
        log.info("epoch at %d env steps: test success %.2f", loop.env_steps, test_success)
        return metrics

    def status(self) -> dict[str, float]:
        loop = self.loop
        return {
            "env_steps": float(loop.env_steps),
            "episodes": float(loop.episodes),
            "updates": float(loop.learner.updates),
            "samples_per_insert": loop.limiter.samples / max(loop.limiter.inserts, 1),
            "policy_version": float(self.snapshot.version),
            "policy_lag": loop.tally.mean_policy_lag,
            "test_success": loop.test_success,
            "epsilon": self.curriculum.epsilon if self.curriculum is not None else 0.0,
            "curriculum_version": float(self.curriculum.version) if self.curriculum is not None else -1.0,
            "exploration_fraction": loop.tally.explorations / max(loop.tally.episodes, 1),
            "prioritized_episodes": float(loop.learner.prioritized_episodes),
            "pending_episodes": float(self.ledger.pending_count() + len(self.episodes)),
            "overflowed": float(self.episodes.overflowed + self.ledger.overflowed),
            "episodes_lost": float(self.ledger.lost),
            "stalled_seconds": self.stalled_seconds(),
            "incarnation": float(self.incarnation),
            "total_env_steps": float(self.config.schedule.total_env_steps),
            # The open epoch's mean critic loss, once it has an update (a status value must be finite).
            **({"critic_loss": loop.tally.critic_loss / loop.tally.updates} if loop.tally.updates else {}),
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
                stalled, self.loop.env_steps, self.config.schedule.total_env_steps, self.ledger.lost,
                self.episodes.overflowed + self.ledger.overflowed,
            )  # fmt: skip

    # --- the loop --------------------------------------------------------------------------------------------------

    def run_until_done(self) -> None:
        loop = self.loop
        while not self.runtime.should_stop() and not loop.finished:
            inserted = self.insert_allowed()
            trained = self.train_allowed(max_updates=8)
            # Nothing to do means the actors are behind: wait for an episode instead of spinning.
            self.receive(wait=0.0 if inserted or trained else 0.02)
            if loop.evaluation_due:
                self.evaluate()
                self.save_resume_checkpoint()
            elif loop.resume_checkpoint_due:  # between the epochs' checkpoints: a crash loses no more than this
                self.save_resume_checkpoint()
            loop.save_learner_checkpoint_if_due()
            self.warn_if_stalled()
            self.runtime.publish_status(self.status())
        if loop.finished:
            self.broadcast(loop.learner.snapshot())
            self.runtime.publish_status(self.status(), force=True)
            self.runtime.publish_stop(loop.finish_reason())
        self.save_resume_checkpoint()

    # --- resume ----------------------------------------------------------------------------------------------------

    def save_resume_checkpoint(self) -> None:
        """The loop's whole state (its replay as segment files beside it) and the incarnation, so
        `dcrl learner --resume` continues the run.

        Episodes waiting in the inbox are not saved: they were never inserted, so no counter has seen them.
        """
        self.loop.save_resume_checkpoint(LEARNER_CHECKPOINT, self.state_dict)

    def state_dict(self) -> dict[str, Any]:
        return {"format": LEARNER_SERVICE_CHECKPOINT_FORMAT, **self.loop.state_dict(), "incarnation": self.incarnation}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from `state_dict`, before `declare`: the first broadcast then carries the next policy version."""
        if state.get("format") == 1:  # written before the loop was shared: one counter had another name
            state = {**state, "format": LEARNER_SERVICE_CHECKPOINT_FORMAT, "episodes": state["episodes_inserted"]}
        if state.get("format") != LEARNER_SERVICE_CHECKPOINT_FORMAT:
            raise ValueError(f"not a learner-service checkpoint of format {LEARNER_SERVICE_CHECKPOINT_FORMAT} or 1")
        self.loop.load_state_dict(state)
        # Later than the checkpoint's even if this machine's clock is behind the one that wrote it.
        self.incarnation = max(self.incarnation, int(state.get("incarnation", 0)) + 1)

    def close(self) -> None:
        self.loop.close()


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
            loop = service.loop
            log.info("resumed at %d env steps, policy version %d", loop.env_steps, loop.learner.snapshots_taken)
        service.declare()
        # At once, so a learner that crashes before its first epoch can be restarted from a checkpoint too.
        service.save_resume_checkpoint()
        service.run_until_done()
    finally:
        service.close()
