"""Procedural towns: a road graph with 4-way and T intersections, bends and corners, two-way roads,
sidewalks, buildings and trees, plus a raster of the ground used for infraction checks.

Coordinates are metres, x east, y north, yaw counter-clockwise from +x. Traffic drives on the right.
Everything is pure numpy and a function of the town's spec (its seed included).
"""

from dataclasses import dataclass, field, replace

import numpy as np

from lerobot_cil.contract import FOLLOW, LEFT, RIGHT, STRAIGHT
from lerobot_cil.sim import kernels

LANE_WIDTH = 3.5
ROAD_HALF_WIDTH = LANE_WIDTH  # two lanes
SIDEWALK_WIDTH = 2.5
STOP_DISTANCE = 8.0  # lanes end this far from a node's centre; connectors cross the junction
CURB_RADIUS = 3.5  # rounded kerbs at junction corners (inner edge of a right turn: 4.5 m from the lane)
CELL = 0.5  # raster resolution, metres
STEP = 0.5  # spacing of the points of every polyline
HEDGE_WIDTH = 1.0  # metres: the hedge (or wall) along the outer edge of every sidewalk ...
HEDGE_HEIGHT = 1.2  # ... closes the blocks, as CARLA's fences, hedges and buildings do

# Ground classes in the raster.
OFFROAD, SIDEWALK, ROAD, JUNCTION, OBSTACLE = range(5)


@dataclass(frozen=True)
class TownStyle:
    """What a town looks like; the renderer reads it, the physics does not."""

    grass: tuple[float, float, float]
    asphalt: tuple[float, float, float]
    sidewalk: tuple[float, float, float]
    marking: tuple[float, float, float]  # centre line
    building_colors: tuple[tuple[float, float, float], ...]
    building_height: tuple[float, float]
    building_texture: str  # "brick" or "glass": procedural texture pattern
    tree_kind: str  # "round" or "pine"
    pole_share: float  # share of roadside props that are lamp posts instead of trees
    hedge: tuple[float, float, float]  # the hedge or wall along the sidewalks


@dataclass(frozen=True)
class TownSpec:
    name: str
    seed: int
    columns: int  # nodes along x
    rows: int  # nodes along y
    spacing: tuple[float, float]  # block size range, metres
    removal_share: float  # share of inner edges removed (makes T junctions, corners, parks)
    bend_share: float  # share of edges with a smooth bend
    bend_amplitude: tuple[float, float]
    style: TownStyle


TOWN1_STYLE = TownStyle(
    grass=(0.30, 0.50, 0.22),
    asphalt=(0.33, 0.33, 0.35),
    sidewalk=(0.62, 0.60, 0.56),
    marking=(0.92, 0.80, 0.25),
    building_colors=((0.62, 0.30, 0.22), (0.70, 0.45, 0.30), (0.55, 0.35, 0.28), (0.75, 0.65, 0.50)),
    building_height=(5.0, 11.0),
    building_texture="brick",
    tree_kind="round",
    pole_share=0.2,
    hedge=(0.16, 0.36, 0.14),
)
TOWN2_STYLE = TownStyle(
    grass=(0.55, 0.52, 0.38),
    asphalt=(0.22, 0.22, 0.25),
    sidewalk=(0.78, 0.78, 0.80),
    marking=(0.95, 0.95, 0.95),
    building_colors=((0.80, 0.82, 0.86), (0.45, 0.55, 0.70), (0.35, 0.40, 0.45), (0.90, 0.88, 0.80)),
    building_height=(12.0, 30.0),
    building_texture="glass",
    tree_kind="pine",
    pole_share=0.6,
    hedge=(0.58, 0.58, 0.56),
)

TOWNS: dict[str, TownSpec] = {
    "town1": TownSpec("town1", 1, 5, 4, (46.0, 60.0), 0.12, 0.25, (3.0, 6.0), TOWN1_STYLE),
    "town2": TownSpec("town2", 5, 4, 4, (42.0, 56.0), 0.15, 0.4, (3.0, 7.0), TOWN2_STYLE),
}


def town_spec(name: str, **overrides) -> TownSpec:
    """The spec of a named town, optionally changed (e.g. `columns=2` for a tiny test town)."""
    if name not in TOWNS:
        raise ValueError(f"unknown town {name!r}; known towns: {', '.join(sorted(TOWNS))}")
    return replace(TOWNS[name], **overrides)


@dataclass
class Path:
    """A polyline with its tangents and arc length: a lane, a connector or a whole route."""

    points: np.ndarray  # (N, 2)
    tangents: np.ndarray = field(init=False)
    s: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        d = np.diff(self.points, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.gradient(self.points, axis=0) if len(self.points) > 1 else np.array([[1.0, 0.0]])
        self.tangents = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and unit tangent at arc length `s` (clamped)."""
        x, y, tx, ty = kernels.path_at(self.s, self.points, self.tangents, float(s))
        return np.array([x, y]), np.array([tx, ty])


def resample(points: np.ndarray, step: float = STEP) -> np.ndarray:
    """Points every `step` metres along a polyline (its ends kept)."""
    d = np.diff(points, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    ss = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(ss, s, points[:, 0]), np.interp(ss, s, points[:, 1])], axis=1)


def right_normal(tangents: np.ndarray) -> np.ndarray:
    return np.stack([tangents[:, 1], -tangents[:, 0]], axis=1)


def turn_of(d0: np.ndarray, d1: np.ndarray) -> int:
    """left / straight / right for a move from heading d0 to heading d1."""
    if float(np.dot(d0, d1)) > 0.9:
        return STRAIGHT
    return LEFT if float(d0[0] * d1[1] - d0[1] * d1[0]) > 0 else RIGHT


@dataclass
class Connector:
    path: Path
    turn: int  # LEFT / STRAIGHT / RIGHT, the geometry of the move
    node: int
    is_intersection: bool  # the node offers a choice: the planner issues `turn` as the command

    @property
    def command(self) -> int:
        return self.turn if self.is_intersection else FOLLOW


@dataclass
class Building:
    center: tuple[float, float]
    size: tuple[float, float]  # along x, along y
    height: float
    color: int  # index into the style's building colours


@dataclass
class Prop:
    position: tuple[float, float]
    kind: str  # "tree" or "pole"
    height: float


class Town:
    """The road graph, lanes, connectors, props and the ground raster of one generated town."""

    def __init__(self, spec: TownSpec):
        self.spec = spec
        self.name = spec.name
        self.style = spec.style
        rng = np.random.default_rng(spec.seed)
        self._make_graph(rng)
        self._make_lanes()
        self._make_raster()
        self._plant_hedges()
        self._place_props(rng)

    # --- graph ---------------------------------------------------------------------------------

    def _make_graph(self, rng: np.random.Generator) -> None:
        spec = self.spec
        if spec.columns < 2 or spec.rows < 2:
            raise ValueError(f"a town needs at least 2x2 nodes, got {spec.columns}x{spec.rows}")
        xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*spec.spacing, spec.columns - 1))])
        ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*spec.spacing, spec.rows - 1))])
        self.grid_x, self.grid_y = xs, ys
        self.nodes = np.array([(x, y) for y in ys for x in xs])
        index = {(i, j): j * spec.columns + i for j in range(spec.rows) for i in range(spec.columns)}
        edges = set()
        for (i, j), n in index.items():
            if i + 1 < spec.columns:
                edges.add((n, index[(i + 1, j)]))
            if j + 1 < spec.rows:
                edges.add((n, index[(i, j + 1)]))
        # Remove inner edges at random while every node keeps two roads (no dead ends, so no car
        # ever needs a U-turn) and the graph stays connected.
        candidates = sorted(edges)
        rng.shuffle(candidates)
        target = round(spec.removal_share * len(candidates))
        removed = 0
        for a, b in candidates:
            if removed >= target:
                break
            trial = edges - {(a, b)}
            if _degree(trial, a) >= 2 and _degree(trial, b) >= 2 and _connected(trial, len(self.nodes)):
                edges = trial
                removed += 1
        self.edges = sorted(edges)
        self.neighbours: dict[int, list[int]] = {n: [] for n in range(len(self.nodes))}
        for a, b in self.edges:
            self.neighbours[a].append(b)
            self.neighbours[b].append(a)
        # Centre lines, some with a smooth bend in their middle part (straight near the nodes).
        self.centerlines: dict[tuple[int, int], np.ndarray] = {}
        for a, b in self.edges:
            pa, pb = self.nodes[a], self.nodes[b]
            length = float(np.linalg.norm(pb - pa))
            t = np.linspace(0.0, 1.0, max(2, int(length / STEP) + 1))
            pts = pa[None] + (pb - pa)[None] * t[:, None]
            if rng.random() < spec.bend_share:
                u = np.clip((t - 0.2) / 0.6, 0.0, 1.0)
                amplitude = rng.uniform(*spec.bend_amplitude) * rng.choice([-1.0, 1.0])
                direction = (pb - pa) / length
                normal = np.array([-direction[1], direction[0]])
                pts = pts + normal[None] * (amplitude * np.sin(np.pi * u) ** 2)[:, None]
            self.centerlines[(a, b)] = resample(pts)

    @property
    def road_length(self) -> float:
        """Metres of road (centre lines), as CARLA states its towns' sizes."""
        return float(sum(Path(line).length for line in self.centerlines.values()))

    def degree(self, node: int) -> int:
        return len(self.neighbours[node])

    def is_intersection(self, node: int) -> bool:
        return self.degree(node) >= 3

    def centerline(self, a: int, b: int) -> np.ndarray:
        """The centre line of the road between a and b, oriented from a to b."""
        if (a, b) in self.centerlines:
            return self.centerlines[(a, b)]
        return self.centerlines[(b, a)][::-1]

    # --- lanes and connectors --------------------------------------------------------------------

    def _make_lanes(self) -> None:
        self.lanes: dict[tuple[int, int], Path] = {}
        for a, b in self.edges:
            for u, v in ((a, b), (b, a)):
                c = Path(self.centerline(u, v))
                keep = (c.s >= STOP_DISTANCE) & (c.s <= c.length - STOP_DISTANCE)
                pts = c.points[keep] + right_normal(c.tangents[keep]) * (LANE_WIDTH / 2)
                self.lanes[(u, v)] = Path(resample(pts))
        self.connectors: dict[tuple[int, int, int], Connector] = {}
        for v in range(len(self.nodes)):
            for u in self.neighbours[v]:
                for w in self.neighbours[v]:
                    if w == u:
                        continue
                    self.connectors[(u, v, w)] = self._connector(u, v, w)

    def _connector(self, u: int, v: int, w: int) -> Connector:
        lane_in, lane_out = self.lanes[(u, v)], self.lanes[(v, w)]
        p0, d0 = lane_in.points[-1], lane_in.tangents[-1]
        p1, d1 = lane_out.points[0], lane_out.tangents[0]
        turn = turn_of(d0, d1)
        if turn == STRAIGHT:
            pts = np.stack([p0, p1])
        else:  # a cubic Bezier close to a quarter circle between the two lane ends
            k = 0.39 * float(np.linalg.norm(p1 - p0))
            t = np.linspace(0.0, 1.0, 50)[:, None]
            c1, c2 = p0 + d0 * k, p1 - d1 * k
            pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * p1
        return Connector(Path(resample(pts)), turn, v, self.is_intersection(v))

    def next_nodes(self, u: int, v: int) -> list[int]:
        """Where a car on the lane u->v may go at v (no U-turns)."""
        return [w for w in self.neighbours[v] if w != u]

    # --- raster ------------------------------------------------------------------------------------

    def _make_raster(self) -> None:
        margin = 30.0
        self.origin = self.nodes.min(axis=0) - margin
        extent = self.nodes.max(axis=0) + margin - self.origin
        self.shape = (int(np.ceil(extent[1] / CELL)), int(np.ceil(extent[0] / CELL)))  # rows (y), cols (x)
        h, w = self.shape
        dist = np.full((h, w), np.inf)
        lane_dir = np.zeros((h, w, 2), dtype=np.float32)
        reach = ROAD_HALF_WIDTH + SIDEWALK_WIDTH
        for a, b in self.edges:
            c = Path(self.centerline(a, b))
            lo = np.floor((c.points.min(axis=0) - reach - self.origin) / CELL).astype(int)
            hi = np.ceil((c.points.max(axis=0) + reach - self.origin) / CELL).astype(int)
            lo, hi = np.maximum(lo, 0), np.minimum(hi, [w, h])
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]))
            cells = np.stack([gx.ravel(), gy.ravel()], axis=1)
            xy = self.origin + (cells + 0.5) * CELL
            d2 = ((xy[:, None, :] - c.points[None, :, :]) ** 2).sum(-1)
            nearest = d2.argmin(axis=1)
            # Distance to the line through the nearest point, not to the point itself: the
            # points are STEP apart and would otherwise notch the kerbs.
            t = c.tangents[nearest]
            rel = xy - c.points[nearest]
            along = np.abs(t[:, 0] * rel[:, 0] + t[:, 1] * rel[:, 1])
            across = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
            d = np.hypot(across, np.maximum(0.0, along - STEP / 2))
            better = d < dist[cells[:, 1], cells[:, 0]]
            cells, d, nearest, xy = cells[better], d[better], nearest[better], xy[better]
            dist[cells[:, 1], cells[:, 0]] = d
            t, lateral = t[better], across[better]  # lateral > 0: left of a->b
            lane_dir[cells[:, 1], cells[:, 0]] = np.where((lateral < 0)[:, None], t, -t)
        cls = np.full((h, w), OFFROAD, dtype=np.uint8)
        cls[dist <= reach] = SIDEWALK
        cls[dist <= ROAD_HALF_WIDTH] = ROAD
        # Junctions: rounded kerbs where two roads meet at a corner; no lane direction inside.
        for v, p in enumerate(self.nodes):
            lo = np.maximum(np.floor((p - STOP_DISTANCE - self.origin) / CELL).astype(int), 0)
            hi = np.minimum(np.ceil((p + STOP_DISTANCE - self.origin) / CELL).astype(int), [w, h])
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]))
            xy = self.origin + (np.stack([gx, gy], axis=-1) + 0.5) * CELL - p
            directions = {
                tuple(np.sign(np.round(self.centerline(v, n)[4] - p, 3))) for n in self.neighbours[v]
            }
            block = cls[lo[1] : hi[1], lo[0] : hi[0]]
            for sx in (-1.0, 1.0):
                for sy in (-1.0, 1.0):
                    if (sx, 0.0) not in directions or (0.0, sy) not in directions:
                        continue
                    lx, ly = xy[..., 0] * sx, xy[..., 1] * sy
                    quad = (lx >= ROAD_HALF_WIDTH) & (ly >= ROAD_HALF_WIDTH)
                    quad &= (lx <= STOP_DISTANCE) & (ly <= STOP_DISTANCE)
                    r = np.hypot(lx - STOP_DISTANCE, ly - STOP_DISTANCE)
                    block[quad & (r > CURB_RADIUS)] = ROAD
                    block[quad & (r <= CURB_RADIUS) & (r > CURB_RADIUS - SIDEWALK_WIDTH)] = SIDEWALK
                    block[quad & (r <= CURB_RADIUS - SIDEWALK_WIDTH)] = OFFROAD
            if self.degree(v) >= 3 or (len(directions) == 2 and not _opposite(directions)):
                inside = (np.abs(xy[..., 0]) <= STOP_DISTANCE) & (np.abs(xy[..., 1]) <= STOP_DISTANCE)
                block[inside & (block == ROAD)] = JUNCTION
        self.cls = cls
        self.lane_dir = lane_dir

    def _plant_hedges(self) -> None:
        """Every sidewalk is lined by a hedge (town1) or wall (town2) on its outer edge, so a car
        that leaves the road meets something solid within metres, as in CARLA's towns, instead of
        crossing a block on open grass. Physics and renderer share `hedges` (x0, y0, x1, y1)."""
        band = _dilate(self.cls == SIDEWALK, round(HEDGE_WIDTH / CELL)) & (self.cls == OFFROAD)
        # Planted in squares of HEDGE_WIDTH on grass only: few boxes for the renderer, and no
        # diagonal gap a car could slip through.
        k = round(HEDGE_WIDTH / CELL)
        h, w = (self.shape[0] // k) * k, (self.shape[1] // k) * k

        def squares(mask: np.ndarray) -> np.ndarray:
            return mask[:h, :w].reshape(h // k, k, w // k, k)

        hedge = squares(band).any(axis=(1, 3)) & squares(self.cls == OFFROAD).all(axis=(1, 3))
        self.cls[:h, :w][np.repeat(np.repeat(hedge, k, axis=0), k, axis=1)] = OBSTACLE
        self.hedges: list[tuple[float, float, float, float]] = [
            (
                float(self.origin[0] + c0 * k * CELL),
                float(self.origin[1] + r0 * k * CELL),
                float(self.origin[0] + c1 * k * CELL),
                float(self.origin[1] + r1 * k * CELL),
            )
            for r0, c0, r1, c1 in _rectangles(hedge)
        ]

    def cells_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = ((np.atleast_2d(points) - self.origin) * (1.0 / CELL)).astype(np.int64)  # >= 0 within the map
        rows = np.minimum(np.maximum(ij[:, 1], 0), self.shape[0] - 1)
        cols = np.minimum(np.maximum(ij[:, 0], 0), self.shape[1] - 1)
        return rows, cols

    def clear_of_obstacles(self, radius: float) -> np.ndarray:
        """Cells from which no point within `radius` metres lies on an obstacle or beyond the edge
        of the map: a body of that reach centred there touches neither. Computed once per radius."""
        cache = self.__dict__.setdefault("_clearance", {})
        if radius not in cache:
            blocked = np.pad(self.cls == OBSTACLE, 1, constant_values=True)  # the edge blocks too
            cells = int(np.ceil(radius / CELL + np.sqrt(2)))  # cell offsets of points within `radius`
            cache[radius] = ~_dilate(blocked, cells)[1:-1, 1:-1]
        return cache[radius]

    def classify(self, points: np.ndarray) -> np.ndarray:
        """The ground class (OFFROAD, SIDEWALK, ROAD, JUNCTION, OBSTACLE) under each point."""
        return self.cls[self.cells_of(points)]

    def traffic_direction(self, points: np.ndarray) -> np.ndarray:
        """The driving direction of the lane under each point (zero off the roads)."""
        return self.lane_dir[self.cells_of(points)]

    # --- props ---------------------------------------------------------------------------------------

    def _free(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        (r0, c0), (r1, c1) = self.cells_of(lo)[0:2], self.cells_of(hi)[0:2]
        rows, cols = (int(r0[0]), int(r1[0])), (int(c0[0]), int(c1[0]))
        block = self.cls[rows[0] : rows[1] + 1, cols[0] : cols[1] + 1]
        return block.size > 0 and bool((block == OFFROAD).all())

    def _mark(self, lo: np.ndarray, hi: np.ndarray) -> None:
        r0, c0 = (int(v[0]) for v in self.cells_of(lo))
        r1, c1 = (int(v[0]) for v in self.cells_of(hi))
        self.cls[r0 : r1 + 1, c0 : c1 + 1] = OBSTACLE

    def _place_props(self, rng: np.random.Generator) -> None:
        style = self.style
        self.buildings: list[Building] = []
        inset = ROAD_HALF_WIDTH + SIDEWALK_WIDTH + 1.5
        for i in range(len(self.grid_x) - 1):
            for j in range(len(self.grid_y) - 1):
                x0, x1 = self.grid_x[i] + inset, self.grid_x[i + 1] - inset
                y0, y1 = self.grid_y[j] + inset, self.grid_y[j + 1] - inset
                for side in range(4):  # a row of buildings along each side of the block
                    along = 0.0
                    span = (x1 - x0) if side < 2 else (y1 - y0)
                    while along < span - 6.0:
                        width = float(rng.uniform(7.0, 15.0))
                        depth = float(rng.uniform(7.0, 12.0))
                        width = min(width, span - along)
                        if side == 0:
                            lo, hi = np.array([x0 + along, y0]), np.array([x0 + along + width, y0 + depth])
                        elif side == 1:
                            lo, hi = np.array([x0 + along, y1 - depth]), np.array([x0 + along + width, y1])
                        elif side == 2:
                            lo, hi = np.array([x0, y0 + along]), np.array([x0 + depth, y0 + along + width])
                        else:
                            lo, hi = np.array([x1 - depth, y0 + along]), np.array([x1, y0 + along + width])
                        if width > 4.0 and self._free(lo, hi):
                            self._mark(lo, hi)
                            self.buildings.append(
                                Building(
                                    center=(float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2)),
                                    size=(float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                                    height=float(rng.uniform(*style.building_height)),
                                    color=int(rng.integers(len(style.building_colors))),
                                )
                            )
                        along += width + float(rng.uniform(1.0, 4.0))
        # Trees and lamp posts near the outer edge of the sidewalks, away from junctions.
        self.props: list[Prop] = []
        offset = ROAD_HALF_WIDTH + SIDEWALK_WIDTH - 0.6
        for a, b in self.edges:
            c = Path(self.centerline(a, b))
            normals = right_normal(c.tangents)
            for k in range(int(14 / STEP), len(c.points) - int(14 / STEP), int(11 / STEP)):
                for sign in (1.0, -1.0):
                    if rng.random() < 0.45:
                        continue
                    p = c.points[k] + sign * offset * normals[k]
                    if np.min(np.linalg.norm(self.nodes - p, axis=1)) < STOP_DISTANCE + 4.0:
                        continue
                    if self.classify(p[None])[0] != SIDEWALK:
                        continue
                    pole = rng.random() < style.pole_share
                    radius = 0.15 if pole else 0.3
                    self._mark(p - radius, p + radius)
                    self.props.append(
                        Prop(
                            (float(p[0]), float(p[1])),
                            "pole" if pole else "tree",
                            float(rng.uniform(4.0, 7.0)),
                        )
                    )


def _dilate(mask: np.ndarray, cells: int) -> np.ndarray:
    """`mask` grown by a disc of `cells` cells."""
    h, w = mask.shape
    out = mask.copy()
    for dy in range(-cells, cells + 1):
        for dx in range(-cells, cells + 1):
            if dx * dx + dy * dy <= cells * cells:
                out[max(dy, 0) : h + min(dy, 0), max(dx, 0) : w + min(dx, 0)] |= mask[
                    max(-dy, 0) : h + min(-dy, 0), max(-dx, 0) : w + min(-dx, 0)
                ]
    return out


def _rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """A cover of `mask` by disjoint axis-aligned rectangles (row0, col0, row1, col1), exclusive
    ends: runs along rows, grown downwards while the next row has exactly the same run."""
    mask = mask.copy()
    h, w = mask.shape
    out = []
    for r in range(h):
        row = mask[r]
        c = 0
        while c < w:
            if not row[c]:
                c += 1
                continue
            c1 = c
            while c1 < w and row[c1]:
                c1 += 1
            r1 = r + 1
            while (
                r1 < h
                and mask[r1, c:c1].all()
                and (c == 0 or not mask[r1, c - 1])
                and (c1 == w or not mask[r1, c1])
            ):
                r1 += 1
            mask[r:r1, c:c1] = False
            out.append((r, c, r1, c1))
            c = c1
    return out


def _degree(edges: set[tuple[int, int]], n: int) -> int:
    return sum(1 for a, b in edges if n in (a, b))


def _connected(edges: set[tuple[int, int]], count: int) -> bool:
    neighbours: dict[int, list[int]] = {n: [] for n in range(count)}
    for a, b in edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    seen, stack = {0}, [0]
    while stack:
        for m in neighbours[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == count


def _opposite(directions: set) -> bool:
    """Two road directions that continue straight through a node."""
    d = [np.array(x) for x in directions]
    return len(d) == 2 and bool(np.allclose(d[0], -d[1]))


_CACHE: dict[TownSpec, Town] = {}


def make_town(name: str | TownSpec, **overrides) -> Town:
    """A town by name (`town1`, `town2`) or spec; generated once per process and cached."""
    spec = name if isinstance(name, TownSpec) else town_spec(name, **overrides)
    if spec not in _CACHE:
        _CACHE[spec] = Town(spec)
    return _CACHE[spec]
