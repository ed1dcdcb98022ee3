"""`companion autopilot check [--configure]` against the simulated ArduPilot and PX4."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path

import pytest

from companion.commands.autopilot_cmd import check
from companion.config import AutopilotConfig
from companion.link.mavlink import Flavour
from companion.sim.vehicle import SimVehicle


def _settings(vehicle: SimVehicle, backend: str = "pymavlink") -> AutopilotConfig:
    # MAVSDK keeps its own link timeout (a shorter one is bad configuration there)
    if backend == "mavsdk":
        return AutopilotConfig(url=vehicle.url, backend="mavsdk")
    return AutopilotConfig(url=vehicle.url, heartbeat_timeout_s=1.5)


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_ardupilot_with_precland_off_is_reported_and_fixed_with_a_reboot(
    backend: str,
) -> None:
    async with SimVehicle(Flavour.ARDUPILOT, armed=False, reboot_s=0.2) as vehicle:
        settings = _settings(vehicle, backend)
        out = io.StringIO()
        status = await check(settings, out=out, timeout_s=3.0, latency_s=0.08)
        text = out.getvalue()
        assert status == 1
        assert "WRONG PLND_ENABLED = 0: precision landing is off" in text
        assert "WRONG PLND_TYPE = 0" in text
        assert "WRONG PLND_LAG = 0.02" in text and "set 0.080" in text
        assert "ok    PLND_EST_TYPE = 1" in text

        questions: list[str] = []

        def yes(question: str) -> bool:
            questions.append(question)
            return True

        out = io.StringIO()
        status = await check(settings, configure=True, confirm=yes, out=out, latency_s=0.08)
        assert status == 0, out.getvalue()
        assert vehicle.param("PLND_ENABLED") == 1 and vehicle.param("PLND_TYPE") == 1
        assert vehicle.param("PLND_LAG") == pytest.approx(0.08)
        assert any("reboot" in q for q in questions)
        assert "reboot requested" in out.getvalue()
        async with asyncio.timeout(3.0):
            while vehicle.boots < 1:  # noqa: ASYNC110 - the vehicle's own task reboots it
                await asyncio.sleep(0.02)
        # as ArduPilot: the precision-landing backend exists only after that reboot
        assert vehicle.precland_backend


async def test_no_reboot_while_armed() -> None:
    async with SimVehicle(Flavour.ARDUPILOT, armed=True) as vehicle:
        out = io.StringIO()
        status = await check(
            _settings(vehicle), configure=True, confirm=lambda q: True, out=out, timeout_s=3.0
        )
        assert status == 1
        assert "refusing to reboot the autopilot: it is armed; disarm" in out.getvalue()
        assert vehicle.boots == 0


async def test_ardupilot_all_good() -> None:
    params = {"PLND_ENABLED": 1, "PLND_TYPE": 1, "PLND_LAG": 0.05}
    async with SimVehicle(Flavour.ARDUPILOT, params=params) as vehicle:
        out = io.StringIO()
        assert await check(_settings(vehicle), out=out, latency_s=0.05, timeout_s=3.0) == 0


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_px4_params_read_with_integers_bytewise(backend: str) -> None:
    async with SimVehicle(Flavour.PX4, params={"PLD_BTOUT": 0.1}) as vehicle:
        out = io.StringIO()
        settings = _settings(vehicle, backend)
        status = await check(settings, out=out, timeout_s=3.0)
        text = out.getvalue()
        assert status == 1
        assert "autopilot: px4" in text
        assert "WRONG PLD_BTOUT = 0.1" in text
        assert "ok    PLD_MAX_SRCH = 3: 3 search attempts" in text  # an INT32, decoded right
        out = io.StringIO()
        status = await check(settings, configure=True, confirm=lambda q: True, out=out)
        assert status == 0, out.getvalue()
        assert vehicle.param("PLD_BTOUT") == pytest.approx(1.0)


async def test_px4_target_timeout_is_checked_against_the_measured_latency() -> None:
    # PX4 ages a target from its time_usec (the capture time), not from its arrival: 0.5 s
    # is ten intervals at 20 Hz, but with 0.35 s of pipeline latency one dropped frame
    # already loses the target.
    async with SimVehicle(Flavour.PX4, params={"PLD_BTOUT": 0.5}) as vehicle:
        out = io.StringIO()
        status = await check(_settings(vehicle), out=out, timeout_s=3.0, latency_s=0.35)
        text = out.getvalue()
        assert status == 1, text
        assert "WRONG PLD_BTOUT = 0.5" in text and "capture time" in text
        out = io.StringIO()
        status = await check(
            _settings(vehicle), configure=True, confirm=lambda q: True, out=out, latency_s=0.35
        )
        assert status == 0, out.getvalue()
        assert vehicle.param("PLD_BTOUT") == pytest.approx(1.0)


async def test_no_autopilot() -> None:
    out = io.StringIO()
    settings = AutopilotConfig(url="udpin:127.0.0.1:0")
    assert await check(settings, out=out, timeout_s=0.3) == 2
    assert "no autopilot heard" in out.getvalue()


def test_a_port_another_program_holds_is_said_plainly(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    from companion.cli import main

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ground_station:
        ground_station.bind(("127.0.0.1", 0))
        port = ground_station.getsockname()[1]
        status = main(["autopilot", "check", "--set", f'autopilot.url="udpin:127.0.0.1:{port}"'])
    assert status == 2
    err = capsys.readouterr().err
    assert f"cannot open 'udpin:127.0.0.1:{port}'" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "setting",
    ["autopilot.target_system=3", 'autopilot.signing_key_file="link.key"'],
    ids=["target_system", "signing"],
)
def test_a_setting_the_mavsdk_backend_cannot_keep_is_said_plainly(
    setting: str,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from companion.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "link.key").write_text("a passphrase\n")

    args = ["autopilot", "check", "--set", "autopilot.backend=mavsdk", "--set", setting]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "pymavlink backend only" in err and "Traceback" not in err


async def test_a_lag_change_asks_for_a_reboot_and_vector_turners_are_reported() -> None:
    # PLND_LAG sizes ArduPilot's history buffer at boot: set alone it changes nothing until
    # a reboot. PLND_ORIENT / PLND_YAW_ALIGN / PLND_CAM_POS_* left from another sensor turn
    # or shift every target.
    params = {"PLND_ENABLED": 1, "PLND_TYPE": 1, "PLND_LAG": 0.02, "PLND_ORIENT": 4}
    params |= {"PLND_YAW_ALIGN": 9000, "PLND_CAM_POS_X": 0.1}
    async with SimVehicle(Flavour.ARDUPILOT, armed=False, reboot_s=0.2, params=params) as vehicle:
        out = io.StringIO()
        status = await check(_settings(vehicle), out=out, timeout_s=3.0, latency_s=0.08)
        text = out.getvalue()
        assert status == 1
        for name in ("PLND_ORIENT = 4", "PLND_YAW_ALIGN = 9000", "PLND_CAM_POS_X = 0.1"):
            assert f"WRONG {name}" in text
        assert "ok    PLND_CAM_POS_Y = 0" in text
        questions: list[str] = []

        def yes(question: str) -> bool:
            questions.append(question)
            return True

        out = io.StringIO()
        status = await check(
            _settings(vehicle), configure=True, confirm=yes, out=out, latency_s=0.08
        )
        assert status == 0, out.getvalue()
        assert vehicle.param("PLND_ORIENT") == 25 and vehicle.param("PLND_YAW_ALIGN") == 0
        assert any("reboot" in q and "PLND_LAG" in q for q in questions)
        async with asyncio.timeout(3.0):
            while vehicle.boots < 1:  # noqa: ASYNC110 - the vehicle's own task reboots it
                await asyncio.sleep(0.02)
        assert vehicle.precland_lag_s == pytest.approx(0.08)  # read at boot, as ArduPilot


async def test_the_question_is_waited_for_while_the_event_loop_runs(tmp_path: Path) -> None:
    # input() froze the event loop while the person thought: no heartbeat went out, the
    # link was lost after 3 s, and a Ctrl-C only reached the loop
    import os

    from companion.commands.autopilot_cmd import _LineReader

    read_fd, write_fd = os.pipe()
    try:
        reader = _LineReader(read_fd)
        ticks = 0

        async def ticking() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.01)
                ticks += 1

        ticker = asyncio.create_task(ticking())
        answer = asyncio.create_task(reader.readline())
        await asyncio.sleep(0.3)
        assert not answer.done() and ticks >= 10  # the loop ran on while it waited
        os.write(write_fd, b"yes\nno\n")  # two answers in one read: both kept
        assert await answer == "yes\n"
        assert await reader.readline() == "no\n"
        waiting = asyncio.create_task(reader.readline())
        await asyncio.sleep(0.05)
        with pytest.raises(RuntimeError, match="already being read"):
            await reader.readline()  # a second reader had replaced the first's callback
        waiting.cancel()  # a Ctrl-C (asyncio.run cancels the main task) ends the wait
        with pytest.raises(asyncio.CancelledError):
            await waiting
        os.close(write_fd)
        write_fd = -1
        assert await reader.readline() == ""  # the end of input: a no
        ticker.cancel()
    finally:
        os.close(read_fd)
        if write_fd >= 0:
            os.close(write_fd)
    # a regular file as stdin (epoll cannot watch it): read at once
    answers = tmp_path / "answers.txt"
    answers.write_text("y\n")
    with answers.open("rb") as fh:
        assert await _LineReader(fh.fileno()).readline() == "y\n"


async def test_configure_asks_on_stdin_and_keeps_the_link_while_it_waits() -> None:
    # the command as a person runs it: answers typed a while after each question; the link
    # stays up meanwhile (input() had frozen it) and the answers are taken
    import sys

    async with SimVehicle(Flavour.ARDUPILOT, armed=False, reboot_s=0.2) as vehicle:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "companion",
            "autopilot",
            "check",
            "--configure",
            "--latency-s",
            "0.08",
            "--set",
            f"autopilot.url='{vehicle.url}'",
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        assert proc.stdin is not None and proc.stdout is not None
        said = b""
        async with asyncio.timeout(60.0):
            while b"reboot requested" not in said:
                chunk = await proc.stdout.read(4096)
                if not chunk:
                    break
                said += chunk
                if said.rstrip().endswith(b"[y/N]"):
                    await asyncio.sleep(4.0 if b"PLND_ENABLED from" in said[-80:] else 0.1)
                    proc.stdin.write(b"y\n")
                    await proc.stdin.drain()
            proc.stdin.close()
            status = await proc.wait()
            err = (await proc.stderr.read()).decode() if proc.stderr is not None else ""
        assert status == 0, said.decode() + err
        assert "link lost" not in err  # 4 s of thought, a 3 s heartbeat timeout
        assert vehicle.param("PLND_ENABLED") == 1 and b"reboot requested" in said
