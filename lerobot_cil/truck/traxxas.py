"""`TraxxasRobot`: the truck as a LeRobot robot, driven through ArduPilot Rover's RC overrides.

Observation: the cameras, `speed.vel` (VFR_HUD groundspeed, else GPS), `command.pos` from the
transmitter's command switch, and, as diagnostics, `steering_noise.pos` (steering noise added to
this frame's action) and `takeover.pos` (1 while the driver has taken over from the policy).
Action: `steering.pos`, `throttle.pos` in [-1, 1], turned into pulses that the link's I/O thread
re-sends at `control_rate_hz`; `SafetySupervisor` decides on every tick whether they may be sent.
"""

import logging
import math
import time
from functools import cached_property
from threading import Lock
from typing import Any

from lerobot.cameras import make_cameras_from_configs
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_cil.contract import COMMAND_COLUMN, FOLLOW, SPEED_COLUMN, STEERING_COLUMN, THROTTLE_COLUMN
from lerobot_cil.noise import TriangularSteeringNoise
from lerobot_cil.truck import safety
from lerobot_cil.truck.config_traxxas import TraxxasRobotConfig
from lerobot_cil.truck.mavlink_link import MavlinkLink, acquire_link, check_url, release_link
from lerobot_cil.truck.pwm import is_valid_pulse, switch_position

logger = logging.getLogger(__name__)

NOISE_COLUMN = "steering_noise.pos"
TAKEOVER_COLUMN = "takeover.pos"
TELEMETRY_MAX_AGE_S = 1.0  # older speed / RC readings are not used


class CameraFault(RuntimeError):
    pass


class TraxxasRobot(Robot):
    config_class = TraxxasRobotConfig
    name = "traxxas"

    def __init__(self, config: TraxxasRobotConfig):
        super().__init__(config)
        self.config = config
        self.cameras = make_cameras_from_configs(config.cameras)
        ch = config.channels
        self._neutral = {ch.steering: config.steering_pwm.centre, ch.throttle: config.throttle_pwm.centre}
        self._lock = Lock()
        self._link: MavlinkLink | None = None
        self._supervisor = self._new_supervisor()
        self._takeover = safety.TakeoverDetector(
            config.takeover_threshold, config.takeover_hold_s, config.reengage_after_s
        )
        self._noise = TriangularSteeringNoise(config.noise, seed=config.noise_seed)
        self._noise_value = 0.0
        self._noise_stepped_at: float | None = None
        self._last_sent: dict[str, float] = {STEERING_COLUMN: 0.0, THROTTLE_COLUMN: 0.0}
        self._warned_no_speed = False

    def _new_supervisor(self) -> safety.SafetySupervisor:
        cfg = self.config
        return safety.SafetySupervisor(
            self._neutral, cfg.watchdog_s, cfg.vehicle_timeout_s, cfg.safe_neutral_s
        )

    # ---------------------------------------------------------------- features
    @cached_property
    def _state_ft(self) -> dict[str, type]:
        names = [SPEED_COLUMN, COMMAND_COLUMN]
        if self.config.diagnostics_in_state:
            names += [NOISE_COLUMN, TAKEOVER_COLUMN]
        return dict.fromkeys(names, float)

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        cams = {name: (cfg.height, cfg.width, 3) for name, cfg in self.config.cameras.items()}
        return {**self._state_ft, **cams}

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys((STEERING_COLUMN, THROTTLE_COLUMN), float)

    # ---------------------------------------------------------------- status
    @property
    def is_connected(self) -> bool:
        return self._link is not None and all(cam.is_connected for cam in self.cameras.values())

    @property
    def is_calibrated(self) -> bool:
        return True  # PWM calibration lives in the config (hardware/README.md: "Calibration")

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    @property
    def link(self) -> MavlinkLink | None:
        return self._link

    @property
    def interventions(self) -> int:
        """How many times the driver took over from the policy since connect()."""
        return self._takeover.count

    @property
    def safety_events(self) -> list[tuple[float, str]]:
        return list(self._supervisor.events)

    def _detect_takeover(self) -> bool:
        mode = self.config.takeover_detection
        if mode == "auto":
            return self._link is not None and self._link.teleop_readers == 0
        return mode == "always"

    # ---------------------------------------------------------------- connect / disconnect
    def connect(self, calibrate: bool = True) -> None:
        if self._link is not None:
            raise DeviceAlreadyConnectedError(f"{self} already connected")
        cfg = self.config
        check_url(cfg.mavlink_url)  # a wrong URL or a missing serial port fails here, clearly
        link = acquire_link(
            cfg.mavlink_url,
            cfg.baud,
            cfg.connect_timeout_s,
            system_id=cfg.system_id,
            component_id=cfg.component_id,
            target_system=cfg.target_system,
            target_component=cfg.target_component,
            control_rate_hz=cfg.control_rate_hz,
            telemetry_rate_hz=cfg.telemetry_rate_hz,
        )
        try:
            # The teleoperator may have opened the shared link first, with its own defaults.
            link.control_period = 1.0 / cfg.control_rate_hz
            if link.telemetry_rate_hz != cfg.telemetry_rate_hz:
                link.telemetry_rate_hz = cfg.telemetry_rate_hz
                link.request_telemetry()
            if cfg.mode is not None:
                link.set_mode(cfg.mode)
            if cfg.arm_on_connect:
                link.set_armed(True)
            for name, cam in self.cameras.items():
                try:
                    cam.connect()
                except Exception as e:
                    raise ConnectionError(
                        f"camera '{name}' ({cfg.cameras[name]}) could not be opened: {e}. "
                        f"Check the device (hardware/udev/99-cil-cameras.rules), or pass "
                        f"--robot.cameras='{{}}' for a run without cameras"
                    ) from e
        except BaseException:
            for cam in self.cameras.values():
                if cam.is_connected:
                    cam.disconnect()
            release_link(link)
            raise
        with self._lock:
            self._supervisor = self._new_supervisor()
            self._takeover = safety.TakeoverDetector(
                cfg.takeover_threshold, cfg.takeover_hold_s, cfg.reengage_after_s
            )
        self._link = link
        link.set_control(self._control_tick)
        logger.info("%s connected on %s (mode %s)", self, cfg.mavlink_url, link.state().mode_name)

    def disconnect(self) -> None:
        link = self._link
        if link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._link = None
        link.set_control(None)
        neutral = dict(self._neutral)
        release = dict.fromkeys(self._neutral)

        def make_safe(mav: Any) -> None:
            # Neutral first, then release, each a few times: UDP can drop a datagram.
            for _ in range(2):
                link.send_override(mav, neutral)
            for _ in range(3):
                link.send_override(mav, release)

        if self.config.disarm_on_disconnect:
            link.command_long(400, 0.0)  # MAV_CMD_COMPONENT_ARM_DISARM
        with self._lock:
            self._supervisor.events.append((time.monotonic(), safety.DISCONNECT))
        release_link(link, final=make_safe)
        errors = []
        for name, cam in self.cameras.items():
            try:
                if cam.is_connected:
                    cam.disconnect()
            except Exception as e:  # the truck is safe already; report, do not stop the others
                errors.append(f"{name}: {e}")
        if errors:
            logger.warning("cameras did not disconnect cleanly: %s", "; ".join(errors))
        logger.info("%s disconnected, overrides released", self)

    # ---------------------------------------------------------------- the I/O thread's tick
    def _control_tick(self, now: float) -> dict[int, int | None] | None:
        link = self._link
        if link is None:
            return None
        state = link.state()
        detect = self._detect_takeover()
        sticks = self._sticks(state.rc_channels, state.rc_at, now) if detect else None
        with self._lock:
            takeover = self._takeover.update(sticks, now) if detect else False
            return self._supervisor.tick(now, state.heartbeat_at, takeover)

    def _sticks(self, rc: list[int], rc_at: float | None, now: float) -> tuple[float, float] | None:
        if rc_at is None or now - rc_at > TELEMETRY_MAX_AGE_S:
            return None
        ch = self.config.channels
        steer, throttle = rc[ch.stick_steering - 1], rc[ch.stick_throttle - 1]
        if not (is_valid_pulse(steer) and is_valid_pulse(throttle)):
            return None
        return (
            self.config.stick_steering_pwm.from_pwm(steer),
            self.config.stick_throttle_pwm.from_pwm(throttle),
        )

    # ---------------------------------------------------------------- observation
    def get_observation(self) -> dict[str, Any]:
        link = self._link
        if link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if link.error is not None or not link.is_open:
            with self._lock:
                self._supervisor.latch(safety.VEHICLE_LOST)
            raise ConnectionError(f"the MAVLink link to the autopilot died: {link.error}")
        now = time.monotonic()
        state = link.state()
        obs: dict[str, Any] = {
            SPEED_COLUMN: self._speed(state, now),
            COMMAND_COLUMN: float(self._command(state, now)),
        }
        self._step_noise(now)
        if self.config.diagnostics_in_state:
            obs[NOISE_COLUMN] = float(self._noise_value)
            obs[TAKEOVER_COLUMN] = 1.0 if self._takeover.active else 0.0
        for name, cam in self.cameras.items():
            try:
                obs[name] = cam.read_latest(max_age_ms=self.config.camera_max_age_ms)
            except Exception as e:
                reason = f"{safety.CAMERA_LOST}: {name}"
                with self._lock:
                    self._supervisor.latch(reason)
                link.wake()
                raise CameraFault(
                    f"camera '{name}' stopped delivering ({e}); the truck was put in neutral and its "
                    f"overrides released"
                ) from e
        return obs

    def _speed(self, state: Any, now: float) -> float:
        if state.speed_at is not None and now - state.speed_at <= TELEMETRY_MAX_AGE_S:
            return float(state.groundspeed)
        if state.gps_at is not None and now - state.gps_at <= TELEMETRY_MAX_AGE_S:
            return float(state.gps_speed)
        if not self._warned_no_speed:
            logger.warning("no VFR_HUD or GLOBAL_POSITION_INT from the autopilot: speed.vel reads 0")
            self._warned_no_speed = True
        return 0.0

    def _command(self, state: Any, now: float) -> int:
        if state.rc_at is None or now - state.rc_at > TELEMETRY_MAX_AGE_S:
            return FOLLOW
        ch = self.config.channels
        if ch.follow_switch is not None:
            pulse = state.rc_channels[ch.follow_switch - 1]
            if is_valid_pulse(pulse) and switch_position(pulse, 2) == 1:
                return FOLLOW
        pulse = state.rc_channels[ch.command_switch - 1]
        if not is_valid_pulse(pulse):
            return FOLLOW
        return int(self.config.command_positions[switch_position(pulse, 3)])

    def _step_noise(self, now: float) -> None:
        # Stepped once per frame (at observation time) so the frame's row shows the noise that
        # this frame's action will get.
        if self.config.noise.fraction <= 0.0:
            return
        dt = 0.0 if self._noise_stepped_at is None else min(now - self._noise_stepped_at, 0.5)
        self._noise_value = self._noise.step(dt)
        self._noise_stepped_at = now

    # ---------------------------------------------------------------- action
    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        link = self._link
        if link is None:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if not link.is_open:
            raise ConnectionError(f"the MAVLink link to the autopilot died: {link.error}")
        now = time.monotonic()
        try:
            # Missing keys drive neutral (e.g. LeRobot's return-to-initial-position sends only
            # the observation's `.pos` keys).
            steering = float(action.get(STEERING_COLUMN, 0.0))
            throttle = float(action.get(THROTTLE_COLUMN, 0.0))
        except (TypeError, ValueError):
            steering = throttle = math.nan
        if not (math.isfinite(steering) and math.isfinite(throttle)):
            with self._lock:
                self._supervisor.reject(safety.NON_FINITE, now)
            link.wake()
            logger.warning("non-finite action %s refused: truck neutral, overrides released", action)
            self._last_sent = {STEERING_COLUMN: 0.0, THROTTLE_COLUMN: 0.0}
            return dict(self._last_sent)
        if self.config.noise.fraction > 0.0 and (
            self._noise_stepped_at is None or now - self._noise_stepped_at > 0.1
        ):
            self._step_noise(now)  # no get_observation() in this loop: step here
        limit = self.config.throttle_limit
        sent_steering = max(-1.0, min(1.0, steering + self._noise_value))
        sent_throttle = max(-limit, min(limit, throttle))
        ch = self.config.channels
        pulses = {
            ch.steering: self.config.steering_pwm.to_pwm(sent_steering),
            ch.throttle: self.config.throttle_pwm.to_pwm(sent_throttle),
        }
        with self._lock:
            self._supervisor.drive(pulses, now)
        link.wake()
        self._last_sent = {STEERING_COLUMN: sent_steering, THROTTLE_COLUMN: sent_throttle}
        return dict(self._last_sent)
