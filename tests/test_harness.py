"""The test harness itself: a test that fails or runs out of time leaves no process behind."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

from .harness import ProcessOwner, alive, wait_until

# A child that starts a grandchild (in the child's group, or in a session of its own as the launcher starts the
# services) and sleeps. The grandchild ignores SIGTERM, so only the SIGKILL that follows it can end it. Each writes
# its pid to a file once it is ready.
_CHILD = textwrap.dedent(
    """
    import os, subprocess, sys, time
    from pathlib import Path
    folder, own_session = Path(sys.argv[1]), sys.argv[2] == "True"
    grandchild = (
        "import os, signal, sys, time; from pathlib import Path; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "Path(sys.argv[1]).write_text(str(os.getpid())); time.sleep(600)"
    )
    subprocess.Popen([sys.executable, "-c", grandchild, str(folder / "grandchild")], start_new_session=own_session)
    (folder / "child").write_text(str(os.getpid()))
    time.sleep(600)
    """
)


def start_family(start: Callable[[list[str]], object], folder: Path, own_session: bool) -> list[int]:
    """Child and grandchild pids, once both run."""
    start([sys.executable, "-c", _CHILD, str(folder), str(own_session)])
    files = [folder / "child", folder / "grandchild"]
    pids = wait_until("child and grandchild", lambda: all(f.is_file() and f.read_text() for f in files), 120)
    assert pids
    return [int(f.read_text()) for f in files]


@pytest.mark.process
@pytest.mark.parametrize("own_session", [False, True], ids=["grandchild-in-the-group", "grandchild-in-its-own-session"])
def test_a_failing_test_leaves_neither_child_nor_grandchild(tmp_path, own_session):
    pids: list[int] = []
    with pytest.raises(RuntimeError, match="simulated"), ProcessOwner(grace=2.0) as owner:
        pids = start_family(owner.start, tmp_path, own_session)
        assert all(alive(pid) for pid in pids)
        raise RuntimeError("simulated failure of the test")
    assert len(pids) == 2 and not [pid for pid in pids if alive(pid)]


@pytest.mark.process
def test_a_grandchild_left_in_the_group_of_a_child_already_reaped_is_killed(tmp_path):
    # As an actor group stopped and waited for by the test, whose actors linger.
    with ProcessOwner(grace=2.0) as owner:
        child, grandchild = start_family(owner.start, tmp_path, own_session=False)
        owner.processes[0].kill()
        owner.processes[0].wait(timeout=60)
        assert alive(grandchild) and not alive(child)
    assert not alive(grandchild)


@pytest.mark.process
def test_a_command_past_its_timeout_fails_the_test_and_is_killed(tmp_path):
    with ProcessOwner(grace=2.0) as owner:
        pids = start_family(owner.start, tmp_path, own_session=False)
        script = "import time; print('started', flush=True); time.sleep(600)"
        with pytest.raises(AssertionError, match="ran past 3 s"):
            owner.run([sys.executable, "-c", script], timeout=3)
        slept = owner.processes[-1]
        assert slept.returncode is not None and not alive(slept.pid)
        assert all(alive(pid) for pid in pids)  # only the command that ran too long was killed
    assert not [pid for pid in pids if alive(pid)]


@pytest.mark.process
def test_children_this_process_starts_itself_are_adopted(tmp_path):
    # As run_local, called in the test's own process, starts the services.
    started: list[subprocess.Popen] = []
    pids: list[int] = []
    with pytest.raises(RuntimeError, match="simulated"), ProcessOwner(grace=2.0, adopt_children=True):
        pids = start_family(lambda command: started.append(subprocess.Popen(command)), tmp_path, own_session=True)
        raise RuntimeError("simulated failure of the test")
    started[0].wait(timeout=10)  # reaped: not left as a zombie
    assert len(pids) == 2 and not [pid for pid in pids if alive(pid)]
