"""SIGINT and SIGTERM, handled one way: a callback of the signal's number, installed only where Python allows it.

Python lets only the main thread set signal handlers. So `install_stop_handlers` and `handling_stop_signals`
install a handler only when called from the main thread; anywhere else (`dcrl.train` from a thread) they install
nothing and the caller's own handlers stay in force.

- `handling_stop_signals(on_signal)`: for code that runs inside someone else's process (`dcrl.train`, the
  launcher, the experiment queue). While the `with` block runs, the signals call `on_signal(signum)`; when it
  ends, however it ends, the handlers that were in force before are put back.
- `install_stop_handlers(on_signal)`: for a service's process (the services, the router, the actor group), which
  keeps its handlers until it exits, so there is nothing to put back.
- `StopRequest`: the rule of code that stops only where it is safe to (a serial run after its round, the
  launcher between its polls). The first signal asks it to stop; a second stops it at once.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from types import FrameType
from typing import Any

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)

Handler = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None
"""What `signal.signal` takes and gives back: a function, SIG_DFL or SIG_IGN, or None (not set from Python)."""


def install_stop_handlers(
    on_signal: Callable[[int], object], signals: Sequence[int] = STOP_SIGNALS
) -> dict[int, Handler]:
    """Make `on_signal(signum)` the handler of `signals` and return the handlers it replaced. Off the main thread
    it installs nothing and returns an empty dict."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum: int, frame: FrameType | None) -> None:
        on_signal(signum)

    return {signum: signal.signal(signum, handler) for signum in signals}


@contextlib.contextmanager
def handling_stop_signals(on_signal: Callable[[int], object], signals: Sequence[int] = STOP_SIGNALS) -> Iterator[None]:
    """`on_signal(signum)` handles `signals` while the block runs (only on the main thread); afterwards the
    handlers that were in force before are back, whether the block returned or raised."""
    previous = install_stop_handlers(on_signal, signals)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


class StopRequest:
    """An `on_signal` for code that stops only where it is safe to: the first signal asks it to stop, a second
    stops it at once.

    On the first SIGINT or SIGTERM, `reason` becomes the signal's name and `on_first(reason)` is called; the code
    checks `requested` where it may stop (a serial run between rounds). Any later signal raises KeyboardInterrupt
    in the main thread, wherever it is running, and the caller stops without finishing its round. A caller that
    catches a KeyboardInterrupt calls `request`, so that `requested` also covers a stop that no signal of this
    handler asked for."""

    def __init__(self, on_first: Callable[[str], object] = lambda reason: None) -> None:
        self.reason: str | None = None
        self._on_first = on_first

    @property
    def requested(self) -> bool:
        return self.reason is not None

    def request(self, reason: str) -> None:
        """Ask for the stop without a signal; once asked, the reason stays the first one."""
        if self.reason is None:
            self.reason = reason

    def __call__(self, signum: int) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.reason = signal.Signals(signum).name
        self._on_first(self.reason)
