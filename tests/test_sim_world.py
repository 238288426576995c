"""The simulator's world, vehicle model, planner, infractions and expert: pure numpy, no rendering."""

import itertools

import numpy as np
import pytest

from lerobot_cil.contract import FOLLOW, LEFT, RIGHT, STRAIGHT
from lerobot_cil.noise import TriangularNoiseConfig, TriangularSteeringNoise
from lerobot_cil.sim.agents import ExpertAgent
from lerobot_cil.sim.episode_log import EpisodeLog
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.infractions import InfractionCounter, Infractions, check
from lerobot_cil.sim.planner import LanePoint, plan
from lerobot_cil.sim.tasks import TASKS, junction_route, task_route, task_traffic
from lerobot_cil.sim.town import SIDEWALK, Town, make_town, town_spec
from lerobot_cil.sim.vehicle import Vehicle, VehicleState
from lerobot_cil.sim.world import Simulation, timeout_s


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


def _node_turns(town, route) -> list[tuple[bool, bool]]:
    """(at an intersection, turning) for every node the route passes, from the lanes' own
    directions (more than 45 degrees between the lane in and the lane out is a turn)."""
    out = []
    for a, b in itertools.pairwise(route.roads):
        d0, d1 = town.lanes[a].tangents[-1], town.lanes[b].tangents[0]
        out.append((town.degree(a[1]) >= 3, float(d0 @ d1) < np.cos(np.radians(45))))
    return out


@pytest.mark.parametrize("town_name", ["town1", "town2"])
def test_tasks_are_what_their_names_say_on_every_town_and_seed(town_name):
    """straight: no left/right and no bend; one_turn: exactly one left/right, at an intersection,
    and no other turn; navigation: two or more intersection decisions, one of them a turn."""
    town = make_town(town_name)
    for seed in range(4):
        for task in ("straight", "one_turn", "navigation"):
            rng = np.random.default_rng([seed, TASKS.index(task)])
            for _ in range(8):
                route = task_route(town, task, rng)
                said = [command for _, command, _, _ in route.turns]  # the planner's decisions
                turns = [c for c in said if c in (LEFT, RIGHT)]
                nodes = _node_turns(town, route)
                if task == "straight":
                    assert not turns and not any(turning for _, turning in nodes), (seed, said)
                elif task == "one_turn":
                    assert len(turns) == 1 and [n for n in nodes if n[1]] == [(True, True)], (seed, said)
                    assert set(np.unique(route.commands)) <= {FOLLOW, STRAIGHT, turns[0]}
                else:
                    assert sum(at for at, _ in nodes) >= 2 and turns, (seed, said)
                    assert len(said) == sum(at for at, _ in nodes)


def test_plan_between_lane_points_and_timeout():
    town = make_town("town2")
    road = sorted(town.lanes)[0]
    route = plan(town, LanePoint(*road, 2.0), LanePoint(*road, 1.0))  # goal behind: round the block
    assert (
        route.length > 50 and np.linalg.norm(route.goal - town.lanes[road].at(1.0)[0]) <= 0.5
    )  # lane points are 0.5 m apart
    assert timeout_s(route) == pytest.approx(route.length / (10 / 3.6) + 10)


def _car_at(town, road, s, lateral=0.0, reverse=False, speed=0.0):
    p, t = town.lanes[road].at(s)
    p = p + np.array([t[1], -t[0]]) * lateral  # positive: to the right
    yaw = np.arctan2(t[1], t[0]) + (np.pi if reverse else 0.0)
    return Vehicle(VehicleState(float(p[0]), float(p[1]), float(yaw), speed))


def test_lane_infractions_in_constructed_situations():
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
    touching = check(town, _car_at(town, road, s), {"static": False, "vehicle": True, "pedestrian": False})
    assert touching.collision_vehicle and not touching.collision_static


def test_infractions_count_onsets_with_hysteresis():
    counter = InfractionCounter(dt=0.1, clear_time=1.0)
    on, off = Infractions(opposite_lane=True), Infractions()
    # Weaving on the centre line: on and off every few frames is one infraction ...
    for frame in [on, on, off, off, on, off, on, on, off, off, off, on]:
        counter.update(frame)
    assert counter.counts["opposite_lane"] == 1
    # ... and a new one once the car has kept clear for a second.
    for _ in range(10):
        counter.update(off)
    assert counter.update(on)["opposite_lane"] and counter.counts["opposite_lane"] == 2
    assert sum(counter.counts.values()) == 2


def test_pedestrians_keep_to_sidewalks_and_the_expert_stops_for_one_on_the_road():
    town = make_town("town1")
    sim = Simulation(town, task_route(town, "navigation", np.random.default_rng(0)), pedestrians=30, seed=2)
    on_sidewalk = []
    for _ in range(100):
        sim.step(0.0, 0.0)
        walking = ~sim.walkers.crossing
        on_sidewalk += list(town.classify(sim.walkers.positions()[walking]) == SIDEWALK)
    assert len(on_sidewalk) > 1000 and np.mean(on_sidewalk) > 0.9
    route = task_route(town, "straight", np.random.default_rng(1))
    sim, expert = Simulation(town, route), Expert(route)
    walker = route.path.at(30.0)[0][None]  # standing in the lane, 30 m ahead
    for _ in range(150):
        result = sim.step(*expert.act(sim.ego, None, set(), walker))
        assert (
            np.linalg.norm(
                sim.collider.disc_centres(np.array([[*sim.ego.state.position, sim.ego.state.yaw]]))[0]
                - walker,
                axis=1,
            ).min()
            > 1.3
        )
    assert sim.speed < 0.1 and 2.0 < np.linalg.norm(sim.ego.state.position - walker[0]) < 10.0
    assert not result.success


def drive(town, route, vehicles=0, seed=0, noise_fraction=0.0, pedestrians=0):
    sim = Simulation(town, route, vehicles, seed=seed, pedestrians=pedestrians)
    expert = ExpertAgent()
    expert.reset(sim)
    noise = TriangularSteeringNoise(TriangularNoiseConfig(fraction=noise_fraction), seed=seed)
    labels, applied = [], []
    while True:
        steering, throttle = expert.act(sim)
        n = noise.step(sim.dt)
        result = sim.step(float(np.clip(steering + n, -1, 1)), throttle)
        labels.append(steering)
        applied.append(steering + n)
        if result.done:
            return sim, result, np.array(labels), np.array(applied)


@pytest.mark.parametrize("task", TASKS)
def test_expert_completes_every_task_without_infractions(task):
    town = make_town("town1")
    route = task_route(town, task, np.random.default_rng(7))
    vehicles, pedestrians = task_traffic(town, task)
    sim, result, *_ = drive(town, route, vehicles=vehicles, pedestrians=pedestrians)
    assert result.success, f"{task}: stopped {sim.distance_to_goal():.1f} m from the goal"
    counts = sim.counter.counts
    assert not any(
        counts[k] for k in ("collision_vehicle", "collision_pedestrian", "collision_static", "opposite_lane")
    )


def test_the_dynamic_task_has_corl2017_traffic_density():
    # 20 cars + 50 pedestrians on Town01's 2.9 km; 15 + 50 on Town02's 1.4 km.
    for name, (cars_per_km, walkers_per_km) in {
        "town1": (20 / 2.9, 50 / 2.9),
        "town2": (15 / 1.4, 50 / 1.4),
    }.items():
        town = make_town(name)
        cars, walkers = task_traffic(town, "navigation_dynamic")
        km = town.road_length / 1000
        assert abs(cars - cars_per_km * km) <= 0.5 and abs(walkers - walkers_per_km * km) <= 0.5
        assert task_traffic(town, "navigation") == (0, 0)


def test_episodes_are_deterministic_and_noise_never_becomes_the_label():
    town = make_town("town2")
    route = task_route(town, "navigation", np.random.default_rng(1))
    a = drive(town, route, vehicles=8, seed=4, noise_fraction=0.3)
    b = drive(town, route, vehicles=8, seed=4, noise_fraction=0.3)
    assert np.array_equal(np.array(a[0].trajectory), np.array(b[0].trajectory))
    sim, result, labels, applied = a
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
    expert = ExpertAgent()
    expert.reset(sim)
    while not (result := sim.step(*expert.act(sim))).done:
        pass
    assert result.success and sim.replans == 1


def test_the_episode_log_records_commands_decisions_and_crossings():
    town = make_town("town1")
    route = task_route(town, "navigation", np.random.default_rng([0, TASKS.index("navigation")]))
    cars, walkers = task_traffic(town, "navigation_dynamic")
    sim, *_ = drive(town, route, vehicles=cars, pedestrians=walkers)
    log = sim.log.record()
    said = [["follow", "left", "straight", "right"][c] for _, c, _, _ in route.turns]
    assert log["commands"] == said  # the planner's non-follow commands, in the order issued
    assert [d["command"] for d in log["intersections"]] == said
    assert [d["taken"] for d in log["intersections"]] == said  # the expert does as it is told
    assert log["pedestrians_crossed_ahead"] >= 0


def test_the_episode_log_takes_the_turn_from_the_roads_not_the_heading():
    """A car cutting the corner of a left turn crosses the junction's box on one straight line:
    its heading never changes inside, but it came from one road and left on another (the heading
    rule logged "straight" for a demo episode that turned left and reached its goal)."""
    town = make_town("town1")
    u, v, w = next(k for k, c in town.connectors.items() if c.is_intersection and c.turn == LEFT)
    start = town.lanes[(u, v)].at(town.lanes[(u, v)].length - 4.0)[0]
    end = town.lanes[(v, w)].at(0.0)[0]
    heading = (end - start) / np.linalg.norm(end - start)
    log = EpisodeLog(town)
    for t in np.linspace(0.0, 1.3, 60):
        log.update(start + t * (end - start), heading, LEFT, np.zeros((0, 2)))
    assert log.record()["intersections"] == [{"node": v, "command": "left", "taken": "left"}]
    back = EpisodeLog(town)  # in and out on the road it came from
    for t in (*np.linspace(0.0, 0.5, 10), *np.linspace(0.5, 0.0, 10)):
        back.update(start + t * (end - start), heading, LEFT, np.zeros((0, 2)))
    assert back.record()["intersections"][0]["taken"] == "back"
    ahead = town.nodes[v] - town.nodes[u]
    ahead /= np.linalg.norm(ahead)
    corner = town.nodes[v] + 7.0 * ahead + 9.0 * np.array([-ahead[1], ahead[0]])  # out over the corner
    off = EpisodeLog(town)
    for t in np.linspace(0.0, 1.0, 60):
        off.update(start + t * (corner - start), heading, LEFT, np.zeros((0, 2)))
    assert off.record()["intersections"][0]["taken"] == "off_road"


@pytest.mark.slow
@pytest.mark.parametrize("town_name", ["town1", "town2"])
def test_expert_success_rate_on_the_benchmark(town_name):
    """The issue's bar: >= 95 % on every task, or the benchmark measures the world, not the policy;
    and in the dynamic task pedestrians do cross in front of the car."""
    from lerobot_cil.sim.benchmark import benchmark, summarize

    episodes = benchmark(town_name, ExpertAgent(), episodes_per_task=10, splits=("train",))
    summary = summarize(episodes)
    for task, row in summary["train"].items():
        assert row["success_rate"] >= 95.0, (task, row)
        assert sum(row["infractions"].values()) <= 2, (task, row)
    crossed = [e.log["pedestrians_crossed_ahead"] for e in episodes if e.task == "navigation_dynamic"]
    assert np.mean(np.array(crossed) > 0) >= 0.5, crossed


def test_not_every_driver_yields_to_the_ego_car():
    """A yielding driver leaves the ego car's claim on an intersection alone; one that does not
    yield takes it while the ego car can still stop, and never once it cannot."""
    from lerobot_cil.sim.traffic import Traffic

    town = make_town("town1")
    traffic = Traffic(town, 40, np.random.default_rng(0))
    assert 0 < traffic.yields.sum() < len(traffic)  # a mix of drivers
    node = next(v for v in range(len(town.nodes)) if town.is_intersection(v))
    polite, pushy = int(np.flatnonzero(traffic.yields)[0]), int(np.flatnonzero(~traffic.yields)[0])
    assert traffic.request(node, Traffic.EGO)
    assert not traffic.request(node, polite, yields=True) and traffic.holders[node] == Traffic.EGO
    traffic.ego_committed = {node}  # too close to stop: the claim stands
    assert not traffic.request(node, pushy, yields=False) and traffic.holders[node] == Traffic.EGO
    traffic.ego_committed = set()
    assert traffic.request(node, pushy, yields=False) and traffic.holders[node] == pushy
    assert not traffic.request(node, Traffic.EGO)  # now the ego car waits
    assert traffic.taken_from_ego == 1  # what the benchmark records as gave_way


def _expert_on_a_one_turn_route():
    town = make_town("town1")
    route = task_route(town, "one_turn", np.random.default_rng([0, TASKS.index("one_turn")]))
    sim = Simulation(town, route)
    expert = ExpertAgent()
    expert.reset(sim)
    return sim, route, expert


def test_the_ego_car_gives_way_to_a_driver_that_takes_its_intersection():
    sim, route, expert = _expert_on_a_one_turn_route()
    node, _, s_enter, _ = route.turns[0]
    while sim.traffic.holders.get(node) != sim.traffic.EGO:  # drive until the ego car claims it
        sim.step(*expert.act(sim))
    sim.traffic.holders[node] = 0  # a car that does not yield takes it
    for _ in range(60):
        sim.step(*expert.act(sim))
        sim.traffic.holders[node] = 0
        assert sim.progress.s < s_enter  # the ego car waits before the junction
    assert sim.speed < 0.1
    del sim.traffic.holders[node]
    while not (result := sim.step(*expert.act(sim))).done:
        pass
    assert result.success


def test_the_env_never_cuts_a_route_the_benchmark_allows():
    from lerobot_cil.sim.env import episode_cap

    for name in ("town1", "town2"):
        town = make_town(name)
        cap = episode_cap(town, fps=10)
        rng = np.random.default_rng(0)
        longest = max(timeout_s(task_route(town, "navigation", rng)) for _ in range(40))
        assert cap >= longest * 10, (name, cap, longest)


def test_a_walker_held_up_by_a_stopped_car_turns_back():
    """A car that has stopped for a walker and a walker waiting for the car would wait for ever;
    the walker gives way after a couple of seconds and returns to the sidewalk it came from."""
    from lerobot_cil.sim.pedestrians import SIDEWALK_OFFSET, TURN_BACK_S, Pedestrians

    town = make_town("town1")
    walkers = Pedestrians(town, 1, np.random.default_rng(0))
    side = walkers.side[0]
    walkers.crossing[0], walkers.lateral[0] = True, side * 1.0  # on the road, heading across
    centre, tangent = walkers.paths.pose(walkers.edge, walkers.s)
    normal = np.array([tangent[0, 1], -tangent[0, 0]])
    car = centre[0] + normal * (side * 1.0 - side * 1.6)  # a stopped car's disc in its way
    start = walkers.lateral[0]
    for _ in range(int(TURN_BACK_S / 0.1) + 40):
        walkers.step(0.1, car[None], normal[None], np.zeros(1), car[None], np.zeros(1))
    assert not walkers.crossing[0] and walkers.side[0] == side  # back where it started
    assert walkers.lateral[0] == pytest.approx(side * SIDEWALK_OFFSET) and abs(walkers.lateral[0]) > abs(
        start
    )


def test_the_log_shows_a_junction_the_car_never_left():
    sim, route, expert = _expert_on_a_one_turn_route()
    node, command, s_enter, _ = route.turns[0]
    while sim.progress.s < s_enter + 2.0:  # into the junction, then stop there
        sim.step(*expert.act(sim))
    for _ in range(30):
        sim.step(0.0, -1.0)
    last = sim.log.record()["intersections"][-1]
    assert last == {"node": node, "command": ["follow", "left", "straight", "right"][command], "taken": None}


def test_benchmark_poses_are_distinct_and_straight_routes_do_not_bend():
    from lerobot_cil.sim.tasks import DISTINCT_M, STRAIGHT_TOLERANCE_DEG, heading_spread, task_poses

    for name in ("town1", "town2"):
        town = make_town(name)
        for task in ("straight", "one_turn"):
            poses = task_poses(town, task, 25, np.random.default_rng([0, TASKS.index(task)]))
            for i, a in enumerate(poses):
                for b in poses[:i]:
                    assert (
                        np.linalg.norm(a.path.points[0] - b.path.points[0]) >= DISTINCT_M
                        or np.linalg.norm(a.goal - b.goal) >= DISTINCT_M
                    )
                if task == "straight":
                    assert heading_spread(town, a.roads) <= STRAIGHT_TOLERANCE_DEG
        with pytest.raises(ValueError, match="distinct straight start-goal poses"):
            task_poses(town, "straight", 150, np.random.default_rng(0))


@pytest.mark.parametrize("town_name", ["town1", "town2"])
def test_junction_routes_take_left_straight_and_right_about_equally(town_name):
    """collect's default routes: every intersection a decision, the three moves balanced (random
    shortest paths rarely turn left), corners only where the road bends, goal past the last turn."""
    town = make_town(town_name)
    rng = np.random.default_rng(0)
    taken = dict.fromkeys((LEFT, STRAIGHT, RIGHT), 0)
    for _ in range(30):
        route = junction_route(town, rng, 180.0)
        assert route.path.length > 100.0
        expected = [
            town.connectors[(a[0], a[1], b[1])].turn
            for a, b in itertools.pairwise(route.roads)
            if town.is_intersection(a[1])
        ]
        assert [t[1] for t in route.turns] == expected
        for _, command, _, s_exit in route.turns:
            taken[command] += 1
            assert s_exit < route.path.length
    total = sum(taken.values())
    assert total >= 30 * 2, taken  # about one junction per lane
    for command, count in taken.items():
        assert 0.25 * total <= count <= 0.42 * total, (command, taken)


def test_weather_names_read_splits_names_and_comma_lists():
    from lerobot_cil.sim.weather import TEST_WEATHERS, TRAIN_WEATHERS, weather_names

    assert weather_names("train") == TRAIN_WEATHERS and weather_names("all") == TRAIN_WEATHERS + TEST_WEATHERS
    assert weather_names("test,clear_noon,test") == (*TEST_WEATHERS, "clear_noon")
    with pytest.raises(ValueError, match="unknown weather 'drizzle'"):
        weather_names("train,drizzle")
    with pytest.raises(ValueError, match="no weather"):
        weather_names(" , ")


def _into_the_kerb(end_when_blocked_s):
    """A car on a straight route steered hard right at full throttle: it runs onto the sidewalk
    and into what stands there, and keeps pushing."""
    town = make_town("town1")
    route = task_route(town, "straight", np.random.default_rng(3))
    sim = Simulation(town, route, end_when_blocked_s=end_when_blocked_s)
    while not (result := sim.step(-1.0, 1.0)).done:
        pass
    return sim, result


def test_a_car_pushing_against_a_wall_is_blocked_and_its_stall_is_recorded():
    sim, result = _into_the_kerb(None)
    assert result.end == "timeout" and sim.counter.counts["collision_static"] >= 1
    # One spell of standing still after the collision, lasting to the timeout.
    assert len(sim.stalls.stalls) == 1
    start, length = sim.stalls.stalls[0]
    assert length >= 3.0 and abs(start + length - sim.time) < 1e-6
    blocked, ended = _into_the_kerb(5.0)
    assert ended.end == "blocked" and not ended.success and ended.done
    assert abs(blocked.time - (start + 5.0)) < 0.15  # the same spell, cut at 5 s
    assert blocked.stalls.stalls == [[start, 5.0]] or abs(blocked.stalls.stalls[0][1] - 5.0) < 0.15


def test_standing_still_without_a_collision_is_not_blocked():
    """Waiting (at a junction, behind a car) is not being blocked: only a stop a collision caused
    counts."""
    town = make_town("town1")
    route = task_route(town, "straight", np.random.default_rng(3))
    sim = Simulation(town, route, end_when_blocked_s=3.0, time_limit=6.0)
    while not (result := sim.step(0.0, 0.0)).done:
        pass
    assert result.end == "timeout" and sim.stalls.stalls == []


def test_outcome_changes_counts_the_successes_a_rule_would_have_failed():
    from lerobot_cil.sim.blocked import outcome_changes

    episodes = [
        {"success": True, "time_s": 40.0, "stalls": [[10.0, 12.0]]},  # drove out after 12 s
        {"success": False, "time_s": 60.0, "stalls": [[20.0, 40.0]]},
        {"success": False, "time_s": 60.0, "stalls": []},
    ]
    assert outcome_changes(episodes, 15.0) == {
        "blocked_s": 15.0,
        "outcomes_changed": 0,
        "failures_ended": 1,
        "seconds_saved": 25.0,
    }
    assert outcome_changes(episodes, 10.0)["outcomes_changed"] == 1


def test_a_stall_counts_from_the_collision_that_caused_it():
    """A car that waited 9 s and was then touched (a car behind, a walker) has stood still for
    1 s after a collision, not 10; one that scraped on and stopped counts from the stop."""
    from lerobot_cil.sim.blocked import StallWatch

    none, hit = {}, {"collision_vehicle": True}
    waited = StallWatch(0.0, 0.0)
    for k in range(1, 91):
        assert waited.update(k / 10, 0.0, 0.0, none, False) == 0.0
    assert waited.update(9.1, 0.0, 0.0, hit, True) == 0.0
    assert abs(waited.update(10.1, 0.0, 0.0, none, True) - 1.0) < 1e-9
    scraped = StallWatch(0.0, 0.0)
    scraped.update(0.1, 0.5, 0.0, {"collision_static": True}, True)
    for k in range(2, 51):  # along the wall for 5 s, still touching it
        scraped.update(k / 10, 1.5 * k, 0.0, none, True)
    for k in range(51, 121):
        length = scraped.update(k / 10, 75.0, 0.0, none, True)
    assert abs(length - 7.0) < 1e-6 and scraped.stalls == [[5.0, 7.0]]
    with pytest.raises(ValueError, match="at least 3"):
        Simulation(
            make_town("town1"),
            task_route(make_town("town1"), "straight", np.random.default_rng(3)),
            end_when_blocked_s=1.0,
        )
