"""A simulated ArduPilot Rover autopilot: a small MAVLink vehicle over UDP, built on pymavlink.

It behaves like Rover where the truck's code depends on it (GCS_Common.cpp, RC_Channel.cpp,
Rover/failsafe.cpp):
- RC_CHANNELS_OVERRIDE accepted only from SYSID_MYGCS and for SYSID_THISMAV; channels 1-8:
  0 releases, 65535 ignores; channels 9-18 (MAVLink 2 only): 0 and 65535 ignore, 65534 releases;
  an override expires RC_OVERRIDE_TIME s after it was last received (0: overrides disabled,
  -1: never expire).
- RC_CHANNELS reports the override on overridden channels, the transmitter elsewhere.
- SERVO_OUTPUT_RAW: steering follows the steering input (RCMAP_ROLL); throttle (RCMAP_THROTTLE)
  follows its input only when armed and in MANUAL, and sits at trim otherwise (HOLD, disarmed).
- VFR_HUD.groundspeed from a first-order speed model driven by the throttle output.
- Modes via MAV_CMD_DO_SET_MODE / SET_MODE, arming via MAV_CMD_COMPONENT_ARM_DISARM,
  stream rates via MAV_CMD_SET_MESSAGE_INTERVAL, all acknowledged with COMMAND_ACK.
- GCS failsafe when FS_GCS_ENABLE: no HEARTBEAT from SYSID_MYGCS for FS_GCS_TIMEOUT s starts the
  event; after FS_TIMEOUT s more, FS_ACTION (1 RTL, 2 Hold, 3/4 SmartRTL -> RTL/Hold) is taken
  and the overrides are cleared.
The transmitter is scripted: `set_radio()` or a `radio_script(t) -> {channel: pulse}`.
"""

import argparse
import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lerobot_cil.cli import add_bool_flag
from lerobot_cil.truck.mavlink_link import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_TYPE_GCS,
    MSG_ID,
    ROVER_MODES,
    _import_mavutil,
)
from lerobot_cil.truck.pwm import IGNORE, NUM_OVERRIDE_CHANNELS, RELEASE_HIGH, RELEASE_LOW

logger = logging.getLogger(__name__)

MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = 0, 2, 3

DEFAULT_PARAMS: dict[str, float] = {
    "SYSID_THISMAV": 1,
    "SYSID_MYGCS": 255,
    "RC_OVERRIDE_TIME": 3.0,
    "FS_GCS_ENABLE": 0,
    "FS_GCS_TIMEOUT": 5.0,
    "FS_TIMEOUT": 1.5,
    "FS_ACTION": 2,
    "RCMAP_ROLL": 1,
    "RCMAP_THROTTLE": 3,
}


@dataclass
class ReceivedOverride:
    at: float  # time.perf_counter() on reception
    sysid: int
    values: list[int]  # the 18 chanN_raw fields as received


class FakeRover:
    """Runs on its own thread once `start()`ed; all public methods are thread-safe."""

    def __init__(
        self,
        url: str = "udpin:127.0.0.1:0",
        params: dict[str, float] | None = None,
        radio: dict[int, int] | None = None,
        radio_script: Callable[[float], dict[int, int]] | None = None,
        armed: bool = True,
        mode: str = "MANUAL",
        max_speed: float = 8.0,
        speed_tau_s: float = 0.5,
        tick_hz: float = 100.0,
        heartbeat_s: float = 1.0,
    ):
        self.url = url
        self.params = {**DEFAULT_PARAMS, **(params or {})}
        # The transmitter as an 8-channel receiver delivers it: everything centred unless `radio` says.
        self._radio = [1500] * 8 + [0] * (NUM_OVERRIDE_CHANNELS - 8)
        for ch, pwm in (radio or {}).items():
            self._radio[ch - 1] = pwm
        self.radio_script = radio_script
        self.armed = armed
        self.mode = ROVER_MODES[mode]
        self.max_speed = max_speed
        self.speed_tau_s = speed_tau_s
        self.tick = 1.0 / tick_hz
        self.send_heartbeat = True  # tests switch it off to simulate a dead autopilot
        self.speed = 0.0
        self.received: list[ReceivedOverride] = []
        self.failsafe_gcs = False
        self.gcs_heartbeats = 0
        self.log: list[str] = []
        self._override = [0] * NUM_OVERRIDE_CHANNELS  # 0: no override
        self._override_at = [0.0] * NUM_OVERRIDE_CHANNELS
        self._gcs_seen_at: float | None = None
        self._fs_event_since: float | None = None
        self._intervals = {
            "HEARTBEAT": heartbeat_s,
            "RC_CHANNELS": 0.2,
            "SERVO_OUTPUT_RAW": 0.2,
            "VFR_HUD": 0.25,
        }
        self._next_send = dict.fromkeys(self._intervals, 0.0)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._t0 = time.monotonic()
        self.bad_messages = 0
        self._injections: list[Callable[[Any], None]] = []

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "FakeRover":
        mavutil = _import_mavutil()
        sysid = int(self.params["SYSID_THISMAV"])
        self._conn = mavutil.mavlink_connection(self.url, source_system=sysid, source_component=1)
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fake-rover", daemon=True)
        self._thread.start()
        return self

    @property
    def port(self) -> int:
        """The UDP port actually bound (for udpin:HOST:0)."""
        return int(self._conn.port.getsockname()[1])

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "FakeRover":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- scripting and inspection
    def inject(self, fn: Callable[[Any], None]) -> None:
        """Run `fn(conn)` on the rover's thread (e.g. to send raw garbage or foreign messages)."""
        with self._lock:
            self._injections.append(fn)

    def set_radio(self, channel: int, pwm: int) -> None:
        with self._lock:
            self._radio[channel - 1] = pwm

    def rc_in(self, now: float | None = None) -> list[int]:
        """What ArduPilot reads on each channel: the override while active, else the radio."""
        now = time.monotonic() if now is None else now
        with self._lock:
            radio = self._radio_now(now)
            return [
                self._override[i] if self._has_override(i, now) else radio[i]
                for i in range(NUM_OVERRIDE_CHANNELS)
            ]

    def overridden(self, now: float | None = None) -> list[int]:
        """1-based channels under an active override."""
        now = time.monotonic() if now is None else now
        with self._lock:
            return [i + 1 for i in range(NUM_OVERRIDE_CHANNELS) if self._has_override(i, now)]

    def servo_outputs(self, now: float | None = None) -> list[int]:
        now = time.monotonic() if now is None else now
        rc = self.rc_in(now)
        steer_ch, thr_ch = int(self.params["RCMAP_ROLL"]), int(self.params["RCMAP_THROTTLE"])
        out = [0] * 16
        with self._lock:
            drives = self.armed and self.mode == ROVER_MODES["MANUAL"]
            hold = self.mode in (ROVER_MODES["HOLD"], ROVER_MODES["RTL"])
        steer = rc[steer_ch - 1] if rc[steer_ch - 1] else 1500
        out[0] = 1500 if hold else steer
        out[2] = (rc[thr_ch - 1] or 1500) if drives else 1500
        return out

    # ---------------------------------------------------------------- internals
    def _radio_now(self, now: float) -> list[int]:
        radio = list(self._radio)
        if self.radio_script is not None:
            for ch, pwm in self.radio_script(now - self._t0).items():
                radio[ch - 1] = pwm
        return radio

    def _has_override(self, i: int, now: float) -> bool:
        if self._override[i] == 0:
            return False
        timeout = float(self.params["RC_OVERRIDE_TIME"])
        if timeout < 0:
            return True  # never expire
        if timeout == 0:
            return False  # overrides disabled
        return now - self._override_at[i] < timeout

    def _run(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            now = time.monotonic()
            deadline = min(self._next_send.values())
            wait = max(0.0, min(deadline - now, self.tick))
            try:
                ready, _, _ = select.select([conn.fd], [], [], wait)
            except (OSError, ValueError):
                return
            if ready:
                self._drain(conn)
            self._update(time.monotonic())
            self._send_due(conn, time.monotonic())
            with self._lock:
                injections, self._injections = self._injections, []
            for fn in injections:
                fn(conn)

    def _drain(self, conn: Any) -> None:
        for _ in range(500):
            try:
                msg = conn.recv_msg()
            except Exception:
                self.bad_messages += 1
                continue
            if msg is None:
                return
            try:
                self._handle(conn, msg)
            except Exception as e:
                self.bad_messages += 1
                logger.debug("fake rover could not handle %s: %s", msg, e)

    def _handle(self, conn: Any, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_messages += 1
            return
        now = time.monotonic()
        mygcs = int(self.params["SYSID_MYGCS"])
        thismav = int(self.params["SYSID_THISMAV"])
        with self._lock:
            if kind == "HEARTBEAT":
                if msg.get_srcSystem() == mygcs and msg.type == MAV_TYPE_GCS:
                    self._gcs_seen_at = now
                    self.gcs_heartbeats += 1
            elif kind == "RC_CHANNELS_OVERRIDE":
                values = [int(getattr(msg, f"chan{i}_raw")) for i in range(1, NUM_OVERRIDE_CHANNELS + 1)]
                self.received.append(ReceivedOverride(time.perf_counter(), msg.get_srcSystem(), values))
                if msg.get_srcSystem() != mygcs or msg.target_system != thismav:
                    return  # ArduPilot: "Only accept control from our gcs"
                for i, v in enumerate(values):
                    if i < 8:
                        if v != IGNORE:
                            self._set_override(i, v, now)
                    elif v not in (RELEASE_LOW, IGNORE):
                        self._set_override(i, 0 if v == RELEASE_HIGH else v, now)
            elif kind == "COMMAND_LONG":
                if msg.target_system == thismav:
                    self._command(conn, msg)
            elif (
                kind == "SET_MODE"
                and msg.target_system == thismav
                and msg.custom_mode in ROVER_MODES.values()
            ):
                self.mode = int(msg.custom_mode)

    def _set_override(self, i: int, value: int, now: float) -> None:
        if float(self.params["RC_OVERRIDE_TIME"]) == 0:
            return
        self._override[i] = value
        self._override_at[i] = now

    def _command(self, conn: Any, msg: Any) -> None:
        result = MAV_RESULT_ACCEPTED
        if msg.command == MAV_CMD_DO_SET_MODE:
            if int(msg.param2) in ROVER_MODES.values():
                self.mode = int(msg.param2)
            else:
                result = MAV_RESULT_DENIED
        elif msg.command == MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5 and self.failsafe_gcs:
                result = MAV_RESULT_DENIED
            else:
                self.armed = msg.param1 >= 0.5
        elif msg.command == MAV_CMD_SET_MESSAGE_INTERVAL:
            names = {v: k for k, v in MSG_ID.items()}
            name = names.get(int(msg.param1))
            if name in self._intervals and msg.param2 > 0:
                self._intervals[name] = msg.param2 / 1e6
                self._next_send[name] = 0.0
            elif name not in self._intervals:
                result = MAV_RESULT_UNSUPPORTED
        else:
            result = MAV_RESULT_UNSUPPORTED
        conn.mav.command_ack_send(msg.command, result)

    def _update(self, now: float) -> None:
        with self._lock:
            if self.params["FS_GCS_ENABLE"] and self._gcs_seen_at is not None:
                lost = now - self._gcs_seen_at >= float(self.params["FS_GCS_TIMEOUT"])
                if not lost:
                    self._fs_event_since = None
                    self.failsafe_gcs = False
                elif self._fs_event_since is None:
                    self._fs_event_since = now
                elif not self.failsafe_gcs and now - self._fs_event_since > float(self.params["FS_TIMEOUT"]):
                    self.failsafe_gcs = True
                    self._override = [0] * NUM_OVERRIDE_CHANNELS  # failsafes clear overrides
                    action = int(self.params["FS_ACTION"])
                    if action in (1, 3):
                        self.mode = ROVER_MODES["RTL"]
                    elif action in (2, 4):
                        self.mode = ROVER_MODES["HOLD"]
                    self.log.append(f"GCS failsafe: action {action}")
                    logger.warning("fake rover: GCS failsafe, overrides cleared, mode %d", self.mode)
        # Speed: first-order response to the throttle output.
        thr = self.servo_outputs(now)[2]
        target = (thr - 1500) / 500.0 * self.max_speed
        alpha = min(1.0, self.tick / self.speed_tau_s)
        self.speed += alpha * (target - self.speed)

    def _send_due(self, conn: Any, now: float) -> None:
        mav = conn.mav
        t_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        for name, interval in self._intervals.items():
            if now < self._next_send[name]:
                continue
            self._next_send[name] = now + interval
            try:
                if name == "HEARTBEAT":
                    if not self.send_heartbeat:
                        continue
                    base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                        MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                    )
                    status = MAV_STATE_CRITICAL if self.failsafe_gcs else MAV_STATE_ACTIVE
                    mav.heartbeat_send(
                        MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status
                    )
                elif name == "RC_CHANNELS":
                    rc = self.rc_in(now)
                    count = max((i + 1 for i, v in enumerate(rc) if v), default=0)
                    mav.rc_channels_send(t_ms, count, *rc, 255)
                elif name == "SERVO_OUTPUT_RAW":
                    mav.servo_output_raw_send((t_ms * 1000) & 0xFFFFFFFF, 0, *self.servo_outputs(now))
                elif name == "VFR_HUD":
                    thr = self.servo_outputs(now)[2]
                    percent = round(abs(thr - 1500) / 5.0)
                    mav.vfr_hud_send(0.0, abs(self.speed), 0, percent, 0.0, 0.0)
            except OSError:
                pass  # no client yet


def _sticks_script(kind: str) -> Callable[[float], dict[int, int]] | None:
    """Scripted transmitter for demos: `sine` weaves the steering stick (copied on channel 2)."""
    if kind == "none":
        return None
    if kind == "sine":

        def script(t: float) -> dict[int, int]:
            steer = round(1500 + 300 * math.sin(2 * math.pi * t / 4.0))
            return {1: steer, 2: steer, 3: 1600, 4: 1600}

        return script
    raise ValueError(f"unknown --sticks={kind!r}: expected none or sine")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lerobot-cil fake-autopilot",
        description="A simulated ArduPilot Rover on MAVLink/UDP for the traxxas robot and traxxas_rc teleop.",
    )
    parser.add_argument("--url", default="udpin:127.0.0.1:14551", help="pymavlink URL to serve on")
    parser.add_argument("--sticks", default="none", help="scripted transmitter: none or sine")
    parser.add_argument("--command_switch", type=int, default=1500, help="pulse on channel 5 (µs)")
    parser.add_argument("--follow_switch", type=int, default=1000, help="pulse on channel 6 (µs)")
    parser.add_argument("--fs_gcs_enable", type=int, default=0, help="FS_GCS_ENABLE")
    parser.add_argument("--rc_override_time", type=float, default=3.0, help="RC_OVERRIDE_TIME (s)")
    add_bool_flag(parser, "--disarmed", help="start disarmed")
    parser.add_argument(
        "--duration_s", type=float, default=0.0, help="stop after this long (0: run until ^C)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    rover = FakeRover(
        url=args.url,
        params={"FS_GCS_ENABLE": args.fs_gcs_enable, "RC_OVERRIDE_TIME": args.rc_override_time},
        radio={5: args.command_switch, 6: args.follow_switch},
        radio_script=_sticks_script(args.sticks),
        armed=not args.disarmed,
    )
    try:
        rover.start()
    except OSError as e:
        print(f"cannot serve on {args.url}: {e}")
        return 2
    hint = args.url.replace("udpin:", "udpout:", 1) if args.url.startswith("udpin:") else "a matching URL"
    print(f"fake ArduPilot Rover on {args.url} (pid {os.getpid()}): connect with --robot.mavlink_url={hint}")
    start = time.monotonic()
    try:
        while args.duration_s <= 0 or time.monotonic() - start < args.duration_s:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        rover.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
