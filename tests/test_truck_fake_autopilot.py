"""The simulated autopilot behaves like ArduPilot Rover where the truck depends on it.

Driven by a bare pymavlink client over real UDP on loopback, as a GCS would drive ArduPilot.
"""

import os
import time

import pytest

from lerobot_cil.truck import fake_autopilot
from lerobot_cil.truck.fake_autopilot import FakeRover
from lerobot_cil.truck.testing import wait_until

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

IGNORE_8 = [65535] * 8
ZERO_10 = [0] * 10


class Client:
    def __init__(self, port: int, sysid: int = 255):
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=191
        )
        self.heartbeat()

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)

    def override(self, values: list[int], target: int = 1) -> None:
        self.conn.mav.rc_channels_override_send(target, 1, *values)

    def recv(self, kind: str, timeout: float = 2.0):
        return self.conn.recv_match(type=kind, blocking=True, timeout=timeout)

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


def test_channels_9_to_18_release_with_65534_and_ignore_0(rover, client):
    client.override([*IGNORE_8, 1900, *([0] * 9)])
    assert wait_until(lambda: rover.overridden() == [9], 1.0)
    client.override([*IGNORE_8, 0, *([0] * 9)])  # 0 is "ignore" above channel 8
    time.sleep(0.1)
    assert rover.overridden() == [9]
    client.override([*IGNORE_8, 65534, *([0] * 9)])
    assert wait_until(lambda: rover.overridden() == [], 1.0)


def test_overrides_expire_after_rc_override_time():
    with FakeRover(params={"RC_OVERRIDE_TIME": 0.3}, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.override([1700, *IGNORE_8[1:], *ZERO_10])
        assert wait_until(lambda: rover.overridden() == [1], 1.0)
        assert wait_until(lambda: rover.overridden() == [], 1.0)  # nothing re-sent: expired
        client.close()


def test_only_sysid_mygcs_may_override(rover):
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
    gcs.close()


def test_rc_channels_report_the_override_and_servo_outputs_follow(rover, client):
    client.conn.mav.command_long_send(1, 1, 511, 0, 65, 20000, 0, 0, 0, 0, 0)  # RC_CHANNELS at 50 Hz
    assert client.recv("COMMAND_ACK").result == 0
    client.override([1750, 65535, 1650, *IGNORE_8[3:], *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
    msg = client.recv("RC_CHANNELS")
    while msg is not None and msg.chan1_raw != 1750:
        msg = client.recv("RC_CHANNELS")
    assert msg is not None and (msg.chan1_raw, msg.chan2_raw, msg.chan3_raw) == (1750, 1500, 1650)
    servo = client.recv("SERVO_OUTPUT_RAW")
    while servo is not None and servo.servo3_raw != 1650:
        servo = client.recv("SERVO_OUTPUT_RAW")
    assert servo is not None and servo.servo1_raw == 1750
    hud = client.recv("VFR_HUD")
    assert wait_until(lambda: rover.speed > 1.0, 2.0)  # throttle 0.3 * 8 m/s settles at 2.4 m/s
    hud = client.recv("VFR_HUD")
    assert hud is not None and hud.groundspeed > 0.5


def test_modes_and_arming_by_command(rover, client):
    client.conn.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # DO_SET_MODE HOLD
    assert client.recv("COMMAND_ACK").result == 0
    client.override([1800, 65535, 1900, *IGNORE_8[3:], *ZERO_10])
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
    assert rover.servo_outputs()[2] == 1500  # HOLD: no throttle whatever the input
    client.conn.mav.command_long_send(1, 1, 176, 0, 1, 0, 0, 0, 0, 0, 0)  # MANUAL
    client.recv("COMMAND_ACK")
    assert rover.servo_outputs()[2] == 1900
    client.conn.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm
    client.recv("COMMAND_ACK")
    assert not rover.armed and rover.servo_outputs()[2] == 1500
    hb = client.recv("HEARTBEAT")
    assert hb is not None and not hb.base_mode & 128 and hb.custom_mode == 0


def test_gcs_failsafe_holds_and_clears_overrides():
    params = {"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 0.3, "FS_TIMEOUT": 0.2, "RC_OVERRIDE_TIME": -1}
    with FakeRover(params=params, heartbeat_s=0.2) as rover:
        client = Client(rover.port)
        client.override([1800, 65535, 1700, *IGNORE_8[3:], *ZERO_10])
        assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
        assert not rover.failsafe_gcs  # heartbeat seen; then it stops
        assert wait_until(lambda: rover.failsafe_gcs, 2.0)
        assert rover.overridden() == [] and rover.mode == 4  # HOLD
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
