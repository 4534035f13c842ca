"""dcrl/core/signals.py: the one way dcrl handles SIGINT and SIGTERM, tested with signals to this test's own
process (os.getpid()) only. The handlers are installed on the main thread only, and the caller's come back."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from dcrl.core.signals import STOP_SIGNALS, StopRequest, handling_stop_signals, install_stop_handlers


def wait_for(condition: Callable[[], bool], timeout: float = 2.0) -> bool:
    """Python runs a handler in the main thread between bytecodes: soon after os.kill, not necessarily at once."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


@pytest.fixture
def caller_handlers() -> Iterator[list[int]]:
    """A handler of the test's own for SIGINT and SIGTERM, standing for the caller's: what they record, and they
    stand between a signal and the test process's end should a helper fail to install its own. Pytest's are back
    afterwards."""
    caught: list[int] = []

    def caller(signum: int, frame: object) -> None:
        caught.append(signum)

    saved = {signum: signal.signal(signum, caller) for signum in STOP_SIGNALS}
    try:
        yield caught
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)


def test_a_signal_calls_on_signal_and_the_callers_handlers_are_back_afterwards(caller_handlers):
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    seen: list[int] = []
    with handling_stop_signals(seen.append):
        assert all(signal.getsignal(signum) is not previous[signum] for signum in STOP_SIGNALS)
        os.kill(os.getpid(), signal.SIGINT)
        assert wait_for(lambda: seen == [signal.SIGINT])
        os.kill(os.getpid(), signal.SIGTERM)
        assert wait_for(lambda: seen == [signal.SIGINT, signal.SIGTERM])
    assert caller_handlers == []
    assert {signum: signal.getsignal(signum) for signum in STOP_SIGNALS} == previous
    os.kill(os.getpid(), signal.SIGTERM)  # the caller's own handler again
    assert wait_for(lambda: caller_handlers == [signal.SIGTERM])
    assert seen == [signal.SIGINT, signal.SIGTERM]


def test_the_callers_handlers_are_back_when_the_block_raises(caller_handlers):
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    with pytest.raises(RuntimeError), handling_stop_signals(lambda signum: None):
        raise RuntimeError("the block failed")
    assert {signum: signal.getsignal(signum) for signum in STOP_SIGNALS} == previous


def test_only_the_signals_asked_for_are_handled(caller_handlers):
    before = signal.getsignal(signal.SIGUSR1)
    seen: list[int] = []
    with handling_stop_signals(seen.append, signals=(signal.SIGUSR1,)):
        os.kill(os.getpid(), signal.SIGTERM)
        assert wait_for(lambda: caller_handlers == [signal.SIGTERM])  # not taken over
        os.kill(os.getpid(), signal.SIGUSR1)
        assert wait_for(lambda: seen == [signal.SIGUSR1])
    assert signal.getsignal(signal.SIGUSR1) == before


def test_off_the_main_thread_nothing_is_installed_and_nothing_restored(caller_handlers):
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    inside: list[dict[int, object]] = []
    installed: list[dict[int, object]] = []
    errors: list[BaseException] = []

    def off_main_thread() -> None:
        try:
            with handling_stop_signals(lambda signum: None):
                inside.append({signum: signal.getsignal(signum) for signum in STOP_SIGNALS})
            installed.append(dict(install_stop_handlers(lambda signum: None)))
        except BaseException as error:  # a ValueError would say it tried to install
            errors.append(error)

    thread = threading.Thread(target=off_main_thread)
    thread.start()
    thread.join(timeout=10)
    assert errors == []
    assert inside == [previous] and installed == [{}]
    assert {signum: signal.getsignal(signum) for signum in STOP_SIGNALS} == previous


def test_install_stop_handlers_keeps_its_handlers_and_gives_back_the_ones_it_replaced(caller_handlers):
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    seen: list[int] = []
    replaced = install_stop_handlers(seen.append)
    assert replaced == previous
    os.kill(os.getpid(), signal.SIGTERM)
    assert wait_for(lambda: seen == [signal.SIGTERM])
    assert caller_handlers == []  # the fixture puts pytest's handlers back; nothing else does


def test_stop_request_asks_on_the_first_signal_and_interrupts_on_the_second(caller_handlers):
    firsts: list[str] = []
    stop = StopRequest(firsts.append)
    with handling_stop_signals(stop):
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert wait_for(lambda: stop.requested)
        assert stop.reason == "SIGTERM" and firsts == ["SIGTERM"]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            wait_for(lambda: False, timeout=2.0)  # the handler raises here, in the main thread
    assert stop.reason == "SIGTERM" and firsts == ["SIGTERM"]  # the second changed neither
    assert caller_handlers == []


def test_a_stop_requested_without_a_signal_makes_the_first_signal_a_second():
    firsts: list[str] = []
    stop = StopRequest(firsts.append)
    stop.request("KeyboardInterrupt")
    stop.request("later")
    assert stop.requested and stop.reason == "KeyboardInterrupt"
    with pytest.raises(KeyboardInterrupt):
        stop(signal.SIGINT)
    assert firsts == []


def test_stop_request_names_the_first_signal():
    stop = StopRequest()
    stop(signal.SIGINT)
    assert stop.reason == "SIGINT"
    with pytest.raises(KeyboardInterrupt):
        stop(signal.SIGTERM)
    assert stop.reason == "SIGINT"
