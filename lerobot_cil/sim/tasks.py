"""Start-goal routes for the CoRL2017 tasks, by definition:

- `straight`: the planner never says left or right and the road never turns: no turn at a node
  and no bend that takes the heading more than `STRAIGHT_TOLERANCE_DEG` from the start's
  (intersections, if any, are crossed straight on);
- `one_turn`: exactly one left or right turn, at an intersection, and no other turn;
- `navigation`: at least two intersection decisions, at least one of them a turn, across the town;
- `navigation_dynamic`: the poses of `navigation`, driven with traffic and pedestrians.

A turn at a corner (a node with only two roads) is not a decision: the planner says `follow`
there, so such corners are kept out of `straight` and `one_turn`.
"""

import itertools

import numpy as np

from lerobot_cil.contract import LEFT, RIGHT, STRAIGHT
from lerobot_cil.sim.planner import (
    Route,
    farthest_road,
    plan,
    random_lane_point,
    route_from_roads,
    shortest_roads,
)
from lerobot_cil.sim.town import Town

TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")
STRAIGHT_TOLERANCE_DEG = 25.0  # as a node crossed "straight on" (turn_of: cos > 0.9)
# The task whose start-goal poses a task drives (CoRL2017 reuses the navigation poses).
POSES_OF = {"navigation_dynamic": "navigation"}
# CoRL2017's dynamic task: 20 cars and 50 pedestrians in Town01 (2.9 km of roads), 15 and 50 in
# Town02 (1.4 km). Our towns get the densities per km of road of the CARLA town they stand in
# for: town1 (training) Town01's, town2 (test) Town02's.
DYNAMIC_DENSITY = {"town1": (20 / 2.9, 50 / 2.9), "town2": (15 / 1.4, 50 / 1.4)}


def pose_set(task: str) -> str:
    return POSES_OF.get(task, task)


def task_traffic(town: Town, task: str) -> tuple[int, int]:
    """(other cars, pedestrians) of a task in a town: none but in navigation_dynamic."""
    if task != "navigation_dynamic":
        return 0, 0
    cars_per_km, walkers_per_km = DYNAMIC_DENSITY[town.name]
    km = town.road_length / 1000.0
    return round(cars_per_km * km), round(walkers_per_km * km)


def decisions(town: Town, roads: list[tuple[int, int]]) -> list[int]:
    """The planner's command at every intersection of a road sequence, in order."""
    out = []
    for a, b in itertools.pairwise(roads):
        connector = town.connectors[(a[0], a[1], b[1])]
        if connector.is_intersection:
            out.append(connector.command)
    return out


def corner_turns(town: Town, roads: list[tuple[int, int]]) -> int:
    """Turns the road takes at nodes that offer no choice."""
    return sum(
        not town.connectors[(a[0], a[1], b[1])].is_intersection
        and town.connectors[(a[0], a[1], b[1])].turn != STRAIGHT
        for a, b in itertools.pairwise(roads)
    )


def heading_spread(town: Town, roads: list[tuple[int, int]]) -> float:
    """Degrees by which the lanes of a road sequence turn away from the first lane's start heading
    (the largest deviation, either way)."""
    start = town.lanes[roads[0]].tangents[0]
    spread = 0.0
    for road in roads:
        t = town.lanes[road].tangents
        angle = np.degrees(np.arctan2(start[0] * t[:, 1] - start[1] * t[:, 0], t @ start))
        spread = max(spread, float(np.abs(angle).max()))
    return spread


def fits_task(town: Town, task: str, roads: list[tuple[int, int]]) -> bool:
    """Whether a road sequence is a route of `task` by the definitions above."""
    commands = decisions(town, roads)
    turns = [c for c in commands if c in (LEFT, RIGHT)]
    if pose_set(task) == "straight":
        return (
            not turns
            and not corner_turns(town, roads)
            and heading_spread(town, roads) <= STRAIGHT_TOLERANCE_DEG
        )
    if task == "one_turn":
        return len(turns) == 1 and not corner_turns(town, roads)
    if pose_set(task) == "navigation":
        return len(commands) >= 2 and len(turns) >= 1
    raise ValueError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")


def _walk(town: Town, rng: np.random.Generator, road: tuple[int, int], turns_wanted: int, length: float):
    """Roads from `road` on, taking exactly `turns_wanted` turns, all at intersections, and going
    straight on otherwise, until about `length` metres; None where the road only bends away."""
    roads = [road]
    total, turns = town.lanes[road].length, 0
    while total < length or turns < turns_wanted:
        u, v = roads[-1]
        moves = {w: town.connectors[(u, v, w)] for w in town.next_nodes(u, v)}
        straight = [w for w, c in moves.items() if c.turn == STRAIGHT]
        turning = [w for w, c in moves.items() if c.turn != STRAIGHT and c.is_intersection]
        if turns < turns_wanted and turning and (not straight or rng.random() < 0.5 or total > length / 2):
            w = turning[int(rng.integers(len(turning)))]
            turns += 1
        elif straight:
            w = straight[0]
        else:
            return None
        total += moves[w].path.length + town.lanes[(v, w)].length
        roads.append((v, w))
        if total > 3 * length:
            return None
    return roads


def task_route(town: Town, task: str, rng: np.random.Generator) -> Route:
    """A start-goal route for one of the CoRL2017 tasks, drawn from `rng`."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")
    lanes = sorted(town.lanes)
    size = float(np.ptp(town.nodes, axis=0).max())
    for _ in range(1000):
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
            if sum(town.lanes[r].length for r in roads) < 0.9 * size:
                continue
        if roads is None or not fits_task(town, task, roads):
            continue
        last = town.lanes[roads[-1]]
        goal_s = float(rng.uniform(last.length / 2, last.length - 1.0))
        if len(roads) == 1 and goal_s - start_s < 20.0:
            continue
        return route_from_roads(town, roads, start_s, goal_s)
    raise RuntimeError(f"could not find a route for task {task!r} in {town.name}")


DISTINCT_M = 5.0  # two poses whose starts and goals are both this close are the same pose


def same_pose(a: Route, b: Route) -> bool:
    """Whether two routes start and end within DISTINCT_M of each other: one start-goal pose."""
    return bool(
        np.linalg.norm(a.path.points[0] - b.path.points[0]) < DISTINCT_M
        and np.linalg.norm(a.goal - b.goal) < DISTINCT_M
    )


def task_poses(
    town: Town,
    task: str,
    count: int,
    rng: np.random.Generator,
    avoid: tuple[Route, ...] = (),
    at_most: bool = False,
) -> list[Route]:
    """`count` distinct start-goal poses of a task (no two the `same_pose`), none the same pose
    as one in `avoid`, drawn from `rng` (`at_most`: or as many as 100 draws a pose find). The
    draws come in the same order for any count, so fewer poses are the first of more."""
    poses: list[Route] = []
    for _ in range(100 * count):
        if len(poses) == count:
            return poses
        route = task_route(town, task, rng)
        if not any(same_pose(route, p) for p in (*poses, *avoid)):
            poses.append(route)
    if at_most:
        return poses
    if avoid:
        raise ValueError(
            f"{town.name} has only {len(poses)} {task} start-goal poses that are not benchmark poses "
            "and could be found; ask for fewer"
        )
    raise ValueError(
        f"{town.name} has only {len(poses)} distinct {task} start-goal poses that could be found; "
        f"ask for fewer (--episodes_per_task)"
    )


def random_route(town: Town, rng: np.random.Generator, min_length: float = 60.0) -> Route:
    """A random start and goal, at least `min_length` metres apart along the route."""
    for _ in range(200):
        start, goal = random_lane_point(town, rng), random_lane_point(town, rng)
        try:
            route = plan(town, start, goal)
        except ValueError:
            continue
        if route.length >= min_length:
            return route
    raise RuntimeError(f"no route of {min_length} m found in {town.name}")


def longest_route(town: Town) -> float:
    """An upper bound on the length of any planned route in the town: the farthest lane from any
    lane, plus a detour round a block (a goal just behind the start, or a replan)."""
    block = max(lane.length for lane in town.lanes.values()) + max(
        c.path.length for c in town.connectors.values()
    )
    return max(farthest_road(town, road) for road in town.lanes) + 4 * block


JUNCTION_COMMANDS = (LEFT, STRAIGHT, RIGHT)


def junction_route(town: Town, rng: np.random.Generator, length: float) -> Route:
    """A training route of about `length` metres that is dense in junction decisions: it starts
    on a random lane and, at every intersection, takes the move whose command this route has
    taken least so far (ties drawn at random), so left, straight and right
    come out about equally often whatever the town's mix of junction shapes. Random start-goal
    routes (`random_route`) are shortest paths: they go straight or follow most of the time, and
    a short episode of one holds about two junctions, rarely a left turn."""
    lanes = sorted(town.lanes)
    taken = dict.fromkeys(JUNCTION_COMMANDS, 0)
    road = lanes[int(rng.integers(len(lanes)))]
    lane = town.lanes[road]
    # Start anywhere on the first lane but its very ends: a command zone is at most one lane away.
    start_s = float(rng.uniform(1.0, max(1.0, lane.length - 3.0)))
    roads, total = [road], lane.length - start_s
    while total < length:
        u, v = roads[-1]
        moves = {w: town.connectors[(u, v, w)] for w in town.next_nodes(u, v)}
        if not moves:
            break  # a dead end: the route ends on this lane
        choices = [w for w, c in moves.items() if c.is_intersection]
        if choices:
            fewest = min(taken[moves[w].command] for w in choices)
            best = [w for w in choices if taken[moves[w].command] == fewest]
            w = best[int(rng.integers(len(best)))]
            taken[moves[w].command] += 1
        else:
            w = next(iter(moves))  # a corner: the road's only way on
        total += moves[w].path.length + town.lanes[(v, w)].length
        roads.append((v, w))
    last = town.lanes[roads[-1]]
    # The goal well inside the last lane, so the last junction is completed before the goal.
    goal_s = last.length - 1.0
    if len(roads) == 1:
        goal_s = max(goal_s, start_s + 1.0)
    return route_from_roads(town, roads, start_s, min(goal_s, last.length))
