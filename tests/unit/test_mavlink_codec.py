"""The codec and the connection string parser; a hypothesis fuzz of the decoder."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.link.mavlink import (
    ConnectionUrlError,
    MavlinkCodec,
    SerialTransport,
    TcpTransport,
    UdpTransport,
    dialect,
    frame_header,
    open_transport,
)

_SENDER = MavlinkCodec(1, 1)
_VALID = _SENDER.encode(dialect.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))


def _attitudes(messages: list[Any]) -> list[Any]:
    return [m for m in messages if m.get_type() == "ATTITUDE"]


# After any garbage, valid frames come through again: a stray start byte or a damaged length
# may rightly make the parser wait for up to 280 bytes first (a 255-byte payload with header,
# checksum and signature), so twelve 28-byte frames are sent after it.
_RECOVERY = _VALID * 12


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=300), st.just(_VALID)), max_size=8))
def test_the_decoder_takes_any_bytes_and_recovers(chunks: list[bytes]) -> None:
    codec = MavlinkCodec(1, 191)
    got = [msg for chunk in chunks for msg in codec.decode(chunk)]
    # only the valid frames' message can come out of the garbage (a random frame that passes
    # the checksum by chance aside), and decoding goes on afterwards
    assert all(m.roll == pytest.approx(0.1) for m in _attitudes(got))
    assert len(_attitudes(got)) <= sum(chunk == _VALID for chunk in chunks)
    assert _attitudes(codec.decode(_RECOVERY)), "the decoder did not recover"


@settings(max_examples=200, deadline=None)
@given(st.integers(0, len(_VALID) - 1), st.integers(1, 255))
def test_any_corrupted_byte_is_dropped_or_still_a_valid_frame(i: int, xor: int) -> None:
    data = bytearray(_VALID)
    data[i] ^= xor
    codec = MavlinkCodec(1, 191)
    corrupted = codec.decode(bytes(data))
    # the corrupted frame never decodes as an ATTITUDE with other values
    assert all(m.roll == pytest.approx(0.1) and m.time_boot_ms == 5 for m in _attitudes(corrupted))
    recovered = codec.decode(_RECOVERY)
    assert _attitudes(recovered), "the decoder did not recover"
    assert all(m.roll == pytest.approx(0.1) for m in _attitudes(recovered))


def test_round_trip_and_header() -> None:
    codec = MavlinkCodec(1, 191)
    (msg,) = codec.decode(_VALID)
    assert msg.get_type() == "ATTITUDE" and msg.time_boot_ms == 5
    assert frame_header(_VALID) == (1, 1, dialect.MAVLINK_MSG_ID_ATTITUDE)
    assert frame_header(b"\x00") is None


def test_connection_strings() -> None:
    t = open_transport("udpin:0.0.0.0:14550")
    assert isinstance(t, UdpTransport) and t.server
    t = open_transport("udpout:127.0.0.1:14555")
    assert isinstance(t, UdpTransport) and not t.server
    assert isinstance(open_transport("tcp:127.0.0.1:5760"), TcpTransport)
    s = open_transport("/dev/ttyAMA0,57600")
    assert isinstance(s, SerialTransport) and s.baud == 57600
    for bad in ("udpin:14550", "tcp:host:port", "carrier-pigeon", "udpout:h:70000"):
        with pytest.raises(ConnectionUrlError):
            open_transport(bad)


def test_bad_input_is_logged_at_a_bounded_rate(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from companion.link.mavlink import RateLimitedLog

    limited = RateLimitedLog(logging.getLogger("test.limited"), interval_s=5.0)
    with caplog.at_level(logging.INFO, logger="test.limited"):
        for i in range(1000):
            limited.warning("garbage", i * 0.001, "bad input")
        limited.warning("garbage", 6.0, "bad input")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["bad input", "bad input (999 more like it not logged)"]
