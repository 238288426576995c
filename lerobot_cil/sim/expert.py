"""The scripted expert: pure-pursuit lane-centre tracking, curvature-aware speed control, and
keeping its distance from vehicles on its path. It knows the route; the planner's commands are
for the learner."""

import math
from dataclasses import dataclass

import numpy as np

from lerobot_cil.sim import kernels
from lerobot_cil.sim.planner import Progress, Route
from lerobot_cil.sim.vehicle import Vehicle


@dataclass(frozen=True)
class ExpertParams:
    cruise: float = 7.0  # m/s (about 25 km/h)
    lateral_accel: float = 2.0  # m/s^2 allowed in curves
    comfort_brake: float = 2.5  # m/s^2 used to plan slowing down
    lookahead_min: float = 4.0
    lookahead_gain: float = 0.6  # s
    speed_gain: float = 0.6  # throttle per m/s of error
    stop_gap: float = 3.0  # metres kept to a vehicle ahead


def _points(points: np.ndarray | None) -> np.ndarray:
    return _NONE if points is None else np.ascontiguousarray(points, dtype=np.float64)


_NONE = np.zeros((0, 2))
_MARGINS2 = (2.4**2, 2.6**2)  # squared: of a vehicle, of a walker to the path ahead


class Expert:
    def __init__(self, route: Route, params: ExpertParams | None = None):
        self.route = route
        self.params = params or ExpertParams()
        self.progress = Progress(route)
        p = self.params
        path = route.path
        yaw = np.unwrap(np.arctan2(path.tangents[:, 1], path.tangents[:, 0]))
        ds = np.maximum(np.gradient(path.s), 1e-6)
        curvature = np.abs(np.gradient(yaw) / ds)
        curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")
        self.curve_speed = np.minimum(p.cruise, np.sqrt(p.lateral_accel / np.maximum(curvature, 1e-6)))
        # Speed allowed at s to brake into point i in time: sqrt(v_i^2 + 2 b (s_i - s)); its
        # s-independent part, so the minimum over the points ahead is one slice.
        self._braking = self.curve_speed**2 + 2 * p.comfort_brake * path.s

    def next_intersection(self, s: float) -> tuple[int, float, float] | None:
        """(node, s_enter, s_exit) of the next intersection on the route not yet left."""
        for node, _, s_enter, s_exit in self.route.turns:
            if s <= s_exit:
                return node, s_enter, s_exit
        return None

    def _wait_at_junction(self, s: float, target: float, busy_nodes) -> float:
        """Wait before an intersection another car is crossing."""
        junction = self.next_intersection(s)
        if junction is not None and junction[0] in busy_nodes and s < junction[1] - 0.5:
            target = min(target, float(np.sqrt(2 * 3.0 * max(0.0, junction[1] - 1.0 - s))))
        return target

    def act(
        self,
        vehicle: Vehicle,
        obstacles: np.ndarray | None = None,
        busy_nodes=frozenset(),
        walkers: np.ndarray | None = None,
    ) -> tuple[float, float]:
        """(steering, throttle) in the contract's ranges; `obstacles`: other cars' centres (n, 2),
        `busy_nodes`: intersections other cars are crossing, `walkers`: pedestrians (m, 2)."""
        p, state, path = self.params, vehicle.state, self.route.path
        # In one compiled call: where it is on the route (as `Progress.update`), the pure-pursuit
        # target, and the speed for the curves and for what is on its path ahead. Slow down in
        # time for curves; keep behind vehicles on the path ahead (within 2.4 m of it) and walkers
        # on the road near it (2.6 m). Only what is ahead of the front bumper (2.25 m) counts:
        # something beside the car is passing, and waiting for it would deadlock. Walkers on the
        # sidewalk are 3 m from the lane centre, outside the margin.
        self.progress.index, s, dx, dy, target = kernels.expert_pursuit(
            path.s, path.points, path.tangents, self._braking, self.progress.index, float(state.x),
            float(state.y), float(state.speed), _points(obstacles), _points(walkers), p.lookahead_min,
            p.lookahead_gain, p.cruise, p.comfort_brake, p.stop_gap, *_MARGINS2,
        )  # fmt: skip
        alpha = math.atan2(dy, dx) - state.yaw
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        wheel = math.atan2(2 * vehicle.params.wheelbase * math.sin(alpha), max(math.hypot(dx, dy), 1e-3))
        steering = min(max(-wheel / vehicle.params.max_steer, -1.0), 1.0)
        target = self._wait_at_junction(s, target, busy_nodes)
        throttle = p.speed_gain * (target - state.speed)
        if target < 0.3 and state.speed < 0.5:
            throttle = -1.0  # hold still
        return steering, min(max(throttle, -1.0), 1.0)
