"""A kinematic bicycle model (turning about the rear axle) with steering-rate, acceleration and
braking limits.

Controls follow the dataset contract: steering -1 full left ... +1 full right, throttle +1 full
forward ... -1 full brake (the car brakes to a stop; it does not reverse).
"""

import math
from dataclasses import dataclass

import numpy as np

from lerobot_cil.sim import kernels

MAX_SUBSTEP_M = 0.3  # metres the car may move in one integration substep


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
        self.state = self.substeps(steering, throttle, dt)[-1]

    def substeps(self, steering: float, throttle: float, dt: float) -> list[VehicleState]:
        """The states after each integration substep of `dt` seconds, without moving the car."""
        return [VehicleState(*row) for row in self.substep_rows(steering, throttle, dt).tolist()]

    def substep_rows(self, steering: float, throttle: float, dt: float) -> np.ndarray:
        """`substeps` as (n, 5) rows of (x, y, yaw, speed, steer): the world checks them for
        collisions before committing one. Substeps are short enough that no part of the body
        moves more than `MAX_SUBSTEP_M` in one (no tunnelling through poles)."""
        p, s = self.params, self.state
        if not (math.isfinite(steering) and math.isfinite(throttle)):
            raise ValueError(f"controls must be finite, got steering={steering}, throttle={throttle}")
        steering, throttle = min(max(float(steering), -1.0), 1.0), min(max(float(throttle), -1.0), 1.0)
        target = -steering * p.max_steer  # +1 (right) is a clockwise, negative, wheel angle
        fastest = min(p.max_speed, s.speed + p.max_accel * dt)
        n = max(p.substeps, math.ceil(fastest * dt / MAX_SUBSTEP_M))
        accel = throttle * (p.max_accel if throttle > 0 else p.max_brake)
        return kernels.bicycle_substeps(
            s.x, s.y, s.yaw, s.speed, s.steer, target, accel, n, dt / n, p.wheelbase, p.max_steer_rate,
            p.rolling, p.drag, p.max_speed,
        )  # fmt: skip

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
