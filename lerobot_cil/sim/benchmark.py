"""`lerobot-cil benchmark`: the CoRL2017 driving benchmark adapted to the simulator's towns.

    lerobot-cil benchmark --town=town2 --policy.path=outputs/train/.../pretrained_model \
        --episodes_per_task=25 --output=results.json
    lerobot-cil benchmark --town=town1 --expert

Tasks: straight, one turn, navigation, navigation with dynamic obstacles. Start-goal pairs are
fixed by `--seed` (the same for every agent); every task runs under the training weathers and
under the held-out weathers. An episode succeeds when the car gets within 2 m of the goal before
the timeout (route length at 10 km/h plus 10 s). Reported: success % per task and weather split,
and km driven per infraction (collision with a vehicle / static object, opposite lane,
sidewalk), counted as onsets; as a table, a JSON file and a top-down map of the routes driven.
"""

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_cil.sim.env import DYNAMIC_PEDESTRIANS, DYNAMIC_VEHICLES
from lerobot_cil.sim.expert import Expert
from lerobot_cil.sim.infractions import INFRACTION_NAMES
from lerobot_cil.sim.topdown import draw_disc, draw_polyline, map_image, save_png, to_pixels
from lerobot_cil.sim.town import TOWNS, Town, make_town
from lerobot_cil.sim.weather import weather, weather_names
from lerobot_cil.sim.world import TASKS, Simulation, task_route

TASK_COLORS = {
    "straight": (40, 120, 255),
    "one_turn": (255, 160, 0),
    "navigation": (160, 60, 220),
    "navigation_dynamic": (0, 170, 170),
}


@dataclass
class Episode:
    task: str
    weather: str
    split: str
    success: bool
    route_length: float
    distance: float
    time: float
    infractions: dict[str, int]
    trajectory: np.ndarray
    planned: np.ndarray
    replans: int = 0  # new plans after leaving the route (missed turns)


class PolicyDriver:
    """A LeRobot policy checkpoint driving from the centre camera, speed and command."""

    def __init__(self, path: str, device: str = "cpu"):
        import torch
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(path)
        config.device = device
        self.policy = get_policy_class(config.type).from_pretrained(path, config=config)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(
            config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
        )
        cameras = [k.removeprefix("observation.images.") for k in config.input_features if "images" in k]
        # CIL policies drive from one camera (`config.camera`); side cameras are for training only.
        self.cameras = [config.camera] if getattr(config, "camera", None) in cameras else cameras
        self.torch = torch

    def reset(self) -> None:
        self.policy.reset()

    def act(self, frames: dict[str, np.ndarray], speed: float, command: int) -> tuple[float, float]:
        torch = self.torch
        observation = {
            f"observation.images.{c}": torch.from_numpy(frames[c]).permute(2, 0, 1)[None].float() / 255.0
            for c in self.cameras
        }
        observation["observation.state"] = torch.tensor([[speed, float(command)]], dtype=torch.float32)
        with torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(observation)))
        a = action.reshape(-1).float().cpu().numpy()
        return float(a[0]), float(a[1])


def run_episode(
    town: Town, task: str, route, weather_name: str, split: str, seed: int, driver, renderer, fps: int = 10
) -> Episode:
    dynamic = task == "navigation_dynamic"
    sim = Simulation(
        town,
        route,
        DYNAMIC_VEHICLES if dynamic else 0,
        seed=seed,
        fps=fps,
        pedestrians=DYNAMIC_PEDESTRIANS if dynamic else 0,
    )
    expert = Expert(route) if driver is None else None
    if renderer is not None:
        renderer.set_weather(weather(weather_name))
        driver.reset()
    counts = dict.fromkeys(INFRACTION_NAMES, 0)
    previous = dict.fromkeys(INFRACTION_NAMES, False)
    while True:
        if expert is not None:
            steering, throttle = expert.act(sim.ego, *sim.expert_inputs())
        else:
            renderer.set_traffic(sim.traffic.poses(), [c.color for c in sim.traffic.cars])
            renderer.set_pedestrians(sim.walkers.positions())
            s = sim.ego.state
            frames = renderer.render(s.x, s.y, s.yaw)
            steering, throttle = driver.act(frames, s.speed, sim.command)
        result = sim.step(steering, throttle)
        now = result.infractions.as_dict()
        for name in INFRACTION_NAMES:  # count onsets, not frames
            counts[name] += int(now[name] and not previous[name])
        previous = now
        if result.success or result.timed_out:
            break
    return Episode(
        task,
        weather_name,
        split,
        bool(result.success),
        route.length,
        sim.distance,
        sim.time,
        counts,
        np.array(sim.trajectory),
        route.path.points,
        sim.replans,
    )


def _row(group: list[Episode]) -> dict:
    km = sum(e.distance for e in group) / 1000.0
    counts = {n: sum(e.infractions[n] for e in group) for n in INFRACTION_NAMES}
    return {
        "episodes": len(group),
        "success_rate": 100.0 * float(np.mean([e.success for e in group])),
        "km_driven": km,
        "infractions": counts,
        # None: no infraction of that kind in `km_driven` km.
        "km_per_infraction": {n: (km / c if c else None) for n, c in counts.items()},
    }


def summarize(episodes: list[Episode]) -> dict:
    """{split: {task: row, ..., "all": row over every task}}."""
    out: dict = {}
    for split in sorted({e.split for e in episodes}):
        in_split = [e for e in episodes if e.split == split]
        out[split] = {
            task: _row([e for e in in_split if e.task == task])
            for task in TASKS
            if any(e.task == task for e in in_split)
        }
        out[split]["all"] = _row(in_split)
    return out


def table(summary: dict) -> str:
    names = list(INFRACTION_NAMES)
    head = f"{'weather':<8} {'task':<20} {'success':>8} {'km':>7} " + " ".join(f"{n:>20}" for n in names)
    lines = [head, "-" * len(head)]
    for split, tasks in summary.items():
        for task, r in tasks.items():
            cells = []
            for n in names:
                v = r["km_per_infraction"][n]
                cells.append(f"{'>' + format(r['km_driven'], '.2f') if v is None else format(v, '.3f'):>20}")
            lines.append(
                f"{split:<8} {task:<20} {r['success_rate']:>7.1f}% {r['km_driven']:>7.2f} " + " ".join(cells)
            )
    lines.append("(km per infraction; '>x': none in x km)")
    return "\n".join(lines)


def draw_map(town: Town, episodes: list[Episode], path: Path) -> None:
    """One top-down panel per task: planned routes (thin), driven paths (thick), start (white)
    and goal (green: reached, red: missed)."""
    from PIL import Image, ImageDraw

    base = map_image(town)
    tasks = [t for t in TASKS if any(e.task == t for e in episodes)]
    panels = []
    for task in tasks:
        image = base.copy()
        color = TASK_COLORS[task]
        group = [e for e in episodes if e.task == task]
        for e in group:
            draw_polyline(image, to_pixels(town, e.planned[::4]), tuple(int(c * 0.5 + 127) for c in color), 1)
        for e in group:
            draw_polyline(image, to_pixels(town, e.trajectory[::2]), color, 3)
        for e in group:
            draw_disc(image, to_pixels(town, e.planned[:1])[0], 3, (255, 255, 255))
            draw_disc(image, to_pixels(town, e.planned[-1:])[0], 4, (0, 200, 0) if e.success else (230, 0, 0))
        panel = Image.fromarray(image)
        success = 100.0 * np.mean([e.success for e in group])
        ImageDraw.Draw(panel).text(
            (8, 6), f"{town.name} {task}: {success:.0f}% of {len(group)}", fill=(0, 0, 0)
        )
        panels.append(np.asarray(panel))
    columns = 2 if len(panels) > 1 else 1
    rows = -(-len(panels) // columns)
    h, w = base.shape[:2]
    mosaic = np.full((rows * h, columns * w, 3), 255, dtype=np.uint8)
    for k, panel in enumerate(panels):
        r, c = divmod(k, columns)
        mosaic[r * h : (r + 1) * h, c * w : (c + 1) * w] = panel
    save_png(mosaic, path)


def benchmark_plan(
    town: Town, tasks: tuple[str, ...], episodes_per_task: int, seed: int, splits: tuple[str, ...]
) -> list[tuple]:
    """(task, route, weather, split, episode seed) per episode. Start-goal pairs depend only on the
    seed, the town and the task (not on which other tasks are asked for), so every agent drives
    the same ones."""
    plan = []
    for task in tasks:
        rng = np.random.default_rng([seed, TASKS.index(task)])
        routes = [task_route(town, task, rng) for _ in range(episodes_per_task)]
        for split in splits:
            names = weather_names(split)
            for k, route in enumerate(routes):
                plan.append((task, route, names[k % len(names)], split, seed * 100_003 + k))
    return plan


def benchmark(
    town_name: str,
    driver=None,
    episodes_per_task: int = 25,
    seed: int = 0,
    splits: tuple[str, ...] = ("train", "test"),
    tasks: tuple[str, ...] = TASKS,
    town_overrides: dict | None = None,
) -> list[Episode]:
    town = make_town(town_name, **(town_overrides or {}))
    renderer = None
    if driver is not None:
        from lerobot_cil.sim.render import TownRenderer

        renderer = TownRenderer(town, tuple(driver.cameras))
    plan = benchmark_plan(town, tasks, episodes_per_task, seed, splits)
    episodes = []
    for task, route, weather_name, split, episode_seed in tqdm(
        plan, desc=f"Benchmark {town_name}", unit="episode"
    ):
        episodes.append(run_episode(town, task, route, weather_name, split, episode_seed, driver, renderer))
    if renderer is not None:
        renderer.close()
    return episodes


def episode_record(e: Episode) -> dict:
    """One episode as it goes into the results JSON."""
    return {
        "task": e.task,
        "weather": e.weather,
        "split": e.split,
        "success": e.success,
        "route_length_m": e.route_length,
        "distance_m": e.distance,
        "time_s": e.time,
        "infractions": e.infractions,
        "replans": e.replans,
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lerobot-cil benchmark", description=__doc__.split("\n")[0])
    parser.add_argument("--town", default="town1", help=f"one of {', '.join(TOWNS)}")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy.path", dest="policy_path", help="a LeRobot pretrained_model directory")
    who.add_argument("--expert", action="store_true", help="drive with the scripted expert")
    parser.add_argument("--policy.device", dest="device", default="cpu")
    parser.add_argument("--episodes_per_task", type=int, default=25)
    parser.add_argument("--weathers", default="train,test", help="weather splits: train, test or both")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default="results.json")
    parser.add_argument("--map", default=None, help="top-down map image (default: OUTPUT with .png)")
    args = parser.parse_args(argv)
    if args.town not in TOWNS:
        parser.error(f"unknown --town={args.town}; choose from {', '.join(TOWNS)}")
    if args.episodes_per_task < 1:
        parser.error("--episodes_per_task must be >= 1")
    args.split_list = tuple(s.strip() for s in args.weathers.split(",") if s.strip())
    if not args.split_list or any(s not in ("train", "test") for s in args.split_list):
        parser.error("--weathers must list train and/or test")
    args.task_list = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    bad = [t for t in args.task_list if t not in TASKS]
    if bad or not args.task_list:
        parser.error(f"unknown --tasks {bad}; choose from {', '.join(TASKS)}")
    if args.policy_path and not Path(args.policy_path).is_dir():
        parser.error(f"--policy.path={args.policy_path} is not a directory")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    driver = None if args.expert else PolicyDriver(args.policy_path, args.device)
    episodes = benchmark(
        args.town, driver, args.episodes_per_task, args.seed, args.split_list, args.task_list
    )
    summary = summarize(episodes)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    map_path = Path(args.map) if args.map else output.with_suffix(".png")
    result = {
        "town": args.town,
        "agent": "expert" if args.expert else str(args.policy_path),
        "episodes_per_task": args.episodes_per_task,
        "seed": args.seed,
        "results": summary,
        "map": str(map_path),
        "episodes": [episode_record(e) for e in episodes],
    }
    output.write_text(json.dumps(result, indent=2))
    draw_map(make_town(args.town), episodes, map_path)
    print(table(summary))
    print(f"results: {output}  map: {map_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
