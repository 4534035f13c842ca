"""What several benchmarks share: the file a benchmark's `--out` names, the episode a publisher sends when only its
being valid matters, and the newest status counters of a run's services.

The benchmarks are scripts (`python benchmarks/<name>.py`), so this folder is on their path: `from common import ...`.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcrl.core.data import Episode
from dcrl.core.envs import TaskSpec
from dcrl.protocol import decode_status

if TYPE_CHECKING:
    import zenoh


def save(out: Path | None, text: str) -> None:
    """`text` and a newline in the file `out`, its folder made; nothing without one (the benchmark's --out unset)."""
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")


def resting_episode(task: TaskSpec, goal: np.ndarray, **fields: Any) -> Episode:
    """A whole episode of `task` in which nothing moves: zero observations and actions, the object at `goal` all
    along, which is also the goal pursued and the task's; no success, no exploration. `fields` give the rest (the
    policy version, the actor id, the sequence number)."""
    steps = task.max_episode_steps
    return Episode(
        observation=np.zeros((steps + 1, task.observation_dim), np.float32),
        achieved_goal=np.tile(goal, (steps + 1, 1)),
        action=np.zeros((steps, task.action_dim), np.float32),
        goal=goal,
        desired_goal=goal,
        success=False,
        exploration=False,
        **fields,
    )


class StatusBoard:
    """The newest counters of each service instance of a run, by (service, instance), kept from its status messages
    by `on_status` (a subscriber's callback, on zenoh's thread)."""

    def __init__(self) -> None:
        self._counters: dict[tuple[str, str], dict[str, float]] = {}
        self._lock = threading.Lock()

    def on_status(self, sample: zenoh.Sample) -> None:
        status = decode_status(sample.payload.to_bytes())
        with self._lock:
            self._counters[(status.service, status.instance)] = status.counters

    def copy(self) -> dict[tuple[str, str], dict[str, float]]:
        """The counters now: every instance's as its last status had them."""
        with self._lock:
            return dict(self._counters)
