"""`companion imu calibrate` and `companion imu stream` on the emulated chip (and a missing one)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from companion.cli import COMMANDS, main
from companion.commands import imu_cmd
from companion.estimation.ahrs import load_calibration

ANSWERS = "\n" * 8  # Enter for the gyroscope step, six faces, the magnetometer step


def _calibrate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, answers: str = ANSWERS
) -> tuple[int, Path]:
    out = tmp_path / "imu.json"
    monkeypatch.setattr("sys.stdin", io.StringIO(answers))
    status = main(
        ["imu", "calibrate", "--emulate", "--out", str(out), "--still-s", "2", "--position-s", "1"]
    )
    return status, out


def test_imu_is_a_registered_command() -> None:
    assert imu_cmd in COMMANDS


def test_calibrate_walks_through_every_step_and_writes_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out = _calibrate(tmp_path, monkeypatch)
    printed = capsys.readouterr().out
    assert status == 0
    for step in ("1/3 gyroscope", "position 1/6", "position 6/6", "3/3 magnetometer"):
        assert step in printed
    assert f"calibration written to {out}" in printed
    cal = load_calibration(out)
    # The emulated chip's accelerometer offsets (SensorErrors defaults) are found again.
    assert np.allclose(cal.accel_offset_board_m_s2, [0.25, -0.18, 0.35], atol=0.01)


def test_calibrate_stops_cleanly_when_stdin_ends(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out = _calibrate(tmp_path, monkeypatch, answers="\n" * 7)  # one short
    assert status == 1
    assert "stdin ended" in capsys.readouterr().err
    assert not out.exists()


def test_calibrate_refuses_an_unwritable_file_before_the_first_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for out in (tmp_path, tmp_path / "nowhere" / "imu.json"):
        args = ["imu", "calibrate", "--emulate", "--out", str(out)]
        assert main(args) == 2
        captured = capsys.readouterr()
        assert "cannot write the calibration" in captured.err
        assert "1/3 gyroscope" not in captured.out  # said before the walkthrough


def test_stream_json_prints_attitude_rates_flags_and_a_summary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, cal = _calibrate(tmp_path, monkeypatch)
    assert status == 0
    capsys.readouterr()
    status = main(
        [
            "imu",
            "stream",
            "--emulate",
            "--json",
            "--seconds",
            "30",
            "--print-hz",
            "2",
            "--calibration",
            str(cal),
        ]
    )
    assert status == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    records, summary = lines[:-1], lines[-1]["summary"]
    assert len(records) == 60
    first, last = records[0], records[-1]
    assert "initialising" in first["flags"] and not first["valid"]
    assert last["valid"]
    for key in ("roll_deg", "pitch_deg", "yaw_deg", "rates_body_dps", "q_body_to_ned"):
        assert key in last
    assert abs(summary["fused_samples"] - 3000) <= 1  # 30 s at 100 Hz
    assert summary["calibrated"] and summary["bus_errors"] == 0
    # the emulated chip on a simulated clock: every sample read once, none missed
    assert summary["skipped_samples"] == 0 and summary["duplicate_samples"] == 0
    assert summary["sample_rate_hz"] == 100.0
    roll, pitch, yaw = summary["max_error_rpy_deg"]
    assert roll < 1.0 and pitch < 1.0 and yaw < 3.0


def test_stream_text(capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["imu", "stream", "--emulate", "--seconds", "2", "--print-hz", "1"])
    captured = capsys.readouterr()
    assert status == 0
    assert "no calibration file" in captured.err
    lines = captured.out.splitlines()
    assert lines[0].startswith("t=") and "roll" in lines[0] and "initialising" in lines[0]
    assert lines[-1].startswith("summary: fused_samples 20")  # 2 s at 100 Hz


def test_stream_prints_as_many_lines_a_second_as_asked(capsys: pytest.CaptureFixture[str]) -> None:
    # each line's lateness was added to the next wait: 95 lines in 10 s at 10 Hz, 250 at 30
    for hz, lines in (("10", 30), ("30", 90)):
        args = ["imu", "stream", "--emulate", "--seconds", "3", "--print-hz", hz]
        assert main(args) == 0
        out = capsys.readouterr().out.splitlines()
        assert sum(line.startswith("t=") for line in out) == lines


def test_stream_with_a_bad_calibration_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    status = main(["imu", "stream", "--emulate", "--calibration", str(bad)])
    assert status == 2
    assert "bad.json" in capsys.readouterr().err


def test_stream_without_the_chip_says_why(capsys: pytest.CaptureFixture[str]) -> None:
    if Path("/dev/i2c-99").exists():
        pytest.skip("this machine has an /dev/i2c-99")
    status = main(["imu", "stream", "--seconds", "1", "--set", "attitude.mpu9250.bus=99"])
    err = capsys.readouterr().err
    assert status == 1
    assert "/dev/i2c-99" in err and "dtparam=i2c_arm=on" in err


def test_stream_reports_a_wrong_chip(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = imu_cmd.emulated_rig

    def wrong_chip(config: imu_cmd.Mpu9250Config, seed: int = 0) -> imu_cmd.Rig:
        rig = real(config, seed)
        assert rig.emulated is not None
        rig.emulated.faults.who_am_i = 0x70
        return rig

    monkeypatch.setattr(imu_cmd, "emulated_rig", wrong_chip)
    status = main(["imu", "stream", "--emulate", "--seconds", "1"])
    assert status == 1
    assert "reads 0x70, expected 0x71 (MPU9250) or 0x73 (MPU9255)" in capsys.readouterr().err


def test_calibrate_without_the_magnetometer_skips_its_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "imu.json"
    monkeypatch.setattr("sys.stdin", io.StringIO("\n" * 7))
    status = main(
        [
            "imu",
            "calibrate",
            "--emulate",
            "--out",
            str(out),
            "--still-s",
            "1",
            "--position-s",
            "1",
            "--set",
            "attitude.mpu9250.use_magnetometer=false",
        ]
    )
    assert status == 0
    assert "3/3 magnetometer: skipped" in capsys.readouterr().out
    cal = load_calibration(out)
    assert np.array_equal(cal.mag_soft_iron_board, np.eye(3))
    assert np.array_equal(cal.mag_hard_iron_board_ut, np.zeros(3))


def test_stream_until_ctrl_c_ends_with_its_summary() -> None:
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "imu", "stream", "--emulate", "--seconds", "1e9"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # streaming: the handler is in place
        assert "roll" in first, first
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "summary: fused_samples" in out
    assert "Traceback" not in err


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_stream_runs_where_stderr_cannot_take_its_note() -> None:
    # the "no calibration file" note onto a full stderr ended the stream before its first line
    import subprocess
    import sys

    args = ["imu", "stream", "--emulate", "--seconds", "2", "--print-hz", "1"]
    with open("/dev/full", "w") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "companion", *args],
            stdout=subprocess.PIPE,
            stderr=full,
            text=True,
            timeout=120,
            check=False,
        )
    assert proc.returncode == 0
    assert sum(line.startswith("t=") for line in proc.stdout.splitlines()) == 2
