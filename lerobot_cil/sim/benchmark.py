"""`lerobot-cil benchmark`: the CoRL2017 driving benchmark in the simulator's towns.

    lerobot-cil benchmark --town=town2 --policy.path=outputs/train/.../pretrained_model \
        --episodes_per_task=25 --output_file=results.json
    lerobot-cil benchmark --town=town1 --expert=true

The protocol is CoRL2017's (Dosovitskiy et al., 2017). Tasks: straight, one turn, navigation, and
navigation with dynamic obstacles on the navigation poses (see `tasks.py` for the definitions).
`--episodes_per_task` start-goal poses per task, fixed by `--seed` and the same for every agent;
every pose is driven under every weather of each split (training: 4 weathers; test: the 2 held
out), with the same traffic. An episode succeeds when the car gets within 2 m of the goal before
the timeout (route length at 10 km/h plus 10 s); leaving the map ends it as a failure, and so,
with `--end_when_blocked_s=S`, does standing still for S seconds after a collision (every record
lists such `stalls` either way, so the rule can be checked against outcomes). `--weather_plan=
rotated` drives each pose under one weather of each split instead of all of them. Reported:
success % per task, per weather and pooled, and km driven per infraction (collision with a
vehicle / pedestrian / static object, opposite lane, sidewalk), counted as onsets with 2 s of
hysteresis; as a table, a JSON file (one record per episode) and a top-down map of the routes.
Policies drive with float32 batch-1 inference unless `--policy.inference_dtype` says otherwise.

`--poses=validation` drives other start-goal poses of the same tasks, none the same pose as a
benchmark pose of this seed, each once under the weathers in turn: make model and recipe choices
on those (as `lerobot-cil reproduce` picks its checkpoints), and keep the benchmark for the end.
"""

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
from tqdm import tqdm

from lerobot_cil.cli import comma_list, parse_config
from lerobot_cil.runtime.machine import available_cores
from lerobot_cil.runtime.processes import set_torch_threads, threads_per_worker, worker_pool
from lerobot_cil.sim.blocked import RECORD_MIN_S
from lerobot_cil.sim.infractions import INFRACTION_NAMES
from lerobot_cil.sim.planner import Route
from lerobot_cil.sim.tasks import TASKS, pose_set, task_poses, task_traffic
from lerobot_cil.sim.topdown import draw_disc, draw_polyline, map_image, save_png, to_pixels
from lerobot_cil.sim.town import TOWNS, Town, make_town
from lerobot_cil.sim.weather import TEST_WEATHERS, TRAIN_WEATHERS, split_of, weather, weather_names
from lerobot_cil.sim.world import SIMULATOR_VERSION, Simulation

log = logging.getLogger(__name__)

TASK_COLORS = {
    "straight": (40, 120, 255),
    "one_turn": (255, 160, 0),
    "navigation": (160, 60, 220),
    "navigation_dynamic": (0, 170, 170),
}


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    route: Route
    route_id: str  # the same for the same start-goal pose under every weather (and both navigation tasks)
    weather: str
    split: str
    seed: int  # traffic and pedestrians; the same for a pose under every weather


@dataclass
class Episode:
    spec: EpisodeSpec
    success: bool
    end: str  # goal, timeout or off_map
    distance: float
    time: float
    infractions: dict[str, int]
    trajectory: np.ndarray
    replans: int
    # commands, intersections, pedestrians_crossed_ahead, and gave_way: times a driver that does
    # not yield took an intersection the ego car had claimed
    log: dict = field(default_factory=dict)

    @property
    def task(self) -> str:
        return self.spec.task

    def record(self) -> dict:
        """The episode as it goes into the results JSON."""
        s = self.spec
        return {
            "task": s.task,
            "weather": s.weather,
            "split": s.split,
            "route_id": s.route_id,
            "success": self.success,
            "end": self.end,
            "route_length_m": s.route.length,
            "distance_m": self.distance,
            "time_s": self.time,
            "infractions": self.infractions,
            "replans": self.replans,
            **self.log,
        }


POSE_SETS = ("benchmark", "validation")
# all: every pose under every weather of each split (CoRL2017's protocol); rotated: every pose
# under one weather of each split, the weathers taken in turn from pose to pose, so that a
# benchmark of the same cost drives many more places (outcomes depend on the pose far more than
# on the weather: most poses of a run are all-or-nothing across their weathers).
WEATHER_PLANS = ("all", "rotated")
# The most poses per set any reproduction benchmarks (the `full` profile's 50): validation poses
# are drawn apart from the first this many benchmark poses of the same seed (or all there are),
# which include every benchmark of up to that many poses (the draws come in the same order).
BENCHMARK_POSE_POOL = 50
VALIDATION_STREAM = 1  # the validation poses' own random stream, beside the benchmark's


def task_pose_sets(
    town: Town, tasks: tuple[str, ...], episodes_per_task: int, seed: int, poses: str = "benchmark"
) -> dict[str, list[Route]]:
    """The start-goal poses of each pose set the tasks need. A task's poses depend only on the
    seed, the town and the pose set (not on which other tasks are asked for), so every agent
    drives the same ones. `poses="validation"`: others, from their own random stream, none the
    same pose as any benchmark pose of this seed: what model choices are made on, so that the
    benchmark stays a test."""
    if poses not in POSE_SETS:
        raise ValueError(f"poses must be one of {', '.join(POSE_SETS)}, got {poses!r}")
    sets: dict[str, list[Route]] = {}
    for task in tasks:
        key = pose_set(task)
        if key in sets:
            continue
        if poses == "benchmark":
            sets[key] = task_poses(
                town, key, episodes_per_task, np.random.default_rng([seed, TASKS.index(key)])
            )
        else:
            pool_rng = np.random.default_rng([seed, TASKS.index(key)])
            test = task_poses(town, key, BENCHMARK_POSE_POOL, pool_rng, at_most=True)
            rng = np.random.default_rng([seed, TASKS.index(key), VALIDATION_STREAM])
            sets[key] = task_poses(town, key, episodes_per_task, rng, avoid=tuple(test))
    return sets


def benchmark_plan(
    town: Town,
    tasks: tuple[str, ...],
    episodes_per_task: int,
    seed: int,
    splits: tuple[str, ...],
    poses: str = "benchmark",
    weather_plan: str = "all",
) -> list[EpisodeSpec]:
    """Every episode of the benchmark, or of the validation (`poses`). In the benchmark, as in
    CoRL2017, every pose is driven under every weather, the weathers the outer loop, and
    navigation_dynamic reuses the navigation poses; `weather_plan="rotated"` drives each pose once
    under each split instead (`WEATHER_PLANS`). In the validation every pose is driven once,
    under the weathers in turn: as many poses as a benchmark of the same cost has episodes,
    because what a model choice needs is many places, not one place under many skies."""
    if weather_plan not in WEATHER_PLANS:
        raise ValueError(f"weather_plan must be one of {', '.join(WEATHER_PLANS)}, got {weather_plan!r}")
    sets = task_pose_sets(town, tasks, episodes_per_task, seed, poses)
    # Each weather once, even if two entries name it ("train,clear_noon").
    weathers = list(dict.fromkeys(w for split in splits for w in weather_names(split)))
    plan = []
    if poses == "validation":
        for task in tasks:
            for k, route in enumerate(sets[pose_set(task)]):
                name = weathers[(k + TASKS.index(task)) % len(weathers)]
                route_id = f"val-{pose_set(task)}-{k:03d}"
                plan.append(EpisodeSpec(task, route, route_id, name, split_of(name), seed * 100_003 + k))
        return plan
    if weather_plan == "rotated":
        # Split by split (a weather named twice is driven once), so that a town's episodes of one
        # split are contiguous. A pose of navigation_dynamic has its navigation pose's weathers:
        # the two tasks differ only by the traffic. The second split turns once more every time
        # the first has gone round, so every pairing of a training and a held-out weather occurs
        # (k: 0-7 gives the 8 pairs of 4 and 2), not half of them.
        used: set[str] = set()
        groups = []  # the weathers of each split, none twice
        for split in splits:
            names = [w for w in dict.fromkeys(weather_names(split)) if w not in used]
            used.update(names)
            if names:
                groups.append(names)
        for j, names in enumerate(groups):
            for task in tasks:
                key = pose_set(task)
                for k, route in enumerate(sets[key]):
                    turn = k + TASKS.index(key)
                    name = names[(turn + (turn // len(groups[0]) if j else 0)) % len(names)]
                    seed_k = seed * 100_003 + k
                    plan.append(EpisodeSpec(task, route, f"{key}-{k:03d}", name, split_of(name), seed_k))
        return plan
    for weather_name in weathers:
        for task in tasks:
            for k, route in enumerate(sets[pose_set(task)]):
                route_id = f"{pose_set(task)}-{k:03d}"
                seed_k = seed * 100_003 + k
                plan.append(EpisodeSpec(task, route, route_id, weather_name, split_of(weather_name), seed_k))
    return plan


def run_episode(
    town: Town,
    spec: EpisodeSpec,
    agent,
    renderer=None,
    fps: int = 10,
    end_when_blocked_s: float | None = None,
) -> Episode:
    """Drives one episode with `agent` (see agents.py); `renderer` only for agents with cameras.
    `end_when_blocked_s`: end it, failed, once the car has stood still that long since a
    collision (blocked.py); None: a stuck car waits for the timeout."""
    vehicles, pedestrians = task_traffic(town, spec.task)
    if renderer is not None:
        renderer.set_weather(weather(spec.weather))
    sim = Simulation(
        town,
        spec.route,
        vehicles,
        seed=spec.seed,
        fps=fps,
        pedestrians=pedestrians,
        renderer=renderer,
        end_when_blocked_s=end_when_blocked_s,
    )
    agent.reset(sim)
    while True:
        result = sim.step(*agent.act(sim))
        if result.done:
            break
    return Episode(
        spec,
        bool(result.success),
        str(result.end),
        sim.distance,
        sim.time,
        dict(sim.counter.counts),
        np.array(sim.trajectory),
        sim.replans,
        {**sim.log.record(), "gave_way": sim.traffic.taken_from_ego, "stalls": sim.stalls.stalls},
    )


def benchmark(
    town_name: str,
    agent,
    episodes_per_task: int = 25,
    seed: int = 0,
    splits: tuple[str, ...] = ("train", "test"),
    tasks: tuple[str, ...] = TASKS,
    fps: int = 10,
    town_overrides: dict | None = None,
    route_transform=None,
    desc: str | None = None,
    workers: int = 1,
    poses: str = "benchmark",
    weather_plan: str = "all",
    end_when_blocked_s: float | None = None,
) -> list[Episode]:
    """Every episode of the plan, driven by `agent`, in plan order; `route_transform(town, route)`
    may shorten the routes (the tiny reproduction profile); `weather_plan` as `benchmark_plan`,
    `end_when_blocked_s` as `run_episode`. With `workers` > 1 the episodes are
    shared out among that many processes, each with its own copy of the agent (built from
    `agent.recipe`), its own renderer and its share of the cores: an episode depends only on its
    spec and the agent, so the expert's records are the same for any number of workers."""
    from dataclasses import replace

    town = make_town(town_name, **(town_overrides or {}))
    plan = benchmark_plan(town, tasks, episodes_per_task, seed, splits, poses, weather_plan)
    if route_transform is not None:
        plan = [replace(spec, route=route_transform(town, spec.route)) for spec in plan]
    bar = tqdm(total=len(plan), desc=desc or f"Benchmark {town_name}", unit="episode")
    try:
        if workers > 1 and len(plan) > 1:
            return _in_workers(
                min(workers, len(plan)),
                town_name,
                town_overrides,
                agent,
                (fps, end_when_blocked_s),
                plan,
                bar,
            )
        renderer = _renderer(town, agent)
        try:
            episodes = []
            for spec in plan:
                episodes.append(run_episode(town, spec, agent, renderer, fps, end_when_blocked_s))
                bar.update()
            return episodes
        finally:
            if renderer is not None:
                renderer.close()
    finally:
        bar.close()


def _renderer(town: Town, agent):
    if not agent.cameras:
        return None
    from lerobot_cil.sim.render import TownRenderer

    return TownRenderer(town, tuple(agent.cameras))


_worker: dict = {}  # in a benchmark worker process: its town, agent, renderer and episode settings


def _start_worker(
    threads: int, town_name: str, town_overrides: dict | None, recipe: tuple, episode: tuple
) -> None:
    set_torch_threads(threads)  # before the agent is built: onnxruntime takes torch's thread count
    _worker.update(town_name=town_name, town_overrides=town_overrides, recipe=recipe, episode=episode)


def _worker_episode(spec: EpisodeSpec) -> Episode:
    w = _worker
    if "agent" not in w:  # built by the first episode, so that a failure to build it is its error
        build, args = w["recipe"]
        w["town"] = make_town(w["town_name"], **(w["town_overrides"] or {}))
        w["agent"] = build(*args)
        w["renderer"] = _renderer(w["town"], w["agent"])
    return run_episode(w["town"], spec, w["agent"], w["renderer"], *w["episode"])


def _in_workers(workers, town_name, town_overrides, agent, episode, plan, bar) -> list[Episode]:
    """`episode`: run_episode's (fps, end_when_blocked_s)."""
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    recipe = getattr(agent, "recipe", None)
    if recipe is None or recipe[0] is not type(agent):  # a subclass must say how to build itself
        raise ValueError(
            f"{type(agent).__name__} has no recipe to build it in a worker process: use workers=1"
        )
    if workers > available_cores():
        log.warning("benchmark: %d workers on %d cores; they will take turns", workers, available_cores())
    initargs = (threads_per_worker(workers), town_name, town_overrides, recipe, episode)
    try:
        with worker_pool(workers, _start_worker, initargs) as pool:
            futures = [pool.submit(_worker_episode, spec) for spec in plan]
            for future in as_completed(futures):
                future.result()  # the first failure stops the benchmark: no partial results
                bar.update()
            return [future.result() for future in futures]
    except BrokenProcessPool as e:
        raise RuntimeError(
            f"a benchmark worker process died or could not start ({e}); no results were written"
        ) from e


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


def _by_task(group: list[Episode]) -> dict:
    out = {
        task: _row([e for e in group if e.task == task])
        for task in TASKS
        if any(e.task == task for e in group)
    }
    out["all"] = _row(group)
    return out


def summarize(episodes: list[Episode]) -> dict:
    """{split: {task: row, ..., "all": row}, "weathers": {weather: {task: row, ..., "all": row}},
    "pooled": row over every episode}."""
    out: dict = {}
    for split in dict.fromkeys(e.spec.split for e in episodes):
        out[split] = _by_task([e for e in episodes if e.spec.split == split])
    out["weathers"] = {
        w: _by_task([e for e in episodes if e.spec.weather == w])
        for w in dict.fromkeys(e.spec.weather for e in episodes)
    }
    out["pooled"] = _row(episodes)
    return out


def table(summary: dict) -> str:
    names = list(INFRACTION_NAMES)
    head = f"{'weathers':<14} {'task':<20} {'success':>8} {'km':>7} " + " ".join(f"{n:>20}" for n in names)
    lines = [head, "-" * len(head)]

    def line(label: str, task: str, r: dict) -> str:
        cells = []
        for n in names:
            v = r["km_per_infraction"][n]
            cells.append(f"{'>' + format(r['km_driven'], '.2f') if v is None else format(v, '.3f'):>20}")
        return f"{label:<14} {task:<20} {r['success_rate']:>7.1f}% {r['km_driven']:>7.2f} " + " ".join(cells)

    for split, tasks in summary.items():
        if split in ("weathers", "pooled"):
            continue
        lines += [line(split, task, r) for task, r in tasks.items()]
    lines += [line(w, "all", tasks["all"]) for w, tasks in summary["weathers"].items()]
    lines.append(line("pooled", "all", summary["pooled"]))
    lines.append("(km per infraction; '>x': none in x km)")
    return "\n".join(lines)


def draw_map(town: Town, episodes: list[Episode], path: Path) -> None:
    """One top-down panel per task: planned routes (thin), driven paths (thick), start (white)
    and goal (green: reached under every weather, red: missed under some)."""
    from PIL import Image, ImageDraw

    base = map_image(town)
    tasks = [t for t in TASKS if any(e.task == t for e in episodes)]
    panels = []
    for task in tasks:
        image = base.copy()
        color = TASK_COLORS[task]
        group = [e for e in episodes if e.task == task]
        for e in group:
            draw_polyline(
                image,
                to_pixels(town, e.spec.route.path.points[::4]),
                tuple(int(c * 0.5 + 127) for c in color),
                1,
            )
        for e in group:
            draw_polyline(image, to_pixels(town, e.trajectory[::2]), color, 3)
        for e in group:
            reached = all(o.success for o in group if o.spec.route_id == e.spec.route_id)
            draw_disc(image, to_pixels(town, e.spec.route.path.points[:1])[0], 3, (255, 255, 255))
            draw_disc(
                image, to_pixels(town, e.spec.route.goal[None])[0], 4, (0, 200, 0) if reached else (230, 0, 0)
            )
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


def write_results(
    output: Path, town: Town, settings: dict, episodes: list[Episode], episode_fields: dict | None = None
) -> dict:
    """The results JSON (written whole or not at all) and the map next to it (OUTPUT with .png).
    `settings`: everything that decides the numbers, kept under "settings" so that a resumed
    run can tell whether these results still answer its question; `episode_fields`: added to
    every episode's record."""
    output.parent.mkdir(parents=True, exist_ok=True)
    map_path = output.with_suffix(".png")
    result = {
        "settings": settings,
        "results": summarize(episodes),
        "map": str(map_path),
        "episodes": [{**e.record(), **(episode_fields or {})} for e in episodes],
    }
    draw_map(town, episodes, map_path)
    partial = output.with_name(f"{output.name}.{os.getpid()}.partial")
    partial.write_text(json.dumps(result, indent=2))
    partial.replace(output)
    return result


def run(
    output: Path,
    town_name: str,
    agent,
    episodes_per_task: int,
    seed: int,
    splits: tuple[str, ...],
    tasks: tuple[str, ...],
    fps: int = 10,
    route_transform=None,
    extra_settings: dict | None = None,
    desc: str | None = None,
    workers: int = 1,
    poses: str = "benchmark",
    weather_plan: str = "all",
    end_when_blocked_s: float | None = None,
    episode_fields: dict | None = None,
) -> dict:
    """Benchmarks `agent` (in `workers` processes) and writes OUTPUT (JSON) and its map: what
    `lerobot-cil benchmark` and `lerobot-cil reproduce` both do. `episode_fields` go into every
    episode record (reproduce: the training seed and the checkpoint's validation score)."""
    settings = {
        "town": town_name,
        "agent": agent.name,
        "episodes_per_task": episodes_per_task,
        "seed": seed,
        "poses": poses,
        "tasks": list(tasks),
        "weathers": list(splits),
        "fps": fps,
        "weather_plan": weather_plan,
        "end_when_blocked_s": end_when_blocked_s,
        "simulator_version": SIMULATOR_VERSION,
        **agent.settings,
        **(extra_settings or {}),
    }
    episodes = benchmark(
        town_name,
        agent,
        episodes_per_task,
        seed,
        splits,
        tasks,
        fps,
        None,
        route_transform,
        desc,
        workers,
        poses,
        weather_plan,
        end_when_blocked_s,
    )
    return write_results(output, make_town(town_name), settings, episodes, episode_fields)


# The policy config's inference_dtype values (auto: float32 on a CPU, the training precision on a
# GPU), and checkpoint: whatever the checkpoint's config says.
INFERENCE_DTYPES = ("auto", "float32", "bfloat16", "checkpoint")
INFERENCE_BACKENDS = ("torch", "onnxruntime")


@dataclass
class BenchmarkPolicyConfig:
    """`--policy.*`: the trained policy that drives (unless `--expert=true`)."""

    # A LeRobot pretrained_model directory (e.g. outputs/train/<run>/checkpoints/last/pretrained_model).
    path: str = ""
    # The device the policy runs on (cpu, cuda, ...).
    device: str = "cpu"
    # Inference precision, as the policy's own inference_dtype (auto, float32, bfloat16), or
    # checkpoint (as the checkpoint says). float32 by default, so that results compare across
    # devices. Not the training precision that lerobot-train's --policy.dtype sets.
    inference_dtype: str = "float32"
    # What runs the network: torch, or onnxruntime (a float32 ONNX graph exported at load).
    inference_backend: str = "torch"
    # With onnxruntime: a `lerobot-cil export` folder to drive instead of exporting at load (an
    # int8 export, say).
    onnx_path: str | None = None

    def __post_init__(self) -> None:
        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"unknown --policy.inference_dtype={self.inference_dtype}; choose from {', '.join(INFERENCE_DTYPES)}"
            )
        if self.inference_backend not in INFERENCE_BACKENDS:
            raise ValueError(
                f"unknown --policy.inference_backend={self.inference_backend}; "
                f"choose from {', '.join(INFERENCE_BACKENDS)}"
            )
        if self.inference_backend == "onnxruntime" and self.inference_dtype != "float32":
            raise ValueError(
                "--policy.inference_backend=onnxruntime runs the float32 graph: use --policy.inference_dtype=float32"
            )
        if self.onnx_path is not None and self.inference_backend != "onnxruntime":
            raise ValueError(
                "--policy.onnx_path is driven by onnxruntime: add --policy.inference_backend=onnxruntime"
            )


@dataclass
class BenchmarkConfig:
    """CoRL2017-style driving benchmark in cil_town (a policy or --expert)."""

    RENAMED: ClassVar[dict[str, str]] = {
        "policy.dtype": "policy.inference_dtype",
        "output": "output_file",
    }

    policy: BenchmarkPolicyConfig = field(default_factory=BenchmarkPolicyConfig)
    # Drive with the scripted expert instead of a policy (give this or --policy.path).
    expert: bool = False
    # One of town1, town2.
    town: str = "town1"
    # Start-goal poses per task.
    episodes_per_task: int = 25
    # Comma list of weather splits (train: the 4 training weathers, test: the 2 held out) or single
    # weathers by name.
    weathers: str = "train,test"
    # Comma list of tasks, from straight, one_turn, navigation, navigation_dynamic.
    tasks: str = ",".join(TASKS)
    # Fixes the start-goal poses (the same for every agent) and the traffic.
    seed: int = 0
    # benchmark: the test poses; validation: others, none the same as a benchmark pose of this seed,
    # each driven once under the weathers in turn (make model choices on these).
    poses: str = "benchmark"
    # all: every pose under every weather of each split (CoRL2017); rotated: every pose under one
    # weather of each split, taken in turn from pose to pose (more places for the same cost).
    weather_plan: str = "all"
    # End an episode, failed, once the car has stood still (within 1 m) this many seconds since a
    # collision, as the CARLA leaderboard's "agent blocked"; 0: only the timeout ends it.
    end_when_blocked_s: float = 0.0
    # Processes that drive episodes at once, each with its share of the cores (e.g. one per core).
    workers: int = 1
    # The results JSON; the map goes next to it (.png).
    output_file: str = "results.json"

    def __post_init__(self) -> None:
        if self.policy.path and self.expert:
            raise ValueError("--policy.path and --expert=true exclude each other: give one")
        if not (self.policy.path or self.expert):
            raise ValueError("give --policy.path=<pretrained_model> or --expert=true")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.town not in TOWNS:
            raise ValueError(f"unknown --town={self.town}; choose from {', '.join(TOWNS)}")
        if self.episodes_per_task < 1:
            raise ValueError("--episodes_per_task must be >= 1")
        known = ("train", "test", *TRAIN_WEATHERS, *TEST_WEATHERS)
        if not self.split_list or any(s not in known for s in self.split_list):
            raise ValueError(f"--weathers must list train, test or weathers by name ({', '.join(known[2:])})")
        bad = [t for t in self.task_list if t not in TASKS]
        if bad or not self.task_list:
            raise ValueError(f"unknown --tasks {bad}; choose from {', '.join(TASKS)}")
        if self.weather_plan not in WEATHER_PLANS:
            raise ValueError(
                f"unknown --weather_plan={self.weather_plan}; choose from {', '.join(WEATHER_PLANS)}"
            )
        if self.end_when_blocked_s != 0 and self.end_when_blocked_s < RECORD_MIN_S:
            raise ValueError(
                f"--end_when_blocked_s must be 0 (off) or at least {RECORD_MIN_S:g} s, got {self.end_when_blocked_s}"
            )
        if self.poses not in POSE_SETS:
            raise ValueError(f"unknown --poses={self.poses}; choose from {', '.join(POSE_SETS)}")
        if self.policy.path and not (Path(self.policy.path) / "config.json").is_file():
            raise ValueError(
                f"--policy.path={self.policy.path} is not a LeRobot pretrained_model directory (no config.json); "
                "pass e.g. outputs/train/<run>/checkpoints/last/pretrained_model"
            )

    @property
    def split_list(self) -> tuple[str, ...]:
        return tuple(comma_list(self.weathers))

    @property
    def task_list(self) -> tuple[str, ...]:
        return tuple(comma_list(self.tasks))


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(BenchmarkConfig, argv, "benchmark")
    from lerobot_cil.sim.agents import ExpertAgent, PolicyAgent

    if cfg.expert:
        agent = ExpertAgent()
    else:
        p = cfg.policy
        dtype = None if p.inference_dtype == "checkpoint" else p.inference_dtype
        agent = PolicyAgent(p.path, p.device, dtype, p.inference_backend, p.onnx_path)
    output = Path(cfg.output_file)
    result = run(
        output,
        cfg.town,
        agent,
        cfg.episodes_per_task,
        cfg.seed,
        cfg.split_list,
        cfg.task_list,
        workers=cfg.workers,
        poses=cfg.poses,
        weather_plan=cfg.weather_plan,
        end_when_blocked_s=cfg.end_when_blocked_s or None,
    )
    print(table(result["results"]))
    print(f"results: {output}  map: {result['map']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
