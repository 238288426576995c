"""What the autopilot reports: `VehicleState`, and `Telemetry`, which turns received MAVLink
messages into it.

Only messages from the autopilot (target system and component) update the state; everything
else is counted, so a reviewer (and `truck-check`) can see what a link carries: malformed frames
(bad CRC, garbage, truncation), other systems on the bus, and heartbeats from another ground
station using our own system id, which would mask the companion's death from ArduPilot's GCS
failsafe.
"""

import contextlib
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

from lerobot_cil.truck.pwm import NUM_OVERRIDE_CHANNELS

# MAVLink enums used here (common.xml), spelled out so this module does not need pymavlink to load.
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_SYS_STATUS_SENSOR_RC_RECEIVER = 0x10000
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 0x2000
MAVLINK2_MAGIC = 0xFD
RSSI_UNKNOWN = 255  # RC_CHANNELS.rssi when the autopilot has no RSSI source (RSSI_TYPE 0)

# ArduPilot Rover custom modes (Rover/mode.h).
ROVER_MODES = {
    "MANUAL": 0,
    "ACRO": 1,
    "STEERING": 3,
    "HOLD": 4,
    "LOITER": 5,
    "FOLLOW": 6,
    "SIMPLE": 7,
    "AUTO": 10,
    "RTL": 11,
    "SMART_RTL": 12,
    "GUIDED": 15,
    "INITIALISING": 16,
}
ROVER_MODE_NAMES = {v: k for k, v in ROVER_MODES.items()}


def mode_switch_position(pwm: int) -> int | None:
    """ArduPilot's 6-position mode switch (RC_Channel::read_6pos_switch); None when invalid."""
    if pwm <= 800 or pwm >= 2200:  # RC_MIN_LIMIT_PWM, RC_MAX_LIMIT_PWM
        return None
    for position, upper in enumerate((1231, 1361, 1491, 1621, 1750)):
        if pwm < upper:
            return position
    return 5


@dataclass
class VehicleState:
    """What the link last heard from the autopilot; times are time.monotonic() seconds."""

    heartbeat_at: float | None = None
    valid_at: float | None = None  # any well-formed message from the autopilot
    vehicle_type: int | None = None
    autopilot: int | None = None
    custom_mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    mavlink2: bool | None = None  # the autopilot's frames are MAVLink 2
    rc_channels: list[int] = field(default_factory=lambda: [0] * NUM_OVERRIDE_CHANNELS)
    rc_chancount: int = 0
    rc_rssi: int = RSSI_UNKNOWN
    rc_at: float | None = None
    rc_receiver_present: bool = False  # SYS_STATUS: the autopilot has seen an RC receiver
    rc_receiver_healthy: bool = True  # ...and is not in radio failsafe
    sys_status_at: float | None = None
    servo_outputs: list[int] = field(default_factory=lambda: [0] * 16)
    servo_at: float | None = None
    groundspeed: float | None = None
    speed_at: float | None = None
    hud_heading: float | None = None  # VFR_HUD.heading, degrees
    yaw_deg: float | None = None  # ATTITUDE.yaw as a compass heading, degrees [0, 360)
    attitude_at: float | None = None
    gps_speed: float | None = None
    gps_at: float | None = None
    gps_fix_type: int | None = None
    gps_raw_at: float | None = None  # GPS_RAW_INT
    gps_hdop: float | None = None  # GPS_RAW_INT.eph / 100; None: unknown
    gps_h_acc_m: float | None = None  # GPS_RAW_INT.h_acc; None: not reported
    lat: float | None = None  # GLOBAL_POSITION_INT, degrees; None: no position
    lon: float | None = None
    position_hdg: float | None = None  # GLOBAL_POSITION_INT.hdg, degrees; None: unknown
    mission_seq: int | None = None  # MISSION_CURRENT: the item the autopilot's mission is at...
    mission_total: int | None = None  # ...the mission's items, home excluded...
    mission_id: int = 0  # ...and its id (0: this firmware does not report one)
    mission_current_at: float | None = None
    wheel_count: int = 0
    wheel_speed: float | None = None  # m/s from the last two WHEEL_DISTANCE messages
    wheel_at: float | None = None
    wheel_hz: float = 0.0  # how often WHEEL_DISTANCE arrives (a running mean)
    flight_sw_version: int | None = None
    capabilities: int | None = None
    params: dict[str, float] = field(default_factory=dict)
    param_at: dict[str, float] = field(default_factory=dict)
    messages: int = 0  # well-formed messages from the autopilot
    bad_messages: int = 0  # unparseable bytes, bad CRCs, truncated frames, handler errors
    foreign_messages: int = 0  # well-formed messages from other systems/components
    rx_errors: int = 0  # exceptions from the port itself (an unplugged serial adapter)
    # (sysid, compid) -> time of the last HEARTBEAT from another component using our system id
    gcs_peers: dict[tuple[int, int], float] = field(default_factory=dict)
    # other autopilots heard on the bus: sysid -> time (a wrong --robot.target_system)
    other_vehicles: dict[int, float] = field(default_factory=dict)
    statustexts: deque = field(default_factory=lambda: deque(maxlen=50))  # (time, severity, text)

    @property
    def mode_name(self) -> str | None:
        if self.custom_mode is None:
            return None
        return ROVER_MODE_NAMES.get(self.custom_mode, str(self.custom_mode))

    @property
    def firmware(self) -> str | None:
        """ArduPilot's version as 'major.minor.patch' from AUTOPILOT_VERSION.flight_sw_version."""
        v = self.flight_sw_version
        if v is None:
            return None
        return f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"

    def copy(self) -> "VehicleState":
        return replace(
            self,
            rc_channels=list(self.rc_channels),
            servo_outputs=list(self.servo_outputs),
            params=dict(self.params),
            param_at=dict(self.param_at),
            gcs_peers=dict(self.gcs_peers),
            other_vehicles=dict(self.other_vehicles),
            statustexts=deque(self.statustexts, maxlen=50),
        )


class Telemetry:
    """The state and its lock; `handle()` runs on the link's I/O thread, `snapshot()` anywhere."""

    def __init__(self, system_id: int, component_id: int, target_system: int, target_component: int):
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self._state = VehicleState()
        self._lock = threading.Lock()
        self._last_wheel: tuple[int, float] | None = None  # (time_usec, mean distance)
        self._subscribers: list[tuple[frozenset[str], queue.Queue]] = []

    def subscribe(self, kinds: tuple[str, ...]) -> "queue.Queue[Any]":
        """A queue that gets every message of these types from the autopilot addressed to our
        system and component (or broadcast): the mission protocol's answers, for a transfer on
        another thread."""
        q: queue.Queue = queue.Queue(maxsize=1000)
        with self._lock:
            self._subscribers.append((frozenset(kinds), q))
        return q

    def unsubscribe(self, q: "queue.Queue[Any]") -> None:
        with self._lock:
            self._subscribers = [(k, s) for k, s in self._subscribers if s is not q]

    def snapshot(self) -> VehicleState:
        with self._lock:
            return self._state.copy()

    def count(self, what: str) -> None:
        with self._lock:
            setattr(self._state, what, getattr(self._state, what) + 1)

    def handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.count("bad_messages")
            return
        now = time.monotonic()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if src != self.target_system or comp != self.target_component:
            self._foreign(msg, kind, src, comp, now)
            return
        with self._lock:
            s = self._state
            s.messages += 1
            s.valid_at = now
            if s.mavlink2 is None:
                s.mavlink2 = msg.get_msgbuf()[0] == MAVLINK2_MAGIC
            handler = getattr(self, f"_on_{kind.lower()}", None)
            if handler is not None:
                handler(s, msg, now)
            subscribers = [q for kinds, q in self._subscribers if kind in kinds]
        # Addressed to us, not to a ground station sharing our system id (Mission Planner's 255).
        addressed = getattr(msg, "target_system", 0) in (0, self.system_id) and getattr(
            msg, "target_component", 0
        ) in (0, self.component_id)
        if subscribers and addressed:
            for q in subscribers:
                with contextlib.suppress(queue.Full):  # a reader that stopped reading loses them
                    q.put_nowait(msg)

    def _foreign(self, msg: Any, kind: str, src: int, comp: int, now: float) -> None:
        with self._lock:
            s = self._state
            s.foreign_messages += 1
            if kind != "HEARTBEAT":
                return
            if src == self.system_id and comp != self.component_id:
                s.gcs_peers[(src, comp)] = now  # ArduPilot counts it as its GCS: see GCS failsafe
            elif (
                src != self.system_id and msg.autopilot != MAV_AUTOPILOT_INVALID and msg.type != MAV_TYPE_GCS
            ):
                s.other_vehicles[src] = now

    # ------------------------------------------------------------ one handler per message we read
    @staticmethod
    def _on_heartbeat(s: VehicleState, msg: Any, now: float) -> None:
        if msg.type == MAV_TYPE_GCS:
            return
        s.heartbeat_at = now
        s.vehicle_type = int(msg.type)
        s.autopilot = int(msg.autopilot)
        s.custom_mode = int(msg.custom_mode)
        s.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        s.system_status = int(msg.system_status)

    @staticmethod
    def _on_rc_channels(s: VehicleState, msg: Any, now: float) -> None:
        s.rc_channels = [int(getattr(msg, f"chan{i}_raw")) for i in range(1, NUM_OVERRIDE_CHANNELS + 1)]
        s.rc_chancount = int(msg.chancount)
        s.rc_rssi = int(msg.rssi)
        s.rc_at = now

    @staticmethod
    def _on_sys_status(s: VehicleState, msg: Any, now: float) -> None:
        bit = MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        present = msg.onboard_control_sensors_present & bit and msg.onboard_control_sensors_enabled & bit
        s.rc_receiver_present = bool(present)
        s.rc_receiver_healthy = not present or bool(msg.onboard_control_sensors_health & bit)
        s.sys_status_at = now

    @staticmethod
    def _on_servo_output_raw(s: VehicleState, msg: Any, now: float) -> None:
        if int(getattr(msg, "port", 0)) == 0:
            s.servo_outputs = [int(getattr(msg, f"servo{i}_raw", 0)) for i in range(1, 17)]
            s.servo_at = now

    @staticmethod
    def _on_vfr_hud(s: VehicleState, msg: Any, now: float) -> None:
        speed = float(msg.groundspeed)
        if math.isfinite(speed):
            s.groundspeed = speed
            s.speed_at = now
        s.hud_heading = float(msg.heading) % 360.0

    @staticmethod
    def _on_attitude(s: VehicleState, msg: Any, now: float) -> None:
        yaw = float(msg.yaw)  # radians, NED: clockwise from north, as a compass
        if math.isfinite(yaw):
            s.yaw_deg = math.degrees(yaw) % 360.0
            s.attitude_at = now

    @staticmethod
    def _on_global_position_int(s: VehicleState, msg: Any, now: float) -> None:
        s.gps_speed = math.hypot(msg.vx, msg.vy) / 100.0  # cm/s
        s.gps_at = now
        # ArduPilot sends 0/0 before its position estimate has an origin.
        known = msg.lat != 0 or msg.lon != 0
        s.lat = msg.lat * 1e-7 if known else None
        s.lon = msg.lon * 1e-7 if known else None
        s.position_hdg = None if msg.hdg == 65535 else msg.hdg / 100.0

    @staticmethod
    def _on_gps_raw_int(s: VehicleState, msg: Any, now: float) -> None:
        s.gps_fix_type = int(msg.fix_type)
        s.gps_raw_at = now
        s.gps_hdop = None if msg.eph == 65535 else msg.eph / 100.0
        h_acc = int(getattr(msg, "h_acc", 0))  # mm, a MAVLink 2 extension; 0: not reported
        s.gps_h_acc_m = h_acc / 1000.0 if h_acc > 0 else None

    @staticmethod
    def _on_mission_current(s: VehicleState, msg: Any, now: float) -> None:
        s.mission_seq = int(msg.seq)
        s.mission_total = int(getattr(msg, "total", 0))
        s.mission_id = int(getattr(msg, "mission_id", 0))
        s.mission_current_at = now

    def _on_wheel_distance(self, s: VehicleState, msg: Any, now: float) -> None:
        if s.wheel_at is not None and now > s.wheel_at:
            rate = 1.0 / (now - s.wheel_at)
            s.wheel_hz = rate if s.wheel_hz == 0.0 else 0.8 * s.wheel_hz + 0.2 * rate
        count = int(msg.count)
        s.wheel_count = count
        if count <= 0:
            return
        # Cumulative metres per wheel: speed is the mean wheel's distance over time.
        distance = sum(msg.distance[:count]) / count
        stamp = int(msg.time_usec)
        last, self._last_wheel = self._last_wheel, (stamp, distance)
        if last is not None and stamp > last[0]:
            s.wheel_speed = abs(distance - last[1]) / ((stamp - last[0]) / 1e6)
        s.wheel_at = now

    @staticmethod
    def _on_autopilot_version(s: VehicleState, msg: Any, now: float) -> None:
        s.flight_sw_version = int(msg.flight_sw_version)
        s.capabilities = int(msg.capabilities)

    @staticmethod
    def _on_param_value(s: VehicleState, msg: Any, now: float) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        s.params[name.rstrip("\x00")] = float(msg.param_value)
        s.param_at[name.rstrip("\x00")] = now

    @staticmethod
    def _on_statustext(s: VehicleState, msg: Any, now: float) -> None:
        s.statustexts.append((now, int(msg.severity), str(msg.text)))
