"""Panda3D rendering of a town with the software renderer (`p3tinydisplay`): no GPU, no display.

Three cameras on the ego car's roof (centre, left and right yawed +-30 degrees) render into one
offscreen buffer, stacked top to bottom so that each camera's frame is a contiguous block of the
image read back. The paper crops its camera frames (sky and bonnet off) before reducing them to
200x88; here each camera's lens is that crop of a wider frame (`FULL_FRAME`, rows `CROP_ROWS`),
an off-centre window of the same optics, so only the kept pixels are ever rendered. The tiny
renderer has no shaders and shows only power-of-two textures, so every texture here is generated
at 2^n sizes. It lights each vertex it draws, so the light on everything that does not turn (the
town, walkers) is baked into vertex colours once per weather; only cars are lit per frame.

Panda3D is imported on first use, so the rest of the simulator works without it.
"""

import itertools
import math
from collections.abc import Sequence

import numpy as np

from lerobot_cil.contract import CAMERA_NAMES
from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import (
    CELL,
    HEDGE_HEIGHT,
    JUNCTION,
    OBSTACLE,
    OFFROAD,
    ROAD,
    SIDEWALK,
    STOP_DISTANCE,
    Path,
    Town,
    right_normal,
)
from lerobot_cil.sim.weather import Weather

CAMERA_YAW = {"center": 0.0, "left": 30.0, "right": -30.0}  # degrees, positive: to the left
CAMERA_HEIGHT = 1.6  # metres above the road
CAMERA_FORWARD = 0.8  # metres ahead of the car's centre
CAMERA_HFOV = 90.0
CAMERA_PITCH = 4.0  # degrees down
# Metres: static geometry is grouped in tiles of this size for view culling. Each tile is one Geom,
# and each Geom drawn has a fixed cost in cull and draw: 60 m tiles were faster than 30 m or 90 m.
TILE = 60.0
FAR = 250.0  # metres: the far clipping plane
# Metres from the centre of a props tile beyond which its trees and lamp posts are not drawn: they
# are 3 pixels wide there, mostly hidden by buildings, and are two thirds of the town's vertices.
PROPS_CUT_OFF = 120.0
HEDGES_CUT_OFF = 60.0  # metres: beyond, a 1.2 m hedge is a line of two pixels under the haze
HAZE_RANGE = 80.0  # metres: the distance assumed for the haze wherever the ground is not seen
FULL_FRAME = (132, 200)  # (height, width) of the uncropped camera frame
CROP_ROWS = (26, 114)  # the rows kept: 88 of them (sky above, bonnet below removed)

_engine = None
_pipe = None


def _panda():
    """Loads Panda3D with the software renderer, once per process."""
    global _engine, _pipe
    if _engine is None:
        from panda3d.core import GraphicsEngine, GraphicsPipeSelection, loadPrcFileData

        loadPrcFileData(
            "",
            "load-display p3tinydisplay\nwindow-type offscreen\naudio-library-name null\n"
            "sync-video 0\nnotify-level-x11display fatal\nnotify-level-display error\n"
            "textures-power-2 down\n",
        )
        _pipe = GraphicsPipeSelection.get_global_ptr().make_module_pipe("p3tinydisplay")
        if _pipe is None:
            raise RuntimeError("Panda3D's software renderer p3tinydisplay is not available")
        _engine = GraphicsEngine.get_global_ptr()
    return _engine, _pipe


def _pow2(n: int) -> int:
    return 1 << int(np.ceil(np.log2(max(n, 1))))


def _texture(image: np.ndarray, name: str):
    """A Panda3D texture from an RGB uint8 image whose sides are powers of two.

    It repeats, even the ground raster, whose quad spans exactly the texture: the software
    renderer's clamped lookup made render() cost 8 % more, for no visible difference."""
    from panda3d.core import SamplerState, Texture

    h, w = image.shape[:2]
    if h != _pow2(h) or w != _pow2(w):
        raise ValueError(f"texture {name} is {w}x{h}; the software renderer needs powers of two")
    tex = Texture(name)
    tex.setup_2d_texture(w, h, Texture.T_unsigned_byte, Texture.F_rgb)
    tex.set_ram_image_as(np.ascontiguousarray(image[::-1]).tobytes(), "RGB")
    tex.set_wrap_u(SamplerState.WM_repeat)
    tex.set_wrap_v(SamplerState.WM_repeat)
    tex.set_minfilter(SamplerState.FT_linear_mipmap_linear)
    tex.set_magfilter(SamplerState.FT_linear)
    return tex


class _Mesh:
    """Collects flat faces (corners, normal, colour, texture coordinates) for one Geom."""

    def __init__(self) -> None:
        self.points: list[tuple[float, ...]] = []
        self.normals: list[tuple[float, ...]] = []
        self.colors: list[tuple[float, ...]] = []
        self.uvs: list[tuple[float, ...]] = []
        self.triangles: list[tuple[int, int, int]] = []

    def quad(self, corners, normal, color, uv=((0, 0), (1, 0), (1, 1), (0, 1))) -> None:
        base = len(self.points)
        self._corners(corners, normal, color, uv)
        self.triangles += [(base, base + 1, base + 2), (base, base + 2, base + 3)]

    def triangle(self, corners, normal, color) -> None:
        base = len(self.points)
        self._corners(corners, normal, color, ((0.0, 0.0),) * 3)
        self.triangles.append((base, base + 1, base + 2))

    def _corners(self, corners, normal, color, uv) -> None:
        for p, q in zip(corners, uv, strict=True):
            self.points.append(tuple(p))
            self.normals.append(tuple(normal))
            self.colors.append(tuple(color))
            self.uvs.append(tuple(q))

    def box(self, lo, hi, color, roof=None, uv_scale=(1.0, 1.0)) -> None:
        """Four walls and, where the cameras can see it, a roof (no floor: it stands on the ground)."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        su, sv = uv_scale
        faces = [  # (corners counter-clockwise seen from outside, normal, texture extent)
            ([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0, -1, 0), x1 - x0),
            ([(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)], (0, 1, 0), x1 - x0),
            ([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0), y1 - y0),
            ([(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)], (-1, 0, 0), y1 - y0),
        ]
        for corners, normal, width in faces:
            u, v = width / su, (z1 - z0) / sv
            self.quad(corners, normal, color, ((0, 0), (u, 0), (u, v), (0, v)))
        if z1 < CAMERA_HEIGHT:  # a roof above the cameras faces away from them: culled, never drawn
            self.quad([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1), roof or color)

    def arrays(self) -> dict[str, np.ndarray]:
        """The vertex columns as float32 arrays, the triangles as vertex indices."""
        colors = np.array(self.colors, dtype=np.float32).reshape(-1, 3)
        return {
            "vertex": np.array(self.points, dtype=np.float32).reshape(-1, 3),
            "normal": np.array(self.normals, dtype=np.float32).reshape(-1, 3),
            # The colours Panda3D's default 8-bit colour column held (it truncates), as before.
            "color": np.floor(colors * np.float32(255.0)) / np.float32(255.0),
            "texcoord": np.array(self.uvs, dtype=np.float32).reshape(-1, 2),
            "triangles": np.array(self.triangles, dtype=np.uint32).reshape(-1, 3),
        }


def _geom_node(name: str, arrays: dict[str, np.ndarray], columns: tuple[str, ...]):
    """A GeomNode of indexed triangles; `columns` go in one vertex array, the RGBA colours in a second
    one, so that `_BakedMesh` can rewrite them alone. Returns the node and its vertex data."""
    from panda3d.core import (
        Geom,
        GeomNode,
        GeomTriangles,
        GeomVertexArrayFormat,
        GeomVertexData,
        GeomVertexFormat,
        InternalName,
    )

    rows = len(arrays["vertex"])
    # Points as (x, y, z, 1): the software renderer reads every vertex as 4 floats per frame, and a
    # 4-float column is read as it is stored instead of converted (about 6 % fewer instructions).
    values = {**arrays, "vertex": np.hstack([arrays["vertex"], np.ones((rows, 1), np.float32)])}
    contents = {"vertex": Geom.C_point, "normal": Geom.C_normal, "texcoord": Geom.C_texcoord}
    main, colors = GeomVertexArrayFormat(), GeomVertexArrayFormat()
    for column in columns:
        main.add_column(InternalName.make(column), values[column].shape[1], Geom.NT_float32, contents[column])
    colors.add_column(InternalName.get_color(), 4, Geom.NT_float32, Geom.C_color)
    layout = GeomVertexFormat()
    layout.add_array(main)
    layout.add_array(colors)
    data = GeomVertexData(name, GeomVertexFormat.register_format(layout), Geom.UH_static)
    data.unclean_set_num_rows(rows)
    _fill(data.modify_array(0), np.hstack([values[c] for c in columns]))
    _fill(data.modify_array(1), np.hstack([arrays["color"], np.ones((rows, 1), np.float32)]))
    prim = GeomTriangles(Geom.UH_static)
    prim.set_index_type(Geom.NT_uint16 if rows < 2**16 else Geom.NT_uint32)
    indices = arrays["triangles"].astype(np.uint16 if rows < 2**16 else np.uint32)
    handle = prim.modify_vertices()
    handle.unclean_set_num_rows(indices.size)
    _fill(handle, indices)
    geom = Geom(data)
    geom.add_primitive(prim)
    node = GeomNode(name)
    node.add_geom(geom)
    return node, data


def _fill(array, values: np.ndarray) -> None:
    """Copies `values` (rows laid out as the Panda3D array's rows) into that array."""
    target = np.frombuffer(memoryview(array).cast("B"), dtype=np.uint8)
    target[:] = np.ascontiguousarray(values).view(np.uint8).reshape(-1)


class _BakedMesh:
    """Geometry that does not turn, lit once per weather: the light is written into its vertex
    colours, so the software renderer does no lighting per vertex and frame. The equation is what
    Panda3D's lights gave these Geoms when they had 8-bit colours and no material (measured against
    4fe8e56's frames: the vertex colour counts twice): colour^2 (ambient + sun max(0, n.l))."""

    def __init__(self, data, arrays: dict[str, np.ndarray]):
        self._data = data
        self._albedo, self._normals = arrays["color"], arrays["normal"]

    def relight(self, ambient: np.ndarray, sun: np.ndarray, to_sun: np.ndarray, tint=(1.0, 1.0, 1.0)) -> None:
        albedo = self._albedo * np.asarray(tint, dtype=np.float32)
        facing = np.maximum(self._normals @ to_sun, 0.0)[:, None]
        lit = np.clip(albedo * albedo * (ambient + facing * sun), 0.0, 1.0).astype(np.float32)
        _fill(self._data.modify_array(1), np.hstack([lit, np.ones((len(lit), 1), np.float32)]))


def _noise(rng: np.random.Generator, size: int, amount: float) -> np.ndarray:
    return 1.0 + amount * (rng.random((size, size)) - 0.5)


def _ground_image(town: Town, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The ground raster painted in the town's colours with texture noise, padded to 2^n."""
    style = town.style
    colors = {
        OFFROAD: style.grass,
        SIDEWALK: style.sidewalk,
        ROAD: style.asphalt,
        JUNCTION: style.asphalt,
        OBSTACLE: style.sidewalk,
    }
    up = 2  # texels per raster cell
    cls = np.repeat(np.repeat(town.cls, up, axis=0), up, axis=1)
    h, w = cls.shape
    image = np.zeros((_pow2(h), _pow2(w), 3), dtype=np.float32)
    image[:] = style.grass
    for k, color in colors.items():
        image[:h, :w][cls == k] = color
    grain = 1.0 + 0.18 * (rng.random(image.shape[:2]) - 0.5)
    image *= grain[..., None]
    # The texture's row 0 is the north edge.
    image = image[::-1]
    extent = np.array([image.shape[1], image.shape[0]]) * CELL / up
    return (np.clip(image, 0, 1) * 255).astype(np.uint8), extent


def _facade_image(style_kind: str, rng: np.random.Generator) -> np.ndarray:
    """A 64x64 facade: brick courses with small windows, or a glass grid."""
    size = 64
    img = np.ones((size, size, 3), dtype=np.float32)
    if style_kind == "brick":
        img *= _noise(rng, size, 0.25)[..., None]
        img[::8] *= 0.75  # mortar courses
        img[16:40, 12:28] = (0.20, 0.22, 0.28)  # window
        img[16:40, 36:52] = (0.20, 0.22, 0.28)
        img[16:40, 19:21] = img[16:40, 43:45] = 0.9
    else:
        img *= 0.9
        for y in range(4, size, 16):
            for x in range(4, size, 16):
                img[y : y + 10, x : x + 10] = (0.25, 0.35, 0.50)
                img[y : y + 3, x : x + 10] = (0.55, 0.65, 0.80)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


class TownRenderer:
    """Renders the cameras of the ego car in one town; one instance per environment."""

    def __init__(
        self,
        town: Town,
        cameras: tuple[str, ...] = CAMERA_NAMES,
        image_size: tuple[int, int] = (88, 200),
        seed: int = 0,
    ):
        unknown = [c for c in cameras if c not in CAMERA_YAW]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; known: {list(CAMERA_YAW)}")
        engine, pipe = _panda()
        from panda3d.core import (
            AmbientLight,
            Camera,
            DirectionalLight,
            FrameBufferProperties,
            GraphicsOutput,
            GraphicsPipe,
            NodePath,
            PerspectiveLens,
            Texture,
            WindowProperties,
        )

        self.town, self.cameras, self.image_size = town, tuple(cameras), image_size
        height, width = image_size
        crop = CROP_ROWS[1] - CROP_ROWS[0]
        if abs(width / height - FULL_FRAME[1] / crop) > 0.03:
            raise ValueError(f"image_size must keep the aspect {FULL_FRAME[1]}:{crop}, got {height}x{width}")
        self._engine = engine
        fb = FrameBufferProperties()
        fb.set_rgb_color(True)
        fb.set_color_bits(24)
        fb.set_depth_bits(16)
        self._buffer = engine.make_output(
            pipe,
            f"cil_town_{id(self)}",
            0,
            fb,
            WindowProperties.size(width, height * len(self.cameras)),
            GraphicsPipe.BF_refuse_window,
        )
        if self._buffer is None:
            raise RuntimeError("could not open an offscreen buffer with p3tinydisplay")
        self._tex = Texture()
        self._buffer.add_render_texture(self._tex, GraphicsOutput.RTM_copy_ram)
        self.root = NodePath(f"town_{town.name}")
        self._baked: list[_BakedMesh] = []
        rng = np.random.default_rng(seed)
        self._build_static(rng)
        # Cars turn, so they keep Panda3D's per-vertex lighting; walkers only move (baked, like the town).
        self._traffic = self.root.attach_new_node("traffic")
        self._crowd = self.root.attach_new_node("pedestrians")
        self._cars: list = []
        self._car_colors: list[int] = []
        self._car_geom = self._car_models()
        self._cars_shown = 0
        self._walkers: list = []
        self._walker_geom = self._walker_models()
        self._walkers_shown = 0
        self.rig = self.root.attach_new_node("camera_rig")
        self._regions = []
        for i, name in enumerate(self.cameras):
            lens = PerspectiveLens()
            # Film units: focal length 1, the full frame is 2 tan(hfov/2) wide; the film is the crop.
            film_w = 2.0 * np.tan(np.radians(CAMERA_HFOV / 2))
            pixel = film_w / FULL_FRAME[1]
            lens.set_focal_length(1.0)
            lens.set_film_size(film_w, crop * pixel)
            centre_row = (CROP_ROWS[0] + CROP_ROWS[1]) / 2
            lens.set_film_offset(0.0, -(centre_row - FULL_FRAME[0] / 2) * pixel)
            lens.set_near_far(0.3, FAR)
            cam = Camera(f"cam_{name}")
            cam.set_lens(lens)
            cnp = self.rig.attach_new_node(cam)
            cnp.set_pos(0.0, CAMERA_FORWARD, CAMERA_HEIGHT)
            cnp.set_hpr(CAMERA_YAW[name], -CAMERA_PITCH, 0.0)
            n = len(self.cameras)  # camera i fills rows i*height ... of the image read back, top first
            region = self._buffer.make_display_region(0.0, 1.0, 1 - (i + 1) / n, 1 - i / n)
            region.set_camera(cnp)
            region.set_clear_color_active(True)
            region.set_clear_depth_active(True)
            self._regions.append(region)
        self._ambient = self.root.attach_new_node(AmbientLight("ambient"))
        self._sun = self.root.attach_new_node(DirectionalLight("sun"))
        self._traffic.set_light(self._ambient)
        self._traffic.set_light(self._sun)
        self._buffer.set_active(False)
        self.weather: Weather | None = None
        # Rows of the full frame that the output rows show, for the screen-space haze.
        self._rows = CROP_ROWS[0] + (np.arange(height) + 0.5) * crop / height - 0.5
        self._haze: _Haze | None = None

    # --- scene -------------------------------------------------------------------------------

    def _build_static(self, rng: np.random.Generator) -> None:
        town, style = self.town, self.town.style
        ground, extent = _ground_image(town, rng)
        lo = town.origin
        mesh = _Mesh()
        hi = lo + extent
        mesh.quad(
            [(lo[0], lo[1], 0), (hi[0], lo[1], 0), (hi[0], hi[1], 0), (lo[0], hi[1], 0)],
            (0, 0, 1),
            (1.0, 1.0, 1.0),
        )
        ground_node = self._add_baked(self.root, "ground", mesh, textured=True)
        ground_node.set_texture(_texture(ground, "ground"))
        ground_node.set_bin("fixed", 0)  # drawn last: see _front_to_back_bin
        self._ground = self._baked[-1]
        # Grass all around, beyond the raster: a frame around it, reaching 2 m under its edges. Not a
        # plane under the whole town: 5 cm below the raster, the 16-bit depth buffer cannot tell
        # them apart far away, and the dark grass showed through the streets near the horizon.
        far = _Mesh()
        big, (x0, y0), (x1, y1) = 2000.0, lo + 2.0, hi - 2.0
        for (a0, b0), (a1, b1) in (
            ((-big, -big), (big, y0)),
            ((-big, y1), (big, big)),
            ((-big, y0), (x0, y1)),
            ((x1, y0), (big, y1)),
        ):
            far.quad(
                [(a0, b0, -0.05), (a1, b0, -0.05), (a1, b1, -0.05), (a0, b1, -0.05)], (0, 0, 1), style.grass
            )
        self._add_baked(self.root, "far_ground", far).set_bin("fixed", 1)
        # Lane markings: a dashed centre line between junctions, stop lines at intersections.
        tiles = _Tiles()
        for a, b in town.edges:
            c = Path(town.centerline(a, b))
            normals = right_normal(c.tangents)
            for s0 in np.arange(STOP_DISTANCE, c.length - STOP_DISTANCE - 3.0, 6.0):
                i0, i1 = np.searchsorted(c.s, [s0, s0 + 3.0])
                i1 = min(i1, len(c.points) - 1)
                p0, p1, n0, n1 = c.points[i0], c.points[i1], normals[i0], normals[i1]
                w = 0.08
                tiles.at(*p0).quad(
                    [
                        (*(p0 - n0 * w), 0.02),
                        (*(p0 + n0 * w), 0.02),
                        (*(p1 + n1 * w), 0.02),
                        (*(p1 - n1 * w), 0.02),
                    ],
                    (0, 0, 1),
                    style.marking,
                )
        for (_u, v), lane in town.lanes.items():
            if not town.is_intersection(v):
                continue
            p, t = lane.points[-1], lane.tangents[-1]
            n = np.array([t[1], -t[0]])
            a0, a1 = p - n * 1.7, p + n * 1.7
            tiles.at(*p).quad(
                [(*a0, 0.02), (*(a0 + t * 0.4), 0.02), (*(a1 + t * 0.4), 0.02), (*a1, 0.02)],
                (0, 0, 1),
                (0.95, 0.95, 0.95),
            )
        self._add_tiles("markings", tiles)
        # Buildings with a procedural facade texture.
        facade = _texture(_facade_image(style.building_texture, rng), "facade")
        tiles = _Tiles()
        for b in town.buildings:
            (cx, cy), (sx, sy) = b.center, b.size
            houses = tiles.at(cx, cy)
            color = style.building_colors[b.color]
            roof = tuple(0.6 * np.array(color))
            houses.box(
                (cx - sx / 2, cy - sy / 2, 0), (cx + sx / 2, cy + sy / 2, b.height), color, roof, (6, 6)
            )
            if style.building_texture == "glass" and b.height > 18:  # towers step back near the top
                houses.box(
                    (cx - sx / 3, cy - sy / 3, b.height),
                    (cx + sx / 3, cy + sy / 3, b.height * 1.25),
                    color,
                    roof,
                    (6, 6),
                )
        buildings = self._add_tiles("buildings", tiles, textured=True)
        buildings.set_texture(facade)
        buildings.set_bin(_front_to_back_bin(), 0)
        # Trees and lamp posts.
        tiles = _Tiles()
        for prop in town.props:
            x, y = prop.position
            props = tiles.at(x, y)
            if prop.kind == "pole":
                props.box((x - 0.1, y - 0.1, 0), (x + 0.1, y + 0.1, prop.height), (0.25, 0.25, 0.28))
                props.box(
                    (x - 0.4, y - 0.2, prop.height - 0.2), (x + 0.4, y + 0.2, prop.height), (0.9, 0.9, 0.7)
                )
                continue
            props.box((x - 0.2, y - 0.2, 0), (x + 0.2, y + 0.2, 2.0), (0.35, 0.25, 0.15))
            green = (0.15, 0.40, 0.15) if style.tree_kind == "pine" else (0.25, 0.55, 0.20)
            _crown(props, x, y, prop.height, style.tree_kind, green)
        self._add_tiles("props", tiles, cut_off=PROPS_CUT_OFF)
        # The hedges (town1) or walls (town2) along the sidewalks: the physics' own rectangles.
        tiles = _Tiles()
        for x0, y0, x1, y1 in town.hedges:
            tiles.at((x0 + x1) / 2, (y0 + y1) / 2).box((x0, y0, 0.0), (x1, y1, HEDGE_HEIGHT), style.hedge)
        self._add_tiles("hedges", tiles, cut_off=HEDGES_CUT_OFF)

    def _bake(self, name: str, mesh: _Mesh, textured: bool = False):
        """A GeomNode whose vertex colours set_weather lights."""
        arrays = mesh.arrays()
        node, data = _geom_node(name, arrays, ("vertex", "texcoord") if textured else ("vertex",))
        self._baked.append(_BakedMesh(data, arrays))
        return node

    def _add_baked(self, parent, name: str, mesh: _Mesh, textured: bool = False):
        return parent.attach_new_node(self._bake(name, mesh, textured))

    def _add_tiles(self, name: str, tiles: "_Tiles", textured: bool = False, cut_off: float | None = None):
        """One node per tile of the town, so that Panda3D culls what the cameras cannot see; with a
        `cut_off`, each tile sits under an LODNode that drops it beyond that distance (in C++ cull)."""
        from panda3d.core import LODNode

        group = self.root.attach_new_node(name)
        for key, mesh in tiles:
            parent = group
            if cut_off is not None:
                lod = LODNode(f"{name}_lod_{key[0]}_{key[1]}")
                lod.add_switch(cut_off, 0.0)
                points = np.array(mesh.points)
                lod.set_center(tuple((points.min(axis=0) + points.max(axis=0)) / 2))
                parent = group.attach_new_node(lod)
            self._add_baked(parent, f"{name}_{key[0]}_{key[1]}", mesh, textured)
        return group

    def _car_models(self) -> list:
        palette = [
            (0.8, 0.1, 0.1),
            (0.1, 0.3, 0.8),
            (0.9, 0.9, 0.9),
            (0.1, 0.1, 0.1),
            (0.9, 0.7, 0.1),
            (0.2, 0.6, 0.3),
            (0.5, 0.5, 0.55),
            (0.6, 0.2, 0.6),
        ]
        models = []
        for color in palette:
            mesh = _Mesh()
            mesh.box((-0.95, -2.25, 0.3), (0.95, 2.25, 1.0), color)  # body (model y forward)
            mesh.box((-0.8, -1.2, 1.0), (0.8, 0.9, 1.5), (0.15, 0.18, 0.22))  # cabin
            models.append(_lit_node("car", mesh))
        return models

    def _walker_models(self) -> list:
        shirts = [(0.8, 0.2, 0.2), (0.2, 0.4, 0.8), (0.9, 0.8, 0.2), (0.3, 0.6, 0.3), (0.9, 0.9, 0.9)]
        models = []
        for shirt in shirts:
            mesh = _Mesh()
            mesh.box((-0.2, -0.15, 0.0), (0.2, 0.15, 0.9), (0.2, 0.2, 0.3))  # legs
            mesh.box((-0.25, -0.15, 0.9), (0.25, 0.15, 1.5), shirt)  # torso
            mesh.box((-0.12, -0.12, 1.5), (0.12, 0.12, 1.75), (0.85, 0.65, 0.5))  # head
            models.append(self._bake("walker", mesh))
        return models

    def set_weather(self, weather: Weather) -> None:
        self.weather = weather
        self._ambient.node().set_color((*weather.ambient, 1))
        self._sun.node().set_color((*weather.sun, 1))
        self._sun.set_hpr(*weather.sun_hpr)
        to_sun = -np.array(self.root.get_relative_vector(self._sun, self._sun.node().get_direction()))
        to_sun = (to_sun / np.linalg.norm(to_sun)).astype(np.float32)
        ambient, sun = (np.array(c, dtype=np.float32) for c in (weather.ambient, weather.sun))
        wet = 1.0 - 0.35 * weather.wetness  # wet ground is darker and bluer
        for mesh in self._baked:
            mesh.relight(ambient, sun, to_sun, (wet, wet, wet * 1.05) if mesh is self._ground else (1, 1, 1))
        weights = _haze_weights(weather.fog_density, self._rows)
        self._haze = None if weights is None else _Haze(weights, weather.fog, len(self.cameras))
        for region in self._regions:
            region.set_clear_color((*weather.sky, 1))

    def set_traffic(self, positions: np.ndarray, yaws: np.ndarray, colors: Sequence[int]) -> None:
        """Cars at `positions` (n, 2) heading `yaws` (n,) radians counter-clockwise from +x."""
        from panda3d.core import GeomNode

        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        headings = np.degrees(np.asarray(yaws, dtype=float).reshape(-1)) - 90.0  # models face +y
        if len(headings) != len(positions):
            raise ValueError(f"{len(positions)} car positions but {len(headings)} yaws")
        while len(self._cars) < len(positions):
            car = self._traffic.attach_new_node(GeomNode(f"car_{len(self._cars)}"))
            car.stash()
            self._cars.append(car)
            self._car_colors.append(-1)
        self._cars_shown = _show_first(self._cars, self._cars_shown, len(positions))
        for k, ((x, y), h) in enumerate(zip(positions.tolist(), headings.tolist(), strict=True)):
            car = self._cars[k]
            car.set_pos_hpr(x, y, 0.0, h, 0.0, 0.0)
            color = colors[k] % len(self._car_geom) if k < len(colors) else 0
            if self._car_colors[k] != color:  # new geometry only when the colour changes
                car.node().remove_all_geoms()
                car.node().add_geoms_from(self._car_geom[color])
                self._car_colors[k] = color

    def set_pedestrians(self, positions: np.ndarray) -> None:
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        while len(self._walkers) < len(positions):
            k = len(self._walkers)
            walker = self._crowd.attach_new_node(self._walker_geom[k % len(self._walker_geom)])
            walker.stash()
            self._walkers.append(walker)
        self._walkers_shown = _show_first(self._walkers, self._walkers_shown, len(positions))
        for walker, (x, y) in zip(self._walkers, positions.tolist(), strict=False):
            walker.set_pos(x, y, 0.0)

    def render(self, x: float, y: float, yaw: float) -> dict[str, np.ndarray]:
        """Frames of every camera for the car at (x, y, yaw): {camera: H x W x 3 uint8}, contiguous
        blocks of one new array per call."""
        if self.weather is None:
            raise RuntimeError("call set_weather() before render()")
        self.rig.set_pos_hpr(x, y, 0.0, math.degrees(yaw) - 90.0, 0.0, 0.0)
        self._buffer.set_active(True)
        self._engine.render_frame()
        self._buffer.set_active(False)
        height, width = self.image_size
        # The texture's first row is the bottom one, its pixels BGRA: flipped, reordered and hazed in
        # one pass (numpy took four, and Panda3D's conversion to RGB one more).
        tex = self._tex
        # p3tinydisplay's buffer is 8-bit BGRA; any other layout is converted by Panda3D first.
        native = tex.get_num_components() == 4 and tex.get_component_width() == 1
        raw = tex.get_ram_image() if native else tex.get_ram_image_as("BGRA")
        bgra = np.frombuffer(raw, dtype=np.uint8).reshape(height * len(self.cameras), width, 4)
        haze = self._haze or _NO_HAZE
        image = kernels.camera_frames(bgra, haze.keep, haze.add, self._haze is not None)
        return {name: image[i * height : (i + 1) * height] for i, name in enumerate(self.cameras)}

    def close(self) -> None:
        if self._buffer is not None:
            self._engine.remove_window(self._buffer)
            self._buffer = None
        self.root.remove_node()


class _Tiles:
    """Meshes keyed by the `TILE` x `TILE` square of the town they lie in; iterates in key order."""

    def __init__(self) -> None:
        self._meshes: dict[tuple[int, int], _Mesh] = {}

    def at(self, x: float, y: float) -> _Mesh:
        return self._meshes.setdefault((int(x // TILE), int(y // TILE)), _Mesh())

    def __iter__(self):
        return iter(sorted(self._meshes.items()))


def _front_to_back_bin() -> str:
    """A cull bin drawn after the opaque one, nearest Geom first.

    Draw order (the software renderer pays for every pixel it shades, less for one the depth test
    rejects): props, markings, cars and walkers (the opaque bin), then buildings nearest first,
    then the ground and the grass beyond it (the fixed bin), which buildings hide much of."""
    from panda3d.core import CullBinManager

    name = "cil_front_to_back"
    bins = CullBinManager.get_global_ptr()
    if bins.find_bin(name) < 0:
        bins.add_bin(name, CullBinManager.BT_front_to_back, 25)
    return name


def _lit_node(name: str, mesh: _Mesh):
    """A model lit by the scene's lights (per vertex, as it turns): colours, and normals."""
    return _geom_node(name, mesh.arrays(), ("vertex", "normal"))[0]


def _show_first(nodes: list, shown: int, wanted: int) -> int:
    """Unstashes nodes[:wanted] and stashes the rest, touching only those that change; returns wanted."""
    for node in nodes[wanted:shown]:
        node.stash()
    for node in nodes[shown:wanted]:
        node.unstash()
    return wanted


class _Haze:
    """The screen-space haze of one weather for the stacked camera rows: out = in * keep + add.

    In integers, the weights in 1/256ths (at most one level from float arithmetic): `keep` per
    row of the stacked cameras, `add` per row and channel; `kernels.camera_frames` applies them
    while reading the frame back."""

    def __init__(self, weights: np.ndarray | None, fog, cameras: int):
        if weights is None:  # no haze: the read-back ignores these
            self.keep, self.add = np.zeros(1, dtype=np.uint16), np.zeros((1, 3), dtype=np.uint16)
            return
        weights = np.tile(weights, cameras)
        self.keep = np.round((1.0 - weights) * 256.0).astype(np.uint16)
        fog_rows = (np.asarray(fog, dtype=np.float32) * 255.0)[None] * weights[:, None]
        self.add = np.round(fog_rows * 256.0).astype(np.uint16)


_NO_HAZE = _Haze(None, None, 0)


def _haze_weights(density: float, rows: np.ndarray) -> np.ndarray | None:
    """Fog, done in screen space because the software renderer has none: each image row is blended
    with the fog colour by 1 - exp(-density * d), d the distance to the ground seen in that row
    (exact for the road, capped at HAZE_RANGE, which is what objects above the horizon get)."""
    if density <= 0:
        return None
    height, width = FULL_FRAME
    half_v = np.arctan(np.tan(np.radians(CAMERA_HFOV / 2)) * height / width)
    y = ((rows + 0.5) - height / 2) / (height / 2)  # -1 top ... +1 bottom
    below = np.radians(CAMERA_PITCH) + np.arctan(y * np.tan(half_v))
    distance = np.where(below > 0, CAMERA_HEIGHT / np.tan(np.maximum(below, 1e-6)), np.inf)
    distance = np.minimum(distance, HAZE_RANGE)
    return (1.0 - np.exp(-density * distance)).astype(np.float32)


def _crown(mesh: _Mesh, x: float, y: float, height: float, kind: str, color) -> None:
    """A low-poly crown: a cone for pines, a double pyramid for round trees."""
    sides = 6
    angles = np.linspace(0, 2 * np.pi, sides + 1)
    if kind == "pine":
        base, top, radius = 1.5, height + 1.0, 1.4
        ring = [(x + radius * np.cos(a), y + radius * np.sin(a), base) for a in angles]
        for p, q in itertools.pairwise(ring):
            normal = _normal(p, q, (x, y, top))
            mesh.triangle([p, q, (x, y, top)], normal, color)
        return
    mid, radius = height - 1.2, 1.8
    ring = [(x + radius * np.cos(a), y + radius * np.sin(a), mid) for a in angles]
    for p, q in itertools.pairwise(ring):
        mesh.triangle([p, q, (x, y, height + 0.5)], _normal(p, q, (x, y, height + 0.5)), color)
        mesh.triangle(
            [q, p, (x, y, mid - 1.5)], _normal(q, p, (x, y, mid - 1.5)), tuple(0.8 * np.array(color))
        )


def _normal(a, b, c) -> tuple[float, float, float]:
    n = np.cross(np.subtract(b, a), np.subtract(c, a))
    n = n / max(np.linalg.norm(n), 1e-9)
    return (float(n[0]), float(n[1]), float(n[2]))
