"""The truck's PWM calibration, saved once and loaded by `--robot.id` / `--teleop.id`.

ArduPilot's radio calibration (RCn_MIN, RCn_TRIM, RCn_MAX, RCn_REVERSED) is what the companion
must match: it scales the overrides the robot sends and the sticks it reads. `lerobot-calibrate
--robot.type=traxxas --robot.id=NAME` reads those parameters from the autopilot and saves them
where LeRobot keeps every robot's calibration ($HF_LEROBOT_CALIBRATION/robots/traxxas/NAME.json,
or `--robot.calibration_dir`); every later command with the same `--robot.id` loads it, so the
`--robot.*_pwm` flags are not needed. The teleoperator (`--teleop.type=traxxas_rc`) has its own
file in the same way. A `*_pwm` flag that is given still wins, with a warning.
"""

import json
import logging
import os
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from lerobot_cil.truck.pwm import ChannelCalibration

logger = logging.getLogger(__name__)

# The radio calibration of an RC input, as ArduPilot names it (RCn_<key>).
RADIO_PARAMS = ("MIN", "TRIM", "MAX", "REVERSED")


class CalibrationFileError(ValueError):
    """A calibration file that cannot be read as one."""


# The file's channel names -> the config fields they set.
ROBOT_FIELDS = {
    "steering": "steering_pwm",
    "throttle": "throttle_pwm",
    "stick_steering": "stick_steering_pwm",
    "stick_throttle": "stick_throttle_pwm",
}
TELEOP_FIELDS = {"steering": "steering_pwm", "throttle": "throttle_pwm"}


def robot_calibration_file(config: Any) -> Path:
    """Where LeRobot's Robot base class looks for a `traxxas` robot's calibration."""
    from lerobot.utils.constants import HF_LEROBOT_CALIBRATION, ROBOTS

    return Path(config.calibration_dir or HF_LEROBOT_CALIBRATION / ROBOTS / "traxxas") / f"{config.id}.json"


def radio_param_names(channels: dict[str, int]) -> list[str]:
    return [f"RC{c}_{k}" for c in channels.values() for k in RADIO_PARAMS]


def from_radio_params(params: dict[str, float], channels: dict[str, int]) -> dict[str, ChannelCalibration]:
    """Each named channel's calibration from ArduPilot's RCn_* parameters, or a clear refusal."""
    calibration = {}
    for name, channel in channels.items():
        p = f"RC{channel}_"
        missing = [p + k for k in RADIO_PARAMS if p + k not in params]
        if missing:
            raise ConnectionError(
                f"the autopilot did not report {', '.join(missing)}: is it ArduPilot Rover, and is "
                f"channel {channel} ({name}) right?"
            )
        try:
            calibration[name] = ChannelCalibration(
                low=int(params[p + "MIN"]),
                centre=int(params[p + "TRIM"]),
                high=int(params[p + "MAX"]),
                reversed=bool(params[p + "REVERSED"]),
            )
        except ValueError as e:
            raise ValueError(
                f"ArduPilot's radio calibration of channel {channel} ({name}) is not usable: {e}. "
                f"Redo the radio calibration in the ground station (sticks at rest when it asks)"
            ) from e
    return calibration


def save(calibration: dict[str, ChannelCalibration], path: Path) -> None:
    """Written whole or not at all: a power cut mid-write leaves the previous file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w") as f:
        json.dump({name: asdict(c) for name, c in calibration.items()}, f, indent=4)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, path)


def load(path: Path, expected: tuple[str, ...]) -> dict[str, ChannelCalibration]:
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CalibrationFileError(f"calibration file {path} cannot be read: {e}") from e
    if not isinstance(raw, dict) or set(raw) != set(expected):
        got = sorted(raw) if isinstance(raw, dict) else type(raw).__name__
        raise CalibrationFileError(
            f"calibration file {path} should hold the channels {list(expected)}, got {got}: "
            f"is it another device's? Re-run lerobot-calibrate"
        )
    known = {f.name for f in fields(ChannelCalibration)}
    calibration = {}
    for name, values in raw.items():
        if not isinstance(values, dict) or set(values) - known:
            raise CalibrationFileError(
                f"calibration file {path}: '{name}' is not a channel calibration: {values}"
            )
        try:
            calibration[name] = ChannelCalibration(**values)
        except (TypeError, ValueError) as e:
            raise CalibrationFileError(f"calibration file {path}: '{name}': {e}") from e
    return calibration


def apply(
    config: Any, calibration: dict[str, ChannelCalibration], attrs: dict[str, str], path: Path, flag: str
) -> None:
    """Set each `attrs[name]` field of `config` from the file, unless a flag set it already."""
    default = ChannelCalibration()
    for name, attr in attrs.items():
        given = getattr(config, attr)
        if given == default:
            setattr(config, attr, calibration[name])
        elif given != calibration[name]:
            logger.warning(
                "--%s.%s=%s is used, not the calibration in %s (%s): drop the flag to use the file",
                flag,
                attr,
                given,
                path,
                calibration[name],
            )
