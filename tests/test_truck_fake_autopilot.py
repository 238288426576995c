"""The simulated autopilot behaves like ArduPilot Rover where the truck depends on it.

Driven by a bare pymavlink client over real UDP on loopback, as a GCS would drive ArduPilot.
The same behaviours are checked against the real ArduPilot in tests/test_truck_sitl.py.
"""

import time

import pytest

from lerobot_cil.truck import fake_autopilot
from lerobot_cil.truck.fake_autopilot import FakeRover, read_param_file
from lerobot_cil.truck.mavlink_link import import_mavutil
from lerobot_cil.truck.pwm import RUDDER_GESTURE_S
from lerobot_cil.truck.testing import ROVER_PARAM_FILE, wait_until

mavutil = import_mavutil()
IGNORE_8 = [65535] * 8
ZERO_10 = [0] * 10
HOLD, MANUAL, AUTO = 4, 0, 10


class Client:
    def __init__(self, port: int, sysid: int = 255, heartbeat: bool = True):
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=191
        )
        if heartbeat:
            self.heartbeat()

    def heartbeat(self, mav_type: int = 6) -> None:
        self.conn.mav.heartbeat_send(mav_type, 8, 0, 0, 4)

    def override(self, values: list[int], target: int = 1) -> None:
        self.conn.mav.rc_channels_override_send(target, 1, *values)

    def recv(self, kind: str, timeout: float = 2.0):
        return self.conn.recv_match(type=kind, blocking=True, timeout=timeout)

    def param(self, name: str, timeout: float = 1.0):
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.recv("PARAM_VALUE", timeout=0.2)
            if msg is not None and msg.param_id == name:
                return msg.param_value
        return None

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def rover():
    with FakeRover(radio={1: 1500, 2: 1500, 3: 1500, 4: 1500, 9: 1500}, heartbeat_s=0.2) as r:
        yield r


@pytest.fixture
def client(rover):
    c = Client(rover.port)
    yield c
    c.close()


def test_override_release_and_ignore_on_channels_1_to_8(rover, client):
    client.override([1800, 65535, 1200, 65535, 65535, 65535, 65535, 65535, *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
    assert rover.rc_in()[:4] == [1800, 1500, 1200, 1500]
    client.override([65535, 65535, 0, *IGNORE_8[3:], *ZERO_10])  # ch1 ignored (kept), ch3 released
    assert wait_until(lambda: rover.overridden() == [1], 1.0)
    assert rover.rc_in()[:4] == [1800, 1500, 1500, 1500]


def test_channels_9_to_16_release_with_65534_and_17_18_are_ignored(rover, client):
    client.override([*IGNORE_8, 1900, *([0] * 9)])
    assert wait_until(lambda: rover.overridden() == [9], 1.0)
    client.override([*IGNORE_8, 0, *([0] * 9)])  # 0 is "ignore" above channel 8
    time.sleep(0.1)
    assert rover.overridden() == [9]
    client.override([*IGNORE_8, 65534, *([0] * 9)])
    assert wait_until(lambda: rover.overridden() == [], 1.0)
    client.override([*IGNORE_8, *([0] * 8), 1700, 1700])  # ArduPilot has 16 RC channels
    time.sleep(0.1)
    assert rover.overridden() == []


def test_overrides_expire_after_rc_override_time():
    with FakeRover(params={"RC_OVERRIDE_TIME": 0.3}, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.override([1700, *IGNORE_8[1:], *ZERO_10])
        assert wait_until(lambda: rover.overridden() == [1], 1.0)
        assert wait_until(lambda: rover.overridden() == [], 1.0)  # nothing re-sent: expired
        client.close()


def test_only_the_gcs_sysid_may_override_and_only_this_vehicle(rover):
    stranger = Client(rover.port, sysid=42)
    stranger.override([1900, *IGNORE_8[1:], *ZERO_10])
    assert wait_until(lambda: len(rover.received) >= 1, 1.0)
    time.sleep(0.05)
    assert rover.overridden() == []
    stranger.close()
    gcs = Client(rover.port)
    gcs.override([1900, *IGNORE_8[1:], *ZERO_10], target=7)  # addressed to another vehicle
    time.sleep(0.1)
    assert rover.overridden() == []
    gcs.override([1900, *IGNORE_8[1:], *ZERO_10], target=0)  # broadcast: ArduPilot takes it
    assert wait_until(lambda: rover.overridden() == [1], 1.0)
    gcs.close()


def test_a_gcs_sysid_range_with_mav_gcs_sysid_hi():
    with FakeRover(params={"MAV_GCS_SYSID": 250, "MAV_GCS_SYSID_HI": 255}, heartbeat_s=0.2) as rover:
        client = Client(rover.port, sysid=252)
        client.override([1900, *IGNORE_8[1:], *ZERO_10])
        assert wait_until(lambda: rover.overridden() == [1], 1.0)
        client.close()


def test_rc_channels_report_the_override_and_servo_outputs_follow(rover, client):
    client.conn.mav.command_long_send(1, 1, 511, 0, 65, 20000, 0, 0, 0, 0, 0)  # RC_CHANNELS at 50 Hz
    assert client.recv("COMMAND_ACK").result == 0
    client.override([1750, 65535, 1650, *IGNORE_8[3:], *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
    msg = client.recv("RC_CHANNELS")
    while msg is not None and msg.chan1_raw != 1750:
        msg = client.recv("RC_CHANNELS")
    assert msg is not None and (msg.chan1_raw, msg.chan2_raw, msg.chan3_raw) == (1750, 1500, 1650)
    assert msg.chancount == 16 and msg.rssi == 255  # channel 9 set; RSSI_TYPE 0: "unknown"
    servo = client.recv("SERVO_OUTPUT_RAW")
    while servo is not None and servo.servo3_raw != 1650:
        servo = client.recv("SERVO_OUTPUT_RAW")
    assert servo is not None and servo.servo1_raw == 1750
    assert wait_until(lambda: rover.speed > 1.0, 2.0)  # throttle 0.3 * 8 m/s settles at 2.4 m/s
    hud = client.recv("VFR_HUD")
    assert hud is not None and hud.groundspeed > 0.5


def test_modes_and_arming_by_command(rover, client):
    client.conn.mav.command_long_send(1, 1, 176, 0, 1, HOLD, 0, 0, 0, 0, 0)  # DO_SET_MODE HOLD
    assert client.recv("COMMAND_ACK").result == 0
    client.override([1800, 65535, 1900, *IGNORE_8[3:], *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
    assert rover.servo_outputs()[2] == 1500  # HOLD: no throttle whatever the input
    client.conn.mav.command_long_send(1, 1, 176, 0, 1, MANUAL, 0, 0, 0, 0, 0)
    client.recv("COMMAND_ACK")
    assert rover.servo_outputs()[2] == 1900
    client.conn.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm
    client.recv("COMMAND_ACK")
    assert not rover.armed and rover.servo_outputs()[2] == 1500
    hb = client.recv("HEARTBEAT")
    assert hb is not None and not hb.base_mode & 128 and hb.custom_mode == MANUAL


def test_arming_and_disarming_from_the_steering_input_as_rover_does():
    """RC_Channels::rudder_arm_disarm_check, on a rover that is not started (its clock is ours):
    steering beyond 4000 of ±4500 (RC1: 1948 µs, past the 30 µs dead zone) at zero throttle
    for 3 s arms; full left for 3 s disarms (ARMING_RUDDER 2) with the motors idle."""
    rover = FakeRover(radio={1: 1500, 3: 1500, 8: 1800}, armed=False, mode="MANUAL")

    def hold(ch1: int, ch3: int, seconds: float, t0: float) -> float:
        rover.set_radio(1, ch1)
        rover.set_radio(3, ch3)
        t = t0
        while t <= t0 + seconds:
            rover.rc_in(now=t)
            t += 0.02
        return t

    t = hold(2000, 1540, 3.5, 0.0)  # throttle not at zero: no arming
    assert not rover.armed
    t = hold(1947, 1500, 3.5, t)  # 3992 of 4500: not far enough
    assert not rover.armed
    t = hold(1948, 1500, 2.9, t)
    assert not rover.armed
    t = hold(1948, 1500, 0.2, t)
    assert rover.armed and rover.log[-1] == "Throttle armed"
    t = hold(1000, 1700, 3.5, t)  # full left while driving: no disarm
    assert rover.armed
    t = hold(1000, 1500, 3.1, t)
    assert not rover.armed and rover.log[-1] == "Throttle disarmed"
    rover.mode = AUTO
    t = hold(2000, 1500, 3.5, t)  # not from a mode that drives itself
    assert not rover.armed
    rover.mode = HOLD
    t = hold(2000, 1500, 3.5, t)  # HOLD is no autopilot mode
    assert rover.armed
    rover.set_param("ARMING_RUDDER", 1)  # arming only
    t = hold(1000, 1500, 3.5, t)
    assert rover.armed
    rover.set_armed(False)
    rover.set_radio(4, 1540)  # the lateral input (the throttle stick's copy) off neutral
    t = hold(2000, 1500, 3.5, t)
    assert not rover.armed and rover.log[-1] == "Arm: Yaw (RC4) is not neutral"
    rover.set_param("ARMING_CHECK", 0)
    hold(2000, 1500, 3.5, t)
    assert rover.armed


def test_arming_by_command_is_refused_off_neutral_or_in_radio_failsafe_unless_forced():
    with FakeRover(radio={1: 1500, 3: 1500, 4: 1500, 8: 1800}, armed=False, mode="MANUAL") as rover:
        c = Client(rover.port)
        try:

            def arm(force: bool = False) -> int:
                c.conn.mav.command_long_send(1, 1, 400, 0, 1, 21196 if force else 0, 0, 0, 0, 0, 0)
                return c.recv("COMMAND_ACK").result

            c.override([1700, *IGNORE_8[1:], *ZERO_10])  # the companion steering
            # Until the autopilot's next loop reads it, the override is stored but not its input
            # (RC_Channels::read_input, as ArduPilot): wait for the input, not the store.
            assert wait_until(lambda: rover.overridden() == [1] and rover.rc_in()[0] == 1700, 1.0)
            assert arm() == 4 and rover.log[-1] == "Arm: Roll (RC1) is not neutral"  # MAV_RESULT_FAILED
            c.override([0, *IGNORE_8[1:], *ZERO_10])
            assert wait_until(lambda: rover.overridden() == [] and rover.rc_in()[0] == 1500, 1.0)
            rover.radio_lost = True  # no input for 0.5 s refuses arming, before FS_TIMEOUT (1.5 s)
            time.sleep(fake_autopilot.RADIO_TIMEOUT_S + 0.2)
            assert not rover.failsafe and arm() == 4
            assert rover.log[-1] == "Arm: Radio failsafe on" and not rover.armed
            assert arm(force=True) == 0 and rover.armed
        finally:
            c.close()


def test_a_steering_override_arms_a_disarmed_rover_too():
    """The arming channel is the steering input, which is the override while one is active."""
    with FakeRover(radio={1: 1500, 3: 1500, 8: 1800}, armed=False, mode="MANUAL", heartbeat_s=0.2) as rover:
        c = Client(rover.port)
        try:
            end = time.monotonic() + RUDDER_GESTURE_S + 0.5
            while time.monotonic() < end and not rover.armed:
                c.override([2000, 65535, 1500, *IGNORE_8[3:], *ZERO_10])
                time.sleep(0.02)
            assert rover.armed
        finally:
            c.close()


def test_the_mode_switch_acts_only_when_it_moves():
    params = read_param_file(ROVER_PARAM_FILE)  # MODE1 HOLD, MODE4/MODE6 MANUAL on channel 8
    with FakeRover(params=params, radio={8: 1000}, mode="HOLD", heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        rover.set_radio(8, 1800)
        assert wait_until(lambda: rover.mode == MANUAL, 1.0)  # switch moved: MANUAL
        client.conn.mav.command_long_send(1, 1, 176, 0, 1, HOLD, 0, 0, 0, 0, 0)
        assert wait_until(lambda: rover.mode == HOLD, 1.0)
        time.sleep(0.4)
        assert rover.mode == HOLD  # the switch still reads MANUAL, but it has not moved
        rover.set_radio(8, 1000)
        time.sleep(0.1)
        rover.set_radio(8, 1800)  # a flick shorter than the 200 ms debounce...
        time.sleep(0.1)
        assert rover.mode == HOLD  # ...is no switch change
        client.conn.mav.command_long_send(1, 1, 176, 0, 1, MANUAL, 0, 0, 0, 0, 0)
        assert wait_until(lambda: rover.mode == MANUAL, 1.0)
        rover.set_radio(8, 1000)  # the driver's kill position works from any mode set over MAVLink
        assert wait_until(lambda: rover.mode == HOLD, 1.0)
        client.close()


def test_gcs_failsafe_holds_and_clears_overrides():
    params = {"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 0.3, "FS_TIMEOUT": 0.2, "RC_OVERRIDE_TIME": -1}
    with FakeRover(params=params, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.override([1800, 65535, 1700, *IGNORE_8[3:], *ZERO_10])
        assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
        assert not rover.failsafe_gcs  # heartbeat and override seen; then nothing more
        assert wait_until(lambda: rover.failsafe_gcs, 2.0)
        assert rover.overridden() == [] and rover.mode == HOLD
        assert "Radio Failsafe" in rover.log  # ArduPilot words it after the check that fires first
        client.close()


def test_any_heartbeat_or_override_from_the_gcs_sysid_keeps_the_gcs_failsafe_quiet():
    """ArduPilot counts any HEARTBEAT from MAV_GCS_SYSID, whatever its component and type, and
    every override, as the GCS seen: a ground station on that sysid masks a dead companion."""
    params = {"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 0.3, "FS_TIMEOUT": 0.2, "RC_OVERRIDE_TIME": -1}
    with FakeRover(params=params, heartbeat_s=0.2) as rover:
        companion = Client(rover.port, heartbeat=False)
        companion.override([1800, *IGNORE_8[1:], *ZERO_10])  # overrides only, no heartbeat
        ground_station = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{rover.port}", source_system=255, source_component=190
        )
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # the companion keeps overriding: no failsafe
            companion.override([1800, *IGNORE_8[1:], *ZERO_10])
            time.sleep(0.05)
        assert not rover.failsafe_gcs
        end = time.monotonic() + 1.0  # the companion dies; a ground station's heartbeat goes on
        while time.monotonic() < end:
            ground_station.mav.heartbeat_send(1, 8, 0, 0, 4)  # not even MAV_TYPE_GCS
            time.sleep(0.1)
        assert not rover.failsafe_gcs
        assert wait_until(lambda: rover.failsafe_gcs, 1.5)  # both silent: failsafe
        companion.close()
        ground_station.close()


def test_no_failsafe_action_in_hold():
    params = {"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 0.2, "FS_TIMEOUT": 0.1, "RC_OVERRIDE_TIME": -1}
    with FakeRover(params=params, mode="HOLD", heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.override([1800, *IGNORE_8[1:], *ZERO_10])
        time.sleep(0.8)
        assert not rover.failsafe_gcs and rover.overridden() == [1]  # overrides kept in HOLD
        rover.set_param("FS_OPTIONS", 1)  # "failsafe enabled in Hold"
        assert wait_until(lambda: rover.failsafe_gcs and rover.overridden() == [], 1.0)
        client.close()


def test_a_lost_transmitter_is_masked_while_the_throttle_is_overridden(rover, client):
    """No pulses from the receiver: RC_CHANNELS keeps the last values, and while overrides keep
    coming ArduPilot sees fresh RC input and no radio failsafe. Only when they stop does it."""
    rover.set_param("FS_TIMEOUT", 0.2)
    rover.set_radio(4, 1700)
    assert wait_until(lambda: rover.rc_in()[3] == 1700, 1.0)
    rover.radio_lost = True
    rover.set_radio(4, 1500)  # what the transmitter would send now never arrives
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        client.override([1600, 65535, 1600, *IGNORE_8[3:], *ZERO_10])
        time.sleep(0.02)
    assert rover.rc_in()[:4] == [1600, 1500, 1600, 1700] and not rover.failsafe_radio
    assert wait_until(lambda: rover.failsafe_radio and rover.mode == HOLD, 0.5 + 0.2 + 0.5)
    assert rover.rc_in()[3] == 1700  # frozen


def test_a_release_counts_as_fresh_rc_input_too(rover, client):
    """RC_Channel::set_override marks new input whatever the value, 0 (release) included: a
    companion that keeps releasing hides a dead receiver as well as one that overrides."""
    rover.set_param("FS_TIMEOUT", 0.2)
    assert wait_until(lambda: rover.rc_in()[0] == 1500, 1.0)  # the receiver is heard
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        client.override([0, 65535, 0, *IGNORE_8[3:], *ZERO_10])
        rover.radio_lost = True  # from the first release on
        time.sleep(0.02)
    assert not rover.failsafe_radio and rover.overridden() == []
    assert wait_until(lambda: rover.failsafe_radio and rover.mode == HOLD, 0.5 + 0.2 + 0.5)


def test_parameters_by_name_as_arduPilot_4_7_and_older():
    with FakeRover(params={"MAV_GCS_SYSID": 254}, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        assert client.param("MAV_GCS_SYSID") == 254
        assert client.param("SYSID_MYGCS", timeout=0.5) is None  # 4.7 does not know the old name
        client.conn.mav.param_set_send(1, 1, b"RC_OVERRIDE_TIME", 0.5, 9)
        assert wait_until(lambda: rover.params["RC_OVERRIDE_TIME"] == 0.5, 1.0)
        client.close()
    with FakeRover(firmware=(4, 5, 7), heartbeat_s=0.2) as old:
        client = Client(old.port)
        assert client.param("SYSID_MYGCS") == 255 and client.param("MAV_GCS_SYSID", timeout=0.5) is None
        client.conn.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)  # AUTOPILOT_VERSION
        version = client.recv("AUTOPILOT_VERSION")
        assert version is not None and version.flight_sw_version >> 16 == (4 << 8) | 5
        assert version.capabilities & 0x2000  # MAVLink 2
        client.close()


def test_wheel_distance_rides_the_extra1_stream_set_at_boot_or_by_request_data_stream():
    with FakeRover(params={"WENC_TYPE": 1}, heartbeat_s=0.2) as rover:  # MAV3_EXTRA1 1 Hz at boot
        client = Client(rover.port)

        def rate() -> float:
            client.recv("WHEEL_DISTANCE")
            start, count = time.monotonic(), 0
            while time.monotonic() - start < 2.0:
                count += client.recv("WHEEL_DISTANCE", timeout=1.2) is not None
            return count / (time.monotonic() - start)

        # 1 Hz against 10 Hz nominal, with margins wide enough for a loaded 2-core machine
        client.conn.mav.param_set_send(1, 1, b"MAV3_EXTRA1", 10, 9)
        assert client.recv("PARAM_VALUE").param_value == 10
        assert rate() < 2.5  # a changed stream rate waits for a reboot, as in ArduPilot
        client.conn.mav.request_data_stream_send(1, 1, 10, 10, 1)  # MAV_DATA_STREAM_EXTRA1
        assert rate() > 3.5
        client.close()


def test_speed_needs_a_gps_and_a_wheel_encoder_reports_distance():
    with FakeRover(params={"WENC_TYPE": 1, "MAV3_EXTRA1": 10}, gps=False, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.conn.mav.command_long_send(1, 1, 511, 0, 9000, 100000, 0, 0, 0, 0, 0)
        assert client.recv("COMMAND_ACK").result == 2  # ArduPilot streams it in EXTRA1 only
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            client.override([1500, 65535, 1800, *IGNORE_8[3:], *ZERO_10])
            time.sleep(0.05)
        wheel, end = None, time.monotonic() + 0.3
        while time.monotonic() < end:  # the newest of what queued up meanwhile
            wheel = client.recv("WHEEL_DISTANCE", timeout=0.3) or wheel
        assert wheel is not None and wheel.count == 1 and wheel.distance[0] > 1.0
        hud = client.recv("VFR_HUD")
        assert hud is not None and hud.groundspeed == 0.0  # indoors: no GPS, no groundspeed
        client.close()


def test_garbage_and_unknown_messages_do_not_stop_it(rover, client):
    client.conn.write(b"\xfd\x09garbage-not-mavlink" * 20)
    client.conn.mav.statustext_send(6, b"hello")
    client.conn.mav.command_long_send(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0)
    assert client.recv("COMMAND_ACK").result == 3  # unsupported, acknowledged
    client.override([1600, *IGNORE_8[1:], *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1], 1.0)


def test_cli_main_serves_and_stops():
    assert fake_autopilot.main(["--url=udpin:127.0.0.1:0", "--duration_s=0.2", "--sticks=sine"]) == 0
    with pytest.raises(ValueError, match="unknown --sticks"):
        fake_autopilot.main(["--url=udpin:127.0.0.1:0", "--sticks=zigzag"])


def test_boot_in_initial_mode_then_the_mode_switch_as_rover_does():
    """Rover boots in INITIAL_MODE; the mode switch has no position yet, so its first valid
    reading counts as a change and sets the mode (as SITL does with rover.param)."""
    params = read_param_file(ROVER_PARAM_FILE)  # INITIAL_MODE 4 (HOLD); MODE1 HOLD, MODE6 MANUAL
    with FakeRover(params=params, radio={8: 1800}, heartbeat_s=0.2) as rover:
        assert rover.mode == HOLD
        assert wait_until(lambda: rover.mode == MANUAL, 1.0)
    with FakeRover(params={**params, "INITIAL_MODE": 0}, radio={8: 1000}, heartbeat_s=0.2) as rover:
        assert rover.mode == MANUAL
        assert wait_until(lambda: rover.mode == HOLD, 1.0)


def test_the_cli_loads_a_parameter_file(tmp_path, capsys):
    params = tmp_path / "truck.param"
    params.write_text("RC_OVERRIDE_TIME,0.5\nFS_GCS_ENABLE 1 # on\n")
    loaded = {}

    class Recorder(FakeRover):
        def start(self):
            loaded.update(self.params)
            return super().start()

    original = fake_autopilot.FakeRover
    fake_autopilot.FakeRover = Recorder
    try:
        args = ["--url=udpin:127.0.0.1:0", "--duration_s=0.1", f"--params={params}", "--gcs_sysid=245"]
        assert fake_autopilot.main(args) == 0
    finally:
        fake_autopilot.FakeRover = original
    assert (
        loaded["RC_OVERRIDE_TIME"] == 0.5 and loaded["FS_GCS_ENABLE"] == 1 and loaded["MAV_GCS_SYSID"] == 245
    )
    assert fake_autopilot.main(["--url=udpin:127.0.0.1:0", f"--params={tmp_path / 'none'}"]) == 2
