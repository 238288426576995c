"""The truck's PWM calibration, saved once and loaded by `--robot.id` / `--teleop.id`.

ArduPilot's radio calibration (RCn_MIN, RCn_TRIM, RCn_MAX, RCn_REVERSED) is what the companion
must match: it scales the overrides the robot sends and the sticks it reads. `lerobot-calibrate
--robot.type=traxxas --robot.id=NAME` reads those parameters from the autopilot and saves them
where LeRobot keeps every robot's calibration ($HF_LEROBOT_CALIBRATION/robots/traxxas/NAME.json,
or `--robot.calibration_dir`); every later command with the same `--robot.id` loads it, so the
`--robot.*_pwm` flags are not needed. The teleoperator (`--teleop.type=traxxas_rc`) has its own
file in the same way. A `*_pwm` field given as a flag still wins over the file's, with a warning.
Each entry records the RC channel it was read from: a file read from other channels is refused.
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
# A fresh ArduPilot's RCn_MIN / TRIM / MAX: a radio nobody has calibrated.
FACTORY_RADIO = (1100, 1500, 1900)
# The file's channel names -> the config fields they set.
ROBOT_FIELDS = {
    "steering": "steering_pwm",
    "throttle": "throttle_pwm",
    "stick_steering": "stick_steering_pwm",
    "stick_throttle": "stick_throttle_pwm",
}
TELEOP_FIELDS = {"steering": "steering_pwm", "throttle": "throttle_pwm"}
RECALIBRATE = "run lerobot-calibrate again for this id to replace it"
TYPES = {"robot": "traxxas", "teleop": "traxxas_rc"}


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used as one."""


class CalibrationMismatch(ConnectionError):
    """PWM settings that disagree with ArduPilot's radio calibration where it matters."""


def robot_calibration_file(config: Any) -> Path:
    """Where LeRobot's Robot base class looks for a `traxxas` robot's calibration."""
    from lerobot.utils.constants import HF_LEROBOT_CALIBRATION, ROBOTS

    return Path(config.calibration_dir or HF_LEROBOT_CALIBRATION / ROBOTS / "traxxas") / f"{config.id}.json"


def describe(calibration: dict[str, ChannelCalibration]) -> str:
    return ", ".join(
        f"{name} {c.low}/{c.centre}/{c.high}{' reversed' if c.reversed else ''}"
        for name, c in calibration.items()
    )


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
        values = tuple(int(params[p + k]) for k in ("MIN", "TRIM", "MAX"))
        if values == FACTORY_RADIO:
            logger.warning(
                "channel %d (%s) has ArduPilot's factory calibration %d/%d/%d: saved as it is, but "
                "calibrate the radio in the ground station first (sticks at rest when it asks), then "
                "run lerobot-calibrate again",
                channel,
                name,
                *values,
            )
        try:
            calibration[name] = ChannelCalibration(*values, reversed=bool(params[p + "REVERSED"]))
        except ValueError as e:
            raise ValueError(
                f"ArduPilot's radio calibration of channel {channel} ({name}) is not usable: {e}. "
                f"Redo the radio calibration in the ground station (sticks at rest when it asks)"
            ) from e
    return calibration


def save(calibration: dict[str, ChannelCalibration], channels: dict[str, int], path: Path) -> None:
    """Written whole or not at all: a power cut mid-write leaves the previous file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    entries = {name: {"channel": channels[name], **asdict(c)} for name, c in calibration.items()}
    with open(partial, "w") as f:
        json.dump(entries, f, indent=4)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, path)


def load(path: Path, channels: dict[str, int]) -> dict[str, ChannelCalibration]:
    """The file's calibration of each named channel, refused by name unless every entry is whole,
    of the right types, and read from the channel the config says."""
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CalibrationFileError(f"calibration file {path} cannot be read: {e}; {RECALIBRATE}") from e
    if not isinstance(raw, dict) or set(raw) != set(channels):
        got = sorted(raw) if isinstance(raw, dict) else type(raw).__name__
        raise CalibrationFileError(
            f"calibration file {path} should hold the channels {list(channels)}, got {got} (another "
            f"device's file?); {RECALIBRATE}"
        )
    keys = {f.name for f in fields(ChannelCalibration)} | {"channel"}
    calibration = {}
    for name, entry in raw.items():
        where = f"calibration file {path}, '{name}'"
        if not isinstance(entry, dict) or set(entry) != keys:
            raise CalibrationFileError(
                f"{where}: expected exactly {sorted(keys)}, got {entry}; {RECALIBRATE}"
            )
        ints = ("channel", "low", "centre", "high")
        # bool is an int to Python: a "reversed" written as 1, or a "low" written as true, is refused too.
        wrong = [k for k in ints if type(entry[k]) is not int] + (
            [] if type(entry["reversed"]) is bool else ["reversed"]
        )
        if wrong:
            raise CalibrationFileError(
                f"{where}: {', '.join(f'{k}={entry[k]!r}' for k in wrong)} (whole microseconds and "
                f"channel numbers; reversed true or false); {RECALIBRATE}"
            )
        if entry["channel"] != channels[name]:
            raise CalibrationFileError(
                f"{where} was read from RC channel {entry['channel']}, but {name} is channel "
                f"{channels[name]} now; {RECALIBRATE}"
            )
        try:
            calibration[name] = ChannelCalibration(*(entry[k] for k in ("low", "centre", "high", "reversed")))
        except ValueError as e:
            raise CalibrationFileError(f"{where}: {e}; {RECALIBRATE}") from e
    return calibration


def apply(
    config: Any, calibration: dict[str, ChannelCalibration], attrs: dict[str, str], path: Path, flag: str
) -> None:
    """Set each `attrs[name]` field of `config` from the file; a field a flag set (one that differs
    from the default) wins, alone: `--robot.throttle_pwm.centre=1560` keeps the file's ends."""
    default = ChannelCalibration()
    for name, attr in attrs.items():
        given, saved = getattr(config, attr), calibration[name]
        flagged = {
            f.name for f in fields(ChannelCalibration) if getattr(given, f.name) != getattr(default, f.name)
        }
        merged = {
            f.name: getattr(given if f.name in flagged else saved, f.name) for f in fields(ChannelCalibration)
        }
        differ = sorted(k for k in flagged if getattr(given, k) != getattr(saved, k))
        if differ:
            logger.warning(
                "--%s.%s: %s from the flags, not the calibration in %s (%s): drop the flag to use the file",
                flag,
                attr,
                ", ".join(f"{k}={getattr(given, k)}" for k in differ),
                path,
                ", ".join(f"{k}={getattr(saved, k)}" for k in differ),
            )
        try:
            setattr(config, attr, ChannelCalibration(**merged))
        except ValueError as e:
            raise ValueError(f"--{flag}.{attr} with the calibration in {path}: {e}") from e


def input_mismatches(
    calibration: dict[str, ChannelCalibration], channels: dict[str, int], params: dict[str, float], flag: str
) -> tuple[list[str], list[str]]:
    """How the calibration of channels the companion only reads (the sticks) disagrees with
    ArduPilot's: (refused, warned). A centre off RCn_TRIM by more than its dead zone reads a stick
    at rest as moved, a reversal flips it: refused. Other ends only scale it: a warning."""
    refused, warned = [], []
    for name, channel in channels.items():
        p, pwm = f"RC{channel}_", calibration[name]
        if any(p + k not in params for k in ("MIN", "TRIM", "MAX", "REVERSED")):
            continue  # an autopilot that does not say: nothing to compare with
        trim, dz = int(params[p + "TRIM"]), int(params.get(p + "DZ", 0))
        where = f"--{flag}.{name}_pwm"
        fix = f"Set {where} from ArduPilot's calibration: lerobot-calibrate --{flag}.type={TYPES[flag]} --{flag}.id=NAME"
        if abs(pwm.centre - trim) > max(dz, 10):
            refused.append(
                f"{where}.centre={pwm.centre} but {p}TRIM is {trim}: a stick at rest would read as moved. {fix}"
            )
        if bool(params[p + "REVERSED"]) != pwm.reversed:
            refused.append(
                f"{where}.reversed={str(pwm.reversed).lower()} but {p}REVERSED is "
                f"{int(params[p + 'REVERSED'])}: the stick would read the wrong way round. {fix}"
            )
        for end, param in (("low", "MIN"), ("high", "MAX")):
            theirs = int(params[p + param])
            if abs(getattr(pwm, end) - theirs) > 20:
                warned.append(f"{where}.{end}={getattr(pwm, end)} but {p}{param} is {theirs}")
    return refused, warned
