"""TCP (with the peer dropping the connection and coming back) and serial (on a pty, and
hanging up as a USB adapter does); telemetry logs written from a byte stream; the
connection's lifecycle (entered once, cancelled while leaving, waiters and subscriptions
when it closes)."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import socket
import threading
import time
import tty
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.link import mavlink
from companion.link.mavlink import (
    Datagram,
    LinkClosed,
    LinkState,
    MavlinkCodec,
    MavlinkConnection,
    SerialTransport,
    TransportError,
    dialect,
)
from companion.link.tlog import TlogWriter, read_tlog

HEARTBEAT = dialect.MAVLink_heartbeat_message(
    dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
)


async def _until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - polls state owned by other tasks
            await asyncio.sleep(0.01)


def _beating(
    writers: list[asyncio.StreamWriter], interval_s: float = 0.05
) -> Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]:
    """A TCP autopilot's handler: a HEARTBEAT every `interval_s` to each peer until it is
    closed; each peer's writer is put in `writers` (the test closes them)."""
    codec = MavlinkCodec(1, 1)

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.append(writer)
        with contextlib.suppress(ConnectionError):
            while not writer.is_closing():
                writer.write(codec.encode(HEARTBEAT))
                await writer.drain()
                await asyncio.sleep(interval_s)

    return serve


@pytest.mark.parametrize("first_reopen_fails", [False, True])
async def test_tcp_link_reconnects_after_the_peer_drops_it(first_reopen_fails: bool) -> None:
    # With a first reopen that fails with an OSError no transport wrapped: the reader caught
    # only LinkError there, ended, and the link stayed down with the service up.
    writers: list[asyncio.StreamWriter] = []
    server = await asyncio.start_server(_beating(writers), "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server, MavlinkConnection(f"tcp:127.0.0.1:{port}") as link:
        await link.wait_connected(3.0)
        transport = link.transport
        real_open = transport.open
        failures = 0

        async def open_failing_once() -> None:
            nonlocal failures
            if failures == 0:
                failures += 1
                raise OSError(errno.EMFILE, "Too many open files")
            await real_open()

        if first_reopen_fails:
            transport.open = open_failing_once  # type: ignore[method-assign]
        writers[0].close()  # the autopilot side drops the connection
        await _until(lambda: len(writers) == 2, 5.0)  # the link opened a new one by itself
        assert failures == int(first_reopen_fails)
        assert link.stats.reconnects == 1
        n = link.stats.messages
        await _until(lambda: link.stats.messages > n + 2)
        assert link.stats.transport_errors >= 1
        assert link.state is LinkState.CONNECTED
        for w in writers:
            w.close()


@contextlib.contextmanager
def _pty(raw: bool = True) -> Iterator[tuple[int, int]]:
    """A pseudo-terminal (master, slave), the master raw where asked: a serial device and
    the autopilot's end of its line; both closed after."""
    master, slave = os.openpty()
    try:
        if raw:
            tty.setraw(master)
        yield master, slave
    finally:
        os.close(master)
        os.close(slave)


async def test_serial_link_on_a_pty() -> None:
    with _pty() as (master, slave):
        codec = MavlinkCodec(1, 1)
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


async def test_closing_a_serial_device_does_not_wait_for_the_read_threads_timeout() -> None:
    # The read thread waited on the device in steps of 0.2 s and saw the close only at the
    # end of one: 0.15 s here, closed 0.05 s into a wait; every reopen after a failed write
    # paid it too. A byte on a pipe now ends the wait, and the pipe is closed with the device.
    with _pty() as (_master, slave):
        before = _open_fds()
        for _ in range(3):
            transport = SerialTransport(os.ttyname(slave), 115200, clock=mavlink.MonotonicClock())
            await transport.open()
            await asyncio.sleep(0.05)
            t0 = time.monotonic()
            await transport.close()
            assert time.monotonic() - t0 < 0.1
        assert _open_fds() == before


class _HangingUpOs:
    """`os` as the serial transport sees it, but for a hang-up: what the kernel does when a
    USB serial adapter is pulled or the flight controller behind it reboots (reads find the
    device readable and return nothing, writes fail with EIO), until `back` is set."""

    def __init__(self) -> None:
        self.hung = threading.Event()

    def __getattr__(self, name: str) -> Any:
        return getattr(os, name)

    def read(self, fd: int, n: int) -> bytes:
        return b"" if self.hung.is_set() else os.read(fd, n)

    def write(self, fd: int, data: Any) -> int:
        if self.hung.is_set():
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return os.write(fd, data)


async def test_serial_link_reopens_the_device_after_it_hangs_up(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fake_os = _HangingUpOs()
    monkeypatch.setattr(mavlink, "os", fake_os)
    with _pty() as (master, slave):
        codec = MavlinkCodec(1, 1)
        os.set_blocking(master, False)

        def drain() -> None:
            with contextlib.suppress(BlockingIOError):
                while os.read(master, 4096):
                    pass

        url = f"{os.ttyname(slave)},115200"
        async with MavlinkConnection(url, heartbeat_interval_s=0.05) as link:
            os.write(master, codec.encode(HEARTBEAT))
            await link.wait_connected(3.0)
            transport = link.transport
            assert isinstance(transport, SerialTransport)
            fake_os.hung.set()
            # our heartbeats now fail to go out: the link must not fail with them
            await _until(lambda: transport.send_errors >= 1 and link.stats.reconnects >= 1)
            # and the device reads as readable with nothing in it: a hang-up, not silence
            errors = link.stats.transport_errors
            os.write(master, b"\x00")
            await _until(lambda: link.stats.transport_errors > errors)
            fake_os.hung.clear()  # the device is back
            drain()
            n = link.stats.messages

            async def heartbeats() -> None:
                while True:
                    os.write(master, codec.encode(HEARTBEAT))
                    await asyncio.sleep(0.05)

            feeding = asyncio.create_task(heartbeats())
            try:
                # reopened with its back-off (at most 5 s), it reads the autopilot again
                await _until(lambda: link.stats.messages >= n + 3, timeout_s=10.0)
            finally:
                feeding.cancel()
            assert link.state is LinkState.CONNECTED
            drain()
            # and our heartbeats go out again
            await _until(lambda: _readable(master) and len(os.read(master, 4096)) > 0)


def _readable(fd: int) -> bool:
    import select

    return bool(select.select([fd], [], [], 0.2)[0])


async def test_a_serial_device_opened_with_no_descriptor_left_for_its_pipe_is_closed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The wake-up pipe was made after the device was taken: EMFILE there raised a bare
    # OSError past the reopen loop and left the device's descriptor open.
    def no_pipe() -> tuple[int, int]:
        raise OSError(errno.EMFILE, "Too many open files")

    with _pty() as (_master, slave):
        before = _open_fds()
        monkeypatch.setattr(os, "pipe", no_pipe)
        transport = SerialTransport(os.ttyname(slave), 115200, clock=mavlink.MonotonicClock())
        with pytest.raises(TransportError, match="Too many open files"):
            await transport.open()
        monkeypatch.undo()
        assert _open_fds() == before
        assert transport._fd is None


async def test_a_serial_device_that_is_no_tty_is_refused_without_leaking_it(
    tmp_path: Path,
) -> None:
    path = tmp_path / "not-a-tty"
    path.write_bytes(b"")
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(5):
        with pytest.raises(TransportError):
            await SerialTransport(str(path), 115200, clock=mavlink.MonotonicClock()).open()
    assert len(os.listdir("/proc/self/fd")) == before


async def test_a_telemetry_log_of_a_byte_stream_holds_one_frame_a_record(
    tmp_path: Path,
) -> None:
    codec = MavlinkCodec(1, 1)
    frames = [codec.encode(HEARTBEAT) for _ in range(6)]
    stream = b"".join(frames)

    served: list[asyncio.Task[None]] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        served.append(asyncio.current_task())  # type: ignore[arg-type]
        try:
            # several frames in one write, then one cut in two: chunks are not frames
            writer.write(stream[: len(frames[0]) * 3 + 5])
            await writer.drain()
            await asyncio.sleep(0.1)
            writer.write(stream[len(frames[0]) * 3 + 5 :])
            await writer.drain()
            with contextlib.suppress(ConnectionError):
                await reader.read()
        finally:
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    log = tmp_path / "link.tlog"
    with TlogWriter(log) as writer:
        async with (
            server,
            MavlinkConnection(
                f"tcp:127.0.0.1:{port}", recorder=writer.record, send_heartbeat=False
            ) as link,
        ):
            await _until(lambda: link.stats.messages == 6)
        await asyncio.wait_for(asyncio.gather(*served), 3.0)  # the peer sees the link close
    records = list(read_tlog(log, strict=True))
    assert [r.frame for r in records] == frames


async def test_a_failing_telemetry_log_does_not_stop_the_link() -> None:
    writers: list[asyncio.StreamWriter] = []

    def full_card(frame: bytes, t_s: float) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    server = await asyncio.start_server(_beating(writers, 0.02), "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with (
        server,
        MavlinkConnection(
            f"tcp:127.0.0.1:{port}", recorder=full_card, heartbeat_interval_s=0.05
        ) as link,
    ):
        await link.wait_connected(3.0)
        await _until(lambda: link.stats.messages > 5 and link.stats.heartbeats_sent > 2)
        assert link.stats.record_errors >= link.stats.messages
        assert link.state is LinkState.CONNECTED
        for w in writers:
            w.close()


TARGET = dialect.MAVLink_landing_target_message(
    0, 0, dialect.MAV_FRAME_BODY_FRD, 0.1, -0.2, 3.0, 0.0, 0.0, 1.0, 2.0, 3.0, [1, 0, 0, 0], 2, 1
)


def _drain_all(fd: int) -> bytes:
    out = bytearray()
    while _readable(fd):
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        out += chunk
    return bytes(out)


async def test_a_full_serial_line_drops_whole_frames_without_blocking_the_loop() -> None:
    # Nobody reads the far end (a radio link slower than the traffic, a flight controller
    # that stopped reading): frames must be dropped and counted, never waited for on the
    # event loop (the transport used to wait 20 ms per frame), and never cut: every frame
    # that was taken arrives whole once the line drains.
    with _pty() as (master, slave):
        async with MavlinkConnection(
            f"{os.ttyname(slave)},115200", send_heartbeat=False, timesync_interval_s=0.0
        ) as link:
            frame_len = len(link.codec.encode(TARGET))
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            taken = [link.send(TARGET) for _ in range(2000)]
            elapsed_s = loop.time() - t0
            assert elapsed_s < 1.0  # 20 ms a dropped frame would be over 20 s
            assert True in taken and False in taken
            assert taken.count(True) * frame_len > 4096  # the driver's buffer was filled
            assert link.stats.sent == taken.count(True)
            assert link.stats.send_dropped == taken.count(False)
            # the line drains: the rest of the frame the driver took part of follows, and
            # sending works again
            received = _drain_all(master)
            await asyncio.sleep(0.05)
            received += _drain_all(master)
            assert link.send(TARGET)
            await asyncio.sleep(0.05)
            received += _drain_all(master)
            decoder = MavlinkCodec(9, 9)
            messages = decoder.decode(received)
            assert len(messages) == link.stats.sent
            assert {m.get_type() for m in messages} == {"LANDING_TARGET"}
            assert decoder.stats.bad_data == {}


async def test_a_tcp_peer_that_stops_reading_gets_no_backlog_of_old_frames() -> None:
    # asyncio would buffer without bound behind it, and the kernel's send buffer holds
    # megabytes: a landing target delivered seconds late is read by ArduPilot as a new one.
    stalled = asyncio.Event()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await stalled.wait()  # never reads
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        async with MavlinkConnection(
            f"tcp:127.0.0.1:{port}", send_heartbeat=False, timesync_interval_s=0.0
        ) as link:
            sent_before_drop = 0
            for _ in range(200_000):
                if not link.send(TARGET):
                    break
                sent_before_drop += 1
            assert link.stats.send_dropped == 1
            transport = link.transport
            assert isinstance(transport, mavlink.TcpTransport)
            writer = transport._writer
            assert writer is not None
            backlog = writer.transport.get_write_buffer_size() + mavlink._unsent_bytes(
                writer.get_extra_info("socket")
            )
            frame_len = len(link.codec.encode(TARGET))
            assert backlog > mavlink.MAX_SEND_BACKLOG_BYTES
            assert backlog <= mavlink.MAX_SEND_BACKLOG_BYTES + frame_len
            assert link.stats.sent == sent_before_drop
        stalled.set()


def test_serial_backlog_is_the_line_time_of_the_queued_bytes() -> None:
    assert mavlink.serial_backlog_s(5760, 57600) == pytest.approx(1.0)
    assert mavlink.serial_backlog_s(0, 921600) == 0.0
    assert mavlink.serial_backlog_s(-1, 921600) == 0.0  # a driver's garbage is no backlog


class _HeldSelect:
    """`select` as the serial read thread sees it, but held after each wait while `hold` is
    set, until `release` is: the thread then takes as long as it likes to see its stop."""

    def __init__(self) -> None:
        import select

        self._select = select
        self.hold = threading.Event()
        self.release = threading.Event()

    def select(self, *args: Any) -> Any:
        ready = self._select.select(*args)
        if self.hold.is_set():
            self.release.wait(5.0)
        return ready


def _open_fds() -> set[int]:
    return {int(name) for name in os.listdir("/proc/self/fd")}


async def test_a_second_cancellation_while_leaving_still_closes_the_serial_device(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The close waits for the read thread (it reads the descriptor, which must not be closed
    # or reused under it); a second cancellation meanwhile used to end that wait and leave
    # the device open.
    held = _HeldSelect()
    monkeypatch.setattr(mavlink, "select", held)
    with _pty(raw=False) as (_master, slave):
        try:
            before = _open_fds()
            link = MavlinkConnection(f"{os.ttyname(slave)},115200")
            entered = asyncio.Event()

            async def run() -> None:
                async with link:
                    entered.set()
                    await asyncio.sleep(30)

            task = asyncio.create_task(run())
            await entered.wait()
            transport = link.transport
            assert isinstance(transport, SerialTransport)
            held.hold.set()
            task.cancel()
            await _until(transport._stop.is_set)  # closing, the read thread still held
            task.cancel()
            await asyncio.sleep(0.05)
            held.release.set()
            with pytest.raises(asyncio.CancelledError):
                await task
            assert transport._fd is None
            assert _open_fds() == before
        finally:
            held.release.set()


async def test_leaving_the_link_while_it_reopens_a_serial_device(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The reader, reopening the device after a failed write, waits in close() for the read
    # thread when the link is left: cancelled there, it used to leave the device open and
    # make the caller's `async with` raise CancelledError, though nothing cancelled it.
    fake_os = _HangingUpOs()
    monkeypatch.setattr(mavlink, "os", fake_os)
    held = _HeldSelect()
    monkeypatch.setattr(mavlink, "select", held)
    with _pty() as (master, slave):
        try:
            before = _open_fds()
            link = MavlinkConnection(f"{os.ttyname(slave)},115200", heartbeat_interval_s=0.05)
            async with link:
                os.write(master, MavlinkCodec(1, 1).encode(HEARTBEAT))
                await link.wait_connected(3.0)
                transport = link.transport
                assert isinstance(transport, SerialTransport)
                held.hold.set()
                fake_os.hung.set()  # the next heartbeat's write fails: the reader reopens
                await _until(transport._stop.is_set)
                assert transport._fd is not None  # the reader is in close(), the thread held
                asyncio.get_running_loop().call_later(0.05, held.release.set)
            assert transport._fd is None
            assert _open_fds() == before
        finally:
            held.release.set()


async def test_a_hang_up_seen_by_both_reads_and_writes_reopens_the_device_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A USB adapter pulled fails the writes and the reads: both reported it, and the second
    # report, read after the reopen, closed the device just reopened (and doubled the
    # back-off).
    fake_os = _HangingUpOs()
    monkeypatch.setattr(mavlink, "os", fake_os)
    with _pty() as (master, slave):
        codec = MavlinkCodec(1, 1)
        async with MavlinkConnection(
            f"{os.ttyname(slave)},115200", heartbeat_interval_s=0.05
        ) as link:
            os.write(master, codec.encode(HEARTBEAT))
            await link.wait_connected(3.0)
            transport = link.transport
            assert isinstance(transport, SerialTransport)
            fake_os.hung.set()
            await _until(lambda: transport.send_errors >= 1)  # a write failed first
            os.write(master, b"\x00")  # and the read thread finds it readable and empty
            await _until(lambda: link.stats.reconnects == 1 or transport._fd is None)
            fake_os.hung.clear()  # back before the reopen (0.2 s after the close)
            await _until(lambda: link.stats.reconnects >= 1)
            await asyncio.sleep(0.6)  # a second reopen would have come by now
            assert link.stats.reconnects == 1
            assert link.stats.transport_errors == 1


async def test_a_connection_is_entered_once() -> None:
    link = MavlinkConnection("udpin:127.0.0.1:0")

    async def enter() -> None:
        await link.__aenter__()

    results = await asyncio.gather(enter(), enter(), return_exceptions=True)
    # two tasks at once: the second is refused while the first opens (it used to open a
    # second socket over the first and start a second set of tasks)
    assert results[0] is None
    assert isinstance(results[1], RuntimeError)
    assert "entered twice" in str(results[1])
    with pytest.raises(RuntimeError, match="entered twice"):
        await link.__aenter__()
    await link.__aexit__(None, None, None)
    with pytest.raises(RuntimeError, match="cannot be reopened"):
        await link.__aenter__()


async def test_waiters_and_subscribers_learn_that_the_link_closed() -> None:
    async with MavlinkConnection("udpin:127.0.0.1:0") as link:
        connected = asyncio.create_task(link.wait_connected())
        sub = link.subscribe()
        message = asyncio.create_task(sub.get())
        await asyncio.sleep(0.05)
    # they used to wait for ever
    async with asyncio.timeout(1.0):
        with pytest.raises(LinkClosed):
            await connected
        with pytest.raises(LinkClosed):
            await message
    with pytest.raises(LinkClosed):
        link.subscribe()
    with pytest.raises(LinkClosed):  # was LinkNotReady: "no autopilot heard yet"
        await link.command_long(dialect.MAV_CMD_REQUEST_MESSAGE, (1.0,))


async def test_a_cancelled_consumer_leaves_no_subscription_behind() -> None:
    codec = MavlinkCodec(1, 1)
    async with MavlinkConnection("udpin:127.0.0.1:0", send_heartbeat=False) as link:

        def heartbeat() -> None:
            link.handle_datagram(Datagram(codec.encode(HEARTBEAT), None, link.clock.now_s()))

        got: list[object] = []

        async def consume() -> None:
            async for rx in link.subscribe(["HEARTBEAT"], maxsize=1):
                got.append(rx)

        consumer = asyncio.create_task(consume())
        await asyncio.sleep(0)
        heartbeat()
        await _until(lambda: len(got) == 1)
        consumer.cancel()
        with pytest.raises(asyncio.CancelledError):
            await consumer
        for _ in range(5):
            heartbeat()
        # a subscription left behind fills, and counts every message after as dropped
        assert link.stats.subscriber_dropped == 0
        with link.subscribe(["HEARTBEAT"], maxsize=1) as sub:
            heartbeat()
            assert (await sub.get()).msg.get_type() == "HEARTBEAT"
        with pytest.raises(LinkClosed):
            await sub.get()
        for _ in range(3):
            heartbeat()
        assert link.stats.subscriber_dropped == 0


async def test_udp_to_a_host_name_resolves_it_once_when_it_opens(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # sent to by name, every frame looked the name up again inside the event loop (seconds
    # each where no DNS server answers), and a name that never resolved was only counted
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    port = peer.getsockname()[1]
    loop = asyncio.get_running_loop()
    lookups: list[str] = []
    real_getaddrinfo = loop.getaddrinfo

    async def counted(host: Any, *args: Any, **kwargs: Any) -> Any:
        lookups.append(host)
        return await real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(loop, "getaddrinfo", counted)
    transport = mavlink.UdpTransport(
        "localhost", port, server=False, clock=mavlink.MonotonicClock()
    )
    await transport.open()
    try:
        for _ in range(5):
            assert transport.send(b"frame")
        for _ in range(5):
            assert peer.recvfrom(64)[0] == b"frame"
        assert lookups == ["localhost"]
    finally:
        await transport.close()
        peer.close()

    async def unresolvable(*args: Any, **kwargs: Any) -> Any:
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(loop, "getaddrinfo", unresolvable)
    nowhere = mavlink.UdpTransport(
        "gcs.example", port, server=False, clock=mavlink.MonotonicClock()
    )
    with pytest.raises(TransportError, match=r"cannot resolve gcs\.example"):
        await nowhere.open()


async def test_a_tcp_connect_that_is_never_answered_gives_up_in_its_time() -> None:
    # A peer that drops the SYNs (here: a listener whose backlog is full) held the open for
    # two minutes, whatever timeout `autopilot check` had been given.
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(0)
    port = listener.getsockname()[1]
    fillers = []
    try:
        for _ in range(4):  # never accepted: the backlog fills, and later SYNs go unanswered
            filler = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            filler.setblocking(False)
            with contextlib.suppress(BlockingIOError):
                filler.connect(("127.0.0.1", port))
            fillers.append(filler)
        await asyncio.sleep(0.1)
        transport = mavlink.TcpTransport(
            "127.0.0.1", port, clock=mavlink.MonotonicClock(), connect_timeout_s=0.5
        )
        started = time.monotonic()
        with pytest.raises(TransportError, match=r"no connection within 0\.5 s"):
            await transport.open()
        assert time.monotonic() - started < 3.0
    finally:
        for filler in fillers:
            filler.close()
        listener.close()
