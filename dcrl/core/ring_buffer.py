"""A FIFO ring of numpy rows: the newest `capacity` rows, each new one overwriting the oldest once it is full.

The curriculum's stores of recent goals and trajectories are rings (`services/curriculum`: the goal buffers B_ag and
B_dg, MEP's trajectories, HGG's pool). The replay buffer's ring of episodes is not one of them
(`services/learner/replay.py`): it keeps four arrays and their flattened views in step, counts episodes ever
inserted rather than a slot and a size (the replay segments number episodes by it, MEP's priorities find an
episode's slot from it), and its checkpoint holds the stored slots as tensors that share its memory. Nor is MEGA's
window of successes (`services/curriculum/achieved_density.py`, `CutoffController`): a `deque(maxlen=...)` of a few
Python bools that is emptied after each move of the cutoff and saved as a list.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt


class RingBuffer:
    """`capacity` preallocated rows of shape `row_shape` and type `dtype`; `extend` and `append` write the slots in
    order, and once every slot holds a row each new row overwrites the oldest.

    `next_slot` is the slot the next row goes to (the oldest row's once full), `len()` the rows stored.
    `oldest_first` is a copy in insertion order. Two forms of state: `state_dict` is the slots as they lie with the
    position (`{key: rows, "next": ..., "size": ...}`), `load_oldest_first` fills a ring from rows in insertion order.
    """

    def __init__(self, capacity: int, row_shape: tuple[int, ...], dtype: npt.DTypeLike = np.float32) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"a ring buffer needs an integer capacity >= 1, got {capacity!r}")
        self.capacity = capacity
        self._rows = np.zeros((capacity, *row_shape), dtype=dtype)  # slots [0, len) until full, then all of them
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @property
    def row_shape(self) -> tuple[int, ...]:
        return self._rows.shape[1:]

    @property
    def next_slot(self) -> int:
        """The slot the next row goes to: the oldest row's once the ring is full."""
        return self._next

    def append(self, row: np.ndarray) -> None:
        """Write one row into the next slot."""
        self._rows[self._next] = row
        self._next = (self._next + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def extend(self, rows: np.ndarray) -> None:
        """Write rows (n, *row_shape), oldest first, into the next n slots; of more than `capacity` rows only the
        newest `capacity` would survive, so only those are written."""
        rows = rows[-self.capacity :]
        slots = (self._next + np.arange(len(rows))) % self.capacity
        self._rows[slots] = rows
        self._next = (self._next + len(rows)) % self.capacity
        self._size = min(self._size + len(rows), self.capacity)

    def oldest_first(self) -> np.ndarray:
        """A copy of the stored rows, oldest first: shape (len(self), *row_shape)."""
        if self._size < self.capacity:
            return self._rows[: self._size].copy()
        return np.concatenate([self._rows[self._next :], self._rows[: self._next]])

    def state_dict(self, key: str) -> dict[str, Any]:
        """A copy of every slot as it lies under `key`, and the position: `{key: rows, "next": int, "size": int}`."""
        return {key: self._rows.copy(), "next": self._next, "size": self._size}

    def load_state_dict(self, state: dict[str, Any], key: str, what: str, rebuild: str) -> None:
        """Continue from `state_dict(key)` (its rows a numpy array or a tensor). A ValueError names the ring as
        `what` ("goal buffer") and says what to build it with (`rebuild`, "capacity and task") when the rows' shape
        is not this ring's, or names the position when it is not one a ring reaches."""
        rows = np.asarray(state[key], dtype=self._rows.dtype)
        if rows.shape != self._rows.shape:
            raise ValueError(
                f"{what} checkpoint holds shape {rows.shape}; this buffer is {self._rows.shape}: "
                f"build it with the checkpoint's {rebuild}"
            )
        next_slot, size = int(state["next"]), int(state["size"])
        if not (0 <= size <= self.capacity and 0 <= next_slot < self.capacity):
            raise ValueError(f"{what} checkpoint has next = {next_slot}, size = {size}; capacity {self.capacity}")
        if size < self.capacity and next_slot != size:
            raise ValueError(f"{what} checkpoint is not full (size {size}) but next = {next_slot} != size")
        self._rows[:] = rows
        self._next = next_slot
        self._size = size

    def load_oldest_first(self, rows: np.ndarray) -> None:
        """Hold exactly `rows` (n <= capacity, oldest first): in slots [0, n), the next row going to slot n."""
        if len(rows) > self.capacity or np.shape(rows)[1:] != self.row_shape:
            raise ValueError(
                f"a ring of {self.capacity} rows of shape {self.row_shape} cannot hold rows of shape {np.shape(rows)}"
            )
        self._rows[:] = 0
        self._rows[: len(rows)] = rows
        self._size = len(rows)
        self._next = self._size % self.capacity
