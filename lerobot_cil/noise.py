"""The paper's noise injection: temporally correlated, triangular steering perturbations.

While recording, the vehicle receives driver steering + noise; the dataset keeps the driver's
(corrective) steering only. An event ramps linearly up to a random peak and back down over a
random duration, simulating a gradual drift; the gaps between events are drawn so that noise is
active for `fraction` of the driving time on average. Used by the truck and the simulator alike.
"""

from dataclasses import dataclass

import numpy as np


@dataclass
class TriangularNoiseConfig:
    fraction: float = 0.1  # share of the driving time with an active event (the paper: ~10 %)
    min_amplitude: float = 0.2  # peak |steering| added, in steering units ([-1, 1] scale)
    max_amplitude: float = 0.6
    min_duration_s: float = 0.5  # whole event, rise + fall
    max_duration_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction < 1.0:
            raise ValueError(f"noise fraction must be in [0, 1), got {self.fraction}")
        if not 0.0 <= self.min_amplitude <= self.max_amplitude <= 2.0:
            raise ValueError(
                f"need 0 <= min_amplitude <= max_amplitude <= 2, got {self.min_amplitude}, {self.max_amplitude}"
            )
        if not 0.0 < self.min_duration_s <= self.max_duration_s:
            raise ValueError(
                f"need 0 < min_duration_s <= max_duration_s, got {self.min_duration_s}, {self.max_duration_s}"
            )


class TriangularSteeringNoise:
    """Call `step(dt)` once per control tick; it returns the steering noise to add now."""

    def __init__(self, config: TriangularNoiseConfig | None = None, seed: int | None = None):
        self.config = config or TriangularNoiseConfig()
        self.rng = np.random.default_rng(seed)
        self._elapsed = 0.0  # time into the current event, or negative: time until the next one
        self._duration = 0.0
        self._peak = 0.0
        self._schedule_gap()

    @property
    def active(self) -> bool:
        return self._elapsed >= 0.0 and self._duration > 0.0

    def _schedule_gap(self) -> None:
        cfg = self.config
        self._duration = 0.0
        if cfg.fraction == 0.0:
            self._elapsed = -np.inf
            return
        mean_event = 0.5 * (cfg.min_duration_s + cfg.max_duration_s)
        mean_gap = mean_event * (1.0 - cfg.fraction) / cfg.fraction
        self._elapsed = -float(self.rng.exponential(mean_gap))

    def _start_event(self) -> None:
        cfg = self.config
        self._duration = float(self.rng.uniform(cfg.min_duration_s, cfg.max_duration_s))
        sign = 1.0 if self.rng.random() < 0.5 else -1.0
        self._peak = sign * float(self.rng.uniform(cfg.min_amplitude, cfg.max_amplitude))

    def step(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        self._elapsed += dt
        if self._elapsed < 0.0:
            return 0.0
        if self._duration == 0.0:  # the gap just ended
            self._elapsed = min(self._elapsed, dt)
            self._start_event()
        if self._elapsed >= self._duration:
            self._schedule_gap()
            return 0.0
        phase = self._elapsed / self._duration
        return self._peak * (1.0 - abs(2.0 * phase - 1.0))
