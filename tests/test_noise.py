"""Triangular noise injection: shape, share of the time, determinism."""

import numpy as np
import pytest

from lerobot_cil.noise import TriangularNoiseConfig, TriangularSteeringNoise


def run(noise: TriangularSteeringNoise, seconds: float, dt: float = 0.05) -> np.ndarray:
    return np.array([noise.step(dt) for _ in range(int(seconds / dt))])


def test_active_share_matches_the_configured_fraction():
    values = run(TriangularSteeringNoise(TriangularNoiseConfig(fraction=0.2), seed=0), seconds=4000)
    share = np.mean(values != 0)
    assert 0.16 < share < 0.24


def test_events_are_triangles_within_the_amplitude_bounds():
    config = TriangularNoiseConfig(fraction=0.3, min_amplitude=0.3, max_amplitude=0.5)
    values = run(TriangularSteeringNoise(config, seed=1), seconds=200, dt=0.01)
    active = values != 0
    edges = np.flatnonzero(np.diff(active.astype(int)))
    starts, ends = edges[::2] + 1, edges[1::2] + 1
    assert len(starts) > 5
    for start, end in zip(starts, ends, strict=False):
        event = values[start:end]
        peak = np.argmax(np.abs(event))
        assert np.abs(event).max() <= 0.5 + 1e-9
        assert np.abs(event).max() >= 0.3 * 0.8  # sampled peak, minus the tick not landing on it
        assert np.all(np.sign(event) == np.sign(event[peak]))  # one direction per event
        rising, falling = np.abs(event[: peak + 1]), np.abs(event[peak:])
        assert np.all(np.diff(rising) >= -1e-9) and np.all(np.diff(falling) <= 1e-9)


def test_zero_fraction_never_perturbs_and_seeds_repeat():
    assert not run(TriangularSteeringNoise(TriangularNoiseConfig(fraction=0.0), seed=0), seconds=100).any()
    a = run(TriangularSteeringNoise(seed=5), seconds=100)
    b = run(TriangularSteeringNoise(seed=5), seconds=100)
    assert np.array_equal(a, b) and a.any()


def test_invalid_settings_are_refused():
    with pytest.raises(ValueError, match="fraction"):
        TriangularNoiseConfig(fraction=1.5)
    with pytest.raises(ValueError, match="amplitude"):
        TriangularNoiseConfig(min_amplitude=0.8, max_amplitude=0.2)
