"""Fixtures shared by the tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from .harness import ProcessOwner


@pytest.fixture
def processes() -> Iterator[ProcessOwner]:
    """Starts a test's processes; on teardown, passed or failed, kills every one of them with its whole group."""
    with ProcessOwner() as owner:
        yield owner
