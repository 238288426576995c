"""Whether this tree's simulator drives and draws exactly as an older commit's, to the last bit.

    git worktree add /tmp/old c1cc81a
    .venv/bin/python scripts/compare_sim_traces.py --old=/tmp/old

In each tree (a fresh process of this venv's Python with that tree first on PYTHONPATH):
- 18 episodes, 9 per town, up to 700 steps each: 6 of 20 cars and 50 walkers, then one with
  neither, one with walkers only, one with cars only; every third one with a weaving, flooring
  driver instead of the expert (collisions, kerbs, replans): at every step the ego car's state,
  distance, route index and command, the infraction onsets and shares, its contacts, every car's
  piece, arc length, speed and junction hold, every walker's arc length, offset, side, wait,
  direction and crossing, the controls; and each episode's log, compared bit for bit (the sign
  of a zero too);
- frames: 60 whole steps of 15 cars and 25 walkers per town, camera set (3 cameras, the centre
  one) and weather preset, hashed.

It prints "identical", or the index of the first value of the flattened trace that differs and
the first differing log or frame line, and exits 1 on a difference. A
change that is meant to keep `SIMULATOR_VERSION` must pass this against the commit before it.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent

RECORD = r"""
import hashlib, json, sys
import numpy as np
from lerobot_cil.contract import CAMERA_NAMES
from lerobot_cil.sim import throughput
from lerobot_cil.sim.agents import ExpertAgent
from lerobot_cil.sim.render import TownRenderer
from lerobot_cil.sim.tasks import random_route
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.weather import WEATHERS, weather
from lerobot_cil.sim.world import Simulation

rows, logs = [], []
for town_name in ("town1", "town2"):
    town = make_town(town_name)
    rng = np.random.default_rng(7)
    for episode, (cars, walkers) in enumerate([(20, 50)] * 6 + [(0, 0), (0, 50), (20, 0)]):
        route = random_route(town, rng, min_length=150.0)
        sim = Simulation(town, route, cars, seed=int(rng.integers(2**31)), pedestrians=walkers)
        expert = ExpertAgent()
        expert.reset(sim)
        for k in range(700):
            steering, throttle = expert.act(sim)
            if episode % 3 == 1:  # weaving and flooring it: kerbs, collisions, replans
                steering = float(np.clip(steering + np.sin(k / 7.0) * 0.8, -1, 1))
                throttle = min(1.0, throttle + 0.3)
            r = sim.step(steering, throttle)
            s = sim.ego.state
            rows.append(np.concatenate([
                [s.x, s.y, s.yaw, s.speed, s.steer, sim.distance, sim.progress.index, sim.command,
                 *map(float, r.onsets.values()), *map(float, r.infractions.as_dict().values()),
                 r.infractions.opposite_share, r.infractions.sidewalk_share, float(r.done),
                 sim.replans, sim.traffic.taken_from_ego,
                 *map(float, sim.collider.contacts.touching.values())],
                sim.traffic.s, sim.traffic.speed, sim.traffic.piece, sim.traffic.holding,
                sim.walkers.s, sim.walkers.lateral, sim.walkers.side, sim.walkers.waited,
                sim.walkers.direction, sim.walkers.crossing, [steering, throttle],
            ]))
            if r.done:
                break
        logs.append(json.dumps([sim.log.record(), sim.counter.counts], sort_keys=True, default=str))
frames = []
for town_name in ("town1", "town2"):
    town = make_town(town_name)
    for cameras in (CAMERA_NAMES, ("center",)):
        renderer = TownRenderer(town, cameras)
        for name in WEATHERS:
            renderer.set_weather(weather(name))
            digest, render = hashlib.sha1(), renderer.render
            def hashed(*pose, render=render, digest=digest):
                out = render(*pose)
                for frame in out.values():
                    digest.update(frame.tobytes())
                return out
            renderer.render = hashed
            throughput._drive(town, 60, 3, 15, 25, renderer)
            frames.append(f"{town_name} {len(cameras)} cameras {name} {digest.hexdigest()}")
        renderer.close()
np.save(sys.argv[1], np.concatenate(rows))
with open(sys.argv[1] + ".txt", "w") as f:
    f.write("\n".join([*logs, *frames]))
"""


def record(tree: Path, out: Path) -> tuple[np.ndarray, list[str]]:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run(
        [sys.executable, "-c", RECORD, str(out)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise SystemExit(f"{tree}: recording failed:\n{done.stderr[-3000:]}")
    return np.load(out), Path(f"{out}.txt").read_text().splitlines()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old", required=True, help="a worktree of the older commit")
    args = parser.parse_args()
    old = Path(args.old).resolve()
    if not (old / "lerobot_cil" / "sim" / "world.py").is_file():
        parser.error(f"--old={old} is not a worktree of this project")
    with tempfile.TemporaryDirectory() as folder:
        (a, a_text), (b, b_text) = (
            record(tree, Path(folder) / f"{k}.npy") for k, tree in enumerate((old, HERE))
        )
    print(f"trace values: {len(a)} old, {len(b)} new; logs and frame hashes: {len(a_text)} lines each")
    if a.tobytes() == b.tobytes() and a_text == b_text:  # bit patterns: the sign of a zero too
        print("identical")
        return 0
    n = min(len(a), len(b))
    differ = np.flatnonzero(a[:n].view(np.uint64) != b[:n].view(np.uint64))
    if len(differ) or len(a) != len(b):
        first = int(differ[0]) if len(differ) else n
        print(
            f"the traces differ from value {first} on: old {a[first : first + 2].tolist()}, new {b[first : first + 2].tolist()}"
        )
    for line_a, line_b in zip(a_text, b_text, strict=False):
        if line_a != line_b:
            print(f"first differing log or frame line:\n  old {line_a[:200]}\n  new {line_b[:200]}")
            break
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
