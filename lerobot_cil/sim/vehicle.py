"""A kinematic bicycle model with steering-rate, acceleration and braking limits.

Controls follow the dataset contract: steering -1 full left ... +1 full right, throttle +1 full
forward ... -1 full brake (the car brakes to a stop; it does not reverse).
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParams:
    wheelbase: float = 2.7  # m
    length: float = 4.5
    width: float = 1.9
    max_steer: float = np.radians(35.0)  # road-wheel angle at steering = +-1
    max_steer_rate: float = np.radians(180.0)  # rad/s, how fast the wheels turn
    max_accel: float = 3.5  # m/s^2 at throttle +1
    max_brake: float = 7.0  # m/s^2 at throttle -1
    drag: float = 0.015  # 1/m, quadratic air drag
    rolling: float = 0.15  # m/s^2 rolling resistance when moving
    max_speed: float = 20.0  # m/s
    substeps: int = 4  # integration steps per control step


@dataclass
class VehicleState:
    x: float
    y: float
    yaw: float  # rad, counter-clockwise from +x
    speed: float = 0.0  # m/s, forward
    steer: float = 0.0  # current road-wheel angle, rad (positive: left)

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def heading(self) -> np.ndarray:
        return np.array([np.cos(self.yaw), np.sin(self.yaw)])


class Vehicle:
    def __init__(self, state: VehicleState, params: VehicleParams | None = None):
        self.state = state
        self.params = params or VehicleParams()

    def step(self, steering: float, throttle: float, dt: float) -> None:
        """Advance by `dt` seconds under constant controls (each clipped to [-1, 1])."""
        p, s = self.params, self.state
        if not (np.isfinite(steering) and np.isfinite(throttle)):
            raise ValueError(f"controls must be finite, got steering={steering}, throttle={throttle}")
        steering, throttle = float(np.clip(steering, -1, 1)), float(np.clip(throttle, -1, 1))
        target = -steering * p.max_steer  # +1 (right) is a clockwise, negative, wheel angle
        h = dt / p.substeps
        for _ in range(p.substeps):
            s.steer += float(np.clip(target - s.steer, -p.max_steer_rate * h, p.max_steer_rate * h))
            accel = throttle * (p.max_accel if throttle > 0 else p.max_brake)
            if s.speed > 0:
                accel -= p.rolling + p.drag * s.speed**2
            s.speed = float(np.clip(s.speed + accel * h, 0.0, p.max_speed))
            s.yaw += s.speed / p.wheelbase * np.tan(s.steer) * h
            s.x += s.speed * np.cos(s.yaw) * h
            s.y += s.speed * np.sin(s.yaw) * h
        s.yaw = float((s.yaw + np.pi) % (2 * np.pi) - np.pi)

    def footprint(self) -> np.ndarray:
        """The four corners and the centre of the body, (5, 2)."""
        s, p = self.state, self.params
        f, r = s.heading, np.array([s.heading[1], -s.heading[0]])
        hl, hw = p.length / 2, p.width / 2
        c = s.position
        return np.stack(
            [c + f * hl + r * hw, c + f * hl - r * hw, c - f * hl + r * hw, c - f * hl - r * hw, c]
        )

    def circles(self) -> np.ndarray:
        """Centres of three discs of radius width/2 + 0.05 covering the body, for collisions."""
        s, p = self.state, self.params
        offsets = np.array([-(p.length / 2 - p.width / 2), 0.0, p.length / 2 - p.width / 2])
        return s.position[None] + offsets[:, None] * s.heading[None]

    @property
    def circle_radius(self) -> float:
        return self.params.width / 2 + 0.05
