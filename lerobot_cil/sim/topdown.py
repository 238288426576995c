"""Top-down map images of a town, with routes and positions drawn on top (for people, not physics)."""

import itertools
from collections.abc import Sequence

import numpy as np

from lerobot_cil.sim.town import JUNCTION, OBSTACLE, OFFROAD, ROAD, SIDEWALK, Town

_COLORS = {
    OFFROAD: (205, 222, 190),
    SIDEWALK: (190, 190, 190),
    ROAD: (90, 90, 95),
    JUNCTION: (110, 110, 118),
    OBSTACLE: (150, 110, 90),
}


def map_image(town: Town) -> np.ndarray:
    """An RGB uint8 image of the ground raster, north up (one pixel per raster cell)."""
    image = np.zeros((*town.shape, 3), dtype=np.uint8)
    for cls, color in _COLORS.items():
        image[town.cls == cls] = color
    return image[::-1].copy()


def to_pixels(town: Town, points: np.ndarray) -> np.ndarray:
    rows, cols = town.cells_of(points)
    return np.stack([cols, town.shape[0] - 1 - rows], axis=1)


def draw_polyline(image: np.ndarray, pixels: np.ndarray, color: Sequence[int], width: int = 1) -> None:
    """Draws straight pieces between consecutive pixel positions, in place."""
    h, w = image.shape[:2]
    for (x0, y0), (x1, y1) in itertools.pairwise(pixels):
        n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
        xs = np.linspace(x0, x1, n).round().astype(int)
        ys = np.linspace(y0, y1, n).round().astype(int)
        for dx in range(-(width // 2), width // 2 + 1):
            for dy in range(-(width // 2), width // 2 + 1):
                image[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)] = color


def draw_disc(image: np.ndarray, center: np.ndarray, radius: int, color: Sequence[int]) -> None:
    h, w = image.shape[:2]
    yy, xx = np.ogrid[:h, :w]
    image[(xx - center[0]) ** 2 + (yy - center[1]) ** 2 <= radius**2] = color


def save_png(image: np.ndarray, path) -> None:
    from PIL import Image

    Image.fromarray(image).save(path)
