"""`TraxxasRC`: the driver's sticks as LeRobot actions (`steering.pos`, `throttle.pos`).

It reads RC_CHANNELS through the robot's MAVLink link when both use the same endpoint (one
process, one serial port), and tells the link that a human drives through the companion, which
switches the robot's takeover detection off (the sticks move by design while recording).
"""

import logging
import time
from pathlib import Path
from typing import Any

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_cil.contract import STEERING_COLUMN, THROTTLE_COLUMN
from lerobot_cil.truck import calibration
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig
from lerobot_cil.truck.mavlink_link import MavlinkLink, acquire_link, check_url, release_link
from lerobot_cil.truck.pwm import is_valid_pulse

logger = logging.getLogger(__name__)

FS_THR_VALUE_DEFAULT = 910  # ArduPilot's default (and rover.param's): a throttle pulse below is failsafe


class TraxxasRC(Teleoperator):
    config_class = TraxxasRCConfig
    name = "traxxas_rc"

    def __str__(self) -> str:
        return f"{self.__class__.__name__} {self.id}" if self.id else self.__class__.__name__  # no "None ..."

    def __init__(self, config: TraxxasRCConfig):
        self.config = config
        self._calibration_error: calibration.CalibrationFileError | None = None
        super().__init__(config)  # loads the saved calibration of --teleop.id (_load_calibration)
        if self.calibration:
            calibration.apply(
                config, self.calibration, calibration.TELEOP_FIELDS, self.calibration_fpath, "teleop"
            )
            logger.info("%s: stick calibration from %s", self, self.calibration_fpath)
        elif config.id is not None and self._calibration_error is None:
            logger.info(
                "%s: no calibration saved at %s: the --teleop.*_pwm settings apply",
                self,
                self.calibration_fpath,
            )
        self._link: MavlinkLink | None = None
        self._stale_warned = False

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys((STEERING_COLUMN, THROTTLE_COLUMN), float)

    @property
    def feedback_features(self) -> dict[str, type]:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._link is not None

    @property
    def is_calibrated(self) -> bool:
        # A saved calibration loaded, or a connection whose check against ArduPilot's passed.
        return bool(self.calibration) or self._link is not None

    def _channels(self) -> dict[str, int]:
        return {
            "steering": self.config.stick_steering_channel,
            "throttle": self.config.stick_throttle_channel,
        }

    def _load_calibration(self, fpath: Path | None = None) -> None:
        """Called by LeRobot's Teleoperator.__init__ when the file exists. A bad file is kept as an
        error that connect() raises, so that lerobot-calibrate can still replace it."""
        try:
            self.calibration = calibration.load(fpath or self.calibration_fpath, self._channels())
        except calibration.CalibrationFileError as e:
            self.calibration, self._calibration_error = {}, e

    def _save_calibration(self, fpath: Path | None = None) -> None:
        calibration.save(self.calibration, self._channels(), fpath or self.calibration_fpath)

    def calibrate(self) -> None:
        """`lerobot-calibrate --teleop.type=traxxas_rc --teleop.id=NAME`: ArduPilot's radio
        calibration of the stick channels, saved for every later `--teleop.id=NAME`."""
        if self._link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if self.id is None:
            raise ValueError(
                "pass --teleop.id=NAME (a name for this transmitter): the calibration is saved as "
                "NAME.json and loaded by every command with the same --teleop.id"
            )
        cfg = self.config
        channels = self._channels()
        params = self._link.read_params(
            calibration.radio_param_names(channels), timeout_s=min(5.0, cfg.connect_timeout_s)
        )
        self.calibration = calibration.from_radio_params(params, channels)
        self._save_calibration()
        self._calibration_error = None
        cfg.steering_pwm, cfg.throttle_pwm = self.calibration["steering"], self.calibration["throttle"]
        logger.info(
            "%s: ArduPilot's radio calibration of channels %d/%d saved to %s (%s); commands with --teleop.id=%s use it",
            self,
            cfg.stick_steering_channel,
            cfg.stick_throttle_channel,
            self.calibration_fpath,
            calibration.describe(self.calibration),
            self.id,
        )

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        if self._link is not None:
            raise DeviceAlreadyConnectedError(f"{self} already connected")
        cfg = self.config
        check_url(cfg.mavlink_url, "--teleop.mavlink_url")
        self._link = acquire_link(
            cfg.mavlink_url,
            cfg.baud,
            cfg.connect_timeout_s,
            system_id=cfg.system_id,
            component_id=cfg.component_id,
            target_system=cfg.target_system,
            target_component=cfg.target_component,
        )
        self._link.teleop_readers += 1
        if calibrate:  # lerobot-calibrate (calibrate=False) comes to replace what disagrees
            try:
                self._check_calibration(self._link)
            except BaseException:
                self.disconnect()
                raise
        logger.info("%s reading the transmitter on %s", self, cfg.mavlink_url)

    def _check_calibration(self, link: MavlinkLink) -> None:
        """Refuse stick settings under which a stick at rest reads as moved or the wrong way round
        (they would drive the truck while recording); warn about ends that only scale it."""
        if self._calibration_error is not None:
            raise calibration.CalibrationMismatch(str(self._calibration_error))
        cfg = self.config
        channels = self._channels()
        names = [f"RC{c}_{k}" for c in channels.values() for k in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]
        params = link.read_params(names, timeout_s=min(3.0, cfg.connect_timeout_s))
        current = {"steering": cfg.steering_pwm, "throttle": cfg.throttle_pwm}
        refused, warned = calibration.input_mismatches(current, channels, params, "teleop")
        for warning in warned:
            logger.warning("%s: the stick reads scaled differently from ArduPilot's", warning)
        if refused:
            saved = f" (values from {self.calibration_fpath})" if self.calibration else ""
            raise calibration.CalibrationMismatch(
                f"ArduPilot's radio calibration and the transmitter's settings{saved} disagree: "
                + "; ".join(refused)
            )

    def get_action(self) -> dict[str, Any]:
        if self._link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        cfg = self.config
        state = self._link.state()
        now = time.monotonic()
        steer = state.rc_channels[cfg.stick_steering_channel - 1]
        throttle = state.rc_channels[cfg.stick_throttle_channel - 1]
        fresh = state.rc_at is not None and now - state.rc_at <= cfg.rc_timeout_s
        # The receiver's failsafe values (throttle below FS_THR_VALUE, as the robot reads it)
        # are not the driver's action: neutral, and the robot flags the frame (takeover.pos).
        failsafe = throttle < state.params.get("FS_THR_VALUE", FS_THR_VALUE_DEFAULT)
        if not (fresh and is_valid_pulse(steer) and is_valid_pulse(throttle)) or failsafe:
            if not self._stale_warned:
                logger.warning(
                    "no valid transmitter sticks on channels %d/%d (RC_CHANNELS %s): neutral action",
                    cfg.stick_steering_channel,
                    cfg.stick_throttle_channel,
                    "stale"
                    if not fresh
                    else f"{steer}/{throttle} µs" + (": the receiver's failsafe values" if failsafe else ""),
                )
                self._stale_warned = True
            return {STEERING_COLUMN: 0.0, THROTTLE_COLUMN: 0.0}
        self._stale_warned = False
        return {
            STEERING_COLUMN: self._deadband(cfg.steering_pwm.from_pwm(steer)),
            THROTTLE_COLUMN: self._deadband(cfg.throttle_pwm.from_pwm(throttle)),
        }

    def _deadband(self, value: float) -> float:
        return 0.0 if abs(value) < self.config.deadband else float(value)

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        pass

    def disconnect(self) -> None:
        link = self._link
        if link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._link = None
        link.teleop_readers -= 1
        release_link(link)
