"""Many polylines in one array, so that the poses of many agents are looked up in one call.

Traffic cars move along lanes and connectors, walkers along road centre lines; each agent is a
(piece, arc length) pair. Looking poses up one agent at a time costs a Python call per agent and
step; `PackedPaths.pose` does them all in one compiled loop (`kernels.path_poses`).
"""

import numpy as np

from lerobot_cil.sim import kernels
from lerobot_cil.sim.town import Path

_KEY_SPAN = kernels.KEY_SPAN


class PackedPaths:
    def __init__(self, paths: list[Path]):
        if not paths:
            raise ValueError("PackedPaths needs at least one path")
        if max(p.length for p in paths) >= _KEY_SPAN or min(len(p.points) for p in paths) < 2:
            raise ValueError(f"paths must have two points or more and be shorter than {_KEY_SPAN:.0f} m")
        counts = np.array([len(p.points) for p in paths])
        self.start = np.concatenate([[0], np.cumsum(counts)[:-1]])  # first point of each piece
        # The first point of each piece's last segment.
        self.last_segment = (self.start + counts - 2).astype(np.int64)
        self.length = np.array([p.length for p in paths])
        self.points = np.concatenate([p.points for p in paths])
        self.s = np.concatenate([p.s for p in paths])
        self._key = np.concatenate([k * _KEY_SPAN + p.s for k, p in enumerate(paths)])
        # Per segment (point i to i + 1): its vector, length and direction.
        self._delta = np.diff(self.points, axis=0, append=self.points[-1:])
        self._span = np.maximum(np.hypot(self._delta[:, 0], self._delta[:, 1]), 1e-9)
        self._direction = self._delta / self._span[:, None]
        # What the compiled lookups take, in their order (`kernels.path_pose`).
        self.arrays = (self._key, self.s, self.points, self._delta, self._span, self._direction)
        self.arrays += (self.length, self.last_segment)

    def pose(self, piece: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and unit directions (..., 2) at arc length `s` (clamped to the
        piece) along `piece`, arrays of the same shape."""
        fast = type(piece) is np.ndarray and type(s) is np.ndarray and piece.shape == s.shape
        if fast and piece.ndim == 1 and piece.dtype == np.int64 and s.dtype == np.float64:
            return kernels.path_poses(*self.arrays, piece, s)  # the agents' own arrays, every step
        piece, s = np.asarray(piece, dtype=np.int64), np.asarray(s, dtype=np.float64)
        if s.shape != piece.shape:
            s = np.broadcast_to(s, piece.shape)
        position, heading = kernels.path_poses(*self.arrays, piece.reshape(-1), s.reshape(-1))
        return position.reshape(*piece.shape, 2), heading.reshape(*piece.shape, 2)
