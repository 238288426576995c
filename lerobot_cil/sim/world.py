"""One episode of driving: a town, the ego car on a planned route, traffic, and per-step checks.

No rendering here: `Simulation` is the physics and the bookkeeping, seeded and deterministic.
The benchmark tasks (straight, one turn, navigation) are route generators on the road graph.
"""

import itertools
from dataclasses import dataclass, field

import numpy as np

from lerobot_cil.contract import STRAIGHT
from lerobot_cil.sim.infractions import Infractions, check
from lerobot_cil.sim.pedestrians import Pedestrians
from lerobot_cil.sim.planner import (
    LanePoint,
    Progress,
    Route,
    nearest_lane_point,
    plan,
    route_from_roads,
    shortest_roads,
)
from lerobot_cil.sim.town import Town
from lerobot_cil.sim.traffic import Traffic
from lerobot_cil.sim.vehicle import Vehicle, VehicleState

SUCCESS_RADIUS = 2.0  # metres from the goal
REPLAN_DISTANCE = 5.0  # metres off the route after which the planner plans anew, as CARLA's does
TIMEOUT_SPEED = 10.0 / 3.6  # m/s: CoRL2017's timeout is the route length at 10 km/h ...
TIMEOUT_MARGIN = 10.0  # ... plus 10 s
TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")


def timeout_s(route: Route) -> float:
    return route.length / TIMEOUT_SPEED + TIMEOUT_MARGIN


@dataclass
class StepResult:
    infractions: Infractions
    success: bool
    timed_out: bool
    distance: float  # metres driven this step


@dataclass
class Simulation:
    town: Town
    route: Route
    vehicles: int = 0
    seed: int = 0
    pedestrians: int = 0
    fps: int = 10
    time_limit: float | None = None  # seconds; default: the CoRL2017 timeout of the route
    ego: Vehicle = field(init=False)
    traffic: Traffic = field(init=False)

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        start, tangent = self.route.path.points[0], self.route.path.tangents[0]
        self.ego = Vehicle(
            VehicleState(float(start[0]), float(start[1]), float(np.arctan2(tangent[1], tangent[0])))
        )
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
        self.replans = 0

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def command(self) -> int:
        return self.progress.command

    @property
    def speed(self) -> float:
        return self.ego.state.speed

    def others(self) -> np.ndarray:
        return self.traffic.circles()

    def other_centres(self) -> np.ndarray:
        poses = self.traffic.poses()
        return np.array([p for p, _ in poses]).reshape(-1, 2)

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

    def _claim_intersections(self) -> None:
        """The ego car asks for the next intersection of its route in time to stop, once nothing
        is between it and the junction, and gives it back when it has crossed."""
        s, speed, traffic = self.progress.s, self.ego.state.speed, self.traffic
        for node, _, s_enter, s_exit in self.route.turns:
            if s > s_exit + 0.5:
                traffic.release(node, traffic.EGO)
            elif s >= s_enter - (speed**2 / 5.0 + 6.0) and self._clear_until(s_enter):
                traffic.request(node, traffic.EGO)
                break
            else:
                break

    def _clear_until(self, s_end: float) -> bool:
        path, s = self.route.path, self.progress.s
        between = path.points[(path.s > s + 2.0) & (path.s <= s_end)]
        centres = self.other_centres()
        if not len(between) or not len(centres):
            return True
        return bool(np.linalg.norm(centres[:, None] - between[None], axis=-1).min() > 2.4)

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

    def expert_inputs(self) -> tuple[np.ndarray, set[int], np.ndarray]:
        """What the expert needs besides its own car: other cars, busy junctions, walkers."""
        return self.other_centres(), self.busy_nodes(), self.walkers.positions()

    def distance_to_goal(self) -> float:
        return float(np.linalg.norm(self.ego.state.position - self.route.goal))

    def step(self, steering: float, throttle: float) -> StepResult:
        before = self.ego.state.position
        self.ego.step(steering, throttle, self.dt)
        self._claim_intersections()
        walkers = self.walkers.positions()
        self.traffic.step(
            self.dt, self.ego.state.position, self.ego.state.heading, self.ego.state.speed, walkers
        )
        vehicles = np.concatenate([self.other_centres(), self.ego.state.position[None]])
        self.walkers.step(self.dt, vehicles)
        self.progress.update(self.ego.state.position)
        if (
            np.linalg.norm(self.ego.state.position - self.route.path.points[self.progress.index])
            > REPLAN_DISTANCE
        ):
            self._replan()
        self.time += self.dt
        moved = float(np.linalg.norm(self.ego.state.position - before))
        self.distance += moved
        self.trajectory.append(self.ego.state.position.copy())
        infractions = check(self.town, self.ego, self.others(), self.walkers.positions())
        success = self.distance_to_goal() <= SUCCESS_RADIUS
        return StepResult(infractions, success, (not success) and self.time >= self.time_limit, moved)


# --- routes for the benchmark tasks -----------------------------------------------------------


def _turns(town: Town, roads: list[tuple[int, int]]) -> int:
    return sum(town.connectors[(a[0], a[1], b[1])].turn != STRAIGHT for a, b in itertools.pairwise(roads))


def _walk(town: Town, rng: np.random.Generator, road: tuple[int, int], turns_wanted: int, length: float):
    """Roads from `road` on, taking exactly `turns_wanted` turns, until about `length` metres."""
    roads = [road]
    total, turns = town.lanes[road].length, 0
    while total < length:
        u, v = roads[-1]
        options = town.next_nodes(u, v)
        straight = [w for w in options if town.connectors[(u, v, w)].turn == STRAIGHT]
        turning = [w for w in options if town.connectors[(u, v, w)].turn != STRAIGHT]
        if turns < turns_wanted and turning and (not straight or rng.random() < 0.5 or total > length / 2):
            w = turning[int(rng.integers(len(turning)))]
            turns += 1
        elif straight:
            w = straight[0]
        else:
            return None
        total += town.connectors[(u, v, w)].path.length + town.lanes[(v, w)].length
        roads.append((v, w))
    return roads if turns == turns_wanted else None


def task_route(town: Town, task: str, rng: np.random.Generator) -> Route:
    """A start-goal route for one of the CoRL2017 tasks, drawn from `rng`."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")
    lanes = sorted(town.lanes)
    size = float(np.ptp(town.nodes, axis=0).max())
    for _ in range(500):
        road = lanes[int(rng.integers(len(lanes)))]
        lane = town.lanes[road]
        start_s = float(rng.uniform(1.0, max(1.0, lane.length / 3)))
        if task == "straight":
            roads = _walk(town, rng, road, 0, 50.0)
        elif task == "one_turn":
            roads = _walk(town, rng, road, 1, 60.0)
        else:
            goal = lanes[int(rng.integers(len(lanes)))]
            try:
                roads = shortest_roads(town, road, goal)
            except ValueError:
                continue
            if _turns(town, roads) < 2 or sum(town.lanes[r].length for r in roads) < 0.9 * size:
                continue
        if roads is None:
            continue
        last = town.lanes[roads[-1]]
        goal_s = float(rng.uniform(last.length / 2, last.length - 1.0))
        if len(roads) == 1 and goal_s - start_s < 20.0:
            continue
        return route_from_roads(town, roads, start_s, goal_s)
    raise RuntimeError(f"could not find a route for task {task!r} in {town.name}")


def random_route(town: Town, rng: np.random.Generator, min_length: float = 60.0) -> Route:
    """A random start and goal, at least `min_length` metres apart along the route."""
    from lerobot_cil.sim.planner import random_lane_point

    for _ in range(200):
        start, goal = random_lane_point(town, rng), random_lane_point(town, rng)
        try:
            route = plan(town, start, goal)
        except ValueError:
            continue
        if route.length >= min_length:
            return route
    raise RuntimeError(f"no route of {min_length} m found in {town.name}")


__all__ = ["TASKS", "LanePoint", "Simulation", "StepResult", "random_route", "task_route", "timeout_s"]
