"""Services that lose the router and join it again hold the curriculum again at once.

When a session loses its router, zenoh reports every liveliness token it knew as gone: to the actors and the learner
the curriculum looks departed, and they drop its state (its goals may be stale by the time a crashed curriculum
returns). But the curriculum may never have left; it publishes only when its state changes (a refit, a test
result: in the paper preset every 1,600 episodes and every 80,000 env steps). So after a departure they ask
`latest/curriculum` every 2 s until they hold a state again, as a late joiner does at its start
(services/runtime.py `Recall`). Found across network namespaces
(tests/test_netns.py, fault (b)): after a router restart both actors ran on the task's own goals until the next
refit.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from dcrl.core.config import RunConfig
from dcrl.services.runtime import Recall

from .harness import Monitor, ProcessOwner, Services, single_worker, wait_until


def config_that_publishes_the_curriculum_once() -> RunConfig:
    """FetchReach; no refit and no test for 10**6 episodes and env steps: after its first fit (version 1, with the
    first episodes) the curriculum publishes nothing more."""
    return single_worker(
        env_id="FetchReach-v4",
        seed=3,
        curriculum={"alpha": 0.5, "refit_every_episodes": 10**6},
        schedule={
            "total_env_steps": 1_000_000,
            "samples_per_insert": 8.0,
            "eval_every_env_steps": 10**6,
            "broadcast_every_updates": 10,
        },
    )


@pytest.mark.slow  # a minute or two (one to three router restarts): CI's budget is spent
def test_after_a_router_restart_the_actors_and_the_learner_hold_the_curriculum_again(
    processes: ProcessOwner, tmp_path: Path
) -> None:
    services = Services(config_that_publishes_the_curriculum_once(), tmp_path, processes, router=True)
    services.start(actors=1)
    monitor = Monitor(services)
    try:

        def holds_curriculum(service: str, since: float) -> bool:
            return any(
                status.wall_time >= since and status.counters.get("curriculum_version", -1.0) >= 0
                for (name, _), status in monitor.statuses.items()
                if name == service
            )

        # Its first fit comes with the first episodes (version 1); the next would come after 10**6 episodes.
        monitor.wait_for(
            "the curriculum's first fit at the actor and the learner",
            lambda: all(
                (monitor.counter(service, "curriculum_version") or -1) >= 1 for service in ("actor", "learner")
            ),
            120,
            services,
        )
        version = monitor.counter("curriculum", "curriculum_version")

        def departed() -> bool:
            gone = "the curriculum is gone"
            return all(gone in (services.folder / log).read_text() for log in ("actors.log", "learner.log"))

        # A token declared before a watcher subscribed is not known to it (no history) until a reconnection
        # announces it, so the first loss of the router may pass unnoticed; the next one does not.
        for _restart in range(3):
            router = services.processes["router"]
            os.killpg(router.pid, signal.SIGKILL)
            router.wait(timeout=30)
            services.start_router()  # on the same port: the services' sessions find it again
            restarted = time.time()
            monitor.wait_for(
                "every service heard again",
                lambda restarted=restarted: all(
                    any(s.wall_time >= restarted for (name, _), s in monitor.statuses.items() if name == service)
                    for service in ("actor", "learner", "curriculum")
                ),
                120,
                services,
            )
            try:
                wait_until("the actor and the learner taking the curriculum for gone", departed, 10)
                break
            except AssertionError:
                continue
        assert departed(), services.logs()
        noticed = time.time()
        monitor.wait_for(
            "the actor and the learner on the curriculum again",
            lambda: holds_curriculum("actor", noticed) and holds_curriculum("learner", noticed),
            60,
            services,
        )
        assert monitor.counter("curriculum", "curriculum_version") == version  # it published nothing new
        assert monitor.counter("actor", "curriculum_version") == version
    finally:
        monitor.close()
        codes = services.stop()
    assert set(codes.values()) == {0}, services.logs()


def test_a_recall_asks_from_a_departure_on_every_interval_until_a_state_arrives() -> None:
    recall = Recall(every=2.0)
    assert not recall.due(0.0)  # nothing departed: nothing to ask
    recall.departed(10.0)
    assert recall.due(10.0)  # at once
    assert not recall.due(11.9)
    assert recall.due(12.0)
    recall.arrived()
    assert not recall.due(100.0)
