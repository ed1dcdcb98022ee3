"""The `Autopilot` interface over MAVSDK 4 (`mavsdk.asyncio`, the native libmavsdk binding).

MAVSDK 4.1 ships libmavsdk as a shared library driven through ctypes (no mavsdk_server
process): `mavsdk.asyncio.Mavsdk` discovers the autopilot, `TelemetryAsync` streams the
attitude quaternion and the NED position, `ParamAsync` reads and writes parameters, and
`MavlinkDirectAsync` sends LANDING_TARGET and COMMAND_LONG as JSON fields. MAVSDK itself
sends our HEARTBEAT and answers TIMESYNC.

What differs from the pymavlink backend, and why:

- LANDING_TARGET `time_usec` goes out in the autopilot's time, because MAVSDK answers
  PX4's TIMESYNC in the autopilot's time (the pymavlink link answers with the companion
  clock and stamps targets in it); PX4 reads `time_usec` in whatever clock those answers
  carry.
- Attitude samples carry the autopilot's `timestamp_us` (its `time_boot_ms` in microseconds,
  so it wraps after 49.7 days of uptime: unwrapped by `BootTime`); they are mapped onto the
  companion clock from one-way observations (remote stamp against arrival time), because MAVSDK does
  not expose its TIMESYNC offset. On loopback that is within a millisecond or two.
- MAVSDK's position telemetry drops LOCAL_POSITION_NED's `time_boot_ms`, so position
  samples are stamped when they arrive.
- Link loss comes from MAVSDK's own connection state (its heartbeat timeout, about 3 s).
- No signing, no tlog recording, no replay: those are the pymavlink backend's.

Every MAVSDK call that can block runs in an executor (MAVSDK's asyncio wrappers do that);
sends go through one bounded queue and one sender task, which counts what it drops.

Exceptions: those of `companion.link.autopilot` (`TargetNotSent`, `ParamError`,
`AutopilotError`), and `LinkClosed` (used outside its `async with`) and `LinkNotReady` (no
autopilot heard yet) of `companion.link.mavlink`; MAVSDK's own errors are translated at this
boundary.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Awaitable, Sequence
from typing import Any, ClassVar, Literal, TypeVar

from companion.clock import BootTime, Clock, MonotonicClock, TimeSync, TimeSyncUnavailable
from companion.config import AutopilotConfig, mavsdk_cannot_keep
from companion.link.autopilot import (
    RANGE_RATE_HZ,
    AutopilotBackend,
    AutopilotError,
    LandingTargetFields,
    ParamError,
    TargetObservation,
)
from companion.link.endpoint import mavsdk_problem
from companion.link.mavlink import (
    ConnectionUrlError,
    Flavour,
    LinkClosed,
    LinkNotReady,
    LinkState,
    dialect,
    endpoint_of,
)
from companion.link.worker import wait_out
from companion.messages import AttitudeSample, PositionSample

log = logging.getLogger(__name__)


def _command_long(command: int, *params: float) -> dict[str, Any]:
    """COMMAND_LONG's fields for the autopilot (system 1, component 1), params 1..7 (the
    rest 0), for mavlink_direct."""
    values = [*params, *[0.0] * (7 - len(params))]
    return {
        "target_system": 1,
        "target_component": 1,
        "command": command,
        "confirmation": 0,
        **{f"param{i}": float(v) for i, v in enumerate(values, start=1)},
    }


def mavsdk_url(url: str, baud: int = 921600) -> str:
    """Our connection string in MAVSDK's form (udpin://, udpout://, tcpout://, serial://)."""
    end = endpoint_of(url, baud)
    problem = mavsdk_problem(end)
    if problem is not None:
        raise ConnectionUrlError(url, problem)
    if end.kind == "serial":
        return f"serial://{end.device}:{end.baud}"
    scheme = "tcpout" if end.kind == "tcp" else end.kind
    return f"{scheme}://{end.host}:{end.port}"


_T = TypeVar("_T")
#: DISTANCE_SENSOR's fields that `range_sample` reads (a reading without one is passed over)
_DISTANCE_FIELDS = (
    "time_boot_ms",
    "orientation",
    "min_distance",
    "max_distance",
    "current_distance",
)


def _forget_in(in_flight: set[asyncio.Future[Any]]) -> Any:
    """A done callback that drops a finished call from `in_flight` and reads its outcome (a
    call whose caller had gone would otherwise be logged as "never retrieved")."""

    def forget(work: asyncio.Future[Any]) -> None:
        in_flight.discard(work)
        if not work.cancelled():
            work.exception()

    return forget


def _fields(message: Any, required: tuple[str, ...]) -> dict[str, Any] | None:
    """The fields of a `mavlink_direct` message (its JSON), or None where they are not a JSON
    object holding `required` (only the JSON is guarded: an attribute MAVSDK renamed is an
    error, not a message passed over)."""
    try:
        fields = json.loads(message.fields_json)
    except ValueError:
        return None
    if not isinstance(fields, dict) or any(key not in fields for key in required):
        return None
    return fields


class MavsdkAutopilot(AutopilotBackend):
    """`Autopilot` over MAVSDK. An async context manager owning its tasks."""

    _log: ClassVar[logging.Logger] = log

    def __init__(
        self,
        url: str,
        *,
        baud: int = 921600,
        system_id: int = 1,
        component_id: int = 191,
        flavour: Literal["auto", "ardupilot", "px4"] = "auto",
        attitude_rate_hz: float = 50.0,
        position_rate_hz: float = 30.0,
        landing_target_frame: Literal["body_frd", "local_frd"] = "body_frd",
        target_num: int = 0,
        buffer_capacity: int = 2048,
        max_gap_s: float = 0.1,
        clock: Clock | None = None,
        send_queue_size: int = 8,
    ) -> None:
        self.url = mavsdk_url(url, baud)
        super().__init__(
            flavour=flavour,
            attitude_rate_hz=attitude_rate_hz,
            position_rate_hz=position_rate_hz,
            landing_target_frame=landing_target_frame,
            target_num=target_num,
            buffer_capacity=buffer_capacity,
            max_gap_s=max_gap_s,
        )
        self.system_id = system_id
        self.component_id = component_id
        self.clock: Clock = clock or MonotonicClock()
        self.timesync = TimeSync()
        self.boot_time = BootTime()
        """The autopilot's boot time from the attitude's `timestamp_us`, unwrapped."""
        self.state = LinkState.UNOPENED
        self.sends_dropped = 0
        self._detected: Flavour | None = None
        self._system: Any = None
        self._mavsdk: Any = None
        self._direct: Any = None
        self._param: Any = None
        self._telemetry: Any = None
        self._ready = asyncio.Event()
        self._connected = asyncio.Event()
        self._outbox: asyncio.Queue[Any] = asyncio.Queue(send_queue_size)
        self._in_flight: set[asyncio.Future[Any]] = set()  # MAVSDK calls still in a thread

    @classmethod
    def from_config(
        cls, config: AutopilotConfig, *, buffer_capacity: int = 2048, max_gap_s: float = 0.1
    ) -> MavsdkAutopilot:
        """An autopilot for the `[autopilot]` settings (not yet entered)."""
        # a configuration validated for the pymavlink backend may reach this one
        if (problem := mavsdk_cannot_keep(config)) is not None:
            raise AutopilotError(f"autopilot.{problem}")
        return cls(
            config.url,
            baud=config.baud,
            system_id=config.system_id,
            component_id=config.component_id,
            flavour=config.flavour,
            attitude_rate_hz=config.attitude_rate_hz,
            position_rate_hz=config.position_rate_hz,
            landing_target_frame=config.landing_target_frame,
            target_num=config.target_num,
            buffer_capacity=buffer_capacity,
            max_gap_s=max_gap_s,
        )

    # ---- lifecycle

    async def __aenter__(self) -> MavsdkAutopilot:
        if self.state is not LinkState.UNOPENED or self._mavsdk is not None:
            what = "being opened" if self.state is LinkState.UNOPENED else self.state.value
            raise RuntimeError(f"a MavsdkAutopilot is entered once (it is {what})")
        from mavsdk.asyncio import Configuration, Mavsdk, MavsdkConnectionError

        config = Configuration.create_manual(self.system_id, self.component_id, True)
        mavsdk = self._mavsdk = Mavsdk(config)
        try:
            # In a worker thread, which a cancellation cannot stop: MAVSDK is destroyed
            # only once it has finished.
            adding = asyncio.ensure_future(mavsdk.add_any_connection(self.url))
            cancelled = await wait_out(adding)
            error = None if adding.cancelled() else adding.exception()
            if cancelled is not None:
                raise cancelled
            if isinstance(error, MavsdkConnectionError):
                raise AutopilotError(f"MAVSDK cannot open {self.url}: {error}") from error
            if error is not None:
                raise error
            self.state = LinkState.SEARCHING
            await self._open_tasks()
            self._start_task(self._run(), name="mavsdk-autopilot")
            self._start_task(self._sender(), name="mavsdk-sender")
        except BaseException:
            # not opened: MAVSDK's threads and sockets go; it may be entered again
            self.state = LinkState.UNOPENED
            self._mavsdk = None
            try:
                await self._close_tasks()
            finally:
                await self._wait_for_calls()  # the cancellation being raised is this one
                mavsdk.destroy()
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.state = LinkState.CLOSED
        # wake wait_ready(), which then raises LinkClosed
        self._ready.set()
        self._connected.set()
        cancelled = None
        try:
            await self._close_tasks()
        finally:
            cancelled = await self._wait_for_calls()
            if self._direct is not None:
                self._direct.destroy()
            if self._mavsdk is not None:
                self._mavsdk.destroy()
        if cancelled is not None:
            raise cancelled

    async def _native(self, call: Awaitable[_T]) -> _T:
        """Awaits one of MAVSDK's calls, which run in a worker thread that no cancellation
        stops: the caller is cancelled (or timed out) at once, while the call is kept in
        `_in_flight` until its thread returns (MAVSDK's own timeouts end it), so that MAVSDK
        is not destroyed under it (that hung the process for good)."""
        work = asyncio.ensure_future(call)
        self._in_flight.add(work)
        work.add_done_callback(_forget_in(self._in_flight))
        return await asyncio.shield(work)

    async def _wait_for_calls(self) -> asyncio.CancelledError | None:
        """Waits out every MAVSDK call still in its thread; returns a cancellation that came
        meanwhile, for the caller to raise once MAVSDK is destroyed."""
        if self._in_flight:
            log.info("waiting for %d MAVSDK call(s) to return", len(self._in_flight))
        cancelled = None
        while self._in_flight:  # those started meanwhile too
            cancelled = await wait_out(next(iter(self._in_flight))) or cancelled
        return cancelled

    def _check_open(self) -> None:
        if self.state in (LinkState.UNOPENED, LinkState.CLOSED):
            raise LinkClosed(f"the MAVSDK autopilot is {self.state.value}")

    def _require_open(self) -> None:
        self._check_open()
        if self._direct is None:
            raise LinkNotReady("no autopilot heard yet")

    def _detected_flavour(self) -> Flavour | None:
        return self._detected

    @property
    def link_state(self) -> LinkState:
        return self.state

    async def wait_ready(self, timeout_s: float | None = None) -> Flavour:
        """Waits for the autopilot and the stream requests (`LinkClosed` if it is not open,
        or closes meanwhile)."""
        self._check_open()
        async with asyncio.timeout(timeout_s):
            await self._ready.wait()
            await self._connected.wait()
        self._check_open()  # closed meanwhile
        flavour = self.flavour
        assert flavour is not None
        return flavour

    # ---- tasks

    async def _run(self) -> None:
        from mavsdk.asyncio import Autopilot as MavsdkAutopilotType
        from mavsdk.asyncio.plugins.mavlink_direct.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.param.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

        system = None
        while system is None:
            # not through _native: MAVSDK cancels this one itself (and frees its handle)
            system = await self._mavsdk.first_autopilot(timeout_s=1.0)
        self._system = system
        # answer PX4's TIMESYNC: it reads time_usec through it
        await self._native(system.enable_timesync())
        kind = await self._native(system.autopilot_type())
        self._detected = {
            MavsdkAutopilotType.ARDUPILOT: Flavour.ARDUPILOT,
            MavsdkAutopilotType.PX4: Flavour.PX4,
        }.get(kind, Flavour.OTHER)
        self._telemetry = TelemetryAsync(system)
        self._param = ParamAsync(system)
        self._direct = MavlinkDirectAsync(system)
        self._set_state(LinkState.CONNECTED)
        log.info("autopilot found over MAVSDK: %s", self._detected.value)
        self._start_task(self._attitude(), name="mavsdk-attitude")
        self._start_task(self._position(), name="mavsdk-position")
        self._start_task(self._statustext(), name="mavsdk-statustext")
        self._start_task(self._distance(), name="mavsdk-distance")
        # Watch the link before asking for the streams: a reboot while they are asked for
        # (seconds where the autopilot does not answer) must make us ask again.
        changes: asyncio.Queue[bool] = asyncio.Queue()

        async def watch() -> None:
            async for connected in system.is_connected_state():
                changes.put_nowait(bool(connected))

        self._start_task(watch(), name="mavsdk-link-state")
        await self._request_streams()
        self._ready.set()
        while True:
            # a reboot shorter than MAVSDK's link timeout loses no connection, but the
            # autopilot forgot the intervals: attitude stops, and is asked for again
            connected = await self._watching_streams(changes.get)
            if connected and self.state is not LinkState.CONNECTED:
                log.info("autopilot link back (MAVSDK)")
                self._set_state(LinkState.CONNECTED)
                await self._request_streams()
            elif not connected and self.state is LinkState.CONNECTED:
                log.warning("autopilot link lost (MAVSDK); targets stop until it returns")
                self._set_state(LinkState.LOST)

    def _set_state(self, state: LinkState) -> None:
        if self.state is LinkState.CLOSED:
            return
        self.state = state
        if state is LinkState.CONNECTED:
            self._connected.set()
        else:
            self._connected.clear()

    async def _request_streams(self) -> None:
        from mavsdk.plugins.telemetry import TelemetryError

        for name, call, rate in (
            (
                "ATTITUDE_QUATERNION",
                self._telemetry.set_rate_attitude_quaternion,
                self.attitude_rate_hz,
            ),
            (
                "LOCAL_POSITION_NED",
                self._telemetry.set_rate_position_velocity_ned,
                self.position_rate_hz,
            ),
        ):
            try:
                await self._native(call(rate))
            except TelemetryError as exc:
                self.health.stream_requests[name] = f"refused ({exc.result.name})"
                log.warning("the autopilot refused %s at %g Hz: %s", name, rate, exc)
            else:
                self.health.stream_requests[name] = f"{rate:g} Hz"
        # where the vehicle has a rangefinder. Not MAVSDK's set_rate_distance_sensor: asked
        # while the autopilot went away it never returned (its worker thread then held up the
        # event loop's shutdown for good), and a third waited-for request put off noticing
        # the link's return. The interval goes out through the sender; its answer is not read.
        interval = _command_long(
            dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
            float(dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR),
            1e6 / RANGE_RATE_HZ,
        )
        with contextlib.suppress(LinkClosed):  # closing meanwhile
            self.send_raw("COMMAND_LONG", interval)
            self.health.stream_requests["DISTANCE_SENSOR"] = f"asked at {RANGE_RATE_HZ:g} Hz"

    def _stamp(self, time_boot_ms: int) -> float:
        """Our time of the autopilot's `time_boot_ms` (a reboot seen from it resets the
        mapping; each message is a one-way sample of it, at its arrival)."""
        t_remote_s, rebooted = self.boot_time.observe(time_boot_ms)
        if rebooted:
            self.timesync.reset()
        self.timesync.add_one_way(t_remote_s, self.clock.now_s())
        return self.timesync.to_local(t_remote_s)

    async def _attitude(self) -> None:
        async for q in self._telemetry.subscribe_attitude_quaternion():
            sample = AttitudeSample(
                self._stamp(q.timestamp_us // 1000),
                (float(q.w), float(q.x), float(q.y), float(q.z)),
            )
            self._add_attitude(sample)  # a refused one is counted

    async def _position(self) -> None:
        async for pv in self._telemetry.subscribe_position_velocity_ned():
            p, v = pv.position, pv.velocity
            sample = PositionSample(
                self.clock.now_s(),
                (float(p.north_m), float(p.east_m), float(p.down_m)),
                (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s)),
            )
            self._add_position(sample)

    async def _distance(self) -> None:
        # the raw message, for its time_boot_ms (MAVSDK's distance_sensor telemetry has none)
        async for message in self._direct.subscribe_message("DISTANCE_SENSOR"):
            if message.component_id != dialect.MAV_COMP_ID_AUTOPILOT1:
                # another component's (its own boot clock), as the pymavlink link drops them
                log.debug("DISTANCE_SENSOR of component %d dropped", message.component_id)
                continue
            fields = _fields(message, _DISTANCE_FIELDS)
            if fields is None:
                self._reject("DISTANCE_SENSOR", "fields that cannot be read")
                continue
            try:
                self._add_range(self._stamp(int(fields["time_boot_ms"])), fields)
            except (ValueError, TypeError, KeyError) as exc:  # a field of the wrong kind
                self._reject("DISTANCE_SENSOR", exc)
            except TimeSyncUnavailable as exc:
                self._reject("DISTANCE_SENSOR", exc, expected=True)

    async def _statustext(self) -> None:
        async for message in self._direct.subscribe_message("STATUSTEXT"):
            fields = _fields(message, ("text",))
            if fields is None:
                self._reject("STATUSTEXT", "fields that cannot be read")
                continue
            self._add_statustext(str(fields["text"]))

    async def _sender(self) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError

        while True:
            message = await self._outbox.get()
            try:
                await self._native(self._direct.send_message(message))
            except MavlinkDirectError as exc:
                self.health.targets_not_sent["mavsdk"] = (
                    self.health.targets_not_sent.get("mavsdk", 0) + 1
                )
                log.warning("MAVSDK could not send %s: %s", message.message_name, exc)

    # ---- landing targets

    def _message(self, name: str, fields: dict[str, Any]) -> Any:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        return MavlinkMessage(name, self.system_id, self.component_id, 1, 1, json.dumps(fields))

    def _target_time_usec(self, obs: TargetObservation) -> int:
        # PX4 reads time_usec in the clock our TIMESYNC answers carry. MAVSDK answers in the
        # autopilot's own time (it shifts its clock onto the autopilot's: measured against
        # the simulated PX4, its tc1 is PX4's boot time to a few ms), so the capture time
        # goes out in autopilot time here (ArduPilot ignores it).
        try:
            return round(self.timesync.to_remote(obs.t_capture_s) * 1e6)
        except TimeSyncUnavailable as exc:
            if self.flavour is Flavour.PX4:
                # 0 is a capture time long past to PX4 once its time sync has converged
                # (before, it stamps arrival), and its target timeout counts from it: the
                # target went out and was as good as dropped there, without a word; the
                # next attitude sample, a few tens of milliseconds on, maps it again
                raise self._not_sent(
                    obs, "TimeSyncUnavailable", f"no capture time in PX4's clock yet: {exc}"
                ) from exc
            return 0  # ArduPilot ignores time_usec

    def _send_target(self, obs: TargetObservation, fields: LandingTargetFields) -> None:
        # Queued for the sender: the oldest queued one is dropped, and counted, if the
        # queue is full.
        values = {
            "time_usec": fields.time_usec,
            "target_num": fields.target_num,
            "frame": fields.frame,
            "angle_x": fields.angle_x,
            "angle_y": fields.angle_y,
            "distance": fields.distance,
            "size_x": 0.0,
            "size_y": 0.0,
            "x": fields.x,
            "y": fields.y,
            "z": fields.z,
            "q": [1.0, 0.0, 0.0, 0.0],
            "type": fields.type,
            "position_valid": fields.position_valid,
        }
        self.send_raw("LANDING_TARGET", values)

    def send_raw(self, name: str, fields: dict[str, Any]) -> None:
        """Queues any MAVLink message by name and fields (as MAVSDK's mavlink_direct);
        `LinkNotReady` before an autopilot is heard."""
        self._require_open()
        if self._outbox.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self._outbox.get_nowait()
            self.sends_dropped += 1
        self._outbox.put_nowait(self._message(name, fields))

    # ---- parameters

    async def read_params(
        self, names: Sequence[str], timeout_s: float = 1.0
    ) -> dict[str, float | None]:
        """Reads parameters (float, else integer); None where MAVSDK gets no answer."""
        from mavsdk.plugins.param import ParamError as MavsdkParamError

        self._require_open()
        out: dict[str, float | None] = {}
        for name in names:
            value: float | None = None
            for getter in (self._param.get_param_float, self._param.get_param_int):
                try:
                    async with asyncio.timeout(timeout_s * 3):
                        value = float(await self._native(getter(name)))
                    break
                except (MavsdkParamError, TimeoutError):
                    continue
            out[name] = value
        return out

    async def set_param(self, name: str, value: float, timeout_s: float = 1.0) -> float:
        """Sets one parameter (float, else integer) and reads it back."""
        from mavsdk.plugins.param import ParamError as MavsdkParamError

        self._require_open()
        last: Exception | None = None
        for setter, cast in (
            (self._param.set_param_float, float),
            (self._param.set_param_int, lambda v: round(v)),
        ):
            try:
                await self._native(setter(name, cast(value)))
            except MavsdkParamError as exc:
                last = exc
                continue
            got = (await self.read_params([name], timeout_s))[name]
            if got is None:
                raise ParamError(name, "set, but it does not read back")
            return got
        raise ParamError(name, f"MAVSDK could not set it: {last}")

    async def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN through mavlink_direct (refused when armed)."""
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError

        self._require_open()
        armed = await self._native(self._telemetry.armed())
        if armed:
            raise AutopilotError("refusing to reboot the autopilot: it is armed")
        fields = _command_long(dialect.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0)
        try:
            ack = await self._native(
                self._direct.send_command(self._message("COMMAND_LONG", fields))
            )
        except MavlinkDirectError as exc:
            raise AutopilotError(f"reboot: no answer: {exc}") from exc
        result = json.loads(ack.fields_json or "{}").get("result")
        if result != dialect.MAV_RESULT_ACCEPTED:
            raise AutopilotError(f"reboot refused (MAV_RESULT {result})")
