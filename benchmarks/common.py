"""What several benchmarks share: the parser of a benchmark on one env and the schedule flags of one that trains, the
file a benchmark's `--out` names, the episode a publisher sends when only its being valid matters, and the newest
status counters of a run's services.

The benchmarks are scripts (`python benchmarks/<name>.py`), so this folder is on their path: `from common import ...`.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcrl.core.data import Episode
from dcrl.core.envs import TaskSpec
from dcrl.protocol import decode_status

if TYPE_CHECKING:
    import zenoh


def env_parser(description: str | None, env: str = "FetchPush-v4") -> argparse.ArgumentParser:
    """A benchmark's command line: its module docstring as the help, laid out as written, and `--env` (`env` unless
    given), the task it runs on."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default=env)
    return parser


def add_schedule_arguments(parser: argparse.ArgumentParser, steps: int, eval_every: int) -> None:
    """The schedule of a benchmark that trains, as `dcrl train` names its flags: `--steps` (`steps` unless given),
    `--eval-every` (`eval_every`) and `--eval-episodes` (20)."""
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--eval-every", type=int, default=eval_every)
    parser.add_argument("--eval-episodes", type=int, default=20)


def schedule_settings(args: argparse.Namespace) -> dict[str, int]:
    """The schedule section of a run's settings from the flags of `add_schedule_arguments`."""
    return {"total_env_steps": args.steps, "eval_every_env_steps": args.eval_every, "eval_episodes": args.eval_episodes}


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
