"""The compiled inner loops of the simulator step (`lerobot_cil.sim.kernels`) against plain
formulations of the same quantities, and a seed that drives exactly as it did before them."""

import numpy as np
import pytest

from lerobot_cil.sim import kernels
from lerobot_cil.sim.agents import ExpertAgent
from lerobot_cil.sim.collisions import BodyCollider
from lerobot_cil.sim.tasks import random_route
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.traffic import LOOK_AHEAD, PATH_CLEARANCE, Traffic, _lane_network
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
    clear = np.isinf(traffic._gaps(ego_discs, np.full(2, 1e6), walkers))
    yielding, pushy = np.flatnonzero(clear & traffic.yields), np.flatnonzero(clear & ~traffic.yields)
    assert len(yielding) and len(pushy)
    for k in (int(yielding[0]), int(pushy[0])):
        ahead = traffic.paths.pose(traffic.piece[k : k + 1], traffic.s[k : k + 1] + 9.0)[0][0]
        gaps = traffic._gaps(ego_discs, ahead, walkers)
        assert np.isfinite(gaps[k]) == bool(traffic.yields[k])  # only a yielding driver leaves it room
    gaps = traffic._gaps(ego_discs, ahead, walkers)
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
