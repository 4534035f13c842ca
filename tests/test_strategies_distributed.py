"""Each baseline across real processes over loopback Zenoh: its payload and, where it needs one, the critic reach the
service that acts on them, and nothing is rejected on the way.

- mega: the curriculum's candidates and the learner's critic reach the actors, which then pursue achieved goals;
- hgg: the critic reaches the curriculum, whose matched tasks reach the actors, which then play them;
- mep: the curriculum's trajectory mixture reaches the learner, which then ranks its replay by it;
- cher: the learner trains on selected batches (no message of its own).
"""

from __future__ import annotations

import pytest

from dcrl.core.config import (
    RunConfig,
    Strategy,
)

from .harness import Monitor, Services, single_worker


def strategy_config(strategy: Strategy) -> RunConfig:
    return single_worker(
        env_id="FetchPush-v4",
        seed=4,
        ddpg={"hidden_size": 64, "hidden_layers": 2, "batch_size": 128},
        curriculum={"strategy": strategy, "refit_every_episodes": 2},
        mega={"published_candidates": 200, "refit_every_episodes": 2},
        hgg={"tasks_per_match": 4, "distance_resets": 50},
        mep={"refit_every_episodes": 8, "trajectories": 50},
        schedule={
            "total_env_steps": 1_000_000,
            "samples_per_insert": 4.0,
            "eval_every_env_steps": 100_000,
            "broadcast_every_updates": 5,
        },
    )


ACTED_ON = {
    Strategy.MEGA: ("learner", "exploration_fraction"),
    Strategy.HGG: ("learner", "exploration_fraction"),
    Strategy.MEP: ("learner", "prioritized_episodes"),
    Strategy.CHER: ("learner", "updates"),
}


@pytest.mark.parametrize("strategy", list(ACTED_ON))
def test_the_strategy_acts_across_processes_and_nothing_is_rejected(strategy, processes, tmp_path):
    services = Services(strategy_config(strategy), tmp_path, processes)
    services.start(actors=2)
    monitor = Monitor(services)
    try:
        service, counter = ACTED_ON[strategy]
        monitor.wait_for(
            f"{service} {counter} > 0 under {strategy}",
            lambda: (monitor.counter(service, counter) or 0) > 0,
            240,
            services,
        )
        for name in ("actor", "learner", "curriculum"):
            assert monitor.counter(name, "rejected") == 0, services.logs()
    finally:
        monitor.close()
        services.stop()
