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
    assert saved["steering"] == {"low": 1040, "centre": 1520, "high": 1980, "reversed": False}
    assert saved["throttle"] == {"low": 1010, "centre": 1560, "high": 1990, "reversed": False}
    assert saved["stick_steering"] == {"low": 1060, "centre": 1490, "high": 1950, "reversed": True}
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


def test_calibration_connection_never_overrides(rover, tmp_path):
    robot = TraxxasRobot(
        TraxxasRobotConfig(
            id="c", calibration_dir=tmp_path, mavlink_url=f"udpout:127.0.0.1:{rover.port}", cameras={}
        )
    )
    before = len(rover.received)
    robot.connect(calibrate=False)  # as lerobot-calibrate connects: the defaults disagree with ArduPilot
    assert robot.is_connected
    with pytest.raises(Exception, match="not connected"):
        robot.send_action({"steering.pos": 0.0, "throttle.pos": 0.0})
    robot.calibrate()
    robot.disconnect()
    assert not robot.is_connected
    assert all(v in (0, 65535, 65534) for o in rover.received[before:] for v in o.values), "it overrode"


def test_the_example_in_hardware_loads_as_a_saved_calibration():
    example = Path(__file__).parents[1] / "hardware" / "calibration" / "maxx.json"
    values = calibration.load(example, tuple(calibration.ROBOT_FIELDS))
    assert values["throttle"] == ChannelCalibration(1010, 1560, 1990)


def test_a_flag_wins_over_the_saved_file_with_a_warning(tmp_path, caplog):
    saved = {name: ChannelCalibration(1100, 1500, 1900) for name in calibration.ROBOT_FIELDS}
    calibration.save(saved, tmp_path / "t.json")
    with caplog.at_level(logging.WARNING):
        cfg = TraxxasRobotConfig(
            id="t", calibration_dir=tmp_path, cameras={}, throttle_pwm=ChannelCalibration(1000, 1520, 2000)
        )
        robot = TraxxasRobot(cfg)
    assert robot.config.steering_pwm == ChannelCalibration(1100, 1500, 1900)
    assert robot.config.throttle_pwm == ChannelCalibration(1000, 1520, 2000)
    assert "--robot.throttle_pwm" in caplog.text and "drop the flag" in caplog.text
    assert calibration.robot_calibration_file(cfg) == robot.calibration_fpath


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "cannot be read"),
        (json.dumps({"steering": {"low": 1000, "centre": 1500, "high": 2000}}), "should hold the channels"),
        (
            json.dumps({n: {"low": 1600, "centre": 1500, "high": 2000} for n in calibration.ROBOT_FIELDS}),
            "low < centre < high",
        ),
    ],
)
def test_a_bad_calibration_file_is_refused_by_name(tmp_path, content, message):
    (tmp_path / "bad.json").write_text(content)
    with pytest.raises(calibration.CalibrationFileError, match=message) as raised:
        TraxxasRobot(TraxxasRobotConfig(id="bad", calibration_dir=tmp_path, cameras={}))
    assert str(tmp_path / "bad.json") in str(raised.value)


def test_an_unusable_radio_calibration_is_refused_with_the_fix():
    params = {"RC1_MIN": 1500, "RC1_TRIM": 1500, "RC1_MAX": 1900, "RC1_REVERSED": 0}
    with pytest.raises(ValueError, match=r"channel 1 \(steering\).*Redo the radio calibration"):
        calibration.from_radio_params(params, {"steering": 1})
    with pytest.raises(ConnectionError, match="RC3_MIN"):
        calibration.from_radio_params(params, {"throttle": 3})


def test_truck_check_checks_with_the_saved_calibration_of_its_robot_id(rover, tmp_path, capsys):
    from lerobot_cil import cli

    channels = dict(zip(calibration.ROBOT_FIELDS, (1, 3, 2, 4), strict=True))
    calibration.save(calibration.from_radio_params(RADIO_CALIBRATION, channels), tmp_path / "maxx.json")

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
