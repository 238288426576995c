"""Other vehicles: they follow lanes, take random turns at nodes and keep their distance.

They move exactly along lane-centre paths (no lateral dynamics) and slow down for anything in a
cone ahead of them, the ego car included, so they never drive into it from behind.
"""

from dataclasses import dataclass, field

import numpy as np

from lerobot_cil.sim.planner import LanePoint
from lerobot_cil.sim.town import Path, Town
from lerobot_cil.sim.vehicle import VehicleParams

CAR = VehicleParams()


@dataclass
class TrafficCar:
    town: Town
    road: tuple[int, int]
    s: float
    cruise: float  # m/s
    color: int
    rng: np.random.Generator = field(repr=False)
    speed: float = 0.0
    on_connector: tuple[int, int, int] | None = None
    next_node: int | None = None

    def __post_init__(self) -> None:
        self._choose_next()

    def _choose_next(self) -> None:
        u, v = self.road
        options = self.town.next_nodes(u, v)
        self.next_node = options[int(self.rng.integers(len(options)))]

    @property
    def piece(self) -> Path:
        if self.on_connector is not None:
            return self.town.connectors[self.on_connector].path
        return self.town.lanes[self.road]

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.piece.at(self.s)

    def advance(self, distance: float) -> None:
        self.s += distance
        while self.s > self.piece.length:
            self.s -= self.piece.length
            if self.on_connector is None:
                u, v = self.road
                self.on_connector = (u, v, int(self.next_node))
            else:
                _, v, w = self.on_connector
                self.on_connector = None
                self.road = (v, w)
                self._choose_next()

    def ahead_points(self, distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Points of the path ahead (up to `distance` m) and how far along each one is."""
        piece = self.piece
        keep = (piece.s > self.s) & (piece.s <= self.s + distance)
        points, along = [piece.points[keep]], [piece.s[keep] - self.s]
        rest = distance - (piece.length - self.s)
        if rest > 0:
            if self.on_connector is None:
                nxt = self.town.connectors[(self.road[0], self.road[1], int(self.next_node))].path
            else:
                nxt = self.town.lanes[(self.on_connector[1], self.on_connector[2])]
            keep = nxt.s <= rest
            points.append(nxt.points[keep])
            along.append(nxt.s[keep] + piece.length - self.s)
        return np.concatenate(points), np.concatenate(along)

    @property
    def turning(self) -> bool:
        return self.on_connector is not None and self.town.connectors[self.on_connector].turn != 2


class Traffic:
    def __init__(self, town: Town, count: int, rng: np.random.Generator, avoid: list[np.ndarray] = ()):
        self.town = town
        self.cars: list[TrafficCar] = []
        self.holders: dict[int, int] = {}  # intersection -> the car crossing it (EGO: the ego car)
        self._poses: list[tuple[np.ndarray, np.ndarray]] | None = None
        roads = sorted(town.lanes)
        taken = [np.asarray(p) for p in avoid]
        attempts = 0
        while len(self.cars) < count and attempts < 50 * max(count, 1):
            attempts += 1
            u, v = roads[int(rng.integers(len(roads)))]
            lane = town.lanes[(u, v)]
            if lane.length < 6:
                continue
            point = LanePoint(u, v, float(rng.uniform(2.0, lane.length - 2.0)))
            position, _ = lane.at(point.s)
            if any(np.linalg.norm(position - p) < 15.0 for p in taken):
                continue
            taken.append(position)
            self.cars.append(
                TrafficCar(town, (u, v), point.s, float(rng.uniform(4.5, 7.0)), int(rng.integers(8)), rng)
            )

    def poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(position, heading) of every car; computed once per step."""
        if self._poses is None:
            self._poses = [car.pose() for car in self.cars]
        return self._poses

    # --- intersections: one vehicle at a time, granted on request -------------------------------

    EGO = -1  # holder id of the ego car

    def request(self, node: int, who: int) -> bool:
        """Asks to cross `node`; true when `who` holds it (now or already)."""
        holder = self.holders.get(node)
        if holder is None:
            self.holders[node] = who
            return True
        return holder == who

    def release(self, node: int, who: int) -> None:
        if self.holders.get(node) == who:
            del self.holders[node]

    def busy_nodes(self, who: int = EGO) -> set[int]:
        """Intersections held by someone other than `who`."""
        return {node for node, holder in self.holders.items() if holder != who}

    def step(
        self,
        dt: float,
        ego_position: np.ndarray,
        ego_heading: np.ndarray,
        ego_speed: float = 0.0,
        walkers: np.ndarray | None = None,
    ) -> None:
        """`walkers`: (n, 2) pedestrian positions, also kept clear of."""
        poses = self.poses()
        ahead = ego_position + ego_heading * min(3.0, ego_speed)  # where the ego car is about to be
        centres = np.array([p for p, _ in poses] + [ego_position, ahead])
        if walkers is not None and len(walkers):
            centres = np.concatenate([centres, walkers])
        gaps = self._gaps(centres)
        for k, car in enumerate(self.cars):
            gap = gaps[k]
            target = car.cruise * (0.6 if car.turning else 1.0)
            target = min(target, max(0.0, 0.8 * (gap - 2.5)))
            if car.on_connector is None:
                u, v = car.road
                self.release(u, k)  # left the previous intersection
                if self.town.is_intersection(v):
                    remaining = self.town.lanes[car.road].length - car.s
                    asks = remaining <= car.speed**2 / 8.0 + 3.0 and gap >= remaining
                    if not (asks and self.request(v, k)):
                        target = min(target, float(np.sqrt(2 * 3.0 * max(0.0, remaining - 0.5))))
            accel = min(max((target - car.speed) / dt, -6.0), 2.0)
            car.speed = max(0.0, car.speed + accel * dt)
            car.advance(car.speed * dt)
        self._poses = None

    def _gaps(self, centres: np.ndarray) -> np.ndarray:
        """For every car, the free distance ahead along its path: anything within a car's width
        of the path (other cars, the ego car, walkers) is kept clear of. Only what is ahead of
        the front bumper counts; what is beside the car is passing, not in the way."""
        gaps = np.full(len(self.cars), np.inf)
        pieces = [car.ahead_points(18.0) for car in self.cars]
        pieces = [(p[a > CAR.length / 2], a[a > CAR.length / 2]) for p, a in pieces]
        counts = np.array([len(a) for _, a in pieces], dtype=int)
        if not counts.sum():
            return gaps
        points = np.concatenate([p for p, _ in pieces])
        along = np.concatenate([a for _, a in pieces])
        owner = np.repeat(np.arange(len(self.cars)), counts)
        d2 = ((centres[:, None, :] - points[None]) ** 2).sum(-1)  # (centres, all path points)
        d2[owner, np.arange(len(owner))] = np.inf  # a car is not in its own way
        first = np.where(d2.min(axis=0) < 2.2**2, along, np.inf)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        nonempty = counts > 0
        gaps[nonempty] = np.minimum.reduceat(first, starts[nonempty]) - CAR.length / 2
        return gaps

    def circles(self) -> np.ndarray:
        """(cars, 3, 2) disc centres of every car's body, as for the ego car."""
        offset = CAR.length / 2 - CAR.width / 2
        out = [p[None] + np.array([-offset, 0.0, offset])[:, None] * h[None] for p, h in self.poses()]
        return np.array(out).reshape(-1, 3, 2)
