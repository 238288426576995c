"""Infractions, CoRL2017-style: collisions with vehicles, pedestrians and static objects, driving on
the opposite lane, and driving on the sidewalk or off the road.

Lane infractions are shares of sample points of the car's body in the wrong place, reported at
the thresholds of CARLA's driving benchmark (0.4 of the body on the other lane, 0.3 off the road:
`driving_benchmark/metrics.py`); collisions are the contacts of the solid world (`collisions.py`).
An episode counts onsets, with hysteresis: an infraction counts again only after the car has been
clear of it for `CLEAR_TIME_S` (CARLA re-counts after 20 frames at 10 fps), so a car weaving on the
centre line or resting against a wall counts once.
"""

import math
from dataclasses import dataclass

import numpy as np

from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import CELL, OBSTACLE, OFFROAD, ROAD, SIDEWALK, Town
from lerobot_cil.sim.vehicle import Vehicle, VehicleParams

OPPOSITE_LANE_THRESHOLD = 0.4
OFF_ROAD_THRESHOLD = 0.3
CLEAR_TIME_S = 2.0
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


# By ground class, for the compiled check.
_ROAD = np.isin(np.arange(5), (ROAD,))
_OFF_THE_ROAD = np.isin(np.arange(5), (SIDEWALK, OFFROAD, OBSTACLE))
_OBSTACLE = np.isin(np.arange(5), (OBSTACLE,))


_OFFSETS: dict[tuple[float, float], np.ndarray] = {}  # by (length, width)


def _body_offsets(params: VehicleParams) -> np.ndarray:
    """Corners, centre and the midpoints of the sides in the car's frame (forward, left): (9, 2).
    Kept by the body's size: a frozen dataclass hashes all its fields, a microsecond every step."""
    hl, hw = params.length / 2, params.width / 2
    offsets = _OFFSETS.get((hl, hw))
    if offsets is None:
        offsets = _OFFSETS[(hl, hw)] = np.array(
            [(hl, -hw), (hl, hw), (-hl, -hw), (-hl, hw), (0, 0), (hl, 0), (-hl, 0), (0, -hw), (0, hw)],
            dtype=float,
        )
    return offsets


def check(town: Town, vehicle: Vehicle, contacts: dict[str, bool] | None = None) -> Infractions:
    """The infractions of the car's current pose; `contacts`: {static, vehicle, pedestrian} from
    the collider (none given: only static objects, read from the ground raster)."""
    s = vehicle.state
    opposite_share, sidewalk_share, on_obstacle = kernels.body_ground(
        s.x, s.y, math.cos(s.yaw), math.sin(s.yaw), _body_offsets(vehicle.params), town.origin,
        1.0 / CELL, town.cls, town.lane_dir, _ROAD, _OFF_THE_ROAD, _OBSTACLE,
    )  # fmt: skip
    if contacts is None:
        contacts = {"static": on_obstacle, "vehicle": False, "pedestrian": False}
    return Infractions(
        collision_vehicle=contacts["vehicle"],
        collision_pedestrian=contacts["pedestrian"],
        collision_static=contacts["static"],
        opposite_lane=opposite_share >= OPPOSITE_LANE_THRESHOLD,
        sidewalk=sidewalk_share >= OFF_ROAD_THRESHOLD,
        opposite_share=opposite_share,
        sidewalk_share=sidewalk_share,
    )


class InfractionCounter:
    """Onsets per infraction over an episode: one when it starts, re-armed only after the car has
    been clear of it for `clear_time` seconds."""

    def __init__(self, dt: float, clear_time: float = CLEAR_TIME_S):
        self.clear_steps = max(1, round(clear_time / dt))
        self.counts = dict.fromkeys(INFRACTION_NAMES, 0)
        self._clear_for = dict.fromkeys(INFRACTION_NAMES, self.clear_steps)  # armed at the start

    def update(self, now: Infractions) -> dict[str, bool]:
        """Counts this step's infractions; returns which of them are new onsets."""
        onsets = {}
        for name, active in now.as_dict().items():
            onsets[name] = active and self._clear_for[name] >= self.clear_steps
            self.counts[name] += int(onsets[name])
            self._clear_for[name] = 0 if active else self._clear_for[name] + 1
        return onsets
