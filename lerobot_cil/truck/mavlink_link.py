"""One MAVLink connection to the autopilot, owned by one I/O thread.

pymavlink has no locks, so every read and write of the connection happens on the link's thread.
The thread sleeps in select() on the port and a wake pipe until the next deadline, so that it is
a sleeper the kernel schedules promptly even when the CPUs are busy; on each wake it drains
incoming messages into `Telemetry`, sends our HEARTBEAT, re-sends the RC override that the
owner's control callback returns at a steady rate (and at once when woken), and runs queued
one-off sends. If the thread itself fails, it sends neutral and then releases the overrides
before it ends (best effort), so a bug never leaves the last command in force.

The robot and the RC teleoperator of one process share a link (a serial port can be opened
once) through `acquire_link` / `release_link`; a shared link has one MAVLink identity.
"""

import contextlib
import fcntl
import logging
import math
import os
import re
import select
import socket
import termios
import threading
import time
from collections.abc import Callable
from typing import Any

from lerobot_cil.truck.pwm import override_values
from lerobot_cil.truck.telemetry import MAV_AUTOPILOT_INVALID, MAV_TYPE_GCS, Telemetry, VehicleState

logger = logging.getLogger(__name__)

MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MSG_ID = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "GPS_RAW_INT": 24,
    "ATTITUDE": 30,
    "GLOBAL_POSITION_INT": 33,
    "SERVO_OUTPUT_RAW": 36,
    "MISSION_CURRENT": 42,
    "RC_CHANNELS": 65,
    "VFR_HUD": 74,
    "AUTOPILOT_VERSION": 148,
}
# Streams the robot reads, and their rate as a fraction of --robot.telemetry_rate_hz (None: 2 Hz).
TELEMETRY_STREAMS = {
    "HEARTBEAT": 0.2,  # 1 Hz by default: the mode switch would be seen up to 1 s late
    "RC_CHANNELS": 1.0,
    "SERVO_OUTPUT_RAW": 1.0,
    "VFR_HUD": 1.0,
    "ATTITUDE": 1.0,  # yaw: heading.pos
    "GLOBAL_POSITION_INT": 1.0,
    "SYS_STATUS": 0.2,
    "GPS_RAW_INT": None,
    "MISSION_CURRENT": None,  # a mission changed by a ground station (--robot.command_source=mission)
}
# ...but never slower than this: HEARTBEAT carries the mode and the armed state, and a disarm must
# be seen well inside the 3 s in which a steering override held right could arm the truck again.
MIN_STREAM_HZ = {"HEARTBEAT": 5.0}
# WHEEL_DISTANCE comes only in ArduPilot's EXTRA1 stream (it refuses SET_MESSAGE_INTERVAL for
# it); REQUEST_DATA_STREAM sets that stream's rate on this port until the next reboot.
MAV_DATA_STREAM_EXTRA1 = 10
EXTRA1_HZ = 10
# A port that raises on every read for this long, with no valid message in between, is dead.
RX_ERROR_DEAD_S = 0.2
MAX_MESSAGES_PER_WAKE = 400  # a flood must not starve the override
FINAL_LINGER_S = 0.1  # the link stays open this long after its last (release) frames
IO_PRIORITIES = ("realtime", "high", "normal")
RT_PRIORITY = 10  # SCHED_RR, low among real-time threads (audio servers use 20+)
HIGH_NICE = -10

_NET_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:/]+):(\d+)$")


class MavlinkURLError(ValueError):
    pass


class LinkIdentityError(ValueError):
    pass


def check_url(url: str, flag: str = "--robot.mavlink_url") -> str:
    """Validate a MAVLink endpoint before anything is opened; returns it unchanged.

    A serial device must exist (FileNotFoundError otherwise); a network URL must be
    scheme:host:port with a scheme pymavlink knows. `flag` is the setting named in the error.
    """
    if not url:
        raise MavlinkURLError("mavlink_url is empty: give a serial device (/dev/ttyTHS1) or udpin:HOST:PORT")
    if is_serial(url):
        if not os.path.exists(url):
            raise FileNotFoundError(
                f"MAVLink serial port {url} does not exist: check the autopilot's TELEM cable and "
                f"{flag} (on a Jetson the 40-pin UART is /dev/ttyTHS1, a USB cable "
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


def is_serial(url: str) -> bool:
    return url.startswith(("/dev/", "COM")) or (os.path.sep in url and ":" not in url)


def import_mavutil() -> Any:
    """pymavlink's mavutil speaking MAVLink 2 (ardupilotmega dialect), whoever imported it first.

    mavutil picks its wire protocol from MAVLINK20 when it is first imported; a process that
    imported it without (a ground-station library, a script) would give us MAVLink 1, which
    has no override channels 9-18 and no 65534 "release". So the dialect is set again here.
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0" or mavutil.current_dialect != "ardupilotmega":
        mavutil.set_dialect("ardupilotmega")
    return mavutil


def _holders(path: str) -> list[str]:
    """Other processes with `path` open ("pid (name)"), as far as /proc lets us see."""
    target = os.path.realpath(path)
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc") if os.path.isdir("/proc") else []):
        if int(pid) == os.getpid():
            continue
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with contextlib.suppress(OSError):
                    if os.path.realpath(f"/proc/{pid}/fd/{fd}") == target:
                        with open(f"/proc/{pid}/comm") as f:
                            found.append(f"{pid} ({f.read().strip()})")
                        break
    return found


def claim_serial_port(fd: int, path: str) -> None:
    """Make this process the port's only user, or raise ConnectionError saying who holds it.

    flock() makes a second claim from any process (including pyserial's exclusive=True) fail;
    TIOCEXCL makes later open() calls fail with EBUSY for non-root processes; /proc names a
    process that opened the port without locking it (MAVProxy, screen, a ground station).
    """
    holders = _holders(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holders = holders or ["another open of it in this process"]
    if holders:
        raise ConnectionError(
            f"MAVLink serial port {path} is in use by {', '.join(holders)}: two programs on one "
            f"autopilot port corrupt each other's frames. Stop the other one (another lerobot "
            f"command, MAVProxy, a ground station, a serial console) and try again"
        )
    with contextlib.suppress(OSError):
        fcntl.ioctl(fd, termios.TIOCEXCL)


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
        io_priority: str = "realtime",
    ):
        if io_priority not in IO_PRIORITIES:
            raise ValueError(f"io_priority={io_priority!r}: expected one of {', '.join(IO_PRIORITIES)}")
        self.url = check_url(url)
        self.io_priority = io_priority
        self.priority_applied: str | None = None  # what the I/O thread got, once it runs
        self.io_thread_id: int | None = None
        self.baud = baud
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self.control_period = 1.0 / control_rate_hz
        self.telemetry_rate_hz = telemetry_rate_hz
        self.heartbeat_period = 1.0 / heartbeat_hz
        self.telemetry = Telemetry(system_id, component_id, target_system, target_component)
        self._control: ControlCallback | None = None
        self._deadline: Callable[[], float | None] | None = None
        self._neutral: dict[int, int] = {}
        self._neutral_hold_s = 0.0
        self._overriding = False  # the last override sent held pulses (not a release)
        self._calls: list[tuple[Callable[[Any], None], threading.Event]] = []
        self._calls_lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._woken = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._rx_error_since: float | None = None
        self._rx_backoff_until = 0.0
        self._eof = False  # the autopilot closed its end of a TCP link: never polled again
        self.loop_at: float | None = None  # time.monotonic() of the I/O thread's last wake-up
        self._rescue: threading.Thread | None = None  # makes the truck safe for a stuck I/O thread
        self.teleop_readers = 0  # `traxxas_rc` teleoperators reading the driver through this link
        # (time.perf_counter() when an override left, the 18 values) for latency measurement
        self.last_override_sent: tuple[float, list[int]] | None = None
        self.overrides_sent = 0
        self.error: BaseException | None = None  # the I/O thread failed with this
        self.dead: str | None = None  # the port stopped working (why)

    def identity(self) -> dict[str, int]:
        return {
            "baud": self.baud,
            "system_id": self.system_id,
            "component_id": self.component_id,
            "target_system": self.target_system,
            "target_component": self.target_component,
        }

    # ---------------------------------------------------------------- lifecycle
    @property
    def is_open(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def open(self, timeout_s: float) -> None:
        """Open the connection, start the I/O thread and wait for the autopilot's HEARTBEAT."""
        mavutil = import_mavutil()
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
        if is_serial(self.url):
            try:
                claim_serial_port(self._conn.fd, self.url)
            except BaseException:
                self._close_conn()
                raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-io {self.url}", daemon=True)
        self._thread.start()
        # Asked before the first HEARTBEAT too: a port whose HEARTBEAT stream someone stopped
        # (MAV_CMD_SET_MESSAGE_INTERVAL -1 persists on it) would otherwise never be heard.
        self.request_telemetry()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state().heartbeat_at is not None:
                self.request_telemetry()
                return
            if not self.is_open:
                break
            time.sleep(0.02)
        heard = sorted(self.state().other_vehicles)
        self.close()
        hint = (
            f"; autopilots heard on system(s) {heard}: pass --robot.target_system={heard[0]}"
            if heard
            else f": check the cable/URL, the baud rate ({self.baud}), SERIALn_PROTOCOL=2 and MAV_SYSID"
        )
        raise TimeoutError(
            f"no HEARTBEAT from autopilot system {self.target_system} on {self.url} within {timeout_s:.1f} s{hint}"
        )

    def close(self, final: Callable[[Any], None] | None = None) -> None:
        """Stop the thread; `final` runs on it last (e.g. sending the release)."""
        self._control = self._deadline = None
        if self._rescue is not None:
            self._rescue.join(timeout=2.0)
        if self._thread is not None and self._thread.is_alive() and self._rescue is None:
            if final is not None:
                self.send_final(final)
            self._stop.set()
            self.wake()
            self._thread.join(timeout=2.0)
        elif self._rescue is not None and final is not None and self._conn is not None:
            self._safe_send(final)  # the I/O thread is stuck: it would never run `final`
            time.sleep(FINAL_LINGER_S)
        elif final is not None and self._conn is not None:
            self._safe_send(final)  # the I/O thread died: nobody else touches the connection now
            time.sleep(FINAL_LINGER_S)
        self._thread = None
        self._close_conn()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def stalled_for(self) -> float:
        """Seconds since the I/O thread last woke up (0 before its first wake-up). It wakes at
        least once a control period, so a large value is a thread blocked somewhere."""
        return 0.0 if self.loop_at is None else time.monotonic() - self.loop_at

    def rescue_stalled(self) -> None:
        """The I/O thread is stuck (blocked, not failed): send neutral, then release, from a
        thread of our own, and stop the stuck one should it ever wake: it sends nothing more
        (no tick, no heartbeat). Best effort: the stuck thread may be stuck in the port itself."""
        if self._rescue is not None:
            return
        self._stop.set()
        self._rescue = threading.Thread(
            target=self._emergency_stop, name=f"mavlink-rescue {self.url}", daemon=True
        )
        self._rescue.start()

    def send_final(self, final: Callable[[Any], None]) -> None:
        """Run `final` on the I/O thread and give the autopilot time to read it: ArduPilot's
        SITL drops what arrived just before a TCP close (measured: 0 of 5 frames applied)."""
        self.call(final).wait(1.0)
        time.sleep(FINAL_LINGER_S)

    def _close_conn(self) -> None:
        if self._conn is None:
            return
        if is_serial(self.url):
            with contextlib.suppress(Exception):
                self._conn.port.flush()  # tcdrain: the last frames leave the UART before close
        with contextlib.suppress(Exception):
            self._conn.close()
        self._conn = None

    # ---------------------------------------------------------------- API used by the robot/teleop
    def state(self) -> VehicleState:
        return self.telemetry.snapshot()

    def set_control(
        self,
        callback: ControlCallback | None,
        neutral: dict[int, int] | None = None,
        hold_s: float = 0.0,
        deadline: Callable[[], float | None] | None = None,
    ) -> None:
        """`callback(now)` gives the override on every tick; `neutral` (held `hold_s`, then
        released) is what the thread sends if it fails; `deadline()` is the next moment the
        owner's safety logic must run (a timeout expiring), so it runs then, not a tick later."""
        self._neutral = dict(neutral or {})
        self._neutral_hold_s = hold_s
        self._deadline = deadline
        self._control = callback
        self.wake()

    @property
    def overriding(self) -> bool:
        """Whether the last override sent held pulses (not a release)."""
        return self._overriding

    def wake(self) -> None:
        """Send the override now instead of at the next tick (keeps action -> bytes latency low)."""
        self._woken = True
        with contextlib.suppress(OSError):  # a full pipe is already a wake-up; a closed one is moot
            os.write(self._wake_w, b"\0")

    def call(self, fn: Callable[[Any], None]) -> threading.Event:
        """Run `fn(mav)` on the I/O thread (the only thread that may touch the connection);
        the returned event is set once it has run."""
        done = threading.Event()
        with self._calls_lock:
            self._calls.append((fn, done))
        self.wake()
        return done

    def send_override(self, mav: Any, channels: dict[int, int | None]) -> None:
        values = override_values(channels)
        mav.rc_channels_override_send(self.target_system, self.target_component, *values)
        self.last_override_sent = (time.perf_counter(), values)
        self.overrides_sent += 1
        self._overriding = any(v is not None for v in channels.values())

    def command_long(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.call(
            lambda mav: mav.command_long_send(self.target_system, self.target_component, command, 0, *p)
        )

    def request_telemetry(self) -> None:
        """Ask for the streams we read (MAV_CMD_SET_MESSAGE_INTERVAL, ArduPilot 4.0+)."""
        for name, fraction in TELEMETRY_STREAMS.items():
            rate = 2.0 if fraction is None else self.telemetry_rate_hz * fraction
            rate = max(rate, MIN_STREAM_HZ.get(name, 0.0))
            self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID[name], 1e6 / rate)
        self.call(
            lambda mav: mav.request_data_stream_send(
                self.target_system, self.target_component, MAV_DATA_STREAM_EXTRA1, EXTRA1_HZ, 1
            )
        )

    def request_message(self, name: str) -> None:
        self.command_long(MAV_CMD_REQUEST_MESSAGE, MSG_ID[name])

    def read_params(self, names: list[str], timeout_s: float = 2.0, quiet_s: float = 0.5) -> dict[str, float]:
        """The named parameters as the autopilot reports them now. ArduPilot does not answer for
        a name it does not know (an older or newer firmware): once a round of requests brings
        no new answer for `quiet_s`, the rest are taken as unknown and missing from the result."""
        asked = time.monotonic()
        deadline = asked + timeout_s
        wanted = list(names)
        last_answer: float | None = None
        while wanted and time.monotonic() < deadline:
            before = len(wanted)
            for name in wanted:  # re-asked each round: a datagram can be lost

                def ask(mav: Any, n: str = name) -> None:
                    mav.param_request_read_send(self.target_system, self.target_component, n.encode(), -1)

                self.call(ask)
            round_end = min(deadline, time.monotonic() + quiet_s)
            while wanted and time.monotonic() < round_end:
                state = self.state()
                still = [n for n in wanted if state.param_at.get(n, -1.0) < asked]
                if len(still) < len(wanted):
                    last_answer = time.monotonic()
                    round_end = min(deadline, last_answer + quiet_s)
                wanted = still
                time.sleep(0.01)
            if last_answer is not None and len(wanted) == before:
                break  # it answers, but not these: it does not have them
            # (ArduPilot queues at most 20 requests at a time: ask again for those it dropped)
        state = self.state()
        return {n: state.params[n] for n in names if state.param_at.get(n, -1.0) >= asked}

    def set_armed(self, armed: bool, timeout_s: float = 3.0) -> None:
        self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0)
        what = "arm" if armed else "disarm"
        self._wait(
            lambda s: s.armed == armed, timeout_s, f"the autopilot refused to {what} (pre-arm checks?)"
        )

    def wait_for(self, done: Callable[[VehicleState], bool], timeout_s: float) -> bool:
        """Poll the state until `done(state)` or `timeout_s` passes; whether it came true."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if done(self.state()):
                return True
            time.sleep(0.02)
        return done(self.state())

    def _wait(self, done: Callable[[VehicleState], bool], timeout_s: float, error: str) -> None:
        if not self.wait_for(done, timeout_s):
            raise TimeoutError(f"{error} within {timeout_s:.1f} s")

    # ---------------------------------------------------------------- I/O thread
    def _raise_priority(self) -> None:
        """Run this thread ahead of busy neighbours (the policy, video encoding, training jobs):
        its wake-ups are the override stream and the safe state. Linux priorities are per thread;
        without the permission (root, or rtprio/nice in limits.conf) it stays as it is."""
        self.priority_applied = "normal"
        self.io_thread_id = threading.get_native_id()
        if self.io_priority == "normal" or not hasattr(os, "sched_setscheduler"):
            return
        if self.io_priority == "realtime":
            try:
                os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
                self.priority_applied = "realtime"
                return
            except OSError:
                pass
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), HIGH_NICE)
            self.priority_applied = "high"
        except OSError as e:
            logger.warning(
                "the MAVLink I/O thread runs at normal priority (%s): under CPU load the override "
                "stream and the safe state may come late. Allow it, e.g. in "
                "/etc/security/limits.d/lerobot-cil.conf: '@dialout - rtprio %d' and '@dialout - nice %d' "
                "(docs/truck.md, 'Companion computer'), or pass --robot.io_priority=normal",
                e.strerror,
                RT_PRIORITY,
                HIGH_NICE,
            )

    def _run(self) -> None:
        self._raise_priority()
        now = time.monotonic()
        next_heartbeat = next_control = now
        try:
            last_tick = -math.inf
            while not self._stop.is_set():
                deadline = self._deadline() if self._deadline is not None else None
                if deadline is None or deadline <= last_tick:
                    deadline = next_control  # none, or one the last tick has dealt with already
                due = min(next_control, deadline)
                self._sleep_until(min(due, next_heartbeat))
                if self._stop.is_set():
                    break  # closed, or rescued while stalled: the rescue's release is the last word
                now = self.loop_at = time.monotonic()
                if now >= next_heartbeat:
                    self._safe_send(
                        lambda mav: mav.heartbeat_send(
                            MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                        )
                    )
                    next_heartbeat = now + self.heartbeat_period
                woken, self._woken = self._woken, False
                with self._calls_lock:
                    calls, self._calls = self._calls, []
                for fn, done in calls:
                    try:
                        self._safe_send(fn)
                    finally:
                        done.set()
                control = self._control
                if control is not None and (woken or now >= due):
                    last_tick = now
                    channels = control(now)
                    if self._stop.is_set():
                        break  # the tick itself stalled and was rescued meanwhile
                    if channels is not None:
                        self._safe_send(lambda mav, c=channels: self.send_override(mav, c))
                    next_control = now + self.control_period
                elif control is None and now >= next_control:
                    next_control = now + self.control_period
        except BaseException as e:  # the robot sees `error` and raises; the truck is made safe first
            self.error = e
            if self._rescue is not None:
                return  # rescued already: the truck got its neutral and release
            logger.error("MAVLink I/O thread on %s failed: %r; sending neutral, then release", self.url, e)
            self._emergency_stop()

    def _sleep_until(self, deadline: float) -> None:
        """Block until the deadline, a wake-up or incoming bytes, then read what came in."""
        conn = self._conn
        watch = [self._wake_r]
        if time.monotonic() >= self._rx_backoff_until and not self._eof:
            watch.append(conn.fd)
        timeout = max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select(watch, [], [], timeout)
        if self._wake_r in ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_r, 4096)
        if conn.fd in ready and self._at_eof(conn):
            return
        if not self._eof:
            self._drain(conn, deadline)

    def _at_eof(self, conn: Any) -> bool:
        """A TCP socket that is readable with nothing to read was closed by the autopilot:
        pymavlink would return no data forever and the thread would spin on it. Dead at once."""
        sock = getattr(conn, "port", None)
        if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_STREAM:
            return False
        try:
            if sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b"":
                return False
        except BlockingIOError:
            return False
        except OSError as e:  # a reset connection
            self._rx_error(e)
            return False
        self._eof = True
        if self.dead is None:
            self.dead = f"the autopilot closed the TCP connection {self.url}"
            logger.error("MAVLink link %s is dead: the other end closed it", self.url)
        self.wake()  # the owner's tick runs now and makes the truck safe
        return True

    def _drain(self, conn: Any, deadline: float) -> None:
        for _ in range(MAX_MESSAGES_PER_WAKE):
            try:
                msg = conn.recv_msg()
            except OSError as e:  # the port itself (serial.SerialException is an OSError)
                self._rx_error(e)
                return
            except Exception as e:  # pymavlink on malformed bytes: never fatal
                self.telemetry.count("bad_messages")
                logger.debug("MAVLink receive error on %s: %s", self.url, e)
                continue
            if msg is None:
                return
            self._rx_error_since = None
            try:
                self.telemetry.handle(msg)
            except Exception as e:
                self.telemetry.count("bad_messages")
                logger.debug("cannot handle %s: %s", msg, e)
            if time.monotonic() >= deadline:
                return  # the override is due; the rest waits for the next wake

    def _rx_error(self, e: OSError) -> None:
        now = time.monotonic()
        self.telemetry.count("rx_errors")
        # Do not spin on a port that is readable only because it is broken.
        self._rx_backoff_until = now + self.control_period
        if self._rx_error_since is None:
            self._rx_error_since = now
        elif self.dead is None and now - self._rx_error_since >= RX_ERROR_DEAD_S:
            self.dead = f"every read from {self.url} fails ({e})"
            logger.error("MAVLink port %s is dead: %s", self.url, e)

    def _safe_send(self, fn: Callable[[Any], None]) -> None:
        if self._eof:
            return  # nothing reaches an autopilot that closed the connection
        try:
            fn(self._conn.mav)
        except OSError as e:  # e.g. nobody listening yet on a udpout port
            logger.debug("MAVLink send on %s failed: %s", self.url, e)

    def _emergency_stop(self) -> None:
        """Best effort from a failed thread: neutral for the hold time, then release."""
        if not self._overriding or not self._neutral or self._conn is None:
            return
        release = dict.fromkeys(self._neutral)
        end = time.monotonic() + self._neutral_hold_s
        sends = [self._neutral] * 2
        while True:
            for channels in sends:
                with contextlib.suppress(Exception):
                    self.send_override(self._conn.mav, channels)
            if time.monotonic() >= end:
                break
            time.sleep(min(self.control_period, max(0.0, end - time.monotonic())))
            sends = [self._neutral]
        for _ in range(3):
            with contextlib.suppress(Exception):
                self.send_override(self._conn.mav, release)


# ---------------------------------------------------------------- sharing within a process
_links: dict[str, tuple[MavlinkLink, int]] = {}
_links_lock = threading.Lock()


def acquire_link(url: str, baud: int, timeout_s: float, **kwargs: Any) -> MavlinkLink:
    """The open link for `url`, opened on first use; pair every call with `release_link`.

    Whoever connects first (`lerobot-record` connects the teleoperator first), the link has one
    identity: a second user asking for another one is a configuration error, not silently
    given the first one's.
    """
    with _links_lock:
        if url in _links:
            link, users = _links[url]
            if link.is_open:
                _check_identity(link, baud, kwargs)
                _links[url] = (link, users + 1)
                return link
            del _links[url]
        link = MavlinkLink(url, baud=baud, **kwargs)
        link.open(timeout_s)
        _links[url] = (link, 1)
        return link


def _check_identity(link: MavlinkLink, baud: int, kwargs: dict[str, Any]) -> None:
    have = link.identity()
    wanted = {"baud": baud, **{k: v for k, v in kwargs.items() if k in have}}
    differ = {k: (have[k], v) for k, v in wanted.items() if have[k] != v}
    if differ:
        what = "; ".join(f"{k}: {a} (already open) vs {b}" for k, (a, b) in differ.items())
        raise LinkIdentityError(
            f"the robot and the teleoperator share the MAVLink link {link.url}, which has one "
            f"identity, but their settings differ ({what}): give --robot.* and --teleop.* the same values"
        )


def release_link(link: MavlinkLink, final: Callable[[Any], None] | None = None) -> None:
    """Drop one user; the last one closes the link (running `final` on its thread first)."""
    with _links_lock:
        entry = _links.get(link.url)
        users = entry[1] - 1 if entry is not None and entry[0] is link else 0
        if users > 0:
            _links[link.url] = (link, users)
            if final is not None:
                link.send_final(final)
            return
        if entry is not None and entry[0] is link:
            _links.pop(link.url, None)
    link.close(final)
