"""dcrl.core.ring_buffer: the FIFO ring of numpy rows, against a list that keeps the newest `capacity` rows."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.core.checkpoint import arrays_to_tensors
from dcrl.core.ring_buffer import RingBuffer

ROW = (2,)

# A sequence of writes: an int n is `extend` with n rows (0 included, more than the capacity too), None is `append`.
writes = st.lists(st.one_of(st.none(), st.integers(0, 9)), max_size=20)


def play(ring: RingBuffer, model: list[np.ndarray], operations: list[int | None], counter: list[int]) -> None:
    """Apply `operations` to the ring and to the list model (which keeps the newest `capacity` rows)."""
    for operation in operations:
        count = 1 if operation is None else operation
        rows = np.arange(counter[0], counter[0] + 2 * count, dtype=np.float32).reshape(count, *ROW)
        counter[0] += 2 * count
        if operation is None:
            ring.append(rows[0])
        else:
            ring.extend(rows)
        model.extend(rows)
        del model[: max(len(model) - ring.capacity, 0)]


def played(capacity: int, operations: list[int | None]) -> tuple[RingBuffer, list[np.ndarray], list[int]]:
    """A new ring after `operations`, its list model, and the counter that numbers the next rows."""
    ring, model, counter = RingBuffer(capacity, ROW), [], [0]
    play(ring, model, operations, counter)
    return ring, model, counter


def as_array(model: list[np.ndarray]) -> np.ndarray:
    return np.array(model, dtype=np.float32).reshape(len(model), *ROW)


@settings(max_examples=200, deadline=None)
@given(capacity=st.integers(1, 6), operations=writes)
def test_the_ring_holds_the_newest_rows_oldest_first_like_a_list(capacity, operations):
    ring, model, _ = played(capacity, operations)
    assert len(ring) == len(model)
    view = ring.oldest_first()
    assert view.dtype == np.float32 and view.shape == (len(model), *ROW)
    np.testing.assert_array_equal(view, as_array(model))
    # Every row written advances the slot, wrapping around; of a batch larger than the ring only the newest
    # `capacity` rows are written (the others would be overwritten at once).
    written = sum(1 if operation is None else min(operation, capacity) for operation in operations)
    assert ring.next_slot == written % capacity
    view[...] = -1  # a copy: the ring is untouched
    np.testing.assert_array_equal(ring.oldest_first(), as_array(model))


@settings(max_examples=200, deadline=None)
@given(capacity=st.integers(1, 6), before=writes, after=writes)
def test_a_ring_restored_from_its_state_continues_exactly(capacity, before, after):
    ring, model, counter = played(capacity, before)
    state = ring.state_dict("rows")
    assert list(state) == ["rows", "next", "size"]
    assert type(state["next"]) is int and type(state["size"]) is int  # plain ints in a checkpoint, never numpy's
    # Through a weights-only checkpoint, as a resumed run reads it.
    buffer = io.BytesIO()
    torch.save(arrays_to_tensors(state), buffer)
    buffer.seek(0)
    restored = RingBuffer(capacity, ROW)
    restored.load_state_dict(torch.load(buffer, weights_only=True), "rows", "ring", "capacity")
    assert restored.state_dict("rows")["next"] == state["next"]
    np.testing.assert_array_equal(restored.state_dict("rows")["rows"], state["rows"])
    twin_model = list(model)
    play(ring, model, after, list(counter))
    play(restored, twin_model, after, list(counter))
    for mine, theirs in zip(ring.state_dict("rows").values(), restored.state_dict("rows").values(), strict=True):
        np.testing.assert_array_equal(mine, theirs)
    np.testing.assert_array_equal(restored.oldest_first(), as_array(model))


@settings(max_examples=100, deadline=None)
@given(capacity=st.integers(1, 6), before=writes, after=writes)
def test_a_ring_filled_oldest_first_continues_as_the_list_does(capacity, before, after):
    ring, model, counter = played(capacity, before)
    compact = RingBuffer(capacity, ROW)
    compact.extend(np.full((capacity, *ROW), 7, dtype=np.float32))  # what it held before is gone
    compact.load_oldest_first(ring.oldest_first())
    assert len(compact) == len(model) and compact.next_slot == len(model) % capacity
    play(compact, model, after, counter)
    np.testing.assert_array_equal(compact.oldest_first(), as_array(model))


def test_a_state_that_does_not_fit_is_refused_naming_the_ring():
    ring = RingBuffer(3, ROW)
    ring.append(np.ones(2))
    state = ring.state_dict("goals")
    with pytest.raises(ValueError, match=r"goal buffer checkpoint holds shape \(3, 2\); this buffer is \(4, 2\): "
                                         r"build it with the checkpoint's buffer size"):  # fmt: skip
        RingBuffer(4, ROW).load_state_dict(state, "goals", "goal buffer", "buffer size")
    for position, message in (
        ({"next": 3, "size": 1}, "has next = 3, size = 1; capacity 3"),
        ({"next": 0, "size": 4}, "has next = 0, size = 4; capacity 3"),
        ({"next": 2, "size": 1}, r"is not full \(size 1\) but next = 2 != size"),
    ):
        with pytest.raises(ValueError, match=f"ring checkpoint {message}"):
            RingBuffer(3, ROW).load_state_dict({**state, **position}, "goals", "ring", "capacity")
    with pytest.raises(ValueError, match="cannot hold"):
        ring.load_oldest_first(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="cannot hold"):
        ring.load_oldest_first(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="capacity >= 1"):
        RingBuffer(0, ROW)


def test_rows_keep_the_ring_s_dtype_and_shape():
    ring = RingBuffer(2, (2, 3), np.int64)
    ring.append(np.ones((2, 3)))
    ring.extend(np.zeros((3, 2, 3)))  # of three rows the newest two survive
    assert ring.row_shape == (2, 3) and len(ring) == 2 and ring.oldest_first().dtype == np.int64
    np.testing.assert_array_equal(ring.oldest_first(), np.zeros((2, 2, 3)))
