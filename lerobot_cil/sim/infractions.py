"""Per-step infraction checks: collisions with vehicles and static objects, driving on the
opposite lane, and driving on the sidewalk or off the road.

Shares are the fraction of sample points of the car's body that are in the wrong place; an
infraction is reported when the share reaches `SHARE_THRESHOLD`.
"""

from dataclasses import dataclass

import numpy as np

from lerobot_cil.sim.town import OBSTACLE, OFFROAD, ROAD, SIDEWALK, Town
from lerobot_cil.sim.vehicle import Vehicle

SHARE_THRESHOLD = 0.2
PEDESTRIAN_RADIUS = 0.3
INFRACTION_NAMES = (
    "collision_vehicle",
    "collision_pedestrian",
    "collision_static",
    "opposite_lane",
    "sidewalk",
)


@dataclass
class Infractions:
    collision_vehicle: bool = False
    collision_pedestrian: bool = False
    collision_static: bool = False
    opposite_lane: bool = False
    sidewalk: bool = False
    opposite_share: float = 0.0
    sidewalk_share: float = 0.0

    def as_dict(self) -> dict[str, bool]:
        return {name: bool(getattr(self, name)) for name in INFRACTION_NAMES}

    @property
    def any(self) -> bool:
        return any(self.as_dict().values())


def body_points(vehicle: Vehicle) -> np.ndarray:
    """Corners, centre and the midpoints of the sides: (9, 2)."""
    c = vehicle.footprint()
    mids = np.stack([(c[0] + c[1]) / 2, (c[2] + c[3]) / 2, (c[0] + c[2]) / 2, (c[1] + c[3]) / 2])
    return np.concatenate([c, mids])


def check(
    town: Town, vehicle: Vehicle, others: np.ndarray | None = None, pedestrians: np.ndarray | None = None
) -> Infractions:
    """`others`: (cars, k, 2) disc centres of the other vehicles, discs as the ego car's;
    `pedestrians`: (n, 2) positions of walkers (discs of PEDESTRIAN_RADIUS)."""
    points = body_points(vehicle)
    cls = town.classify(points)
    heading = vehicle.state.heading
    on_road = cls == ROAD
    direction = town.traffic_direction(points)
    against = on_road & (direction @ heading < -0.3)
    opposite_share = float(against.mean())
    sidewalk_share = float(np.isin(cls, (SIDEWALK, OFFROAD, OBSTACLE)).mean())
    hit_vehicle = False
    if others is not None and len(others):
        ego = vehicle.circles()
        d = np.linalg.norm(others.reshape(-1, 1, 2) - ego[None], axis=-1)
        hit_vehicle = bool((d < 2 * vehicle.circle_radius).any())
    hit_pedestrian = False
    if pedestrians is not None and len(pedestrians):
        d = np.linalg.norm(pedestrians.reshape(-1, 1, 2) - vehicle.circles()[None], axis=-1)
        hit_pedestrian = bool((d < vehicle.circle_radius + PEDESTRIAN_RADIUS).any())
    return Infractions(
        collision_vehicle=hit_vehicle,
        collision_pedestrian=hit_pedestrian,
        collision_static=bool((cls == OBSTACLE).any()),
        opposite_lane=opposite_share >= SHARE_THRESHOLD,
        sidewalk=sidewalk_share >= SHARE_THRESHOLD,
        opposite_share=opposite_share,
        sidewalk_share=sidewalk_share,
    )
