"""What the ego car's body runs into: buildings, walls, trees and poles (the town's OBSTACLE cells),
other cars and pedestrians, and the edge of the map.

The world is solid, as in CARLA: a move that would push the body further into something is not
made; the car stops where it was (speed zero) and the contact is reported. A move that does not
deepen a contact is allowed, so a car can turn or back away from what it hit.
"""

from dataclasses import dataclass, field

import numpy as np

from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import CELL, OBSTACLE, Town
from lerobot_cil.sim.vehicle import VehicleParams, VehicleState

PEDESTRIAN_RADIUS = 0.3
SAMPLE_SPACING = 0.9 * CELL  # along the body's outline: no obstacle cell fits between two samples
CONTACT_RELEASE_M = 0.3  # a contact ends once the car is this far from where it began, or clear of it
CATEGORIES = ("static", "vehicle", "pedestrian")


def outline_offsets(params: VehicleParams) -> np.ndarray:
    """Points of the body in the car's frame (forward, left): its outline every SAMPLE_SPACING
    and its centre line, (k, 2)."""
    hl, hw = params.length / 2, params.width / 2
    along = np.linspace(-hl, hl, int(np.ceil(params.length / SAMPLE_SPACING)) + 1)
    across = np.linspace(-hw, hw, int(np.ceil(params.width / SAMPLE_SPACING)) + 1)[1:-1]
    sides = [np.stack([along, np.full_like(along, y)], axis=1) for y in (-hw, hw, 0.0)]
    ends = [np.stack([np.full_like(across, x), across], axis=1) for x in (-hl, hl)]
    return np.concatenate(sides + ends)


def disc_offsets(params: VehicleParams) -> np.ndarray:
    """Distances along the heading of the three discs (radius width/2 + 0.05) covering a body."""
    return np.array([-(params.length / 2 - params.width / 2), 0.0, params.length / 2 - params.width / 2])


def disc_radius(params: VehicleParams) -> float:
    return params.width / 2 + 0.05


@dataclass
class Penetration:
    """How deep each of several candidate poses is in what it touches."""

    static: np.ndarray  # body samples on obstacle cells, per pose
    vehicle: np.ndarray  # summed disc overlap with other cars, metres
    pedestrian: np.ndarray  # summed disc overlap with walkers, metres
    off_map: np.ndarray  # any body sample beyond the mapped ground

    def depth(self) -> np.ndarray:
        return self.static * CELL + self.vehicle + self.pedestrian


@dataclass
class Contacts:
    """What the car is touching now, and where each contact began."""

    touching: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(CATEGORIES, False))
    began_at: dict[str, np.ndarray | None] = field(default_factory=lambda: dict.fromkeys(CATEGORIES))


class BodyCollider:
    """Checks candidate poses of one car against a town and the other road users."""

    def __init__(self, town: Town, params: VehicleParams):
        self.town = town
        self.outline = outline_offsets(params)
        self.discs = disc_offsets(params)
        self.radius = disc_radius(params)
        self.reach = float(np.hypot(params.length / 2, params.width / 2))  # centre to the farthest corner
        self.contacts = Contacts()

    def _points(self, poses: np.ndarray) -> np.ndarray:
        """(poses, k, 2) world positions of the outline samples of each (x, y, yaw) pose."""
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        fx, fy = self.outline[:, 0], self.outline[:, 1]
        x = poses[:, :1] + c[:, None] * fx - s[:, None] * fy
        y = poses[:, 1:2] + s[:, None] * fx + c[:, None] * fy
        return np.stack([x, y], axis=-1)

    def disc_centres(self, poses: np.ndarray) -> np.ndarray:
        """(poses, 3, 2) centres of the body discs of each pose."""
        heading = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=-1)
        return kernels.disc_centres(np.ascontiguousarray(poses[:, :2]), heading, self.discs)

    def discs_of(self, position: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(3, 2) `disc_centres` of one pose given as its position and unit heading (fewer calls)."""
        return kernels.pose_discs(position, heading, self.discs)

    def _static(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body samples on obstacle cells and whether any sample is off the map, per pose."""
        town = self.town
        points = self._points(poses)
        ij = np.floor((points - town.origin) / CELL).astype(np.int64)
        cols, rows = ij[..., 0], ij[..., 1]
        inside = (cols >= 0) & (rows >= 0) & (cols < town.shape[1]) & (rows < town.shape[0])
        cls = town.cls[np.clip(rows, 0, town.shape[0] - 1), np.clip(cols, 0, town.shape[1] - 1)]
        return ((cls == OBSTACLE) & inside).sum(axis=1).astype(np.float64), ~inside.all(axis=1)

    def penetration(self, poses: np.ndarray, cars: np.ndarray, walkers: np.ndarray) -> Penetration:
        """`poses` (p, 3) as (x, y, yaw); `cars` (c, 3, 2) disc centres of the other cars;
        `walkers` (w, 2)."""
        static, off_map = self._static(poses)
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        vehicle = kernels.disc_overlap(
            poses, cos, sin, self.discs, cars.reshape(-1, 2), 2 * self.radius, self.reach
        )
        pedestrian = kernels.disc_overlap(
            poses, cos, sin, self.discs, walkers.reshape(-1, 2), self.radius + PEDESTRIAN_RADIUS, self.reach
        )
        return Penetration(static, vehicle, pedestrian, off_map)

    def resolve(
        self, current: VehicleState, candidates: np.ndarray, cars: np.ndarray, walkers: np.ndarray
    ) -> tuple[VehicleState, dict[str, bool], bool]:
        """The state the car ends in (the last candidate before one that would deepen a contact,
        stopped), which categories blocked it, and whether it left the map. `candidates`: (n, 5)
        rows of (x, y, yaw, speed, steer) after each substep (`Vehicle.substep_rows`)."""
        poses = np.empty((len(candidates) + 1, 3))
        poses[0] = current.x, current.y, current.yaw
        poses[1:] = candidates[:, :3]
        town, off_map = self.town, False
        blocked = dict.fromkeys(CATEGORIES, False)
        # Where every pose is clear of obstacles and of the map's edge (nearly always), one call.
        clear, k, blocked["static"], blocked["vehicle"], blocked["pedestrian"] = kernels.body_push(
            poses, np.cos(poses[:, 2]), np.sin(poses[:, 2]), self.discs, cars.reshape(-1, 2), 2 * self.radius,
            walkers.reshape(-1, 2), self.radius + PEDESTRIAN_RADIUS, self.reach, town.origin, 1.0 / CELL,
            town.clear_of_obstacles(self.reach), CELL,
        )  # fmt: skip
        if not clear:
            pen = self.penetration(poses, cars, walkers)
            k, blocked["static"], blocked["vehicle"], blocked["pedestrian"] = kernels.first_push(
                pen.static, pen.vehicle, pen.pedestrian, CELL
            )  # the candidate that pushes in, and into what
            off_map = bool(pen.off_map[k if k >= 0 else -1])
        if k < 0:
            end = VehicleState(*candidates[-1].tolist())
        else:
            x, y, yaw = candidates[k - 1, :3].tolist() if k > 0 else (current.x, current.y, current.yaw)
            # Stopped where it was; the wheels still turn as steered (they do at a standstill).
            end = VehicleState(x, y, yaw, 0.0, float(candidates[-1, 4]))
        if any(blocked.values()) or any(self.contacts.touching.values()):
            self._update_contacts(end, blocked, cars, walkers)
        return end, blocked, off_map

    def _update_contacts(
        self, state: VehicleState, blocked: dict[str, bool], cars: np.ndarray, walkers: np.ndarray
    ) -> None:
        """A contact lasts from the blocked move until the car has moved CONTACT_RELEASE_M away from
        where it began or (cars, walkers) the other is no longer within that distance."""
        position = np.array([state.x, state.y])
        near = {"vehicle": cars.reshape(-1, 2), "pedestrian": walkers.reshape(-1, 2)}
        reach = {"vehicle": 2 * self.radius, "pedestrian": self.radius + PEDESTRIAN_RADIUS}
        contacts = self.contacts
        for name in CATEGORIES:
            if blocked[name]:
                if not contacts.touching[name]:
                    contacts.began_at[name] = position
                contacts.touching[name] = True
                continue
            if not contacts.touching[name]:
                continue
            moved = float(np.linalg.norm(position - contacts.began_at[name])) > CONTACT_RELEASE_M
            clear = False
            if name in near:
                discs = self.disc_centres(np.array([[state.x, state.y, state.yaw]]))[0]
                others = near[name]
                clear = not len(others) or bool(
                    np.linalg.norm(discs[:, None] - others[None], axis=-1).min()
                    > reach[name] + CONTACT_RELEASE_M
                )
            if moved or clear:
                contacts.touching[name] = False
                contacts.began_at[name] = None
