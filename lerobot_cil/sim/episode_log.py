"""What happened in an episode beyond success: the commands the planner issued, what the car did
at each intersection it crossed, and which pedestrians crossed the road in front of it. The
benchmark writes these into every episode record, so a figure can be traced to the routes and
the traffic that produced it.
"""

import numpy as np

from lerobot_cil.contract import COMMAND_NAMES, FOLLOW
from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import CELL, JUNCTION, ROAD, STOP_DISTANCE, Path, Town

AHEAD_M = 30.0  # a pedestrian on the road this far in front of the car counts as crossing ahead
ROAD_REACH_M = 5.5  # ... and on the car's own road: within this distance of its heading line
_ON_ROAD = np.isin(np.arange(5), (ROAD, JUNCTION))  # by ground class


def _roads_out(town: Town, node: int) -> list[tuple[int, np.ndarray]]:
    """(neighbour, unit direction) of each road out of a junction, from its centre line at the
    junction box's edge (a road may bend further out)."""
    roads = []
    for w in town.neighbours[node]:
        out = Path(town.centerline(node, w)).at(STOP_DISTANCE)[0] - town.nodes[node]
        roads.append((w, out / np.linalg.norm(out)))
    return roads


def _junctions(town: Town) -> tuple[np.ndarray, np.ndarray, dict[int, tuple[tuple[int, np.ndarray], ...]]]:
    """The intersections of a town, their centres and `_roads_out` of each; built once per town (it
    was a millisecond of every episode's start), shared by its episode logs, which only read them."""
    cache = town.__dict__
    if "_junction_roads" not in cache:
        nodes = np.array([v for v in range(len(town.nodes)) if town.is_intersection(v)])
        centres = town.nodes[nodes] if len(nodes) else np.zeros((0, 2))
        cache["_junction_roads"] = nodes, centres, {int(v): tuple(_roads_out(town, int(v))) for v in nodes}
    return cache["_junction_roads"]


class EpisodeLog:
    def __init__(self, town: Town):
        self.town = town
        self._nodes, self._centres, self._roads = _junctions(town)
        self.commands: list[str] = []
        self.intersections: list[dict] = []
        self.pedestrians_ahead: set[int] = set()
        self._command = FOLLOW
        self._inside: tuple[int, int | None, int] | None = None  # (node, road it came from, command)
        self._last_position = np.zeros(2)

    def _road_toward(self, node: int, position: np.ndarray) -> int | None:
        """The neighbour whose road leaves `node` toward `position` (the first or last pose in the
        junction's box: the side the car crosses), or None off the road (a sidewalk, a corner)."""
        if self.town.classify(position[None])[0] not in (ROAD, JUNCTION):
            return None
        offset = position - self.town.nodes[node]
        return max(self._roads[node], key=lambda road: float(road[1] @ offset))[0]

    def _taken(self, node: int, came_from: int | None, went_to: int | None) -> str:
        """The move from road to road, not the heading: a car still mid-turn when it leaves the
        box, or one that entered it already turning, has turned all the same."""
        if came_from is None or went_to is None:
            return "off_road"
        if went_to == came_from:
            return "back"
        return COMMAND_NAMES[self.town.connectors[(came_from, node, went_to)].turn]

    def update(self, position: np.ndarray, heading: np.ndarray, command: int, walkers: np.ndarray) -> None:
        """After every step: the car's pose, the planner's command now, the walkers' positions."""
        if command != self._command and command != FOLLOW:
            self.commands.append(COMMAND_NAMES[command])
        town, x, y = self.town, float(position[0]), float(position[1])
        k, ahead = kernels.junction_and_walkers_ahead(
            self._centres, STOP_DISTANCE, np.ascontiguousarray(walkers, dtype=np.float64).reshape(-1, 2), x, y,
            float(heading[0]), float(heading[1]), AHEAD_M, ROAD_REACH_M, town.origin, 1.0 / CELL, town.cls,
            _ON_ROAD,
        )  # fmt: skip
        node = int(self._nodes[k]) if k >= 0 else None
        if self._inside is not None and node != self._inside[0]:
            entered, came_from, said = self._inside
            went_to = self._road_toward(entered, self._last_position)  # the last pose inside, as on entry
            self.intersections.append(
                {
                    "node": entered,
                    "command": COMMAND_NAMES[said],
                    "taken": self._taken(entered, came_from, went_to),
                }
            )
            self._inside = None
        if node is not None and self._inside is None:
            came_from = self._road_toward(node, position)
            self._inside = (node, came_from, self._command if command == FOLLOW else command)
        self._command = command
        self._last_position = position
        self.pedestrians_ahead.update(ahead.tolist())

    def record(self) -> dict:
        """The log so far; a junction the car is still in (stopped or stuck there) has `taken`
        None."""
        pending = []
        if self._inside is not None:
            node, _, said = self._inside
            pending = [{"node": node, "command": COMMAND_NAMES[said], "taken": None}]
        return {
            "commands": list(self.commands),
            "intersections": self.intersections + pending,
            "pedestrians_crossed_ahead": len(self.pedestrians_ahead),
        }
