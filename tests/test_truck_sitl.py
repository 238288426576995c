"""The truck's safety promises against a real ArduPilot Rover (SITL, `make test-sitl`).

Each test starts ArduPilot's own Rover firmware (software-in-the-loop) in a fresh folder with
ArduPilot's SITL defaults plus hardware/ardupilot/rover.param, connects `traxxas` to its TELEM2
(SERIAL2) over TCP, drives the simulated transmitter through SITL's RC input and watches what
ArduPilot itself reports (RC_CHANNELS, SERVO_OUTPUT_RAW, HEARTBEAT, STATUSTEXT) on SERIAL0.
Bounds are generous: SITL reports RC_CHANNELS at 40 Hz at most and the machine may be loaded.
"""

import logging
import math
import threading
import time
from contextlib import contextmanager

import pytest

from lerobot_cil.truck import safety
from lerobot_cil.truck.config_traxxas import TraxxasRobotConfig
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig
from lerobot_cil.truck.fake_autopilot import read_param_file
from lerobot_cil.truck.mavlink_link import import_mavutil
from lerobot_cil.truck.sitl import SITL_RADIO, Sitl, sitl_binary
from lerobot_cil.truck.testing import ROVER_PARAM_FILE, wait_until
from lerobot_cil.truck.traxxas import LinkFault, OverridesIgnored, TraxxasRobot, TruckSetupError
from lerobot_cil.truck.traxxas_rc import TraxxasRC

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(
        sitl_binary() is None,
        reason="no ArduPilot Rover SITL: set ARDUPILOT_SITL_BIN or provide ../shared/ardupilot/bin/ardurover",
    ),
]

HOLD, MANUAL = 4, 0
STICK = 1560  # the driver's steering stick, a little right: a released channel shows it
SLACK_S = 0.3


@contextmanager
def truck(params: dict | None = None, mode_switch: int = 1800, arm: bool = True):
    """A SITL rover with rover.param loaded, the engage switch up, sticks centred but channel 1
    at STICK, the mode switch at `mode_switch`."""
    radio = list(SITL_RADIO)
    radio[0], radio[6], radio[7] = STICK, 2000, mode_switch
    with Sitl(
        params={"ARMING_CHECK": 0, **(params or {})}, param_files=(ROVER_PARAM_FILE,), radio=radio
    ) as sitl:
        if arm:
            sitl.force_arm()
        yield sitl


def robot_for(sitl: Sitl, **overrides) -> TraxxasRobot:
    cfg = dict(mavlink_url=sitl.companion_url, cameras={}, connect_timeout_s=10.0)
    return TraxxasRobot(TraxxasRobotConfig(**{**cfg, **overrides}))


@contextmanager
def connected(sitl: Sitl, **overrides):
    """A connected robot, disconnected (neutral, then release) whatever happens."""
    robot = robot_for(sitl, **overrides)
    robot.connect()
    try:
        yield robot
    finally:
        robot.disconnect()


def drive(robot: TraxxasRobot, seconds: float, action: dict) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        robot.send_action(action)
        time.sleep(0.02)


def rc(sitl: Sitl, channel: int) -> int:
    return sitl.state().rc_channels[channel - 1]


def servo(sitl: Sitl, output: int) -> int:
    return sitl.state().servo_outputs[output - 1]


def assert_radio_failsafe_holds(sitl: Sitl) -> None:
    """ArduPilot announces "Radio Failsafe" and holds, within 0.5 s without input, FS_TIMEOUT
    (1.5 s) and a second of slack. The STATUSTEXT leaves through a queue, the HEARTBEAT on its
    own schedule: either may arrive first, so both are waited for."""
    assert sitl.wait(
        lambda s: s.custom_mode == HOLD and any(t == "Radio Failsafe" for _, _, t in s.statustexts),
        0.5 + 1.5 + 1.0,
    ), (sitl.state().custom_mode, sitl.statustexts()[-5:])


def test_rover_param_loads_into_arduPilot_as_written():
    """Every name in hardware/ardupilot/rover.param exists in Rover 4.7 and takes its value; and
    INITIAL_MODE HOLD lasts only until the receiver is heard (the switch then sets the mode)."""
    wanted = read_param_file(ROVER_PARAM_FILE)
    with Sitl(param_files=(ROVER_PARAM_FILE,), radio=list(SITL_RADIO)) as sitl:
        got = {name: sitl.get_param(name, timeout_s=1.0) for name in wanted}
        unknown = [n for n, v in got.items() if v is None]
        assert not unknown, f"rover.param names Rover 4.7 does not know: {unknown}"
        differ = {n: (got[n], v) for n, v in wanted.items() if not math.isclose(got[n], v, abs_tol=1e-4)}
        # A defaults file is read before ArduPilot creates its MAVLink ports, whose MAVn_*
        # parameters (AP_SUBGROUPVARPTR in GCS.cpp) are then loaded from storage only: on the
        # truck a ground station's "load from file" (PARAM_SET, saved) sets them, as here.
        assert set(differ) <= {"MAV3_EXTRA1"}, differ
        for name in differ:
            sitl.set_param(name, wanted[name])
            assert sitl.get_param(name) == pytest.approx(wanted[name])
        assert sitl.wait(lambda s: s.custom_mode == MANUAL, 5.0)  # booted with the switch at MANUAL


def test_drive_watchdog_and_release_with_the_driver_read_on_the_stick_copies():
    with truck() as sitl:
        teleop = TraxxasRC(TraxxasRCConfig(mavlink_url=sitl.companion_url, connect_timeout_s=10.0))
        teleop.connect()  # the stock CLIs connect the teleoperator first: one shared link
        robot = robot_for(sitl)
        robot.connect()
        try:
            drive(robot, 0.6, {"steering.pos": 0.6, "throttle.pos": 0.3})
            assert sitl.wait(lambda s: s.rc_channels[0] == 1800 and s.rc_channels[2] == 1650, 1.0)
            assert servo(sitl, 1) > 1700 and servo(sitl, 3) > 1600  # MANUAL: ArduPilot drives it out
            sitl.transmitter.set(2, 1700)  # the driver's stick, on the copy nobody overrides
            assert wait_until(lambda: teleop.get_action()["steering.pos"] == pytest.approx(0.4), 1.0)
            assert rc(sitl, 1) == 1800  # channel 1 still shows our override
            drive(robot, 0.3, {"steering.pos": -0.6, "throttle.pos": 0.0})
            assert sitl.wait(lambda s: s.rc_channels[0] == 1200, 1.0)
            assert servo(sitl, 1) < 1300
            # The watchdog: no new action -> neutral, then released to the transmitter.
            stopped = time.monotonic()
            assert sitl.wait(lambda s: s.rc_channels[0] == 1500, robot.config.watchdog_s + SLACK_S)
            neutral = time.monotonic() - stopped
            assert sitl.wait(lambda s: s.rc_channels[0] == STICK, robot.config.safe_neutral_s + SLACK_S)
            assert neutral >= robot.config.watchdog_s - 0.05
            # NaN: neutral at once.
            drive(robot, 0.3, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert sitl.wait(lambda s: s.rc_channels[0] == 1800, 1.0)
            t = time.monotonic()
            robot.send_action({"steering.pos": math.nan, "throttle.pos": 0.0})
            assert sitl.wait(lambda s: s.rc_channels[0] == 1500, 0.1 + SLACK_S)
            assert time.monotonic() - t < robot.config.watchdog_s  # not the watchdog's doing
        finally:
            robot.disconnect()
            teleop.disconnect()
        assert sitl.wait(lambda s: s.rc_channels[0] == STICK, 0.5)


def test_a_hung_companion_a_clean_exit_and_a_ground_station_on_the_gcs_sysid():
    """RC_OVERRIDE_TIME gives the transmitter back 0.5 s after a hang; 3.5 s after the companion
    stops (hang or clean exit) the GCS failsafe holds; a ground station's HEARTBEAT on the GCS
    sysid keeps ArduPilot from noticing."""
    with truck() as sitl:
        robot = robot_for(sitl)
        robot.connect()
        drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.2})
        assert sitl.wait(lambda s: s.rc_channels[0] == 1800, 1.0)
        robot.link._stop.set()  # the I/O thread stops dead: no release, no heartbeat
        t = time.monotonic()
        assert sitl.wait(lambda s: s.rc_channels[0] == STICK, 0.5 + SLACK_S)
        assert time.monotonic() - t > 0.3  # ArduPilot's expiry, not a release from us
        assert sitl.wait(lambda s: s.custom_mode == HOLD, 2.0 + 1.5 + 1.0)
        assert time.monotonic() - t > 3.0
        robot.disconnect()
        sitl.transmitter.set(8, 1000)  # the driver flips HOLD and back to MANUAL...
        time.sleep(0.5)  # ...holding each position past ArduPilot's 0.2 s debounce
        sitl.transmitter.set(8, 1800)
        assert sitl.wait(lambda s: s.custom_mode == MANUAL, 1.0)
        # A ground station on sysid 255 (Mission Planner's default) on another port.
        mavutil = import_mavutil()
        ground = mavutil.mavlink_connection(sitl.serial1_url, source_system=255, source_component=190)
        beating = threading.Event()
        beating.set()

        def beat() -> None:
            while beating.is_set():
                ground.mav.heartbeat_send(6, 8, 0, 0, 4)
                time.sleep(0.2)

        beater = threading.Thread(target=beat)
        beater.start()
        try:
            robot = robot_for(sitl)
            robot.connect()
            drive(robot, 0.5, {"steering.pos": 0.2, "throttle.pos": 0.0})
            # ArduPilot forwards it to TELEM2: the companion can tell (truck-check does).
            assert (255, 190) in robot.link.state().gcs_peers
            robot.disconnect()  # a clean exit
            time.sleep(5.0)
            assert sitl.state().custom_mode == MANUAL  # masked: no GCS failsafe
        finally:
            beating.clear()
            beater.join(1.0)
            ground.close()
        t = time.monotonic()
        assert sitl.wait(lambda s: s.custom_mode == HOLD, 2.0 + 1.5 + 1.0)  # it stops too: HOLD
        assert time.monotonic() - t > 3.0


def test_connect_refuses_hold_and_the_mode_switch_stops_and_disengages():
    with truck(mode_switch=1000) as sitl:  # the switch at HOLD (MODE1)
        assert sitl.wait(lambda s: s.custom_mode == HOLD, 5.0)
        with pytest.raises(TruckSetupError, match=r"position 1, which selects MODE1 = HOLD, not MANUAL"):
            robot_for(sitl).connect()
        assert sitl.state().custom_mode == HOLD  # untouched
        sitl.transmitter.set(8, 1800)
        assert sitl.wait(lambda s: s.custom_mode == MANUAL, 1.0)
        with connected(sitl, watchdog_s=1.0) as robot:
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.3})
            assert servo(sitl, 3) > 1600
            sitl.transmitter.set(8, 1000)  # the kill switch, while the policy drives
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                robot.send_action({"steering.pos": 0.6, "throttle.pos": 0.3})
                time.sleep(0.02)
            state = sitl.state()
            assert state.custom_mode == HOLD and state.servo_outputs[2] == 1500  # wheels stopped
            assert state.rc_channels[0] == STICK  # and the companion let go
            assert robot.disengaged.startswith(safety.NOT_DRIVING_MODE)
            sitl.transmitter.set(8, 1800)
            assert sitl.wait(lambda s: s.custom_mode == MANUAL, 1.0)
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.3})
            assert rc(sitl, 1) == STICK  # MANUAL again, but not re-engaged
            sitl.transmitter.set(7, 1000)
            drive(robot, 0.2, {"steering.pos": 0.6, "throttle.pos": 0.3})
            sitl.transmitter.set(7, 2000)  # engage switch down and up: the driver hands back
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.3})
            assert rc(sitl, 1) == 1800


def test_a_gcs_sysid_mismatch_is_refused_and_ignored_overrides_are_detected():
    with truck(params={"MAV_GCS_SYSID": 254}) as sitl:
        with pytest.raises(TruckSetupError, match=r"only from MAV_GCS_SYSID=254, but --robot\.system_id=255"):
            robot_for(sitl).connect()
        sitl.set_param("MAV_GCS_SYSID", 255)
        with connected(sitl, watchdog_s=1.0) as robot:
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 1800
            sitl.set_param("MAV_GCS_SYSID", 254)  # from now on ArduPilot drops our overrides
            t = time.monotonic()
            with pytest.raises(OverridesIgnored, match="RC_CHANNELS reports ch1=1560, ch3=1500"):
                while time.monotonic() - t < 0.5 + robot.config.override_check_s + 1.0:
                    robot.send_action({"steering.pos": 0.6, "throttle.pos": 0.0})
                    time.sleep(0.02)
            assert time.monotonic() - t < 0.5 + robot.config.override_check_s + 0.5


def test_receiver_failsafe_and_rssi_reported_by_arduPilot(caplog):
    with truck() as sitl, connected(sitl, watchdog_s=1.0) as robot:
        drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.3})
        assert rc(sitl, 1) == 1800
        # The receiver's failsafe positions: throttle and its copy at 900 µs.
        sitl.transmitter.set(3, 900)
        sitl.transmitter.set(4, 900)
        t = time.monotonic()
        with caplog.at_level(logging.WARNING):
            end = t + 0.6
            while time.monotonic() < end:
                robot.send_action({"steering.pos": 0.6, "throttle.pos": 0.3})
                time.sleep(0.02)
        assert rc(sitl, 1) == STICK and robot.disengaged.startswith(safety.RECEIVER_FAILSAFE)
        assert "below FS_THR_VALUE 910" in caplog.text
        # Released, ArduPilot sees 900 µs on channel 3 itself: radio failsafe, HOLD.
        assert_radio_failsafe_holds(sitl)
    # SITL's receiver reports RSSI 0 once an RSSI source is set
    with truck(params={"RSSI_TYPE": 3}) as sitl, connected(sitl) as robot:
        drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
        assert rc(sitl, 1) == STICK and robot.disengaged == f"{safety.RECEIVER_FAILSAFE}: receiver RSSI 0"


def test_a_transmitter_that_dies_after_the_companion_let_go_trips_arduPilot_s_radio_failsafe():
    """ArduPilot counts a release as fresh RC input too. Once released the companion sends
    nothing, so a receiver that stops (SIM_RC_FAIL 1: no pulses) ends in the radio failsafe."""
    with truck() as sitl, connected(sitl) as robot:
        drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.3})
        assert rc(sitl, 1) == 1800
        # The policy stops: the watchdog's neutral, then the release, then nothing.
        cfg = robot.config
        assert sitl.wait(lambda s: s.rc_channels[0] == STICK, cfg.watchdog_s + cfg.safe_neutral_s + SLACK_S)
        time.sleep(safety.RELEASE_FOR_S + 0.1)
        sitl.set_param("SIM_RC_FAIL", 1)
        assert_radio_failsafe_holds(sitl)


def test_the_companion_cannot_arm_the_truck_through_its_steering_override_but_the_driver_can():
    """Rover arms from its steering input (ARMING_RUDDER, 2 by default) held past 0.89 of full
    lock at zero throttle for 3 s, and that input is the companion's override. Disarmed, the
    companion sends nothing: a policy steering hard right at a standstill arms nothing, while
    the driver's stick, which ArduPilot then reads, still arms it."""
    with truck(arm=False) as sitl:
        assert sitl.wait(lambda s: any(t == "ArduPilot Ready" for _, _, t in s.statustexts), 15.0)
        with connected(sitl, watchdog_s=1.0) as robot:
            drive(robot, 4.0, {"steering.pos": 1.0, "throttle.pos": 0.0})
            assert not sitl.state().armed, sitl.statustexts()[-5:]
            assert rc(sitl, 1) == STICK and robot.disengaged.startswith(safety.DISARMED)
            sitl.transmitter.set(1, 2000)  # the driver: full right (and its copy), throttle centred
            sitl.transmitter.set(2, 2000)
            assert sitl.wait(lambda s: s.armed, 3.0 + 2.0), sitl.statustexts()[-5:]
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 2000 and robot.interventions == 0  # the gesture is held: it waits
            sitl.transmitter.set(1, STICK)
            sitl.transmitter.set(2, 1500)
            drive(robot, 1.0, {"steering.pos": 0.6, "throttle.pos": 0.0})  # armed, sticks centred
            assert rc(sitl, 1) == 1800 and robot.interventions == 0


def test_a_policy_at_full_lock_at_a_standstill_does_not_disarm_the_truck():
    """ArduPilot times its stick gesture while armed too: full left at zero throttle for 3 s
    disarms. At zero throttle the companion's steering stays short of it (4000 of ±4500)."""
    with truck() as sitl, connected(sitl, watchdog_s=1.0) as robot:
        drive(robot, 3.0 + 0.8, {"steering.pos": -1.0, "throttle.pos": 0.0})
        assert rc(sitl, 1) == 1053, rc(sitl, 1)
        assert sitl.state().armed, sitl.statustexts()[-5:]
        drive(robot, 0.5, {"steering.pos": -1.0, "throttle.pos": 0.3})  # moving: full lock
        assert rc(sitl, 1) == 1000


def test_speed_from_the_wheel_encoder_without_gps():
    wheels = {"WENC_TYPE": 10, "WENC_POS_Y": 0.1, "WENC2_TYPE": 10, "WENC2_RADIUS": 0.08, "WENC2_POS_Y": -0.1}
    # speed_source auto: the encoder
    with truck(params={**wheels, "SIM_GPS1_ENABLE": 0}) as sitl, connected(sitl, watchdog_s=1.0) as robot:
        drive(robot, 4.0, {"steering.pos": 0.0, "throttle.pos": 0.5})
        speed = robot.get_observation()["speed.vel"]
        assert speed > 1.0, speed
        assert (sitl.state().groundspeed or 0.0) < 0.5 * speed  # no GPS: no groundspeed


def test_rc_telemetry_loss_heartbeat_loss_and_an_io_thread_failure_on_arduPilot():
    """ArduPilot itself stops the streams (MAV_CMD_SET_MESSAGE_INTERVAL -1 on the companion's
    port): the robot makes the truck safe, as ArduPilot then reports on its other port."""
    with truck() as sitl:
        with connected(sitl, watchdog_s=1.0) as robot:
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 1800
            robot.link.command_long(511, 65, -1)  # no more RC_CHANNELS on TELEM2
            t = time.monotonic()
            drive(
                robot, robot.config.rc_timeout_s + 0.3 + SLACK_S, {"steering.pos": 0.6, "throttle.pos": 0.0}
            )
            assert rc(sitl, 1) == STICK and robot.disengaged.startswith(safety.RC_LOST)
            robot.link.command_long(511, 65, 40000)  # back, and the driver hands back
            sitl.transmitter.set(7, 1000)
            drive(robot, 0.4, {"steering.pos": 0.6, "throttle.pos": 0.0})
            sitl.transmitter.set(7, 2000)
            drive(robot, 0.6, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 1800
            robot.link.command_long(511, 0, -1)  # no more HEARTBEAT on TELEM2
            t = time.monotonic()
            with pytest.raises(LinkFault, match="autopilot heartbeat lost"):
                drive(robot, robot.config.vehicle_timeout_s + 1.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert (
                robot.config.vehicle_timeout_s - 0.5
                < time.monotonic() - t
                < robot.config.vehicle_timeout_s + 1.5
            )
            assert sitl.wait(lambda s: s.rc_channels[0] == STICK, robot.config.safe_neutral_s + SLACK_S)
        with connected(sitl, watchdog_s=1.0) as robot:
            drive(robot, 0.5, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 1800

            def broken(*args, **kwargs):
                raise RuntimeError("a bug in the control tick")

            robot._supervisor.tick = broken
            robot.link.wake()
            assert sitl.wait(lambda s: s.rc_channels[0] == 1500, 0.1 + SLACK_S)  # neutral...
            assert sitl.wait(lambda s: s.rc_channels[0] == STICK, robot.config.safe_neutral_s + SLACK_S)
            with pytest.raises(LinkFault, match="I/O thread failed"):
                robot.send_action({"steering.pos": 0.6, "throttle.pos": 0.0})


def test_connect_refuses_a_switch_at_hold_a_trim_off_neutral_and_overrides_that_never_expire():
    """What the reviewer reproduced on ArduPilot: a ground station set MANUAL with the mode
    switch at HOLD; RC3_TRIM 1600 made the companion's 1500 µs "neutral" reverse (servo3 1465)."""
    with truck(mode_switch=1000) as sitl:
        assert sitl.wait(lambda s: s.custom_mode == HOLD, 5.0)
        sitl._send(lambda mav: mav.command_long_send(1, 1, 176, 0, 1, MANUAL, 0, 0, 0, 0, 0))
        assert sitl.wait(lambda s: s.custom_mode == MANUAL, 3.0)  # the switch still reads HOLD
        with pytest.raises(TruckSetupError, match=r"position 1, which selects MODE1 = HOLD, not MANUAL"):
            robot_for(sitl).connect()
        sitl.transmitter.set(8, 1800)
        time.sleep(0.5)
        for name, bad, good, message in (
            (
                "RC3_TRIM",
                1600,
                1500,
                r"outside ArduPilot's neutral 1570\.\.1630 \(RC3_TRIM 1600 ± RC3_DZ 30\)",
            ),
            ("RC_OVERRIDE_TIME", -1, 0.5, r"RC_OVERRIDE_TIME is -1 on the autopilot: it never lets"),
            ("RC_OPTIONS", 34, 32, r"RC_OPTIONS is 34, with bit 1 set: Ignore MAVLink Overrides"),
        ):
            sitl.set_param(name, bad)
            with pytest.raises(TruckSetupError, match=message):
                robot_for(sitl).connect()
            sitl.set_param(name, good)
        with connected(sitl) as robot:
            drive(robot, 0.3, {"steering.pos": 0.6, "throttle.pos": 0.0})
            assert rc(sitl, 1) == 1800


def test_an_autopilot_that_closes_the_tcp_link_is_a_link_fault_at_once_without_spinning():
    with truck() as sitl:
        robot = robot_for(sitl)
        robot.connect()
        try:
            drive(robot, 0.5, {"steering.pos": 0.3, "throttle.pos": 0.0})
            clock = time.pthread_getcpuclockid(robot.link._thread.ident)  # the I/O thread's CPU time
            sitl.process.kill()
            t, cpu = time.monotonic(), time.clock_gettime(clock)
            with pytest.raises(LinkFault, match="the autopilot closed the TCP connection"):
                drive(robot, 2.0, {"steering.pos": 0.3, "throttle.pos": 0.0})
            assert time.monotonic() - t < 0.5
            time.sleep(1.0)
            assert time.clock_gettime(clock) - cpu < 0.3  # it does not spin on the dead socket
        finally:
            robot.disconnect()
