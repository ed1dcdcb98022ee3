"""A simulated autopilot that speaks real MAVLink 2 on loopback UDP, as ArduPilot or as PX4.

`SimVehicle` is an async context manager: it binds a UDP port on 127.0.0.1 (port 0: any free
one; `address` says which), sends to a given peer or else answers whoever last sent to it
(as ArduPilot and PX4 do on their UDP links), and runs one task that steps a multirotor model
and sends its streams at their intervals. It implements, the way the real firmware does:

- HEARTBEAT at 1 Hz (`autopilot` field ARDUPILOTMEGA or PX4, armed flag);
- ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, DISTANCE_SENSOR (when it has a
  rangefinder) at intervals set by MAV_CMD_SET_MESSAGE_INTERVAL (COMMAND_LONG, answered with
  COMMAND_ACK; `refuse_intervals` names message ids it refuses, for tests). Until asked,
  ArduPilot streams nothing (the recorded SITL's companion link, SR1_* at their defaults,
  carried only what SET_MESSAGE_INTERVAL asked for); PX4 (onboard mode) streams
  ATTITUDE_QUATERNION and LOCAL_POSITION_NED at 10 Hz;
- TIMESYNC: answers requests (tc1 = 0) with its boot clock in ns; as PX4, sends its own
  requests at 10 Hz and, from the answers that come back within 10 ms (PX4's
  MAX_RTT_SAMPLE; slower ones are dropped), the offset to the companion's clock; after
  `timesync_converge_after` of them (PX4: 500) it reads LANDING_TARGET `time_usec` as
  companion time through that offset (before: arrival time), and a target older than
  PLD_BTOUT by its stamp is stale;
- STATUSTEXT (`stats.statustexts` keeps all it said): ArduPilot sends it to its peer
  always; PX4 only while the peer's HEARTBEATs say MAV_TYPE_GCS (heard within 3 s), so a
  companion (ONBOARD_CONTROLLER or GENERIC) never sees PX4's texts: the recorded PX4's
  onboard link carried none, its ground-station link carried them all;
- the parameter protocol (PARAM_REQUEST_READ / _LIST / PARAM_SET -> PARAM_VALUE) for the
  precision-landing parameters, PX4's integers bytewise in the float field as PX4 sends them;
- MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (refused while armed): goes silent, comes back with a new
  boot clock, and, as ArduPilot, creates its precision-landing backend only at boot from
  PLND_ENABLED/PLND_TYPE;
- LANDING_TARGET by the real rules. ArduPilot (backend present): only MAV_FRAME_BODY_FRD or
  MAV_FRAME_LOCAL_FRD, else dropped with one STATUSTEXT "Plnd: Frame not supported";
  position_valid=1 takes x/y/z as a direction and `distance` as range; position_valid=0 the
  line of sight normalise(-tan(angle_y), tan(angle_x), 1); both rotated with the attitude
  PLND_LAG (as it was at boot) seconds before arrival. ArduPilot uses targets only once its
  estimator has initialised, as AC_PrecLand does: "PrecLand: Target Found" at the first,
  "PrecLand: Init Complete" 2 s later if none of the gaps between them exceeded 0.5 s
  (else "PrecLand: Init Failed" and it starts again), "PrecLand: Target Lost" 2 s after the
  last (the recorded flight: +0.005 s, +2.010 s, +2.009 s). PX4: position_valid=1 needs
  MAV_FRAME_LOCAL_NED (the absolute EKF position), else STATUSTEXT "Landing target:
  coordinate frame N unsupported" on every message; position_valid=0 is an IR-beacon
  report nothing uses.

The model: a point mass whose attitude follows the commanded acceleration with a lag, linear
drag against the air (mean wind plus Ornstein-Uhlenbeck gusts), optional sensor noise, and
an autopilot clock with its own offset and drift against the companion's. A script of
phases drives it: `Hover`, `Drift`, `Approach`, `Land` (which descends onto the latest
accepted landing target). Ground is z = 0 in local NED.

Deliberate simplifications (checked against the SITL logs in ../shared/data: see
runs/s30/simcheck-report.md). HEARTBEAT carries no flight mode (custom_mode 0, base_mode
CUSTOM_MODE_ENABLED plus the armed flag) and system_status ACTIVE. COMMAND_LONG other than
SET_MESSAGE_INTERVAL and PREFLIGHT_REBOOT_SHUTDOWN (REQUEST_MESSAGE, NAV_LAND_LOCAL,
DO_SET_MODE, ...) is UNSUPPORTED: the script alone decides when it lands. DISTANCE_SENSOR
is refused without `rangefinder` (by their source the real ones accept and send nothing).
PX4 streams less, and slower, than its onboard mode (ATTITUDE 100 Hz, ATTITUDE_QUATERNION
50 Hz, LOCAL_POSITION_NED 30 Hz, DISTANCE_SENSOR 10 Hz and some 25 more). ArduPilot sends
no TIMESYNC requests of its own (the real one: one every 10 s) and LOCAL_POSITION_NED from
boot (the real one: once its EKF has an origin). PARAM_VALUE's param_count and param_index
are those of its short table (ArduPilot's: 65535 on named reads and echoes). The boot clock
starts at `clock_offset_s` (after a reboot: at the time since the reset) and runs at a
constant rate (`clock_drift_ppm`; the SITLs ran 1,100 to 1,500 ppm (ArduPilot) and 67,000
ppm, varying by 3 % (PX4), slow of the wall clock). A reboot is silent for `reboot_s` (0.5
s; the real SITL: 2.9 s after its ack, a 3.3 s gap between heartbeats). ArduPilot's target
filter (PLND_EST_TYPE) is not modelled: the newest target is used as it came, up to 1 s old.

Exceptions: none of its own; bad input is counted (`stats`), as the real firmware would.
"""

from __future__ import annotations

import asyncio
import math
import struct
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.clock import Clock, MonotonicClock
from companion.link.mavlink import Flavour, MavlinkCodec, Message, dialect

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

GRAVITY_M_S2 = 9.80665

# ArduPilot AC_PrecLand: the estimator needs this long of targets to initialise, none of
# them further apart than the next; a target this old is lost.
PLND_INIT_S = 2.0
PLND_INIT_MAX_GAP_S = 0.5
PLND_TIMEOUT_S = 2.0
# PX4 Timesync: only round trips quicker than this count (MAX_RTT_SAMPLE).
PX4_TIMESYNC_MAX_RTT_S = 0.010
# PX4 sends STATUSTEXT on a link that heard a ground station's HEARTBEAT this recently.
PX4_GCS_HEARTBEAT_S = 3.0

# ---------------------------------------------------------------------- script


@dataclass(frozen=True, slots=True)
class Hover:
    """Hold a position (default: where the phase starts) for `duration_s`."""

    duration_s: float
    p_ned_m: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class Drift:
    """Level attitude, height held, no horizontal control: the wind pushes it."""

    duration_s: float


@dataclass(frozen=True, slots=True)
class Approach:
    """Fly to `p_ned_m` at up to `speed_m_s`; ends within 0.05 m (or after `timeout_s`)."""

    p_ned_m: Vec3
    speed_m_s: float = 1.0
    timeout_s: float = 60.0


@dataclass(frozen=True, slots=True)
class Land:
    """Descend at `descent_m_s` onto the latest accepted landing target (else straight
    down). Until it has a first target it would use (ArduPilot: once its estimator has
    initialised, 2 s after the first) it holds its height for up to `wait_for_target_s` (as
    PX4's precision landing searches before it gives up; ArduPilot's LAND would descend)."""

    descent_m_s: float = 0.5
    wait_for_target_s: float = 0.0


Phase = Hover | Drift | Approach | Land


@dataclass(frozen=True, slots=True)
class ModelSettings:
    """The multirotor model and its sensors."""

    p0_ned_m: Vec3 = (0.0, 0.0, -5.0)
    yaw_deg: float = 0.0
    drag_per_s: float = 0.35
    tilt_tau_s: float = 0.08
    max_tilt_deg: float = 35.0
    kp_per_s2: float = 4.0
    kd_per_s: float = 4.0
    max_accel_m_s2: float = 5.0
    wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    gust_sigma_m_s: float = 0.0
    gust_tau_s: float = 2.0
    attitude_noise_rad: float = 0.0
    position_noise_m: float = 0.0
    seed: int = 0
    settle_s: float = 0.0
    """Steps the model holding `p0_ned_m` for this long before it starts (a vehicle already
    in steady hover, tilted into the wind)."""


@dataclass(frozen=True, slots=True)
class TruthState:
    """The model's true state at local time `t_s`."""

    t_s: float
    p_ned_m: FloatArray
    v_ned_m_s: FloatArray
    body_to_ned: Rotation


class MultirotorModel:
    """A pure model, stepped by the caller with `step(dt_s, ...)`; never reads a clock."""

    def __init__(self, settings: ModelSettings) -> None:
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self.p = np.asarray(settings.p0_ned_m, dtype=np.float64)
        self.v = np.zeros(3)
        self.yaw_rad = math.radians(settings.yaw_deg)
        self.body_to_ned = Rotation.from_euler("z", self.yaw_rad)
        self.rates_rad_s = np.zeros(3)
        self.gust = np.zeros(3)
        self.landed = False
        p_hold = self.p.copy()
        for _ in range(int(settings.settle_s / 0.005)):
            self.step(0.005, p_hold, np.zeros(3), True)

    def wind(self) -> FloatArray:
        return np.asarray(self.settings.wind_ned_m_s, dtype=np.float64) + self.gust

    def step(self, dt_s: float, p_sp: FloatArray, v_ff: FloatArray, hold_horizontal: bool) -> None:
        """Advances by `dt_s` toward setpoint `p_sp` with velocity feed-forward `v_ff`."""
        s = self.settings
        if dt_s <= 0:
            return
        if self.landed:
            self.v[:] = 0.0
            self.rates_rad_s[:] = 0.0
            return
        if s.gust_sigma_m_s > 0:
            a = math.exp(-dt_s / s.gust_tau_s)
            self.gust = self.gust * a + self.rng.normal(0.0, s.gust_sigma_m_s, 3) * math.sqrt(
                1 - a * a
            )
        a_cmd = s.kp_per_s2 * (p_sp - self.p) + s.kd_per_s * (v_ff - self.v)
        if not hold_horizontal:
            a_cmd[:2] = 0.0
        horiz = float(np.linalg.norm(a_cmd[:2]))
        if horiz > s.max_accel_m_s2:
            a_cmd[:2] *= s.max_accel_m_s2 / horiz
        a_cmd[2] = float(np.clip(a_cmd[2], -s.max_accel_m_s2, s.max_accel_m_s2))
        g = np.array([0.0, 0.0, GRAVITY_M_S2])
        mean_wind = np.asarray(s.wind_ned_m_s, dtype=np.float64)
        # Thrust needed: the commanded acceleration, against gravity and the drag it expects.
        f = a_cmd - g + s.drag_per_s * (self.v - mean_wind)
        if not hold_horizontal:
            f[:2] = 0.0
        f_norm = float(np.linalg.norm(f))
        z_b = -f / f_norm
        max_tilt = math.radians(s.max_tilt_deg)
        tilt = math.acos(float(np.clip(z_b[2], -1.0, 1.0)))
        if tilt > max_tilt:
            h = z_b[:2] / max(float(np.linalg.norm(z_b[:2])), 1e-12)
            z_b = np.array(
                [h[0] * math.sin(max_tilt), h[1] * math.sin(max_tilt), math.cos(max_tilt)]
            )
        x_c = np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b)
        x_b = np.cross(y_b, z_b)
        desired = Rotation.from_matrix(np.column_stack([x_b, y_b, z_b]))
        err = (self.body_to_ned.inv() * desired).as_rotvec()
        turn = err * min(1.0, dt_s / s.tilt_tau_s)
        self.rates_rad_s = turn / dt_s
        self.body_to_ned = self.body_to_ned * Rotation.from_rotvec(turn)
        thrust = self.body_to_ned.apply([0.0, 0.0, -f_norm])
        acc = thrust + g - s.drag_per_s * (self.v - self.wind())
        self.v = self.v + acc * dt_s
        self.p = self.p + self.v * dt_s
        if self.p[2] >= 0.0:
            self.p[2] = 0.0
            if self.v[2] > 0:
                self.v[:] = 0.0
                self.landed = True
                self.body_to_ned = Rotation.from_euler("z", self.yaw_rad)

    def reported_attitude(self) -> Rotation:
        sigma = self.settings.attitude_noise_rad
        if sigma <= 0:
            return self.body_to_ned
        return self.body_to_ned * Rotation.from_rotvec(self.rng.normal(0.0, sigma, 3))

    def reported_position(self) -> FloatArray:
        sigma = self.settings.position_noise_m
        if sigma <= 0:
            return self.p.copy()
        return self.p + self.rng.normal(0.0, sigma, 3)


# ---------------------------------------------------------------------- vehicle


@dataclass(frozen=True, slots=True)
class TargetReport:
    """A LANDING_TARGET the vehicle accepted, as it understood it."""

    t_rx_s: float
    frame: int
    position_valid: int
    target_ned_m: FloatArray | None
    """The target's absolute local NED position as the autopilot reads the message."""
    target_from_angles_ned_m: FloatArray | None
    """ArduPilot: what angle_x/angle_y and distance alone would put it (position_valid=0)."""
    msg: Message
    age_s: float = 0.0
    """PX4: how old the target is by its `time_usec`, once PX4's time sync has converged
    (before that PX4 stamps it on arrival: 0)."""
    stale: bool = False
    """PX4: older than PLD_BTOUT (or from the future) by its stamp; not used."""


@dataclass(slots=True)
class VehicleStats:
    received: Counter[str] = field(default_factory=Counter)
    bad_input: int = 0
    landing_targets_rejected: int = 0
    landing_targets_ignored: int = 0
    irlock_reports: int = 0
    timesync_requests_sent: int = 0
    timesync_answers: int = 0
    timesync_slow_answers: int = 0
    """PX4: answers to its TIMESYNC requests that took 10 ms or more (not used)."""
    statustexts: list[str] = field(default_factory=list)
    """Every STATUSTEXT it said, whether or not its peer was sent it."""


ARDUPILOT_PARAMS: dict[str, tuple[float, int]] = {
    "PLND_ENABLED": (0.0, dialect.MAV_PARAM_TYPE_INT8),
    "PLND_TYPE": (0.0, dialect.MAV_PARAM_TYPE_INT8),
    "PLND_LAG": (0.02, dialect.MAV_PARAM_TYPE_REAL32),
    "PLND_EST_TYPE": (1.0, dialect.MAV_PARAM_TYPE_INT8),
    "PLND_ORIENT": (25.0, dialect.MAV_PARAM_TYPE_INT8),
    "PLND_YAW_ALIGN": (0.0, dialect.MAV_PARAM_TYPE_INT16),
    "PLND_CAM_POS_X": (0.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLND_CAM_POS_Y": (0.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLND_CAM_POS_Z": (0.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLND_STRICT": (1.0, dialect.MAV_PARAM_TYPE_INT8),
    "PLND_OPTIONS": (0.0, dialect.MAV_PARAM_TYPE_INT16),
}

PX4_PARAMS: dict[str, tuple[float, int]] = {
    "PLD_BTOUT": (5.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLD_HACC_RAD": (0.2, dialect.MAV_PARAM_TYPE_REAL32),
    "PLD_FAPPR_ALT": (0.1, dialect.MAV_PARAM_TYPE_REAL32),
    "PLD_SRCH_ALT": (10.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLD_SRCH_TOUT": (10.0, dialect.MAV_PARAM_TYPE_REAL32),
    "PLD_MAX_SRCH": (3.0, dialect.MAV_PARAM_TYPE_INT32),
}

_INT_TYPES = {
    dialect.MAV_PARAM_TYPE_INT8,
    dialect.MAV_PARAM_TYPE_UINT8,
    dialect.MAV_PARAM_TYPE_INT16,
    dialect.MAV_PARAM_TYPE_UINT16,
    dialect.MAV_PARAM_TYPE_INT32,
    dialect.MAV_PARAM_TYPE_UINT32,
}


def px4_int_to_float_bits(value: int) -> float:
    """PX4 puts an integer parameter's bytes in PARAM_VALUE's float field."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def px4_float_bits_to_int(value: float) -> int:
    """The inverse of `px4_int_to_float_bits`."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


class _VehicleProtocol(asyncio.DatagramProtocol):
    def __init__(self, vehicle: SimVehicle) -> None:
        self.vehicle = vehicle

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.vehicle._on_datagram(bytes(data), (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        self.vehicle.send_errors += 1


class SimVehicle:
    """A simulated ArduPilot or PX4 on loopback UDP. See the module docstring."""

    def __init__(
        self,
        flavour: Flavour = Flavour.ARDUPILOT,
        *,
        port: int = 0,
        peer: tuple[str, int] | None = None,
        system_id: int = 1,
        component_id: int = 1,
        script: Sequence[Phase] = (),
        model: ModelSettings | None = None,
        params: dict[str, float] | None = None,
        clock: Clock | None = None,
        clock_offset_s: float = 37.25,
        clock_drift_ppm: float = 0.0,
        armed: bool = True,
        rangefinder: bool = False,
        refuse_intervals: frozenset[int] = frozenset(),
        signing_key: bytes | None = None,
        reboot_s: float = 0.5,
        ignore_commands: int = 0,
        timesync_converge_after: int = 500,
    ) -> None:
        if flavour not in (Flavour.ARDUPILOT, Flavour.PX4):
            raise ValueError(f"flavour must be ARDUPILOT or PX4, got {flavour}")
        self.flavour = flavour
        self.port = port
        self.peer = peer
        self.system_id = system_id
        self.component_id = component_id
        self.script: deque[Phase] = deque(script)
        self.model_settings = model or ModelSettings()
        self.model = MultirotorModel(self.model_settings)
        self.clock: Clock = clock or MonotonicClock()
        self.clock_offset_s = clock_offset_s
        self.clock_drift = clock_drift_ppm * 1e-6
        self.armed = armed
        self.rangefinder = rangefinder
        self.refuse_intervals = refuse_intervals
        self.reboot_s = reboot_s
        self.ignore_commands = ignore_commands
        """COMMAND_LONGs to leave unanswered first (a lossy link), for tests of retries."""
        self.timesync_converge_after = timesync_converge_after
        self.timesync_sequence = 0
        self._px4_offsets_us: deque[float] = deque(maxlen=50)
        self._signing_key = signing_key
        self.codec = self._new_codec()
        table = ARDUPILOT_PARAMS if flavour is Flavour.ARDUPILOT else PX4_PARAMS
        self.params: dict[str, tuple[float, int]] = dict(table)
        for name, value in (params or {}).items():
            self.params[name] = (float(value), self.params.get(name, (0.0, 9))[1])
        self.stats = VehicleStats()
        self.targets: list[TargetReport] = []
        self.send_errors = 0
        self.silent = False
        self._transport: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task[None] | None = None
        self._last_sender: tuple[str, int] | None = None
        self._history: deque[TruthState] = deque(maxlen=400)
        self.stamped_s: dict[int, deque[float]] = {}
        """For each stream message id, the local-clock times at which its last 400 messages
        that went out were stamped: what a companion's time mapping must recover from the
        message's time_boot_ms."""
        self._boot()

    # ---- lifecycle

    def _new_codec(self) -> MavlinkCodec:
        return MavlinkCodec(
            self.system_id,
            self.component_id,
            signing_key=self._signing_key,
            accept_unsigned=True,
        )

    def _boot(self) -> None:
        now = self.clock.now_s()
        started = getattr(self, "_reboot_started_s", None)
        if started is not None:
            # rebooted: its time since boot counts from the reset, not from where it was
            self.clock_offset_s = (now - started) * (1.0 + self.clock_drift)
        self._boot_local_s = now
        self._t_last_step = now
        ardupilot = self.flavour is Flavour.ARDUPILOT
        attq_id = dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
        pos_id = dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        # ArduPilot's companion link streams nothing until asked (SRn_* at 0)
        self.intervals_s: dict[int, float] = {} if ardupilot else {attq_id: 0.1, pos_id: 0.1}
        self._next_due: dict[int, float] = {}
        self._next_heartbeat_s = now
        self._next_timesync_s = now
        # ArduPilot makes its precision-landing backend at boot only.
        self.precland_backend = ardupilot and (
            self.param("PLND_ENABLED") == 1 and self.param("PLND_TYPE") == 1
        )
        # and sizes the lag's history buffer then: a PLND_LAG set later waits for a reboot
        self.precland_lag_s = self.param("PLND_LAG") if ardupilot else 0.0
        self._wrong_frame_msg_sent = False
        self._plnd_init_start_s: float | None = None
        self._plnd_last_update_s: float | None = None
        self.precland_acquired = False
        """ArduPilot: its estimator has initialised ("PrecLand: Init Complete") and has a
        target no older than 2 s: only then does it use targets."""
        self._gcs_heartbeat_s: float | None = None
        self._land_target_seen = False
        self.timesync_sequence = 0
        if hasattr(self, "_px4_offsets_us"):
            self._px4_offsets_us.clear()
        self._rebooting_until: float | None = None
        self.boots = getattr(self, "boots", -1) + 1
        self._phase_start_s = now
        self._now_s = now
        self._phase: Phase | None = None
        self._hold_p = self.model.p.copy()

    @property
    def address(self) -> tuple[str, int]:
        """Where the vehicle listens: ('127.0.0.1', port)."""
        if self._transport is None:
            raise RuntimeError("vehicle not started")
        name = self._transport.get_extra_info("sockname")
        return (str(name[0]), int(name[1]))

    @property
    def url(self) -> str:
        """The connection string a companion uses to reach this vehicle (udpout)."""
        host, port = self.address
        return f"udpout:{host}:{port}"

    async def start(self) -> None:
        """Binds (again, on the same port after a `stop`) and starts the vehicle's task."""
        if self._transport is not None:
            raise RuntimeError("vehicle already running")
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _VehicleProtocol(self), local_addr=("127.0.0.1", self.port)
        )
        self._transport = transport
        self.port = self.address[1]
        self._task = asyncio.create_task(self._run(), name="sim-vehicle")

    def reboot(self) -> None:
        """Reboots now, as MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN does when disarmed: silent for
        `reboot_s`, then booted afresh (the default stream intervals: what it was asked for
        is forgotten)."""
        now = self.clock.now_s()
        self._rebooting_until = now + self.reboot_s
        self._reboot_started_s = now

    async def stop(self) -> None:
        """Closes the socket and stops the task (the vehicle has gone away)."""
        task, self._task = self._task, None
        try:
            if task is not None:
                task.cancel()
                # waited for, not awaited: awaiting it raised its error before the socket
                # was closed, and swallowing CancelledError swallowed our caller's too
                await asyncio.wait((task,))
                error = None if task.cancelled() else task.exception()
                if error is not None:
                    raise error
        finally:
            if self._transport is not None:
                self._transport.close()
                self._transport = None

    async def __aenter__(self) -> SimVehicle:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop()

    # ---- time

    def autopilot_time_s(self, t_local_s: float) -> float:
        """The autopilot's boot clock at companion time `t_local_s` (offset and drift)."""
        return self.clock_offset_s + (t_local_s - self._boot_local_s) * (1.0 + self.clock_drift)

    def local_time_s(self, t_autopilot_s: float) -> float:
        """The inverse of `autopilot_time_s`."""
        return (t_autopilot_s - self.clock_offset_s) / (1.0 + self.clock_drift) + self._boot_local_s

    def _boot_ms(self, now_s: float) -> int:
        return int(self.autopilot_time_s(now_s) * 1000.0) & 0xFFFFFFFF

    # ---- params

    def param(self, name: str) -> float:
        return self.params[name][0]

    def _param_value_msg(self, name: str) -> Message:
        value, ptype = self.params[name]
        names = list(self.params)
        wire = value
        if self.flavour is Flavour.PX4 and ptype in _INT_TYPES:
            wire = px4_int_to_float_bits(int(value))
        return dialect.MAVLink_param_value_message(
            name.encode(), wire, ptype, len(names), names.index(name)
        )

    # ---- sending

    def send(self, msg: Message) -> bool:
        """Sends `msg` to the peer; False where nothing went out (stopped, silent, rebooting,
        or no peer heard from yet)."""
        if self._transport is None or self.silent or self._rebooting_until is not None:
            return False
        target = self.peer or self._last_sender
        if target is None:
            return False
        self._transport.sendto(self.codec.encode(msg), target)
        return True

    def send_raw(self, data: bytes) -> None:
        """Sends bytes as they are (tests: garbage, floods)."""
        target = self.peer or self._last_sender
        if self._transport is not None and target is not None:
            self._transport.sendto(data, target)

    def statustext(self, text: str, severity: int = dialect.MAV_SEVERITY_INFO) -> None:
        """Says `text`: recorded in `stats.statustexts`, and sent to the peer unless PX4's
        rule keeps it back (PX4 sends STATUSTEXT only where a ground station beats)."""
        self.stats.statustexts.append(text)
        if self.flavour is Flavour.PX4 and not self._gcs_heard(self.clock.now_s()):
            return
        self.send(dialect.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _gcs_heard(self, now: float) -> bool:
        last = self._gcs_heartbeat_s
        return last is not None and now - last <= PX4_GCS_HEARTBEAT_S

    # ---- the loop

    async def _run(self) -> None:
        while True:
            now = self.clock.now_s()
            if self._rebooting_until is not None:
                if now >= self._rebooting_until:
                    self._boot()
                    continue
                await asyncio.sleep(0.02)
                continue
            self._step_model(now)
            self._precland_tick(now)
            if now >= self._next_heartbeat_s:
                self._send_heartbeat()
                self._next_heartbeat_s = now + 1.0
            if self.flavour is Flavour.PX4 and now >= self._next_timesync_s:
                self.send(
                    dialect.MAVLink_timesync_message(0, int(self.autopilot_time_s(now) * 1e9))
                )
                self.stats.timesync_requests_sent += 1
                self._next_timesync_s = now + 0.1
            wake = min(self._next_heartbeat_s, now + 0.02)
            if self.flavour is Flavour.PX4:
                wake = min(wake, self._next_timesync_s)
            for msg_id, interval in self.intervals_s.items():
                due = self._next_due.get(msg_id, now)
                if now >= due:
                    self._send_stream(msg_id, now)
                    due = due + interval if now - due < interval else now + interval
                    self._next_due[msg_id] = due
                wake = min(wake, due)
            await asyncio.sleep(max(0.0, wake - self.clock.now_s()))

    def _send_heartbeat(self) -> None:
        base_mode = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base_mode |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = (
            dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
            if self.flavour is Flavour.ARDUPILOT
            else dialect.MAV_AUTOPILOT_PX4
        )
        self.send(
            dialect.MAVLink_heartbeat_message(
                dialect.MAV_TYPE_QUADROTOR, autopilot, base_mode, 0, dialect.MAV_STATE_ACTIVE, 3
            )
        )

    def _send_stream(self, msg_id: int, now: float) -> None:
        t_ms = self._boot_ms(now)
        m = self.model
        msg: Message | None = None
        if msg_id == dialect.MAVLINK_MSG_ID_ATTITUDE:
            yaw, pitch, roll = m.reported_attitude().as_euler("ZYX")
            r = m.rates_rad_s
            msg = dialect.MAVLink_attitude_message(t_ms, roll, pitch, yaw, r[0], r[1], r[2])
        elif msg_id == dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = m.reported_attitude().as_quat(canonical=True, scalar_first=True)
            r = m.rates_rad_s
            msg = dialect.MAVLink_attitude_quaternion_message(
                t_ms, q[0], q[1], q[2], q[3], r[0], r[1], r[2], [0.0, 0.0, 0.0, 0.0]
            )
        elif msg_id == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = m.reported_position()
            v = m.v
            msg = dialect.MAVLink_local_position_ned_message(t_ms, *p, *v)
        elif msg_id == dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR and self.rangefinder:
            tilt = m.body_to_ned.apply([0.0, 0.0, 1.0])[2]
            rng_cm = int(max(0.0, -m.p[2]) / max(tilt, 0.1) * 100)
            msg = dialect.MAVLink_distance_sensor_message(
                t_ms,
                20,
                4000,
                rng_cm,
                dialect.MAV_DISTANCE_SENSOR_LASER,
                0,
                dialect.MAV_SENSOR_ROTATION_PITCH_270,
                0,
            )
        if msg is not None and self.send(msg):
            self.stamped_s.setdefault(msg_id, deque(maxlen=400)).append(now)

    def _step_model(self, now: float) -> None:
        dt = now - self._t_last_step
        self._t_last_step = now
        while dt > 0:
            h = min(dt, 0.005)
            self._advance_script(now - dt + h)
            p_sp, v_ff, hold = self._setpoint()
            self.model.step(h, p_sp, v_ff, hold)
            dt -= h
        self._history.append(
            TruthState(now, self.model.p.copy(), self.model.v.copy(), self.model.body_to_ned)
        )

    def _advance_script(self, now: float) -> None:
        self._now_s = now
        if self._phase is None and self.script:
            self._phase = self.script.popleft()
            self._phase_start_s = now
            self._land_target_seen = False
            self._hold_p = self.model.p.copy()
        phase = self._phase
        if phase is None:
            return
        elapsed = now - self._phase_start_s
        done = False
        if isinstance(phase, Hover | Drift):
            done = elapsed >= phase.duration_s
        elif isinstance(phase, Approach):
            near = np.linalg.norm(np.asarray(phase.p_ned_m) - self.model.p) < 0.05
            done = bool(near) or elapsed >= phase.timeout_s
        elif isinstance(phase, Land) and self.model.landed:
            self.armed = False
            done = True
        if done:
            self._hold_p = self.model.p.copy()
            self._phase = None

    def _setpoint(self) -> tuple[FloatArray, FloatArray, bool]:
        phase = self._phase
        zero = np.zeros(3)
        if isinstance(phase, Hover):
            p = np.asarray(phase.p_ned_m if phase.p_ned_m is not None else self._hold_p, float)
            return p, zero, True
        if isinstance(phase, Drift):
            return self._hold_p.copy(), zero, False
        if isinstance(phase, Approach):
            goal = np.asarray(phase.p_ned_m, dtype=np.float64)
            d = goal - self.model.p
            dist = float(np.linalg.norm(d))
            v = d / dist * min(phase.speed_m_s, dist) if dist > 1e-9 else zero
            return self.model.p + v * 0.5, v, True
        if isinstance(phase, Land):
            p = self._hold_p.copy()
            target = self.latest_target(max_age_s=1.0)
            descent = phase.descent_m_s
            if target is not None:
                self._land_target_seen = True
                p[:2] = target[:2]
                self._hold_p[:2] = target[:2]
                # Get over the target, then descend (PX4: within PLD_HACC_RAD).
                radius = self.param("PLD_HACC_RAD") if self.flavour is Flavour.PX4 else 0.05
                if np.linalg.norm(target[:2] - self.model.p[:2]) > radius:
                    descent = 0.0
            elif (
                not self._land_target_seen
                and self._now_s - self._phase_start_s < phase.wait_for_target_s
            ):
                descent = 0.0  # no target it would use yet (ArduPilot: still initialising)
            if descent == 0.0:
                return p, zero, True
            p[2] = self.model.p[2] + descent * 0.5
            return p, np.array([0.0, 0.0, descent]), True
        return self._hold_p.copy(), zero, True

    def latest_target(self, max_age_s: float) -> FloatArray | None:
        """The newest accepted target position (NED), if no older than `max_age_s` (and, as
        ArduPilot, only once its estimator has initialised)."""
        if self.flavour is Flavour.ARDUPILOT:
            self._precland_tick(self.clock.now_s())
            if not self.precland_acquired:
                return None
        for report in reversed(self.targets):
            if report.target_ned_m is None or report.stale:
                continue
            if self.clock.now_s() - report.t_rx_s <= max_age_s:
                return report.target_ned_m
            return None
        return None

    def truth_at(self, t_s: float) -> TruthState:
        """The true state at (the step nearest before) local time `t_s`."""
        best = self._history[0] if self._history else None
        for state in self._history:
            if state.t_s <= t_s:
                best = state
            else:
                break
        if best is None:
            return TruthState(t_s, self.model.p.copy(), self.model.v.copy(), self.model.body_to_ned)
        return best

    # ---- receiving

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.silent or self._rebooting_until is not None:
            return
        if addr != self._last_sender and self.peer is None:
            self._next_heartbeat_s = self.clock.now_s()  # greet a new peer at once
        self._last_sender = addr
        before = sum(self.codec.stats.bad_data.values()) + self.codec.stats.unknown_ids
        messages = self.codec.decode(data)
        self.codec.reset()
        self.stats.bad_input += (
            sum(self.codec.stats.bad_data.values()) + self.codec.stats.unknown_ids - before
        )
        now = self.clock.now_s()
        for msg in messages:
            self.stats.received[msg.get_type()] += 1
            handler = getattr(self, f"_on_{msg.get_type().lower()}", None)
            if handler is not None:
                handler(msg, now)

    def _for_us(self, msg: Message) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.system_id)

    def _on_heartbeat(self, msg: Message, now: float) -> None:
        if msg.type == dialect.MAV_TYPE_GCS:
            self._gcs_heartbeat_s = now

    def _on_timesync(self, msg: Message, now: float) -> None:
        if msg.tc1 == 0:
            tc1 = int(self.autopilot_time_s(now) * 1e9)
            self.send(dialect.MAVLink_timesync_message(tc1, msg.ts1))
            return
        self.stats.timesync_answers += 1
        if self.flavour is not Flavour.PX4:
            return
        # An answer to our own request, as PX4's Timesync::update reads it: the offset that
        # turns the companion's clock into ours, offset = (ts1 + now) / 2 - tc1, from round
        # trips under MAX_RTT_SAMPLE only.
        now_us = self.autopilot_time_s(now) * 1e6
        rtt_us = now_us - msg.ts1 / 1000.0
        if not 0.0 <= rtt_us < PX4_TIMESYNC_MAX_RTT_S * 1e6:
            self.stats.timesync_slow_answers += 1
            return
        offset_us = (msg.ts1 / 1000.0 + now_us) / 2.0 - msg.tc1 / 1000.0
        self._px4_offsets_us.append(offset_us)
        self.timesync_sequence += 1

    @property
    def timesync_converged(self) -> bool:
        """PX4: its time sync has converged (`timesync_converge_after` round trips)."""
        return self.timesync_sequence >= self.timesync_converge_after

    def _px4_stamp_us(self, time_usec: int, now: float) -> float:
        """PX4's Timesync::sync_stamp: the companion-clock `time_usec` in PX4 time once
        converged, else the arrival time."""
        if self.timesync_converged and self._px4_offsets_us:
            return time_usec + float(np.median(self._px4_offsets_us))
        return self.autopilot_time_s(now) * 1e6

    def _on_command_long(self, msg: Message, now: float) -> None:
        if not self._for_us(msg):
            return
        if self.ignore_commands > 0:
            self.ignore_commands -= 1
            return
        cmd = int(msg.command)
        result = dialect.MAV_RESULT_UNSUPPORTED
        if cmd == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(msg.param1)
            interval_us = float(msg.param2)
            known = msg_id in dialect.mavlink_map
            sensor_missing = (
                msg_id == dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR and not self.rangefinder
            )
            if msg_id in self.refuse_intervals or not known or sensor_missing:
                result = dialect.MAV_RESULT_DENIED
            else:
                if interval_us < 0:
                    self.intervals_s.pop(msg_id, None)
                elif interval_us > 0:
                    self.intervals_s[msg_id] = interval_us * 1e-6
                result = dialect.MAV_RESULT_ACCEPTED
        elif cmd == dialect.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(msg.param1) != 1:
                result = dialect.MAV_RESULT_UNSUPPORTED
            elif self.armed:
                result = dialect.MAV_RESULT_DENIED
            else:
                result = dialect.MAV_RESULT_ACCEPTED
                self._ack(msg, cmd, result)
                self.reboot()
                return
        self._ack(msg, cmd, result)

    def _ack(self, msg: Message, cmd: int, result: int) -> None:
        self.send(
            dialect.MAVLink_command_ack_message(
                cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_param_request_read(self, msg: Message, now: float) -> None:
        if not self._for_us(msg):
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.send(self._param_value_msg(names[msg.param_index]))
            return
        if name in self.params:
            self.send(self._param_value_msg(name))

    def _on_param_request_list(self, msg: Message, now: float) -> None:
        if self._for_us(msg):
            for name in self.params:
                self.send(self._param_value_msg(name))

    def _on_param_set(self, msg: Message, now: float) -> None:
        if not self._for_us(msg):
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        if name not in self.params:
            return
        _, ptype = self.params[name]
        value = float(msg.param_value)
        if self.flavour is Flavour.PX4 and ptype in _INT_TYPES:
            value = float(px4_float_bits_to_int(value))
        elif ptype in _INT_TYPES:
            value = float(round(value))
        self.params[name] = (value, ptype)
        self.send(self._param_value_msg(name))

    def _on_landing_target(self, msg: Message, now: float) -> None:
        if self.flavour is Flavour.ARDUPILOT:
            self._ardupilot_landing_target(msg, now)
        else:
            self._px4_landing_target(msg, now)

    def _ardupilot_landing_target(self, msg: Message, now: float) -> None:
        if not self.precland_backend:
            self.stats.landing_targets_ignored += 1
            return
        frame = int(msg.frame)
        if frame not in (dialect.MAV_FRAME_BODY_FRD, dialect.MAV_FRAME_LOCAL_FRD):
            self.stats.landing_targets_rejected += 1
            if not self._wrong_frame_msg_sent:
                self._wrong_frame_msg_sent = True
                self.statustext("Plnd: Frame not supported")
            return
        distance = float(msg.distance)
        los_angles = np.array([-math.tan(msg.angle_y), math.tan(msg.angle_x), 1.0])
        los_angles /= np.linalg.norm(los_angles)
        if int(msg.position_valid) == 1:
            if distance <= 0:
                self.stats.landing_targets_rejected += 1
                return
            # A direction and a range: (x, y, z) / distance is taken as the unit line of
            # sight, so a `distance` other than |(x, y, z)| scales the target wrongly.
            direction = np.array([msg.x, msg.y, msg.z], dtype=np.float64) / distance
            norm = float(np.linalg.norm(direction))
            if norm <= 0:
                self.stats.landing_targets_rejected += 1
                return
            vec = direction / norm * distance
        else:
            if distance <= 0:
                self.stats.landing_targets_rejected += 1
                return
            vec = los_angles * distance
        state = self.truth_at(now - self.precland_lag_s)
        yaw = float(state.body_to_ned.as_euler("ZYX")[0])
        rot = (
            state.body_to_ned
            if frame == dialect.MAV_FRAME_BODY_FRD
            else Rotation.from_euler("z", yaw)
        )
        target = state.p_ned_m + rot.apply(vec)
        from_angles = state.p_ned_m + rot.apply(los_angles * distance)
        self.targets.append(
            TargetReport(now, frame, int(msg.position_valid), target, from_angles, msg)
        )
        if len(self.targets) > 10_000:
            del self.targets[:5000]
        self._precland_tick(now)  # a gap that just ended may already have failed the init
        if self._plnd_init_start_s is None and not self.precland_acquired:
            self._plnd_init_start_s = now
            self.statustext("PrecLand: Target Found")
        self._plnd_last_update_s = now

    def _precland_tick(self, now: float) -> None:
        """ArduPilot's AC_PrecLand target_acquired / check_ekf_init_timeout, at time `now`."""
        last = self._plnd_last_update_s
        if self.flavour is not Flavour.ARDUPILOT or last is None:
            return
        if self.precland_acquired:
            if now - last > PLND_TIMEOUT_S:
                self.precland_acquired = False
                self._plnd_init_start_s = None
                self.statustext("PrecLand: Target Lost", dialect.MAV_SEVERITY_CRITICAL)
            return
        start = self._plnd_init_start_s
        if start is None:
            return
        if now - last > PLND_INIT_MAX_GAP_S:
            self._plnd_init_start_s = None
            self.statustext("PrecLand: Init Failed", dialect.MAV_SEVERITY_CRITICAL)
        elif now - start > PLND_INIT_S:
            self.precland_acquired = True
            self.statustext("PrecLand: Init Complete")

    def _px4_landing_target(self, msg: Message, now: float) -> None:
        frame = int(msg.frame)
        if int(msg.position_valid) != 1:
            self.stats.irlock_reports += 1
            return
        if frame != dialect.MAV_FRAME_LOCAL_NED:
            self.stats.landing_targets_rejected += 1
            self.statustext(f"Landing target: coordinate frame {frame} unsupported")
            return
        target = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        age_s = (self.autopilot_time_s(now) * 1e6 - self._px4_stamp_us(msg.time_usec, now)) * 1e-6
        stale = not -1.0 < age_s <= self.param("PLD_BTOUT")
        self.targets.append(TargetReport(now, frame, 1, target, None, msg, age_s, stale))
        if len(self.targets) > 10_000:
            del self.targets[:5000]


def describe(vehicle: SimVehicle) -> dict[str, Any]:
    """A JSON-ready summary of the vehicle's state (for demos and debugging)."""
    m = vehicle.model
    return {
        "flavour": vehicle.flavour.value,
        "p_ned_m": [round(float(v), 4) for v in m.p],
        "landed": m.landed,
        "armed": vehicle.armed,
        "targets_accepted": len(vehicle.targets),
        "targets_rejected": vehicle.stats.landing_targets_rejected,
        "statustexts": list(vehicle.stats.statustexts),
    }
