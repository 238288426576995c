"""One MAVLink connection to the autopilot, owned by one I/O thread.

pymavlink has no locks, so every read and write of the connection happens on the link's thread:
it drains incoming messages into a `VehicleState`, sends our HEARTBEAT, re-sends the RC override
that the owner's control callback returns at a steady rate (and at once when woken), and runs
queued one-off sends. The robot and the RC teleoperator of one process share a link (a serial
port can be opened once) through `acquire_link` / `release_link`.
"""

import contextlib
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from lerobot_cil.truck.pwm import NUM_OVERRIDE_CHANNELS, override_values

logger = logging.getLogger(__name__)

# MAVLink enums used here (common.xml), spelled out so this module does not need pymavlink to load.
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MSG_ID = {"HEARTBEAT": 0, "SERVO_OUTPUT_RAW": 36, "RC_CHANNELS": 65, "VFR_HUD": 74, "GLOBAL_POSITION_INT": 33}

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

_NET_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:/]+):(\d+)$")


class MavlinkURLError(ValueError):
    pass


def check_url(url: str) -> str:
    """Validate a MAVLink endpoint before anything is opened; returns it unchanged.

    A serial device must exist (FileNotFoundError otherwise); a network URL must be
    scheme:host:port with a scheme pymavlink knows.
    """
    if not url:
        raise MavlinkURLError("mavlink_url is empty: give a serial device (/dev/ttyTHS1) or udpin:HOST:PORT")
    if url.startswith(("/dev/", "COM")) or (os.path.sep in url and ":" not in url):
        if not os.path.exists(url):
            raise FileNotFoundError(
                f"MAVLink serial port {url} does not exist: check the autopilot's TELEM cable and "
                f"--robot.mavlink_url (on a Jetson the 40-pin UART is /dev/ttyTHS1, a USB cable "
                f"shows up as /dev/ttyACM0)"
            )
        return url
    match = _NET_URL.match(url)
    if match is None:
        raise MavlinkURLError(
            f"unrecognised MAVLink URL {url!r}: expected a serial device such as /dev/ttyTHS1, or "
            f"udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT"
        )
    port = int(match.group(3))
    if not 0 <= port <= 65535 or (port == 0 and match.group(1) != "udpin"):
        raise MavlinkURLError(f"MAVLink URL {url!r}: port {port} is out of range")
    return url


def _import_mavutil() -> Any:
    # MAVLink 2 is required for override channels 9-18 and for the 65534 "release" value.
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil


@dataclass
class VehicleState:
    """What the link last heard from the autopilot; times are time.monotonic() seconds."""

    heartbeat_at: float | None = None
    custom_mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    rc_channels: list[int] = field(default_factory=lambda: [0] * NUM_OVERRIDE_CHANNELS)
    rc_chancount: int = 0
    rc_rssi: int = 255
    rc_at: float | None = None
    servo_outputs: list[int] = field(default_factory=lambda: [0] * 16)
    servo_at: float | None = None
    groundspeed: float | None = None
    speed_at: float | None = None
    gps_speed: float | None = None
    gps_at: float | None = None
    messages: int = 0
    bad_messages: int = 0  # unparseable bytes, bad CRCs, handler errors

    @property
    def mode_name(self) -> str | None:
        return (
            None
            if self.custom_mode is None
            else ROVER_MODE_NAMES.get(self.custom_mode, str(self.custom_mode))
        )

    def copy(self) -> "VehicleState":
        return replace(self, rc_channels=list(self.rc_channels), servo_outputs=list(self.servo_outputs))


# Returns {channel: pulse or None to release}, or None to send no override this tick.
ControlCallback = Callable[[float], dict[int, int | None] | None]


class MavlinkLink:
    """A pymavlink connection plus the thread that owns it."""

    def __init__(
        self,
        url: str,
        baud: int = 921600,
        system_id: int = 255,
        component_id: int = 191,
        target_system: int = 1,
        target_component: int = 1,
        control_rate_hz: float = 50.0,
        telemetry_rate_hz: float = 25.0,
        heartbeat_hz: float = 2.0,
    ):
        self.url = check_url(url)
        self.baud = baud
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self.control_period = 1.0 / control_rate_hz
        self.telemetry_rate_hz = telemetry_rate_hz
        self.heartbeat_period = 1.0 / heartbeat_hz
        self._state = VehicleState()
        self._state_lock = threading.Lock()
        self._control: ControlCallback | None = None
        self._calls: list[tuple[Callable[[Any], None], threading.Event]] = []
        self._calls_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self.teleop_readers = 0  # `traxxas_rc` teleoperators reading the driver through this link
        # (time.perf_counter() when an override left, the 18 values) for latency measurement
        self.last_override_sent: tuple[float, list[int]] | None = None
        self.overrides_sent = 0
        self.error: BaseException | None = None

    # ---------------------------------------------------------------- lifecycle
    @property
    def is_open(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def open(self, timeout_s: float) -> None:
        """Open the connection, start the I/O thread and wait for the autopilot's HEARTBEAT."""
        mavutil = _import_mavutil()
        try:
            self._conn = mavutil.mavlink_connection(
                self.url,
                baud=self.baud,
                source_system=self.system_id,
                source_component=self.component_id,
                autoreconnect=False,
            )
        except Exception as e:  # serial.SerialException, OSError (address in use), ...
            raise ConnectionError(f"cannot open MAVLink endpoint {self.url}: {e}") from e
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-io {self.url}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state().heartbeat_at is not None:
                self.request_telemetry()
                return
            if not self.is_open:
                break
            time.sleep(0.02)
        self.close()
        raise TimeoutError(
            f"no HEARTBEAT from autopilot system {self.target_system} on {self.url} within {timeout_s:.1f} s: "
            f"check the cable/URL, the baud rate ({self.baud}), SERIALn_PROTOCOL=2 and SYSID_THISMAV"
        )

    def close(self, final: Callable[[Any], None] | None = None) -> None:
        """Stop the thread; `final` runs on it last (e.g. sending the release)."""
        self._control = None
        if self._thread is not None and self._thread.is_alive():
            if final is not None:
                self.call(final).wait(1.0)
            self._stop.set()
            self._wake.set()
            self._thread.join(timeout=2.0)
        elif final is not None and self._conn is not None:
            self._safe_send(final)  # the I/O thread died: nobody else touches the connection now
        self._thread = None
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None

    # ---------------------------------------------------------------- API used by the robot/teleop
    def state(self) -> VehicleState:
        with self._state_lock:
            return self._state.copy()

    def set_control(self, callback: ControlCallback | None) -> None:
        self._control = callback
        self._wake.set()

    def wake(self) -> None:
        """Send the override now instead of at the next tick (keeps action -> bytes latency low)."""
        self._wake.set()

    def call(self, fn: Callable[[Any], None]) -> threading.Event:
        """Run `fn(mav)` on the I/O thread (the only thread that may touch the connection);
        the returned event is set once it has run."""
        done = threading.Event()
        with self._calls_lock:
            self._calls.append((fn, done))
        self._wake.set()
        return done

    def send_override(self, mav: Any, channels: dict[int, int | None]) -> None:
        values = override_values(channels)
        mav.rc_channels_override_send(self.target_system, self.target_component, *values)
        self.last_override_sent = (time.perf_counter(), values)
        self.overrides_sent += 1

    def command_long(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.call(
            lambda mav: mav.command_long_send(self.target_system, self.target_component, command, 0, *p)
        )

    def request_telemetry(self) -> None:
        """Ask for the streams we read (MAV_CMD_SET_MESSAGE_INTERVAL, ArduPilot 4.0+)."""
        interval_us = 1e6 / self.telemetry_rate_hz
        for name in ("RC_CHANNELS", "SERVO_OUTPUT_RAW", "VFR_HUD", "GLOBAL_POSITION_INT"):
            self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID[name], interval_us)

    def set_mode(self, mode: str, timeout_s: float = 3.0) -> None:
        name = mode.upper()
        if name not in ROVER_MODES:
            raise ValueError(f"unknown ArduPilot Rover mode {mode!r}; known: {', '.join(ROVER_MODES)}")
        custom = ROVER_MODES[name]
        self.command_long(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom)
        self._wait(lambda s: s.custom_mode == custom, timeout_s, f"the autopilot did not enter {name}")

    def set_armed(self, armed: bool, timeout_s: float = 3.0) -> None:
        self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0)
        what = "arm" if armed else "disarm"
        self._wait(
            lambda s: s.armed == armed, timeout_s, f"the autopilot refused to {what} (pre-arm checks?)"
        )

    def _wait(self, done: Callable[[VehicleState], bool], timeout_s: float, error: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if done(self.state()):
                return
            time.sleep(0.02)
        raise TimeoutError(f"{error} within {timeout_s:.1f} s")

    # ---------------------------------------------------------------- I/O thread
    def _run(self) -> None:
        conn = self._conn
        now = time.monotonic()
        next_heartbeat = now
        next_control = now
        try:
            while not self._stop.is_set():
                self._drain(conn)
                now = time.monotonic()
                if now >= next_heartbeat:
                    self._safe_send(
                        lambda mav: mav.heartbeat_send(
                            MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                        )
                    )
                    next_heartbeat = now + self.heartbeat_period
                woken = self._wake.is_set()
                self._wake.clear()
                with self._calls_lock:
                    calls, self._calls = self._calls, []
                for fn, done in calls:
                    try:
                        self._safe_send(fn)
                    finally:
                        done.set()
                control = self._control
                if control is not None and (woken or now >= next_control):
                    channels = control(now)
                    if channels is not None:
                        self._safe_send(lambda mav, c=channels: self.send_override(mav, c))
                    next_control = now + self.control_period
                timeout = max(0.0, min(next_control, next_heartbeat) - time.monotonic())
                # Short waits so that incoming telemetry is read promptly.
                self._wake.wait(min(timeout, 0.005))
        except BaseException as e:  # the robot sees `error` and a dead link, and goes safe
            self.error = e
            logger.exception("MAVLink I/O thread on %s stopped", self.url)

    def _safe_send(self, fn: Callable[[Any], None]) -> None:
        try:
            fn(self._conn.mav)
        except OSError as e:  # e.g. nobody listening yet on a udpout port
            logger.debug("MAVLink send on %s failed: %s", self.url, e)

    def _drain(self, conn: Any) -> None:
        for _ in range(200):  # bounded: a flood must not starve the override
            try:
                msg = conn.recv_msg()
            except Exception as e:  # malformed traffic must never kill the link
                with self._state_lock:
                    self._state.bad_messages += 1
                logger.debug("MAVLink receive error on %s: %s", self.url, e)
                continue
            if msg is None:
                return
            try:
                self._handle(msg)
            except Exception as e:
                with self._state_lock:
                    self._state.bad_messages += 1
                logger.debug("cannot handle %s: %s", msg, e)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            with self._state_lock:
                self._state.bad_messages += 1
            return
        if msg.get_srcSystem() != self.target_system:
            return  # other systems on a shared bus (another GCS, a camera gimbal, ...)
        now = time.monotonic()
        with self._state_lock:
            s = self._state
            s.messages += 1
            if kind == "HEARTBEAT":
                if msg.get_srcComponent() != self.target_component or msg.type == MAV_TYPE_GCS:
                    return
                s.heartbeat_at = now
                s.custom_mode = int(msg.custom_mode)
                s.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                s.system_status = int(msg.system_status)
            elif kind == "RC_CHANNELS":
                s.rc_channels = [
                    int(getattr(msg, f"chan{i}_raw")) for i in range(1, NUM_OVERRIDE_CHANNELS + 1)
                ]
                s.rc_chancount = int(msg.chancount)
                s.rc_rssi = int(msg.rssi)
                s.rc_at = now
            elif kind == "SERVO_OUTPUT_RAW":
                if int(getattr(msg, "port", 0)) == 0:
                    s.servo_outputs = [int(getattr(msg, f"servo{i}_raw", 0)) for i in range(1, 17)]
                    s.servo_at = now
            elif kind == "VFR_HUD":
                speed = float(msg.groundspeed)
                if math.isfinite(speed):
                    s.groundspeed = speed
                    s.speed_at = now
            elif kind == "GLOBAL_POSITION_INT":
                s.gps_speed = math.hypot(msg.vx, msg.vy) / 100.0  # cm/s
                s.gps_at = now


# ---------------------------------------------------------------- sharing within a process
_links: dict[tuple[str, int], tuple[MavlinkLink, int]] = {}
_links_lock = threading.Lock()


def acquire_link(url: str, baud: int, timeout_s: float, **kwargs: Any) -> MavlinkLink:
    """The open link for (url, baud), opened on first use; pair every call with `release_link`."""
    key = (url, baud)
    with _links_lock:
        if key in _links:
            link, users = _links[key]
            if link.is_open:
                _links[key] = (link, users + 1)
                return link
            del _links[key]
        link = MavlinkLink(url, baud=baud, **kwargs)
        link.open(timeout_s)
        _links[key] = (link, 1)
        return link


def release_link(link: MavlinkLink, final: Callable[[Any], None] | None = None) -> None:
    """Drop one user; the last one closes the link (running `final` on its thread first)."""
    with _links_lock:
        key = (link.url, link.baud)
        entry = _links.get(key)
        users = entry[1] - 1 if entry is not None and entry[0] is link else 0
        if users > 0:
            _links[key] = (link, users)
            if final is not None:
                link.call(final).wait(1.0)
            return
        _links.pop(key, None)
    link.close(final)
