"""Fixtures shared by the tests."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest
import zenoh

from .harness import ProcessOwner

PROCESS_HINT = (
    "starts a process or opens a Zenoh session: mark it @pytest.mark.process (or use the `processes` fixture), "
    "so that `pytest -m 'not process'` stays the fast tier"
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that uses the `processes` fixture, directly or through another fixture, is a `process` test."""
    for item in items:
        if "processes" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.process)


@pytest.fixture(autouse=True)
def _fast_tier_starts_no_process(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Outside the `process` tier, starting a process or a Zenoh session fails the test, naming the marker."""
    if request.node.get_closest_marker("process") is not None or request.node.get_closest_marker("slow") is not None:
        return

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"{request.node.nodeid} {PROCESS_HINT}")

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    monkeypatch.setattr(zenoh, "open", refuse)


@pytest.fixture
def processes() -> Iterator[ProcessOwner]:
    """Starts a test's processes; on teardown, passed or failed, kills every one of them with its whole group."""
    with ProcessOwner() as owner:
        yield owner
