"""What a stranger on a plain router can publish: real services through `dcrl router`, the stranger a Zenoh client.

A plain router lets anyone put on any key (the secured one of test_security.py refuses it), so the receivers
themselves must not believe what cannot be true: a forged policy must not pin the actors, and forged test results
must not stall the curriculum.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from collections.abc import Callable

import numpy as np
import zenoh

from dcrl.core.agent.policy import weight_templates
from dcrl.core.config import RunConfig
from dcrl.core.data import NormalizerStats, PolicySnapshot
from dcrl.core.data import TestResult as Result
from dcrl.protocol import Keys, encode_episode, encode_policy, encode_test_result
from dcrl.services.actor.following import MAX_CLOCK_SKEW_MS, Verdict, live_learner, policy_verdict

from .harness import Monitor, ProcessOwner, Services, quick_config, single_worker
from .test_goal_scatter import reach_episode

NOW = 1_800_000_000_000  # ms since the epoch, a moment in 2027


# --- the rule ---------------------------------------------------------------------------------------------------------


def test_an_incarnation_further_ahead_than_the_clock_skew_is_refused():
    assert policy_verdict((2**62, 0), (-1, -1), set(), NOW) is Verdict.FUTURE
    assert policy_verdict((NOW + MAX_CLOCK_SKEW_MS + 1, 0), (-1, -1), set(), NOW) is Verdict.FUTURE
    assert policy_verdict((NOW + MAX_CLOCK_SKEW_MS, 0), (-1, -1), set(), NOW) is Verdict.FOLLOW
    assert live_learner({2**62, NOW - 5}, NOW) == NOW - 5  # a token from the future is no learner either


def test_the_live_learner_is_followed_whatever_order_another_policy_claimed():
    learner = NOW - 60_000
    # The live learner's policy in use: a later incarnation without a token does not replace it.
    assert policy_verdict((NOW, 10**9), (learner, 5), {learner}, NOW) is Verdict.KEEP
    # A stranger's policy in use (it came first): the live learner's next one replaces it, whatever its version.
    assert policy_verdict((learner, 6), (NOW, 10**9), {learner}, NOW) is Verdict.FOLLOW
    assert policy_verdict((learner, 6), (learner, 10**9), {learner}, NOW) is Verdict.FOLLOW
    # A restarted learner starts later than the old one, whose token may linger: the newest is the one followed.
    assert policy_verdict((learner + 1, 1), (learner, 50), {learner, learner + 1}, NOW) is Verdict.FOLLOW
    assert policy_verdict((learner, 51), (learner + 1, 1), {learner, learner + 1}, NOW) is Verdict.KEEP
    # No token known: the order alone decides, as before.
    assert policy_verdict((learner, 6), (learner, 5), set(), NOW) is Verdict.FOLLOW
    assert policy_verdict((learner, 4), (learner, 5), set(), NOW) is Verdict.KEEP


def test_a_learner_incarnation_token_names_its_incarnation_and_no_other_key_does():
    keys = Keys("r")
    assert keys.learner_incarnation(NOW) == f"dcrl/r/presence/learner/incarnation-{NOW}"
    assert keys.incarnation_of(keys.learner_incarnation(NOW)) == NOW
    for other in (keys.presence("learner", "learner-12"), "dcrl/other/presence/learner/incarnation-5", keys.policy):
        assert keys.incarnation_of(other) is None
    assert zenoh.KeyExpr(keys.learner_presence).includes(zenoh.KeyExpr(keys.learner_incarnation(NOW)))


# --- through the services ---------------------------------------------------------------------------------------------


def fast_config() -> RunConfig:
    """FetchReach with frequent broadcasts and no evaluation in the test's time: only the policies matter here."""
    return quick_config(seed=5, eval_every_env_steps=1_000_000, eval_episodes=single_worker().schedule.eval_episodes)


def forged_policy(config: RunConfig, incarnation: int, version: int) -> bytes:
    """A valid policy message of the run's networks with all-zero weights, as the tester sent it."""
    task = config.task
    actor, _ = weight_templates(task, config.ddpg, with_critic=False)
    weights = {name: np.zeros(shape, np.float32) for name, shape in actor.items()}

    def stats(dim: int) -> NormalizerStats:
        return NormalizerStats(np.zeros(dim, np.float32), np.ones(dim, np.float32))

    snapshot = PolicySnapshot(version, weights, stats(task.observation_dim), stats(task.goal_dim), incarnation)
    return encode_policy(snapshot)


def test_a_forged_policy_never_pins_the_actors_and_a_restarted_learner_is_followed(processes: ProcessOwner, tmp_path):
    config = fast_config()
    services = Services(config, tmp_path, processes, router=True)
    services.start(actors=1)
    monitor = Monitor(services)
    assert monitor.session is not None
    policy_key = services.keys.policy

    def learner_incarnation() -> float | None:
        """The incarnation of the learner process running now (a killed one's last status stays in the monitor)."""
        return monitor.counter("learner", "incarnation", f"learner-{services.processes['learner'].pid}")

    def following_the_learner() -> bool:
        incarnation = learner_incarnation()
        return incarnation is not None and monitor.counter("actor", "learner_incarnation") == incarnation

    def counter(name: str) -> float:
        return monitor.counter("actor", name) or 0.0

    try:
        monitor.wait_for("the actor on the learner's weights", following_the_learner, 120, services)
        incarnation = int(learner_incarnation() or 0)

        def sent_until_counted(payload: bytes, name: str) -> Callable[[], bool]:
            """Puts the forged policy at every poll until the actor counts it: the actor keeps only the newest
            policy message, so the learner's next broadcast can supersede one copy before the actor takes it."""
            before = counter(name)

            def counted() -> bool:
                assert monitor.session is not None
                monitor.session.put(policy_key, payload)
                return counter(name) > before

            return counted

        # 1. The tester's message: an incarnation of 2**62 (year 146 million), refused and counted.
        refused = sent_until_counted(forged_policy(config, 2**62, 0), "rejected")
        monitor.wait_for("the forged policy refused", refused, 30, services)
        assert following_the_learner(), monitor.statuses

        # 2. A later incarnation within any clock skew, but no learner is there with it: not followed.
        kept_over = sent_until_counted(forged_policy(config, incarnation + 1, 10**9), "policies_kept_over")
        monitor.wait_for("the forged policy kept over", kept_over, 30, services)
        assert following_the_learner(), monitor.statuses

        # 3. The live learner's own incarnation with a version it will never reach: its next broadcasts win.
        version = monitor.counter("learner", "policy_version") or 0.0
        monitor.session.put(policy_key, forged_policy(config, incarnation, 10**9))
        monitor.wait_for(
            "the actor on the learner's newer broadcasts",
            lambda: version < counter("policy_version") < 10**9 and following_the_learner(),
            60,
            services,
        )

        # 4. The learner crashes; while none is there, a stranger's later incarnation takes the actor over ...
        os.killpg(services.processes["learner"].pid, signal.SIGKILL)
        services.processes["learner"].wait()
        ahead = time.time_ns() // 1_000_000 + 60_000

        def taken_over() -> bool:
            monitor.session.put(policy_key, forged_policy(config, ahead, 10**9))  # as often as it takes
            return counter("learner_incarnation") == ahead

        monitor.wait_for("the stranger's policy at the actor", taken_over, 60, services)
        # ... and the restarted learner (an incarnation a minute before the stranger's) is followed at once.
        services.spawn("learner", services.command("learner", "--run-dir", str(tmp_path), "--resume"))
        monitor.wait_for(
            "the actor on the restarted learner's weights",
            lambda: following_the_learner() and (learner_incarnation() or 0) > incarnation,
            120,
            services,
        )
    finally:
        monitor.close()
        codes = services.stop()
    assert set(codes.values()) == {0}, services.logs()


def test_forged_test_results_neither_stall_the_curriculum_nor_close_its_epochs(processes: ProcessOwner, tmp_path):
    # Epochs of 12 FetchReach episodes (600 env steps): a test result closes one once 6 have arrived since the last.
    config = dataclasses.replace(
        fast_config(), schedule=dataclasses.replace(single_worker().schedule, eval_every_env_steps=600)
    )
    services = Services(config, tmp_path, processes, router=True)
    services.start_router()
    # With a run folder, as `dcrl train` starts it: closing an epoch draws its goal view and writes a checkpoint.
    services.spawn("curriculum", services.command("curriculum", "--run-dir", str(tmp_path / "run")))
    monitor = Monitor(services)
    assert monitor.session is not None
    rng = np.random.default_rng(3)
    sent = 0

    def send_episodes(count: int) -> None:
        nonlocal sent
        for _ in range(count):
            sent += 1
            episode = dataclasses.replace(reach_episode(rng), sequence=sent)
            monitor.session.put(services.keys.episodes(0), encode_episode(episode))  # type: ignore[union-attr]

    def counter(name: str) -> float:
        return monitor.counter("curriculum", name) or 0.0

    try:
        monitor.wait_for("the curriculum's status", lambda: monitor.counter("curriculum", "episodes") is not None,
                         120, services)  # fmt: skip
        send_episodes(12)
        monitor.wait_for("12 episodes", lambda: counter("episodes") == 12, 60, services)
        monitor.session.put(services.keys.test_results, encode_test_result(Result(600, 0.25, 3, 1)))
        views = tmp_path / "run" / "goals"
        monitor.wait_for("the first epoch's view", lambda: len(list(views.glob("epoch_*.npz"))) == 1, 60, services)

        # The tester's flood: 50 results in a burst, then one more episode. Drawn per result, as before, each cost
        # about a second of the curriculum's message loop; now the loop takes them all in at once.
        started = time.monotonic()
        for index in range(50):
            forged = Result(601 + index, 0.0, 1, 1)
            monitor.session.put(services.keys.test_results, encode_test_result(forged))
        send_episodes(1)
        monitor.wait_for("the episode after them in the status", lambda: counter("episodes") == 13, 120, services)
        assert time.monotonic() - started < 10.0, monitor.statuses
        # Half an epoch of episodes has not arrived since the first epoch closed: the newest result waits, the other
        # 49 are counted as coalesced, and no view was drawn for any of them.
        monitor.wait_for("every forged result counted", lambda: counter("test_results") == 51, 30, services)
        assert (counter("epochs_closed"), counter("test_results_coalesced"), counter("goal_views")) == (1, 49, 1)
        assert len(list(views.glob("epoch_*.npz"))) == 1
        send_episodes(5)  # now 6 since the close: the waiting result closes the second epoch
        monitor.wait_for("the second epoch's view", lambda: counter("goal_views") == 2, 60, services)
        assert counter("epochs_closed") == 2 and counter("goal_views_dropped") == 0
    finally:
        monitor.close()
        codes = services.stop()
    assert codes == {"router": 0, "curriculum": 0}, services.logs()
