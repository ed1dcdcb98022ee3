"""MAVLink telemetry logs (.tlog) and timed replay through the connection code.

A .tlog, as MAVProxy and QGroundControl write it, is a sequence of records: an 8-byte
big-endian timestamp (microseconds since the Unix epoch), then one raw MAVLink 1 or 2 frame.
`read_tlog` yields the records, `TlogWriter` writes them. `ReplayTransport` is a
`Transport` for `MavlinkConnection` that feeds a log's frames at their recorded pace (or as
fast as possible, moving a `ManualClock` to each record's time so that every time stamp is
the recorded one) and writes what the application sends into another .tlog.

Exceptions::

    TlogError (ValueError)   a file is not a .tlog (`path`, `offset`, `reason`)
"""

from __future__ import annotations

import asyncio
import logging
import re
import struct
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from companion.clock import Clock, ManualClock, MonotonicClock
from companion.link.mavlink import Datagram

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")
_MAX_STAMP_US = 2**64 - 1
_SIGNED = 0x01


class TlogError(ValueError):
    """The file is not a readable .tlog."""

    def __init__(self, path: Path, offset: int, reason: str) -> None:
        self.path = path
        self.offset = offset
        self.reason = reason
        super().__init__(f"{path}: at byte {offset}: {reason}")


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One record: when it was logged (Unix microseconds) and the raw frame."""

    t_unix_us: int
    frame: bytes

    @property
    def t_unix_s(self) -> float:
        return self.t_unix_us * 1e-6


def frame_length(head: bytes) -> int | None:
    """The full length of the MAVLink frame starting with `head` (at least 3 bytes), or
    None if `head` does not start a frame."""
    return _frame_length_at(head, 0) if len(head) >= 3 else None


def _frame_length_at(buf: bytes | bytearray, at: int) -> int | None:
    if buf[at] == 0xFD:
        return 10 + buf[at + 1] + 2 + (13 if buf[at + 2] & _SIGNED else 0)
    if buf[at] == 0xFE:
        return 6 + buf[at + 1] + 2
    return None


@dataclass(slots=True)
class TlogReadStats:
    """What `read_tlog` passed over: bytes that started no record, and how many runs of them."""

    skipped_bytes: int = 0
    skips: int = 0


#: a record found by resynchronising must be stamped within this of the last good one
_RESYNC_WINDOW_US = 24 * 3600 * 1_000_000

#: how much of a log `read_tlog` reads at a time
_CHUNK_BYTES = 1 << 20

#: the bytes a MAVLink 2 or 1 frame starts with
_FRAME_START = re.compile(b"[\xfd\xfe]")


class _Window:
    """A file read on in chunks as far as asked, addressed by file offset; what lies before
    the offset given to `drop` is freed (a long flight's log, hundreds of megabytes, read
    whole, held as much memory as a companion board has beside the service)."""

    def __init__(self, file: BinaryIO) -> None:
        self._file = file
        self._buf = bytearray()
        self._base = 0  # the file offset of _buf[0]
        self._eof = False

    @property
    def end(self) -> int:
        """The offset after the last byte read so far (the file's size once `has` is False)."""
        return self._base + len(self._buf)

    def has(self, end: int) -> bool:
        """Whether the file holds the bytes up to offset `end`, reading on as needed."""
        while self.end < end and not self._eof:
            chunk = self._file.read(max(_CHUNK_BYTES, end - self.end))
            if chunk:
                self._buf += chunk
            else:
                self._eof = True
        return self.end >= end

    def get(self, start: int, end: int) -> bytes:
        return bytes(self._buf[start - self._base : end - self._base])

    def record_at(self, i: int) -> tuple[int, int] | None:
        """(timestamp, frame length) of a whole record starting at `i`, or None."""
        if not self.has(i + _STAMP.size + 3):
            return None
        at = i - self._base  # (`has` only appends: the offset holds)
        n = _frame_length_at(self._buf, at + _STAMP.size)
        if n is None or not self.has(i + _STAMP.size + n):
            return None
        return int(_STAMP.unpack_from(self._buf, at)[0]), n

    def next_frame_start(self, start: int) -> int:
        """The offset of the first byte at or after `start` that can start a MAVLink frame
        (0xFD or 0xFE), reading on as needed; `end` where none follows."""
        while True:
            found = _FRAME_START.search(self._buf, max(0, start - self._base))
            if found is not None:
                return self._base + found.start()
            start = self.end
            if not self.has(self.end + 1):
                return self.end

    def drop(self, before: int) -> None:
        if before - self._base >= _CHUNK_BYTES:  # (in large steps: each is a copy of the rest)
            del self._buf[: before - self._base]
            self._base = before


def read_tlog(
    path: Path | str, *, strict: bool = False, stats: TlogReadStats | None = None
) -> Iterator[TlogRecord]:
    """The records of a .tlog, read as they are taken. Where a record does not start a
    MAVLink frame (a corrupt byte), reading goes on at the next place where a record does,
    stamped within a day of the last good one, and the bytes between (a truncated last
    record's too) are counted in `stats`. With `strict`, `TlogError` instead."""
    path = Path(path)
    with path.open("rb") as file:
        data = _Window(file)
        i = 0
        last_us: int | None = None
        while data.has(i + _STAMP.size + 3):
            data.drop(i)
            found = data.record_at(i)
            if found is None:
                if strict:
                    n = frame_length(data.get(i + 8, i + 11))
                    reason = "not a MAVLink frame" if n is None else "truncated frame"
                    raise TlogError(path, i, reason)
                j = i + 1
                while True:
                    # only where a frame can start (a byte at a time, a long corrupt stretch
                    # took seconds on the event loop)
                    j = data.next_frame_start(j + _STAMP.size) - _STAMP.size
                    data.drop(j)
                    if not data.has(j + _STAMP.size + 3):
                        j = data.end  # no record after it: the rest is passed over
                        break
                    nxt = data.record_at(j)
                    if nxt is not None and (
                        last_us is None or abs(nxt[0] - last_us) <= _RESYNC_WINDOW_US
                    ):
                        break
                    j += 1
                if stats is not None:
                    stats.skipped_bytes += j - i
                    stats.skips += 1
                i = j
                continue
            t_us, n = found
            last_us = t_us
            yield TlogRecord(t_us, data.get(i + 8, i + 8 + n))
            i += 8 + n
        if i < data.end:
            if strict:
                raise TlogError(path, i, "trailing bytes")
            if stats is not None:  # fewer bytes than a record's head: a truncated last record
                stats.skipped_bytes += data.end - i
                stats.skips += 1


class TlogWriter:
    """Writes a .tlog. `record(frame, t_s)` takes a time on `clock` (the companion's
    monotonic clock) and turns it into Unix time with the offset measured at open; `write`
    takes Unix microseconds as they are. A context manager (closes the file)."""

    def __init__(self, path: Path | str, *, clock: Clock | None = None) -> None:
        self.path = Path(path)
        self._clock = clock or MonotonicClock()
        self._file: BinaryIO | None = self.path.open("wb")
        self._unix_minus_clock_s = time.time() - self._clock.now_s()
        self.records = 0

    def write(self, frame: bytes, t_unix_us: int) -> None:
        """Raises `ValueError` where the file is closed or the stamp is past what a .tlog's
        64 bits hold (a replay of a log stamped near them)."""
        if self._file is None:
            raise ValueError(f"{self.path} is closed")
        stamp_us = max(0, int(t_unix_us))
        if stamp_us > _MAX_STAMP_US:  # struct.error, which no caller expected
            raise ValueError(f"stamp {stamp_us} us is past a .tlog's 64-bit stamps")
        self._file.write(_STAMP.pack(stamp_us) + frame)
        self.records += 1

    def record(self, frame: bytes, t_s: float) -> None:
        """A frame at companion-clock time `t_s` (the connection's `recorder` hook)."""
        self.write(frame, round((t_s + self._unix_minus_clock_s) * 1e6))

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


#: the longest step a fast replay moves its clock by (see `ReplayTransport.recv`)
FAST_STEP_S = 0.1

#: how much of a silence in the log a fast replay steps through (the rest it jumps over)
FAST_STEPPED_SILENCE_S = 60.0


async def _let_run() -> None:
    """A few turns of the event loop: a sleeper the clock woke (through the loop) sends."""
    for _ in range(3):
        await asyncio.sleep(0)


class ReplayTransport:
    """A `Transport` that plays a .tlog into a `MavlinkConnection`.

    `fast=False`: the first frame is delivered when first asked for, and each other one
    when its recorded offset from the first has elapsed on the real clock since (recorded
    speed). `fast=True`: frames go as fast as the
    connection takes them, and `clock` (a `ManualClock`, which the connection must also use)
    is moved to each record's time, seconds since the log's first record, in steps of
    `FAST_STEP_S` through the first `stepped_silence_s` of a silence in the log (so that the
    link's heartbeats go out, and a loss is noticed) and at once past that. `sent`, when set,
    receives every frame the application sends, stamped in the log's own time base; a frame
    it cannot take (a full disk) is counted in `sent_errors`, and the replay goes on.
    `finished` is set after the last frame, or where the log could not be read on (`error`
    says why).
    """

    def __init__(
        self,
        path: Path | str,
        *,
        fast: bool = False,
        clock: Clock | None = None,
        sent: TlogWriter | None = None,
        stepped_silence_s: float = FAST_STEPPED_SILENCE_S,
    ) -> None:
        self.path = Path(path)
        self.fast = fast
        self.stepped_silence_s = stepped_silence_s
        if fast and not isinstance(clock, ManualClock):
            raise ValueError("fast replay needs the connection's ManualClock")
        self.clock: Clock = clock or MonotonicClock()
        self.description = f"replay:{self.path}"
        self.sent = sent
        self.finished = asyncio.Event()
        self.delivered = 0
        self.sent_errors = 0
        self.error: OSError | None = None  # why the log stopped before its end
        self.read_stats = TlogReadStats()  # the log's corrupt stretches, passed over
        self._records: Iterator[TlogRecord] | None = None
        self._t0_unix_us: int | None = None
        self._t0_clock_s = 0.0

    @property
    def datagram_boundaries(self) -> bool:
        return True  # one record is one frame

    @property
    def dropped(self) -> int:
        return 0

    async def open(self) -> None:
        self._records = read_tlog(self.path, stats=self.read_stats)
        self._t0_clock_s = self.clock.now_s()

    def _log_time_s(self, record: TlogRecord) -> float:
        if self._t0_unix_us is None:
            # the first record goes at once and anchors the rest: anchored at open(), a
            # consumer that started late got every record due meanwhile in one burst
            self._t0_unix_us = record.t_unix_us
            self._t0_clock_s = self.clock.now_s()
        return (record.t_unix_us - self._t0_unix_us) * 1e-6

    async def recv(self) -> Datagram:
        try:
            record = next(self._records, None) if self._records is not None else None
        except OSError as exc:
            # the log itself failed (a bad disk, a file that cannot be read): no reopening
            # helps, and raised to the link it was taken for a dropped link, retried forever
            self.error = exc
            record = None
        if record is None:
            self.finished.set()
            await asyncio.Event().wait()  # nothing more, ever; the owner closes us
        assert record is not None
        offset_s = self._log_time_s(record)
        if self.fast:
            clock = self.clock
            assert isinstance(clock, ManualClock)
            target = self._t0_clock_s + offset_s
            # through a silence in the log in steps, each let run, so that what the link
            # sends on its clock (a heartbeat a second) goes out in it as at recorded speed,
            # and it notices the loss; past `stepped_silence_s`, straight to the next record
            # (a board without a clock that stamps 1970 until it has one jumps 56 years:
            # stepped, that took days)
            stepped_until = clock.now_s() + self.stepped_silence_s
            while target - clock.now_s() > FAST_STEP_S and clock.now_s() < stepped_until:
                clock.set(clock.now_s() + FAST_STEP_S)
                await _let_run()
            if target > clock.now_s():
                clock.set(target)
            await asyncio.sleep(0)  # let the consumers run between frames
        else:
            delay = self._t0_clock_s + offset_s - self.clock.now_s()
            await asyncio.sleep(max(0.0, delay))
        self.delivered += 1
        return Datagram(record.frame, None, self.clock.now_s())

    def send(self, data: bytes) -> bool:
        if self.sent is None:
            return True  # a replay has no autopilot to take it: as good as sent
        base = self._t0_unix_us if self._t0_unix_us is not None else int(time.time() * 1e6)
        try:
            self.sent.write(data, base + round((self.clock.now_s() - self._t0_clock_s) * 1e6))
        except (OSError, ValueError) as exc:
            # as the connection's recorder: a log that fails must not stop the link (raised
            # here, it ended the heartbeat task, and the connection with it)
            self.sent_errors += 1
            if self.sent_errors == 1:
                log.warning("%s: what is sent is not logged: %s", self.sent.path, exc)
        return True

    def set_peer(self, peer: tuple[str, int] | None) -> None:
        return None

    async def close(self) -> None:
        records, self._records = self._records, None
        if isinstance(records, Generator):
            records.close()  # closes the log now, not when the generator is collected
