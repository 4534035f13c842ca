"""Fixed-size FIFO stores of goals: the achieved-goal and desired-goal buffers of Section IV (1000 goals each)."""

from __future__ import annotations

from typing import Any

import numpy as np

from dcrl.core.checkpoint import arrays_to_tensors
from dcrl.core.ring_buffer import RingBuffer


def extend_finite(ring: RingBuffer, rows: np.ndarray, message: str) -> None:
    """Write `rows` (n, *row_shape), oldest first, into `ring`; a ValueError saying `message` instead when any of
    their values is NaN or inf, so that a curriculum's store holds nothing its density models cannot fit."""
    if not np.isfinite(rows).all():
        raise ValueError(message)
    ring.extend(rows)


class GoalBuffer:
    """A preallocated float32 ring of goals; once full, each new goal overwrites the oldest one.

    FIFO rather than the random overwrite of some HER codebases: the density models should describe the agent's
    recent achieved goals (and the recent desired goals), so the oldest goal is the one to forget.
    """

    def __init__(self, capacity: int, goal_dim: int) -> None:
        if capacity < 1 or goal_dim < 1:
            raise ValueError(f"GoalBuffer needs capacity >= 1 and goal_dim >= 1, got {capacity} and {goal_dim}")
        self.capacity = capacity
        self.goal_dim = goal_dim
        self._ring = RingBuffer(capacity, (goal_dim,), np.float32)

    def __len__(self) -> int:
        return len(self._ring)

    def add(self, goals: np.ndarray) -> None:
        """Append goals of shape (n, goal_dim) or one goal of shape (goal_dim,), oldest first."""
        goals = np.asarray(goals, dtype=np.float32)
        if goals.ndim == 1:
            goals = goals[np.newaxis, :]
        if goals.ndim != 2 or goals.shape[1] != self.goal_dim:
            raise ValueError(f"goals must have shape (n, {self.goal_dim}) or ({self.goal_dim},), got {goals.shape}")
        extend_finite(self._ring, goals, "goals hold NaN or inf")

    def goals(self) -> np.ndarray:
        """A copy of the stored goals, oldest first: shape (len(self), goal_dim), float32."""
        return self._ring.oldest_first()

    def state_dict(self) -> dict[str, Any]:
        """The ring's slots as they lie (a tensor, `goals`) and its position (`next`, `size`)."""
        return arrays_to_tensors(self._ring.state_dict("goals"))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._ring.load_state_dict(state, "goals", "goal buffer", "buffer size and task")
