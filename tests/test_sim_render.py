"""Panda3D software rendering of the three cameras: real frames, different towns and weathers."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("panda3d")

from lerobot_cil.sim.render import TownRenderer, _haze_weights, _texture
from lerobot_cil.sim.tasks import task_route
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.weather import TEST_WEATHERS, TRAIN_WEATHERS, weather


def pose(town, seed=0, s=6.0):
    route = task_route(town, "one_turn", np.random.default_rng(seed))
    p, t = route.path.at(s)
    return float(p[0]), float(p[1]), float(np.arctan2(t[1], t[0]))


@pytest.fixture(scope="module")
def renderers():
    out = {name: TownRenderer(make_town(name)) for name in ("town1", "town2")}
    yield out
    for r in out.values():
        r.close()


def test_frames_are_non_trivial_and_deterministic(renderers):
    r = renderers["town1"]
    r.set_weather(weather("clear_noon"))
    frames = r.render(*pose(r.town))
    assert set(frames) == {"center", "left", "right"}
    for frame in frames.values():
        assert frame.shape == (88, 200, 3) and frame.dtype == np.uint8
        assert frame.std() > 15  # road, sky, buildings: not a flat colour
        assert (frame > 250).all(axis=-1).mean() < 0.05  # no untextured white surfaces
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(frames["left"], frames["right"])
    again = r.render(*pose(r.town))
    assert all(np.array_equal(frames[c], again[c]) for c in frames)


def test_towns_and_weathers_look_different(renderers):
    frames = {}
    for name, r in renderers.items():
        r.set_weather(weather("clear_noon"))
        frames[name] = r.render(*pose(r.town))["center"].astype(float)
    assert np.abs(frames["town1"] - frames["town2"]).mean() > 20
    r = renderers["town2"]
    means = []
    for name in TRAIN_WEATHERS + TEST_WEATHERS:
        r.set_weather(weather(name))
        means.append(r.render(*pose(r.town))["center"].reshape(-1, 3).mean(axis=0))
    means = np.array(means)
    distances = np.linalg.norm(means[:, None] - means[None], axis=-1)
    assert distances[np.triu_indices(len(means), 1)].min() > 3  # every preset is its own look


def test_traffic_is_drawn(renderers):
    r = renderers["town1"]
    r.set_weather(weather("clear_noon"))
    x, y, yaw = pose(r.town)
    empty = r.render(x, y, yaw)["center"]
    ahead = np.array([x, y]) + 9.0 * np.array([np.cos(yaw), np.sin(yaw)])
    r.set_traffic(ahead[None], np.array([yaw]), [0])
    with_car = r.render(x, y, yaw)["center"]
    r.set_traffic(np.zeros((0, 2)), np.zeros(0), [])
    changed = np.abs(with_car.astype(int) - empty.astype(int)).sum(axis=-1) > 30
    assert changed[:, 70:130].mean() > 0.05
    r.set_pedestrians(np.array([[x, y]]) + 6.0 * np.array([[np.cos(yaw), np.sin(yaw)]]))
    with_walker = r.render(x, y, yaw)["center"]
    r.set_pedestrians(np.zeros((0, 2)))
    changed = np.abs(with_walker.astype(int) - empty.astype(int)).sum(axis=-1) > 30
    assert 0.002 < changed.mean() < 0.2  # a person, not a wall
    assert np.array_equal(r.render(x, y, yaw)["center"], empty)


def test_non_power_of_two_textures_are_refused():
    with pytest.raises(ValueError, match="powers of two"):
        _texture(np.zeros((30, 64, 3), np.uint8), "bad")
    with pytest.raises(ValueError, match="unknown cameras"):
        TownRenderer(make_town("town1"), cameras=("rear",))


def test_set_traffic_takes_arrays_of_any_length(renderers):
    r = renderers["town1"]
    r.set_weather(weather("clear_noon"))
    x, y, yaw = pose(r.town)
    forward, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    empty = r.render(x, y, yaw)["center"]
    cars = np.array([x, y]) + np.array([10.0 * forward, 25.0 * forward + 3.0 * left])
    r.set_traffic(cars, np.array([yaw, yaw]), [1, 4])
    two = r.render(x, y, yaw)["center"]
    r.set_traffic(cars[:1], np.array([yaw]), [1])
    one = r.render(x, y, yaw)["center"]
    r.set_traffic(cars[:1], np.array([yaw + np.pi / 2]), [1])  # the same car, across the road
    across = r.render(x, y, yaw)["center"]
    r.set_traffic(np.zeros((0, 2)), np.zeros(0), [])
    assert np.array_equal(r.render(x, y, yaw)["center"], empty)

    def drawn(frame):
        return (np.abs(frame.astype(int) - empty.astype(int)).sum(axis=-1) > 30).mean()

    assert drawn(two) > drawn(one) > 0.02
    assert drawn(across) > 1.3 * drawn(one)  # side on, a car is wider than seen from behind
    with pytest.raises(ValueError, match="2 car positions but 1 yaws"):
        r.set_traffic(cars, np.array([yaw]), [1, 4])


def test_props_near_the_car_are_drawn(renderers):
    """Trees and lamp posts are dropped far away (PROPS_CUT_OFF), never near the car."""
    r = renderers["town1"]
    r.set_weather(weather("clear_noon"))
    x, y, yaw = pose(r.town)
    near = [p for p in r.town.props if np.hypot(p.position[0] - x, p.position[1] - y) < 40.0]
    assert near
    with_props = r.render(x, y, yaw)
    r.root.find("props").hide()
    without = r.render(x, y, yaw)
    r.root.find("props").show()
    changed = [
        (np.abs(with_props[c].astype(int) - without[c].astype(int)).sum(axis=-1) > 30).mean() for c in without
    ]
    assert max(changed) > 0.01


def test_set_weather_relights_the_town(renderers):
    """The light is baked into the town's vertex colours: each set_weather lights it anew."""
    r = renderers["town2"]
    x, y, yaw = pose(r.town)
    noon = weather("clear_noon")
    dim = dataclasses.replace(
        noon, ambient=tuple(0.5 * c for c in noon.ambient), sun=tuple(0.5 * c for c in noon.sun)
    )
    r.set_weather(noon)
    lit = r.render(x, y, yaw)["center"]
    r.set_weather(dim)
    darker = r.render(x, y, yaw)["center"]
    r.set_weather(noon)
    assert np.array_equal(r.render(x, y, yaw)["center"], lit)  # from the albedo, not the last light
    road = slice(50, None)  # rows below the horizon: ground, walls, no sky
    assert darker[road].mean() < 0.8 * lit[road].mean()


@pytest.mark.parametrize("fog_density", [0.0, 0.02, 0.08])
@pytest.mark.parametrize("cameras", [None, ("center",)])
def test_read_back_is_panda3ds_rgb_flipped_and_hazed(renderers, fog_density, cameras):
    """The compiled read-back gives Panda3D's own RGB conversion of the buffer, top row first,
    with the integer haze of uint16 numpy arithmetic, (in * keep + add) >> 8, whose terms were
    once tiled over every pixel of a row: the same values, per row and channel."""
    r = renderers["town1"] if cameras is None else TownRenderer(make_town("town2"), cameras)
    r.set_weather(dataclasses.replace(weather("foggy_morning"), fog_density=fog_density))
    frames = r.render(*pose(r.town))
    image = np.concatenate([frames[c] for c in r.cameras])
    width = r.image_size[1]
    rgb = np.frombuffer(r._tex.get_ram_image_as("RGB"), dtype=np.uint8).reshape(-1, width, 3)[::-1]
    if fog_density == 0.0:
        assert r._haze is None
        expected = rgb
    else:
        weights = np.tile(_haze_weights(fog_density, r._rows), len(r.cameras))[:, None]
        keep = np.round((1.0 - weights) * 256.0).astype(np.uint16)
        fog = np.tile(np.asarray(r.weather.fog, dtype=np.float32) * 255.0, width)[None] * weights
        add = np.round(fog * 256.0).astype(np.uint16)  # (rows, width * 3), as the numpy haze had it
        assert np.array_equal(keep[:, 0], r._haze.keep)
        assert np.array_equal(
            add.reshape(len(add), width, 3), np.broadcast_to(r._haze.add[:, None], (len(add), width, 3))
        )
        assert (255 * keep.astype(np.int64) + add).max() < 2**16  # uint16 arithmetic does not wrap
        expected = ((rgb.reshape(len(add), -1) * keep + add) >> 8).astype(np.uint8).reshape(rgb.shape)
        assert not np.array_equal(expected, rgb)
    assert np.array_equal(image, expected)
    if cameras is not None:
        r.close()
