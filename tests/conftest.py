"""Fixtures shared by the tests."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator

import pytest
import zenoh

from dcrl.core.device import usable_cpus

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


MAX_WORKERS = 4
"""`-n auto` (pyproject.toml) runs one test process per CPU this process may use, at most this many: each holds
torch and MuJoCo, and a process test starts services of its own beside it."""


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """Tests of one module run in one worker (`--dist loadscope`), so a module's fixtures are built once."""
    cpus = usable_cpus()
    return max(1, min(MAX_WORKERS, cpus))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that uses the `processes` fixture, directly or through another fixture, is a `process` test."""
    for item in items:
        if "processes" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.process)


# --- the fast tier's guard ----------------------------------------------------------------------------------------

_guarded: list[str] = []
"""The node id of the test being set up, run or torn down when it is outside the `process` tier; empty otherwise."""


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    """The guard covers fixture setup too, module- and session-scoped fixtures included: they set up inside the
    setup of the first test that asks for them."""
    with _fast_tier_starts_no_process(item):
        return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    with _fast_tier_starts_no_process(item):
        return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item) -> Iterator[None]:
    with _fast_tier_starts_no_process(item):
        return (yield)


@contextlib.contextmanager
def _fast_tier_starts_no_process(item: pytest.Item) -> Iterator[None]:
    """Outside the `process` tier, starting a process or a Zenoh session fails the test, naming the marker."""
    if item.get_closest_marker("process") is not None or item.get_closest_marker("slow") is not None:
        yield
        return
    _guarded.append(item.nodeid)
    try:
        yield
    finally:
        _guarded.pop()


def _install_guard() -> None:
    """Wrap `subprocess.Popen` and `zenoh.open` once, for the whole session: each refuses while `_guarded` names a
    test. Installed once rather than per test, so that a test's own monkeypatch of either undoes to the wrapper."""
    popen = subprocess.Popen.__init__
    open_session = zenoh.open

    def refuse_all_but_library_probes(self: subprocess.Popen, command: object, *args: object, **kwargs: object) -> None:
        if _guarded and _program(command) not in LIBRARY_PROBES:
            raise AssertionError(f"{_guarded[-1]} {PROCESS_HINT}")
        popen(self, command, *args, **kwargs)  # type: ignore[arg-type]

    def refuse_while_guarded(*args: object, **kwargs: object) -> zenoh.Session:
        if _guarded:
            raise AssertionError(f"{_guarded[-1]} {PROCESS_HINT}")
        return open_session(*args, **kwargs)  # type: ignore[arg-type]

    subprocess.Popen.__init__ = refuse_all_but_library_probes  # type: ignore[method-assign]
    zenoh.open = refuse_while_guarded


LIBRARY_PROBES = {"ldconfig", "gcc", "cc", "ld", "objdump", "lscpu"}
"""What ctypes.util.find_library runs to find a shared library (MuJoCo's first import looks for GLFW with it) and
what loky (scikit-learn's) runs to count physical cores: probes of the system, not processes of the test's own."""


def _program(command: object) -> str:
    first = command if isinstance(command, str | bytes) else next(iter(command), "")  # type: ignore[call-overload]
    text = first.decode() if isinstance(first, bytes) else str(first)
    return text.split()[0].rsplit("/", 1)[-1] if text.split() else ""


_install_guard()


@pytest.fixture
def processes() -> Iterator[ProcessOwner]:
    """Starts a test's processes; on teardown, passed or failed, kills every one of them with its whole group."""
    with ProcessOwner() as owner:
        yield owner
