"""Learning tests: minutes each, left out of the default run. `bash scripts/test.sh -m slow` runs them.

DCRL_PUSH_STEPS sets the env-step budget of the FetchPush comparison (default 60,000).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from dcrl.cli import build_config
from dcrl.launch import run_local
from dcrl.runs import read_metrics
from dcrl.serial import SerialTrainer

pytestmark = pytest.mark.slow


def config_for(env_id: str, steps: int, eval_every: int, eval_episodes: int, seed: int = 0):
    return build_config(
        None,
        {
            "env_id": env_id,
            "seed": seed,
            "schedule": {
                "total_env_steps": steps,
                "eval_every_env_steps": eval_every,
                "eval_episodes": eval_episodes,
            },
        },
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
    steps = int(os.environ.get("DCRL_PUSH_STEPS", "60000"))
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
