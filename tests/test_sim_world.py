"""The simulator's world, vehicle model, planner, infractions and expert: pure numpy, no rendering."""

import itertools

import numpy as np
import pytest

from lerobot_cil.contract import FOLLOW, LEFT, RIGHT, STRAIGHT
from lerobot_cil.noise import TriangularNoiseConfig, TriangularSteeringNoise
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.infractions import check
from lerobot_cil.sim.planner import LanePoint, plan
from lerobot_cil.sim.town import OBSTACLE, SIDEWALK, Town, make_town, town_spec
from lerobot_cil.sim.vehicle import Vehicle, VehicleState
from lerobot_cil.sim.world import TASKS, Simulation, task_route, timeout_s


def test_towns_are_deterministic_and_have_the_needed_features():
    a, b = Town(town_spec("town1")), Town(town_spec("town1"))
    assert np.array_equal(a.cls, b.cls) and a.edges == b.edges
    assert [x.center for x in a.buildings] == [x.center for x in b.buildings]
    for name in ("town1", "town2"):
        town = make_town(name)
        degrees = [town.degree(v) for v in range(len(town.nodes))]
        assert 4 in degrees and 3 in degrees  # 4-way and T intersections
        turns = [c.turn for c in town.connectors.values() if not c.is_intersection]
        assert RIGHT in turns and LEFT in turns  # corners: curves without a choice
        assert len(town.buildings) > 10 and len(town.props) > 10
    town1, town2 = make_town("town1"), make_town("town2")
    assert town1.edges != town2.edges and town1.style != town2.style


def test_unknown_town_is_refused():
    with pytest.raises(ValueError, match="unknown town 'town9'"):
        make_town("town9")


def test_bicycle_model_drives_brakes_and_turns_the_right_way():
    car = Vehicle(VehicleState(0.0, 0.0, 0.0))
    for _ in range(20):
        car.step(0.0, 1.0, 0.1)
    assert 4.0 < car.state.speed < 8.0 and abs(car.state.y) < 1e-9
    right = Vehicle(VehicleState(0.0, 0.0, 0.0, speed=5.0))
    for _ in range(10):
        right.step(1.0, 0.0, 0.1)
    assert right.state.yaw < -0.3 and right.state.y < 0  # +1 steers right (clockwise)
    for _ in range(30):
        car.step(0.0, -1.0, 0.1)
    assert car.state.speed == 0.0  # brakes to a stop, never reverses
    with pytest.raises(ValueError, match="finite"):
        car.step(float("nan"), 0.0, 0.1)


def test_planner_commands_match_the_route_turns():
    town = make_town("town1")
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(10):
        route = task_route(town, "navigation", rng)
        roads = route.roads
        expected = [
            town.connectors[(a[0], a[1], b[1])].turn
            for a, b in itertools.pairwise(roads)
            if town.is_intersection(a[1])
        ]
        assert [t[1] for t in route.turns] == expected
        for _node, command, s_enter, s_exit in route.turns:
            inside = (route.path.s >= s_enter) & (route.path.s <= s_exit)
            before = (route.path.s >= s_enter - 15.0) & (route.path.s < s_enter)
            assert (route.commands[inside] == command).all() and (route.commands[before] == command).all()
            # The geometry agrees: a left turn turns counter-clockwise.
            i0, i1 = np.searchsorted(route.path.s, [s_enter, s_exit])
            d0, d1 = route.path.tangents[i0], route.path.tangents[min(i1, len(route.path.s) - 1)]
            cross = d0[0] * d1[1] - d0[1] * d1[0]
            assert {LEFT: cross > 0.5, RIGHT: cross < -0.5, STRAIGHT: abs(cross) < 0.3}[command]
            checked += 1
        far = np.ones(len(route.path.s), dtype=bool)
        for _, _, s_enter, s_exit in route.turns:
            far &= (route.path.s < s_enter - 25.0) | (route.path.s > s_exit + 1.0)
        assert (route.commands[far] == FOLLOW).all()
    assert checked > 10


def test_plan_between_lane_points_and_timeout():
    town = make_town("town2")
    road = sorted(town.lanes)[0]
    route = plan(town, LanePoint(*road, 2.0), LanePoint(*road, 1.0))  # goal behind: round the block
    assert (
        route.length > 50 and np.linalg.norm(route.goal - town.lanes[road].at(1.0)[0]) <= 0.5
    )  # lane points are 0.5 m apart
    assert timeout_s(route) == pytest.approx(route.length / (10 / 3.6) + 10)


def _car_at(town, road, s, lateral=0.0, reverse=False):
    p, t = town.lanes[road].at(s)
    p = p + np.array([t[1], -t[0]]) * lateral  # positive: to the right
    yaw = np.arctan2(t[1], t[0]) + (np.pi if reverse else 0.0)
    return Vehicle(VehicleState(float(p[0]), float(p[1]), float(yaw)))


def test_infractions_in_constructed_situations():
    town = make_town("town1")
    road = max(town.lanes, key=lambda r: town.lanes[r].length)
    s = town.lanes[road].length / 2
    assert not check(town, _car_at(town, road, s)).any
    opposite = check(town, _car_at(town, road, s, lateral=-3.5))  # in the other lane, same heading
    assert opposite.opposite_lane and not opposite.sidewalk
    sidewalk = check(town, _car_at(town, road, s, lateral=4.0))
    assert sidewalk.sidewalk and not sidewalk.opposite_lane
    wrong_way = check(town, _car_at(town, road, s, reverse=True))  # own lane, driving against traffic
    assert wrong_way.opposite_lane
    car = _car_at(town, road, s)
    other = car.circles()[None] + np.array([1.0, 0.5])
    assert check(town, car, other).collision_vehicle
    assert not check(town, car, other + 20.0).collision_vehicle
    rows, cols = np.nonzero(town.cls == OBSTACLE)
    p = town.origin + (np.array([cols[0], rows[0]]) + 0.5) * 0.5
    assert check(town, Vehicle(VehicleState(float(p[0]), float(p[1]), 0.0))).collision_static
    walker = car.state.position + 1.5 * car.state.heading
    assert check(town, car, pedestrians=walker[None]).collision_pedestrian
    assert not check(town, car, pedestrians=(walker + 5.0)[None]).collision_pedestrian


def test_pedestrians_keep_to_sidewalks_and_the_expert_stops_for_one_on_the_road():
    town = make_town("town1")
    sim = Simulation(town, task_route(town, "navigation", np.random.default_rng(0)), pedestrians=30, seed=2)
    on_sidewalk = []
    for _ in range(100):
        sim.step(0.0, 0.0)
        walking = [not w.crossing for w in sim.walkers.walkers]
        on_sidewalk += list(town.classify(sim.walkers.positions()[walking]) == SIDEWALK)
    assert len(on_sidewalk) > 1000 and np.mean(on_sidewalk) > 0.9
    route = task_route(town, "straight", np.random.default_rng(1))
    sim, expert = Simulation(town, route), Expert(route)
    walker = route.path.at(30.0)[0][None]  # standing in the lane, 30 m ahead
    for _ in range(150):
        result = sim.step(*expert.act(sim.ego, None, set(), walker))
        assert not check(town, sim.ego, pedestrians=walker).collision_pedestrian
    assert sim.speed < 0.1 and 2.0 < np.linalg.norm(sim.ego.state.position - walker[0]) < 10.0
    assert not result.success


def drive(town, route, vehicles=0, seed=0, noise_fraction=0.0, pedestrians=0):
    sim = Simulation(town, route, vehicles, seed=seed, pedestrians=pedestrians)
    expert = Expert(route)
    noise = TriangularSteeringNoise(TriangularNoiseConfig(fraction=noise_fraction), seed=seed)
    labels, applied, events = [], [], set()
    while True:
        steering, throttle = expert.act(sim.ego, *sim.expert_inputs())
        n = noise.step(sim.dt)
        result = sim.step(float(np.clip(steering + n, -1, 1)), throttle)
        labels.append(steering)
        applied.append(steering + n)
        events |= {k for k, v in result.infractions.as_dict().items() if v}
        if result.success or result.timed_out:
            return sim, result, np.array(labels), np.array(applied), events


@pytest.mark.parametrize("task", TASKS)
def test_expert_completes_every_task_without_infractions(task):
    town = make_town("town1")
    route = task_route(town, task, np.random.default_rng(7))
    dynamic = task == "navigation_dynamic"
    sim, result, *_, events = drive(town, route, vehicles=15 * dynamic, pedestrians=25 * dynamic)
    assert result.success, f"{task}: stopped {sim.distance_to_goal():.1f} m from the goal"
    assert not events & {"collision_vehicle", "collision_pedestrian", "collision_static", "opposite_lane"}


def test_episodes_are_deterministic_and_noise_never_becomes_the_label():
    town = make_town("town2")
    route = task_route(town, "navigation", np.random.default_rng(1))
    a = drive(town, route, vehicles=8, seed=4, noise_fraction=0.3)
    b = drive(town, route, vehicles=8, seed=4, noise_fraction=0.3)
    assert np.array_equal(np.array(a[0].trajectory), np.array(b[0].trajectory))
    sim, result, labels, applied, _ = a
    assert result.success  # the expert recovers from the perturbations
    noisy = np.abs(applied - labels) > 1e-6
    assert 0.1 < noisy.mean() < 0.6
    # The perturbations push the car off the lane centre and the expert's labels bring it back.
    trajectory = np.array(sim.trajectory)
    offsets = np.linalg.norm(trajectory[:, None] - route.path.points[None, ::2], axis=-1).min(axis=1)
    clean = drive(town, route, vehicles=8, seed=4)[0]
    clean_offsets = np.linalg.norm(
        np.array(clean.trajectory)[:, None] - route.path.points[None, ::2], axis=-1
    ).min(axis=1)
    assert offsets.mean() > clean_offsets.mean() and offsets.max() < 2.0


def test_the_planner_replans_after_a_missed_turn():
    town = make_town("town1")
    route = task_route(town, "navigation", np.random.default_rng(5))
    sim = Simulation(town, route)
    goal = route.goal.copy()
    # Put the car on a lane that is not on its route, as if it had turned the wrong way.
    road = next(r for r in sorted(town.lanes) if r not in route.roads and (r[1], r[0]) not in route.roads)
    p, t = town.lanes[road].at(5.0)
    sim.ego.state = VehicleState(float(p[0]), float(p[1]), float(np.arctan2(t[1], t[0])))
    sim.step(0.0, 0.0)
    assert sim.replans == 1 and sim.route.roads[0] == road
    assert np.linalg.norm(sim.route.goal - goal) < 1e-9 and sim.planned is route
    expert = Expert(sim.route)
    while True:
        result = sim.step(*expert.act(sim.ego, *sim.expert_inputs()))
        if result.success or result.timed_out:
            break
    assert result.success and sim.replans == 1


@pytest.mark.slow
@pytest.mark.parametrize("town_name", ["town1", "town2"])
def test_expert_success_rate_on_the_benchmark(town_name):
    """The issue's bar: >= 95 % on every task, or the benchmark measures the world, not the policy."""
    from lerobot_cil.sim.benchmark import benchmark, summarize

    summary = summarize(benchmark(town_name, None, episodes_per_task=10, splits=("train",)))
    for task, row in summary["train"].items():
        assert row["success_rate"] >= 95.0, (task, row)
        assert sum(row["infractions"].values()) <= 1, (task, row)
