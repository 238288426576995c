"""One episode of driving: a town, the ego car on a planned route, traffic, pedestrians, and the
per-step checks; optionally the cameras.

`Simulation.step` is the one stepping path of the simulator: collection, the gym environment, the
benchmark and the throughput measurement all call it. In order, it lets the traffic and the
pedestrians move, moves the ego car through the solid world, updates the route and the
infractions, and renders the cameras (when the simulation has a renderer). Seeded and
deterministic.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from lerobot_cil.contract import COMMAND_COLUMN, HEADING_COLUMN, SPEED_COLUMN
from lerobot_cil.sim import kernels
from lerobot_cil.sim.blocked import RECORD_MIN_S, StallWatch
from lerobot_cil.sim.collisions import BodyCollider
from lerobot_cil.sim.episode_log import EpisodeLog
from lerobot_cil.sim.infractions import InfractionCounter, Infractions, check
from lerobot_cil.sim.pedestrians import Pedestrians
from lerobot_cil.sim.planner import Progress, Route, nearest_lane_point, plan
from lerobot_cil.sim.town import Town
from lerobot_cil.sim.traffic import Traffic
from lerobot_cil.sim.vehicle import Vehicle, VehicleState

# Bumped whenever a change makes the same seeds drive differently (collected data, benchmark
# numbers): results and datasets record it, and `lerobot-cil reproduce` redoes stale stages.
SIMULATOR_VERSION = 2
SUCCESS_RADIUS = 2.0  # metres from the goal
REPLAN_DISTANCE = 5.0  # metres off the route after which the planner plans anew, as CARLA's does
TIMEOUT_SPEED = 10.0 / 3.6  # m/s: CoRL2017's timeout is the route length at 10 km/h ...
TIMEOUT_MARGIN = 10.0  # ... plus 10 s
# State columns of the goal-conditional baseline: the goal in the car's frame, metres.
GOAL_COLUMNS = ("goal.x", "goal.y")
STATE_COLUMNS = (
    SPEED_COLUMN,
    COMMAND_COLUMN,
    HEADING_COLUMN,
    *GOAL_COLUMNS,
)  # what `Simulation.state` can give


def timeout_s(route: Route) -> float:
    return route.length / TIMEOUT_SPEED + TIMEOUT_MARGIN


def goal_in_car_frame(x: float, y: float, yaw: float, goal: np.ndarray) -> np.ndarray:
    """The goal relative to the car, in the car's own frame: x forward, y to the left (metres).

    The paper's goal-conditional baseline gets "a vector pointing to the goal, in the car's
    coordinate system"; collection, the environment and the benchmark all compute it here.
    """
    dx, dy = float(goal[0]) - x, float(goal[1]) - y
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * dx + s * dy, -s * dx + c * dy], dtype=np.float32)


@dataclass
class StepResult:
    infractions: Infractions  # what the car is doing wrong now
    onsets: dict[str, bool]  # which of them are new (counted) this step
    success: bool
    timed_out: bool
    off_map: bool  # the car left the mapped town: the episode ends, failed
    distance: float  # metres driven this step
    blocked: bool = False  # still since a collision for `end_when_blocked_s`: ends it, failed

    @property
    def done(self) -> bool:
        return self.success or self.timed_out or self.off_map or self.blocked

    @property
    def end(self) -> str | None:
        """Why the episode ended: goal, timeout, off_map or blocked (None while it goes on)."""
        if self.success:
            return "goal"
        if self.off_map:
            return "off_map"
        if self.blocked:
            return "blocked"
        return "timeout" if self.timed_out else None


@dataclass
class Simulation:
    town: Town
    route: Route
    vehicles: int = 0
    seed: int = 0
    pedestrians: int = 0
    fps: int = 10
    time_limit: float | None = None  # seconds; default: the CoRL2017 timeout of the route
    renderer: object | None = None  # a TownRenderer with its weather set: frames after every step
    # End the episode, failed, once the car has stood still this long since a collision (blocked.py);
    # None: only the timeout ends a stuck car's episode.
    end_when_blocked_s: float | None = None
    ego: Vehicle = field(init=False)
    traffic: Traffic = field(init=False)
    # The command from elsewhere than the planner (a mission: sim/mission.py), set every step by
    # whoever gives it; None: the planner's.
    command_override: int | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.end_when_blocked_s is not None and self.end_when_blocked_s < RECORD_MIN_S:
            # Shorter spells are not recorded: an episode ended by one would not show why.
            raise ValueError(
                f"end_when_blocked_s must be at least {RECORD_MIN_S} s, got {self.end_when_blocked_s}"
            )
        start, tangent = self.route.path.points[0], self.route.path.tangents[0]
        self.ego = Vehicle(
            VehicleState(float(start[0]), float(start[1]), float(np.arctan2(tangent[1], tangent[0])))
        )
        self.collider = BodyCollider(self.town, self.ego.params)
        rng = np.random.default_rng(self.seed)
        keep_clear = [start, *self.route.path.points[:: max(1, len(self.route.path.points) // 8)][:2]]
        self.traffic = Traffic(self.town, self.vehicles, rng, avoid=keep_clear)
        self.walkers = Pedestrians(self.town, self.pedestrians, rng, avoid=keep_clear)
        self.progress = Progress(self.route)
        self.time = 0.0
        self.distance = 0.0
        if self.time_limit is None:
            self.time_limit = timeout_s(self.route)
        self.trajectory: list[np.ndarray] = [start.copy()]
        self.planned = self.route  # the first plan (the one the benchmark's timeout is based on)
        self.goal = self.route.goal.copy()  # stays put when the planner replans
        self.replans = 0
        self.counter = InfractionCounter(self.dt)
        self.stalls = StallWatch(float(start[0]), float(start[1]))
        self._heading_yaw: float | None = None  # see `_ego_heading`
        self.log = EpisodeLog(self.town)
        self.log.update(self.ego.state.position, self._ego_heading(), self.command, self.walkers.positions())
        self.frames: dict[str, np.ndarray] = {}
        self._render()

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def command(self) -> int:
        return self.progress.command if self.command_override is None else self.command_override

    @property
    def speed(self) -> float:
        return self.ego.state.speed

    def state(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """`observation.state` with the given columns (from STATE_COLUMNS), float32."""
        s = self.ego.state
        values = {
            SPEED_COLUMN: s.speed,
            COMMAND_COLUMN: float(self.command),
            # yaw is counter-clockwise from +x (east); the contract's heading is a compass's.
            HEADING_COLUMN: (90.0 - math.degrees(s.yaw)) % 360.0,
        }
        if any(n in GOAL_COLUMNS for n in names):
            values.update(
                zip(GOAL_COLUMNS, goal_in_car_frame(s.x, s.y, s.yaw, self.goal).tolist(), strict=True)
            )
        unknown = [n for n in names if n not in values]
        if unknown:
            raise ValueError(f"the simulator has no state columns {unknown}; it has {list(STATE_COLUMNS)}")
        return np.array([values[n] for n in names], dtype=np.float32)

    def other_centres(self) -> np.ndarray:
        return self.traffic.centres()

    def expert_inputs(self) -> tuple[np.ndarray, set[int], np.ndarray]:
        """What the expert needs besides its own car: other cars, busy junctions, walkers."""
        return self.other_centres(), self.busy_nodes(), self.walkers.positions()

    def _ego_heading(self) -> np.ndarray:
        """`VehicleState.heading` of the ego car now, computed once per yaw (the same float object:
        a step needs the heading it ends with, and the next one starts with the same). Shared by
        the calls of a step and the next: read it, never write it."""
        yaw = self.ego.state.yaw
        if yaw is not self._heading_yaw:
            self._heading_yaw, self._heading = yaw, self.ego.state.heading
        return self._heading

    def distance_to_goal(self) -> float:
        return math.hypot(self.ego.state.x - self.goal[0], self.ego.state.y - self.goal[1])

    # --- intersections ---------------------------------------------------------------------------

    def _claim_intersections(self) -> None:
        """The ego car asks for the next intersection of its route in time to stop, once nothing
        is between it and the junction, and gives it back when it has crossed. Once it could no
        longer stop before a junction it holds, no other car may take that junction from it."""
        s, speed, traffic = self.progress.s, self.ego.state.speed, self.traffic
        traffic.ego_committed = set()
        for node, _, s_enter, s_exit in self.route.turns:
            if s > s_exit + 0.5:
                traffic.release(node, traffic.EGO)
                continue
            if s >= s_enter - (speed**2 / 5.0 + 6.0) and self._clear_until(s_enter):
                traffic.request(node, traffic.EGO)
            stopping = speed**2 / (2 * 3.0) + 1.0  # metres to stop at a firm 3 m/s^2
            if traffic.holders.get(node) == traffic.EGO and s >= s_enter - stopping:
                traffic.ego_committed.add(node)
            break

    def _clear_until(self, s_end: float) -> bool:
        path = self.route.path
        return kernels.clear_between(
            path.s, path.points, self.progress.s + 2.0, s_end, self.other_centres(), 2.4
        )

    def busy_nodes(self) -> set[int]:
        """Intersections the ego car must wait before: held by other cars, and the next one on
        its route until it holds that one itself."""
        busy = self.traffic.busy_nodes(self.traffic.EGO)
        s = self.progress.s
        for node, _, _, s_exit in self.route.turns:
            if s <= s_exit:
                if self.traffic.holders.get(node) != self.traffic.EGO:
                    busy.add(node)
                break
        return busy

    def _replan(self) -> bool:
        """A new route to the same goal from the lane the car is on (after a missed turn)."""
        here = nearest_lane_point(self.town, self.ego.state.position, self.ego.state.heading)
        if here is None:
            return False  # off the lanes: wait until the car is back on one
        try:
            route = plan(self.town, here, self.route.goal_point)
        except ValueError:
            return False
        holders = self.traffic.holders
        for node in [n for n, who in holders.items() if who == self.traffic.EGO]:
            del holders[node]
        self.route, self.progress = route, Progress(route)
        self.progress.update(self.ego.state.position)
        self.replans += 1
        return True

    # --- the step --------------------------------------------------------------------------------

    def step(self, steering: float, throttle: float) -> StepResult:
        ego, start = self.ego, self.ego.state
        before, heading = start.position, self._ego_heading()
        self._claim_intersections()
        discs = self.collider.discs_of(before, heading)
        ahead = before + heading * min(3.0, start.speed)  # where the ego car is about to be
        self.traffic.step(self.dt, discs, ahead, self.walkers.positions())
        self.walkers.step_among(self.dt, self.traffic, before, heading, start.speed, discs)
        candidates = ego.substep_rows(steering, throttle, self.dt)
        ego.state, _, off_map = self.collider.resolve(
            ego.state, candidates, self.traffic.circles(), self.walkers.positions()
        )
        position = ego.state.position  # a new array
        x, y = ego.state.x, ego.state.y
        self.progress.update(position)
        route_x, route_y = self.route.path.points[self.progress.index].tolist()
        if math.hypot(x - route_x, y - route_y) > REPLAN_DISTANCE:
            self._replan()
        self.time += self.dt
        moved = math.hypot(x - start.x, y - start.y)
        self.distance += moved
        self.trajectory.append(position)
        infractions = check(self.town, ego, self.collider.contacts.touching)
        onsets = self.counter.update(infractions)
        self.log.update(position, self._ego_heading(), self.command, self.walkers.positions())
        success = self.distance_to_goal() <= SUCCESS_RADIUS
        timed_out = (not success) and self.time >= self.time_limit
        still = self.stalls.update(self.time, x, y, onsets, any(self.collider.contacts.touching.values()))
        blocked = (
            not success and self.end_when_blocked_s is not None and still >= self.end_when_blocked_s - 1e-9
        )
        self._render()
        return StepResult(infractions, onsets, success, timed_out, off_map and not success, moved, blocked)

    def _render(self) -> None:
        if self.renderer is None:
            return
        self.renderer.set_traffic(self.traffic.centres(), self.traffic.yaws(), self.traffic.colors.tolist())
        self.renderer.set_pedestrians(self.walkers.positions())
        s = self.ego.state
        self.frames = self.renderer.render(s.x, s.y, s.yaw)


__all__ = [
    "GOAL_COLUMNS",
    "STATE_COLUMNS",
    "Simulation",
    "StepResult",
    "goal_in_car_frame",
    "timeout_s",
]
