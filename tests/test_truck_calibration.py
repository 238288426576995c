"""`lerobot-calibrate` saves ArduPilot's radio calibration for `--robot.id` / `--teleop.id`, and
every later command with that id drives with it: the stock CLI in a subprocess, against the
simulated autopilot over real MAVLink, with a radio calibrated away from the robot's defaults.
"""

import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_cil.truck import calibration
from lerobot_cil.truck.config_traxxas import TraxxasRobotConfig
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig
from lerobot_cil.truck.fake_autopilot import FakeRover
from lerobot_cil.truck.pwm import ChannelCalibration
from lerobot_cil.truck.testing import drive_until, wait_until
from lerobot_cil.truck.traxxas import TraxxasRobot, TruckSetupError
from lerobot_cil.truck.traxxas_rc import TraxxasRC

BIN = Path(sys.executable).parent
# A radio calibrated in the ground station: no channel at the robot's 1000/1500/2000 defaults.
RADIO_CALIBRATION = {
    **{f"RC1_{k}": v for k, v in (("MIN", 1040), ("TRIM", 1520), ("MAX", 1980), ("REVERSED", 0))},
    **{f"RC2_{k}": v for k, v in (("MIN", 1060), ("TRIM", 1490), ("MAX", 1950), ("REVERSED", 1))},
    **{f"RC3_{k}": v for k, v in (("MIN", 1010), ("TRIM", 1560), ("MAX", 1990), ("REVERSED", 0))},
    **{f"RC4_{k}": v for k, v in (("MIN", 1080), ("TRIM", 1510), ("MAX", 1930), ("REVERSED", 0))},
}
RADIO = {1: 1520, 2: 1490, 3: 1560, 4: 1510, 5: 1000, 6: 1000, 7: 2000, 8: 1800}


@pytest.fixture(scope="module")
def rover():
    with FakeRover(params={"RC_OVERRIDE_TIME": 60, **RADIO_CALIBRATION}, radio=RADIO, heartbeat_s=0.2) as r:
        yield r


def calibrate_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    return subprocess.run(
        [str(BIN / "lerobot-calibrate"), *args], capture_output=True, text=True, env=env, timeout=120
    )


def test_lerobot_calibrate_saves_the_radio_calibration_that_the_robot_then_drives_with(rover, tmp_path):
    url = f"udpout:127.0.0.1:{rover.port}"
    without = TraxxasRobot(TraxxasRobotConfig(mavlink_url=url, cameras={}, connect_timeout_s=3.0))
    with pytest.raises(
        TruckSetupError, match=re.escape("lerobot-calibrate --robot.type=traxxas --robot.id=NAME")
    ):
        without.connect()

    result = calibrate_cli(
        "--robot.type=traxxas",
        "--robot.id=maxx",
        f"--robot.calibration_dir={tmp_path}",
        f"--robot.mavlink_url={url}",  # the default cameras are not opened to calibrate
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    saved = json.loads((tmp_path / "maxx.json").read_text())
    assert saved["steering"] == {"channel": 1, "low": 1040, "centre": 1520, "high": 1980, "reversed": False}
    assert saved["throttle"] == {"channel": 3, "low": 1010, "centre": 1560, "high": 1990, "reversed": False}
    assert saved["stick_steering"] == {
        "channel": 2,
        "low": 1060,
        "centre": 1490,
        "high": 1950,
        "reversed": True,
    }
    assert saved["stick_throttle"]["centre"] == 1510
    assert not list(tmp_path.glob("*.partial"))

    robot = TraxxasRobot(
        TraxxasRobotConfig(
            id="maxx", calibration_dir=tmp_path, mavlink_url=url, cameras={}, connect_timeout_s=3.0
        )
    )
    assert robot.config.throttle_pwm == ChannelCalibration(1010, 1560, 1990)
    robot.connect()  # the check against ArduPilot's calibration passes now
    try:
        # Each half scaled to ArduPilot's ends: steering 0.5 of 1520..1980 = 1750, -0.5 of
        # 1040..1520 = 1280, throttle 0.2 of 1560..1990 = 1646 (the defaults give 1750, 1250, 1600;
        # full lock is kept short of ArduPilot's arming gesture).
        for action, steering, throttle in (((0.5, 0.0), 1750, 1560), ((-0.5, 0.2), 1280, 1646)):
            sent = {"steering.pos": action[0], "throttle.pos": action[1]}
            reached = drive_until(
                robot, lambda s=steering, t=throttle: rover.rc_in()[0::2][:2] == [s, t], sent
            )
            assert reached, rover.rc_in()
    finally:
        robot.disconnect()
    assert wait_until(lambda: not rover.overridden(), 2.0), "overrides not released"


def test_the_teleoperator_saves_the_transmitters_stick_channels(rover, tmp_path):
    """As `lerobot-calibrate --teleop.type=traxxas_rc --teleop.id=tx` does (connect(calibrate=False),
    calibrate(), disconnect()), in this process: the CLI itself is run for the robot above."""
    url = f"udpout:127.0.0.1:{rover.port}"
    first = TraxxasRC(
        TraxxasRCConfig(id="tx", calibration_dir=tmp_path, mavlink_url=url, connect_timeout_s=3.0)
    )
    first.connect(calibrate=False)
    first.calibrate()
    first.disconnect()
    teleop = TraxxasRC(
        TraxxasRCConfig(id="tx", calibration_dir=tmp_path, mavlink_url=url, connect_timeout_s=3.0)
    )
    assert teleop.config.steering_pwm == ChannelCalibration(1060, 1490, 1950, reversed=True)
    assert teleop.config.throttle_pwm == ChannelCalibration(1080, 1510, 1930)
    teleop.connect()
    try:
        rover.set_radio(2, 1950)  # the steering stick at its calibrated end, on a reversed channel
        assert wait_until(lambda: teleop.get_action()["steering.pos"] == -1.0, 2.0)
    finally:
        rover.set_radio(2, 1490)
        teleop.disconnect()


ROBOT_CHANNELS = dict(zip(calibration.ROBOT_FIELDS, (1, 3, 2, 4), strict=True))
TELEOP_CHANNELS = {"steering": 2, "throttle": 4}


def calibration_robot(rover, tmp_path, robot_id: str | None = "c", **overrides) -> TraxxasRobot:
    url = f"udpout:127.0.0.1:{rover.port}"
    cfg = TraxxasRobotConfig(
        id=robot_id, calibration_dir=tmp_path, mavlink_url=url, cameras={}, connect_timeout_s=3.0, **overrides
    )
    return TraxxasRobot(cfg)


def test_calibration_connection_never_overrides_and_needs_an_id(rover, tmp_path):
    robot = calibration_robot(rover, tmp_path)
    before = len(rover.received)
    robot.connect(calibrate=False)  # as lerobot-calibrate connects: the defaults disagree with ArduPilot
    assert robot.is_connected
    with pytest.raises(Exception, match="not connected"):
        robot.send_action({"steering.pos": 0.0, "throttle.pos": 0.0})
    robot.calibrate()
    robot.disconnect()
    assert not robot.is_connected
    assert all(v in (0, 65535, 65534) for o in rover.received[before:] for v in o.values), "it overrode"

    nameless = calibration_robot(rover, tmp_path, robot_id=None)
    nameless.connect(calibrate=False)
    try:
        with pytest.raises(ValueError, match=re.escape("pass --robot.id=NAME")):
            nameless.calibrate()
    finally:
        nameless.disconnect()
    assert not (tmp_path / "None.json").exists()


def test_a_bad_file_stops_connect_by_name_and_lerobot_calibrate_replaces_it(rover, tmp_path):
    (tmp_path / "c.json").write_text("{not json")
    robot = calibration_robot(rover, tmp_path)  # made as lerobot-calibrate makes it: no error yet
    with pytest.raises(TruckSetupError, match=r"cannot be read.*run lerobot-calibrate again") as refused:
        robot.connect()
    assert str(tmp_path / "c.json") in str(refused.value)
    robot.connect(calibrate=False)
    robot.calibrate()
    robot.disconnect()
    again = calibration_robot(rover, tmp_path)
    assert again.config.steering_pwm == ChannelCalibration(1040, 1520, 1980)


def test_the_example_in_hardware_loads_as_a_saved_calibration():
    example = Path(__file__).parents[1] / "hardware" / "calibration" / "maxx.json"
    values = calibration.load(example, ROBOT_CHANNELS)
    assert values["throttle"] == ChannelCalibration(1010, 1560, 1990)


def test_a_flag_wins_over_the_saved_file_field_by_field_with_a_warning(tmp_path, caplog):
    saved = {name: ChannelCalibration(1100, 1500, 1900) for name in calibration.ROBOT_FIELDS}
    calibration.save(saved, ROBOT_CHANNELS, tmp_path / "t.json")
    with caplog.at_level(logging.WARNING):
        cfg = TraxxasRobotConfig(
            id="t", calibration_dir=tmp_path, cameras={}, throttle_pwm=ChannelCalibration(1000, 1520, 2000)
        )
        robot = TraxxasRobot(cfg)
    assert robot.config.steering_pwm == ChannelCalibration(1100, 1500, 1900)
    # As `--robot.throttle_pwm.centre=1520` parses: only the centre differs from the defaults.
    assert robot.config.throttle_pwm == ChannelCalibration(1100, 1520, 1900)
    assert "--robot.throttle_pwm: centre=1520" in caplog.text and "drop the flag" in caplog.text
    assert calibration.robot_calibration_file(cfg) == robot.calibration_fpath


GOOD_ENTRY = {"channel": 1, "low": 1000, "centre": 1500, "high": 2000, "reversed": False}


def entries(**steering) -> str:
    """A robot file with the four channels right and the steering entry changed as given."""
    good = {n: {**GOOD_ENTRY, "channel": c} for n, c in ROBOT_CHANNELS.items()}
    return json.dumps({**good, "steering": {**good["steering"], **steering}})


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "cannot be read"),
        (json.dumps({"steering": GOOD_ENTRY, "throttle": GOOD_ENTRY}), "should hold the channels"),
        (entries(low=1600), "low < centre < high"),
        (entries(reversed="false"), "reversed='false'"),  # a string would read as reversed
        (entries(low=1040.6), "low=1040.6"),
        (entries(low=True), "low=True"),
        (entries(channel=5), "read from RC channel 5, but steering is channel 1"),
        (json.dumps({n: {"channel": c} for n, c in ROBOT_CHANNELS.items()}), "expected exactly"),
    ],
)
def test_a_bad_calibration_file_is_refused_by_name(tmp_path, content, message):
    (tmp_path / "bad.json").write_text(content)
    with pytest.raises(calibration.CalibrationFileError, match=re.escape(message)) as raised:
        calibration.load(tmp_path / "bad.json", ROBOT_CHANNELS)
    assert str(tmp_path / "bad.json") in str(raised.value) and "lerobot-calibrate" in str(raised.value)


def test_sticks_that_would_read_moved_or_reversed_are_refused(rover, tmp_path):
    """The robot's stick copies and the teleoperator's file are checked against ArduPilot too: a
    stale throttle centre reads a stick at rest as reverse, a lost reversal mirrors the steering."""
    calibrated = calibration.from_radio_params(RADIO_CALIBRATION, TELEOP_CHANNELS)
    stale = {
        "steering": ChannelCalibration(1060, 1490, 1950),
        "throttle": ChannelCalibration(1080, 1600, 1930),
    }
    calibration.save(stale, TELEOP_CHANNELS, tmp_path / "tx.json")
    url = f"udpout:127.0.0.1:{rover.port}"
    teleop = TraxxasRC(
        TraxxasRCConfig(id="tx", calibration_dir=tmp_path, mavlink_url=url, connect_timeout_s=3.0)
    )
    with pytest.raises(calibration.CalibrationMismatch) as refused:
        teleop.connect()
    assert "--teleop.throttle_pwm.centre=1600 but RC4_TRIM is 1510" in str(refused.value)
    assert "--teleop.steering_pwm.reversed=false but RC2_REVERSED is 1" in str(refused.value)
    assert not teleop.is_connected
    calibration.save(calibrated, TELEOP_CHANNELS, tmp_path / "tx.json")
    TraxxasRC(TraxxasRCConfig(id="tx", calibration_dir=tmp_path, mavlink_url=url, connect_timeout_s=3.0))

    robot = calibration_robot(
        rover,
        tmp_path,
        robot_id=None,
        steering_pwm=ChannelCalibration(1040, 1520, 1980),
        throttle_pwm=ChannelCalibration(1010, 1560, 1990),
    )  # the overridden channels right, the stick copies at the defaults: channel 2 is reversed
    with pytest.raises(
        TruckSetupError, match=re.escape("--robot.stick_steering_pwm.reversed=false but RC2_REVERSED is 1")
    ):
        robot.connect()


def test_an_unusable_radio_calibration_is_refused_with_the_fix():
    params = {"RC1_MIN": 1500, "RC1_TRIM": 1500, "RC1_MAX": 1900, "RC1_REVERSED": 0}
    with pytest.raises(ValueError, match=r"channel 1 \(steering\).*Redo the radio calibration"):
        calibration.from_radio_params(params, {"steering": 1})
    with pytest.raises(ConnectionError, match="RC3_MIN"):
        calibration.from_radio_params(params, {"throttle": 3})


def test_truck_check_checks_with_the_saved_calibration_of_its_robot_id(rover, tmp_path, capsys):
    from lerobot_cil import cli

    saved = calibration.from_radio_params(RADIO_CALIBRATION, ROBOT_CHANNELS)
    calibration.save(saved, ROBOT_CHANNELS, tmp_path / "maxx.json")

    def radio_calibration_row(*flags: str) -> tuple[str, str]:
        url = f"udpout:127.0.0.1:{rover.port}"
        cli.main(
            [
                "truck-check",
                "--robot.type=traxxas",
                f"--robot.mavlink_url={url}",
                "--robot.cameras={}",
                "--duration_s=1",
                *flags,
            ]
        )
        out = capsys.readouterr().out
        return next(line for line in out.splitlines() if line.startswith("radio calibration ")), out

    # Without the id it FAILs (the defaults are not ArduPilot's): test_truck_check covers that row.
    row, out = radio_calibration_row("--robot.id=maxx", f"--robot.calibration_dir={tmp_path}")
    assert "PASS" in row and f"PWM calibration from {tmp_path / 'maxx.json'}" in out, out


def test_a_factory_radio_is_saved_with_a_warning_and_a_bad_teleop_url_names_its_flag(caplog):
    factory = {f"RC2_{k}": v for k, v in (("MIN", 1100), ("TRIM", 1500), ("MAX", 1900), ("REVERSED", 0))}
    with caplog.at_level(logging.WARNING):
        assert calibration.from_radio_params(factory, {"steering": 2})["steering"] == ChannelCalibration(
            1100, 1500, 1900
        )
    assert "factory calibration 1100/1500/1900" in caplog.text and "calibrate the radio" in caplog.text
    with pytest.raises(FileNotFoundError, match=re.escape("--teleop.mavlink_url")):
        TraxxasRC(TraxxasRCConfig(id="x", mavlink_url="/dev/ttyNOPE")).connect()
