"""scripts/delay_proxy.py on its own, in this process on loopback: every chunk arrives in order, no sooner than its
delay after it was sent, each way; half closes pass through; a refused target closes the client."""

from __future__ import annotations

import asyncio
import time

import pytest

from .harness import import_script

delay_proxy = import_script("scripts", "delay_proxy")


async def echo_server() -> asyncio.Server:
    """Echoes every chunk back; half closes when the client does."""

    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while chunk := await reader.read(65536):
            writer.write(chunk)
            await writer.drain()
        writer.write_eof()
        await writer.drain()
        writer.close()

    return await asyncio.start_server(echo, "127.0.0.1", 0)


def run(coroutine) -> None:
    asyncio.run(asyncio.wait_for(coroutine, timeout=30))


@pytest.mark.parametrize("delay_ms", [0.0, 50.0])
def test_chunks_arrive_in_order_after_the_delay_each_way(delay_ms: float) -> None:
    async def scenario() -> None:
        server = await echo_server()
        target = server.sockets[0].getsockname()[1]
        async with delay_proxy.DelayProxy("127.0.0.1", 0, "127.0.0.1", target, delay_ms) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            messages = [f"{i:06d}".encode() * (1 + 500 * (i % 3)) for i in range(40)]  # 6 B to 9 kB
            sent = time.perf_counter()
            for message in messages:
                writer.write(message)
                await writer.drain()
                await asyncio.sleep(0.002)
            expected = b"".join(messages)
            first = await reader.readexactly(len(messages[0]))
            round_trip = time.perf_counter() - sent
            rest = await reader.readexactly(len(expected) - len(first))
            assert first + rest == expected  # every byte, in order
            # Out and back: the delay twice, at least; and not far more (loopback, a loaded machine).
            assert round_trip >= 2 * delay_ms / 1000 - 0.002
            assert round_trip < 2 * delay_ms / 1000 + 1.0
            writer.write_eof()  # our half close reaches the echo server, whose own comes back as an EOF here
            assert await reader.read() == b""
            writer.close()
            await writer.wait_closed()
            await asyncio.sleep(0.05)
            assert proxy.stats.connections == 1
            assert proxy.stats.bytes_up == proxy.stats.bytes_down == len(expected)
        server.close()
        await server.wait_closed()

    run(scenario())


def test_a_steady_stream_is_delayed_once_not_once_per_chunk() -> None:
    """200 chunks 5 ms apart through a 100 ms delay take about 1 s + 0.2 s, not 200 x 0.1 s."""

    async def scenario() -> None:
        server = await echo_server()
        target = server.sockets[0].getsockname()[1]
        async with delay_proxy.DelayProxy("127.0.0.1", 0, "127.0.0.1", target, 100.0) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            started = time.perf_counter()
            for i in range(200):
                writer.write(i.to_bytes(4, "big"))
                await writer.drain()
                await asyncio.sleep(0.005)
            data = await reader.readexactly(800)
            elapsed = time.perf_counter() - started
            assert [int.from_bytes(data[i : i + 4], "big") for i in range(0, 800, 4)] == list(range(200))
            assert 0.2 <= elapsed < 5.0, elapsed
            writer.close()
        server.close()
        await server.wait_closed()

    run(scenario())


def test_a_target_that_refuses_closes_the_client() -> None:
    async def scenario() -> None:
        closed = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = closed.sockets[0].getsockname()[1]
        closed.close()
        await closed.wait_closed()  # nothing listens on `port` now
        async with delay_proxy.DelayProxy("127.0.0.1", 0, "127.0.0.1", port, 10.0) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            assert await reader.read() == b""
            writer.close()
            assert proxy.stats.failed_connects == 1

    run(scenario())


def test_a_negative_delay_is_refused() -> None:
    with pytest.raises(ValueError, match="allowed: >= 0"):
        delay_proxy.DelayProxy("127.0.0.1", 0, "127.0.0.1", 1, -1.0)
