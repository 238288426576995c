"""Pedestrians: they walk along the sidewalks between junctions and now and then cross the road
mid-block, as CARLA's do, without looking for a crossing.

A walker steps onto the road unless a vehicle coming towards it could not stop in time (gap
acceptance: reaction time plus braking distance plus a margin), so walkers do cross in front of
approaching cars, the ego car included, that have room to stop. On the road a walker waits
for a moving vehicle near it, and passes in front of one that has stopped for it, never through
it; one that a stopped vehicle keeps waiting turns back (waiting for each other would deadlock).
All walkers are updated at once as arrays.
"""

from functools import cache

import numpy as np

from lerobot_cil.sim import kernels
from lerobot_cil.sim.network import PackedPaths
from lerobot_cil.sim.town import ROAD_HALF_WIDTH, SIDEWALK_WIDTH, Path, Town, right_normal

SIDEWALK_OFFSET = ROAD_HALF_WIDTH + SIDEWALK_WIDTH / 2  # from the road's centre line
JUNCTION_CLEARANCE = 12.0  # metres of each road end kept free of walkers
CROSS_RATE = 0.05  # crossings started per second of walking
# Gap acceptance: a vehicle approaching within margin + reaction time x speed + braking distance
# (at ACCEPTED_DECELERATION) keeps a walker on the sidewalk.
GAP_MARGIN = 7.0  # metres
REACTION_TIME = 1.0  # s
ACCEPTED_DECELERATION = 3.0  # m/s^2
KEEP_OFF = 2.0  # metres a crossing walker keeps from the body discs of a moving vehicle (it waits)
BODY_CLEARANCE = 1.4  # ... and from any vehicle's, stopped ones too: it never walks into a car
MOVING = 0.5  # m/s: a vehicle slower than this has stopped (for the walker to pass in front)
TURN_BACK_S = 2.0  # a crossing walker kept waiting this long by a stopped vehicle goes back
RADIUS = 0.3


@cache
def _sidewalks(town: Town) -> PackedPaths:
    """The centre line of every road, packed (built once per town); walkers keep to its sides."""
    return PackedPaths([Path(town.centerline(*edge)) for edge in town.edges])


class Pedestrians:
    def __init__(self, town: Town, count: int, rng: np.random.Generator, avoid: list[np.ndarray] = ()):
        self.town = town
        self.rng = rng
        self.paths = _sidewalks(town)
        usable = [k for k, length in enumerate(self.paths.length) if length > 2 * JUNCTION_CLEARANCE + 5]
        edge, s, side, speed, direction = [], [], [], [], []
        attempts = 0
        while usable and len(edge) < count and attempts < 50 * max(count, 1):
            attempts += 1
            k = usable[int(rng.integers(len(usable)))]
            along = float(rng.uniform(JUNCTION_CLEARANCE, self.paths.length[k] - JUNCTION_CLEARANCE))
            which = float(rng.choice([-1.0, 1.0]))
            pace, heading = float(rng.uniform(1.0, 1.6)), float(rng.choice([-1.0, 1.0]))
            position, tangent = self.paths.pose(np.array([k]), np.array([along]))
            spot = position[0] + right_normal(tangent)[0] * which * SIDEWALK_OFFSET
            if any(np.linalg.norm(spot - p) < 8.0 for p in avoid):
                continue
            edge.append(k)
            s.append(along)
            side.append(which)
            speed.append(pace)
            direction.append(heading)
        self.edge = np.array(edge, dtype=np.int64)
        self.s = np.array(s, dtype=np.float64)
        self.side = np.array(side)  # +1 right of the road's a->b direction, -1 left
        self.speed = np.array(speed)
        self.direction = np.array(direction)  # +1 along a->b, -1 against
        self.lateral = self.side * SIDEWALK_OFFSET  # signed offset from the centre line (+: right)
        self.crossing = np.zeros(len(edge), dtype=bool)
        self.waited = np.zeros(len(edge))  # seconds a crossing walker has been held up
        self._high = self.paths.length[self.edge] - JUNCTION_CLEARANCE  # the far end of the walk
        self._positions: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.edge)

    def positions(self) -> np.ndarray:
        """(n, 2) positions of every walker; computed once per step (by `step`, with the centre line
        and normal under each walker). Whoever moves a walker otherwise sets `_positions` to None."""
        if self._positions is None:
            self._positions, self._centre, self._normal = kernels.beside_paths(
                *self.paths.arrays, self.edge, self.s, self.lateral
            )
        return self._positions

    def step(
        self,
        dt: float,
        vehicles: np.ndarray,
        headings: np.ndarray,
        speeds: np.ndarray,
        bodies: np.ndarray,
        body_speeds: np.ndarray,
    ) -> None:
        """`vehicles`, `headings`, `speeds`: centre, unit heading and speed of every vehicle, the
        ego car included; `bodies`: (k, 2) the body disc centres of all of them, `body_speeds`
        the speed of the vehicle each disc belongs to."""
        if not len(self):
            return
        vehicles = np.ascontiguousarray(vehicles, dtype=np.float64).reshape(-1, 2)
        headings = np.ascontiguousarray(headings, dtype=np.float64).reshape(-1, 2)
        speeds, body_speeds = np.asarray(speeds, dtype=np.float64), np.asarray(body_speeds, dtype=np.float64)
        bodies = np.ascontiguousarray(bodies, dtype=np.float64).reshape(-1, 2)
        if not len(vehicles) == len(headings) == len(speeds) or len(bodies) != len(body_speeds):
            raise ValueError(
                f"{len(vehicles)} vehicles with {len(headings)} headings and {len(speeds)} speeds, "
                f"{len(bodies)} body discs with {len(body_speeds)} speeds: each needs one of each"
            )
        self._step(kernels.walkers_step, dt, vehicles, headings, speeds, bodies, body_speeds)

    def step_among(
        self, dt: float, traffic, ego: np.ndarray, ego_heading: np.ndarray, ego_speed: float, ego_discs
    ) -> None:
        """`step` among a `Traffic` and the ego car (its position, unit heading, speed and (3, 2)
        body discs), in one compiled call that gathers them (`kernels.fleet`)."""
        if not len(self):
            return
        cars, headings = traffic.poses()
        self._step(
            kernels.walkers_step_among, dt, cars, headings, traffic.speed, traffic.circles(), ego, ego_heading,
            float(ego_speed), ego_discs,
        )  # fmt: skip

    def _step(self, kernel, dt: float, *vehicles) -> None:
        # Crossing walkers move towards the far sidewalk unless a vehicle is in the way; the others
        # walk along the sidewalk, turning back before the junctions, and now and then decide to cross.
        here = self.positions()  # also the centre line and normal under each walker
        self._positions, self._centre, self._normal = kernel(
            *self.paths.arrays, self.edge, self.s, self.lateral, self.side, self.speed, self.direction,
            self.crossing, self.waited, self._high, here, self._centre, self._normal, self.rng.random(len(self)),
            *vehicles, dt, SIDEWALK_OFFSET, MOVING, BODY_CLEARANCE**2, KEEP_OFF**2, TURN_BACK_S, CROSS_RATE * dt,
            GAP_MARGIN, REACTION_TIME, ACCEPTED_DECELERATION, JUNCTION_CLEARANCE,
        )  # fmt: skip
