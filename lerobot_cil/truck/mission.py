"""Route commands from the autopilot's mission: the high-level command (`follow`, `left`,
`straight`, `right`) given, without a person, from a mission of waypoints drawn in a ground
station (Mission Planner, QGroundControl) and the truck's GPS position and heading.

Two parts, both free of the robot:
- `MissionTransfer` speaks ArduPilot's mission protocol over any MAVLink transport (a `send`
  that runs `fn(mav)` and a queue of received MISSION_* messages): `download()` reads the
  mission and never changes it (MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT ->
  MISSION_ITEM_INT per item, each re-asked on a timeout, then MISSION_ACK); `upload()` is the
  ground station's side, for tests and for missions exported from `cil_town`.
- `RouteFollower` turns a fix (position, heading, GPS quality) into a `RouteCommand`, like the
  simulator's planner at junctions (sim/planner.py): `follow` along a leg, and from
  `command_distance_m` before a waypoint where the route turns `left`/`right` (|turn| at least
  `turn_min_deg`) or `straight` (|turn| at most `straight_max_deg`), held until the truck is
  `command_after_m` past it; a spline waypoint (ArduPilot's "curve through here") is a point of
  a bend and asks no decision; a waypoint is reached within `reach_radius_m` or once
  passed; the last one is the goal. When the route is unsure (no fix, a poor fix, far off the
  route, heading away from it) the answer says why and carries no command: the caller falls back.

Positions are metres north/east of the mission's first waypoint on a flat-earth projection
(good to well under 0.1 % over the few kilometres a truck drives).
"""

import hashlib
import logging
import math
import os
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_cil.contract import FOLLOW, LEFT, RIGHT, STRAIGHT

logger = logging.getLogger(__name__)

# MAVLink enums (common.xml), spelled out so this module loads without pymavlink.
MAV_MISSION_TYPE_MISSION = 0
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_DENIED = 14  # ArduPilot's answer while a ground station uploads a mission
MAV_FRAME_GLOBAL_RELATIVE_ALT = (
    3  # what Mission Planner and QGroundControl write (6, its _INT twin, is deprecated)
)
GLOBAL_FRAMES = {0, 3, 5, 6, 10, 11}  # x/y are latitude/longitude (degE7 in the *_INT frames)
MAV_CMD_NAV_WAYPOINT = 16
# "Curve through here" in ArduPilot: on a route, a shape point of a bend that asks no decision.
MAV_CMD_NAV_SPLINE_WAYPOINT = 82
# Mission items with a place the vehicle drives to (Rover: waypoints, loiters, splines).
NAV_POSITION_COMMANDS = {16, 17, 18, 19, 31, 82}
MISSION_MESSAGES = (
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ACK",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
)
EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius (ArduPilot's location code uses it too)

# Why the route gives no command (RouteCommand.unsure), as logged and reported.
NO_FIX = "no GPS fix"
POOR_FIX = "GPS fix worse than the stated accuracy"
NO_POSITION = "no position from the autopilot"
OFF_ROUTE = "off the route"
WRONG_WAY = "heading away from the route"
MISSION_CHANGED = "mission changed while driving"


class MissionError(RuntimeError):
    """The mission could not be read, or cannot be driven as a route."""


class MissionBusy(MissionError):
    """The autopilot refuses to be read: a ground station is uploading a mission."""


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT as ArduPilot stores it; lat/lon in degrees for global frames."""

    seq: int
    command: int
    frame: int
    lat: float
    lon: float
    alt: float
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def is_waypoint(self) -> bool:
        """A place to drive to: a navigation command in a global frame, not at (0, 0)."""
        return (
            self.command in NAV_POSITION_COMMANDS
            and self.frame in GLOBAL_FRAMES
            and not (self.lat == 0.0 and self.lon == 0.0)
        )


@dataclass(frozen=True)
class Mission:
    items: tuple[MissionItem, ...]

    def waypoints(self) -> list[tuple[float, float]]:
        """(lat, lon) of the places driven to, in order. Item 0 is ArduPilot's home, not part of
        the route: like Rover's AUTO mode, the route starts where the truck is."""
        return [(i.lat, i.lon) for i in self.items[1:] if i.is_waypoint]

    def shape_points(self) -> list[bool]:
        """For each of `waypoints()`: a spline waypoint, a point of a bend, never a decision."""
        return [i.command == MAV_CMD_NAV_SPLINE_WAYPOINT for i in self.items[1:] if i.is_waypoint]

    @property
    def fingerprint(self) -> str:
        """Identifies the mission's content; item 0 (home) is left out, ArduPilot moves it on arming."""
        text = ";".join(f"{i.command},{i.frame},{i.lat:.7f},{i.lon:.7f},{i.alt:.2f}" for i in self.items[1:])
        return hashlib.sha1(text.encode()).hexdigest()[:12]


def mission_from_waypoints(
    waypoints: list[tuple[float, float]],
    home: tuple[float, float] | None = None,
    shape: set[int] | frozenset[int] = frozenset(),
) -> Mission:
    """A mission of waypoints (seq 0 is home, as ArduPilot numbers them); those whose index in
    `waypoints` is in `shape` are spline waypoints."""
    home = home or waypoints[0]
    items = [MissionItem(0, MAV_CMD_NAV_WAYPOINT, 0, home[0], home[1], 0.0)]
    items += [
        MissionItem(
            k,
            MAV_CMD_NAV_SPLINE_WAYPOINT if k - 1 in shape else MAV_CMD_NAV_WAYPOINT,
            MAV_FRAME_GLOBAL_RELATIVE_ALT,
            lat,
            lon,
            0.0,
        )
        for k, (lat, lon) in enumerate(waypoints, start=1)
    ]
    return Mission(tuple(items))


# ---------------------------------------------------------------- files
WPL_HEADER = "QGC WPL 110"  # the waypoint file Mission Planner saves and QGroundControl imports


def write_waypoints_file(path: str | os.PathLike, mission: Mission) -> None:
    """`mission` as a QGC WPL 110 file: one tab-separated line per item (seq, current, frame,
    command, param1..4, lat, lon, alt, autocontinue), item 0 home."""
    lines = [WPL_HEADER]
    for i in mission.items:
        fields = [
            i.seq,
            int(i.seq == 0),
            i.frame,
            i.command,
            *i.params,
            f"{i.lat:.8f}",
            f"{i.lon:.8f}",
            i.alt,
            1,
        ]
        lines.append("\t".join(str(f) for f in fields))
    Path(path).write_text("\n".join(lines) + "\n")


def read_waypoints_file(path: str | os.PathLike) -> Mission:
    """A QGC WPL 110 file (Mission Planner's "Save WP File"); a clear error for anything else."""
    text = Path(path).read_text().splitlines()
    if not text or not text[0].strip().startswith("QGC WPL 110"):
        raise MissionError(
            f"{path}: not a QGC WPL 110 waypoint file (first line {text[0] if text else ''!r})"
        )
    items = []
    for n, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        f = line.split()
        if len(f) != 12:
            raise MissionError(f"{path}:{n}: expected 12 fields, got {len(f)}: {line!r}")
        seq, _, frame, command = (int(float(x)) for x in f[:4])
        p1, p2, p3, p4, lat, lon, alt = (float(x) for x in f[4:11])
        items.append(MissionItem(seq, command, frame, lat, lon, alt, (p1, p2, p3, p4)))
    if [i.seq for i in items] != list(range(len(items))):
        raise MissionError(f"{path}: items are not numbered 0, 1, 2, ...")
    return Mission(tuple(items))


# ---------------------------------------------------------------- the protocol
Send = Callable[[Callable[[Any], None]], Any]


class MissionTransfer:
    """The mission protocol as a ground station speaks it, over `send(fn)` (fn gets the pymavlink
    `mav` to send with, on whatever thread owns the connection) and `inbox`, a queue of the
    MISSION_* messages from the autopilot addressed to us (Telemetry.subscribe)."""

    def __init__(
        self,
        send: Send,
        inbox: "queue.Queue[Any]",
        target_system: int = 1,
        target_component: int = 1,
        timeout_s: float = 1.0,
        retries: int = 5,
    ):
        self.send = send
        self.inbox = inbox
        self.target_system = target_system
        self.target_component = target_component
        self.timeout_s = timeout_s
        self.retries = retries

    def _drain(self) -> None:
        """Messages of an earlier, abandoned transfer must not answer this one."""
        while True:
            try:
                self.inbox.get_nowait()
            except queue.Empty:
                return

    def _ask(self, what: str, ask: Callable[[Any], None], answer: Callable[[Any], Any]) -> Any:
        """Send `ask` and wait for a message `answer(msg)` accepts (returns not None); re-asked
        after each timeout, `retries` times. A MISSION_ACK with an error ends the transfer."""
        for _ in range(self.retries + 1):
            self.send(ask)
            deadline = time.monotonic() + self.timeout_s
            while (left := deadline - time.monotonic()) > 0:
                try:
                    msg = self.inbox.get(timeout=left)
                except queue.Empty:
                    break
                got = answer(msg)
                if got is not None:
                    return got
                if msg.get_type() == "MISSION_ACK" and msg.type != MAV_MISSION_ACCEPTED:
                    error = MissionBusy if msg.type == MAV_MISSION_DENIED else MissionError
                    raise error(
                        f"the autopilot refused {what} (MISSION_ACK {msg.type}"
                        + (
                            ": a ground station is uploading a mission"
                            if msg.type == MAV_MISSION_DENIED
                            else ""
                        )
                        + ")"
                    )
        raise MissionError(
            f"no answer from the autopilot to {what} in {self.retries + 1} tries of {self.timeout_s:g} s"
        )

    def download(self) -> Mission:
        ts, tc, kind = self.target_system, self.target_component, MAV_MISSION_TYPE_MISSION
        self._drain()
        count = self._ask(
            "MISSION_REQUEST_LIST",
            lambda mav: mav.mission_request_list_send(ts, tc, kind),
            lambda m: int(m.count) if m.get_type() == "MISSION_COUNT" and m.mission_type == kind else None,
        )
        items = []
        for seq in range(count):
            msg = self._ask(
                f"MISSION_REQUEST_INT {seq} of {count}",
                lambda mav, s=seq: mav.mission_request_int_send(ts, tc, s, kind),
                lambda m, s=seq: (
                    m
                    if m.get_type() == "MISSION_ITEM_INT" and m.seq == s and m.mission_type == kind
                    else None
                ),
            )
            scale = 1e-7 if msg.frame in GLOBAL_FRAMES else 1.0
            items.append(
                MissionItem(
                    seq,
                    int(msg.command),
                    int(msg.frame),
                    msg.x * scale,
                    msg.y * scale,
                    float(msg.z),
                    (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)),
                )
            )
        if count:  # the transfer's end; with no items there is nothing to acknowledge
            self.send(lambda mav: mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, kind))
        return Mission(tuple(items))

    def upload(self, mission: Mission, timeout_s: float = 10.0) -> None:
        """Write `mission` (a ground station's upload): MISSION_COUNT, then each item the
        autopilot requests, until its MISSION_ACK."""
        ts, tc, kind = self.target_system, self.target_component, MAV_MISSION_TYPE_MISSION
        self._drain()
        items = mission.items
        self.send(lambda mav: mav.mission_count_send(ts, tc, len(items), kind))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = self.inbox.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            kind_of = msg.get_type()
            if kind_of in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.seq < len(items):
                item = items[msg.seq]
                scale = 1e7 if item.frame in GLOBAL_FRAMES else 1.0
                self.send(
                    lambda mav, i=item, k=scale: mav.mission_item_int_send(
                        ts,
                        tc,
                        i.seq,
                        i.frame,
                        i.command,
                        0,
                        1,
                        *i.params,
                        round(i.lat * k),
                        round(i.lon * k),
                        i.alt,
                        kind,
                    )
                )
            elif kind_of == "MISSION_ACK":
                if msg.type != MAV_MISSION_ACCEPTED:
                    raise MissionError(f"the autopilot refused the mission upload (MISSION_ACK {msg.type})")
                return
        raise MissionError(f"mission upload not acknowledged within {timeout_s:g} s")


def link_transfer(link: Any, **kwargs: Any) -> MissionTransfer:
    """A transfer over a `MavlinkLink` (its I/O thread sends; its telemetry feeds the inbox).
    Call `close_transfer` when done, or the link keeps queueing mission messages for it."""
    inbox = link.telemetry.subscribe(MISSION_MESSAGES)
    return MissionTransfer(link.call, inbox, link.target_system, link.target_component, **kwargs)


def close_transfer(link: Any, transfer: MissionTransfer) -> None:
    link.telemetry.unsubscribe(transfer.inbox)


# ---------------------------------------------------------------- geometry
@dataclass(frozen=True)
class LocalFrame:
    """Metres north/east of an origin, on the plane tangent to the earth there."""

    lat0: float
    lon0: float

    def to_ne(self, lat: float, lon: float) -> tuple[float, float]:
        north = math.radians(lat - self.lat0) * EARTH_RADIUS_M
        east = math.radians(lon - self.lon0) * EARTH_RADIUS_M * math.cos(math.radians(self.lat0))
        return north, east

    def to_latlon(self, north: float, east: float) -> tuple[float, float]:
        lat = self.lat0 + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0))))
        return lat, lon


def bearing_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Compass bearing from a to b (north/east metres): 0 north, 90 east."""
    return math.degrees(math.atan2(b[1] - a[1], b[0] - a[0])) % 360.0


def angle_diff(a: float, b: float) -> float:
    """b - a in degrees, in [-180, 180): positive is clockwise (a right turn)."""
    return (b - a + 180.0) % 360.0 - 180.0


def turn_command(turn_deg: float, straight_max_deg: float, turn_min_deg: float) -> int:
    """The command for a waypoint where the route turns by `turn_deg` (positive: right).
    Between the two thresholds the road bends without a decision: `follow`."""
    if abs(turn_deg) >= turn_min_deg:
        return RIGHT if turn_deg > 0 else LEFT
    if abs(turn_deg) <= straight_max_deg:
        return STRAIGHT
    return FOLLOW


@dataclass
class RouteSettings:
    """The route's thresholds (`--robot.route.*`)."""

    command_distance_m: float = 10.0  # the command starts this far before a waypoint...
    command_after_m: float = 4.0  # ...and lasts until this far along the next leg
    reach_radius_m: float = 2.0  # a waypoint this close is reached (as Rover's WP_RADIUS in AUTO)
    turn_min_deg: float = 45.0  # |turn| at a waypoint at least this: left / right
    straight_max_deg: float = 20.0  # |turn| at most this: straight (0: never say straight)
    off_route_m: float = 8.0  # farther than this from the current leg: unsure
    max_heading_error_deg: float = 100.0  # heading this far from the leg's, away from waypoints: unsure
    max_gps_accuracy_m: float = 3.0  # GPS_RAW_INT.h_acc worse than this: unsure...
    max_hdop: float = 2.5  # ...or, when the GPS reports no h_acc, its HDOP above this
    min_fix_type: int = 3  # GPS_FIX_TYPE_3D_FIX

    def validate(self) -> None:
        positive = ("command_distance_m", "reach_radius_m", "off_route_m", "max_gps_accuracy_m", "max_hdop")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"route.{name} must be > 0, got {getattr(self, name)}")
        if self.command_after_m < 0:
            raise ValueError(f"route.command_after_m must be >= 0, got {self.command_after_m}")
        if not 0 <= self.min_fix_type <= 8:  # GPS_FIX_TYPE: 0 (no GPS) .. 8 (PPP)
            raise ValueError(f"route.min_fix_type must be a GPS fix type, 0..8, got {self.min_fix_type}")
        if not 0 <= self.straight_max_deg < self.turn_min_deg <= 180:
            raise ValueError(
                f"route thresholds need 0 <= straight_max_deg < turn_min_deg <= 180, got "
                f"{self.straight_max_deg} and {self.turn_min_deg}"
            )
        if not 0 < self.max_heading_error_deg <= 180:
            raise ValueError(
                f"route.max_heading_error_deg must be in (0, 180], got {self.max_heading_error_deg}"
            )


@dataclass(frozen=True)
class Fix:
    """What the autopilot says about where the truck is. None: not reported (recently)."""

    lat: float | None
    lon: float | None
    heading_deg: float | None
    fix_type: int | None  # GPS_RAW_INT.fix_type
    h_acc_m: float | None = None  # GPS_RAW_INT.h_acc (None: not reported)
    hdop: float | None = None  # GPS_RAW_INT.eph / 100 (None: unknown)


@dataclass(frozen=True)
class RouteCommand:
    command: int | None  # None: unsure, the caller falls back (`unsure` says why)
    unsure: str | None = None
    target: int = 0  # the waypoint driven to (1-based, as the ground station numbers them)
    goal: bool = False  # the last waypoint was reached
    north: float | None = None  # metres from the first waypoint (for the record and the map)
    east: float | None = None


@dataclass
class RouteFollower:
    """Where the truck is along a mission's route, and the command that goes with it."""

    waypoints: list[tuple[float, float]]  # (lat, lon)
    settings: RouteSettings = field(default_factory=RouteSettings)
    shape: list[bool] | None = None  # per waypoint: a shape point (spline waypoint), no decision

    def __post_init__(self) -> None:
        if len(self.waypoints) < 1:
            raise MissionError("the mission has no waypoint to drive to")
        if self.shape is not None and len(self.shape) != len(self.waypoints):
            raise ValueError(f"shape has {len(self.shape)} flags for {len(self.waypoints)} waypoints")
        self.frame = LocalFrame(*self.waypoints[0])
        self.points = [self.frame.to_ne(*p) for p in self.waypoints]
        self.start: tuple[float, float] | None = None  # where the route began: the first leg's start
        self.target = 0  # index into points of the waypoint driven to
        self.goal = False
        self._held: tuple[int, tuple[float, float]] | None = None  # (command, waypoint) after a turn

    def leg(self, k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """The leg that ends at waypoint k (the first starts where the route began)."""
        if k > 0:
            return self.points[k - 1], self.points[k]
        assert self.start is not None, "the route has not started: no fix yet"
        return self.start, self.points[0]

    def turn_at(self, k: int) -> float | None:
        """Degrees the route turns at waypoint k (positive: right); None at the goal, and where
        the leg into it is too short to have a direction (a start on waypoint 1)."""
        if k + 1 >= len(self.points):
            return None
        a, b = self.leg(k)
        if math.dist(a, b) < self.settings.reach_radius_m:
            return None
        return angle_diff(bearing_deg(a, b), bearing_deg(b, self.points[k + 1]))

    def command_at(self, k: int) -> int:
        if self.shape is not None and self.shape[k]:
            return FOLLOW
        turn = self.turn_at(k)
        if turn is None:
            return FOLLOW
        s = self.settings
        return turn_command(turn, s.straight_max_deg, s.turn_min_deg)

    @staticmethod
    def _along(
        a: tuple[float, float], b: tuple[float, float], p: tuple[float, float]
    ) -> tuple[float, float, float]:
        """(metres along a->b, length of a->b, distance from the segment) of point p."""
        length = math.dist(a, b)
        if length < 1e-6:
            return 0.0, 0.0, math.dist(a, p)
        u = ((b[0] - a[0]) / length, (b[1] - a[1]) / length)
        along = (p[0] - a[0]) * u[0] + (p[1] - a[1]) * u[1]
        t = min(max(along, 0.0), length)
        return along, length, math.dist((a[0] + t * u[0], a[1] + t * u[1]), p)

    def quality(self, fix: Fix) -> str | None:
        """Why the fix cannot place the truck on the route, or None."""
        s = self.settings
        if fix.fix_type is None or fix.fix_type < s.min_fix_type:
            return f"{NO_FIX} (fix type {fix.fix_type}, need {s.min_fix_type})"
        if fix.h_acc_m is not None and fix.h_acc_m > s.max_gps_accuracy_m:
            return f"{POOR_FIX} ({fix.h_acc_m:.1f} m > {s.max_gps_accuracy_m:g} m)"
        if fix.h_acc_m is None and fix.hdop is not None and fix.hdop > s.max_hdop:
            return f"{POOR_FIX} (HDOP {fix.hdop:.1f} > {s.max_hdop:g})"
        if fix.lat is None or fix.lon is None:
            return NO_POSITION
        return None

    def update(self, fix: Fix) -> RouteCommand:
        bad = self.quality(fix)
        if bad is not None:
            return RouteCommand(None, bad, self.target + 1, self.goal)
        assert fix.lat is not None and fix.lon is not None
        p = self.frame.to_ne(fix.lat, fix.lon)
        place = {"north": p[0], "east": p[1]}
        if self.start is None:
            self._join(p, fix.heading_deg)
        if self.goal:
            return RouteCommand(FOLLOW, None, len(self.points), True, **place)
        s = self.settings
        self._advance(p)
        if self.goal:
            logger.info("mission goal (waypoint %d) reached", len(self.points))
            return RouteCommand(FOLLOW, None, len(self.points), True, **place)
        a, b = self.leg(self.target)
        _, _, off = self._along(a, b, p)
        if off > s.off_route_m and not self._relocate(p):
            return RouteCommand(
                None,
                f"{OFF_ROUTE} ({off:.1f} m from the leg to waypoint {self.target + 1})",
                self.target + 1,
                **place,
            )
        a, b = self.leg(self.target)
        if self._held is not None and math.dist(p, self._held[1]) < s.command_after_m:
            return RouteCommand(self._held[0], None, self.target + 1, **place)
        self._held = None
        ahead = self._decision_ahead(p)
        if ahead is not None:
            return RouteCommand(ahead, None, self.target + 1, **place)
        if (
            fix.heading_deg is not None
            and math.dist(a, b) > 1e-6
            and abs(angle_diff(bearing_deg(a, b), fix.heading_deg)) > s.max_heading_error_deg
            and math.dist(p, a) > s.reach_radius_m + s.command_after_m
        ):
            return RouteCommand(
                None,
                f"{WRONG_WAY} (heading {fix.heading_deg:.0f}°, the leg to waypoint {self.target + 1} "
                f"runs {bearing_deg(a, b):.0f}°)",
                self.target + 1,
                **place,
            )
        return RouteCommand(FOLLOW, None, self.target + 1, **place)

    def _decision_ahead(self, p: tuple[float, float]) -> int | None:
        """The first left / straight / right at a waypoint within command_distance_m along the
        route (past shape points and bends that ask none), or None."""
        k, distance = self.target, math.dist(p, self.points[self.target])
        while k + 1 < len(self.points) and distance <= self.settings.command_distance_m:
            command = self.command_at(k)
            if command != FOLLOW:
                return command
            distance += math.dist(self.points[k], self.points[k + 1])
            k += 1
        return None

    def _join(self, p: tuple[float, float], heading: float | None) -> None:
        """Where the route begins: on the first leg between waypoints that the truck stands on,
        facing along it (a truck put down past waypoint 1); else, like Rover's AUTO, a first leg
        from where the truck is to waypoint 1."""
        self.start = p
        for k in range(1, len(self.points)):
            a, b = self.leg(k)
            _, _, off = self._along(a, b, p)
            facing = heading is None or abs(angle_diff(bearing_deg(a, b), heading)) <= 45.0
            if off <= self.settings.reach_radius_m and facing and math.dist(a, b) > 1e-6:
                self.target = k
                logger.info("route of %d waypoints joined on the leg to waypoint %d", len(self.points), k + 1)
                return
        logger.info(
            "route of %d waypoints starts %.1f m from waypoint 1",
            len(self.points),
            math.dist(p, self.points[0]),
        )

    def _advance(self, p: tuple[float, float]) -> None:
        """Reached waypoints advance the target: within reach_radius_m, passed (beyond the end
        of the leg, as Rover's navigation counts an overshoot), or cut: near it and within
        reach_radius_m of the next leg (a turn driven inside the corner)."""
        s = self.settings
        while not self.goal:
            a, b = self.leg(self.target)
            along, length, off = self._along(a, b, p)
            near = math.dist(p, b)
            passed = along >= length and off <= s.off_route_m
            cut = (
                self.target + 1 < len(self.points)
                and near <= s.off_route_m
                and self._along(b, self.points[self.target + 1], p)[2] <= s.reach_radius_m
            )
            if near > s.reach_radius_m and not passed and not cut:
                return
            command = self.command_at(self.target)
            logger.info("waypoint %d reached", self.target + 1)
            if self.target + 1 >= len(self.points):
                self.goal = True
                return
            self._held = (command, b) if command != FOLLOW else None
            self.target += 1

    def _relocate(self, p: tuple[float, float]) -> bool:
        """Off the current leg: on a later one (the driver drove past waypoints), go on from there."""
        for k in range(self.target + 1, len(self.points)):
            _, _, off = self._along(*self.leg(k), p)
            if off <= self.settings.off_route_m:
                logger.warning(
                    "on the leg to waypoint %d: waypoints %d..%d skipped", k + 1, self.target + 1, k
                )
                self.target, self._held = k, None
                return True
        return False
