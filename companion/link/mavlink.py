"""Async MAVLink connection over pymavlink: udp/tcp/serial, heartbeat, signing, reconnect.

pymavlink is used only as a codec here (its generated MAVLink 2 dialect: framing, CRC,
signing); the bytes move through asyncio transports, so the event loop never blocks. The one
blocking device, a serial port, is read in a worker thread (`run_in_executor`) and handed to
the loop with `call_soon_threadsafe`. Every transport feeds one bounded queue that counts what
it drops. Sending never waits either: a frame that would sit behind more than a bounded backlog
(a serial line slower than the traffic, a TCP peer that stopped reading) is dropped and
counted (`LinkStats.send_dropped`), since a landing target delivered late is read by ArduPilot
as a new one (it ignores `time_usec`).

`MavlinkConnection` is an async context manager that owns its tasks (reader, heartbeat,
watchdog, time sync) in one TaskGroup. It finds the autopilot from its HEARTBEAT (system and
component id, ArduPilot or PX4 from the `autopilot` field), ignores other systems, declares
the link lost after `heartbeat_timeout_s` without a heartbeat (and refuses to send targets
while lost), and picks the vehicle up again by itself when heartbeats return. Bad input
(garbage, truncated frames, bad CRC, unknown ids, bad signatures, floods) never escapes:
it is counted in `LinkStats` and logged at a bounded rate.

This is the only module that imports pymavlink; the rest of `link/` and `sim/` use the
dialect through `dialect` below. `estimation/` and `vision/` never import `link/`.

Exceptions::

    LinkError (Exception)
     ├─ ConnectionUrlError (+ValueError)  the connection string cannot be understood
     ├─ TransportError (+OSError)         the transport could not be opened
     ├─ LinkNotReady                      no autopilot heard yet, or the link is lost
     ├─ LinkClosed                        used outside its `async with`
     └─ CommandFailed
         ├─ CommandDenied                 the autopilot answered COMMAND_ACK with a refusal
         └─ CommandTimeout                no COMMAND_ACK after every retry
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import hashlib
import hmac
import ipaddress
import logging
import math
import os
import select
import socket
import string
import sys
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable, Coroutine, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as dialect

from companion.clock import BootTime, Clock, MonotonicClock, TimeSync
from companion.link.endpoint import Endpoint, EndpointError, parse_endpoint
from companion.link.worker import wait_out

__all__ = [
    "CommandDenied",
    "CommandFailed",
    "CommandTimeout",
    "ConnectionUrlError",
    "Flavour",
    "LinkClosed",
    "LinkError",
    "LinkNotReady",
    "LinkState",
    "LinkStats",
    "MavlinkCodec",
    "MavlinkConnection",
    "Message",
    "Received",
    "TransportError",
    "VehicleIdentity",
    "dialect",
    "load_signing_key",
    "open_transport",
]

log = logging.getLogger(__name__)

#: a decoded pymavlink message (the dialect's generated classes are untyped)
Message = Any

# HEARTBEAT types that are never the autopilot. Peripherals on the vehicle's bus send
# HEARTBEATs that the autopilot forwards, some with its own system id and autopilot field
# (ArduRemoteID: type ODID, autopilot ARDUPILOTMEGA, component 236): taken for it, the
# link would read that component's (absent) attitude.
_NOT_AUTOPILOT_TYPES = frozenset(
    {
        dialect.MAV_TYPE_GCS,
        dialect.MAV_TYPE_ONBOARD_CONTROLLER,
        dialect.MAV_TYPE_GIMBAL,
        dialect.MAV_TYPE_CAMERA,
        dialect.MAV_TYPE_ADSB,
        dialect.MAV_TYPE_ANTENNA_TRACKER,
        dialect.MAV_TYPE_CHARGING_STATION,
        dialect.MAV_TYPE_FLARM,
        dialect.MAV_TYPE_SERVO,
        dialect.MAV_TYPE_ODID,
        dialect.MAV_TYPE_BATTERY,
        dialect.MAV_TYPE_PARACHUTE,
        dialect.MAV_TYPE_LOG,
        dialect.MAV_TYPE_OSD,
        dialect.MAV_TYPE_IMU,
        dialect.MAV_TYPE_GPS,
        dialect.MAV_TYPE_WINCH,
        dialect.MAV_TYPE_ILLUMINATOR,
        dialect.MAV_TYPE_GRIPPER,
    }
)


# --------------------------------------------------------------------------- exceptions


class LinkError(Exception):
    """Base of every error raised by the MAVLink link."""


class ConnectionUrlError(LinkError, EndpointError):
    """The connection string cannot be understood (`link.endpoint`)."""


class TransportError(LinkError, OSError):
    """The transport could not be opened."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"cannot open {url!r}: {reason}")


class LinkNotReady(LinkError):
    """No autopilot is connected (none heard yet, or its heartbeat was lost)."""


class LinkClosed(LinkError):
    """The connection is not open (never entered, or already left)."""


class CommandFailed(LinkError):
    """A COMMAND_LONG did not succeed."""

    def __init__(self, command: int, message: str) -> None:
        self.command = command
        super().__init__(message)


class CommandDenied(CommandFailed):
    """The autopilot answered with a MAV_RESULT other than ACCEPTED (or IN_PROGRESS)."""

    def __init__(self, command: int, result: int) -> None:
        self.result = result
        super().__init__(
            command,
            f"command {_enum_name('MAV_CMD', command)} refused: {_enum_name('MAV_RESULT', result)}",
        )


class CommandTimeout(CommandFailed):
    """No COMMAND_ACK came back after every try."""

    def __init__(self, command: int, tries: int) -> None:
        self.tries = tries
        super().__init__(
            command, f"command {_enum_name('MAV_CMD', command)}: no COMMAND_ACK after {tries} tries"
        )


def _enum_name(enum_name: str, value: int) -> str:
    entry = dialect.enums.get(enum_name, {}).get(value)
    return f"{entry.name}" if entry is not None else f"{enum_name}({value})"


# --------------------------------------------------------------------------- helpers


class RateLimitedLog:
    """Logs each kind of event at most once per `interval_s`, saying how many were skipped."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._skipped: Counter[str] = Counter()

    def warning(self, key: str, now_s: float, msg: str, *args: object) -> None:
        self._emit(logging.WARNING, key, now_s, msg, *args)

    def info(self, key: str, now_s: float, msg: str, *args: object) -> None:
        self._emit(logging.INFO, key, now_s, msg, *args)

    def _emit(self, level: int, key: str, now_s: float, msg: str, *args: object) -> None:
        last = self._last.get(key)
        if last is not None and now_s - last < self._interval_s:
            self._skipped[key] += 1
            return
        skipped = self._skipped.pop(key, 0)
        self._last[key] = now_s
        suffix = f" ({skipped} more like it not logged)" if skipped else ""
        self._log.log(level, msg + suffix, *args)


def load_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 32 raw bytes, or 64 hex digits, or any
    other text, whose SHA-256 is the key (as MAVProxy's `signing setup PASSPHRASE`).

    A 32-byte file that is all text (printable ASCII, tabs, line ends) is a passphrase: a
    31-character one with its newline, or 32 characters without one (a random key is all
    text once in about 10**13). Text of 60 to 68 characters that is hex digits but for at
    most two, and no 64-digit key, is refused as a mistyped hex key."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise TransportError(str(path), f"cannot read signing key: {exc}") from exc
    if len(raw) == 32 and not all(0x20 <= b < 0x7F or b in b"\t\r\n" for b in raw):
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if len(text) == 64:
        with contextlib.suppress(ValueError):
            return bytes.fromhex(text)
    not_hex = sum(c not in string.hexdigits for c in text)
    if abs(len(text) - 64) <= 4 and not_hex <= 2:
        # a hex key with a digit dropped, added or mistyped: hashed as a passphrase, it
        # gave another key, and signing failed only against the autopilot
        raise TransportError(
            str(path),
            f"signing key looks like a hex key but is not one ({len(text)} characters, "
            f"{not_hex} not hex digits; a hex key is 64 hex digits)",
        )
    if not text:
        raise TransportError(str(path), "signing key file is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


# --------------------------------------------------------------------------- codec


@dataclass(slots=True)
class CodecStats:
    """What the decoder saw that was not a usable message."""

    bad_data: Counter[str] = field(default_factory=Counter)
    unknown_ids: int = 0
    parser_errors: int = 0


def _bad_data_kind(reason: str) -> str:
    lowered = reason.lower()
    if "signature" in lowered:
        return "bad_signature"
    if "crc" in lowered:
        return "bad_crc"
    if "prefix" in lowered:
        return "garbage"
    if "length" in lowered:
        return "bad_length"
    return "malformed"


MAX_PARKED_STREAMS = 16
"""Senders whose partial frame the codec keeps while another's datagrams are decoded."""


class MavlinkCodec:
    """MAVLink 2 framing for one endpoint: encode with our ids (signed when a key is set),
    decode bytes into messages. Never raises on bad input; `stats` counts it."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        accept_unsigned: bool = False,
        signing_timestamp: int | None = None,
    ) -> None:
        self._mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._stream: object = None
        self._parked: dict[object, tuple[bytearray, int]] = {}
        self.stats = CodecStats()
        self.system_id = system_id
        self.component_id = component_id
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(signing_key)}")
            signing = self._mav.signing
            signing.secret_key = signing_key
            signing.link_id = link_id
            signing.sign_outgoing = True
            # MAVLink timestamps: 10 us units since 2015-01-01. A board without a real-time
            # clock may boot in 2000: then 0 (a negative one cannot be packed), and the
            # autopilot's own timestamps raise ours as its signed frames come in.
            signing.timestamp = (
                signing_timestamp
                if signing_timestamp is not None
                else max(0, int((time.time() - 1420070400) * 100_000))
            )
            signing.allow_unsigned_callback = (
                (lambda _mav, _msgid: True) if accept_unsigned else None
            )
            self._mav.check_signature = self._check_signature

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's `check_signature` with the signature checked before the timestamp.

        pymavlink records a frame's timestamp as its stream's newest before it checks the
        signature, so one frame with a corrupt timestamp (the CRC does not cover the
        signature block) or one forged frame stamped ahead made every genuine frame of that
        stream "old", for good. The MAVLink C library (ArduPilot, PX4) checks first."""
        signing = self._mav.signing
        assert signing.secret_key is not None
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], src_system, src_component)
        newest = signing.stream_timestamps.get(stream)
        if newest is not None:
            if timestamp <= newest:
                return False  # a replay, or out of order
        elif timestamp + 6_000_000 < signing.timestamp:
            return False  # a new stream more than a minute behind ours
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    @property
    def signing(self) -> bool:
        """Whether outgoing frames are signed and incoming ones checked."""
        return self._mav.signing.secret_key is not None

    @property
    def signature_counts(self) -> dict[str, int]:
        """pymavlink's signing counters (good, bad, unsigned accepted, rejected)."""
        s = self._mav.signing
        return {
            "good": s.goodsig_count,
            "bad": s.badsig_count,
            "unsigned_accepted": s.unsigned_count,
            "rejected": s.reject_count,
        }

    def encode(self, msg: Message) -> bytes:
        """The frame of `msg` from our ids, with the next sequence number (signed if set)."""
        buf = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def reset(self) -> None:
        """Drops a partly received frame."""
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = dialect.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False

    def decode(self, data: bytes, stream: object = None) -> list[Message]:
        """Every complete, valid message in `data` (and any bytes held from before).

        `stream` names the byte stream `data` continues (a UDP sender's address): a frame
        one datagram ends in the middle of is finished by the next datagram of the same
        sender (a transparent serial-to-UDP bridge cuts anywhere), never by another's."""
        if stream != self._stream:
            self._switch_stream(stream)
        try:
            parsed = self._mav.parse_buffer(data) or []
        except Exception:  # the codec is third-party: nothing it raises may escape
            self.stats.parser_errors += 1
            log.debug("pymavlink parser error", exc_info=True)
            self.reset()
            return []
        out = []
        for msg in parsed:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.stats.bad_data[_bad_data_kind(str(msg.reason))] += 1
            elif kind.startswith("UNKNOWN_"):
                self.stats.unknown_ids += 1
            else:
                out.append(msg)
        return out

    def _switch_stream(self, stream: object) -> None:
        """Parks the parser's partial frame under the current stream, takes `stream`'s."""
        mav = self._mav
        if mav.buf_len():
            self._parked[self._stream] = (mav.buf[mav.buf_index :], mav.expected_length)
            while len(self._parked) > MAX_PARKED_STREAMS:
                del self._parked[next(iter(self._parked))]  # the oldest
        self.reset()
        self._stream = stream
        parked = self._parked.pop(stream, None)
        if parked is not None:
            mav.buf, mav.expected_length = bytearray(parked[0]), parked[1]


# --------------------------------------------------------------------------- transports


@dataclass(frozen=True, slots=True)
class Datagram:
    """Bytes as they arrived, with where from (a UDP address, else None) and when."""

    data: bytes
    peer: tuple[str, int] | None
    t_rx_s: float


class Transport(Protocol):
    """Moves bytes; owned by the connection."""

    description: str

    async def open(self) -> None: ...

    async def recv(self) -> Datagram:
        """The next chunk of bytes; raises `ConnectionError` if the transport dropped."""
        ...

    def send(self, data: bytes) -> bool:
        """Best-effort, non-blocking send of one whole frame: True where it went to the OS
        (all of it, or the rest queued behind the part it took), False where it was dropped
        (no peer yet, closed, or the output backed up)."""
        ...

    def set_peer(self, peer: tuple[str, int] | None) -> None:
        """Where replies go (UDP server only): the autopilot's address."""
        ...

    @property
    def datagram_boundaries(self) -> bool:
        """True where one recv is one packet (UDP): each sender's packets are decoded as
        its own byte stream."""
        ...

    @property
    def dropped(self) -> int:
        """Chunks dropped because the receive queue was full."""
        ...

    async def close(self) -> None: ...


class _Inbox:
    """A bounded queue between a transport's callbacks and the reader; drops the oldest."""

    def __init__(self, maxsize: int) -> None:
        self.queue: asyncio.Queue[Datagram | BaseException] = asyncio.Queue(maxsize)
        self.dropped = 0

    def put(self, item: Datagram | BaseException) -> None:
        if self.queue.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)

    async def get(self) -> Datagram:
        item = await self.queue.get()
        if isinstance(item, BaseException):
            raise item
        return item


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, inbox: _Inbox, clock: Clock) -> None:
        self.inbox = inbox
        self.clock = clock
        self.send_errors = 0

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.inbox.put(Datagram(bytes(data), (addr[0], addr[1]), self.clock.now_s()))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while the peer is away: expected, not fatal.
        self.send_errors += 1


class UdpTransport:
    """UDP: `server` binds host:port and replies to the autopilot's address (udpin);
    otherwise sends to host:port from an ephemeral port (udpout)."""

    def __init__(
        self, host: str, port: int, *, server: bool, clock: Clock, queue_size: int = 1024
    ) -> None:
        self.host, self.port, self.server = host, port, server
        self.description = f"{'udpin' if server else 'udpout'}:{host}:{port}"
        self._clock = clock
        self._inbox = _Inbox(queue_size)
        self._transport: asyncio.DatagramTransport | None = None
        self._protocol: _UdpProtocol | None = None
        self._peer: tuple[str, int] | None = None if server else (host, port)
        self._last_sender: tuple[str, int] | None = None

    @property
    def datagram_boundaries(self) -> bool:
        return True

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound address (useful after binding port 0)."""
        if self._transport is None:
            raise LinkClosed("transport not open")
        name = self._transport.get_extra_info("sockname")
        return (str(name[0]), int(name[1]))

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        protocol = _UdpProtocol(self._inbox, self._clock)
        self._protocol = protocol
        if not self.server:
            # a host name resolved once, here: sent to by name, every frame looked it up
            # again in the event loop (seconds each where no DNS server answers)
            self._peer = (await self._resolved(loop), self.port)
        local = (self.host, self.port) if self.server else ("127.0.0.1", 0)
        if not self.server and self._peer is not None and self._peer[0] != "127.0.0.1":
            local = ("0.0.0.0", 0)
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: protocol, local_addr=local, family=socket.AF_INET
            )
        except OSError as exc:
            raise TransportError(self.description, str(exc)) from exc
        self._transport = transport

    async def _resolved(self, loop: asyncio.AbstractEventLoop) -> str:
        """The IPv4 address of `host` (itself where it is one)."""
        try:
            return str(ipaddress.IPv4Address(self.host))
        except ValueError:
            pass
        try:
            infos = await loop.getaddrinfo(
                self.host, self.port, family=socket.AF_INET, type=socket.SOCK_DGRAM
            )
        except OSError as exc:  # socket.gaierror: no such name, no DNS server
            raise TransportError(self.description, f"cannot resolve {self.host}: {exc}") from exc
        if not infos:
            raise TransportError(self.description, f"{self.host} has no IPv4 address")
        return str(infos[0][4][0])

    async def recv(self) -> Datagram:
        d = await self._inbox.get()
        self._last_sender = d.peer
        return d

    def set_peer(self, peer: tuple[str, int] | None) -> None:
        if self.server:
            self._peer = peer

    def send(self, data: bytes) -> bool:
        target = self._peer or (self._last_sender if self.server else None)
        transport = self._transport
        if transport is None or target is None or transport.is_closing():
            return False
        # asyncio holds the datagrams a full socket refused (its selector transport says how
        # many bytes; DatagramTransport's interface does not name the method)
        held = getattr(transport, "get_write_buffer_size", lambda: 0)()
        if held > MAX_SEND_BACKLOG_BYTES:
            return False
        transport.sendto(data, target)
        return True

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class TcpTransport:
    """TCP client; `recv` raises `ConnectionError` when the stream ends."""

    def __init__(
        self, host: str, port: int, *, clock: Clock, connect_timeout_s: float = 5.0
    ) -> None:
        self.host, self.port = host, port
        # as it was given: an IPv6 host in brackets (tcp:::1:5760 is no connection string)
        self.description = f"tcp:[{host}]:{port}" if ":" in host else f"tcp:{host}:{port}"
        self.connect_timeout_s = connect_timeout_s
        self._clock = clock
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    @property
    def datagram_boundaries(self) -> bool:
        return False

    @property
    def dropped(self) -> int:
        return 0

    async def open(self) -> None:
        # bounded: a peer that drops the SYNs (or a full backlog) held the open for 2 minutes,
        # whatever timeout the caller had
        try:
            async with asyncio.timeout(self.connect_timeout_s):
                self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        except TimeoutError:
            raise TransportError(
                self.description, f"no connection within {self.connect_timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise TransportError(self.description, str(exc)) from exc

    async def recv(self) -> Datagram:
        if self._reader is None:
            raise ConnectionError("not connected")
        data = await self._reader.read(4096)
        if not data:
            raise ConnectionError("connection closed by peer")
        return Datagram(data, None, self._clock.now_s())

    def set_peer(self, peer: tuple[str, int] | None) -> None:
        return None

    def send(self, data: bytes) -> bool:
        writer = self._writer
        if writer is None or writer.is_closing():
            return False
        # asyncio's buffer grows without bound behind a peer that stopped reading, and the
        # kernel's (autotuned to megabytes) ahead of it: count both
        backlog = writer.transport.get_write_buffer_size() + _unsent_bytes(
            writer.get_extra_info("socket")
        )
        if backlog > MAX_SEND_BACKLOG_BYTES:
            return False
        writer.write(data)
        return True

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError):
                await self._writer.wait_closed()
            self._writer = self._reader = None


#: a frame is dropped rather than sent behind more than this many bytes not yet on the wire
#: (TCP and UDP; about 8 s of the companion's own traffic)
MAX_SEND_BACKLOG_BYTES = 16384

#: a frame is dropped rather than sent behind more than this much of a serial line's time
#: (the driver's output queue at the baud rate: 4 KiB is 0.7 s at 57600 baud)
SERIAL_MAX_BACKLOG_S = 0.05


def _unsent_bytes(sock: object) -> int:
    """Bytes in a socket's or tty's output queue (Linux TIOCOUTQ / SIOCOUTQ); 0 where the
    driver does not say."""
    fileno = getattr(sock, "fileno", None)
    fd = fileno() if callable(fileno) else sock
    if not isinstance(fd, int) or fd < 0:
        return 0
    import fcntl
    import termios

    buf = bytearray(4)
    try:
        fcntl.ioctl(fd, termios.TIOCOUTQ, buf)
    except OSError:
        return 0
    return int.from_bytes(buf, sys.byteorder, signed=True)


def serial_backlog_s(queued_bytes: int, baud: int) -> float:
    """Seconds a serial line at `baud` (8N1: 10 bits a byte) takes to send `queued_bytes`."""
    return max(queued_bytes, 0) * 10.0 / baud


class SerialTransport:
    """A serial device (raw mode, termios) read in a worker thread."""

    def __init__(self, device: str, baud: int, *, clock: Clock, queue_size: int = 1024) -> None:
        self.device, self.baud = device, baud
        self.description = f"{device}@{baud}"
        self._clock = clock
        self._inbox = _Inbox(queue_size)
        self._fd: int | None = None
        self._wake: tuple[int, int] | None = None  # a pipe whose byte ends the read thread's wait
        self._stop = threading.Event()
        self._thread_done: asyncio.Future[None] | None = None
        self._write_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._opening = 0  # counts the openings: an error is about one of them
        self._failed = False  # this opening has reported its error
        self._pending = memoryview(b"")  # the rest of a frame the driver took part of
        self.send_errors = 0  # writes the device refused (it is gone)

    @property
    def datagram_boundaries(self) -> bool:
        return False

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    async def open(self) -> None:
        import termios
        import tty

        speed = getattr(termios, f"B{self.baud}", None)
        if speed is None:
            raise TransportError(self.description, f"unsupported baud rate {self.baud}")
        try:
            fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise TransportError(self.description, str(exc)) from exc
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
            wake = os.pipe()  # (EMFILE where the process is out of descriptors)
        except (OSError, termios.error) as exc:
            os.close(fd)  # else every failed reopen would leak a descriptor
            raise TransportError(self.description, str(exc)) from exc
        self._fd = fd
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._opening += 1
        self._failed = False
        self._pending = memoryview(b"")
        self._stop.clear()
        self._wake = wake
        os.set_blocking(wake[1], False)
        self._thread_done = loop.run_in_executor(
            None, self._read_loop, loop, fd, self._wake[0], self._opening
        )

    def _read_loop(self, loop: asyncio.AbstractEventLoop, fd: int, wake: int, opening: int) -> None:
        while not self._stop.is_set():
            try:
                # `close` writes to `wake`: it need not wait out a timeout for the thread
                ready, _, _ = select.select([fd, wake], [], [], 1.0)
                if wake in ready or not ready:
                    continue
                data = os.read(fd, 4096)
            except OSError as exc:
                loop.call_soon_threadsafe(self._fail, opening, ConnectionError(str(exc)))
                return
            if not data:
                # readable with nothing to read: the device hung up (a USB adapter unplugged,
                # the flight controller rebooting); the reader reopens it
                loop.call_soon_threadsafe(
                    self._fail, opening, ConnectionError(f"{self.device}: the device hung up")
                )
                return
            loop.call_soon_threadsafe(self._inbox.put, Datagram(data, None, self._clock.now_s()))

    def _fail(self, opening: int, exc: ConnectionError) -> None:
        # On the loop. One error an opening, and none about an earlier one: a hang-up fails
        # both the reads and the writes, and a second error, read after the reopen, would
        # close the device just reopened.
        if opening == self._opening and self._fd is not None and not self._failed:
            self._failed = True
            self._inbox.put(exc)

    async def recv(self) -> Datagram:
        return await self._inbox.get()

    def set_peer(self, peer: tuple[str, int] | None) -> None:
        return None

    def send(self, data: bytes) -> bool:
        fd, loop = self._fd, self._loop
        if fd is None or loop is None:
            return False
        with self._write_lock:
            if self._pending:
                return False  # the driver's buffer is full: the last frame is still going out
            if serial_backlog_s(_unsent_bytes(fd), self.baud) > SERIAL_MAX_BACKLOG_S:
                return False
            try:
                written = os.write(fd, data)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError as exc:
                self._write_failed(exc)
                return False
            if written < len(data):
                # never block the loop, never cut a frame: the rest goes when there is room
                self._pending = memoryview(data)[written:]
                loop.call_soon_threadsafe(self._watch_writable, fd)
            return True

    def _watch_writable(self, fd: int) -> None:
        if self._fd == fd and self._loop is not None:
            self._loop.add_writer(fd, self._flush, fd)

    def _flush(self, fd: int) -> None:
        with self._write_lock:
            try:
                while self._pending:
                    self._pending = self._pending[os.write(fd, self._pending) :]
            except (BlockingIOError, InterruptedError):
                return  # still full: called again when there is room
            except OSError as exc:
                self._pending = memoryview(b"")
                self._write_failed(exc)
            if self._loop is not None:
                self._loop.remove_writer(fd)

    def _write_failed(self, exc: OSError) -> None:
        # the device is gone (EIO after a hang-up): the reader reopens it; a sender (the
        # heartbeat, a landing target) must not fail for it
        self.send_errors += 1
        if self._loop is not None:
            self._loop.call_soon_threadsafe(
                self._fail, self._opening, ConnectionError(f"{self.device}: write failed: {exc}")
            )

    async def close(self) -> None:
        """Stops the read thread and closes the device, both to the end whatever
        cancellations arrive meanwhile (the first is raised after): the thread reads the
        descriptor, which must not be closed, or its number reused, under it."""
        self._stop.set()
        wake, self._wake = self._wake, None
        if wake is not None:
            with contextlib.suppress(OSError):  # full: a byte is already there
                os.write(wake[1], b"\0")
        cancelled: asyncio.CancelledError | None = None
        reading, self._thread_done = self._thread_done, None
        if reading is not None:
            cancelled = await wait_out(reading)
        if wake is not None:
            for end in wake:
                os.close(end)
        if self._fd is not None:
            if self._loop is not None:
                self._loop.remove_writer(self._fd)
            with self._write_lock:
                self._pending = memoryview(b"")
                os.close(self._fd)
                self._fd = None
        if cancelled is not None:
            raise cancelled
        if reading is not None and not reading.cancelled():
            reading.result()  # what the read loop does not catch


def endpoint_of(url: str, baud: int = 921600) -> Endpoint:
    """`parse_endpoint`, its error a `ConnectionUrlError` (a `LinkError`)."""
    try:
        return parse_endpoint(url, baud=baud)
    except EndpointError as exc:
        raise ConnectionUrlError(url, exc.reason) from None


def open_transport(url: str, *, baud: int = 921600, clock: Clock | None = None) -> Transport:
    """The transport a pymavlink-style connection string names (not yet opened):
    `udpin:HOST:PORT`, `udpout:HOST:PORT` (also `udp:` = udpin), `tcp:HOST:PORT`, or a serial
    device path (`/dev/ttyAMA0`, optionally `/dev/ttyAMA0,57600`); see `link.endpoint`."""
    clock = clock or MonotonicClock()
    end = endpoint_of(url, baud)
    if end.kind == "tcp":
        return TcpTransport(end.host, end.port, clock=clock)
    if end.kind == "serial":
        return SerialTransport(end.device, end.baud, clock=clock)
    return UdpTransport(end.host, end.port, server=end.kind == "udpin", clock=clock)


# --------------------------------------------------------------------------- connection


class LinkState(enum.Enum):
    """Lifecycle of a `MavlinkConnection`."""

    UNOPENED = "unopened"
    SEARCHING = "searching"  # open, no autopilot heard yet
    CONNECTED = "connected"
    LOST = "lost"  # heard before, no heartbeat for heartbeat_timeout_s
    CLOSED = "closed"


class Flavour(enum.Enum):
    """Which autopilot firmware is on the other end."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    OTHER = "other"

    @classmethod
    def from_heartbeat(cls, autopilot: int) -> Flavour:
        if autopilot == dialect.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return cls.ARDUPILOT
        if autopilot == dialect.MAV_AUTOPILOT_PX4:
            return cls.PX4
        return cls.OTHER


@dataclass(frozen=True, slots=True)
class VehicleIdentity:
    """The autopilot as its HEARTBEAT describes it."""

    system_id: int
    component_id: int
    flavour: Flavour
    mav_type: int
    peer: tuple[str, int] | None


@dataclass(frozen=True, slots=True)
class Received:
    """A message from the autopilot and the companion-clock time its bytes arrived."""

    msg: Message
    t_rx_s: float


@dataclass(slots=True)
class LinkStats:
    """Counters: health is output."""

    messages: int = 0
    bytes: int = 0
    from_other_systems: int = 0
    from_other_components: int = 0
    before_autopilot: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    queue_dropped: int = 0
    subscriber_dropped: int = 0
    link_losses: int = 0
    reconnects: int = 0
    autopilot_reboots: int = 0
    transport_errors: int = 0
    heartbeats_sent: int = 0
    sent: int = 0
    send_dropped: int = 0
    send_refused_lost: int = 0
    bad_data: dict[str, int] = field(default_factory=dict)
    unknown_ids: int = 0
    parser_errors: int = 0  # the third-party codec raised (its input dropped)
    route_errors: int = 0  # a decoded message that could not be handled (logged)
    listener_errors: int = 0  # a state or reboot listener raised (logged; the others ran)
    record_errors: int = 0


class Subscription:
    """Messages of some types from the autopilot, through a bounded queue that counts drops
    (oldest dropped first). Use `get()` (closing it with `close()`, or `with` it), or iterate
    it: leaving the `async for` (its end, an error, a cancellation) closes it. Once it is
    closed, or its connection is, what was queued is still delivered, then `get()` and
    iteration raise `LinkClosed`."""

    def __init__(self, types: frozenset[str] | None, maxsize: int, on_close: Callable[[], None]):
        self.types = types
        # None: the end, after the messages queued before it
        self._queue: asyncio.Queue[Received | None] = asyncio.Queue(maxsize)
        self.dropped = 0
        self._on_close = on_close
        self._ended: str | None = None  # why there are no more messages

    def _offer(self, item: Received) -> bool:
        if self._ended is not None:
            return True
        if self.types is not None and item.msg.get_type() not in self.types:
            return True
        dropped = self._make_room()
        self._queue.put_nowait(item)
        return not dropped

    def _make_room(self) -> bool:
        if not self._queue.full():
            return False
        with contextlib.suppress(asyncio.QueueEmpty):
            self._queue.get_nowait()
        self.dropped += 1
        return True

    def _end(self, reason: str) -> None:
        """No more messages: a waiting `get()` raises `LinkClosed(reason)` once the queue is
        empty."""
        if self._ended is None:
            self._ended = reason
            self._make_room()
            self._queue.put_nowait(None)

    async def get(self) -> Received:
        """The next message; `LinkClosed` once the subscription or its connection closed
        and the messages queued before are taken."""
        item = await self._queue.get()
        if item is None:
            self._queue.put_nowait(None)  # for the next get()
            raise LinkClosed(self._ended or "subscription closed")
        return item

    def __aiter__(self) -> AsyncIterator[Received]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[Received]:
        try:
            while True:
                yield await self.get()
        finally:
            self.close()  # a consumer cancelled mid-`async for` must not leave it behind

    def close(self) -> None:
        """Stops the messages (idempotent)."""
        self._on_close()
        self._end("subscription closed")

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class MavlinkConnection:
    """One MAVLink link to one autopilot. `async with MavlinkConnection(url) as link: ...`.

    `clock` stamps arrivals (companion monotonic clock). `system_id`/`component_id` are ours
    (an onboard computer: same system as the vehicle, component 191). `target_system`, when
    set, is the only autopilot we accept; otherwise the first autopilot heartbeat wins.
    `signing_key` enables MAVLink 2 signing: outgoing frames are signed; incoming unsigned or
    wrongly signed frames are dropped and counted. `recorder`, when set, is called with every
    frame received (each valid frame on its own, however the transport cut the bytes) and sent
    (`recorder(frame_bytes, t_s)`), for telemetry logs; an exception from it is counted
    (`stats.record_errors`) and logged, and the link goes on. `heartbeat_timeout_s` and
    `heartbeat_interval_s` are positive; `timesync_interval_s` 0 sends no TIMESYNC (a
    `ValueError` otherwise, before anything is opened).
    """

    def __init__(
        self,
        url: str,
        *,
        baud: int = 921600,
        system_id: int = 1,
        component_id: int = 191,
        target_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        heartbeat_interval_s: float = 1.0,
        timesync_interval_s: float = 0.2,
        clock: Clock | None = None,
        signing_key: bytes | None = None,
        transport: Transport | None = None,
        recorder: Callable[[bytes, float], None] | None = None,
        send_heartbeat: bool = True,
    ) -> None:
        for name, value, zero_allowed in (
            ("heartbeat_timeout_s", heartbeat_timeout_s, False),
            ("heartbeat_interval_s", heartbeat_interval_s, False),
            ("timesync_interval_s", timesync_interval_s, True),
        ):
            # checked first: a 0 or NaN period spun its loop, or lost the link at once
            if not (math.isfinite(value) and (value > 0 or (zero_allowed and value == 0))):
                bound = ">= 0" if zero_allowed else "> 0"
                raise ValueError(f"{name} must be a finite number {bound} (got {value!r})")
        self.url = url
        self.clock: Clock = clock or MonotonicClock()
        self.transport: Transport = transport or open_transport(url, baud=baud, clock=self.clock)
        self.codec = MavlinkCodec(system_id, component_id, signing_key=signing_key)
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.heartbeat_interval_s = heartbeat_interval_s
        self.timesync_interval_s = timesync_interval_s
        self.timesync = TimeSync()
        self.stats = LinkStats()
        self.state = LinkState.UNOPENED
        self.vehicle: VehicleIdentity | None = None
        self.last_heartbeat: Received | None = None
        self._recorder = recorder
        self._send_heartbeat = send_heartbeat
        self._subscribers: list[Subscription] = []
        self._state_listeners: list[Callable[[LinkState], None]] = []
        self._reboot_listeners: list[Callable[[], None]] = []
        self._connected_or_closed = asyncio.Event()  # wakes wait_connected()
        self._last_heartbeat_s: float | None = None
        self._pending_timesync: dict[int, float] = {}
        self._exit_stack: contextlib.AsyncExitStack | None = None  # set from entry on
        self._task_group: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._limited = RateLimitedLog(log)
        self.boot_time = BootTime()
        """The autopilot's `time_boot_ms`, unwrapped (`BootTime`)."""

    # ---- lifecycle

    async def __aenter__(self) -> MavlinkConnection:
        if self.state is LinkState.CLOSED:
            raise RuntimeError("a MavlinkConnection cannot be reopened (it is closed)")
        if self._exit_stack is not None:
            what = "being opened" if self.state is LinkState.UNOPENED else "open"
            raise RuntimeError(f"a MavlinkConnection cannot be entered twice (it is {what})")
        stack = self._exit_stack = contextlib.AsyncExitStack()
        try:
            await self.transport.open()
            # Left in reverse: the tasks are cancelled, awaited, then the transport closed.
            stack.push_async_callback(self.transport.close)
            self._task_group = await stack.enter_async_context(asyncio.TaskGroup())
            stack.callback(self._cancel_tasks)
            self.state = LinkState.SEARCHING
            self._start(self._reader(), "mavlink-reader")
            self._start(self._watchdog(), "mavlink-watchdog")
            if self._send_heartbeat:
                self._start(self._heartbeat(), "mavlink-heartbeat")
            if self.timesync_interval_s > 0:
                self._start(self._timesync_requests(), "mavlink-timesync")
        except BaseException:
            # not opened (a cancellation while the transport opened, say): it may be
            # entered again
            self._exit_stack = self._task_group = None
            self.state = LinkState.UNOPENED
            await stack.aclose()
            raise
        return self

    def _start(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        assert self._task_group is not None
        self._tasks.append(self._task_group.create_task(coro, name=name))

    def _cancel_tasks(self) -> None:
        for task in self._tasks:
            task.cancel()

    async def __aexit__(self, *exc_info: object) -> None:
        """Cancels and awaits the tasks, then closes the transport; a cancellation meanwhile
        is raised after both (the transport closes to the end)."""
        stack, self._exit_stack = self._exit_stack, None
        try:
            self._set_state(LinkState.CLOSED)  # wakes wait_connected(), which raises
            for sub in list(self._subscribers):
                sub._end("the connection closed")
        finally:
            self._task_group = None
            if stack is not None:
                await stack.aclose()

    def _set_state(self, state: LinkState) -> None:
        if state is self.state:
            return
        self.state = state
        if state in (LinkState.CONNECTED, LinkState.CLOSED):
            self._connected_or_closed.set()
        else:
            self._connected_or_closed.clear()
        self._notify(self._state_listeners, state)

    def _notify(self, listeners: list[Callable[..., None]], *args: object) -> None:
        """Calls each listener; one that raises is counted and logged with its traceback, and
        the rest are still called (a listener's bug must not cost another its news)."""
        for listener in list(listeners):
            try:
                listener(*args)
            except Exception:
                self.stats.listener_errors += 1
                log.exception("link listener %r failed", listener)

    def on_state_change(self, listener: Callable[[LinkState], None]) -> None:
        """Calls `listener(state)` on every state change."""
        self._state_listeners.append(listener)

    def remove_state_listener(self, listener: Callable[[LinkState], None]) -> None:
        """Stops calling a listener given to `on_state_change`."""
        with contextlib.suppress(ValueError):
            self._state_listeners.remove(listener)

    def on_reboot(self, listener: Callable[[], None]) -> None:
        """Calls `listener()` when the autopilot's time since boot goes back: it rebooted,
        whether or not the link was lost meanwhile (a reboot shorter than
        `heartbeat_timeout_s` is not), and it forgot what it was asked for."""
        self._reboot_listeners.append(listener)

    def remove_reboot_listener(self, listener: Callable[[], None]) -> None:
        """Stops calling a listener given to `on_reboot`."""
        with contextlib.suppress(ValueError):
            self._reboot_listeners.remove(listener)

    @property
    def connected(self) -> bool:
        return self.state is LinkState.CONNECTED

    def _check_open(self) -> None:
        if self.state in (LinkState.UNOPENED, LinkState.CLOSED):
            raise LinkClosed(f"connection is {self.state.value}")

    async def wait_connected(self, timeout_s: float | None = None) -> VehicleIdentity:
        """Waits until an autopilot is connected; returns its identity. `LinkClosed` if
        the connection is not open, or closes meanwhile."""
        self._check_open()
        async with asyncio.timeout(timeout_s):
            await self._connected_or_closed.wait()
        self._check_open()
        assert self.vehicle is not None
        return self.vehicle

    def subscribe(self, types: Iterable[str] | None = None, maxsize: int = 256) -> Subscription:
        """A bounded stream of the autopilot's messages of these types (None: all), until
        it is closed (see `Subscription`) or the connection closes. `LinkClosed` once the
        connection is closed."""
        if self.state is LinkState.CLOSED:
            raise LinkClosed("connection is closed")
        sub = Subscription(
            frozenset(types) if types is not None else None,
            maxsize,
            lambda: self._subscribers.remove(sub) if sub in self._subscribers else None,
        )
        self._subscribers.append(sub)
        return sub

    # ---- sending

    def send(self, msg: Message, *, require_connected: bool = False) -> bool:
        """Encodes and sends one message; False where the transport dropped it (no peer yet,
        or its output backed up: counted in `stats.send_dropped`, not logged as sent). With
        `require_connected`, raises `LinkNotReady` while no autopilot is connected (targets
        must not be sent into a lost link)."""
        self._check_open()
        if require_connected and self.state is not LinkState.CONNECTED:
            self.stats.send_refused_lost += 1
            raise LinkNotReady(f"no autopilot connected (link {self.state.value})")
        frame = self.codec.encode(msg)
        if not self.transport.send(frame):
            self.stats.send_dropped += 1
            return False
        self.stats.sent += 1
        self._record(frame, self.clock.now_s())
        return True

    def _record(self, frame: bytes, t_s: float) -> None:
        if self._recorder is None:
            return
        try:
            self._recorder(frame, t_s)
        except Exception as exc:  # a log that fails (a full SD card) must not stop the link
            self.stats.record_errors += 1
            self._limited.warning(
                "record", t_s, "telemetry log: the frame was not written: %s", exc
            )

    @property
    def target(self) -> tuple[int, int]:
        """(system, component) of the connected autopilot."""
        if self.vehicle is None:
            raise LinkNotReady("no autopilot heard yet")
        return self.vehicle.system_id, self.vehicle.component_id

    async def command_long(
        self,
        command: int,
        params: tuple[float, ...] = (),
        *,
        tries: int = 3,
        timeout_s: float = 1.0,
    ) -> int:
        """Sends COMMAND_LONG (confirmation counting up on retries) until COMMAND_ACK.
        Returns the MAV_RESULT (ACCEPTED or IN_PROGRESS); raises `CommandDenied` or
        `CommandTimeout`."""
        self._check_open()
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        with self.subscribe(["COMMAND_ACK"], maxsize=32) as sub:
            for attempt in range(tries):
                ts, tc = self.target
                self.send(dialect.MAVLink_command_long_message(ts, tc, command, attempt, *p))
                try:
                    async with asyncio.timeout(timeout_s):
                        while True:
                            ack = (await sub.get()).msg
                            if ack.command == command and self._acks_us(ack):
                                break
                except TimeoutError:
                    continue
                if ack.result in (dialect.MAV_RESULT_ACCEPTED, dialect.MAV_RESULT_IN_PROGRESS):
                    return int(ack.result)
                if ack.result == dialect.MAV_RESULT_TEMPORARILY_REJECTED and attempt + 1 < tries:
                    continue
                raise CommandDenied(command, int(ack.result))
            raise CommandTimeout(command, tries)

    def _acks_us(self, ack: Message) -> bool:
        # Behind a router (MAVProxy --out, mavlink-router) the acks to a ground station's
        # commands reach us too; 0 is a MAVLink 1 ack's (no target fields) or an old firmware's.
        system = int(getattr(ack, "target_system", 0))
        component = int(getattr(ack, "target_component", 0))
        return system in (0, self.system_id) and component in (0, self.component_id)

    # ---- tasks

    async def _heartbeat(self) -> None:
        msg = dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_ONBOARD_CONTROLLER,
            dialect.MAV_AUTOPILOT_INVALID,
            0,
            0,
            dialect.MAV_STATE_ACTIVE,
            3,
        )
        while True:
            if self.send(msg):
                self.stats.heartbeats_sent += 1
            await self.clock.sleep(self.heartbeat_interval_s)

    async def _timesync_requests(self) -> None:
        while True:
            if self.state is LinkState.CONNECTED:
                now_s = self.clock.now_s()
                ts1 = int(now_s * 1e9)
                self._pending_timesync[ts1] = now_s
                if len(self._pending_timesync) > 32:
                    self._pending_timesync.pop(next(iter(self._pending_timesync)))
                self.send(dialect.MAVLink_timesync_message(0, ts1))
            await self.clock.sleep(self.timesync_interval_s)

    async def _watchdog(self) -> None:
        step_s = min(0.1, self.heartbeat_timeout_s / 4)
        while True:
            await asyncio.sleep(step_s)
            self._check_heartbeat_age(self.clock.now_s())

    def _check_heartbeat_age(self, now_s: float) -> None:
        """Declares the link lost where the last heartbeat is older than the timeout at
        `now_s`: by the watchdog, and on each datagram's arrival time, so that a fast replay,
        whose clock jumps a recorded silence between two frames, sees the loss too."""
        last = self._last_heartbeat_s
        if (
            self.state is LinkState.CONNECTED
            and last is not None
            and now_s - last > self.heartbeat_timeout_s
        ):
            self.stats.link_losses += 1
            log.warning(
                "autopilot link lost: no heartbeat for %.1f s; targets stop until it returns",
                self.heartbeat_timeout_s,
            )
            self._set_state(LinkState.LOST)

    async def _reader(self) -> None:
        backoff_s = 0.2
        while True:
            try:
                datagram = await self.transport.recv()
            except (ConnectionError, OSError) as exc:
                self.stats.transport_errors += 1
                self._limited.warning("transport", self.clock.now_s(), "link transport: %s", exc)
                await self._reopen(backoff_s)
                backoff_s = min(backoff_s * 2, 5.0)
                continue
            backoff_s = 0.2
            self.handle_datagram(datagram)

    async def _reopen(self, delay_s: float) -> None:
        await self.transport.close()
        while True:
            await asyncio.sleep(delay_s)
            try:
                await self.transport.open()
                self.stats.reconnects += 1
                return
            except (LinkError, OSError) as exc:
                # an OSError a transport did not wrap too: out of the reader, it left the
                # link gone for good with the service still up
                self._limited.warning("reopen", self.clock.now_s(), "link reopen failed: %s", exc)
                delay_s = min(delay_s * 2, 5.0)

    def handle_datagram(self, datagram: Datagram) -> None:
        """Decodes and routes one chunk of received bytes. Never raises for bad input."""
        self._check_heartbeat_age(datagram.t_rx_s)
        self.stats.bytes += len(datagram.data)
        before_bad = sum(self.codec.stats.bad_data.values())
        # UDP: each sender is its own byte stream (several may share the port)
        stream = datagram.peer if self.transport.datagram_boundaries else None
        messages = self.codec.decode(datagram.data, stream)
        if self.transport.datagram_boundaries and datagram.peer is None:
            self.codec.reset()  # a log's record is one whole frame: a partial one is dropped
        self._sync_codec_stats(before_bad, datagram.t_rx_s)
        self.stats.queue_dropped = self.transport.dropped
        for msg in messages:
            if self._recorder is not None:
                # one record per frame, as a .tlog holds them (a TCP or serial read holds
                # several frames, or part of one)
                self._record(bytes(msg.get_msgbuf()), datagram.t_rx_s)
            try:
                self._route(msg, datagram)
            except Exception as exc:  # a malformed but decodable message must not kill the reader
                self.stats.route_errors += 1
                self._limited.warning(
                    "route", datagram.t_rx_s, "could not handle %s: %r", msg.get_type(), exc
                )
                log.debug("handling %s failed", msg.get_type(), exc_info=True)

    def _sync_codec_stats(self, before_bad: int, now_s: float) -> None:
        cs = self.codec.stats
        self.stats.bad_data = dict(cs.bad_data)
        if cs.unknown_ids > self.stats.unknown_ids:
            self._limited.info(
                "unknown", now_s, "%d messages of ids this dialect lacks (ignored)", cs.unknown_ids
            )
        self.stats.unknown_ids = cs.unknown_ids
        self.stats.parser_errors = cs.parser_errors
        # pymavlink reports unsigned and wrongly signed frames alike ("Invalid signature");
        # its signing counters tell them apart.
        bad_sig = self.codec.signature_counts["bad"]
        self.stats.bad_signature = bad_sig
        self.stats.unsigned_rejected = max(0, cs.bad_data.get("bad_signature", 0) - bad_sig)
        if sum(cs.bad_data.values()) > before_bad:
            self._limited.warning(
                "bad_data", now_s, "dropped bad MAVLink input (so far: %s)", dict(cs.bad_data)
            )

    def _route(self, msg: Message, datagram: Datagram) -> None:
        src_system = msg.get_srcSystem()
        src_component = msg.get_srcComponent()
        if src_system == self.system_id and src_component == self.component_id:
            return  # our own frame echoed back
        kind = msg.get_type()
        vehicle = self.vehicle
        if kind == "HEARTBEAT" and self._is_our_autopilot(msg):
            self._on_autopilot_heartbeat(msg, datagram)
            vehicle = self.vehicle
        if vehicle is None:
            self.stats.before_autopilot += 1
            return
        if src_system != vehicle.system_id:
            self.stats.from_other_systems += 1
            return
        if src_component != vehicle.component_id:
            # A camera, gimbal or second companion on the vehicle: not the autopilot's
            # attitude, time or acks.
            self.stats.from_other_components += 1
            return
        self.stats.messages += 1
        rx = Received(msg, datagram.t_rx_s)
        if kind == "TIMESYNC":
            self._on_timesync(msg, datagram.t_rx_s)
        elif kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "DISTANCE_SENSOR"):
            self._observe_boot_time(msg.time_boot_ms, datagram.t_rx_s)
        for sub in list(self._subscribers):
            if not sub._offer(rx):
                self.stats.subscriber_dropped += 1

    def _is_our_autopilot(self, msg: Message) -> bool:
        if msg.autopilot == dialect.MAV_AUTOPILOT_INVALID or msg.type in _NOT_AUTOPILOT_TYPES:
            return False
        if self.target_system is not None and msg.get_srcSystem() != self.target_system:
            return False
        v = self.vehicle
        return v is None or (
            msg.get_srcSystem() == v.system_id and msg.get_srcComponent() == v.component_id
        )

    def _on_autopilot_heartbeat(self, msg: Message, datagram: Datagram) -> None:
        ident = VehicleIdentity(
            system_id=msg.get_srcSystem(),
            component_id=msg.get_srcComponent(),
            flavour=Flavour.from_heartbeat(msg.autopilot),
            mav_type=int(msg.type),
            peer=datagram.peer,
        )
        if self.vehicle is None:
            log.info(
                "autopilot found: %s, system %d component %d",
                ident.flavour.value,
                ident.system_id,
                ident.component_id,
            )
        self.vehicle = ident
        if datagram.peer is not None:
            self.transport.set_peer(datagram.peer)
        self._last_heartbeat_s = max(self._last_heartbeat_s or datagram.t_rx_s, datagram.t_rx_s)
        self.last_heartbeat = Received(msg, datagram.t_rx_s)
        if self.state is LinkState.LOST:
            self.stats.reconnects += 1
            log.info("autopilot link back")
        if self.state in (LinkState.SEARCHING, LinkState.LOST):
            self._set_state(LinkState.CONNECTED)

    def _observe_boot_time(self, time_boot_ms: int, t_rx_s: float) -> None:
        last = self.boot_time.last_s
        expected_s, tolerance_s = self._expected_remote_s(t_rx_s)
        t_remote_s, rebooted = self.boot_time.observe(
            time_boot_ms, expected_s=expected_s, tolerance_s=tolerance_s
        )
        if rebooted:
            self._rebooted(f"went back {(last or 0.0) - t_remote_s:.1f} s")
        self.timesync.add_one_way(t_remote_s, t_rx_s)

    def _expected_remote_s(self, t_rx_s: float) -> tuple[float | None, float]:
        """The autopilot time the clock sync predicts at `t_rx_s` and how far it may be off
        (a second, and the largest drift since the newest round trip), or (None, 0)."""
        newest_s = self.timesync.last_round_trip_s
        if newest_s is None:
            return None, 0.0
        since_s = abs(t_rx_s - newest_s)
        return self.timesync.to_remote(t_rx_s), 1.0 + self.timesync.max_drift * since_s

    def _rebooted(self, how: str) -> None:
        log.warning("autopilot time %s: it rebooted; time sync reset", how)
        self.timesync.reset()
        self._pending_timesync.clear()
        self.stats.autopilot_reboots += 1
        self._notify(self._reboot_listeners)

    def _on_timesync(self, msg: Message, t_rx_s: float) -> None:
        if msg.tc1 == 0:
            # The autopilot's own request (PX4 relies on the answer): tc1 = our time.
            self.send(dialect.MAVLink_timesync_message(int(self.clock.now_s() * 1e9), msg.ts1))
            return
        t_sent_s = self._pending_timesync.pop(int(msg.ts1), None)
        if t_sent_s is None:
            return  # not ours (or too old)
        # tc1 is the autopilot's time since boot: where it goes back, the autopilot rebooted,
        # which the answers show even where it streams nothing (it forgot what we asked for).
        # Its 64 bits do not wrap, so it also says how often time_boot_ms has.
        t_remote_s = msg.tc1 * 1e-9
        last = self.boot_time.last_s
        if self.boot_time.observe_since_boot(t_remote_s):
            self._rebooted(f"went back {(last or 0.0) - t_remote_s:.1f} s")
        resets = self.timesync.resets
        self.timesync.add_round_trip(t_sent_s, t_remote_s, t_rx_s)
        if self.timesync.resets != resets:
            # three answers in a row off the fit and no step back: the autopilot restarted
            # while the link was down for longer than it had been up
            log.warning("autopilot clock restarted (time sync off by seconds): it rebooted")
            self.boot_time.restart(t_remote_s)
            self.stats.autopilot_reboots += 1
            self._notify(self._reboot_listeners)

    def to_local_time(self, t_remote_s: float) -> float:
        """An autopilot time (since its boot, seconds) on the companion clock."""
        return self.timesync.to_local(t_remote_s)

    def codec_summary(self) -> dict[str, Any]:
        """Signing counters and codec state, for health output."""
        return {"signing": self.codec.signing, **self.codec.signature_counts}


def frame_header(frame: bytes) -> tuple[int, int, int] | None:
    """(system, component, message id) of a raw MAVLink 1 or 2 frame, or None."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[5], frame[6], frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[3], frame[4], frame[5]
    return None
