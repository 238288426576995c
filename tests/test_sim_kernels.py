"""The compiled inner loops of the simulator step (`lerobot_cil.sim.kernels`) against plain
formulations of the same quantities, and a seed that drives exactly as it did before them."""

import math

import numpy as np
import pytest

from lerobot_cil.sim import kernels
from lerobot_cil.sim.agents import ExpertAgent
from lerobot_cil.sim.collisions import PEDESTRIAN_RADIUS, BodyCollider
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.tasks import random_route
from lerobot_cil.sim.town import CELL, make_town
from lerobot_cil.sim.traffic import _DISC_OFFSETS, LOOK_AHEAD, PATH_CLEARANCE, Traffic, _lane_network
from lerobot_cil.sim.vehicle import VehicleParams
from lerobot_cil.sim.world import Simulation


@pytest.fixture(scope="module")
def town():
    return make_town("town1")


def _pieces(town):
    """The paths of the traffic's packed network, in its order (lanes, then connectors)."""
    return [town.lanes[r] for r in sorted(town.lanes)] + [
        town.connectors[c].path for c in sorted(town.connectors)
    ]


def test_packed_paths_give_each_path_s_own_positions_and_clamp_at_the_ends(town):
    paths = _lane_network(town)[2]
    pieces = _pieces(town)
    rng = np.random.default_rng(0)
    piece = rng.integers(len(pieces), size=400)
    s = (
        rng.uniform(-0.1, 1.1, size=400) * paths.length[piece]
    )  # most inside, some before the start or past the end
    position, heading = paths.pose(piece.reshape(20, 20), s.reshape(20, 20))
    assert position.shape == heading.shape == (20, 20, 2)
    for k, (p, along) in enumerate(zip(piece.tolist(), s.tolist(), strict=True)):
        expected, _ = pieces[p].at(along)
        np.testing.assert_allclose(position.reshape(-1, 2)[k], expected, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(heading, axis=-1), 1.0, atol=1e-9)


def test_traffic_gaps_match_a_check_of_every_car_against_everything(town):
    traffic = Traffic(town, 25, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    for _ in range(30):  # traffic on the move, so that cars sit on lanes and connectors
        traffic.step(0.1, np.full((3, 2), 1e6), np.full(2, 1e6))
    pieces = _pieces(town)
    centres = traffic.centres()
    ego_discs = centres[3] + rng.normal(0.0, 4.0, size=(3, 2))  # the ego car next to a car
    walkers = np.concatenate(
        [centres[:10] + rng.normal(0.0, 5.0, size=(10, 2)), rng.uniform(-50, 300, (20, 2))]
    )
    # Where the ego car is about to be: on the path of a car that has it clear ahead otherwise.
    traffic._plan(ego_discs, np.full(2, 1e6), walkers)
    clear = np.isinf(traffic._gaps)
    yielding, pushy = np.flatnonzero(clear & traffic.yields), np.flatnonzero(clear & ~traffic.yields)
    assert len(yielding) and len(pushy)
    for k in (int(yielding[0]), int(pushy[0])):
        ahead = traffic.paths.pose(traffic.piece[k : k + 1], traffic.s[k : k + 1] + 9.0)[0][0]
        traffic._plan(ego_discs, ahead, walkers)
        gaps = traffic._gaps.copy()
        assert np.isfinite(gaps[k]) == bool(traffic.yields[k])  # only a yielding driver leaves it room
    traffic._plan(ego_discs, ahead, walkers)
    gaps = traffic._gaps.copy()
    assert np.isfinite(gaps).any() and not np.isfinite(gaps).all()  # something in the way of some cars only
    for i in range(len(traffic)):
        piece, along = int(traffic.piece[i]), float(traffic.s[i])
        others = [centres[j] for j in range(len(traffic)) if j != i] + list(ego_discs) + list(walkers)
        if traffic.yields[i]:
            others.append(ahead)
        expected = np.inf
        for metres in LOOK_AHEAD.tolist():
            at = along + metres
            path = pieces[piece]
            if at > path.length:
                at, path = at - path.length, pieces[int(traffic.next_piece[i])]
            point, _ = path.at(at)
            if min(float(np.hypot(*(point - o))) for o in others) < PATH_CLEARANCE:
                expected = metres - 2.25  # from the front bumper
                break
        assert gaps[i] == pytest.approx(expected, abs=1e-9), i


def test_body_overlap_with_other_road_users_is_the_summed_depth_of_every_disc(town):
    collider = BodyCollider(town, VehicleParams())
    rng = np.random.default_rng(1)
    # Substeps of a fast car: 3 m apart in all, with walkers near the last pose only too.
    poses = np.column_stack(
        [np.linspace(100.0, 103.0, 5), rng.normal(50.0, 0.1, 5), rng.normal(0.0, 0.05, 5)]
    )
    walkers = np.concatenate([rng.normal((100.0, 50.0), 2.0, (12, 2)), [[105.2, 50.0], [130.0, 50.0]]])
    depth = collider.penetration(poses, np.zeros((0, 3, 2)), walkers).pedestrian
    discs = collider.disc_centres(poses)  # (5, 3, 2)
    distance = np.linalg.norm(discs[:, :, None] - walkers[None, None], axis=-1)
    expected = np.clip(collider.radius + 0.3 - distance, 0.0, None).sum(axis=(1, 2))
    assert (expected > 0).all() and (distance[-1, :, -2] < collider.radius + 0.3).any()
    np.testing.assert_allclose(depth, expected, atol=1e-12)


def test_the_nearest_point_is_the_first_of_the_closest_in_the_window():
    points = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
    assert kernels.nearest_point(points, 0, 5, 1.1, 0.3) == 1
    assert kernels.nearest_point(points, 2, 5, 1.1, 0.3) == 3  # only within [lo, hi)
    assert kernels.nearest_point(points, 0, 5, 9.0, 0.0) == 4


def _path_at_in_numpy(path, s):
    """`Path.at` as it was written in numpy before its compiled loop."""
    s = min(max(float(s), 0.0), path.length)
    i = min(max(int(path.s.searchsorted(s)) - 1, 0), len(path.s) - 2)
    w = (s - path.s[i]) / max(path.s[i + 1] - path.s[i], 1e-9)
    p, t = path.points, path.tangents
    return p[i] + (p[i + 1] - p[i]) * w, t[i] + (t[i + 1] - t[i]) * w


def test_path_lookups_are_the_numpy_interpolation_and_clamp_at_the_ends(town):
    rng = np.random.default_rng(2)
    for path in _pieces(town)[::7]:
        for s in [-3.0, 0.0, path.length, path.length + 5.0, *rng.uniform(0, path.length, 20)]:
            (p, t), (p0, t0) = path.at(s), _path_at_in_numpy(path, s)
            assert np.array_equal(p, p0) and np.array_equal(t, t0)


def test_walkers_stand_beside_their_path_and_the_fleet_lists_every_vehicle(town):
    sim = Simulation(town, random_route(town, np.random.default_rng(1), min_length=150.0), 12, 5, 30)
    for _ in range(40):
        sim.step(0.1, 0.6)
    walkers = sim.walkers
    walkers._positions = None
    here = walkers.positions()
    centre, tangent = walkers.paths.pose(walkers.edge, walkers.s)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    assert np.array_equal(here, centre + normal * walkers.lateral[:, None])
    assert np.array_equal(walkers._centre, centre) and np.array_equal(walkers._normal, normal)
    traffic, ego = sim.traffic, sim.ego.state
    cars, headings = traffic.poses()
    offsets = sim.collider.discs
    circles = traffic.circles()
    assert np.array_equal(circles, cars[:, None] + offsets[None, :, None] * headings[:, None])
    discs = sim.collider.discs_of(ego.position, ego.heading)
    assert np.array_equal(discs, sim.collider.disc_centres(np.array([[ego.x, ego.y, ego.yaw]]))[0])
    for x, y, yaw in np.random.default_rng(8).uniform(-200.0, 200.0, (50, 3)):
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        one = sim.collider.disc_centres(np.array([[x, y, yaw]]))[0]
        assert np.array_equal(sim.collider.discs_of(np.array([x, y]), heading), one)
    out = kernels.fleet(cars, headings, traffic.speed, circles, ego.position, ego.heading, ego.speed, discs)
    speeds = np.concatenate([traffic.speed, [ego.speed]])
    expected = (
        np.concatenate([cars, ego.position[None]]),
        np.concatenate([headings, ego.heading[None]]),
        speeds,
        np.concatenate([circles.reshape(-1, 2), discs]),
        np.repeat(speeds, 3),
    )
    assert all(np.array_equal(a, b) for a, b in zip(out, expected, strict=True))


def _walk_in_python(s, direction, speed, walking, dt, low, high):
    """The sidewalk stride as a plain loop over a `walking` mask (what the kernel took before)."""
    for k in range(len(s)):
        if walking[k]:
            s[k] += direction[k] * speed[k] * dt
            if s[k] < low or s[k] > high[k]:
                direction[k] = -direction[k]
        s[k] = min(max(s[k], low), high[k])


def test_walkers_start_crossing_from_the_sidewalk_only_and_walk_only_there():
    rng = np.random.default_rng(9)
    crossing, arrived = rng.random(60) < 0.3, rng.random(60) < 0.2
    draws = rng.random(60)
    expected = np.flatnonzero(~crossing & ~arrived & (draws < 0.5))
    assert len(expected)
    assert np.array_equal(kernels.walkers_starting(crossing, arrived, draws, 0.5), expected)
    s, direction = rng.uniform(8.0, 64.0, 60), rng.choice([-1.0, 1.0], 60)
    speed, high = rng.uniform(1.0, 1.6, 60), np.full(60, 61.0)
    want_s, want_direction = s.copy(), direction.copy()
    _walk_in_python(want_s, want_direction, speed, ~crossing & ~arrived, 2.0, 12.0, high)
    kernels.walkers_walk(s, direction, speed, crossing, arrived, 2.0, 12.0, high)
    assert np.array_equal(s, want_s) and np.array_equal(direction, want_direction)
    assert ((s == 12.0) | (s == 61.0)).any()  # some reached an end of their walk and turned back


def test_the_first_deeper_candidate_is_numpys_first_over_the_margin():
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(2, 9))
        static = rng.integers(0, 2, n).astype(float) * rng.integers(0, 2)
        vehicle, pedestrian = rng.uniform(0, 0.2, n) * rng.integers(0, 2), rng.uniform(0, 0.2, n)
        pedestrian[1:] = np.where(rng.random(n - 1) < 0.5, pedestrian[0], pedestrian[1:])  # ties
        depth = static * 0.2 + vehicle + pedestrian
        deeper = depth[1:] > depth[0] + 1e-9
        expected = int(np.argmax(deeper)) if deeper.any() else -1
        assert kernels.first_deeper(static, vehicle, pedestrian, 0.2) == expected
    zero, grazing = np.zeros(3), np.array([0.0, 1e-9, 2e-9])  # exactly at the margin is not deeper
    assert kernels.first_deeper(zero, zero, grazing, 0.2) == 1


def test_one_call_for_the_bodys_push_is_the_penetration_check_where_the_poses_are_clear(town):
    collider = BodyCollider(town, VehicleParams())
    clear_cells = town.clear_of_obstacles(collider.reach)
    rng = np.random.default_rng(11)
    roads = town.lanes[sorted(town.lanes)[3]].points
    checked = {"clear": 0, "not clear": 0, "pushes": 0}
    for _ in range(400):
        start = roads[int(rng.integers(len(roads)))] + rng.normal(0.0, 3.0, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        steps = np.arange(5)[:, None] * rng.uniform(0.0, 0.3) * np.array([np.cos(yaw), np.sin(yaw)])
        poses = np.column_stack([start + steps, yaw + rng.normal(0.0, 0.02, 5)])
        cars = (poses[-1, :2] + rng.normal(0.0, 3.0, (3, 2)))[:, None] + rng.normal(0.0, 1.0, (3, 3, 2))
        walkers = poses[-1, :2] + rng.normal(0.0, 2.0, (4, 2))
        clear, k, static, car, walker = kernels.body_push(
            poses, np.cos(poses[:, 2]), np.sin(poses[:, 2]), collider.discs, cars.reshape(-1, 2),
            2 * collider.radius, walkers, collider.radius + PEDESTRIAN_RADIUS, collider.reach, town.origin, 1.0 / CELL,
            clear_cells, CELL,
        )  # fmt: skip
        pen = collider.penetration(poses, cars, walkers)
        if not clear:  # then the caller runs the whole check: something static is near
            assert (
                kernels.cells_clear(poses[:, 0], poses[:, 1], town.origin, 1.0 / CELL, clear_cells) is False
            )
            checked["not clear"] += 1
            continue
        assert not pen.static.any() and not pen.off_map.any()
        assert k == kernels.first_deeper(pen.static, pen.vehicle, pen.pedestrian, CELL)
        assert not static
        if k >= 0:
            assert car == (pen.vehicle[k + 1] > pen.vehicle[0] + 1e-9)
            assert walker == (pen.pedestrian[k + 1] > pen.pedestrian[0] + 1e-9)
            checked["pushes"] += 1
        checked["clear"] += 1
    assert min(checked.values()) > 10, checked


def test_the_traffic_s_poses_come_with_their_body_discs(town):
    traffic = Traffic(town, 20, np.random.default_rng(12))
    position, heading = traffic.paths.pose(traffic.piece, traffic.s)
    got = kernels.path_poses_discs(*traffic.paths.arrays, traffic.piece, traffic.s, _DISC_OFFSETS)
    assert np.array_equal(got[0], position) and np.array_equal(got[1], heading)
    assert np.array_equal(got[2], kernels.disc_centres(position, heading, _DISC_OFFSETS))
    outcomes, asked = set(), 0
    for _ in range(80):  # the move reports whether a car went past the end of its piece
        speed, s = traffic.speed.copy(), traffic.s.copy()
        asking = traffic._plan(np.full((3, 2), 1e6), np.full(2, 1e6), np.zeros((0, 2)))
        assert asking == traffic._asks.sum()
        asked += asking
        past = kernels.traffic_move(
            traffic._target, traffic._remaining, traffic._approaching, traffic.holding, speed, s, traffic._gaps,
            0.5, 0.3, traffic.paths.length, traffic.piece,
        )  # fmt: skip
        assert past == bool((s > traffic.paths.length[traffic.piece]).any())
        outcomes.add(past)
        traffic.step(0.5, np.full((3, 2), 1e6), np.full(2, 1e6))
    assert outcomes == {True, False} and asked > 0


def _may_cross_in_numpy(walker, vehicles, headings, speeds, margin=7.0, reaction=1.0, deceleration=3.0):
    """Pedestrians' gap acceptance as it was written in numpy before its compiled loop."""
    if not len(vehicles):
        return True
    rel = walker - vehicles
    distance = np.linalg.norm(rel, axis=1)
    coming = (rel * headings).sum(axis=1) > 0.3 * distance
    needed = margin + reaction * speeds + speeds**2 / (2 * deceleration)
    return not bool((coming & (distance < needed)).any() or (distance < margin).any())


def test_a_walker_may_cross_by_the_numpy_gap_rule():
    rng = np.random.default_rng(13)
    outcomes = set()
    for _ in range(500):
        n = int(rng.integers(0, 5))
        vehicles, speeds = rng.uniform(-40.0, 40.0, (n, 2)), rng.uniform(0.0, 9.0, n)
        angle = rng.uniform(-np.pi, np.pi, n)
        headings = np.column_stack([np.cos(angle), np.sin(angle)])
        walker = rng.uniform(-5.0, 5.0, 2)
        want = _may_cross_in_numpy(walker, vehicles, headings, speeds, 7.3, 1.2, 2.7)
        assert kernels.may_cross(walker[0], walker[1], vehicles, headings, speeds, 7.3, 1.2, 2.7) == want
        outcomes.add(want)
    assert outcomes == {True, False}


def _walkers_step_as_before(walkers, dt, vehicles, headings, speeds, bodies, body_speeds):
    """`Pedestrians.step` as it was before its one compiled call: the crossing stride, the draws,
    the numpy gap rule, the sidewalk stride, the positions computed afresh."""
    from lerobot_cil.sim import pedestrians as p

    here = walkers.positions()
    arrived = kernels.walkers_cross(
        here, walkers._centre, walkers._normal, walkers.lateral, walkers.side, walkers.speed, walkers.crossing,
        walkers.waited, bodies, body_speeds, dt, p.SIDEWALK_OFFSET, p.MOVING, p.BODY_CLEARANCE**2,
        p.KEEP_OFF**2, p.TURN_BACK_S,
    )  # fmt: skip
    draws = walkers.rng.random(len(walkers))
    for k in kernels.walkers_starting(walkers.crossing, arrived, draws, p.CROSS_RATE * dt):
        args = (p.GAP_MARGIN, p.REACTION_TIME, p.ACCEPTED_DECELERATION)
        if _may_cross_in_numpy(here[k], vehicles, headings, speeds, *args):
            walkers.crossing[k] = True
    kernels.walkers_walk(
        walkers.s, walkers.direction, walkers.speed, walkers.crossing, arrived, dt, p.JUNCTION_CLEARANCE,
        walkers._high,
    )  # fmt: skip
    walkers._positions = None
    walkers.positions()


def test_the_walkers_one_call_steps_them_as_their_separate_loops_did(town, monkeypatch):
    from lerobot_cil.sim import pedestrians

    # Constants unlike one another, so that arguments passed in the wrong places show; crossings often.
    for name, value in (("GAP_MARGIN", 6.3), ("REACTION_TIME", 1.4), ("ACCEPTED_DECELERATION", 2.6)):
        monkeypatch.setattr(pedestrians, name, value)
    monkeypatch.setattr(pedestrians, "CROSS_RATE", 1.5)
    new, old = (pedestrians.Pedestrians(town, 40, np.random.default_rng(16)) for _ in range(2))
    traffic_rng = np.random.default_rng(17)
    crossed = held = 0
    for step in range(300):
        if step % 50 < 10:  # now and then no vehicle at all
            vehicles, headings, speeds = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        else:
            vehicles = old.positions()[traffic_rng.integers(0, 40, 8)] + traffic_rng.normal(0.0, 6.0, (8, 2))
            angle = traffic_rng.uniform(-np.pi, np.pi, 8)
            headings = np.column_stack([np.cos(angle), np.sin(angle)])
            speeds = traffic_rng.uniform(0.0, 8.0, 8) * (traffic_rng.random(8) < 0.7)  # some stopped
        bodies = (vehicles[:, None] + _DISC_OFFSETS[None, :, None] * headings[:, None]).reshape(-1, 2)
        body_speeds = np.repeat(speeds, 3)
        was_crossing = new.crossing.copy()
        new.step(0.1, vehicles, headings, speeds, bodies, body_speeds)
        _walkers_step_as_before(old, 0.1, vehicles, headings, speeds, bodies, body_speeds)
        for name in (
            "s",
            "lateral",
            "side",
            "direction",
            "crossing",
            "waited",
            "_positions",
            "_centre",
            "_normal",
        ):
            assert np.array_equal(getattr(new, name), getattr(old, name)), (step, name)
        crossed += int((was_crossing & ~new.crossing).sum())
        held += int((new.waited > 0).sum())
    assert crossed > 10 and held > 0
    with pytest.raises(ValueError, match="8 vehicles with 8 headings and 7 speeds"):
        new.step(0.1, vehicles, headings, speeds[:7], bodies, body_speeds)


def _resolve_as_before(collider, current, candidates, cars, walkers):
    """`BodyCollider.resolve`'s outcome (without the contacts) as it was before its one call."""
    poses = np.empty((len(candidates) + 1, 3))
    poses[0] = current.x, current.y, current.yaw
    poses[1:] = candidates[:, :3]
    pen = collider.penetration(poses, cars, walkers)
    k = kernels.first_deeper(pen.static, pen.vehicle, pen.pedestrian, CELL)
    blocked = dict.fromkeys(("static", "vehicle", "pedestrian"), False)
    if k < 0:
        return candidates[-1].tolist(), blocked, bool(pen.off_map[-1])
    for name in blocked:
        blocked[name] = bool(getattr(pen, name)[k + 1] > getattr(pen, name)[0] + 1e-9)
    x, y, yaw = candidates[k - 1, :3].tolist() if k > 0 else (current.x, current.y, current.yaw)
    return [x, y, yaw, 0.0, float(candidates[-1, 4])], blocked, bool(pen.off_map[k])


def test_the_bodys_one_call_resolves_a_move_as_the_whole_check_did(town):
    from lerobot_cil.sim.town import OBSTACLE
    from lerobot_cil.sim.vehicle import Vehicle, VehicleState

    rng = np.random.default_rng(18)
    rows, cols = np.nonzero(town.cls == OBSTACLE)
    seen = {"clear": 0, "static": 0, "vehicle": 0, "pedestrian": 0, "off_map": 0}
    for case in range(600):
        if case % 3 == 0:  # near an obstacle cell
            i = int(rng.integers(len(rows)))
            start = town.origin + (np.array([cols[i], rows[i]]) + 0.5) * CELL + rng.normal(0.0, 2.5, 2)
        elif case % 3 == 1:  # near the map's edge
            start = town.origin + rng.uniform(-1.0, 3.0, 2)
        else:  # anywhere, with road users around
            start = town.origin + rng.uniform(0.0, 1.0, 2) * np.array(town.shape[::-1]) * CELL
        car = Vehicle(VehicleState(*start, rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 12.0)))
        candidates = car.substep_rows(rng.uniform(-1, 1), rng.uniform(-1, 1), 0.1)
        n_cars, n_walkers = int(rng.integers(0, 3)), int(rng.integers(0, 3))
        cars = (candidates[-1, :2] + rng.normal(0.0, 2.5, (n_cars, 2)))[:, None] + rng.normal(
            0.0, 1.0, (n_cars, 3, 2)
        )
        walkers = candidates[-1, :2] + rng.normal(0.0, 1.5, (n_walkers, 2))
        want_end, want_blocked, want_off_map = _resolve_as_before(
            BodyCollider(town, VehicleParams()), car.state, candidates, cars, walkers
        )
        end, blocked, off_map = BodyCollider(town, VehicleParams()).resolve(
            car.state, candidates, cars, walkers
        )
        got = ([end.x, end.y, end.yaw, end.speed, end.steer], blocked, off_map)
        assert got == (want_end, want_blocked, want_off_map), case
        seen["clear"] += not any(blocked.values()) and not off_map
        seen["off_map"] += off_map
        for name, value in blocked.items():
            seen[name] += value
    assert min(seen.values()) > 5, seen


def test_the_ego_heading_follows_a_state_set_from_outside(town):
    from lerobot_cil.sim.vehicle import VehicleState

    sim = Simulation(town, random_route(town, np.random.default_rng(19), min_length=80.0), 0, 0, 0)
    for _ in range(5):
        sim.step(0.2, 0.5)
        assert np.array_equal(sim._ego_heading(), sim.ego.state.heading)
    sim.ego.state = VehicleState(sim.ego.state.x, sim.ego.state.y, 1.25)
    assert np.array_equal(sim._ego_heading(), [np.cos(1.25), np.sin(1.25)])
    sim.ego.state.yaw = -0.0  # in place, even to a zero of the other sign
    assert np.array_equal(sim._ego_heading(), sim.ego.state.heading)
    assert math.copysign(1.0, sim._ego_heading()[1]) == -1.0


def test_the_experts_one_call_is_its_progress_its_pursuit_point_and_its_speed(town):
    route = random_route(town, np.random.default_rng(14), min_length=120.0)
    expert, path = Expert(route), route.path
    p = expert.params
    rng = np.random.default_rng(15)
    beyond = 0
    for i in np.linspace(0, len(path.s) - 1, 200).astype(int):
        x, y = path.points[i] + rng.normal(0.0, 0.5, 2)
        speed, index = rng.uniform(0.0, 8.0), max(0, int(i) - int(rng.integers(0, 8)))
        obstacles, walkers = (
            path.points[i] + rng.normal(0.0, 8.0, (3, 2)),
            path.points[i] + rng.normal(0.0, 6.0, (2, 2)),
        )
        got = kernels.expert_pursuit(
            path.s, path.points, path.tangents, expert._braking, index, x, y, speed, obstacles, walkers,
            p.lookahead_min, p.lookahead_gain, p.cruise, p.comfort_brake, p.stop_gap, 2.4**2, 2.6**2,
        )  # fmt: skip
        expert.progress.index = index
        s = expert.progress.update(np.array([x, y]))
        lookahead = max(p.lookahead_min, p.lookahead_gain * speed + 2.0)
        point, _ = path.at(s + lookahead)
        if s + lookahead > path.length:
            point = path.points[-1] + path.tangents[-1] * (s + lookahead - path.length)
            beyond += 1
        want = (expert.progress.index, s, float(point[0]) - x, float(point[1]) - y)
        assert got[:4] == want
        assert got[4] == kernels.expert_speed(
            path.s, path.points, expert._braking, s, obstacles, walkers, p.cruise, p.comfort_brake, p.stop_gap,
            2.4**2, 2.6**2,
        )  # fmt: skip
    assert beyond > 0  # the last points look past the goal


def test_clear_between_is_numpys_nearest_distance_over_the_stretch(town):
    path = random_route(town, np.random.default_rng(6), min_length=150.0).path
    rng = np.random.default_rng(7)
    for _ in range(200):
        i0, i1 = np.sort(rng.integers(len(path.s), size=2))
        s0, s1 = path.s[i0], path.s[i1]  # the ends exactly on path points: (s0, s1] is open at s0
        others = path.points[[i0, *rng.integers(len(path.points), size=3)]] + rng.normal(0.0, 2.0, (4, 2))
        between = path.points[(path.s > s0) & (path.s <= s1)]
        expected = not len(between) or bool(
            np.linalg.norm(others[:, None] - between[None], axis=-1).min() > 2.4
        )
        assert kernels.clear_between(path.s, path.points, s0, s1, others, 2.4) == expected
    assert kernels.clear_between(path.s, path.points, 0.0, path.length, np.zeros((0, 2)), 2.4)


def _expert_speed_in_numpy(expert, s, obstacles, walkers):
    """The curve and path-ahead part of the expert's target speed as it was in numpy."""
    p, path = expert.params, expert.route.path
    i0, i1 = path.s.searchsorted(s, side="left"), path.s.searchsorted(s + 30.0, side="right")
    target = (
        math.sqrt(max(0.0, float(expert._braking[i0:i1].min()) - 2 * p.comfort_brake * s))
        if i1 > i0
        else p.cruise
    )
    f0, f1 = path.s.searchsorted(s + 2.25, side="right"), path.s.searchsorted(s + 27.0, side="left")
    pts, here = path.points[f0:f1], path.points[min(i0, len(path.s) - 1)]
    for points, margin in ((obstacles, 2.4), (walkers, 2.6)):
        if not len(points) or not len(pts):
            continue
        near = points[np.abs(points - here).max(axis=1) < 30.0]
        hit = (((pts[:, None] - near[None]) ** 2).sum(axis=-1) < margin**2).any(axis=1) if len(near) else []
        if np.any(hit):
            gap = float(path.s[f0 + int(np.argmax(hit))]) - s - 4.5
            target = min(target, max(0.0, np.sqrt(max(0.0, 2 * 3.0 * (gap - p.stop_gap)))))
    return target


def test_the_experts_target_speed_is_the_numpy_rule(town):
    route = random_route(town, np.random.default_rng(4), min_length=200.0)
    expert = Expert(route)
    rng = np.random.default_rng(5)
    checked = slowed = 0
    for s in rng.uniform(0.0, route.length, 300):
        ahead = route.path.points[
            min(route.path.s.searchsorted(s + rng.uniform(0, 30)), len(route.path.s) - 1)
        ]
        # Something on the path just ahead of the front bumper or beside the car, and scattered.
        at = route.path.s.searchsorted(s + rng.uniform(0.0, 4.0, 2)).clip(0, len(route.path.s) - 1)
        obstacles = np.concatenate(
            [route.path.points[at], ahead + rng.normal(0.0, 2.0, size=(int(rng.integers(0, 4)), 2))]
        )
        walkers = np.concatenate([ahead + rng.normal(0.0, 3.0, (2, 2)), rng.uniform(-50, 300, (5, 2))])
        p = expert.params
        got = kernels.expert_speed(
            route.path.s, route.path.points, expert._braking, float(s), obstacles, walkers, p.cruise,
            p.comfort_brake, p.stop_gap, 2.4**2, 2.6**2,
        )  # fmt: skip
        want = _expert_speed_in_numpy(expert, float(s), obstacles, walkers)
        assert got == want  # the same float64 operations in the same order
        checked += 1
        slowed += want < min(expert.params.cruise, expert.curve_speed.min()) - 0.5
    assert checked == 300 and slowed > 20  # the obstacles did slow it down, often


# Checkpoints of two episodes as the simulator drove them before its loops were compiled (commit
# 3160952, numpy): ego x, y, the sum of the traffic's arc lengths, the sum of the walkers' lateral
# offsets, after 80, 160 and 240 steps. The compiled loops do the same float64 arithmetic, so the
# same seed gives the same episode: one decision taken otherwise (a walker crossing, a car
# yielding) would move these by metres. The bound leaves room for other CPUs' last bits.
BEFORE = {
    "town1": [
        (44.933673084, 104.651887681, 270.111854779, -25.273350531),
        (0.191506102, 98.713738106, 306.813362374, -7.848096871),
        (-1.611178374, 57.719187805, 313.786848395, 1.808666222),
    ],
    "town2": [
        (37.426292747, 133.499177626, 251.559285117, -10.181720195),
        (51.507158554, 101.110570012, 318.60599223, 20.364259715),
        (14.506188936, 90.505947481, 265.940230816, 40.354181291),
    ],
}


@pytest.mark.parametrize("town_name", sorted(BEFORE))
def test_a_seed_drives_the_same_episode_as_before_the_compiled_loops(town_name):
    town = make_town(town_name)
    sim = Simulation(
        town, random_route(town, np.random.default_rng(3), min_length=150.0), 20, seed=11, pedestrians=50
    )
    expert = ExpertAgent()
    expert.reset(sim)
    marks = []
    for step in range(1, 241):
        sim.step(*expert.act(sim))
        if step % 80 == 0:
            s = sim.ego.state
            marks.append((s.x, s.y, float(sim.traffic.s.sum()), float(sim.walkers.lateral.sum())))
    np.testing.assert_allclose(marks, BEFORE[town_name], atol=1e-6)


def test_walkers_among_the_traffic_step_as_among_its_fleet(town):
    from lerobot_cil.sim.pedestrians import Pedestrians

    traffic = Traffic(town, 15, np.random.default_rng(20))
    among, given = (Pedestrians(town, 30, np.random.default_rng(21)) for _ in range(2))
    ego, heading, discs = (
        np.array([60.0, 40.0]),
        np.array([0.6, 0.8]),
        np.array([[59.0, 39.0], [60.0, 40.0], [61.0, 41.0]]),
    )
    for _ in range(100):
        traffic.step(0.1, discs, ego + heading, among.positions())
        among.step_among(0.1, traffic, ego, heading, 3.5, discs)
        cars, headings = traffic.poses()
        given.step(
            0.1, *kernels.fleet(cars, headings, traffic.speed, traffic.circles(), ego, heading, 3.5, discs)
        )
        assert np.array_equal(among.positions(), given.positions())
        assert np.array_equal(among.crossing, given.crossing) and np.array_equal(among.waited, given.waited)
    assert among.crossing.any() or (among.side != Pedestrians(town, 30, np.random.default_rng(21)).side).any()
