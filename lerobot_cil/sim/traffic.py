"""Other vehicles: they follow lanes, take random turns at nodes and keep their distance.

They move exactly along lane-centre paths (no lateral dynamics), all cars at once as arrays. Each
keeps clear of whatever is on its path ahead (cars, walkers, the ego car's body): the world is
solid for them too. Intersections are crossed by one vehicle at a time, on request. Not every
driver yields to the ego car: a `YIELDING_SHARE` of them also keep clear of where the ego car is
about to be and respect its claim on an intersection; the others take an intersection the ego
car has claimed as long as it can still stop before it, so the ego car has to give way.
"""

from functools import cache

import numpy as np

from lerobot_cil.contract import STRAIGHT
from lerobot_cil.sim import kernels
from lerobot_cil.sim.collisions import disc_offsets
from lerobot_cil.sim.network import PackedPaths
from lerobot_cil.sim.town import Town
from lerobot_cil.sim.vehicle import VehicleParams

CAR = VehicleParams()
YIELDING_SHARE = 0.5
LOOK_AHEAD = CAR.length / 2 + np.arange(12) * 1.4  # metres from the centre: the path each car checks
PATH_CLEARANCE = 2.2  # anything this close to a car's path ahead is in its way
_DISC_OFFSETS = disc_offsets(CAR)  # along the heading, as the ego car's
STOP_MARGIN = 0.3  # metres a car keeps to what blocks it, whatever its speed
_NEAR2 = (LOOK_AHEAD[-1] + PATH_CLEARANCE) ** 2  # only what is this near a car can be on its path


@cache
def _lane_network(town: Town) -> tuple[dict, dict, PackedPaths, np.ndarray]:
    """Every lane and connector of a town as one packed set of paths (built once per town)."""
    lanes, connectors = sorted(town.lanes), sorted(town.connectors)
    lane_piece = {road: k for k, road in enumerate(lanes)}
    connector_piece = {key: len(lanes) + k for k, key in enumerate(connectors)}
    paths = PackedPaths([town.lanes[r] for r in lanes] + [town.connectors[c].path for c in connectors])
    turning = np.array([False] * len(lanes) + [town.connectors[c].turn != STRAIGHT for c in connectors])
    return lane_piece, connector_piece, paths, turning


class Traffic:
    EGO = -1  # holder id of the ego car at intersections

    def __init__(self, town: Town, count: int, rng: np.random.Generator, avoid: list[np.ndarray] = ()):
        self.town = town
        self.rng = rng
        self._lane_piece, self._connector_piece, self.paths, self._slow = _lane_network(town)
        lanes = sorted(town.lanes)
        self.holders: dict[int, int] = {}  # intersection -> the vehicle crossing it (EGO: the ego car)
        self.ego_committed: set[int] = set()  # intersections the ego car can no longer stop before
        self.taken_from_ego = 0  # times a driver took an intersection the ego car had claimed
        roads: list[tuple[int, int]] = []  # lane of each car (the lane it is on or has just left)
        s, cruise, colors, yields = [], [], [], []
        taken = [np.asarray(p) for p in avoid]
        attempts = 0
        while len(roads) < count and attempts < 50 * max(count, 1):
            attempts += 1
            road = lanes[int(rng.integers(len(lanes)))]
            lane = town.lanes[road]
            if lane.length < 6:
                continue
            along = float(rng.uniform(2.0, lane.length - 2.0))
            position, _ = lane.at(along)
            if any(np.linalg.norm(position - p) < 15.0 for p in taken):
                continue
            taken.append(position)
            roads.append(road)
            s.append(along)
            cruise.append(float(rng.uniform(4.5, 7.0)))
            colors.append(int(rng.integers(8)))
            yields.append(bool(rng.random() < YIELDING_SHARE))
        n = len(roads)
        self.roads = roads
        self.on_connector = np.zeros(n, dtype=bool)
        self.piece = np.array([self._lane_piece[r] for r in roads], dtype=np.int64)
        self.next_node = [self._choose_next(r) for r in roads]
        self.next_piece = np.array(
            [self._connector_piece[(*r, w)] for r, w in zip(roads, self.next_node, strict=True)],
            dtype=np.int64,
        )
        self.s = np.array(s, dtype=np.float64)
        self.speed = np.zeros(n)
        self.cruise = np.array(cruise)
        self.colors = np.array(colors, dtype=np.int64)
        self.yields = np.array(yields, dtype=bool)
        self.next_junction = np.array([v for _, v in roads], dtype=np.int64)  # the node each lane leads to
        self.holding = np.zeros(n, dtype=bool)  # whether a car holds that node
        self._at_junction = np.array([town.is_intersection(v) for v in range(len(town.nodes))])
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # see `_placed`
        # Each step's plan (see `_plan`), written in place.
        self._gaps, self._target, self._remaining = np.empty(n), np.empty(n), np.empty(n)
        self._approaching, self._asks = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)

    def __len__(self) -> int:
        return len(self.roads)

    def _choose_next(self, road: tuple[int, int]) -> int:
        options = self.town.next_nodes(*road)
        return options[int(self.rng.integers(len(options)))]

    # --- where the cars are -----------------------------------------------------------------

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 2) and unit headings (n, 2) of every car; computed once per step."""
        return self._placed()[:2]

    def _placed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`poses` and `circles`, computed together once per step."""
        if self._cache is None:
            self._cache = kernels.path_poses_discs(*self.paths.arrays, self.piece, self.s, _DISC_OFFSETS)
        return self._cache

    def yaws(self) -> np.ndarray:
        heading = self.poses()[1]
        return np.arctan2(heading[:, 1], heading[:, 0])

    def centres(self) -> np.ndarray:
        return self._placed()[0]

    def circles(self) -> np.ndarray:
        """(cars, 3, 2) disc centres of every car's body, as for the ego car."""
        return self._placed()[2]

    # --- intersections: one vehicle at a time, granted on request -----------------------------

    def request(self, node: int, who: int, yields: bool = True) -> bool:
        """Asks to cross `node`; true when `who` holds it (now or already). A car that does not
        yield takes a claim of the ego car's that the ego car can still give up."""
        holder = self.holders.get(node)
        if holder is None or (holder == self.EGO and not yields and node not in self.ego_committed):
            self.taken_from_ego += holder == self.EGO
            self.holders[node] = who
            return True
        return holder == who

    def release(self, node: int, who: int) -> None:
        if self.holders.get(node) == who:
            del self.holders[node]

    def busy_nodes(self, who: int = EGO) -> set[int]:
        """Intersections held by someone other than `who`."""
        return {node for node, holder in self.holders.items() if holder != who}

    # --- one step --------------------------------------------------------------------------------

    def _plan(self, ego_discs: np.ndarray, ego_ahead: np.ndarray, walkers: np.ndarray) -> int:
        """`kernels.traffic_plan` of this step, into `_gaps`, `_target`, `_remaining`,
        `_approaching` and `_asks`; returns how many cars ask for their intersection. The gaps are
        the free distance ahead of every car's front bumper along its path: anything within
        PATH_CLEARANCE of the path (other cars, walkers, the ego car; for yielding cars also where
        the ego car is about to be) is kept clear of. What is beside a car is passing it."""
        return kernels.traffic_plan(
            *self.paths.arrays, self._slow, self._at_junction, self.piece, self.s, self.next_piece,
            self.yields, self.speed, self.cruise, self.on_connector, self.holding, self.next_junction,
            self.centres(), ego_discs, walkers, ego_ahead, LOOK_AHEAD, _NEAR2, PATH_CLEARANCE**2,
            CAR.length / 2, self._gaps, self._target, self._remaining, self._approaching, self._asks,
        )  # fmt: skip

    def step(
        self,
        dt: float,
        ego_discs: np.ndarray,
        ego_ahead: np.ndarray,
        walkers: np.ndarray | None = None,
    ) -> None:
        """`ego_discs`: (3, 2) the ego car's body; `ego_ahead`: (2,) where it is about to be;
        `walkers`: (m, 2) pedestrian positions."""
        if not len(self):
            return
        walkers = np.zeros((0, 2)) if walkers is None else walkers
        # Before an intersection: ask for it once close and nothing is in between; wait until granted.
        if self._plan(ego_discs, ego_ahead, walkers):
            for k in self._asks.nonzero()[0]:
                self.holding[k] = self.request(int(self.next_junction[k]), int(k), bool(self.yields[k]))
        # Solid: never further than what is in the way, whatever the speed.
        if kernels.traffic_move(
            self._target, self._remaining, self._approaching, self.holding, self.speed, self.s, self._gaps, dt,
            STOP_MARGIN, self.paths.length, self.piece,
        ):  # fmt: skip
            for k in (self.s > self.paths.length[self.piece]).nonzero()[0]:
                self._next_piece(int(k))
        self._cache = None

    def _next_piece(self, k: int) -> None:
        while self.s[k] > self.paths.length[self.piece[k]]:
            self.s[k] -= self.paths.length[self.piece[k]]
            u, v = self.roads[k]
            if not self.on_connector[k]:
                self.on_connector[k] = True
                self.piece[k] = self._connector_piece[(u, v, self.next_node[k])]
                self.next_piece[k] = self._lane_piece[(v, self.next_node[k])]
            else:  # onto the next lane: the intersection is crossed
                self.release(v, k)
                self.holding[k] = False
                road = (v, self.next_node[k])
                self.roads[k], self.on_connector[k] = road, False
                self.piece[k] = self._lane_piece[road]
                self.next_junction[k] = road[1]
                self.next_node[k] = self._choose_next(road)
                self.next_piece[k] = self._connector_piece[(*road, self.next_node[k])]
