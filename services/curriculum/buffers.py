"""Fixed-size FIFO stores of goals: the achieved-goal and desired-goal buffers of Section IV (1000 goals each)."""

from __future__ import annotations

from typing import Any

import numpy as np

from dcrl.core.checkpoint import array_to_tensor, tensor_to_array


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
        self._goals = np.zeros((capacity, goal_dim), dtype=np.float32)
        self._next = 0  # the slot the next goal goes to: the oldest goal once the buffer is full
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, goals: np.ndarray) -> None:
        """Append goals of shape (n, goal_dim) or one goal of shape (goal_dim,), oldest first."""
        goals = np.asarray(goals, dtype=np.float32)
        if goals.ndim == 1:
            goals = goals[np.newaxis, :]
        if goals.ndim != 2 or goals.shape[1] != self.goal_dim:
            raise ValueError(f"goals must have shape (n, {self.goal_dim}) or ({self.goal_dim},), got {goals.shape}")
        if not np.isfinite(goals).all():
            raise ValueError("goals hold NaN or inf")
        # Of a batch larger than the buffer only the newest `capacity` goals would survive anyway.
        goals = goals[-self.capacity :]
        slots = (self._next + np.arange(len(goals))) % self.capacity
        self._goals[slots] = goals
        self._next = (self._next + len(goals)) % self.capacity
        self._size = min(self._size + len(goals), self.capacity)

    def goals(self) -> np.ndarray:
        """A copy of the stored goals, oldest first: shape (len(self), goal_dim), float32."""
        if self._size < self.capacity:
            return self._goals[: self._size].copy()
        return np.concatenate([self._goals[self._next :], self._goals[: self._next]])

    def state_dict(self) -> dict[str, Any]:
        return {"goals": array_to_tensor(self._goals), "next": self._next, "size": self._size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        goals = tensor_to_array(state["goals"])
        if goals.shape != self._goals.shape:
            raise ValueError(
                f"goal buffer checkpoint holds shape {goals.shape}; this buffer is {self._goals.shape}: "
                "build it with the checkpoint's buffer size and task"
            )
        self._goals[:] = goals
        self._next = int(state["next"])
        self._size = int(state["size"])
