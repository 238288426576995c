"""`lerobot-cil collect`: record the scripted expert driving in a town as a LeRobot dataset.

    lerobot-cil collect --town=town1 --episodes=20 --noise_fraction=0.1 \
        --repo_id=local/cil_town1 --root=data/cil_town1 --seed=0

Each episode drives a random planned route under a training weather with other cars around.
The paper's noise injection: on `noise_fraction` of the time a triangular steering perturbation
is added to what the car receives; the dataset's action is always the expert's own (corrective)
control, and the perturbation is kept in the separate column `noise.steering`.
`--goal_columns=true` adds `goal.x`, `goal.y` to `observation.state` (the goal in the car's
frame, metres) for the goal-conditional baseline; other policies ignore those columns.
"""

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_cil.contract import ACTION_KEY, CAMERA_NAMES, STATE_KEY, image_key
from lerobot_cil.dataset import contract_features, create_dataset
from lerobot_cil.noise import TriangularNoiseConfig, TriangularSteeringNoise
from lerobot_cil.sim.env import GOAL_COLUMNS, goal_in_car_frame
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.town import TOWNS, make_town
from lerobot_cil.sim.weather import weather, weather_names
from lerobot_cil.sim.world import Simulation, random_route

NOISE_KEY = "noise.steering"
TASK_TEXT = "drive to the goal, following the navigation commands"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lerobot-cil collect", description=__doc__.split("\n")[0])
    parser.add_argument("--town", default="town1", help=f"one of {', '.join(TOWNS)}")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--noise_fraction", type=float, default=0.1, help="share of time with steering noise")
    parser.add_argument("--repo_id", default="local/cil_town")
    parser.add_argument("--root", required=True, help="new dataset directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--max_steps", type=int, default=1200, help="frames per episode at most")
    parser.add_argument("--vehicles", type=int, default=15, help="other cars in the town")
    parser.add_argument("--pedestrians", type=int, default=20, help="pedestrians in the town")
    parser.add_argument("--weather", default="train", help="train, test, all, or a weather name")
    parser.add_argument("--cameras", default=",".join(CAMERA_NAMES))
    parser.add_argument("--image_height", type=int, default=88)
    parser.add_argument("--image_width", type=int, default=200)
    parser.add_argument("--video", default="true", choices=["true", "false"], help="AV1 video or PNG images")
    parser.add_argument(
        "--goal_columns",
        default="false",
        choices=["true", "false"],
        help="also record goal.x, goal.y (goal in the car's frame) in observation.state",
    )
    args = parser.parse_args(argv)
    if args.town not in TOWNS:
        parser.error(f"unknown --town={args.town}; choose from {', '.join(TOWNS)}")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.vehicles < 0 or args.pedestrians < 0 or args.max_steps < 1:
        parser.error("--vehicles and --pedestrians must be >= 0, --max_steps >= 1")
    if not 0.0 <= args.noise_fraction < 1.0:
        parser.error("--noise_fraction must be in [0, 1)")
    try:
        weather_names(args.weather)
    except ValueError as e:
        parser.error(str(e))
    args.camera_list = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
    if not args.camera_list or any(c not in CAMERA_NAMES for c in args.camera_list):
        parser.error(f"--cameras must be chosen from {','.join(CAMERA_NAMES)}")
    return args


def collect(
    town: str,
    root: str | Path,
    repo_id: str = "local/cil_town",
    episodes: int = 10,
    noise_fraction: float = 0.1,
    seed: int = 0,
    fps: int = 10,
    max_steps: int = 1200,
    vehicles: int = 15,
    pedestrians: int = 20,
    weather_split: str = "train",
    cameras: tuple[str, ...] = CAMERA_NAMES,
    image_size: tuple[int, int] = (88, 200),
    use_videos: bool = True,
    town_overrides: dict | None = None,
    goal_columns: bool = False,
):
    """Writes the dataset and returns it (finalized)."""
    from lerobot_cil.sim.render import TownRenderer

    world = make_town(town, **(town_overrides or {}))
    features = contract_features(cameras, image_size, use_videos, GOAL_COLUMNS if goal_columns else ())
    features[NOISE_KEY] = {"dtype": "float32", "shape": (1,), "names": [NOISE_KEY]}
    dataset = create_dataset(repo_id, root, fps, features, robot_type="cil_town", use_videos=use_videos)
    renderer = TownRenderer(world, cameras, image_size)
    rng = np.random.default_rng(seed)
    weathers = weather_names(weather_split)
    totals = {"frames": 0, "success": 0, "noisy": 0}
    bar = tqdm(range(episodes), desc=f"Collecting in {town}", unit="episode")
    for _ in bar:
        route = random_route(world, rng)
        sim = Simulation(
            world, route, vehicles, seed=int(rng.integers(2**31)), fps=fps, pedestrians=pedestrians
        )
        expert = Expert(route)
        noise = TriangularSteeringNoise(
            TriangularNoiseConfig(fraction=noise_fraction), int(rng.integers(2**31))
        )
        renderer.set_weather(weather(weathers[int(rng.integers(len(weathers)))]))
        for _ in range(max_steps):
            renderer.set_traffic(sim.traffic.poses(), [c.color for c in sim.traffic.cars])
            renderer.set_pedestrians(sim.walkers.positions())
            s = sim.ego.state
            frames = renderer.render(s.x, s.y, s.yaw)
            steering, throttle = expert.act(sim.ego, *sim.expert_inputs())
            perturbation = noise.step(sim.dt)
            frame = {image_key(c): frames[c] for c in cameras}
            frame[STATE_KEY] = np.array([s.speed, sim.command], dtype=np.float32)
            if goal_columns:
                goal = goal_in_car_frame(s.x, s.y, s.yaw, route.goal)
                frame[STATE_KEY] = np.concatenate([frame[STATE_KEY], goal])
            frame[ACTION_KEY] = np.array(
                [steering, throttle], dtype=np.float32
            )  # the expert's, never the noise
            frame[NOISE_KEY] = np.array([perturbation], dtype=np.float32)
            frame["task"] = TASK_TEXT
            dataset.add_frame(frame)
            totals["frames"] += 1
            totals["noisy"] += perturbation != 0.0
            result = sim.step(float(np.clip(steering + perturbation, -1, 1)), throttle)
            if result.success or result.timed_out:
                break
        totals["success"] += bool(result.success)
        dataset.save_episode()
        bar.set_postfix(frames=totals["frames"], reached=totals["success"])
    dataset.finalize()
    renderer.close()
    return dataset, totals


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        _, totals = collect(
            args.town,
            args.root,
            args.repo_id,
            args.episodes,
            args.noise_fraction,
            args.seed,
            args.fps,
            args.max_steps,
            args.vehicles,
            args.pedestrians,
            args.weather,
            args.camera_list,
            (args.image_height, args.image_width),
            args.video == "true",
            goal_columns=args.goal_columns == "true",
        )
    except FileExistsError as e:
        print(f"lerobot-cil collect: {e}")
        return 1
    share = totals["noisy"] / max(totals["frames"], 1)
    print(
        f"wrote {args.episodes} episodes, {totals['frames']} frames to {args.root} "
        f"(goal reached in {totals['success']}, noise active on {share:.0%} of frames)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
