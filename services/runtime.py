"""What every dcrl service process shares at its Zenoh edge: inboxes, rejection counting, presence, status, stop.

Zenoh runs subscriber callbacks on its own threads; a callback that blocks stalls every key of the session (and can
make closing it time out). So callbacks here only copy the payload into a bounded queue or a latest-value slot and
return; decoding, validation and all work happen on the service's own thread.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from dcrl.core.signals import install_stop_handlers
from dcrl.protocol import Keys, ProtocolError, Status, Stop, check_chunk, decode_stop, encode_status, encode_stop
from dcrl.protocol.session import (
    STATUS_QOS,
    STOP_QOS,
    WIRE_ENCODING,
    PublisherQoS,
    SessionConfig,
    declare_publisher,
    open_session,
)

log = logging.getLogger("dcrl")

PARENT_PID_VARIABLE = "DCRL_PARENT_PID"
"""Set by a launcher for its children: a child whose parent is gone stops (no orphans after a SIGKILL)."""

T = TypeVar("T")


@dataclass(frozen=True)
class Received:
    key: str
    payload: bytes


class Inbox:
    """A bounded queue that a Zenoh callback fills without ever blocking.

    The flow control of the run keeps producers within the capacity; should a queue still be full, the message is
    counted in `overflowed` and logged, never lost without a trace.
    """

    def __init__(self, name: str, capacity: int) -> None:
        self.name = name
        self._queue: queue.Queue[Received] = queue.Queue(maxsize=capacity)
        self.overflowed = 0

    def callback(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait(Received(str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.overflowed += 1
            if self.overflowed == 1 or self.overflowed % 100 == 0:
                log.error("%s inbox full (%d messages overflowed so far)", self.name, self.overflowed)

    def get(self, timeout: float) -> Received | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def get_nowait(self) -> Received | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def __len__(self) -> int:
        return self._queue.qsize()


class KeyedInbox:
    """One bounded queue per key, read in turn: a client flooding one key cannot crowd out the others.

    The callback never blocks; a message that finds its key's queue full, or a new key when `max_keys` keys already
    have messages waiting, is counted in `overflowed` and logged (rate-limited), never lost without a trace.
    """

    def __init__(self, name: str, capacity_per_key: int, max_keys: int) -> None:
        self.name = name
        self.capacity_per_key = capacity_per_key
        self.max_keys = max_keys
        self.overflowed = 0
        self._ready = threading.Condition()
        self._queues: dict[str, collections.deque[Received]] = {}  # only keys with messages waiting, in turn order

    def callback(self, sample: zenoh.Sample) -> None:
        self.put(Received(str(sample.key_expr), sample.payload.to_bytes()))

    def put(self, message: Received) -> None:
        with self._ready:
            waiting = self._queues.get(message.key)
            if waiting is None and len(self._queues) < self.max_keys:
                waiting = self._queues[message.key] = collections.deque()
            accepted = waiting is not None and len(waiting) < self.capacity_per_key
            if accepted:
                waiting.append(message)  # type: ignore[union-attr]
                self._ready.notify()
            else:
                self.overflowed += 1
        if not accepted and (self.overflowed == 1 or self.overflowed % 1000 == 0):
            log.error("%s inbox full on %s (%d messages overflowed so far)", self.name, message.key, self.overflowed)

    def get_nowait(self) -> Received | None:
        """The oldest message of the key whose turn it is; that key goes to the back of the turn order."""
        with self._ready:
            return self._take()

    def get(self, timeout: float) -> Received | None:
        with self._ready:
            self._ready.wait_for(lambda: bool(self._queues), timeout)
            return self._take()

    def _take(self) -> Received | None:
        if not self._queues:
            return None
        key = next(iter(self._queues))
        waiting = self._queues.pop(key)
        message = waiting.popleft()
        if waiting:
            self._queues[key] = waiting  # re-inserted last: the next key's turn comes first
        return message

    def __len__(self) -> int:
        with self._ready:
            return sum(len(waiting) for waiting in self._queues.values())


class LatestSlot:
    """Keeps only the newest payload of a key: weights and curriculum states supersede each other.

    A payload replaced before anyone took it is counted in `superseded` (it was never decoded, so it is neither
    accepted nor rejected): received = taken + superseded, exactly, whatever a flood sends.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: Received | None = None
        self.superseded = 0

    def callback(self, sample: zenoh.Sample) -> None:
        self.put(Received(str(sample.key_expr), sample.payload.to_bytes()))

    def put(self, value: Received) -> None:
        with self._lock:
            self.superseded += self._value is not None
            self._value = value

    def take(self) -> Received | None:
        with self._lock:
            value, self._value = self._value, None
        return value


class Departures:
    """Counts the departures of a service's instances, crashes included, from their liveliness tokens.

    `take` returns True once after each departure, so a consumer drops what that service told it (a curriculum's
    goals) exactly when it went away, and keeps whatever the next instance publishes afterwards.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._untaken = 0
        self.total = 0

    def callback(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._lock:
                self._untaken += 1
                self.total += 1

    def take(self) -> bool:
        with self._lock:
            departed, self._untaken = self._untaken > 0, 0
        return departed


RECALL_EVERY_SECONDS = 2.0
"""How often a service asks a `latest/...` queryable again while it waits for a departed service's state."""


class Recall:
    """When to ask a departed service's `latest/...` queryable again: from its departure on, every `every` s, until
    a state of it arrives.

    A departure is not always one: a session that loses its router hears every liveliness token it knew as gone, so a
    service that never left looks departed too, and one that publishes only when its state changes (the curriculum)
    would not be heard from again for long. Asking `latest/...` is what a late joiner does; it gets the state at
    once from a service that is there, and nothing from one that is not.
    """

    def __init__(self, every: float = RECALL_EVERY_SECONDS) -> None:
        self.every = every
        self._due: float | None = None

    def departed(self, now: float) -> None:
        self._due = now

    def arrived(self) -> None:
        self._due = None

    def due(self, now: float) -> bool:
        """Whether to ask now (then not again for `every` s)."""
        if self._due is None or now < self._due:
            return False
        self._due = now + self.every
        return True


class LiveIncarnations:
    """The learner incarnations whose liveliness tokens are there now (`Keys.learner_incarnation`), kept from a
    liveliness subscriber with history: a token declared before this process subscribed counts too."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self._lock = threading.Lock()
        self._live: set[int] = set()

    def callback(self, sample: zenoh.Sample) -> None:
        incarnation = self.keys.incarnation_of(str(sample.key_expr))
        if incarnation is None:  # a learner's presence token by its instance name: no incarnation in it
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._live.discard(incarnation)
            else:
                self._live.add(incarnation)

    def live(self) -> frozenset[int]:
        with self._lock:
            return frozenset(self._live)


class Rejections:
    """Counts and logs malformed messages by key; a rejected message never reaches a buffer or crashes a loop."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.by_reason: Counter[str] = Counter()

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def decode(self, decoder: Callable[[bytes], T], message: Received) -> T | None:
        """The decoded message, or None after counting and logging why it was rejected."""
        try:
            return decoder(message.payload)
        except ProtocolError as error:
            self.reject(message.key, type(error).__name__, str(error))
            return None

    def reject(self, key: str, reason: str, detail: str) -> None:
        self.by_reason[reason] += 1
        # The first few of each kind in full, then one in a hundred: a flood of garbage cannot flood the log.
        if self.by_reason[reason] <= 5 or self.by_reason[reason] % 100 == 0:
            log.warning("%s rejected a message on %s (%s, %d so far): %s", self.service, key, reason,
                        self.by_reason[reason], detail)  # fmt: skip


class ServiceRuntime:
    """One service instance on the network: its session, presence token, status reports and stop signal.

    Use as a context manager; leaving it undeclares everything and closes the session, so no port stays bound.
    """

    def __init__(
        self,
        service: str,
        instance: str,
        keys: Keys,
        session_config: SessionConfig,
        status_interval: float = 1.0,
    ) -> None:
        self.service = service
        self.instance = instance
        self.keys = keys
        self.session_config = session_config
        self.status_interval = status_interval
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self.rejections = Rejections(f"{service}/{instance}")
        self._slots: list[LatestSlot] = []
        self._last_status = 0.0
        self._entities: list[Any] = []
        self.session: zenoh.Session | None = None

    def __enter__(self) -> ServiceRuntime:
        self.session = open_session(self.session_config)
        session = self.session
        self._entities.append(session.liveliness().declare_token(self.keys.presence(self.service, self.instance)))
        self._status_publisher = self.declare_publisher(self.keys.status(self.service, self.instance), STATUS_QOS)
        self._stops = self.latest_slot()
        self.subscribe(self.keys.stop, self._stops.callback)
        self._watch_parent()
        return self

    def __exit__(self, *exc: object) -> None:
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError as error:
                log.debug("undeclare failed: %s", error)
        self._entities.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    # --- declarations ----------------------------------------------------------------------------------------------

    def declare_publisher(self, key: str, qos: PublisherQoS) -> zenoh.Publisher:
        assert self.session is not None
        pub = declare_publisher(self.session, key, qos)
        self._entities.append(pub)
        return pub

    def latest_slot(self) -> LatestSlot:
        """A LatestSlot whose superseded messages the status reports (counter `superseded`)."""
        slot = LatestSlot()
        self._slots.append(slot)
        return slot

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        assert self.session is not None
        self._entities.append(self.session.declare_subscriber(key, callback))

    def watch_departures(self, service: str) -> Departures:
        """Departures of every instance of `service` from now on (a liveliness subscriber on its presence keys)."""
        assert self.session is not None
        departures = Departures()
        key = f"{self.keys.root}/presence/{check_chunk('service', service)}/*"
        self._entities.append(self.session.liveliness().declare_subscriber(key, departures.callback))
        return departures

    def watch_learner_incarnations(self) -> LiveIncarnations:
        """The learner incarnations that are there, now and from now on."""
        assert self.session is not None
        live = LiveIncarnations(self.keys)
        liveliness = self.session.liveliness()
        self._entities.append(liveliness.declare_subscriber(self.keys.learner_presence, live.callback, history=True))
        return live

    def declare_token(self, key: str) -> None:
        """A liveliness token on `key` for as long as this runtime is open (or its process lives)."""
        assert self.session is not None
        self._entities.append(self.session.liveliness().declare_token(key))

    def serve_latest(self, key: str, latest: Callable[[], bytes | None]) -> None:
        """A queryable that answers a late joiner with the newest encoded value (none yet: no reply)."""
        assert self.session is not None

        def reply(query: zenoh.Query) -> None:
            payload = latest()
            if payload is not None:
                query.reply(key, payload)

        self._entities.append(self.session.declare_queryable(key, reply, complete=True))

    def query_latest(self, selector: str, timeout: float = 2.0) -> list[Received]:
        assert self.session is not None
        replies = []
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                replies.append(Received(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return replies

    # --- stop and status -------------------------------------------------------------------------------------------

    def should_stop(self) -> bool:
        message = self._stops.take()
        if message is not None:
            stop = self.rejections.decode(decode_stop, message)
            if stop is not None:
                self.request_stop(f"stop message: {stop.reason}")
        return self.stop_requested.is_set()

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested.is_set():
            self.stop_reason = reason
            log.info("%s/%s stopping: %s", self.service, self.instance, reason)
            self.stop_requested.set()

    def publish_stop(self, reason: str) -> None:
        assert self.session is not None
        self.session.put(
            self.keys.stop,
            encode_stop(Stop(reason)),
            encoding=zenoh.Encoding(WIRE_ENCODING),
            congestion_control=STOP_QOS.congestion_control,
            priority=STOP_QOS.priority,
            express=STOP_QOS.express,
        )

    def publish_status(self, counters: dict[str, float], force: bool = False) -> None:
        now = time.time()
        if not force and now - self._last_status < self.status_interval:
            return
        self._last_status = now
        superseded = float(sum(slot.superseded for slot in self._slots))
        counters = {**counters, "rejected": float(self.rejections.total), "superseded": superseded}
        self._status_publisher.put(encode_status(Status(self.service, self.instance, now, counters)))

    def _watch_parent(self) -> None:
        watch_parent(self.request_stop, self.stop_requested)


def watch_parent(request_stop: Callable[[str], None], stopped: threading.Event) -> None:
    """Ask for a stop once the launching process (DCRL_PARENT_PID, set by a supervisor) is gone: no orphan outlives
    a SIGKILLed launcher. The one way every dcrl process learns it should stop is `request_stop`, fed by this, by
    signals and by stop messages."""
    parent = os.environ.get(PARENT_PID_VARIABLE)
    if not parent:
        return
    parent_pid = int(parent)

    def watch() -> None:
        while not stopped.wait(0.5):
            if os.getppid() != parent_pid:
                request_stop("the launching process is gone")
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def install_signal_handlers(stop: Callable[[str], None]) -> None:
    """SIGINT and SIGTERM ask for a clean stop instead of killing the process mid-write; a service's handlers last
    as long as its process, so nothing is restored."""
    install_stop_handlers(lambda signum: stop(f"signal {signal.Signals(signum).name}"))
