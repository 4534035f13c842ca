"""Files written whole or not at all, and lock files that keep one holder and say who it is.

Atomic writes. A file that others read while it is rewritten (a checkpoint, metrics.csv, a goal view, the state
file of an experiment, a video) is written to `<name>.tmp` beside it (`temporary_beside`: the same folder, so the
same filesystem, where a rename is atomic), flushed to disk, renamed over the old one and the folder flushed too
(`replace_durably`). A crash at any point leaves either the old file whole or the new one whole, and a file whose
write has returned is on disk under its name (what the replay segments of a resume checkpoint rely on before they
delete the files it no longer lists). A write that fails with an exception removes its temporary file; one cut by
a crash leaves it behind, and the next write of the same file overwrites it (one name per target, not one per
process: every file written here has one writer at a time, by the locks below). `atomic_write` is the context
manager for a writer with a file object, `write_bytes_atomically` for bytes at hand; a writer that can only be given
a path (ffmpeg) writes `temporary_beside(path)` and ends with `replace_durably`.

Lock files. `LockFile` is an exclusive flock on a file that the holder writes who it is into (JSON, for
`lock_holder` to read), held while the descriptor is open in any process that shares it: a child that inherited it
holds it after its parent is gone, and the kernel lets go when the last one exits, however it ends, so a lock is
never stale. flock is POSIX only; `fcntl` is imported where a lock is taken, so this module imports everywhere.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

# --- Atomic writes ------------------------------------------------------------------------------------------------


def temporary_beside(path: Path) -> Path:
    """Where a write of `path` goes before it replaces `path`: `<name>.tmp` in the same folder."""
    return path.with_name(path.name + ".tmp")


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries to disk, so the renames in it survive a crash of the machine."""
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def replace_durably(temporary: Path, path: Path) -> None:
    """Put the written file `temporary` in the place of `path`: flush it to disk, rename it over `path` (atomic on
    POSIX), flush the folder. On an error `temporary` is removed and the error raised; `path` is left as it was."""
    try:
        descriptor = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[IO[bytes]]:
    """A binary file to write `path`'s new content into; when the block ends it replaces `path` whole
    (`replace_durably`). When the block raises, `path` is left as it was and the temporary file is removed."""
    temporary = temporary_beside(path)
    try:
        with temporary.open("wb") as handle:
            yield handle
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    replace_durably(temporary, path)


def write_bytes_atomically(path: Path, data: bytes) -> None:
    """Replace `path` by a file holding `data`, whole or not at all (`atomic_write`)."""
    with atomic_write(path) as handle:
        handle.write(data)


# --- Lock files ---------------------------------------------------------------------------------------------------


def take_flock(fd: int, patience: float = 0.2) -> bool:
    """An exclusive flock on `fd`, or False when another process still holds one after `patience` seconds.

    The patience is for probes: `lock_holder` (a `dcrl experiment status`) holds a shared lock for microseconds,
    which must not pass for a process that writes the run (and holds it for hours)."""
    import fcntl

    deadline = time.monotonic() + patience
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)


class LockFile:
    """The exclusive flock of the file `path` (created when missing), and who holds it written inside.

    `acquire` takes it or says that another process holds it; `describe` writes the holder (a JSON object) into the
    file for `lock_holder`; `release` closes this process's descriptor (`fd`, which a child may inherit to hold the
    lock after this process is gone). `holding()` is the block that waits for the lock and releases it at its end.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def acquire(self, patience: float | None = 0.2) -> bool:
        """Take the lock within `patience` seconds (`take_flock`), or False when another process holds it then;
        `None` waits as long as it takes."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if patience is None:
                import fcntl

                fcntl.flock(fd, fcntl.LOCK_EX)
            elif not take_flock(fd, patience):
                os.close(fd)
                return False
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        return True

    def describe(self, holder: Mapping[str, Any]) -> None:
        """Write `holder` (what `lock_holder` returns to whoever asks) into the file, replacing what was there."""
        assert self.fd is not None, "describe a lock this process holds"
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps(holder).encode(), 0)

    def release(self) -> None:
        """Close this process's descriptor; the lock goes once no process that shares it holds it open."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    @contextlib.contextmanager
    def holding(self) -> Iterator[None]:
        """Hold the lock while the block runs, waiting for it first as long as another process holds it."""
        self.acquire(patience=None)
        try:
            yield
        finally:
            self.release()


def lock_holder(path: Path) -> dict[str, Any] | None:
    """Who holds the lock file `path` (what it wrote there), or None when no process holds it."""
    import fcntl

    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(path.read_text() or "{}")
            except json.JSONDecodeError:
                holder = {}
            return holder if isinstance(holder, dict) else {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
