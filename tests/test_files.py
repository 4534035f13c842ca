"""dcrl.core.files: atomic writes and lock files; and the one launcher of a child in a session of its own."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from pathlib import Path

import pytest

from dcrl.core import files
from dcrl.core.files import (
    LockFile,
    atomic_write,
    lock_holder,
    replace_durably,
    take_flock,
    temporary_beside,
    write_bytes_atomically,
)


class CrashError(Exception):
    """What a failing write raises in these tests."""


def names(folder: Path) -> list[str]:
    return sorted(path.name for path in folder.iterdir())


# --- Atomic writes ------------------------------------------------------------------------------------------------


def test_the_temporary_file_lies_beside_the_target_under_its_name_plus_tmp(tmp_path):
    assert temporary_beside(tmp_path / "a" / "resume.pt") == tmp_path / "a" / "resume.pt.tmp"
    assert temporary_beside(Path("metrics.csv")) == Path("metrics.csv.tmp")


def test_an_atomic_write_replaces_the_file_whole_and_leaves_nothing_beside_it(tmp_path):
    target = tmp_path / "state.json"
    target.write_bytes(b"old")
    with atomic_write(target) as handle:
        handle.write(b"new ")
        assert target.read_bytes() == b"old"  # nothing shows until the block ends
        handle.write(b"content")
    assert target.read_bytes() == b"new content"
    assert names(tmp_path) == ["state.json"]
    write_bytes_atomically(target, b"\r\n\x00 bytes as given")
    assert target.read_bytes() == b"\r\n\x00 bytes as given"
    assert names(tmp_path) == ["state.json"]


def test_a_write_that_fails_leaves_the_old_file_and_removes_its_temporary_one(tmp_path):
    target = tmp_path / "resume.pt"
    target.write_bytes(b"previous")
    with pytest.raises(CrashError), atomic_write(target) as handle:
        handle.write(b"half")
        raise CrashError
    assert target.read_bytes() == b"previous"
    assert names(tmp_path) == ["resume.pt"]
    with pytest.raises(CrashError), atomic_write(tmp_path / "new.pt"):
        raise CrashError
    assert names(tmp_path) == ["resume.pt"]  # a file that did not exist still does not


def test_what_a_crash_left_is_overwritten_by_the_next_write(tmp_path):
    target = tmp_path / "epoch_0001.npz"
    temporary_beside(target).write_bytes(b"cut by a crash, longer than the new content")
    write_bytes_atomically(target, b"whole")
    assert target.read_bytes() == b"whole"
    assert names(tmp_path) == ["epoch_0001.npz"]


def test_a_written_file_is_flushed_to_disk_and_so_is_its_folder(tmp_path, monkeypatch):
    synced: list[str] = []
    fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    write_bytes_atomically(tmp_path / "metrics.csv", b"env_steps\r\n")
    # The content under the temporary name, before the rename; then the folder, after it.
    assert synced == [str(tmp_path.resolve() / "metrics.csv.tmp"), str(tmp_path.resolve())]


def test_a_written_file_gets_the_mode_of_a_plain_write(tmp_path):
    (tmp_path / "plain").write_bytes(b"x")
    write_bytes_atomically(tmp_path / "atomic", b"x")
    assert (tmp_path / "atomic").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_a_file_written_by_path_is_put_in_place_by_replace_durably(tmp_path):
    target = tmp_path / "out.mp4"
    temporary = temporary_beside(target)
    temporary.write_bytes(b"frames")  # as ffmpeg writes it, by its path
    replace_durably(temporary, target)
    assert target.read_bytes() == b"frames" and names(tmp_path) == ["out.mp4"]


def test_replace_durably_removes_the_temporary_file_when_the_rename_fails(tmp_path):
    target = tmp_path / "taken"
    (target / "inside").mkdir(parents=True)  # a folder that is not empty cannot be replaced by a file
    temporary = temporary_beside(target)
    temporary.write_bytes(b"x")
    with pytest.raises(OSError):
        replace_durably(temporary, target)
    assert not temporary.exists() and (target / "inside").is_dir()


# --- Lock files ---------------------------------------------------------------------------------------------------


def test_a_lock_file_has_one_holder_who_says_who_it_is(tmp_path):
    path = tmp_path / "run.lock"
    assert lock_holder(path) is None  # no file: nobody
    lock = LockFile(path)
    assert lock.acquire() and lock.fd is not None and path.is_file()
    assert lock_holder(path) == {}  # held, nothing written yet
    lock.describe({"pid": 12, "host": "here"})
    assert lock_holder(path) == {"pid": 12, "host": "here"}
    lock.describe({"pid": 3})  # replaces what was there, shorter or not
    assert path.read_text() == '{"pid": 3}'
    other = LockFile(path)
    assert not other.acquire(patience=0.0)  # another descriptor, even in this process, is refused
    assert other.fd is None
    lock.release()
    assert lock.fd is None and lock_holder(path) is None
    assert other.acquire(patience=0.0)
    other.release()
    lock.release()  # twice is harmless


def test_a_holder_that_wrote_something_else_reads_as_an_empty_holder(tmp_path):
    path = tmp_path / "run.lock"
    lock = LockFile(path)
    assert lock.acquire()
    for text in ("[1, 2]", "not json"):
        path.write_text(text)
        assert lock_holder(path) == {}
    lock.release()


def test_take_flock_waits_its_patience_before_it_gives_up(tmp_path):
    path = tmp_path / "run.lock"
    lock = LockFile(path)
    assert lock.acquire()
    fd = os.open(path, os.O_RDWR)
    try:
        assert not take_flock(fd, patience=0.05)
        lock.release()
        assert take_flock(fd, patience=0.05)
    finally:
        os.close(fd)


def test_holding_waits_for_the_lock_and_lets_go_at_the_end_of_the_block(tmp_path):
    path = tmp_path / "experiment-state.json.lock"
    first = LockFile(path)
    assert first.acquire()
    entered = threading.Event()

    def wait_for_it() -> None:
        with LockFile(path).holding():
            entered.set()

    waiter = threading.Thread(target=wait_for_it)
    waiter.start()
    assert not entered.wait(0.2)  # blocked while the first holds it
    first.release()
    assert entered.wait(30)
    waiter.join(30)
    assert lock_holder(path) is None  # the block released it
    with pytest.raises(CrashError), LockFile(path).holding():
        raise CrashError
    assert lock_holder(path) is None


def test_the_lock_helpers_have_one_home():
    from dcrl.core import runs

    assert runs.lock_holder is files.lock_holder
    assert not hasattr(runs, "take_flock")


# --- The launcher ---------------------------------------------------------------------------------------------------


@pytest.mark.process
def test_a_child_starts_in_a_session_of_its_own_with_its_output_after_the_header(tmp_path):
    from dcrl.services.supervisor import start_in_own_session

    log = tmp_path / "child.log"
    log.write_text("earlier life\n")
    read_end, write_end = os.pipe()
    script = (
        "import os, sys; "
        "print(os.getsid(0) == os.getpid() == os.getpgid(0), os.environ['ONLY_HERE']); "
        f"os.write({write_end}, b'kept'); "
        "sys.stderr.write('to stderr\\n')"
    )
    try:
        child = start_in_own_session(
            [sys.executable, "-c", script], {**os.environ, "ONLY_HERE": "yes"}, log, "=== start", (write_end,)
        )
        try:
            assert child.wait(timeout=120) == 0
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
        assert os.read(read_end, 4) == b"kept"  # the passed descriptor stayed open in the child
    finally:
        os.close(read_end)
        os.close(write_end)
    assert log.read_text() == "earlier life\n=== start\nTrue yes\nto stderr\n"
