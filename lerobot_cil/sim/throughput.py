"""Simulator speed, headless: `python -m lerobot_cil.sim.throughput --town=town1 --steps=500`.

Measures steps per second of (a) the physics alone (ego car driven by the expert, 15 other cars, 25 pedestrians),
(b) rendering alone, and (c) whole environment steps (physics + rendering + observation), for one
camera and for three. Time nothing while other jobs load the CPU.
"""

import argparse
import time

import numpy as np

from lerobot_cil.contract import CAMERA_NAMES
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.town import TOWNS, make_town
from lerobot_cil.sim.weather import weather
from lerobot_cil.sim.world import Simulation, random_route


def _drive(town, steps: int, seed: int, renderer=None) -> float:
    rng = np.random.default_rng(seed)
    done, start = 0, time.perf_counter()
    while done < steps:
        route = random_route(town, rng, min_length=150.0)
        sim = Simulation(town, route, vehicles=15, seed=int(rng.integers(2**31)), pedestrians=25)
        expert = Expert(route)
        while done < steps:
            if renderer is not None:
                renderer.set_traffic(sim.traffic.poses(), [c.color for c in sim.traffic.cars])
                renderer.set_pedestrians(sim.walkers.positions())
                s = sim.ego.state
                renderer.render(s.x, s.y, s.yaw)
            result = sim.step(*expert.act(sim.ego, *sim.expert_inputs()))
            done += 1
            if result.success or result.timed_out:
                break
    return steps / (time.perf_counter() - start)


def _render_only(renderer, town, steps: int) -> float:
    route = random_route(town, np.random.default_rng(0), min_length=150.0)
    start = time.perf_counter()
    for k in range(steps):
        p, t = route.path.at((k * 0.7) % route.length)
        renderer.render(float(p[0]), float(p[1]), float(np.arctan2(t[1], t[0])))
    return steps / (time.perf_counter() - start)


def measure(town_name: str, steps: int, seed: int = 0) -> dict[str, float]:
    from lerobot_cil.sim.render import TownRenderer

    town = make_town(town_name)
    out = {"physics+expert": _drive(town, steps, seed)}
    for cameras in (("center",), CAMERA_NAMES):
        renderer = TownRenderer(town, cameras)
        renderer.set_weather(weather("clear_noon"))
        _render_only(renderer, town, 20)  # warm up
        out[f"render {len(cameras)} cam"] = _render_only(renderer, town, steps)
        out[f"step {len(cameras)} cam"] = _drive(town, steps, seed, renderer)
        renderer.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_cil.sim.throughput", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--town", default="town1", help=f"one of {', '.join(TOWNS)}")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.town not in TOWNS:
        parser.error(f"unknown --town={args.town}; choose from {', '.join(TOWNS)}")
    for name, value in measure(args.town, args.steps, args.seed).items():
        print(f"{args.town} {name:<16} {value:8.0f} steps/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
