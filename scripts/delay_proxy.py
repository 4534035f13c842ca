"""A TCP proxy that delays every chunk of bytes by a fixed time each way, keeping their order: added one-way latency
on a link, where `tc netem` is not to be had.

    python scripts/delay_proxy.py --listen 10.203.0.1:7448 --target 10.203.0.1:7447 --delay-ms 20

Each accepted connection gets its own connection to the target. In each direction a reader stamps every chunk it
reads with the time it is due (arrival + delay) and queues it; a writer sends the chunks in queue order, each not
before it is due. Order is kept (one queue per direction, due times never decrease) and the delay is added once per
chunk, not per byte: a chunk that waits behind an earlier one is not delayed twice. Bandwidth is not limited. The
queue holds at most `max_buffered` bytes per direction; past that the reader stops reading (TCP's own flow control
then holds the sender back), so a fast sender cannot make the proxy buffer without bound. An end of stream from
one side is passed on, once its earlier bytes are out, as a half close (write_eof); a reset or error on either
side closes both. TCP_NODELAY on both sockets: the proxy adds the delay it is asked for and no Nagle wait.

Prints `listening on HOST:PORT` (the port chosen when 0 was asked) once it accepts, then runs until SIGINT or
SIGTERM. Standard library only; `DelayProxy` is the same thing for asyncio code.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import socket
import sys
from collections.abc import Sequence
from dataclasses import dataclass

CHUNK = 64 * 1024
MAX_BUFFERED = 16 * 1024 * 1024
"""Bytes one direction may hold before the proxy stops reading from its sender."""


@dataclass
class ProxyStats:
    connections: int = 0
    open_connections: int = 0
    bytes_up: int = 0
    """From the clients to the target."""
    bytes_down: int = 0
    """From the target to the clients."""
    failed_connects: int = 0
    """Accepted connections whose target refused or could not be reached (closed at once)."""


def _no_delay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class _DelayLine:
    """One direction of one connection: chunks in, the same chunks out in order, each `delay` seconds later."""

    def __init__(self, delay: float, max_buffered: int) -> None:
        self.delay = delay
        self.max_buffered = max_buffered
        self._chunks: asyncio.Queue[tuple[float, bytes | None]] = asyncio.Queue()
        self._buffered = 0
        self._room = asyncio.Event()
        self._room.set()
        self.written = 0

    async def pump_in(self, reader: asyncio.StreamReader) -> None:
        loop = asyncio.get_running_loop()
        try:
            while True:
                await self._room.wait()
                chunk = await reader.read(CHUNK)
                due = loop.time() + self.delay
                if not chunk:
                    self._chunks.put_nowait((due, None))  # end of stream, after the bytes before it
                    return
                self._buffered += len(chunk)
                if self._buffered >= self.max_buffered:
                    self._room.clear()
                self._chunks.put_nowait((due, chunk))
        except (ConnectionError, OSError):
            self._chunks.put_nowait((loop.time(), b""))  # b"": the sender failed; close rather than half close
            raise

    async def pump_out(self, writer: asyncio.StreamWriter) -> None:
        """Write the chunks as they fall due (counting them in `written`); returns at the end of the stream."""
        loop = asyncio.get_running_loop()
        while True:
            due, chunk = await self._chunks.get()
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if chunk is None:
                if writer.can_write_eof():
                    writer.write_eof()
                return
            if not chunk:
                raise ConnectionResetError("the other side failed")
            writer.write(chunk)
            await writer.drain()
            self.written += len(chunk)
            self._buffered -= len(chunk)
            if self._buffered < self.max_buffered:
                self._room.set()


class DelayProxy:
    """Listens on `listen_host:listen_port` and forwards each connection to `target_host:target_port`, every chunk
    `delay_ms` later in each direction. `async with DelayProxy(...) as proxy:` serves; `proxy.port` is the port."""

    def __init__(
        self,
        listen_host: str,
        listen_port: int,
        target_host: str,
        target_port: int,
        delay_ms: float,
        max_buffered: int = MAX_BUFFERED,
    ) -> None:
        if delay_ms < 0:
            raise ValueError(f"delay_ms = {delay_ms}; allowed: >= 0")
        self.listen_host, self.listen_port = listen_host, listen_port
        self.target_host, self.target_port = target_host, target_port
        self.delay = delay_ms / 1000.0
        self.max_buffered = max_buffered
        self.stats = ProxyStats()
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    @property
    def port(self) -> int:
        assert self._server is not None, "not serving"
        return int(self._server.sockets[0].getsockname()[1])

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accepted, self.listen_host, self.listen_port)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def __aenter__(self) -> DelayProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _accepted(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        # close() cancels it once both sockets are closed: no error to report.
        with contextlib.suppress(asyncio.CancelledError):
            await self._connection(client_reader, client_writer)

    async def _connection(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self.stats.connections += 1
        self.stats.open_connections += 1
        try:
            try:
                target_reader, target_writer = await asyncio.open_connection(self.target_host, self.target_port)
            except OSError:
                self.stats.failed_connects += 1
                return
            try:
                await self._relay(client_reader, client_writer, target_reader, target_writer)
            finally:
                target_writer.close()
                with contextlib.suppress(ConnectionError, OSError):
                    await target_writer.wait_closed()
        finally:
            self.stats.open_connections -= 1
            client_writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await client_writer.wait_closed()
            self._tasks.discard(task)

    async def _relay(
        self,
        client_reader: asyncio.StreamReader,
        client_writer: asyncio.StreamWriter,
        target_reader: asyncio.StreamReader,
        target_writer: asyncio.StreamWriter,
    ) -> None:
        _no_delay(client_writer)
        _no_delay(target_writer)
        up, down = _DelayLine(self.delay, self.max_buffered), _DelayLine(self.delay, self.max_buffered)

        async def direction(line: _DelayLine, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            reading = asyncio.ensure_future(line.pump_in(reader))
            try:
                await line.pump_out(writer)
            finally:
                reading.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionError, OSError):
                    await reading

        upward = asyncio.ensure_future(direction(up, client_reader, target_writer))
        downward = asyncio.ensure_future(direction(down, target_reader, client_writer))
        try:
            # Both half closes pass through; an error in either direction ends the connection.
            await asyncio.wait({upward, downward}, return_when=asyncio.FIRST_EXCEPTION)
        finally:
            for task in (upward, downward):
                task.cancel()
            await asyncio.gather(upward, downward, return_exceptions=True)
            self.stats.bytes_up += up.written
            self.stats.bytes_down += down.written


def _host_port(text: str) -> tuple[str, int]:
    host, separator, port = text.rpartition(":")
    if not separator or not port.isdigit() or not host:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: HOST:PORT, e.g. 10.203.0.1:7448")
    return host.strip("[]"), int(port)


async def serve(listen: tuple[str, int], target: tuple[str, int], delay_ms: float) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    async with DelayProxy(*listen, *target, delay_ms) as proxy:
        print(f"listening on {listen[0]}:{proxy.port}, forwarding to {target[0]}:{target[1]} "
              f"with {delay_ms:g} ms each way", flush=True)  # fmt: skip
        await stop.wait()
        stats = proxy.stats
    print(f"stopped: {stats.connections} connections, {stats.bytes_up} bytes up, {stats.bytes_down} bytes down, "
          f"{stats.failed_connects} failed connects", flush=True)  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--listen", type=_host_port, required=True, help="HOST:PORT to accept on (port 0: any)")
    parser.add_argument("--target", type=_host_port, required=True, help="HOST:PORT to forward to")
    parser.add_argument("--delay-ms", type=float, required=True, help="added one-way latency, each direction")
    args = parser.parse_args(argv)
    if args.delay_ms < 0:
        parser.error("--delay-ms must be >= 0")
    asyncio.run(serve(args.listen, args.target, args.delay_ms))
    return 0


if __name__ == "__main__":
    sys.exit(main())
