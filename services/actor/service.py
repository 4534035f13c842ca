"""`dcrl actor --n N`: N rollout processes, each playing whole episodes with the newest policy and curriculum.

Each process waits for the learner's weights (asking the `latest` queryables first, so a late joiner starts at once),
then loops: adopt the newest weights and curriculum, wait for a credit, play one episode, publish it. The credit
window (see protocol/README.md, `credits`) pauses an actor that runs ahead of the learner's samples-per-insert ratio,
so its episodes are never dropped.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass

import numpy as np
import torch

from dcrl.core import seeding
from dcrl.core.agent.goals import make_goal_selector
from dcrl.core.agent.policy import Policy, weight_templates
from dcrl.core.agent.rollout import ExplorationNoise, run_episode
from dcrl.core.config import RunConfig
from dcrl.core.data import CurriculumState, PolicySnapshot
from dcrl.core.envs import make_env
from dcrl.core.logs import configure_logging
from dcrl.core.signals import install_stop_handlers
from dcrl.core.strategies import strategy_parts
from dcrl.protocol import (
    EPISODE_QOS,
    Credits,
    Keys,
    decode_credits,
    decode_curriculum,
    decode_policy,
    encode_episode,
)
from dcrl.protocol.session import SessionConfig, SessionError
from dcrl.services.actor.following import MAX_CLOCK_SKEW_MS, Verdict, policy_verdict
from dcrl.services.runtime import (
    PARENT_PID_VARIABLE,
    Recall,
    ServiceRuntime,
    install_signal_handlers,
)
from dcrl.services.supervisor import ChildProcess, RestartPolicy, SpawnedProcess, Starter, Supervisor

log = logging.getLogger("dcrl.actor")

CREDIT_WINDOW = 2
"""Episodes published but not yet inserted by the learner before this actor pauses (protocol README, `credits`)."""
LOST_AFTER_SECONDS = 10.0
"""An episode the learner has not received this long after it was sent (while its credits keep coming) is lost."""


class CreditWindow:
    """This actor's episodes in flight to the learner, from the learner's `credits` messages.

    In flight: published but not yet received by the learner, plus received but held back by its samples-per-insert
    limiter (`pending`). Sequence numbers make a lost episode visible: once the learner has received episode n,
    every earlier one it has not received is lost, not in flight. An episode that is the last one sent and never
    arrives is written off when a credits message sent `lost_after` seconds after it still lacks it, so a lost
    episode never stalls the actor for good (and a learner that is busy evaluating sends no credits meanwhile).
    """

    def __init__(self, actor_id: int, window: int, lost_after: float) -> None:
        self.actor_id = actor_id
        self.window = window
        self.lost_after = lost_after
        self.sequence = 0  # of the last episode published; the first is 1
        self.written_off = 0  # episodes never received by the learner that this actor stopped waiting for
        self._published_at: dict[int, float] = {}  # sequence -> time, of episodes not known to be received
        self._incarnation: int | None = None
        self._received = 0  # highest sequence the current learner incarnation has received (or written off)
        self._pending = 0

    def next_sequence(self) -> int:
        return self.sequence + 1

    def record_published(self, now: float) -> None:
        self.sequence += 1
        self._published_at[self.sequence] = now

    def update(self, credits: Credits, now: float) -> None:
        if credits.learner_incarnation != self._incarnation:
            # A new (or restarted) learner: what it has not received of ours is not in flight to it.
            self._incarnation = credits.learner_incarnation
            self._received, self._pending = self.sequence, 0
            self._published_at.clear()
        received = credits.received.get(self.actor_id)
        # A sequence above ours is from an earlier run of this actor id: the learner restarts its count at ours.
        if received is not None and received <= self.sequence:
            self._received = max(self._received, received)
            self._pending = credits.pending.get(self.actor_id, 0)
        for sequence in [s for s in self._published_at if s <= self._received]:
            del self._published_at[sequence]
        overdue = [s for s, sent in self._published_at.items() if now - sent > self.lost_after]
        if overdue:
            log.warning("actor %d: %d episodes never reached the learner in %.0f s; writing them off",
                        self.actor_id, len(overdue), self.lost_after)  # fmt: skip
            self.written_off += len(overdue)
            self._received = max(overdue)
            for sequence in [s for s in self._published_at if s <= self._received]:
                del self._published_at[sequence]

    @property
    def in_flight(self) -> int:
        return self.sequence - self._received + self._pending

    @property
    def open(self) -> bool:
        return self.in_flight < self.window


@dataclass
class ActorCounters:
    episodes: int = 0
    env_steps: int = 0
    successes: int = 0
    waited_seconds: float = 0.0


class ActorService:
    def __init__(self, config: RunConfig, runtime: ServiceRuntime, actor_id: int, restarted: bool = False) -> None:
        self.config = config
        self.restarted = restarted  # its group's supervisor started it in place of a crashed one (status `restarted`)
        self.runtime = runtime
        self.keys: Keys = runtime.keys
        self.actor_id = actor_id
        self.task = config.task
        self.env = make_env(self.task.env_id)
        self.rng = seeding.actor_rng(config.seed, actor_id)
        self.reset_seed: int | None = seeding.actor_env_seed(config.seed, actor_id)
        self.noise = ExplorationNoise.from_config(config)
        self.template, self.critic_template = weight_templates(
            self.task, config.ddpg, strategy_parts(config.curriculum.strategy).needs_critic
        )
        self.goal_selector = make_goal_selector(config)
        self.weights = runtime.latest_slot()
        self.curriculum_updates = runtime.latest_slot()
        self.credit_updates = runtime.latest_slot()
        self.credits = CreditWindow(actor_id, CREDIT_WINDOW, LOST_AFTER_SECONDS)
        self.policy: Policy | None = None
        self.policy_order: tuple[int, int] = (-1, -1)  # (incarnation, version) of the policy in use
        self.policies_kept_over = 0  # valid policies not followed: older, or not the live learner's (`following`)
        self.curriculum: CurriculumState | None = None
        self.curriculum_recall = Recall()  # asks `latest/curriculum` after a departure, until a state arrives
        self.counters = ActorCounters()

    def declare(self) -> None:
        runtime, keys = self.runtime, self.keys
        self.publisher = runtime.declare_publisher(keys.episodes(self.actor_id), EPISODE_QOS)
        runtime.subscribe(keys.policy, self.weights.callback)
        runtime.subscribe(keys.curriculum, self.curriculum_updates.callback)
        runtime.subscribe(keys.credits, self.credit_updates.callback)
        self.curriculum_departures = runtime.watch_departures("curriculum")
        self.learners = runtime.watch_learner_incarnations()

    def ask_for_latest(self) -> None:
        """A late joiner's one query: the newest weights and curriculum, without waiting for the next broadcast."""
        for reply in self.runtime.query_latest(self.keys.latest_query, timeout=1.0):
            if reply.key == self.keys.latest_policy:
                self.weights.put(reply)
            elif reply.key == self.keys.latest_curriculum:
                self.curriculum_updates.put(reply)

    def adopt_updates(self) -> None:
        rejections = self.runtime.rejections
        message = self.weights.take()
        if message is not None:
            snapshot = rejections.decode(
                lambda payload: decode_policy(payload, self.task, self.template, self.critic_template), message
            )
            if snapshot is not None:
                self.consider(snapshot, message.key)
        if self.curriculum_departures.take():
            self.curriculum_recall.departed(time.monotonic())
            if self.curriculum is not None:
                # Its goals may be stale by the time it returns: pursue the task's own goals until it is back.
                log.warning("actor %d: the curriculum is gone; pursuing the task's goals until it returns",
                            self.actor_id)  # fmt: skip
                self.curriculum = None
        if self.curriculum_recall.due(time.monotonic()):
            # It may never have left (this actor lost its link to the router): its state at once, if it is there.
            for reply in self.runtime.query_latest(self.keys.latest_curriculum, timeout=1.0):
                self.curriculum_updates.put(reply)
        message = self.curriculum_updates.take()
        if message is not None:
            state = rejections.decode(lambda payload: decode_curriculum(payload, self.task), message)
            if state is not None:
                self.curriculum = state
                self.curriculum_recall.arrived()
        message = self.credit_updates.take()
        if message is not None:
            credits = rejections.decode(decode_credits, message)
            if credits is not None:
                self.credits.update(credits, time.monotonic())

    def consider(self, snapshot: PolicySnapshot, key: str) -> None:
        """Follow `snapshot` if `following.policy_verdict` says so; refuse one from the future as a rejection."""
        now_ms = time.time_ns() // 1_000_000
        verdict = policy_verdict(snapshot.order, self.policy_order, self.learners.live(), now_ms)
        if verdict is Verdict.FOLLOW:
            self.policy = Policy.from_snapshot(snapshot, self.task, self.config.ddpg)
            self.policy_order = snapshot.order
        elif verdict is Verdict.FUTURE:
            ahead = (snapshot.incarnation - now_ms) / 1000.0
            self.runtime.rejections.reject(
                key,
                "IncarnationInTheFuture",
                f"policy incarnation {snapshot.incarnation} is {ahead:.0f} s ahead of this machine's clock (at most "
                f"{MAX_CLOCK_SKEW_MS / 1000:.0f} s allowed): a forged policy, or the learner's clock is wrong; "
                "synchronize the machines' clocks (NTP)",
            )
        else:
            self.policies_kept_over += 1

    def wait_for_policy(self) -> bool:
        next_query = 0.0
        while self.policy is None and not self.runtime.should_stop():
            if time.monotonic() >= next_query:
                self.ask_for_latest()
                next_query = time.monotonic() + 1.0
            self.adopt_updates()
            self.runtime.publish_status(self.status())
            time.sleep(0.02)
        return self.policy is not None

    def wait_for_credit(self) -> bool:
        started = time.perf_counter()
        while not self.credits.open and not self.runtime.should_stop():
            time.sleep(0.002)
            self.adopt_updates()
            self.runtime.publish_status(self.status())
        self.counters.waited_seconds += time.perf_counter() - started
        return self.credits.open

    def play_one(self) -> None:
        assert self.policy is not None
        episode = run_episode(
            self.env,
            self.policy,
            self.rng,
            self.noise,
            self.curriculum,
            self.goal_selector,
            actor_id=self.actor_id,
            reset_seed=self.reset_seed,
        )
        self.reset_seed = None
        episode = dataclasses.replace(
            episode, sequence=self.credits.next_sequence(), policy_incarnation=self.policy_order[0]
        )
        self.publisher.put(encode_episode(episode))
        self.credits.record_published(time.monotonic())
        self.counters.episodes += 1
        self.counters.env_steps += episode.length
        self.counters.successes += int(episode.success)

    def status(self) -> dict[str, float]:
        return {
            "episodes": float(self.counters.episodes),
            "env_steps": float(self.counters.env_steps),
            "successes": float(self.counters.successes),
            "policy_version": float(self.policy.version if self.policy else -1),
            "curriculum_version": float(self.curriculum.version if self.curriculum else -1),
            "epsilon": self.curriculum.epsilon if self.curriculum else 0.0,
            "in_flight": float(self.credits.in_flight),
            "episodes_written_off": float(self.credits.written_off),
            "learner_incarnation": float(self.policy_order[0]),
            "policies_kept_over": float(self.policies_kept_over),
            "waited_seconds": self.counters.waited_seconds,
            "restarted": float(self.restarted),
        }

    def run(self) -> None:
        self.declare()
        if not self.wait_for_policy():
            return
        while not self.runtime.should_stop():
            self.adopt_updates()
            if not self.wait_for_credit():
                break
            self.play_one()
            self.runtime.publish_status(self.status())
        self.runtime.publish_status(self.status(), force=True)

    def close(self) -> None:
        self.env.close()


def actor_process(
    config_data: dict, session: SessionConfig, run: str, actor_id: int, log_level: str, restarted: bool = False
) -> None:
    """Entry point of one spawned actor process (`restarted`: in place of a crashed one)."""
    os.setsid()  # a process group of its own, so the supervisor's signals reach it and whatever it starts
    configure_logging(log_level)
    torch.set_num_threads(1)
    config = RunConfig.from_dict(config_data)
    try:
        with ServiceRuntime("actor", str(actor_id), Keys(run), session) as runtime:
            install_signal_handlers(runtime.request_stop)
            service = ActorService(config, runtime, actor_id, restarted)
            try:
                service.run()
            finally:
                service.close()
    except SessionError as error:  # only opening the session raises it (the router went away meanwhile)
        # One line, not a traceback per process; the exit code tells the supervisor it failed.
        log.error("actor %d: %s", actor_id, error)
        raise SystemExit(2) from None


def run_actor_group(
    config: RunConfig, session: SessionConfig, run: str, count: int, first_id: int, log_level: str
) -> int:
    """Run `count` actor processes under the supervisor until each has finished; a crashed one is restarted.

    The processes are spawned (a forked child of a Zenoh process hangs). A restarted actor takes a fresh random id,
    and with it a fresh seed stream, so it does not replay the episodes its predecessor played. The exit code is 1
    if the supervisor gave up on an actor (it kept crashing), else 0.
    """
    context = multiprocessing.get_context("spawn")
    launcher_pid = os.environ.get(PARENT_PID_VARIABLE)
    os.environ[PARENT_PID_VARIABLE] = str(os.getpid())  # the children stop if this process dies
    supervisor = Supervisor(RestartPolicy())

    def starter(actor_id: int) -> Starter:
        def start(restarts: int) -> ChildProcess:
            chosen = actor_id if restarts == 0 else random_actor_id()
            process = context.Process(
                target=actor_process,
                args=(config.to_dict(), session, run, chosen, log_level, restarts > 0),
                name=f"dcrl-actor-{chosen}",
            )
            process.start()
            return SpawnedProcess(process)

        return start

    for index in range(count):
        supervisor.add(f"actor {first_id + index}", starter(first_id + index))
    stop_signal: list[int] = []
    install_stop_handlers(stop_signal.append)  # for the life of the `dcrl actor` process: nothing to restore
    supervisor.start_all()
    while not supervisor.all_exited and not stop_signal:
        time.sleep(0.2)
        for event in supervisor.poll():
            log.warning("%s %s: %s", event.child, event.what, event.detail)
        if launcher_pid is not None and os.getppid() != int(launcher_pid):
            log.error("the launching process is gone: stopping the actors")
            stop_signal.append(signal.SIGTERM)
    if stop_signal:
        supervisor.signal_all(stop_signal[0])
    supervisor.stop(timeout=10.0)
    if supervisor.failed:
        log.error("actor processes failed for good: %s", ", ".join(supervisor.failed))
    return 1 if supervisor.failed else 0


def random_actor_id() -> int:
    """An actor id for replicas started without --first-id (compose's scaled actors): unlikely to collide."""
    return int(np.random.default_rng().integers(1_000_000, 2**31))
