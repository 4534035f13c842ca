"""Fixtures shared by the tests."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator

import pytest
import zenoh

from .harness import ProcessOwner

# glfw's import (MuJoCo's viewer, reached by the first env a test makes) starts a Python process to probe the GLFW
# library's version: made here, once for the session, so that the fast tier's guard below does not depend on which
# test happens to import it first.
with contextlib.suppress(ImportError):
    import glfw  # noqa: F401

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

    popen = subprocess.Popen.__init__

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"{request.node.nodeid} {PROCESS_HINT}")

    def refuse_all_but_library_probes(self: subprocess.Popen, command: object, *args: object, **kwargs: object) -> None:
        if _program(command) in LIBRARY_PROBES:
            popen(self, command, *args, **kwargs)  # type: ignore[arg-type]
            return
        refuse()

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse_all_but_library_probes)
    monkeypatch.setattr(zenoh, "open", refuse)


LIBRARY_PROBES = {"ldconfig", "gcc", "cc", "ld", "objdump", "lscpu"}
"""What ctypes.util.find_library runs to find a shared library (MuJoCo's first import looks for GLFW with it) and
what loky (scikit-learn's) runs to count physical cores: probes of the system, not processes of the test's own."""


def _program(command: object) -> str:
    first = command if isinstance(command, str | bytes) else next(iter(command), "")  # type: ignore[call-overload]
    text = first.decode() if isinstance(first, bytes) else str(first)
    return text.split()[0].rsplit("/", 1)[-1] if text.split() else ""


@pytest.fixture
def processes() -> Iterator[ProcessOwner]:
    """Starts a test's processes; on teardown, passed or failed, kills every one of them with its whole group."""
    with ProcessOwner() as owner:
        yield owner
