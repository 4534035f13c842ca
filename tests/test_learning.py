"""Learning tests: minutes each, left out of the default run. `bash scripts/test.sh -m slow` runs them.

The FetchPush test is the one to run after a change to the algorithm (under an hour on 2 cores, alone):

    bash scripts/test.sh -m slow -k paper_preset

and its quicker sibling under the `fast` preset (about 40 minutes):

    bash scripts/test.sh -m slow -k fast_preset

DCRL_PUSH_STEPS sets the paper preset test's env-step budget (default 800,000), DCRL_FAST_PUSH_STEPS the fast preset
test's (default 600,000), and DCRL_COMPARE_STEPS the budget of the serial against distributed comparison (default
60,000).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from dcrl.app.cli.config_flags import build_config
from dcrl.app.launch import run_local
from dcrl.app.serial import SerialTrainer
from dcrl.core.runs import read_metrics

from .harness import ProcessOwner

pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def services_started_here():
    """run_local starts the services as children of this process: whatever a test leaves running is killed."""
    with ProcessOwner(adopt_children=True):
        yield


def config_for(
    env_id: str,
    steps: int,
    eval_every: int,
    eval_episodes: int,
    seed: int = 0,
    preset: str = "single-worker",
    strategy: str = "dcrl",
):
    return build_config(
        None,
        {
            "env_id": env_id,
            "seed": seed,
            "curriculum": {"strategy": strategy},
            "schedule": {
                "total_env_steps": steps,
                "eval_every_env_steps": eval_every,
                "eval_episodes": eval_episodes,
            },
        },
        preset=preset,
    )


def test_serial_fetch_reach_reaches_090_within_10000_steps():
    trainer = SerialTrainer(config_for("FetchReach-v4", 10_000, 1000, 20))
    history = trainer.run()
    trainer.close()
    assert max(epoch.test_success for epoch in history) >= 0.9, [e.test_success for e in history]


def test_distributed_fetch_reach_with_two_actors_reaches_090(tmp_path):
    config = config_for("FetchReach-v4", 10_000, 1000, 20)
    assert run_local(config, tmp_path / "run") == 0
    rows = read_metrics(tmp_path / "run")
    assert rows[-1]["env_steps"] >= 10_000
    assert max(row["test_success"] for row in rows) >= 0.9, [row["test_success"] for row in rows]


def test_distributed_fetch_push_learns_as_well_as_serial_at_equal_env_steps(tmp_path):
    steps = int(os.environ.get("DCRL_COMPARE_STEPS", "60000"))
    config = config_for("FetchPush-v4", steps, max(steps // 10, 1000), 20)
    serial = SerialTrainer(config)
    serial_curve = [epoch.test_success for epoch in serial.run()]
    serial.close()
    assert run_local(config, tmp_path / "run") == 0
    distributed_curve = [row["test_success"] for row in read_metrics(tmp_path / "run")]
    assert len(distributed_curve) == len(serial_curve)
    # Same seed, same samples-per-insert: the last three epochs agree within the noise of 20-episode tests.
    tail_serial, tail_distributed = np.mean(serial_curve[-3:]), np.mean(distributed_curve[-3:])
    assert abs(tail_serial - tail_distributed) <= 0.2, (serial_curve, distributed_curve)


def fetch_push_until(preset: str, steps: int, target: float) -> list[tuple[int, float]]:
    """HER on FetchPush-v4 under `preset`, seed 0, serially, 40 test episodes every 20,000 env steps, until test
    success reaches `target` or `steps` run out: the curve as (env steps, test success)."""
    config = config_for("FetchPush-v4", steps, 20_000, 40, seed=0, preset=preset, strategy="her")
    config = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, stop_at_test_success=target))
    trainer = SerialTrainer(config)
    try:
        history = trainer.run()
    finally:
        trainer.close()
    return [(epoch.env_steps, epoch.test_success) for epoch in history]


def test_the_paper_preset_learns_fetch_push_with_her():
    """The paper's regime takes FetchPush-v4 off the floor: test success >= 0.5 (40 test episodes).

    The budget is what the measured runs justify (docs/results.md, "Learning at the paper's scale"): HER under this
    preset first reached 0.5 at 620,000 env steps with seed 0 (0.9 at 740,000), and at 700,000 in an earlier
    embedded run with seed 2. The test stops at the first epoch that gets there.
    """
    curve = fetch_push_until("paper", int(os.environ.get("DCRL_PUSH_STEPS", "800000")), 0.5)
    assert max(success for _, success in curve) >= 0.5, curve


def test_the_fast_preset_takes_fetch_push_to_090_with_her():
    """The `fast` preset (the paper's, with the target networks moved after every update) takes FetchPush-v4 to
    test success >= 0.9 (40 test episodes).

    The budget is what the measured runs justify (docs/results.md, "Fast learners"): HER under this preset's settings
    first reached 0.9 at 420,000 env steps with seed 0 and 300,000 with seed 1. The test stops at the first epoch
    that gets there.
    """
    curve = fetch_push_until("fast", int(os.environ.get("DCRL_FAST_PUSH_STEPS", "600000")), 0.9)
    assert max(success for _, success in curve) >= 0.9, curve
