"""Telemetry logs: write what a live link received, replay it through the same code, get
the same attitude stream; read the real SITL logs where present."""

from __future__ import annotations

import asyncio
import json
import random
import struct
import time
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.commands.replay_cmd import _stream_rate_hz, replay
from companion.config import AutopilotConfig
from companion.link import tlog
from companion.link.autopilot import MavlinkAutopilot
from companion.link.mavlink import Flavour, MavlinkCodec, MavlinkConnection, dialect, frame_header
from companion.link.tlog import TlogError, TlogReadStats, TlogWriter, read_tlog
from companion.sim.vehicle import ModelSettings, SimVehicle

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def _decode_all(path: Path) -> list[object]:
    codec = MavlinkCodec(250, 1)
    out: list[object] = []
    for record in read_tlog(path, strict=True):
        out.extend(codec.decode(record.frame))
        codec.reset()
    return out


@pytest.mark.parametrize("flavour", [Flavour.ARDUPILOT, Flavour.PX4], ids=lambda f: f.value)
async def test_replay_of_a_written_tlog_reproduces_the_attitude_stream(
    tmp_path: Path, flavour: Flavour
) -> None:
    log = tmp_path / "live.tlog"
    model = ModelSettings(gust_sigma_m_s=0.5, attitude_noise_rad=0.01, seed=5)
    with TlogWriter(log) as writer:
        async with SimVehicle(flavour, model=model) as vehicle:
            conn = MavlinkConnection(vehicle.url, recorder=writer.record)
            async with MavlinkAutopilot(conn) as ap:
                await ap.wait_ready(5.0)
                await asyncio.sleep(1.0)
                await vehicle.stop()  # no traffic in flight when we look
                await asyncio.sleep(0.1)
                live = list(ap.attitude._samples)
                dropped = ap.health.samples_out_of_order
    assert len(live) > 30

    sent = tmp_path / "sent.tlog"
    summary = await replay(log, AutopilotConfig(), fast=True, out=sent)
    assert summary["autopilot"] == flavour.value

    # Replay through the same code once more to get at the buffer itself.
    from companion.clock import ManualClock
    from companion.link.tlog import ReplayTransport

    clock = ManualClock()
    transport = ReplayTransport(log, fast=True, clock=clock)
    conn2 = MavlinkConnection("replay", transport=transport, clock=clock)
    async with MavlinkAutopilot(conn2, request_retries=1, request_timeout_s=0.01) as ap2:
        await transport.finished.wait()
        await asyncio.sleep(0.05)
        replayed = list(ap2.attitude._samples)
    # Same samples, same order, bit for bit, except those the live link dropped and counted:
    # on a loaded machine its first TIMESYNC round trip can move its clock mapping back past
    # the newest sample (stamped from arrival times until then), and a sample older than the
    # newest is refused (health.samples_out_of_order); the replay stamps every one from the
    # recorded arrival times.
    live_q = [s.q_body_to_ned for s in live]
    replayed_q = [s.q_body_to_ned for s in replayed]
    matched: list[tuple[Any, Any]] = []  # (replayed, live), live a subsequence of replayed
    it = iter(replayed)
    for sample in live:
        for r in it:
            if r.q_body_to_ned == sample.q_body_to_ned:
                matched.append((r, sample))
                break
    assert len(matched) == len(live_q), "a live sample is not in the replay, in order"
    assert 0 <= len(replayed_q) - len(live_q) <= dropped
    # ...at the same times within the mapping's error: the live link stamped them through
    # TIMESYNC round trips, the replay (whose TIMESYNC answers were meant for the recorded
    # run) through the recorded arrival times, both from the autopilot's own time_boot_ms.
    # (Before its first round trip the live link also stamped from arrival times, so the
    # first samples may differ by the jitter of a loaded machine.)
    offset = replayed[-1].t_s - live[-1].t_s
    assert all(abs(r.t_s - offset - s.t_s) < 0.02 for r, s in matched)
    # What the app sent during the replay was recorded too, from our ids.
    sent_ids = Counter(frame_header(r.frame)[:2] for r in read_tlog(sent))  # type: ignore[index]
    assert sent_ids[(1, 191)] > 0


def _attitude_log(path: Path, n: int, yaw_step: float) -> list[bytes]:
    """Writes `n` ATTITUDE frames 20 ms apart to the .tlog `path`; returns the frames."""
    codec = MavlinkCodec(1, 1)
    frames = [
        codec.encode(dialect.MAVLink_attitude_message(i, 0.0, 0.0, yaw_step * i, 0, 0, 0))
        for i in range(n)
    ]
    with TlogWriter(path) as w:
        for i, f in enumerate(frames):
            w.write(f, 1_700_000_000_000_000 + i * 20_000)
    return frames


def test_tlog_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    frames = _attitude_log(path, 5, 0.1)
    records = list(read_tlog(path, strict=True))
    assert [r.frame for r in records] == frames
    assert records[1].t_unix_us - records[0].t_unix_us == 20_000
    path.write_bytes(path.read_bytes()[:-3])
    stats = TlogReadStats()
    assert len(list(read_tlog(path, stats=stats))) == 4  # a truncated last record ends the log
    assert stats.skipped_bytes == 8 + len(frames[4]) - 3
    with pytest.raises(TlogError, match="truncated"):
        list(read_tlog(path, strict=True))
    path.write_bytes(path.read_bytes()[: -(8 + len(frames[4]) - 3) + 5])
    stats = TlogReadStats()
    assert len(list(read_tlog(path, stats=stats))) == 4
    assert (stats.skipped_bytes, stats.skips) == (5, 1)  # too short for a record's head
    with pytest.raises(TlogError, match="trailing bytes"):
        list(read_tlog(path, strict=True))


def test_a_long_log_is_read_in_chunks_not_whole(tmp_path: Path) -> None:
    # read whole, a long flight's log (hundreds of megabytes) took as much memory; now the
    # shipped chunk bounds it (3.2 MB for a 4 MB log and for a 40 MB one alike)
    path = tmp_path / "long.tlog"
    # long frames (FILE_TRANSFER_PROTOCOL's 251-byte payload): fewer records to trace
    big = dialect.MAVLink_file_transfer_protocol_message(0, 1, 1, list(range(251)))
    frame = MavlinkCodec(1, 1).encode(big)
    n = 12_000_000 // (8 + len(frame))
    path.write_bytes(
        b"".join(struct.pack(">Q", 1_700_000_000_000_000 + k) + frame for k in range(n))
    )
    tracemalloc.start()
    try:
        count = sum(1 for _ in read_tlog(path, strict=True))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert count == n
    assert peak < 4 * tlog._CHUNK_BYTES, f"{peak} bytes held reading a {n}-record log"


@pytest.mark.parametrize("chunk_bytes", [1, 7, 1 << 20])
def test_a_corrupt_record_is_passed_over_not_the_end_of_the_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, chunk_bytes: int
) -> None:
    # A flipped byte in a flight's log must not silently end its replay there; and the log
    # is read in chunks, records and corrupt stretches cut across their edges.
    monkeypatch.setattr(tlog, "_CHUNK_BYTES", chunk_bytes)
    path = tmp_path / "flight.tlog"
    frames = _attitude_log(path, 500, 0.01)
    data = bytearray(path.read_bytes())
    starts = np.cumsum([0] + [8 + len(f) for f in frames])
    bad = (10, 11, 300)  # two records in a row, then one more
    for k in bad:
        data[starts[k] + 8] = 0x00  # its start byte
    path.write_bytes(bytes(data))
    stats = TlogReadStats()
    records = list(read_tlog(path, stats=stats))
    assert [r.frame for r in records] == [f for k, f in enumerate(frames) if k not in bad]
    assert (stats.skipped_bytes, stats.skips) == (sum(8 + len(frames[k]) for k in bad), 2)
    with pytest.raises(TlogError, match="not a MAVLink frame"):
        list(read_tlog(path, strict=True))


@pytest.mark.skipif(
    not (DATA / "sitl" / "hover.tlog").is_file(), reason="../shared/data/sitl absent"
)
def test_reads_the_real_ardupilot_sitl_log() -> None:
    counts = Counter(
        (m.get_type(), m.get_srcSystem(), m.get_srcComponent())  # type: ignore[attr-defined]
        for m in _decode_all(DATA / "sitl" / "hover.tlog")
    )
    # the figures of ../shared/data/sitl/RATES.md
    assert sum(counts.values()) == 17060
    assert counts[("ATTITUDE", 1, 1)] == 4431
    assert counts[("LOCAL_POSITION_NED", 1, 1)] == 2472
    assert counts[("HEARTBEAT", 255, 190)] == 94


@pytest.mark.skipif(
    not (DATA / "sitl" / "precland_angle_companion.tlog").is_file(),
    reason="../shared/data/sitl absent",
)
async def test_replays_the_real_ardupilot_companion_log() -> None:
    summary = await replay(
        DATA / "sitl" / "precland_angle_companion.tlog", AutopilotConfig(), fast=True
    )
    assert summary["autopilot"] == "ardupilot"
    assert summary["vehicle"] == [1, 1]
    assert summary["attitude_samples"] == 4630
    assert summary["attitude_rate_hz"] == pytest.approx(50.0, abs=1.0)
    assert summary["position_samples"] == 2671
    assert summary["link"]["link_losses"] == 0


@pytest.mark.skipif(
    not (DATA / "px4" / "precland_companion.tlog").is_file(), reason="../shared/data/px4 absent"
)
async def test_replays_the_real_px4_companion_log() -> None:
    summary = await replay(DATA / "px4" / "precland_companion.tlog", AutopilotConfig(), fast=True)
    assert summary["autopilot"] == "px4"
    # PX4 streams both; ATTITUDE_QUATERNION is preferred once seen
    assert summary["attitude_samples"] >= 3900
    # 2404 in the log, less the few before PX4's first HEARTBEAT (nothing is taken from a
    # system not yet identified as the autopilot)
    assert 2350 <= summary["position_samples"] <= 2404
    assert summary["link"]["unknown_ids"] > 0  # newer messages than our dialect: counted
    # its simulated rangefinder looks down at 10 Hz: 802 in the log, less those before the
    # first HEARTBEAT; PX4 reads 0 cm on the ground, inside its 0-100 m
    assert 780 <= summary["range_samples"] <= 802
    assert summary["ranges_out_of_range"] == 0


@pytest.mark.skipif(
    not (DATA / "px4" / "precland_companion.tlog").is_file(), reason="../shared/data/px4 absent"
)
async def test_the_recorded_px4_rangefinder_follows_its_ekf_height() -> None:
    from companion.clock import ManualClock
    from companion.link.tlog import ReplayTransport

    class Recording(MavlinkAutopilot):
        def _add_range(self, t_s: float, fields: Any) -> None:
            super()._add_range(t_s, fields)
            if self.range is not None and (not seen or seen[-1] is not self.range):
                seen.append(self.range)

    seen: list[Any] = []
    clock = ManualClock()
    transport = ReplayTransport(DATA / "px4" / "precland_companion.tlog", fast=True, clock=clock)
    conn = MavlinkConnection("replay", transport=transport, clock=clock)
    async with Recording(conn, ask_streams=False, buffer_capacity=1_000_000) as ap:
        await transport.finished.wait()
        await asyncio.sleep(0.05)
        pairs = np.array([(r.distance_m, -ap.position.at(r.t_s)[2]) for r in seen[10:]])
    # stamped on the same clock as the EKF's positions: the reading follows the height
    # through the climb, hover at 2.8 m and landing, less a constant (the EKF's origin sits
    # 0.46 m under the ground here); measured: the rest under 0.24 m, 0.17 m at the 95th
    # percentile (the simulated sensor's noise and the vehicle's tilt)
    airborne = pairs[:, 1] > 1.0
    assert airborne.sum() > 500 and pairs[:, 0].max() > 2.0
    gap = pairs[airborne, 0] - pairs[airborne, 1]
    assert np.median(gap) == pytest.approx(-0.46, abs=0.1)
    assert np.percentile(np.abs(gap - np.median(gap)), 95) < 0.3


@pytest.mark.skipif(
    not (DATA / "px4" / "precland_companion.tlog").is_file(), reason="../shared/data/px4 absent"
)
async def test_a_replay_asks_the_recording_for_no_stream(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # A recording answers no request: every stream was reported refused, with advice to set
    # the autopilot's stream rates
    sent = tmp_path / "sent.tlog"
    summary = await replay(
        DATA / "px4" / "precland_companion.tlog", AutopilotConfig(), fast=True, out=sent
    )
    assert summary["attitude_samples"] >= 3900 and summary["sent_frames"] > 0
    codec = MavlinkCodec(1, 1)
    types = Counter(m.get_type() for rec in read_tlog(sent) for m in codec.decode(rec.frame))
    assert types["HEARTBEAT"] > 0 and types["COMMAND_LONG"] == 0
    assert not [r for r in caplog.records if "refused" in r.getMessage()]


async def test_replay_at_recorded_speed_takes_the_recorded_time(tmp_path: Path) -> None:
    import time

    codec = MavlinkCodec(1, 1)
    hb = dialect.MAVLink_heartbeat_message(2, dialect.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    path = tmp_path / "paced.tlog"
    t0 = 1_700_000_000_000_000
    with TlogWriter(path) as w:
        w.write(codec.encode(hb), t0)
        for i in range(26):  # 0.5 s of attitude at 50 Hz
            q = dialect.MAVLink_attitude_quaternion_message(
                1000 + 20 * i, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0]
            )
            w.write(codec.encode(q), t0 + 20_000 * i)
    start = time.monotonic()
    summary = await replay(path, AutopilotConfig(), fast=False)
    elapsed = time.monotonic() - start
    assert 0.45 <= elapsed < 2.0
    assert summary["autopilot"] == "px4"
    assert summary["attitude_samples"] == 26
    # the samples are stamped by the wall clock on arrival: a scheduler's few milliseconds of
    # lateness on a loaded machine move the rate by about 1 %, and an unpaced replay would
    # give thousands of hertz
    assert summary["attitude_rate_hz"] == pytest.approx(50.0, rel=0.05)


@pytest.mark.skipif(
    not (DATA / "sitl" / "precland_angle_companion.tlog").is_file(),
    reason="../shared/data/sitl absent",
)
def test_replay_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from companion.cli import main

    out = tmp_path / "sent.tlog"
    log = str(DATA / "sitl" / "precland_angle_companion.tlog")
    assert main(["replay", "--fast", log, "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["autopilot"] == "ardupilot"
    assert summary["sent_frames"] > 0 and out.stat().st_size > 0


def test_replay_refuses_to_overwrite_its_log_or_write_where_it_cannot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    log = tmp_path / "flight.tlog"
    codec = MavlinkCodec(1, 1)
    with TlogWriter(log) as w:
        w.write(codec.encode(dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)), 10**15)
    size = log.stat().st_size
    for out, says in (
        (log, "is the log being replayed"),
        (tmp_path / "." / "flight.tlog", "is the log being replayed"),
        (tmp_path, "is a folder"),
        (tmp_path / "nowhere" / "sent.tlog", "does not exist"),
    ):
        assert main(["replay", "--fast", str(log), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
        assert log.stat().st_size == size  # the recording is untouched
    assert main(["replay", "--fast", str(tmp_path)]) == 2
    assert "not a file" in capsys.readouterr().err


def _random_bytes(seed: int, n: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.getrandbits(8) for _ in range(n))


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"# companion\n\nnot a log\n",
        bytes(range(256)) * 64,
        # a frame of an id no dialect knows has no CRC to check: these bytes held one, and
        # passed for a log (status 1, "no autopilot")
        _random_bytes(1, 20000),
    ],
)
def test_replay_of_a_file_without_a_frame_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes
) -> None:
    # README.md, an empty file, random bytes: status 1 ("no autopilot") and not a word
    from companion.cli import main

    path = tmp_path / "notes.tlog"
    path.write_bytes(content)
    assert main(["replay", "--fast", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: no MAVLink message in it: not a .tlog" in err and "Traceback" not in err
    assert capsys.readouterr().out == ""  # and no summary before the refusal


@pytest.mark.skipif(not Path("/proc/self/mem").exists(), reason="no /proc/self/mem to fail")
def test_replay_of_a_log_that_cannot_be_read_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    # a read error of the log itself was taken for a dropped link and retried for ever: a hang
    # (/proc/self/mem answers every read at offset 0 with EIO, as a failing disk does)
    import threading

    from companion.cli import main

    status: list[int] = []
    worker = threading.Thread(
        target=lambda: status.append(main(["replay", "--fast", "/proc/self/mem"])), daemon=True
    )
    worker.start()
    worker.join(20.0)
    assert status == [2], "the replay hung on a log it cannot read"
    err = capsys.readouterr().err
    assert "cannot read the log: Input/output error: '/proc/self/mem'" in err


@pytest.mark.parametrize("rate_hz", [30, 50, 60])
def test_the_summary_rate_of_a_stream_stamped_in_whole_milliseconds(rate_hz: int) -> None:
    # time_boot_ms: a 60 Hz stream's intervals are 16 and 17 ms, and a median of them gave
    # 58.82 Hz (30 Hz: 30.3); a gap of 10 s in it is no slower stream
    t_s = np.floor(np.arange(0.0, 20.0, 1.0 / rate_hz) * 1000 + 0.5) / 1000
    with_gap = np.concatenate([t_s, t_s[-1] + 10.0 + t_s])
    assert _stream_rate_hz(list(t_s)) == pytest.approx(rate_hz, abs=0.01)
    assert _stream_rate_hz(list(with_gap)) == pytest.approx(rate_hz, abs=0.01)
    assert _stream_rate_hz([1.0]) is None


async def test_the_summary_of_a_log_with_a_reboot_in_it(tmp_path: Path) -> None:
    # the rate was the samples over the time they spanned: the 10 s the autopilot was away
    # made a 50 Hz stream 20.8 Hz; the counts are the autopilot's own (the buffers' lengths
    # before, which a reboot seen as a step back in the mapped clock starts again; here the
    # mapping carries the clock on, and the two agree)
    path = tmp_path / "rebooted.tlog"
    codec = MavlinkCodec(1, 1)
    beat = dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
    )
    t0 = 1_700_000_000_000_000
    with TlogWriter(path) as w:
        for stretch, (n, boot_ms) in enumerate(((150, 60_000), (100, 500))):
            base_us = t0 + stretch * 10_000_000
            for k in range(n):
                t_us = base_us + k * 20_000
                if k % 50 == 0:
                    w.write(codec.encode(beat), t_us)
                quat = dialect.MAVLink_attitude_quaternion_message(
                    boot_ms + 20 * k, 1, 0, 0, 0, 0, 0, 0
                )
                w.write(codec.encode(quat), t_us + 1)
                pos = dialect.MAVLink_local_position_ned_message(
                    boot_ms + 20 * k, 0, 0, -5, 0, 0, 0
                )
                w.write(codec.encode(pos), t_us + 2)
    summary = await replay(path, AutopilotConfig(), fast=True)
    assert summary["link"]["autopilot_reboots"] == 1
    assert summary["attitude_samples"] == 250
    assert summary["position_samples"] == 250
    assert summary["attitude_rate_hz"] == pytest.approx(50.0, abs=0.5)


async def test_samples_that_cannot_be_used_are_counted_and_said(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # an estimator not yet initialised (zero quaternions) and PX4 without a position fix
    # (NaN positions): every sample vanished, the summary said 0 and nothing else
    path = tmp_path / "uninitialised.tlog"
    codec = MavlinkCodec(1, 1)
    beat = dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, 0, 0, 4, 3
    )
    nan = float("nan")
    t0 = 1_700_000_000_000_000
    with TlogWriter(path) as w:
        for k in range(20):
            t_ms = 1000 + 50 * k
            w.write(codec.encode(beat), t0 + k * 50_000)
            zero_q = dialect.MAVLink_attitude_quaternion_message(t_ms, 0, 0, 0, 0, 0, 0, 0)
            w.write(codec.encode(zero_q), t0 + k * 50_000 + 1)
            w.write(
                codec.encode(
                    dialect.MAVLink_local_position_ned_message(t_ms, nan, nan, nan, 0, 0, 0)
                ),
                t0 + k * 50_000 + 2,
            )
    with caplog.at_level("WARNING"):
        summary = await replay(path, AutopilotConfig(), fast=True)
    assert summary["attitude_samples"] == 0 and summary["position_samples"] == 0
    rejected = summary["samples_rejected"]
    assert rejected == {"attitude": 20, "position": 20}
    assert "attitude sample not used: quaternion is not unit" in caplog.text
    # each kind said once in the 5 s, not 20 times
    assert caplog.text.count("attitude sample not used") == 1


def test_replay_interrupted_says_what_its_out_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # Ctrl-C with --out: status 130 and not a word of the log of what was sent
    from companion.cli import main
    from companion.commands import replay_cmd

    log = tmp_path / "flight.tlog"
    _heartbeat_log(log, [0, 1, 2])

    async def interrupted(*args: object, **kwargs: object) -> dict[str, object]:
        raise KeyboardInterrupt

    monkeypatch.setattr(replay_cmd, "replay", interrupted)
    out = tmp_path / "sent.tlog"
    assert main(["replay", "--fast", str(log), "--out", str(out)]) == 130
    assert f"interrupted: {out} holds what was sent until then" in capsys.readouterr().err


def test_replay_of_a_log_without_an_autopilot_is_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a ground station's frames alone were called "not a .tlog"
    from companion.cli import main

    path = tmp_path / "gcs.tlog"
    codec = MavlinkCodec(255, 190)
    gcs = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    with TlogWriter(path) as w:
        for k in range(3):
            w.write(codec.encode(gcs), 1_700_000_000_000_000 + k * 1_000_000)
    assert main(["replay", "--fast", str(path)]) == 1
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["autopilot"] is None and summary["link"]["before_autopilot"] == 3
    assert "not a .tlog" not in captured.err


async def test_a_replay_goes_on_when_what_it_sends_cannot_be_logged(tmp_path: Path) -> None:
    # `replay --out` on a full disk: the write raised into the heartbeat task, and the
    # connection ended in an ExceptionGroup (the link's own recorder counts such errors).
    import errno
    import os

    from companion.clock import ManualClock
    from companion.link.tlog import ReplayTransport

    class FullDisk(TlogWriter):
        def write(self, frame: bytes, t_unix_us: int) -> None:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    log = tmp_path / "flight.tlog"
    codec = MavlinkCodec(1, 1)
    hb = dialect.MAVLink_heartbeat_message(2, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    with TlogWriter(log) as w:
        for i in range(20):
            w.write(codec.encode(hb), 1_700_000_000_000_000 + i * 100_000)
    clock = ManualClock()
    with FullDisk(tmp_path / "sent.tlog") as sent:
        transport = ReplayTransport(log, fast=True, clock=clock, sent=sent)
        conn = MavlinkConnection("replay", transport=transport, clock=clock)
        async with MavlinkAutopilot(conn, request_retries=1, request_timeout_s=0.01):
            await transport.finished.wait()
    assert transport.delivered == 20
    assert transport.sent_errors >= 1
    assert conn.stats.sent >= 1  # sent, though not logged


async def test_a_late_first_read_delays_the_replay_not_bunches_it(tmp_path: Path) -> None:
    # The records keep their recorded spacing from the first one delivered: a connection
    # that reads its first frame 0.2 s after opening (a loaded machine) once got the first
    # ten records of a 50 Hz stream at the same instant
    from companion.link.tlog import ReplayTransport

    codec = MavlinkCodec(1, 1)
    hb = dialect.MAVLink_heartbeat_message(2, dialect.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    path = tmp_path / "late.tlog"
    with TlogWriter(path) as w:
        for i in range(3):
            w.write(codec.encode(hb), 1_700_000_000_000_000 + 20_000 * i)
    transport = ReplayTransport(path)
    await transport.open()
    await asyncio.sleep(0.2)
    stamps = [(await transport.recv()).t_rx_s for _ in range(3)]
    await transport.close()
    assert stamps[2] - stamps[0] >= 0.039


def _heartbeat_log(
    path: Path, seconds: list[float], silent: tuple[float, float] = (0.0, 0.0)
) -> None:
    """An ArduPilot's heartbeats at `seconds` (and 10 Hz ATTITUDE from 0 to the last second,
    but in the `silent` span) into the .tlog `path`."""
    codec = MavlinkCodec(1, 1)
    heartbeat = dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
    )
    t0_us = 1_700_000_000_000_000
    rows = [(s, codec.encode(heartbeat)) for s in seconds]
    rows += [
        (k / 10, codec.encode(dialect.MAVLink_attitude_message(k * 100, 0.0, 0.0, 0.0, 0, 0, 0)))
        for k in range(round(seconds[-1] * 10) + 1)
        if not silent[0] < k / 10 < silent[1]
    ]
    with TlogWriter(path) as w:
        for s, frame in sorted(rows, key=lambda r: r[0]):
            w.write(frame, t0_us + round(s * 1e6))


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "recorded-speed"])
async def test_a_silence_in_the_log_is_a_link_loss_at_any_speed(tmp_path: Path, fast: bool) -> None:
    # `replay --fast` jumped a 10 s silence between two frames, between two looks of the
    # watchdog: no loss, where the recorded speed had one; and it sent 2 heartbeats in 88 s
    # of the log's time (the machine's, not the log's, second)
    log, sent = tmp_path / "gap.tlog", tmp_path / "sent.tlog"
    # 4 s without one (the timeout is 3 s), and without any frame: the clock jumps it
    _heartbeat_log(log, [0, 1, 2, 6, 7], silent=(2.0, 6.0))
    summary = await replay(log, AutopilotConfig(), fast=fast, out=sent)
    assert summary["link"]["link_losses"] == 1
    codec = MavlinkCodec(250, 1)
    ours = [
        r.t_unix_us * 1e-6
        for r in read_tlog(sent, strict=True)
        for m in codec.decode(r.frame)
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191
    ]
    assert 6 <= len(ours) <= 9  # one a second of the log's 7
    assert max(np.diff(ours)) < 1.5  # through the silence too (it was a hole of its length)


async def test_a_flavour_forced_against_the_heartbeat_is_warned_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # `--set autopilot.flavour=px4` on an ArduPilot: PX4's targets, which ArduPilot reads
    # otherwise, and not a word
    log = tmp_path / "ardupilot.tlog"
    _heartbeat_log(log, [0, 1, 2])
    with caplog.at_level("WARNING"):
        summary = await replay(log, AutopilotConfig(flavour="px4"), fast=True)
    assert summary["autopilot"] == "px4"  # as forced
    said = [r.getMessage() for r in caplog.records if "announces" in r.getMessage()]
    assert said == [
        'autopilot.flavour is "px4" but the autopilot announces ardupilot in its HEARTBEAT: '
        "targets go out in px4's convention, which ardupilot does not read as meant "
        '(set autopilot.flavour = "auto")'
    ]
    caplog.clear()
    with caplog.at_level("WARNING"):
        await replay(log, AutopilotConfig(flavour="ardupilot"), fast=True)
    assert not [r for r in caplog.records if "announces" in r.getMessage()]


async def test_a_fast_replay_jumps_a_silence_of_years(tmp_path: Path) -> None:
    # A board without a clock stamps 1970 until it has one: a jump of decades between two
    # records. `replay --fast` stepped through it 0.1 s at a time (10 years: some 40 hours).
    codec = MavlinkCodec(1, 1)
    heartbeat = codec.encode(
        dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
        )
    )
    log, sent = tmp_path / "years.tlog", tmp_path / "sent.tlog"
    years_us = 10 * 365 * 86400 * 10**6
    with TlogWriter(log) as w:
        for t_s in (0, 1, 2):
            w.write(heartbeat, 1_000_000 + t_s * 10**6)
        for t_s in (0, 1, 2):
            w.write(heartbeat, 1_000_000 + years_us + t_s * 10**6)
    started = time.monotonic()
    summary = await asyncio.wait_for(replay(log, AutopilotConfig(), fast=True, out=sent), 60)
    assert time.monotonic() - started < 30
    assert summary["frames"] == 6 and summary["link"]["link_losses"] == 1
    # the link's heartbeats went out through the silence's first minute, as at recorded
    # speed, and then the clock jumped
    decoder = MavlinkCodec(250, 1)
    ours = [
        r.t_unix_us
        for r in read_tlog(sent, strict=True)
        for m in decoder.decode(r.frame)
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191
    ]
    assert 55 <= sum(t < 1_000_000 + 70 * 10**6 for t in ours) <= 66
    assert len(ours) <= 70


async def test_a_replay_of_a_log_stamped_near_the_end_of_64_bits_goes_on(tmp_path: Path) -> None:
    # its --out stamps passed 2**64 us: struct.error, which nothing caught, ended the link
    log, sent = tmp_path / "late.tlog", tmp_path / "sent.tlog"
    codec = MavlinkCodec(1, 1)
    heartbeat = codec.encode(
        dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
        )
    )
    with TlogWriter(log) as w:
        for k in range(5):
            w.write(heartbeat, 2**64 - 3_000_000 + k * 500_000)
    summary = await replay(log, AutopilotConfig(), fast=True, out=sent)
    assert summary["autopilot"] == "ardupilot" and summary["frames"] == 5
    with pytest.raises(ValueError, match=r"past a \.tlog's 64-bit stamps"), TlogWriter(sent) as w:
        w.write(heartbeat, 2**64)
