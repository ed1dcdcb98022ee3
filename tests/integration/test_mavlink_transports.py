"""TCP (with the peer dropping the connection and coming back) and serial (on a pty)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import Callable

from companion.link.mavlink import LinkState, MavlinkCodec, MavlinkConnection, dialect

HEARTBEAT = dialect.MAVLink_heartbeat_message(
    dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
)


async def _until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - polls state owned by other tasks
            await asyncio.sleep(0.01)


async def test_tcp_link_reconnects_after_the_peer_drops_it() -> None:
    codec = MavlinkCodec(1, 1)
    accepted = 0
    writers: list[asyncio.StreamWriter] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal accepted
        accepted += 1
        writers.append(writer)
        with contextlib.suppress(ConnectionError):
            while not writer.is_closing():
                writer.write(codec.encode(HEARTBEAT))
                await writer.drain()
                await asyncio.sleep(0.05)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server, MavlinkConnection(f"tcp:127.0.0.1:{port}") as link:
        await link.wait_connected(3.0)
        writers[0].close()  # the autopilot side drops the connection
        await _until(lambda: accepted == 2)  # the link opened a new one by itself
        n = link.stats.messages
        await _until(lambda: link.stats.messages > n + 2)
        assert link.stats.transport_errors >= 1
        assert link.state is LinkState.CONNECTED
        for w in writers:
            w.close()


async def test_serial_link_on_a_pty() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    codec = MavlinkCodec(1, 1)
    try:
        url = f"{os.ttyname(slave)},115200"
        async with MavlinkConnection(url) as link:
            for _ in range(3):
                frame = codec.encode(HEARTBEAT)
                os.write(master, frame[:7])  # a frame in two pieces: a byte stream
                await asyncio.sleep(0.02)
                os.write(master, frame[7:])
                await asyncio.sleep(0.02)
            await link.wait_connected(3.0)
            assert link.vehicle is not None and link.vehicle.system_id == 1
            # and what we send comes out of the port
            await asyncio.sleep(0.05)
            out = os.read(master, 4096)
            assert MavlinkCodec(9, 9).decode(out)[0].get_type() == "HEARTBEAT"
    finally:
        os.close(master)
        os.close(slave)
