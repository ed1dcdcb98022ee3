"""The commands as a user meets them: bad input is one line naming what is wrong, with the
documented exit status, and nothing is silently ignored (a review of cli, localize, imu,
autopilot check)."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli import main
from companion.commands.autopilot_cmd import check
from companion.config import AutopilotConfig
from companion.link.mavlink import Flavour
from companion.sim.vehicle import SimVehicle

GOOD = {"bbox": [280, 200, 340, 260], "roll_deg": 0}


def _localize(
    tmp_path: Path, records: list[dict[str, object]], capsys: pytest.CaptureFixture[str]
) -> tuple[int, list[dict[str, object]]]:
    path = tmp_path / "boxes.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    status = main(["localize", "--input", str(path)])
    return status, [json.loads(line) for line in capsys.readouterr().out.splitlines()]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--box", "nan", "150", "390", "290"], "argument --box: must be a finite number, got"),
        (
            ["--box", "250", "150", "390", "290", "--quaternion", "nan", "0", "0", "0"],
            "argument --quaternion",
        ),
        (
            ["--box", "250", "150", "390", "290", "--euler-deg", "0", "0", "inf"],
            "argument --euler-deg",
        ),
        (
            ["--box", "250", "150", "390", "290", "--quaternion", "0", "0", "0", "0"],
            "is no rotation",
        ),
    ],
)
def test_localize_refuses_bad_numbers_by_the_flags_name(
    args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # they were JSON lines of RecordError or InvalidInputError, status 1
    with pytest.raises(SystemExit) if "argument" in says else contextlib.nullcontext():
        assert main(["localize", *args]) == 2
    captured = capsys.readouterr()
    assert says in captured.err and captured.out == ""


def test_output_into_a_closed_pipe_stops_quietly(tmp_path: Path) -> None:
    # `companion localize --input big.jsonl | head -1`: no BrokenPipeError traceback
    path = tmp_path / "many.jsonl"
    path.write_text((json.dumps(GOOD) + "\n") * 5000)
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "localize", "--input", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    assert json.loads(proc.stdout.readline())["ok"] is True
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=60) == 141, err  # 128 + SIGPIPE, as a shell reports it
    assert "Traceback" not in err and "BrokenPipe" not in err


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
@pytest.mark.parametrize(
    "command", [["config", "check"], ["localize", "--box", "280", "200", "340", "260"]]
)
def test_output_onto_a_full_disk_is_one_line(command: list[str]) -> None:
    # `companion config check > /dev/full` (a full SD card): an OSError traceback, status 1
    with open("/dev/full", "wb") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "companion", *command],
            stdout=full,
            stderr=subprocess.PIPE,
            timeout=120,
            check=False,
        )
    err = proc.stderr.decode()
    assert proc.returncode == 1, err
    assert err == "companion: cannot write the output: No space left on device\n"


def test_a_ctrl_c_while_the_commands_are_imported_ends_quietly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # a Ctrl-C in the first second (the imports of cli.py) gave a 30-line traceback
    import types

    from companion import console

    class Interrupted(types.ModuleType):
        def __getattr__(self, name: str) -> object:
            raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "companion.cli", Interrupted("companion.cli"))
    with pytest.raises(SystemExit) as stop:
        console.run()
    assert stop.value.code == 130


@pytest.mark.parametrize(
    ("record", "reason"),
    [
        # a misspelt key left the roll (the yaw, the method) at its default, and said nothing
        ({"bbox": [280, 200, 340, 260], "rol_deg": 5, "pitch_deg": 0}, "unknown key(s) 'rol_deg'"),
        ({**GOOD, "methd": "paper"}, "unknown key(s) 'methd'"),
        # both attitudes: the Euler angles were silently ignored
        (
            {**GOOD, "q_body_to_ned": [1, 0, 0, 0], "yaw_deg": 90},
            "q_body_to_ned or roll_deg/pitch_deg/yaw_deg, not both",
        ),
        # JSON true is not the number 1
        ({"bbox": [280, 200, 340, 260], "roll_deg": True}, "not true/false"),
        ({"bbox": [True, 200, 340, 260], "roll_deg": 0}, "bbox must be numbers, not true/false"),
        ({"bbox": [280, 200, 340, 260], "q_body_to_ned": [True, 0, 0, 0]}, "not true/false"),
        # nor is the string "90" the number 90 (it was read as one)
        ({"bbox": [280, 200, 340, 260], "yaw_deg": "90"}, "not true/false or strings"),
        ({"bbox": ["280", 200, 340, 260], "roll_deg": 0}, "bbox must be numbers"),
        ({"bbox": [280, 200, 340, 260], "q_body_to_ned": ["1", 0, 0, 0]}, "or strings"),
    ],
)
def test_localize_refuses_what_it_would_have_ignored(
    tmp_path: Path, record: dict[str, object], reason: str, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out = _localize(tmp_path, [{"id": "r", **record}, {"id": "good", **GOOD}], capsys)
    assert status == 1
    assert out[0]["id"] == "r" and out[0]["ok"] is False and out[0]["error"] == "RecordError"
    assert reason in str(out[0]["reason"])
    assert out[1]["id"] == "good" and out[1]["ok"] is True


def test_localize_still_takes_every_documented_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records: list[dict[str, object]] = [
        {"id": 1, "bbox": [280, 200, 340, 260], "q_body_to_ned": [1, 0, 0, 0]},
        {"id": 2, "bbox": [280, 200, 340, 260], "roll_deg": 1, "pitch_deg": -2, "yaw_deg": 90},
        {"id": 3, "bbox": [280, 200, 340, 260], "yaw_deg": 30, "method": "paper"},
    ]
    status, out = _localize(tmp_path, records, capsys)
    assert status == 0 and [o["id"] for o in out] == [1, 2, 3]


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_autopilot_check_bad_connection_string_is_one_line(
    backend: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # was a ConnectionUrlError traceback with exit status 1 ("something wrong")
    args = ["autopilot", "check", "--timeout-s", "1", "--set", "autopilot.url=garbage"]
    assert main([*args, "--set", f"autopilot.backend={backend}"]) == 2
    err = capsys.readouterr().err
    assert "url: bad connection string 'garbage'" in err  # refused with the settings
    assert "Traceback" not in err


def test_autopilot_check_yes_without_configure_is_refused(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # `--yes` alone changed nothing and said nothing
    assert main(["autopilot", "check", "--yes"]) == 2
    assert "--yes goes with --configure" in capsys.readouterr().err


@pytest.mark.parametrize(
    "option",
    [
        ["--latency-s", "nan"],  # was "PLND_LAG ... matches the measured latency"
        ["--latency-s", "-1"],  # the same
        ["--latency-s", "0"],
        ["--latency-s", "inf"],  # PX4: an OverflowError traceback
        ["--latency-s", "1e308"],  # the same
        ["--timeout-s", "nan"],  # "no autopilot heard ... within nan s"
        ["--timeout-s", "-5"],
        ["--timeout-s", "0"],
    ],
)
def test_autopilot_check_bad_numbers_are_refused_by_name(
    option: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["autopilot", "check", *option])
    assert info.value.code == 2
    assert f"argument {option[0]}" in capsys.readouterr().err


class _SilencesVehicle(io.StringIO):
    """The check's output; once it has written `after` (the attitude it measured), the
    vehicle goes quiet (a cable pulled, a radio out of range)."""

    def __init__(self, vehicle: SimVehicle, after: str = "attitude:") -> None:
        super().__init__()
        self.vehicle = vehicle
        self.after = after

    def write(self, text: str) -> int:
        if self.after in text:
            self.vehicle.silent = True
        return super().write(text)


async def test_autopilot_check_says_the_link_was_lost_not_the_firmware() -> None:
    # every parameter was "not answered: this firmware may lack it", exit status 1
    async with SimVehicle(Flavour.ARDUPILOT, armed=False) as vehicle:
        out = _SilencesVehicle(vehicle)
        settings = AutopilotConfig(url=vehicle.url, heartbeat_timeout_s=1.5)
        status = await asyncio.wait_for(check(settings, out=out, timeout_s=3.0), 30)
    text = out.getvalue()
    assert status == 2, text
    assert "link was lost during the check" in text
    assert "firmware may lack it" not in text


def test_imu_stream_shorter_than_its_settling_reports_no_error_figure(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # max_error_rpy_deg was [0.0, 0.0, 0.0], a perfect score, with nothing compared
    assert main(["imu", "stream", "--emulate", "--json", "--seconds", "1", "--settle-s", "15"]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])["summary"]
    assert summary["compared_samples"] == 0
    assert summary["max_error_rpy_deg"] is None


@pytest.mark.parametrize("after", ["attitude:", "WRONG PLND_TYPE"])
async def test_a_link_lost_under_its_timeout_is_told_from_the_firmware(after: str) -> None:
    # At the default heartbeat timeout (3 s, the length of a parameter's three tries) the
    # loss was mostly not declared yet: "this firmware may lack it" or "could not set", 1
    async with SimVehicle(Flavour.ARDUPILOT, armed=False) as vehicle:
        out = _SilencesVehicle(vehicle, after)
        settings = AutopilotConfig(url=vehicle.url)
        status = await asyncio.wait_for(
            check(settings, configure=True, confirm=lambda q: True, out=out, timeout_s=3.0), 30
        )
    text = out.getvalue()
    assert status == 2, text
    assert "link was lost during the check" in text
    assert "firmware may lack it" not in text and "could not set" not in text


async def test_an_autopilot_heard_that_answers_no_stream_request_is_said_so() -> None:
    # "no autopilot heard", of one that had been
    async with SimVehicle(Flavour.ARDUPILOT, ignore_commands=10**6) as vehicle:
        out = io.StringIO()
        status = await check(AutopilotConfig(url=vehicle.url), out=out, timeout_s=3.0)
    assert status == 2
    assert "(ardupilot), but it answered no stream request within 3 s" in out.getvalue()
