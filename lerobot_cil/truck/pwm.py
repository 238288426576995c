"""PWM calibration: normalized steering/throttle in [-1, 1] <-> RC pulse widths in microseconds.

A channel has a low end, a centre and a high end (steering: full left, straight, full right;
throttle: full reverse/brake, neutral, full forward). The two halves are scaled separately
because real servos and ESCs are rarely symmetric around their centre.
"""

import math
from dataclasses import dataclass

# RC_CHANNELS / RC_CHANNELS_OVERRIDE special values (MAVLink common.xml, ArduPilot GCS_Common.cpp).
RELEASE_LOW = 0  # channels 1-8: release to the radio; channels 9-18: "ignore"
IGNORE = 65535  # UINT16_MAX: channels 1-8 "ignore this field"; RC_CHANNELS: "unused channel"
RELEASE_HIGH = 65534  # UINT16_MAX - 1: channels 9-18 "release to the radio" (MAVLink 2 only)
NUM_OVERRIDE_CHANNELS = 18
PWM_MIN_VALID = 800  # anything outside this range is not a pulse from a working receiver
PWM_MAX_VALID = 2200


@dataclass
class ChannelCalibration:
    """low/centre/high pulse widths in microseconds; `reversed` swaps the ends."""

    low: int = 1000
    centre: int = 1500
    high: int = 2000
    reversed: bool = False

    def __post_init__(self) -> None:
        if not PWM_MIN_VALID <= self.low < self.centre < self.high <= PWM_MAX_VALID:
            raise ValueError(
                f"PWM calibration needs {PWM_MIN_VALID} <= low < centre < high <= {PWM_MAX_VALID}, "
                f"got low={self.low} centre={self.centre} high={self.high}"
            )

    def to_pwm(self, value: float) -> int:
        """[-1, 1] -> microseconds; out-of-range values are clamped, non-finite ones refused."""
        if not math.isfinite(value):
            raise ValueError(f"cannot convert non-finite value {value} to PWM")
        value = max(-1.0, min(1.0, float(value)))
        if self.reversed:
            value = -value
        if value >= 0.0:
            return round(self.centre + value * (self.high - self.centre))
        return round(self.centre + value * (self.centre - self.low))

    def from_pwm(self, pwm: int) -> float:
        """Microseconds -> [-1, 1], clamped (sticks often travel a little past their calibration)."""
        if pwm >= self.centre:
            value = (pwm - self.centre) / (self.high - self.centre)
        else:
            value = (pwm - self.centre) / (self.centre - self.low)
        value = max(-1.0, min(1.0, value))
        return -value if self.reversed else value


# ArduPilot Rover's scale of its steering and throttle inputs (Rover/radio.cpp: set_angle(SERVO_MAX),
# set_angle(100)), and its arming gesture (RC_Channels::rudder_arm_disarm_check): the steering
# input beyond RUDDER_GESTURE, held RUDDER_GESTURE_S, arms (right) or disarms (left).
STEERING_RANGE, THROTTLE_RANGE = 4500, 100
RUDDER_GESTURE, RUDDER_GESTURE_S = 4000, 3.0


@dataclass(frozen=True)
class InputCalibration:
    """ArduPilot's radio calibration of one RC input: RCn_MIN, _TRIM, _MAX, _DZ, _REVERSED."""

    low: int
    trim: int
    high: int
    dead_zone: int
    reversed: bool = False

    @classmethod
    def from_params(cls, params: dict[str, float], channel: int) -> "InputCalibration":
        p = f"RC{channel}_"
        return cls(
            int(params[p + "MIN"]),
            int(params[p + "TRIM"]),
            int(params[p + "MAX"]),
            int(params[p + "DZ"]),
            bool(params[p + "REVERSED"]),
        )

    def control_in(self, pwm: int, high_in: int) -> int:
        """What ArduPilot makes of `pwm` on an input scaled to ±`high_in`
        (RC_Channel::pwm_to_angle_dz_trim, truncated to an integer as control_in is)."""
        pwm = max(self.low, min(self.high, pwm))
        sign = -1 if self.reversed else 1
        top, bottom = self.trim + self.dead_zone, self.trim - self.dead_zone
        if pwm > top and self.high != top:
            return int(sign * high_in * (pwm - top) / (self.high - top))
        if pwm < bottom and self.low != bottom:
            return int(sign * high_in * (pwm - bottom) / (bottom - self.low))
        return 0

    def pulses_within(self, high_in: int, limit: int) -> tuple[int, int]:
        """The lowest and highest pulse that ArduPilot reads as at most `limit` either way."""
        inside = [
            p for p in range(PWM_MIN_VALID, PWM_MAX_VALID + 1) if abs(self.control_in(p, high_in)) <= limit
        ]
        return min(inside), max(inside)


def is_valid_pulse(pwm: int | None) -> bool:
    """False for 0 / UINT16_MAX (channel not present) and pulses no receiver produces."""
    return pwm is not None and PWM_MIN_VALID <= pwm <= PWM_MAX_VALID


def switch_position(pwm: int, positions: int = 3) -> int:
    """Index of a switch position from its pulse: 3-position <1300 / 1300-1700 / >1700 µs, as
    ArduPilot's RC_Channel reads aux switches; 2-position below/above 1500 µs."""
    if positions == 2:
        return 0 if pwm < 1500 else 1
    if positions == 3:
        if pwm < 1300:
            return 0
        return 1 if pwm <= 1700 else 2
    raise ValueError(f"switches have 2 or 3 positions, got {positions}")


def override_values(channels: dict[int, int | None]) -> list[int]:
    """The 18 chanN_raw fields of RC_CHANNELS_OVERRIDE.

    `channels` maps 1-based channel -> pulse to override with, or None to release that channel.
    Channels not named are left alone ("ignore"), whose encoding differs on 1-8 and 9-18.
    """
    values = [IGNORE] * 8 + [RELEASE_LOW] * (NUM_OVERRIDE_CHANNELS - 8)
    for channel, pwm in channels.items():
        if not 1 <= channel <= NUM_OVERRIDE_CHANNELS:
            raise ValueError(f"RC channel {channel} is not in 1..{NUM_OVERRIDE_CHANNELS}")
        if pwm is None:
            values[channel - 1] = RELEASE_LOW if channel <= 8 else RELEASE_HIGH
        else:
            if not is_valid_pulse(pwm):
                raise ValueError(f"refusing to override channel {channel} with {pwm} µs")
            values[channel - 1] = int(pwm)
    return values
