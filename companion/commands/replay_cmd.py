"""`companion replay TLOG`: feed a recorded MAVLink log through the autopilot link.

The log's frames go through the same `MavlinkConnection` and `MavlinkAutopilot` code as a
live link (discovery, time stamps, attitude and position buffers), at the recorded speed or
with `--fast` as fast as possible (every time stamp is then the recorded one). `--out FILE`
records what the application sent (heartbeats, TIMESYNC, stream requests) into another .tlog.
Prints a JSON summary.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from companion.clock import ManualClock, MonotonicClock
from companion.commands.argtypes import unwritable_file
from companion.config import AutopilotConfig


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds `replay`."""
    parser = sub.add_parser(
        "replay", parents=[common], help="replay a MAVLink .tlog through the autopilot link"
    )
    parser.add_argument("tlog", type=Path, help="the .tlog to replay")
    parser.add_argument(
        "--fast", action="store_true", help="as fast as possible (default: recorded speed)"
    )
    parser.add_argument("--out", type=Path, metavar="FILE", help="record what we send here")
    parser.set_defaults(run=run)


async def replay(
    path: Path, settings: AutopilotConfig, *, fast: bool, out: Path | None = None
) -> dict[str, Any]:
    """Replays `path`; returns a summary (messages, autopilot, samples, link counters)."""
    from companion.link.autopilot import MavlinkAutopilot
    from companion.link.mavlink import MavlinkConnection
    from companion.link.tlog import FAST_STEPPED_SILENCE_S, ReplayTransport, TlogWriter

    clock = ManualClock() if fast else MonotonicClock()
    writer = TlogWriter(out, clock=clock) if out is not None else None
    try:
        transport = ReplayTransport(
            path,
            fast=fast,
            clock=clock,
            sent=writer,
            # a silence stepped through long enough for the link to notice the loss
            stepped_silence_s=max(FAST_STEPPED_SILENCE_S, 2 * settings.heartbeat_timeout_s),
        )
        conn = MavlinkConnection(
            f"replay:{path}",
            transport=transport,
            clock=clock,
            system_id=settings.system_id,
            component_id=settings.component_id,
            target_system=settings.target_system,
            heartbeat_timeout_s=settings.heartbeat_timeout_s,
        )
        ap = MavlinkAutopilot(
            conn,
            flavour=settings.flavour,
            attitude_rate_hz=settings.attitude_rate_hz,
            position_rate_hz=settings.position_rate_hz,
            # a recording answers no request: asked, every stream would be reported refused
            ask_streams=False,
            buffer_capacity=1_000_000,
        )
        async with ap:
            await transport.finished.wait()
            if (error := transport.error) is not None:
                raise OSError(error.errno, f"cannot read the log: {error.strerror}", str(path))
            await asyncio.sleep(0.05)  # let the consumers drain
            flavour = ap.flavour
            return {
                "tlog": str(path),
                "frames": transport.delivered,
                # corrupt stretches of the log passed over (not frames: bytes between them)
                "skipped_bytes": transport.read_stats.skipped_bytes,
                "autopilot": None if flavour is None else flavour.value,
                "vehicle": None
                if conn.vehicle is None
                else [conn.vehicle.system_id, conn.vehicle.component_id],
                # all those taken: the buffers start again where the autopilot rebooted
                "attitude_samples": ap.health.attitude_samples,
                "attitude_rate_hz": _stream_rate_hz(list(ap.attitude.times_s())),
                "position_samples": ap.health.position_samples,
                # not finite, not a unit quaternion, unreadable fields, before time was mapped
                "samples_rejected": ap.health.samples_rejected,
                # a rangefinder looking down: its readings, those out of its range, the last
                "range_samples": ap.health.range_samples,
                "ranges_out_of_range": ap.health.ranges_out_of_range,
                "range_m": None if ap.range is None else ap.range.distance_m,
                "statustexts": ap.health.statustexts[-10:],
                "link": {
                    "messages": conn.stats.messages,
                    # decoded before an autopilot was heard (a ground station's), or never
                    "before_autopilot": conn.stats.before_autopilot,
                    "from_other_systems": conn.stats.from_other_systems,
                    "from_other_components": conn.stats.from_other_components,
                    "bad_data": conn.stats.bad_data,
                    "unknown_ids": conn.stats.unknown_ids,
                    # the codec raised, a decoded message or a listener failed (each logged)
                    "parser_errors": conn.stats.parser_errors,
                    "route_errors": conn.stats.route_errors,
                    "listener_errors": conn.stats.listener_errors,
                    "link_losses": conn.stats.link_losses,
                    "autopilot_reboots": conn.stats.autopilot_reboots,
                },
                "sent_frames": None if writer is None else writer.records,
            }
    finally:
        if writer is not None:
            writer.close()


def _stream_rate_hz(times_s: list[float]) -> float | None:
    """The rate of a stream from its samples' times: its intervals over the time they span,
    leaving out the gaps, intervals over 1.5 times the median (counted, a link lost for a
    minute read as a slower stream; the median alone is one of the two whole milliseconds a
    60 Hz stream's stamps alternate between, 58.8 Hz)."""
    steps = np.diff(np.asarray(times_s, dtype=np.float64))
    steps = steps[steps > 0]
    if not len(steps):
        return None
    kept = steps[steps <= 1.5 * np.median(steps)]
    return round(float(len(kept) / kept.sum()), 2)


def _argument_problem(tlog: Path, out: Path | None) -> str | None:
    """Why `tlog` cannot be replayed into `out`, or None."""
    if not tlog.exists():
        return f"no such file: {tlog}"
    if not tlog.is_file():
        return f"not a file: {tlog}"
    if out is not None:
        if out.resolve() == tlog.resolve() or (out.exists() and out.samefile(tlog)):
            return f"--out {out}: is the log being replayed (it would be overwritten)"
        problem = unwritable_file(out)
        if problem is not None:
            return f"--out {problem}"
    return None


def run(args: argparse.Namespace) -> int:
    """Prints the replay summary as JSON; exit status 1 if no autopilot was found, 2 if the
    log cannot be read or holds no MAVLink message."""
    from companion.cli import config_from_args

    config = config_from_args(args)
    problem = _argument_problem(args.tlog, args.out)
    if problem is not None:
        print(f"companion replay: {problem}", file=sys.stderr)
        return 2
    try:
        summary = asyncio.run(replay(args.tlog, config.autopilot, fast=args.fast, out=args.out))
    except OSError as exc:  # the log unreadable, or --out unwritable
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.out is not None:  # closed whole: what was sent until then
            print(
                f"companion replay: interrupted: {args.out} holds what was sent until then",
                file=sys.stderr,
            )
        raise
    link = summary["link"]
    decoded = sum(
        link[k]
        for k in (
            "messages",
            "before_autopilot",
            "from_other_systems",
            "from_other_components",
        )
    )  # not `unknown_ids`: a frame of an unknown id has no CRC to check (random bytes pass)
    if not decoded:
        # (README.md, an empty file, random bytes: before, status 1 and not a word; a log of
        # a ground station's frames alone decodes, and is a log without an autopilot)
        print(
            f"companion replay: {args.tlog}: no MAVLink message in it: not a .tlog (8-byte "
            "big-endian microseconds, then a raw frame, as MAVProxy writes)",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(summary, indent=2))
    return 0 if summary["autopilot"] is not None else 1
