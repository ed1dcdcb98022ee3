"""Bad input over real UDP never breaks the link: garbage, truncated frames, bad CRC,
unknown ids, a flood from another system; and MAVLink 2 signing."""

from __future__ import annotations

import asyncio
import hashlib
import random
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from companion.link.mavlink import (
    Datagram,
    Flavour,
    LinkState,
    MavlinkCodec,
    MavlinkConnection,
    TransportError,
    dialect,
    load_signing_key,
)
from companion.sim.vehicle import SimVehicle


async def _until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - polls state owned by other tasks
            await asyncio.sleep(0.01)


def _frames(codec: MavlinkCodec) -> list[bytes]:
    return [
        codec.encode(dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)),
        codec.encode(dialect.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
        codec.encode(dialect.MAVLink_timesync_message(0, 12345)),
        codec.encode(dialect.MAVLink_statustext_message(6, b"hello")),
    ]


def _mutations(rng: random.Random, frames: list[bytes]) -> bytes:
    kind = rng.randrange(7)
    frame = rng.choice(frames)
    if kind == 0:
        return rng.randbytes(rng.randrange(1, 300))
    if kind == 1:  # truncated
        return frame[: rng.randrange(1, len(frame))]
    if kind == 2:  # a flipped byte (bad CRC, bad length, bad id...)
        i = rng.randrange(len(frame))
        return frame[:i] + bytes([frame[i] ^ (1 << rng.randrange(8))]) + frame[i + 1 :]
    if kind == 3:  # unknown message id, valid framing otherwise
        b = bytearray(frame)
        b[7:10] = rng.randrange(60000, 1 << 24).to_bytes(3, "little")
        return bytes(b)
    if kind == 4:  # a start marker and a huge length
        return bytes([0xFD, 0xFF]) + rng.randbytes(rng.randrange(0, 40))
    if kind == 5:  # several frames and garbage glued together
        return b"".join(rng.choice([*frames, rng.randbytes(5)]) for _ in range(4))
    return frame


async def test_fuzzed_datagrams_never_escape_and_are_counted() -> None:
    async with SimVehicle() as vehicle, MavlinkConnection(vehicle.url) as link:
        await link.wait_connected(3.0)
        rng = random.Random(7)
        frames = _frames(MavlinkCodec(1, 1))
        for _ in range(3000):
            link.handle_datagram(Datagram(_mutations(rng, frames), None, link.clock.now_s()))
        bad = link.stats.bad_data
        assert bad.get("garbage", 0) > 100
        assert bad.get("bad_crc", 0) > 50
        assert link.stats.unknown_ids > 50
        # still the same vehicle, still connected, still reading
        n = link.stats.messages
        await _until(lambda: link.stats.messages > n + 5)
        assert link.state is LinkState.CONNECTED


async def test_garbage_and_a_flood_from_another_system_over_udp() -> None:
    async with MavlinkConnection("udpin:127.0.0.1:0") as link:
        port = link.transport.local_address[1]  # type: ignore[attr-defined]
        async with SimVehicle(peer=("127.0.0.1", port)):
            await link.wait_connected(3.0)
            other = MavlinkCodec(42, 1)
            rng = random.Random(3)
            base, sent = link.stats.bytes, 0
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                for i in range(2000):
                    if i % 2:
                        data = rng.randbytes(rng.randrange(1, 200))
                    else:
                        msg = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
                        data = other.encode(msg)
                    sent += sock.sendto(data, ("127.0.0.1", port))
                    if i % 20 == 19:
                        # A flood, not a kernel-buffer overflow: at most about 8 kB ahead of
                        # what the link has read, however slow the machine (a fixed pace
                        # outran the event loop on a slow one and the kernel dropped most).
                        behind = sent - 8000
                        await _until(lambda behind=behind: link.stats.bytes - base >= behind)
            await _until(lambda: link.stats.from_other_systems >= 500)
            assert link.vehicle is not None and link.vehicle.system_id == 1
            # another component of the same vehicle (a gimbal's ATTITUDE) is not the autopilot
            gimbal = MavlinkCodec(1, 154)
            att = dialect.MAVLink_attitude_message(1, 1.0, 1.0, 1.0, 0, 0, 0)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.sendto(gimbal.encode(att), ("127.0.0.1", port))
            await _until(lambda: link.stats.from_other_components >= 1)
            n = link.stats.messages
            await _until(lambda: link.stats.messages > n + 5)
            assert link.state is LinkState.CONNECTED
            assert sum(link.stats.bad_data.values()) > 0


async def test_a_remote_id_modules_heartbeat_is_not_taken_for_the_autopilot() -> None:
    # ArduRemoteID beats as type ODID, autopilot ARDUPILOTMEGA, from the vehicle's system
    # id, component 236; the autopilot forwards it, and it may be heard first.
    async with MavlinkConnection("udpin:127.0.0.1:0") as link:
        port = link.transport.local_address[1]  # type: ignore[attr-defined]
        remote_id = MavlinkCodec(1, 236)
        beat = dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_ODID, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3
        )
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(remote_id.encode(beat), ("127.0.0.1", port))
            await _until(lambda: link.stats.bytes > 0)
            assert link.vehicle is None
            async with SimVehicle(peer=("127.0.0.1", port)):
                await link.wait_connected(3.0)
                sock.sendto(remote_id.encode(beat), ("127.0.0.1", port))
                n = link.stats.messages
                await _until(lambda: link.stats.messages > n + 5)
                assert link.vehicle is not None and link.vehicle.component_id == 1


async def test_mavlink_cut_into_datagrams_anywhere_loses_nothing() -> None:
    # A transparent serial-to-UDP bridge cuts the autopilot's byte stream anywhere; a ground
    # station's whole frames arrive on the same port between the pieces. Each sender's bytes
    # are their own stream: every frame of both is decoded.
    autopilot, gcs = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    beat = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
    data = b"".join(
        autopilot.encode(
            beat
            if i % 50 == 0
            else dialect.MAVLink_attitude_message(i * 20, 0.01 * i, 0.02, 0.03, 0, 0, 0)
        )
        for i in range(300)
    )
    pieces = [data[i : i + 61] for i in range(0, len(data), 61)]
    async with MavlinkConnection(
        "udpin:127.0.0.1:0", send_heartbeat=False, timesync_interval_s=0
    ) as link:
        port = link.transport.local_address[1]  # type: ignore[attr-defined]
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bridge,
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as station,
        ):
            sent = 0
            for i, piece in enumerate(pieces):
                sent += bridge.sendto(piece, ("127.0.0.1", port))
                if i % 3 == 0:
                    sent += station.sendto(gcs.encode(beat), ("127.0.0.1", port))
                await asyncio.sleep(0.001)
            await _until(lambda: link.stats.bytes >= sent)
        assert link.stats.messages + link.stats.before_autopilot == 300
        assert link.stats.from_other_systems == len(range(0, len(pieces), 3))
        assert sum(link.stats.bad_data.values()) == 0


KEY = bytes(range(32))


async def test_signed_traffic_is_accepted() -> None:
    async with (
        SimVehicle(signing_key=KEY) as vehicle,
        MavlinkConnection(vehicle.url, signing_key=KEY) as link,
    ):
        await link.wait_connected(3.0)
        n = link.stats.messages
        await _until(lambda: link.stats.messages > n + 5)
        assert link.stats.bad_signature == 0
        assert link.stats.unsigned_rejected == 0
        assert link.codec.signature_counts["good"] > 5


@pytest.mark.parametrize("vehicle_key", [None, bytes(32)], ids=["unsigned", "wrong-key"])
async def test_unsigned_and_wrongly_signed_traffic_is_dropped(vehicle_key: bytes | None) -> None:
    # PX4: it streams without being asked (ArduPilot sends only its 1 Hz heartbeat to a
    # link that never got its requests through)
    async with (
        SimVehicle(Flavour.PX4, signing_key=vehicle_key) as vehicle,
        MavlinkConnection(vehicle.url, signing_key=KEY) as link,
    ):
        await _until(lambda: vehicle.stats.received["HEARTBEAT"] >= 1)
        await _until(lambda: link.stats.unsigned_rejected + link.stats.bad_signature >= 10)
        assert link.vehicle is None
        assert link.state is LinkState.SEARCHING
        assert link.stats.messages == 0
        if vehicle_key is None:
            assert link.stats.unsigned_rejected >= 10 and link.stats.bad_signature == 0
        else:
            assert link.stats.bad_signature >= 10 and link.stats.unsigned_rejected == 0


async def test_one_bad_signed_frame_does_not_lock_the_autopilot_out() -> None:
    # The CRC does not cover the signature block: a frame whose timestamp a bit flip pushed
    # years ahead still decodes, as does a frame forged with another key. Neither may make
    # the autopilot's genuine (older-stamped) frames look like replays.
    async with (
        SimVehicle(signing_key=KEY) as vehicle,
        MavlinkConnection(vehicle.url, signing_key=KEY) as link,
    ):
        await link.wait_connected(3.0)
        heartbeat = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
        flipped = bytearray(vehicle.codec.encode(heartbeat))
        flipped[-7] ^= 0x40  # bit 46 of the timestamp
        ahead = vehicle.codec._mav.signing.timestamp + 10**9
        forger = MavlinkCodec(1, 1, signing_key=bytes(32), signing_timestamp=ahead)
        for frame in (bytes(flipped), forger.encode(heartbeat)):
            assert MavlinkCodec(9, 9).decode(frame)  # both pass the CRC
            link.handle_datagram(Datagram(frame, None, link.clock.now_s()))
        assert link.stats.bad_signature == 2
        n = link.stats.messages
        await _until(lambda: link.stats.messages > n + 10)
        assert link.stats.bad_signature == 2
        assert link.state is LinkState.CONNECTED


async def test_signing_with_a_clock_before_2015(monkeypatch: pytest.MonkeyPatch) -> None:
    # A board without a real-time clock boots in 2000: the link must start (timestamp 0,
    # not a negative one pymavlink cannot pack) and the vehicle's timestamps raise ours
    # until the vehicle accepts our frames.
    async with SimVehicle(signing_key=KEY) as vehicle:
        monkeypatch.setattr(time, "time", lambda: 946684800.0)  # 2000-01-01
        async with MavlinkConnection(vehicle.url, signing_key=KEY) as link:
            await link.wait_connected(3.0)
            await _until(lambda: vehicle.stats.received["HEARTBEAT"] >= 1, 5.0)
            assert link.state is LinkState.CONNECTED


def test_signing_key_file_forms(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex() + "\n")
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse\n")
    assert load_signing_key(raw) == KEY
    assert load_signing_key(hexed) == KEY
    assert len(load_signing_key(phrase)) == 32
    assert load_signing_key(phrase) != KEY
    # 32 bytes of text are a passphrase, as MAVProxy takes it: 31 characters and a newline,
    # or 32 without one
    for text in ("a" * 31 + "\n", "correct horse battery staple 123"):
        phrase.write_bytes(text.encode())
        assert len(text.encode()) == 32
        assert load_signing_key(phrase) == hashlib.sha256(text.strip().encode()).digest()
    # a hex key with a digit dropped, one added, or one mistyped was hashed as a passphrase:
    # another key, and `config check` said nothing
    good = KEY.hex()
    for typo in (good[:-1], good + "0", good[:10] + "g" + good[11:]):
        hexed.write_text(typo + "\n")
        with pytest.raises(TransportError, match="looks like a hex key but is not one"):
            load_signing_key(hexed)
    # while a passphrase of that length, which is mostly not hex, is one
    phrase.write_text("the quick brown fox jumps over the lazy dog, twice over, at noon\n")
    assert len(load_signing_key(phrase)) == 32


async def test_a_ground_stations_command_ack_is_not_taken_for_ours() -> None:
    # Behind a router the autopilot's acks to a ground station's commands reach us too: a
    # refusal of the same command, for system 255, must not answer ours.
    autopilot = MavlinkCodec(1, 1)
    async with MavlinkConnection("udpin:127.0.0.1:0") as link:
        port = link.transport.local_address[1]  # type: ignore[attr-defined]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setblocking(False)
            loop = asyncio.get_running_loop()
            hb = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
            await loop.sock_sendto(sock, autopilot.encode(hb), ("127.0.0.1", port))
            await link.wait_connected(3.0)
            cmd = dialect.MAV_CMD_SET_MESSAGE_INTERVAL
            asking = asyncio.create_task(link.command_long(cmd, (30.0, 1e4), timeout_s=2.0))
            data = await loop.sock_recv(sock, 4096)
            while not any(m.get_type() == "COMMAND_LONG" for m in MavlinkCodec(9, 9).decode(data)):
                data = await loop.sock_recv(sock, 4096)
            for result, system, component in [
                (dialect.MAV_RESULT_DENIED, 255, 190),  # the ground station's
                (dialect.MAV_RESULT_ACCEPTED, 1, 191),  # ours
            ]:
                ack = dialect.MAVLink_command_ack_message(cmd, result, 0, 0, system, component)
                await loop.sock_sendto(sock, autopilot.encode(ack), ("127.0.0.1", port))
            assert await asking == dialect.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize(
    ("option", "value", "says"),
    [
        ("heartbeat_timeout_s", 0.0, "heartbeat_timeout_s must be a finite number > 0"),
        ("heartbeat_timeout_s", float("nan"), "heartbeat_timeout_s must be a finite number > 0"),
        ("heartbeat_interval_s", 0.0, "heartbeat_interval_s must be a finite number > 0"),
        ("timesync_interval_s", -0.1, "timesync_interval_s must be a finite number >= 0"),
        ("timesync_interval_s", float("inf"), "timesync_interval_s must be a finite number >= 0"),
    ],
)
def test_a_link_refuses_periods_it_cannot_keep_before_it_opens_anything(
    option: str, value: float, says: str
) -> None:
    # a 0 heartbeat timeout lost the link at every frame; a 0 heartbeat period spun its loop
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ValueError, match=says):
        MavlinkConnection(f"udpin:127.0.0.1:{port}", **{option: value})
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", port))  # nothing was left bound to it


async def test_a_listener_that_raises_costs_no_other_listener_or_subscriber_its_news(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # the first listener's bug was caught around the whole message: the second was never
    # called, the HEARTBEAT never reached subscribers, and it was counted as a parser error
    async with SimVehicle() as vehicle, MavlinkConnection(vehicle.url) as link:
        seen: list[str] = []

        def broken() -> None:
            raise AttributeError("a bug in a listener")

        link.on_reboot(broken)
        link.on_reboot(lambda: seen.append("reboot"))
        await link.wait_connected(3.0)
        with link.subscribe(frozenset({"HEARTBEAT"})) as beats:
            await asyncio.sleep(0.3)
            vehicle.reboot()
            await _until(lambda: seen == ["reboot"])
            assert link.stats.listener_errors == 1
            assert link.stats.parser_errors == 0 and link.stats.route_errors == 0
            async with asyncio.timeout(3.0):
                while (await beats.get()).t_rx_s < link.clock.now_s() - 0.5:
                    pass  # heartbeats after the reboot still reach subscribers
        assert "a bug in a listener" in caplog.text
