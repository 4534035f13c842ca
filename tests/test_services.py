"""The distributed system: curriculum, learner and 2 actors as real processes over loopback Zenoh.

Once peer to peer (the embedded default's rendezvous) and once through `dcrl router`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
from pathlib import Path

import msgpack
import numpy as np
import pytest

from dcrl.core import data
from dcrl.core.config import CurriculumConfig, RunConfig
from dcrl.core.runs import read_metrics
from dcrl.protocol import decode_episode, decode_metrics, decode_test_result, encode_test_result

from .harness import Monitor, ProcessOwner, Services, children, port_is_bound, quick_config

pytestmark = pytest.mark.process  # every test here runs the services as processes

ALPHA = 0.5


def fast_config() -> RunConfig:
    return quick_config(alpha=ALPHA)


def start(owner: ProcessOwner, folder: Path, router: bool):
    services = Services(fast_config(), folder, owner, router=router)
    services.start(actors=2)
    monitor = Monitor(
        services, watch=(services.keys.all_episodes, services.keys.test_results, services.keys.all_metrics)
    )
    return services, monitor


@pytest.fixture(scope="module")
def peer(tmp_path_factory):
    with ProcessOwner() as owner:
        services, monitor = start(owner, tmp_path_factory.mktemp("peer"), router=False)
        try:
            yield services, monitor
        finally:
            monitor.close()
            services.stop()


def test_episodes_reach_learner_and_curriculum(peer):
    services, monitor = peer
    monitor.wait_for(
        "episodes at the learner", lambda: (monitor.counter("learner", "episodes") or 0) >= 4, 90, services
    )
    monitor.wait_for("episodes at the curriculum", lambda: (monitor.counter("curriculum", "episodes") or 0) >= 4, 30)
    for actor_id in ("0", "1"):
        monitor.wait_for(
            f"episodes from actor {actor_id}",
            lambda actor_id=actor_id: (monitor.counter("actor", "episodes", actor_id) or 0) >= 1,
            30,
        )


def test_new_weights_reach_the_actors_and_their_episodes_carry_the_version(peer):
    services, monitor = peer
    monitor.wait_for("actors on a newer policy", lambda: (monitor.counter("actor", "policy_version") or 0) >= 3, 60)
    task = services.config.task
    versions = []
    inbox = monitor.samples[services.keys.all_episodes]
    while not inbox.empty():
        versions.append(decode_episode(inbox.get()[1], task).policy_version)
    monitor.wait_for("more episodes", lambda: not inbox.empty(), 30)
    while not inbox.empty():
        versions.append(decode_episode(inbox.get()[1], task).policy_version)
    assert versions[0] >= 1 and max(versions) >= 3, versions


def test_curriculum_reaches_the_actors_and_the_learner(peer):
    services, monitor = peer
    monitor.wait_for("a fitted curriculum", lambda: (monitor.counter("curriculum", "goals_published") or 0) > 0, 60)
    version = monitor.counter("curriculum", "curriculum_version")
    monitor.wait_for(
        "the curriculum at both actors", lambda: (monitor.counter("actor", "curriculum_version") or -1) >= version, 30
    )
    # The actors' epsilon trails the curriculum's by the messages in flight: wait until they agree (within 0.2, one
    # test result's move), rather than compare one snapshot of each while test results keep arriving.
    monitor.wait_for(
        "the curriculum's epsilon at the actors",
        lambda: (
            abs((monitor.counter("actor", "epsilon") or -1.0) - (monitor.counter("curriculum", "epsilon") or 0.0))
            <= 0.2
        ),
        30,
    )
    monitor.wait_for("epsilon at the learner", lambda: monitor.counter("learner", "epsilon") is not None, 10)


def test_test_success_reaches_the_curriculum_and_moves_epsilon(peer):
    services, monitor = peer
    inbox = monitor.samples[services.keys.test_results]
    first = decode_test_result(
        monitor.wait_for("a test result", lambda: None if inbox.empty() else inbox.get(), 120)[1]
    )
    assert 0.0 <= first.success_rate <= 1.0 and first.episodes == 3
    # The same epoch's metrics go to loggers on the metrics key.
    metrics_inbox = monitor.samples[services.keys.all_metrics]
    epoch = decode_metrics(
        monitor.wait_for("epoch metrics", lambda: None if metrics_inbox.empty() else metrics_inbox.get(), 10)[1]
    )
    assert epoch.service == "learner" and epoch.env_steps == first.env_steps
    assert epoch.values["test_success"] == pytest.approx(first.success_rate)

    def epsilon_follows(rate: float) -> bool:
        return monitor.counter("curriculum", "test_success") == pytest.approx(rate) and monitor.counter(
            "curriculum", "epsilon"
        ) == pytest.approx(ALPHA * math.exp(-2 * rate))

    # p_s is the success over the latest test_success_window test episodes (the learner's results hold 3 each), so
    # a result of 0.5 over a whole window moves epsilon to alpha * e^-1, whatever the learner measured before. The
    # learner's next own result may land in between and move it again; then try once more.
    window = CurriculumConfig().test_success_window
    for _attempt in range(3):
        monitor.session.put(services.keys.test_results, encode_test_result(data.TestResult(10, 0.5, window, 1)))
        try:
            monitor.wait_for("epsilon = alpha * exp(-1)", lambda: epsilon_follows(0.5), 5)
            break
        except AssertionError:
            assert not inbox.empty(), "epsilon did not follow the injected result and the learner sent none"
            while not inbox.empty():
                inbox.get()
    else:
        pytest.fail("epsilon never followed a test result of 0.5")


MALFORMED = {
    "random bytes": bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8)),
    "wrong version": msgpack.packb({"schema_version": 99, "kind": "episode"}),
    "truncated": msgpack.packb({"schema_version": 1, "kind": "stop", "reason": "x" * 50})[:20],
    "not a map": msgpack.packb([1, 2, 3]),
}


def test_malformed_messages_are_rejected_and_counted_while_services_keep_working(peer):
    services, monitor = peer
    keys = services.keys
    before = {svc: monitor.counter(svc, "rejected") or 0 for svc in ("learner", "curriculum", "actor")}
    steps_before = monitor.counter("learner", "env_steps")
    nan_result = msgpack.packb(
        {
            "schema_version": 1,
            "kind": "test_result",
            "env_steps": 5,
            "success_rate": float("nan"),
            "episodes": 1,
            "policy_version": 0,
        }  # fmt: skip
    )
    for payload in [*MALFORMED.values(), nan_result]:
        for key in (keys.episodes(0), keys.policy, keys.curriculum, keys.test_results, keys.credits, keys.stop):
            monitor.session.put(key, payload)
    monitor.session.put(f"{keys.root}/episodes/not-an-actor", MALFORMED["random bytes"])
    # Episodes and test results are queued, so each malformed one is read and rejected: 5 payloads on episodes/0,
    # one on a key that names no actor, 5 on test_results. Weights, curriculum, credits and stop keep only the
    # newest message (a newer one supersedes an older one unread), so of those at least the last one is rejected.
    expected = {"learner": 5 + 1 + 1, "curriculum": 5 + 1 + 5 + 1, "actor": 1}
    for service in ("learner", "curriculum", "actor"):
        monitor.wait_for(
            f"{service} counting rejections",
            lambda service=service: (monitor.counter(service, "rejected") or 0) >= before[service] + expected[service],
            20,
        )
    # A malformed stop is no stop, and a NaN success rate never reaches epsilon: everyone is still at work.
    monitor.wait_for("training to go on", lambda: monitor.counter("learner", "env_steps") > steps_before + 200, 60)
    assert all(process.poll() is None for process in services.processes.values()), services.logs()
    assert math.isfinite(monitor.counter("curriculum", "epsilon"))


def test_on_stop_every_process_exits_and_no_port_stays_bound(peer):
    services, monitor = peer
    monitor.close()
    codes = services.stop()
    assert codes == {"curriculum": 0, "learner": 0, "actors": 0}, services.logs()
    assert not port_is_bound(services.port)
    rows = read_metrics(services.folder)
    assert rows and rows[-1]["env_steps"] >= 2000


def test_through_a_router(processes, tmp_path):
    services, monitor = start(processes, tmp_path, router=True)
    try:
        monitor.wait_for(
            "episodes at the learner", lambda: (monitor.counter("learner", "episodes") or 0) >= 4, 90, services
        )
        monitor.wait_for(
            "episodes at the curriculum", lambda: (monitor.counter("curriculum", "episodes") or 0) >= 4, 30
        )
        monitor.wait_for(
            "new weights at the actors", lambda: (monitor.counter("actor", "policy_version") or 0) >= 2, 60
        )
        monitor.wait_for(
            "curriculum at the actors", lambda: (monitor.counter("actor", "curriculum_version") or -1) >= 1, 60
        )
    finally:
        monitor.close()
        codes = services.stop()
    assert codes == {"curriculum": 0, "learner": 0, "actors": 0, "router": 0}, services.logs()
    assert not port_is_bound(services.port)


def test_stop_message_from_the_learner_ends_the_run_at_the_budget(processes, tmp_path):
    config = quick_config(alpha=ALPHA, total_env_steps=600, eval_every_env_steps=300)
    services = Services(config, tmp_path, processes)
    services.start(actors=2)
    try:
        for name in ("learner", "curriculum", "actors"):
            assert services.processes[name].wait(timeout=120) == 0, services.logs()
    finally:
        services.stop()
    rows = read_metrics(services.folder)
    assert [row["env_steps"] for row in rows] == [300, 600]
    # The learner evaluates each epoch after exactly the updates its env steps are owed, as the serial trainer does:
    # (inserted - min_replay_transitions) * samples_per_insert / batch_size, rounded down.
    schedule = config.schedule
    owed = [int((steps - schedule.min_replay_transitions) * schedule.samples_per_insert // 256) for steps in (300, 600)]
    assert [int(row["updates"]) for row in rows] == owed
    assert not port_is_bound(services.port)


def test_a_late_joining_actor_gets_the_current_weights_and_curriculum_at_once(processes, tmp_path):
    # Weights are broadcast once, at the learner's start, and the curriculum publishes only on test results (none
    # before 10**6 env steps): an actor that joins later can only have them from its `latest/*` query.
    base = fast_config()
    config = dataclasses.replace(
        base,
        schedule=dataclasses.replace(base.schedule, broadcast_every_updates=10**6, eval_every_env_steps=10**6),
        curriculum=dataclasses.replace(base.curriculum, refit_every_episodes=10**6),
    )
    services = Services(config, tmp_path, processes)
    services.start(actors=1)
    monitor = Monitor(services)
    try:
        monitor.wait_for("training under way", lambda: (monitor.counter("learner", "episodes") or 0) >= 4, 90, services)
        services.spawn("late-actor", services.command("actor", "--n", "1", "--first-id", "7"))
        monitor.wait_for(
            "the late actor's first episodes",
            lambda: (monitor.counter("actor", "episodes", "7") or 0) >= 2,
            60,
            services,
        )
        assert monitor.counter("actor", "policy_version", "7") == monitor.counter("learner", "policy_version") == 1
        assert monitor.counter("actor", "curriculum_version", "7") == monitor.counter(
            "curriculum", "curriculum_version"
        )
    finally:
        monitor.close()
        codes = services.stop()
    assert set(codes.values()) == {0}, services.logs()


def test_training_goes_on_when_an_actor_crashes(processes, tmp_path):
    services = Services(fast_config(), tmp_path, processes)
    services.start(actors=2)
    monitor = Monitor(services)
    try:
        monitor.wait_for("both actors at work", lambda: (monitor.counter("actor", "episodes") or 0) >= 2, 90, services)
        group = services.processes["actors"].pid
        # The spawned actors (multiprocessing's resource tracker is a child too).
        actor_processes = [pid for pid in children(group) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(actor_processes) >= 2, actor_processes
        os.kill(actor_processes[0], signal.SIGKILL)
        steps = monitor.counter("learner", "env_steps")
        monitor.wait_for("training to go on", lambda: monitor.counter("learner", "env_steps") > steps + 500, 60)
        assert services.processes["learner"].poll() is None and services.processes["curriculum"].poll() is None
        # Its replacement says so in its status: the launcher's progress table counts it in `restarts`.
        monitor.wait_for(
            "the replacement's status",
            lambda: any(s.counters.get("restarted") for (name, _), s in monitor.statuses.items() if name == "actor"),
            60,
            services,
        )
    finally:
        monitor.close()
        services.stop()
