"""`companion autopilot check [--configure]`: is the autopilot set up for precision landing?

Connects with the `[autopilot]` settings, waits for the autopilot's HEARTBEAT, asks for the
streams, measures the attitude rate and the time sync, reads the precision-landing
parameters (ArduPilot PLND_ENABLED, PLND_TYPE, PLND_LAG, PLND_EST_TYPE; PX4 PLD_*) and says
plainly what is wrong. With `--configure` it sets each wrong one after asking (`--yes`:
without asking), sizing ArduPilot's PLND_LAG and PX4's PLD_BTOUT (which PX4 counts from the
capture time) from `--latency-s` (the pipeline latency the service measures: capture to
LANDING_TARGET sent; unmeasured, PX4's is checked against the oldest fix the service sends),
and, as ArduPilot makes its precision-landing backend only at boot, offers a reboot
(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) after changing one it reads only at boot (PLND_ENABLED,
PLND_TYPE, PLND_LAG, PLND_ORIENT), only while the vehicle is disarmed. PX4 needs no reboot
(none of its PLD_* is reboot_required).

Exit status: 0 all good, 1 something wrong (or left wrong), 2 no autopilot answered (or the
link could not be opened, or was lost during the check).
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import os
import sys
from collections.abc import Awaitable, Callable
from typing import Any, TextIO

from companion.commands.argtypes import DefaultsHelpFormatter, finite, positive_float
from companion.config import AutopilotConfig

#: the largest `--latency-s`: far past any pipeline (the service sends no fix older than
#: 0.5 s), and a bound that keeps PLD_BTOUT's suggestion a number
MAX_LATENCY_S = 10.0


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds `autopilot` and its `check` subcommand."""
    parser = sub.add_parser("autopilot", help="work with the autopilot link")
    inner = parser.add_subparsers(dest="autopilot_command", required=True, metavar="SUBCOMMAND")
    check = inner.add_parser(
        "check",
        parents=[common],
        help="connect, check the precision-landing parameters, optionally fix them",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    check.add_argument(
        "--configure", action="store_true", help="set the wrong parameters (asks first)"
    )
    check.add_argument("--yes", action="store_true", help="with --configure: do not ask")
    check.add_argument(
        "--latency-s",
        type=finite(0.0, MAX_LATENCY_S, above=True),
        metavar="S",
        help="measured capture-to-send latency, for PLND_LAG (ArduPilot) / PLD_BTOUT (PX4)",
    )
    check.add_argument(
        "--timeout-s", type=positive_float, default=10.0, metavar="S", help="wait this long for it"
    )
    check.set_defaults(run=run_check)


async def _ask(question: str) -> bool:
    """Asks on the terminal; the answer is read without holding up the event loop, so that
    the link's heartbeats and watchdog go on while the person thinks, and a Ctrl-C stops the
    wait (`input()` froze the link, which was lost after 3 s, and took the Ctrl-C for the
    event loop's alone). The end of stdin is a no."""
    print(f"{question} [y/N] ", end="", flush=True)
    line = await _STDIN.readline()
    return line.strip().lower() in ("y", "yes")


class _LineReader:
    """Lines of a file descriptor, read as the event loop finds it readable (a terminal, a
    pipe), or at once where it cannot watch it (a regular file, which never blocks)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._buffer = b""
        self._reading = False

    async def readline(self) -> str:
        """The next line with its newline; what is left at the end of input; "" after it.
        One at a time (a second reader's add_reader would replace the first's, which then
        waited for ever): `RuntimeError` for a second while one waits."""
        if self._reading:
            raise RuntimeError("a line is already being read from this file descriptor")
        self._reading = True
        try:
            return await self._readline()
        finally:
            self._reading = False

    async def _readline(self) -> str:
        while b"\n" not in self._buffer:
            chunk = await self._read()
            if not chunk:
                line, self._buffer = self._buffer, b""
                return line.decode(errors="replace")
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line.decode(errors="replace") + "\n"

    async def _read(self) -> bytes:
        loop = asyncio.get_running_loop()
        ready: asyncio.Future[None] = loop.create_future()

        def readable() -> None:
            if not ready.done():
                ready.set_result(None)

        try:
            loop.add_reader(self.fd, readable)
        except (OSError, ValueError, NotImplementedError):
            return os.read(self.fd, 4096)  # a regular file (epoll refuses it): never blocks
        try:
            await ready
        finally:
            loop.remove_reader(self.fd)
        return os.read(self.fd, 4096)


_STDIN = _LineReader(0)


async def _answer(answer: bool | Awaitable[bool]) -> bool:
    return await answer if inspect.isawaitable(answer) else bool(answer)


#: no heartbeat for this long in the middle of the check (autopilots send one a second) is a
#: link that went away, whatever the link's own timeout says yet
_HEARTBEAT_GAP_S = 1.5


async def check(
    settings: AutopilotConfig,
    *,
    configure: bool = False,
    confirm: Callable[[str], bool | Awaitable[bool]] = _ask,
    latency_s: float | None = None,
    timeout_s: float = 10.0,
    out: TextIO | None = None,
) -> int:
    """Runs the check (and the configuration); returns the exit status. The report goes to
    `out` (None: standard output, as it is when called)."""
    from companion.link.autopilot import (
        ARDUPILOT_PRECLAND_PARAMS,
        PX4_PRECLAND_PARAMS,
        REBOOT_PARAMS,
        AutopilotError,
        MavlinkAutopilot,
        autopilot_from_config,
        check_precland_params,
    )
    from companion.link.mavlink import Flavour, LinkError, LinkState

    report = sys.stdout if out is None else out

    def say(text: str) -> None:
        print(text, file=report, flush=True)

    def lost() -> bool:
        # Unanswered on a link still up is a firmware without the parameter; the link is
        # declared lost only heartbeat_timeout_s after the last heartbeat, longer than a
        # parameter's tries take, so the heartbeat's age is read too (pymavlink).
        if ap.link_state is not LinkState.CONNECTED:
            return True
        if isinstance(ap, MavlinkAutopilot):
            heartbeat = ap.link.last_heartbeat
            age_s = None if heartbeat is None else ap.link.clock.now_s() - heartbeat.t_rx_s
            return age_s is None or age_s > _HEARTBEAT_GAP_S
        return False

    def say_lost(what: str) -> int:
        say(
            f"the autopilot link was lost during the check ({what}): check the connection and "
            "run the check again"
        )
        return 2

    ap = autopilot_from_config(settings)
    async with ap:
        try:
            flavour = await ap.wait_ready(timeout_s)
        except TimeoutError:
            if ap.flavour is not None:  # heard, but the stream requests went unanswered
                say(
                    f"autopilot heard on {settings.url} ({ap.flavour.value}), but it answered "
                    f"no stream request within {timeout_s:g} s"
                )
            else:
                say(f"no autopilot heard on {settings.url} within {timeout_s:g} s")
            return 2
        say(f"autopilot: {flavour.value} (over {settings.backend})")
        for name, state in ap.health.stream_requests.items():
            say(f"  stream {name}: {state}")
        n0 = ap.health.attitude_samples
        await asyncio.sleep(1.0)
        say(f"  attitude: {ap.health.attitude_samples - n0} samples in the last second")
        for kind, count in ap.health.samples_rejected.items():
            # an estimator not yet initialised sends zero quaternions, PX4 without a position
            # fix NaN positions: their samples were not used
            say(f"  {kind}: {count} samples not used (see the log for why)")
        if isinstance(ap, MavlinkAutopilot):
            vehicle = ap.link.vehicle
            assert vehicle is not None
            say(
                f"  system {vehicle.system_id} component {vehicle.component_id}, "
                f"{'armed' if ap.armed else 'disarmed'}"
            )
            ts = ap.link.timesync
            if ts.synced:
                say(
                    f"  time sync: {ts.round_trips} round trips, offset {ts.offset_s:.6f} s, "
                    f"spread {ts.residual_s * 1e3:.2f} ms"
                )
            else:
                say("  time sync: no TIMESYNC answers; stamping from arrival times")
        names = ARDUPILOT_PRECLAND_PARAMS if flavour is Flavour.ARDUPILOT else PX4_PRECLAND_PARAMS
        params = await ap.read_params(names)
        unanswered = sum(v is None for v in params.values())
        if unanswered and lost():
            # not "this firmware may lack it": the autopilot went away while it was asked
            return say_lost(f"{unanswered} of {len(names)} parameters unanswered")
        findings = check_precland_params(flavour, params, measured_latency_s=latency_s)
        for f in findings:
            value = "unanswered" if f.value is None else f"{f.value:g}"
            say(f"{'ok   ' if f.ok else 'WRONG'} {f.name} = {value}: {f.message}")
        wrong = [f for f in findings if not f.ok]
        if not configure:
            return 1 if wrong else 0
        changed: list[str] = []
        left_wrong = 0
        for f in wrong:
            if f.wanted is None:
                left_wrong += 1
                continue
            if not await _answer(confirm(f"set {f.name} from {f.value:g} to {f.wanted:g}?")):
                left_wrong += 1
                continue
            try:
                got = await ap.set_param(f.name, f.wanted)
            except (LinkError, ValueError) as exc:  # ValueError: a value PARAM_SET cannot carry
                if isinstance(exc, LinkError) and lost():
                    return say_lost(f"{f.name} not set: {exc}")
                say(f"could not set {f.name}: {exc}")
                left_wrong += 1
                continue
            say(f"set {f.name} = {got:g}")
            changed.append(f.name)
        boot_read = sorted(REBOOT_PARAMS & set(changed))
        if flavour is Flavour.ARDUPILOT and boot_read:
            boot_names = "/".join(boot_read)
            if not await _answer(confirm(f"reboot the autopilot now (needed for {boot_names})?")):
                say(f"reboot the autopilot for {boot_names} to take effect")
                return 1
            try:
                await ap.reboot()  # refuses while armed
            except (AutopilotError, LinkError) as exc:
                if lost():
                    return say_lost(f"not rebooted: {exc}")
                say(f"not rebooted: {exc}; disarm and reboot it for PLND_* changes to apply")
                return 1
            say("reboot requested")
        return 1 if left_wrong else 0


def run_check(args: argparse.Namespace) -> int:
    """`companion autopilot check`."""
    from companion.cli import config_from_args

    if args.yes and not args.configure:
        # it would be silently ignored: a check alone changes nothing
        print("companion autopilot check: --yes goes with --configure", file=sys.stderr)
        return 2
    config = config_from_args(args)

    from companion.link.autopilot import AutopilotError
    from companion.link.mavlink import ConnectionUrlError, TransportError

    async def confirm(question: str) -> bool:
        return True if args.yes else await _ask(question)

    try:
        return asyncio.run(
            check(
                config.autopilot,
                configure=args.configure,
                confirm=confirm,
                latency_s=args.latency_s,
                timeout_s=args.timeout_s,
            )
        )
    except (TransportError, ConnectionUrlError, AutopilotError) as exc:
        # a port another program holds (a ground station on 14550), a device not there, a
        # connection string that names no link (autopilot.url), or settings the chosen
        # backend cannot keep (check's own failures are reported inside)
        print(f"companion autopilot check: {exc}", file=sys.stderr)
        return 2
