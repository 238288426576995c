"""Pedestrians: they walk along the sidewalks between junctions and now and then cross the road
mid-block, when no vehicle is near. Cars (the expert and traffic) must stop for them."""

from dataclasses import dataclass, field

import numpy as np

from lerobot_cil.sim.town import ROAD_HALF_WIDTH, SIDEWALK_WIDTH, Path, Town, right_normal

SIDEWALK_OFFSET = ROAD_HALF_WIDTH + SIDEWALK_WIDTH / 2  # from the road's centre line
JUNCTION_CLEARANCE = 12.0  # metres of each road end kept free of walkers
CROSS_RATE = 0.01  # crossings started per second of walking
CLEAR_DISTANCE = 35.0  # a walker only steps on the road with no vehicle this close
KEEP_OFF = 2.5  # metres a walker keeps from any vehicle while crossing (it waits)
RADIUS = 0.3


@dataclass
class Pedestrian:
    road: tuple[int, int]
    s: float
    side: float  # +1 right of the road's a->b direction, -1 left
    speed: float
    direction: float  # +1 along a->b, -1 against
    rng: np.random.Generator = field(repr=False)
    lateral: float = 0.0  # current signed offset from the centre line (+: right of a->b)
    crossing: bool = False

    def __post_init__(self) -> None:
        self.lateral = self.side * SIDEWALK_OFFSET


class Pedestrians:
    def __init__(self, town: Town, count: int, rng: np.random.Generator, avoid: list[np.ndarray] = ()):
        self.town = town
        self.paths = {edge: Path(town.centerline(*edge)) for edge in town.edges}
        self.normals = {edge: right_normal(path.tangents) for edge, path in self.paths.items()}
        self.walkers: list[Pedestrian] = []
        self._positions: np.ndarray | None = None
        edges = [e for e in town.edges if self.paths[e].length > 2 * JUNCTION_CLEARANCE + 5]
        attempts = 0
        while edges and len(self.walkers) < count and attempts < 50 * max(count, 1):
            attempts += 1
            edge = edges[int(rng.integers(len(edges)))]
            length = self.paths[edge].length
            walker = Pedestrian(
                edge,
                float(rng.uniform(JUNCTION_CLEARANCE, length - JUNCTION_CLEARANCE)),
                float(rng.choice([-1.0, 1.0])),
                float(rng.uniform(1.0, 1.6)),
                float(rng.choice([-1.0, 1.0])),
                rng,
            )
            if any(np.linalg.norm(self.position(walker) - p) < 8.0 for p in avoid):
                continue
            self.walkers.append(walker)

    def position(self, walker: Pedestrian) -> np.ndarray:
        path = self.paths[walker.road]
        i = min(max(int(np.searchsorted(path.s, walker.s)), 0), len(path.s) - 1)
        return path.points[i] + self.normals[walker.road][i] * walker.lateral

    def positions(self) -> np.ndarray:
        """(n, 2) positions of every walker; computed once per step."""
        if self._positions is None:
            self._positions = np.array([self.position(w) for w in self.walkers]).reshape(-1, 2)
        return self._positions

    def step(self, dt: float, vehicles: np.ndarray) -> None:
        """`vehicles`: (n, 2) centres of every vehicle, the ego car included."""
        here = self.positions()
        nearest = (
            np.linalg.norm(here[:, None] - vehicles[None], axis=-1).min(axis=1)
            if len(vehicles) and len(here)
            else np.full(len(here), np.inf)
        )
        for k, walker in enumerate(self.walkers):
            if walker.crossing:
                target = -walker.side * SIDEWALK_OFFSET
                step = walker.speed * dt * np.sign(target - walker.lateral)
                walker.lateral += step
                if (
                    len(vehicles)
                    and np.linalg.norm(vehicles - self.position(walker), axis=1).min() < KEEP_OFF
                ):
                    walker.lateral -= step  # a car is in the way: wait
                    continue
                if abs(target - walker.lateral) <= abs(step):
                    walker.lateral, walker.side, walker.crossing = target, -walker.side, False
                continue
            if walker.rng.random() < CROSS_RATE * dt and nearest[k] >= CLEAR_DISTANCE:
                walker.crossing = True
                continue
            walker.s += walker.direction * walker.speed * dt
            length = self.paths[walker.road].length
            if not JUNCTION_CLEARANCE <= walker.s <= length - JUNCTION_CLEARANCE:
                walker.direction = -walker.direction  # turn back before the junction
                walker.s = min(max(walker.s, JUNCTION_CLEARANCE), length - JUNCTION_CLEARANCE)
        self._positions = None
