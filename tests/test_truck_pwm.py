"""PWM mapping and calibration, RC_CHANNELS_OVERRIDE encoding, switch decoding, endpoint checks."""

import math

import pytest

from lerobot_cil.contract import FOLLOW, LEFT, RIGHT, STRAIGHT
from lerobot_cil.truck.config_traxxas import TraxxasChannels, TraxxasRobotConfig
from lerobot_cil.truck.mavlink_link import MavlinkURLError, check_url
from lerobot_cil.truck.pwm import (
    IGNORE,
    RELEASE_HIGH,
    RELEASE_LOW,
    ChannelCalibration,
    InputCalibration,
    override_values,
    switch_position,
)
from lerobot_cil.truck.traxxas import GestureGuard


def test_default_calibration_maps_the_unit_range_onto_1000_2000_us():
    cal = ChannelCalibration()
    assert [cal.to_pwm(v) for v in (-1.0, -0.5, 0.0, 0.5, 1.0)] == [1000, 1250, 1500, 1750, 2000]
    assert cal.to_pwm(3.0) == 2000 and cal.to_pwm(-7.0) == 1000  # clamped


def test_asymmetric_calibration_scales_each_half_on_its_own():
    # A servo that reaches full left at 1100 µs and full right at 1850 µs, straight at 1480 µs.
    cal = ChannelCalibration(low=1100, centre=1480, high=1850)
    assert cal.to_pwm(-1.0) == 1100 and cal.to_pwm(0.0) == 1480 and cal.to_pwm(1.0) == 1850
    assert cal.to_pwm(0.5) == 1665 and cal.to_pwm(-0.5) == 1290
    for value in (-1.0, -0.3, 0.0, 0.42, 1.0):
        assert cal.from_pwm(cal.to_pwm(value)) == pytest.approx(value, abs=0.003)


def test_reversed_channel_swaps_the_ends():
    cal = ChannelCalibration(reversed=True)
    assert cal.to_pwm(1.0) == 1000 and cal.to_pwm(-1.0) == 2000
    assert cal.from_pwm(1000) == 1.0 and cal.from_pwm(2000) == -1.0


def test_non_finite_values_never_become_pulses():
    cal = ChannelCalibration()
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="non-finite"):
            cal.to_pwm(bad)


@pytest.mark.parametrize(
    ("low", "centre", "high"), [(1500, 1500, 2000), (2000, 1500, 1000), (500, 1500, 2000)]
)
def test_bad_calibration_is_refused(low, centre, high):
    with pytest.raises(ValueError, match="PWM calibration"):
        ChannelCalibration(low=low, centre=centre, high=high)


def test_override_encoding_follows_the_mavlink_rules_for_each_channel_range():
    values = override_values({1: 1600, 3: None, 9: 1700, 12: None})
    assert len(values) == 18
    assert values[0] == 1600 and values[2] == RELEASE_LOW  # 1-8: 0 releases
    assert values[1] == IGNORE and values[7] == IGNORE  # 1-8: UINT16_MAX leaves alone
    assert values[8] == 1700 and values[11] == RELEASE_HIGH  # 9-18: 65534 releases
    assert values[9] == RELEASE_LOW and values[17] == RELEASE_LOW  # 9-18: 0 leaves alone
    with pytest.raises(ValueError, match=r"not in 1\.\.18"):
        override_values({19: 1500})
    with pytest.raises(ValueError, match="refusing"):
        override_values({1: 3000})


def test_switch_positions_match_ardupilot_thresholds():
    assert [switch_position(p) for p in (1000, 1299, 1300, 1500, 1700, 1701, 2000)] == [0, 0, 1, 1, 1, 2, 2]
    assert [switch_position(p, 2) for p in (1000, 1499, 1500, 2000)] == [0, 0, 1, 1]


def test_config_defaults_and_validation():
    cfg = TraxxasRobotConfig(cameras={})
    assert cfg.command_positions == [LEFT, STRAIGHT, RIGHT] and FOLLOW not in cfg.command_positions
    with pytest.raises(ValueError, match="one job"):
        TraxxasRobotConfig(cameras={}, channels=TraxxasChannels(stick_steering=1))
    with pytest.raises(ValueError, match="throttle_limit"):
        TraxxasRobotConfig(cameras={}, throttle_limit=1.5)
    with pytest.raises(ValueError, match="watchdog_s"):
        TraxxasRobotConfig(cameras={}, watchdog_s=0.01)
    with pytest.raises(ValueError, match="command_positions"):
        TraxxasRobotConfig(cameras={}, command_positions=[1, 2])


def test_endpoint_errors_are_specific(tmp_path):
    with pytest.raises(FileNotFoundError, match="serial port /dev/ttyDOESNOTEXIST does not exist"):
        check_url("/dev/ttyDOESNOTEXIST")
    for bad in ("udp://127.0.0.1:14550", "udpin:127.0.0.1", "serial:/dev/ttyS0", "tcp:host:99999", ""):
        with pytest.raises(MavlinkURLError):
            check_url(bad)
    assert check_url("udpin:0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    assert check_url("tcp:127.0.0.1:5760") == "tcp:127.0.0.1:5760"


def test_registration_is_light():
    import subprocess
    import sys

    code = (
        "import sys, lerobot_cil.truck\n"
        "from lerobot.robots.config import RobotConfig\n"
        "from lerobot.teleoperators.config import TeleoperatorConfig\n"
        "assert 'traxxas' in RobotConfig.get_known_choices()\n"
        "assert 'traxxas_rc' in TeleoperatorConfig.get_known_choices()\n"
        "print(sorted(m for m in ('pymavlink', 'cv2', 'zmq') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_config_from_the_command_line():
    """The flags as the stock CLIs hand them to draccus (`--robot.` prefix stripped)."""
    import draccus

    cfg = draccus.parse(
        TraxxasRobotConfig,
        args=[
            "--cameras={}",
            "--mavlink_url=udpout:127.0.0.1:14551",
            "--steering_pwm.low=1100",
            "--steering_pwm.reversed=true",
            "--channels.follow_switch=null",
            "--command_positions=[1,0,3]",
            "--noise.fraction=0.2",
            "--mode=null",
            "--takeover_detection=always",
        ],
    )
    assert cfg.steering_pwm == ChannelCalibration(low=1100, reversed=True)
    assert cfg.channels.follow_switch is None and cfg.command_positions == [1, 0, 3]
    assert cfg.noise.fraction == 0.2 and cfg.mode is None and cfg.takeover_detection == "always"


def test_input_calibration_reads_a_pulse_as_arduPilot_does():
    # RC_Channel::pwm_to_angle_dz_trim, truncated: 1000/1500/2000 µs, 30 µs dead zone.
    rc1 = InputCalibration(low=1000, trim=1500, high=2000, dead_zone=30)
    assert [rc1.control_in(p, 4500) for p in (1530, 1531, 1947, 1948, 2100)] == [0, 9, 3992, 4002, 4500]
    assert [rc1.control_in(p, 4500) for p in (1470, 1469, 1053, 1052, 900)] == [0, -9, -3992, -4002, -4500]
    assert rc1.pulses_within(4500, 4000) == (1053, 1947)
    flipped = InputCalibration(low=1000, trim=1500, high=2000, dead_zone=30, reversed=True)
    assert flipped.control_in(1948, 4500) == -4002 and flipped.pulses_within(4500, 4000) == (1053, 1947)
    no_dead_zone = InputCalibration(low=1100, trim=1500, high=1900, dead_zone=0)
    assert no_dead_zone.control_in(1501, 100) == 0 and no_dead_zone.control_in(1504, 100) == 1
    assert no_dead_zone.pulses_within(4500, 4000) == (1145, 1855)


def test_the_gesture_guard_keeps_the_steering_short_where_arduPilot_could_count_it():
    rc = InputCalibration(low=1000, trim=1500, high=2000, dead_zone=30)
    guard = GestureGuard(lowest=1053, highest=1947, throttle=rc, arming_checks_throttle=True)
    assert guard.steering(2000, 1500) == 1947 and guard.steering(1000, 1500) == 1053  # zero throttle
    assert guard.steering(2000, 1534) == 1947  # 0.85 of a percent truncates to zero throttle
    assert guard.steering(2000, 1535) == 2000 and guard.steering(1000, 1535) == 1000  # moving forward
    assert guard.steering(2000, 1400) == 2000 and guard.steering(1000, 1400) == 1053  # reverse
    always = GestureGuard(lowest=1053, highest=1947, throttle=rc, arming_checks_throttle=False)
    assert always.steering(2000, 1800) == 1947  # RC_OPTIONS bit 5 clear: arming at any throttle
