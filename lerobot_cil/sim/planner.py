"""The topological planner: routes on the lane graph, and the navigation commands along them.

A route is a sequence of directed roads (u, v); between two roads the car takes the connector
through the node. At every node with a choice (3 or more roads) the planner issues left /
straight / right from `COMMAND_DISTANCE` metres before the junction until the car has left it,
and `follow` everywhere else, as a navigation system would.
"""

import heapq
from dataclasses import dataclass

import numpy as np

from lerobot_cil.contract import FOLLOW
from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import Connector, Path, Town

COMMAND_DISTANCE = 20.0  # metres before a junction at which its command starts


@dataclass
class LanePoint:
    """A place on a lane: the directed road (u, v) and the arc length along its lane."""

    u: int
    v: int
    s: float


@dataclass
class Route:
    roads: list[tuple[int, int]]
    path: Path  # the lane-centre path from start to goal
    commands: np.ndarray  # command at each point of `path`
    turns: list[tuple[int, int, float, float]]  # (node, command, s_enter, s_exit) per junction
    goal_s: float = 0.0  # where the goal lies on the lane of the last road

    @property
    def length(self) -> float:
        return self.path.length

    @property
    def goal(self) -> np.ndarray:
        return self.path.points[-1]

    @property
    def goal_point(self) -> "LanePoint":
        return LanePoint(*self.roads[-1], self.goal_s)


def _search(
    town: Town, start: tuple[int, int], goal: tuple[int, int] | None = None
) -> tuple[dict[tuple[int, int], float], dict[tuple[int, int], tuple[int, int]]]:
    """Dijkstra over directed roads, without U-turns: metres from the start of `start`'s lane to
    the start of every road's lane (until `goal` is settled), and each road's predecessor."""
    best = {start: 0.0}
    previous: dict[tuple[int, int], tuple[int, int]] = {}
    queue = [(0.0, start)]
    while queue:
        cost, road = heapq.heappop(queue)
        if road == goal:
            break
        if cost > best[road]:
            continue
        u, v = road
        for w in town.next_nodes(u, v):
            nxt = (v, w)
            c = cost + town.lanes[road].length + town.connectors[(u, v, w)].path.length
            if c < best.get(nxt, np.inf):
                best[nxt] = c
                previous[nxt] = road
                heapq.heappush(queue, (c, nxt))
    return best, previous


def shortest_roads(town: Town, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Fewest-metres sequence of directed roads from `start` to `goal`, without U-turns."""
    if start not in town.lanes or goal not in town.lanes:
        raise ValueError(f"unknown road {start if start not in town.lanes else goal} in {town.name}")
    best, previous = _search(town, start, goal)
    if goal not in best:
        raise ValueError(f"no route from road {start} to road {goal} in {town.name}")
    roads = [goal]
    while roads[-1] != start:
        roads.append(previous[roads[-1]])
    return roads[::-1]


def farthest_road(town: Town, start: tuple[int, int]) -> float:
    """Metres from the start of `start`'s lane to the end of the farthest lane reachable from it."""
    best, _ = _search(town, start)
    return max(cost + town.lanes[road].length for road, cost in best.items())


def route_from_roads(town: Town, roads: list[tuple[int, int]], start_s: float, goal_s: float) -> Route:
    """The route along `roads`, from `start_s` on the first lane to `goal_s` on the last."""
    if len(roads) == 1 and goal_s <= start_s:
        raise ValueError("on a single road the goal must lie ahead of the start")
    pieces: list[np.ndarray] = []
    junctions: list[tuple[int, Connector]] = []  # (index of the connector's piece, connector)
    for k, road in enumerate(roads):
        lane = town.lanes[road]
        lo = start_s if k == 0 else 0.0
        hi = goal_s if k == len(roads) - 1 else lane.length
        pieces.append(lane.points[(lane.s >= lo) & (lane.s <= hi)])
        if k + 1 < len(roads):
            connector = town.connectors[(road[0], road[1], roads[k + 1][1])]
            pieces.append(connector.path.points[1:-1])  # its ends are the lanes' ends
            junctions.append((len(pieces) - 1, connector))
    points = np.concatenate(pieces)
    offsets = np.cumsum([0] + [len(p) for p in pieces])
    # Drop repeated points so that tangents stay defined; `index` maps old to new positions.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    index = np.cumsum(keep) - 1
    path = Path(points[keep])
    commands = np.full(len(path.points), FOLLOW)
    turns = []
    for piece, connector in junctions:
        a, b = offsets[piece], offsets[piece + 1]
        if b <= a or not connector.is_intersection:
            continue
        s_enter, s_exit = float(path.s[index[a]]), float(path.s[index[b - 1]])
        commands[(path.s >= s_enter - COMMAND_DISTANCE) & (path.s <= s_exit)] = connector.command
        turns.append((connector.node, connector.command, s_enter, s_exit))
    return Route(list(roads), path, commands, turns, float(goal_s))


def plan(town: Town, start: LanePoint, goal: LanePoint) -> Route:
    roads = shortest_roads(town, (start.u, start.v), (goal.u, goal.v))
    if len(roads) == 1 and goal.s <= start.s:
        # The goal is behind on the same lane: go round the block.
        u, v = start.u, start.v
        detour = [w for w in town.next_nodes(u, v)]
        best = None
        for w in detour:
            try:
                rest = shortest_roads(town, (v, w), (goal.u, goal.v))
            except ValueError:
                continue
            if best is None or len(rest) < len(best):
                best = rest
        if best is None:
            raise ValueError("no route back to a goal behind the start")
        roads = [(u, v), *best]
    return route_from_roads(town, roads, start.s, goal.s)


class Progress:
    """Tracks where the car is along a route: arc length, remaining distance, current command."""

    def __init__(self, route: Route):
        self.route = route
        self.index = 0

    def update(self, position: np.ndarray) -> float:
        self.index = kernels.route_index(
            self.route.path.points, self.index, float(position[0]), float(position[1])
        )
        return float(self.route.path.s[self.index])

    @property
    def s(self) -> float:
        return float(self.route.path.s[self.index])

    @property
    def command(self) -> int:
        return int(self.route.commands[self.index])

    @property
    def remaining(self) -> float:
        return self.route.length - self.s


def nearest_lane_point(
    town: Town, position: np.ndarray, heading: np.ndarray, max_distance: float = 3.0
) -> LanePoint | None:
    """The closest place on a lane whose direction agrees with `heading`, or None (off the lanes)."""
    best: tuple[float, LanePoint] | None = None
    for (u, v), lane in town.lanes.items():
        d = np.linalg.norm(lane.points - position, axis=1)
        i = int(d.argmin())
        if (
            d[i] <= max_distance
            and float(lane.tangents[i] @ heading) > 0.5
            and (best is None or d[i] < best[0])
        ):
            best = (float(d[i]), LanePoint(u, v, float(lane.s[i])))
    return None if best is None else best[1]


def random_lane_point(town: Town, rng: np.random.Generator, margin: float = 3.0) -> LanePoint:
    roads = sorted(town.lanes)
    u, v = roads[int(rng.integers(len(roads)))]
    length = town.lanes[(u, v)].length
    return LanePoint(u, v, float(rng.uniform(margin, max(margin, length - margin))))
