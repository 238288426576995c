"""`lerobot-cil reproduce`: the paper's Table 1 in `cil_town`, from data collection to the table.

    lerobot-cil reproduce --profile=quick --output_dir=outputs/reproduce_quick
    lerobot-cil reproduce --profile=standard --output_dir=outputs/reproduce_standard
    lerobot-cil reproduce --profile=full --output_dir=outputs/reproduce [--rows=branched,no_noise]

Stages, each skipped when its output is already there and was made with the same settings (so a
stopped run resumes, and a changed setting re-runs the stages it changes, never reporting stale
numbers; the settings are kept next to each output in `<output>.key.json` or, for benchmarks,
under "settings" in the JSON):

1. collect the training datasets of `recipes/collect.json` in town1 under the training weathers
   (`DIR/data/<name>`, written under a temporary name and renamed when complete);
2. train every row with the stock `lerobot-train` console script in a subprocess:
   `--config_path=recipes/<row>.json` plus the profile's steps, batch size and dataset root
   (`DIR/train/<row>`, log in `DIR/train/<row>.log`; a stopped row resumes from its last
   checkpoint with the stock `lerobot-train --resume=true`, or starts again if it has none);
3. benchmark every row, and the scripted expert as the ceiling, in town1 and town2 on the same
   start-goal poses, each under every weather of the profile's splits, through the same function
   as `lerobot-cil benchmark` (`DIR/bench/<row>/<town>.json` in its layout, with a map of the
   routes driven next to it), `--benchmark.workers` (town, agent) benchmarks at a time in
   processes of their own;
4. write `DIR/table.md` (Table-1-style, next to the paper's numbers), `DIR/results.json`,
   `DIR/success.png`, `DIR/training.png` and `DIR/map.png` (routes driven by the branched model).

Profiles (sizes in `PROFILES`; the arithmetic behind `quick` is in the comment above it):

- `tiny`: seconds per row (12 frames, 2 steps, one 10 m route per town under the 4 training
  weathers, driven at 2 fps); checks that the pipeline runs, says nothing about driving.
- `quick`: a 2-core CPU in about an hour; far below the paper's scale (5 k frames, 900 steps of
  batch 32 with lighter dropout, 4 straight and 4 one-turn poses per town, each under the 4
  training weathers), so expect the ordering of the rows to be noisy.
- `standard`: the experiment for a 2-core CPU, about 3.3 hours (sized by the arithmetic above
  it; recipes/RESULTS.md has the runs): 3 x 81 k frames of junction routes (at least 150 left,
  straight and right traversals each), 1,500 steps of batch 32 per run, `branched` and
  `command_input` with 3 training seeds each, every 500th step's checkpoint validated on 18
  validation poses, 10 poses per task (straight, one_turn, navigation, navigation_dynamic) and
  town, each under one training and one held-out weather: 80 episodes per run and town, 30 poses
  per town for the pose-level tests of the paper's claims; a car stopped by a collision ends its
  episode after 10 s.
- `full`: the paper's scale, for a GPU machine: 3 x 72 k frames (the paper's 2 h at 10 fps: 60
  junction-route episodes of 1,200 frames, which such routes fill), 7 x 100 k steps of batch
  120, every 10 k-step checkpoint validated on 20 navigation poses with traffic, 50 navigation
  poses with traffic per town and row under the 4 training weathers. Duration,
  from the figures measured on a 2-core CPU: collection 3 x 72 k frames at ~70 frames/s ≈ 50 min;
  benchmark 7 policies x 2 towns x 200 episodes of ~500 (reached) to ~1300 (timed out) steps at
  ~100 steps/s (rendering is on the CPU; the quick run's routes without traffic went at ~150)
  ≈ 4 to 10 h; training 7 x 100 k steps at the GPU's step rate (at 10 steps/s, 20 h; measure
  yours with `lerobot-cil throughput`). A day or more in total. Rows can train on several GPUs at
  once with `--rows` (one process per GPU, same `--output_dir`) once a first run has collected the
  data.
"""

import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from tqdm import tqdm

from lerobot_cil.cli import comma_list, parse_config, required
from lerobot_cil.experiments.recipes import (
    RECIPES,
    dataset_of,
    recipe,
    row_of,
    run_names,
    seed_index,
    training_seed,
)
from lerobot_cil.runtime.machine import available_cores
from lerobot_cil.runtime.processes import set_torch_threads, threads_per_worker, worker_pool
from lerobot_cil.training.lerobot_train import lerobot_train_script
from lerobot_cil.training.train_log import next_logged_step, parse_loss_line, run_marker

log = logging.getLogger("lerobot_cil.experiments.reproduce")

# The rows of the paper's Table 1, in its order; each has recipes/<row>.json.
ROWS = (
    "non_conditional",
    "goal_conditional",
    "branched",
    "command_input",
    "no_noise",
    "no_augmentation",
    "shallow",
)
TOWNS = ("town1", "town2")
EXPERT = "expert"


@dataclass(frozen=True)
class Profile:
    name: str
    rows: tuple[str, ...]  # default rows (--rows overrides)
    # collection (overrides recipes/collect.json)
    episodes: int
    max_steps: int  # frames per collected episode at most
    cameras: str
    video: bool
    vehicles: int | None  # None: the town's dynamic-task traffic (CoRL2017's density)
    pedestrians: int | None
    # training (overrides recipes/<row>.json)
    steps: int
    batch_size: int
    num_workers: int
    log_freq: int
    save_freq: int | None  # None: one checkpoint, at the end
    # benchmark
    tasks: tuple[str, ...]
    weathers: tuple[str, ...]  # weather splits in town1, the training town
    episodes_per_task: int
    short_route_m: float | None = None  # cut every route to its first metres (tiny only)
    bench_fps: int = 10  # control rate of the benchmark (the datasets' 10 fps but in tiny)
    bench_backend: str = "torch"  # what runs the network in the benchmark (float32 either way)
    train_args: tuple[str, ...] = field(default_factory=tuple)
    town2_weathers: tuple[str, ...] | None = None  # weather splits in town2; None: as in town1
    collect_workers: int = 1  # `lerobot-cil collect --workers` (the data do not depend on it)
    # validation: every checkpoint of a row drives these poses in town1 (none a benchmark pose,
    # each once, under the training weathers in turn); the benchmark drives the best one
    validation_tasks: tuple[str, ...] = ("straight", "one_turn", "navigation")
    validation_poses: int = 6  # per task
    # all: every benchmark pose under every weather of its splits; rotated: under one of each
    # (sim/benchmark.py WEATHER_PLANS)
    weather_plan: str = "all"
    # End a validation or benchmark episode, failed, once the car has stood still this long after
    # a collision (sim/blocked.py); None: stuck cars wait for the timeout.
    end_when_blocked_s: float | None = None
    # Rows trained with more than one training seed (row: seeds); every other row trains once.
    training_seeds: dict[str, int] = field(default_factory=dict)

    def splits(self, town: str) -> tuple[str, ...]:
        """The weather splits a town is benchmarked under."""
        return self.town2_weathers if town == "town2" and self.town2_weathers else self.weathers

    def runs(self, rows: tuple[str, ...]) -> tuple[str, ...]:
        """The training runs of `rows`: one per row and training seed (recipes.run_names)."""
        return run_names(rows, self.training_seeds)


# `quick` (2-core CPU, well under an hour), by arithmetic from figures measured on a quiet 2-core
# machine: collection runs at ~70 frames/s with 3 cameras, training at ~0.3 s per step of batch 32
# (bfloat16) plus ~20 s of start-up per run, the policy benchmark at ~150 steps/s in one process
# (measured before benchmarks ran 2 at a time: torch on one thread each, ~1.5x that).
# - data: 3 datasets (town1, the same plus goal columns, no noise) x 16 episodes x <= 300 frames
#   (routes are longer than 300 frames, so most are cut there) = <= 4 800 frames each, ~3.5 min;
# - training: 7 rows x 900 steps x 0.3 s = 32 min, plus 2.3 min of start-up; 900 x 32 = 29 k
#   samples, six passes over the data;
# - regularization: the paper's dropout (20 % after every conv layer, 50 % after every FC layer)
#   is made for 100 k+ steps. At 900 steps it keeps every row from learning to drive (measured:
#   the branched model reached 10 % in town1 with it, 65 % with the lighter dropout below, same
#   data, steps and routes), so `quick` trains every row with no conv dropout (as the authors'
#   released agent does) and 30 % after the FC layers;
# - benchmark: straight and one_turn (exactly one turn, at an intersection: the cheapest task
#   where the command matters; navigation routes here are ~330 m, timeout ~1 300 steps, too long),
#   4 poses each per town under the 4 training weathers (CoRL2017's protocol: every pose under
#   every weather), 32 episodes per town: ~3 s each, 7 rows x 2 towns x 32 x 3 s = 22 min at worst;
# total about an hour.
# `standard` (a quiet 2-core CPU; about 3.3 hours, over the 150 minutes it was meant for: see
# the last point), from rates measured on a quiet 2-core EPYC (AVX-512 BF16):
# - data: 3 datasets x 270 junction-route episodes x <= 300 frames (81 k frames each): the first
#   size with at least 150 traversals of each of left, straight and right (182 / 209 / 177 at
#   seed 0; 48 random routes held 26 / 30 / 49), written as PNG frames: lerobot-train at batch
#   32 read them at ~160 samples/s against ~60 from AV1 video through PyAV (no system FFmpeg),
#   side by side on the same 1,761 frames; collection 835 s a dataset in two processes: ~42 min;
# - training: every run 1,500 steps of batch 32 (48 k samples, 0.6 passes), the same dropout as
#   quick (chosen on quick's runs, before any standard benchmark), bfloat16 compiled: 457 s a run
#   measured, start-up included. `branched` and `command_input` (the paper's leading comparison)
#   train with 3 seeds each, the other rows once: 11 runs, ~84 min;
# - validation: every 500th step's checkpoint of every run on 18 validation poses (the recipe of
#   the driving work), 104 s a run measured: ~19 min;
# - benchmark: straight, one_turn, navigation and navigation in traffic (the paper's column),
#   10 poses each per town, each pose under one training and one held-out weather (rotated, so
#   every weather is driven): 80 episodes per run and town, 30 poses per town where the CoRL2017
#   plan of the same cost drives 10 (outcomes follow the pose, not the weather: 10-14 of the 18
#   poses per town of the f767935 run were all-or-nothing across their 6 weathers). A learned
#   policy drove ~340 steps/s in two onnxruntime processes, 48 simulated s an episode in town1
#   and 82 in town2 (the demo checkpoint, validation poses, 145 episodes); a car stopped by a
#   collision ends the episode after 10 s (`end_when_blocked_s`: on those episodes no outcome
#   changed at 5 to 30 s, and 23 % of the simulated time was saved at 10 s): 12 runs x 80
#   episodes x (48 + 82) s x 0.77 / 34 s a wall second ~ 47 min;
# total ~195 min. The cap would need fewer runs (one seed per row: ~130 min) or shorter training
# (the left turn is learned between steps 1,000 and 1,500: recipes/RESULTS.md); the seeds are
# what the run is for, so the profile keeps them and runs in two sittings where a session is
# shorter: `--rows=branched,command_input` (its data, 6 runs: ~100 min), then the other rows
# (resumed by key, nothing retrained: ~100 min). The claims are fixed before either sitting.
SHORT_RUN_DROPOUT = ("--policy.conv_dropout=0.0", "--policy.fc_dropout=0.3", "--policy.branch_dropout=0.3")
PROFILES: dict[str, Profile] = {
    "tiny": Profile(
        "tiny",
        rows=("branched", "goal_conditional"),
        episodes=1,
        max_steps=12,
        cameras="center",
        video=False,
        vehicles=2,
        pedestrians=0,
        steps=2,
        batch_size=4,
        num_workers=0,
        log_freq=1,
        save_freq=1,  # two checkpoints, for the validation to choose from
        tasks=("straight",),
        weathers=("train",),
        episodes_per_task=1,
        validation_tasks=("straight",),
        validation_poses=2,
        # Few policy calls: a 10 m route times out after 13.6 s (the CoRL2017 rule), which at
        # 2 fps is 28 steps, where a full straight route at 10 fps takes up to ~390.
        short_route_m=10.0,
        bench_fps=2,
        end_when_blocked_s=5.0,
        training_seeds={"branched": 2},  # a second seed, so that the seeded paths run too
    ),
    "quick": Profile(
        "quick",
        rows=ROWS,
        episodes=16,
        max_steps=300,
        cameras="center,left,right",
        video=True,
        vehicles=None,
        pedestrians=None,
        steps=900,
        batch_size=32,
        num_workers=2,
        log_freq=25,
        save_freq=None,
        tasks=("straight", "one_turn"),
        weathers=("train",),
        episodes_per_task=4,
        train_args=SHORT_RUN_DROPOUT,
        validation_poses=0,  # one checkpoint (save_freq None): nothing to choose between
    ),
    "standard": Profile(
        "standard",
        rows=ROWS,
        episodes=270,
        max_steps=300,
        cameras="center,left,right",
        video=False,  # PNG frames: 2.7x the training samples/s of AV1 video through PyAV (below)
        vehicles=None,
        pedestrians=None,
        steps=1500,
        batch_size=32,
        num_workers=2,
        log_freq=25,
        save_freq=500,  # a stopped row resumes from its last checkpoint
        tasks=("straight", "one_turn", "navigation", "navigation_dynamic"),
        weathers=("train", "test"),
        episodes_per_task=10,
        weather_plan="rotated",
        end_when_blocked_s=10.0,
        training_seeds={"branched": 3, "command_input": 3},
        train_args=SHORT_RUN_DROPOUT,
        bench_backend="onnxruntime",
        collect_workers=2,
    ),
    "full": Profile(
        "full",
        rows=ROWS,
        episodes=60,
        max_steps=1200,
        cameras="center,left,right",
        video=True,
        vehicles=None,
        pedestrians=None,
        steps=100_000,
        batch_size=120,
        num_workers=8,
        log_freq=200,
        save_freq=10_000,  # a stopped row resumes from its last checkpoint
        # The paper: 50 start-goal pairs per town, in towns with traffic.
        tasks=("navigation_dynamic",),
        weathers=("train",),
        episodes_per_task=50,
        validation_tasks=("navigation_dynamic",),
        validation_poses=20,
    ),
}


# --- stage 1: data ------------------------------------------------------------------------------


# recipes/collect.json's names that `lerobot-cil collect` spells otherwise.
COLLECT_FLAGS = {"weather": "weathers", "video": "dataset.video"}


def collect_argv(spec: dict, profile: Profile, root: Path) -> list[str]:
    """`lerobot-cil collect` flags: recipes/collect.json with the profile's sizes."""
    settings = {
        **{k: v for k, v in spec.items() if k not in ("name", "root", "repo_id")},
        "episodes": profile.episodes,
        "max_steps": profile.max_steps,
        "cameras": profile.cameras,
        "video": profile.video,
        "vehicles": profile.vehicles,
        "pedestrians": profile.pedestrians,
    }
    settings = {k: v for k, v in settings.items() if v is not None}
    argv = [f"--dataset.repo_id={spec['repo_id']}", f"--dataset.root={root}"]
    return argv + [
        f"--{COLLECT_FLAGS.get(k, k)}={str(v).lower() if isinstance(v, bool) else v}"
        for k, v in settings.items()
    ]


def key_path(output: Path) -> Path:
    """Where the settings a stage output was made with are kept (next to it)."""
    return output.with_name(output.name + ".key.json")


def collect_stage(spec: dict, profile: Profile, root: Path) -> dict:
    """Collects one dataset unless it is there, made with the same settings; returns its key."""
    from lerobot_cil.sim import collect
    from lerobot_cil.sim.world import SIMULATOR_VERSION

    key = {"collect": collect_argv(spec, profile, Path(root.name)), "simulator_version": SIMULATOR_VERSION}
    if root.exists() and finished_with(key_path(root), key, "key"):
        log.info("data %s: reusing %s", spec["name"], root)
        return key
    if root.exists():
        log.info("data %s: %s was collected with other settings; collecting again", spec["name"], root)
        shutil.rmtree(root)
    # A stopped collection leaves only the temporary folder, which is discarded: `root` exists
    # only once the dataset is finalized.
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    # Not part of the key: the data do not depend on how many processes collect them.
    argv = [*collect_argv(spec, profile, partial), f"--workers={profile.collect_workers}"]
    log.info("data %s: lerobot-cil collect %s", spec["name"], " ".join(argv))
    if collect.main(argv) != 0:
        raise RuntimeError(f"collect failed for {spec['name']}")
    partial.rename(root)
    key_path(root).write_text(json.dumps({"key": key}, indent=2))
    return key


# --- stage 2: training ----------------------------------------------------------------------------


def checkpoint_of(run: Path) -> Path:
    return run / "checkpoints" / "last" / "pretrained_model"


def saved_checkpoints(run: Path) -> dict[int, Path]:
    """step -> pretrained_model of every checkpoint lerobot-train saved in a run (checkpoints/<step>)."""
    found = {}
    for folder in sorted((run / "checkpoints").glob("[0-9]*")):
        if folder.name.isdigit() and (folder / "pretrained_model" / "model.safetensors").exists():
            found[int(folder.name)] = folder / "pretrained_model"
    return found


def trained_steps(run: Path) -> int:
    state = run / "checkpoints" / "last" / "training_state" / "training_step.json"
    try:
        return int(json.loads(state.read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def fresh_train_command(name: str, profile: Profile, data_root: Path, run: Path) -> list[str]:
    """The stock `lerobot-train` command of a training run: its row's recipe with the profile's
    sizes, and for a row's second and later runs their own training seed."""
    seed = [f"--seed={training_seed(name)}"] if seed_index(name) else []
    return [
        lerobot_train_script(),
        f"--config_path={RECIPES / f'{row_of(name)}.json'}",
        f"--dataset.root={data_root}",
        f"--output_dir={run}",
        f"--steps={profile.steps}",
        f"--batch_size={profile.batch_size}",
        f"--num_workers={profile.num_workers}",
        # The final checkpoint (training_step.json == steps) marks a finished row.
        f"--save_freq={profile.save_freq or profile.steps}",
        f"--log_freq={profile.log_freq}",
        *profile.train_args,
        *seed,
    ]


def train_key(row: str, profile: Profile, data_key: dict) -> dict:
    """What decides a run's model (`row`: a row, or a row's later seed): its recipe's content, the
    profile's flags and the data. No absolute path: a moved checkout or output folder is not a
    reason to train again."""
    flags = fresh_train_command(row, profile, Path("DATA"), Path("RUN"))[2:]  # after --config_path
    return {"recipe": recipe(row_of(row)), "flags": flags, "data": data_key}


def train_stage(row: str, profile: Profile, data_root: Path, run: Path, data_key: dict) -> None:
    """Trains a run (`row`: a row, or a row's later seed) unless it is trained with the same
    command on the same data; a stopped run with the same settings resumes from its last
    checkpoint."""
    key = train_key(row, profile, data_key)
    if run.exists() and not finished_with(key_path(run), key, "key"):
        log.info("train %s: %s was trained with other settings or data; training again", row, run)
        shutil.rmtree(run)
    done = trained_steps(run)
    has_model = (checkpoint_of(run) / "model.safetensors").exists()
    if done >= profile.steps and has_model:
        log.info("train %s: done (%d steps in %s)", row, profile.steps, run)
        return
    logfile = run.with_suffix(".log")
    if done > 0 and has_model:
        # Stock resume: the checkpoint's own train_config.json holds the steps, data and paths.
        log.info("train %s: resuming at step %d of %d", row, done, profile.steps)
        config = checkpoint_of(run) / "train_config.json"
        command = [lerobot_train_script(), f"--config_path={config}", "--resume=true"]
        mode = "a"
    else:
        # lerobot-train refuses an existing output_dir; a run without a checkpoint starts again.
        shutil.rmtree(run, ignore_errors=True)
        run.parent.mkdir(parents=True, exist_ok=True)
        command = fresh_train_command(row, profile, data_root, run)
        key_path(run).write_text(json.dumps({"key": key}, indent=2))
        mode = "w"
    log.info("train %s: %s", row, " ".join(command))
    env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
    bar = tqdm(total=profile.steps, initial=done if mode == "a" else 0, desc=f"Training {row}", unit="step")
    start = done if mode == "a" else 0
    step = start
    with logfile.open(mode) as out:
        out.write(run_marker(start, profile.log_freq) + "\n")  # the exact steps, for the curve
        process = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1
        )
        assert process.stdout is not None
        for line in process.stdout:
            out.write(line)
            point = parse_loss_line(line)
            if point is not None:  # its printed step is rounded above 999: count the lines
                step = next_logged_step(step, profile.log_freq)
                bar.update(max(0, min(step, profile.steps) - bar.n))
                bar.set_postfix(loss=f"{point[1]:.3f}")
        rc = process.wait()
    bar.close()
    if rc != 0:
        tail = "".join(logfile.read_text().splitlines(keepends=True)[-30:])
        raise RuntimeError(f"lerobot-train failed for {row} (exit {rc}); end of {logfile}:\n{tail}")


# --- stage 3: benchmark ---------------------------------------------------------------------------


def shorten(town, route, metres: float):
    """The first `metres` of the route's first lane (the tiny profile's short episodes)."""
    from lerobot_cil.sim.planner import route_from_roads

    lane = town.lanes[route.roads[0]]
    return route_from_roads(town, route.roads[:1], 1.0, min(1.0 + metres, lane.length - 0.5))


def fingerprint(checkpoint: Path) -> str:
    """Identifies a trained model by its weights, so results of an older model are never reused."""
    digest = hashlib.sha256()
    with (checkpoint / "model.safetensors").open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def benchmark_settings(
    town: str,
    checkpoint: Path | None,
    profile: Profile,
    seed: int,
    dtype: str | None,
    backend: str = "torch",
    poses: str = "benchmark",
) -> dict:
    """Everything that decides a benchmark's (or a validation's, `poses`) numbers: the key a
    finished one is reused by."""
    from lerobot_cil.sim.world import SIMULATOR_VERSION

    validation = poses == "validation"
    return {
        "town": town,
        "agent": EXPERT if checkpoint is None else str(checkpoint),
        "episodes_per_task": profile.validation_poses if validation else profile.episodes_per_task,
        "seed": seed,
        "poses": poses,
        "tasks": list(profile.validation_tasks if validation else profile.tasks),
        "weathers": ["train"] if validation else list(profile.splits(town)),
        "weather_plan": "all" if validation else profile.weather_plan,
        "end_when_blocked_s": profile.end_when_blocked_s,
        "fps": profile.bench_fps,
        "short_route_m": profile.short_route_m,
        "dtype": None if checkpoint is None else dtype,
        "backend": None if checkpoint is None else backend,
        "model": None if checkpoint is None else fingerprint(checkpoint),
        "simulator_version": SIMULATOR_VERSION,
    }


def benchmark_agent(output: Path, settings: dict, checkpoint: Path | None, device: str) -> dict:
    """Drives the profile's routes with a checkpoint (or the expert when None) through the same
    function as `lerobot-cil benchmark`, and writes its JSON and map; `settings["episode_fields"]`
    (if any) go into every episode record."""
    from lerobot_cil.sim import benchmark
    from lerobot_cil.sim.agents import ExpertAgent, PolicyAgent

    agent = (
        ExpertAgent()
        if checkpoint is None
        else PolicyAgent(str(checkpoint), device, settings["dtype"], settings["backend"])
    )
    metres = settings["short_route_m"]
    return benchmark.run(
        output,
        settings["town"],
        agent,
        settings["episodes_per_task"],
        settings["seed"],
        tuple(settings["weathers"]),
        tuple(settings["tasks"]),
        settings["fps"],
        route_transform=None if metres is None else (lambda town, route: shorten(town, route, metres)),
        extra_settings={
            k: settings[k]
            for k in ("short_route_m", "dtype", "backend", "model", "simulator_version", "episode_fields")
            if k in settings
        },
        desc=f"{settings['poses'].capitalize()} {output.parent.name} in {settings['town']}",
        poses=settings["poses"],
        weather_plan=settings["weather_plan"],
        end_when_blocked_s=settings["end_when_blocked_s"],
        episode_fields=settings.get("episode_fields"),
    )


def finished_with(path: Path, key: dict, field: str = "settings") -> bool:
    """Whether a stage's output exists and was made with exactly these settings."""
    try:
        return json.loads(path.read_text()).get(field) == key
    except (OSError, ValueError):
        return False


# --- the command ----------------------------------------------------------------------------------


BENCHMARK_BACKENDS = ("torch", "onnxruntime")


@dataclass
class ReproduceBenchmarkConfig:
    """`--benchmark.*`: how the trained rows are driven in the validation and the benchmark."""

    # The benchmark's device: auto (cuda where there is one), cpu, cuda, ...
    device: str = "auto"
    # Inference precision in the benchmark: auto, float32, bfloat16 (as the policy's inference_dtype), or
    # checkpoint (as the checkpoint says).
    inference_dtype: str = "float32"
    # What runs the network in the benchmark: torch or onnxruntime (default: the profile's).
    inference_backend: str | None = None
    # Benchmark processes at a time (default: one per core, at most 8).
    workers: int | None = None

    def __post_init__(self) -> None:
        from lerobot_cil.sim.benchmark import INFERENCE_DTYPES  # the benchmark's own choices

        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"unknown --benchmark.inference_dtype={self.inference_dtype}; "
                f"choose from {', '.join(INFERENCE_DTYPES)}"
            )
        if self.inference_backend is not None and self.inference_backend not in BENCHMARK_BACKENDS:
            raise ValueError(
                f"unknown --benchmark.inference_backend={self.inference_backend}; "
                f"choose from {', '.join(BENCHMARK_BACKENDS)}"
            )
        if self.workers is not None and self.workers < 1:
            raise ValueError("--benchmark.workers must be at least 1")


@dataclass
class ReproduceConfig:
    """The paper's Table 1: collect, train every row with lerobot-train, benchmark, report."""

    RENAMED: ClassVar[dict[str, str]] = {
        "output": "output_dir",
        "device": "benchmark.device",
        "benchmark_dtype": "benchmark.inference_dtype",
        "benchmark_backend": "benchmark.inference_backend",
        "workers": "benchmark.workers",
    }

    # tiny: the test's seconds; quick: a 2-core CPU, under an hour; standard: a 2-core CPU, about
    # 3.3 hours, 3 seeds of the two leading rows, 30 poses per town; full: the paper's scale, a GPU.
    profile: str = "quick"
    # The folder for data, runs and results (reused to resume).
    output_dir: str = required()
    # The rows to run, comma-separated, from non_conditional,goal_conditional,branched,
    # command_input,no_noise,no_augmentation,shallow (default: the profile's); a row the profile
    # trains with several seeds runs all of them.
    rows: str = ""
    # The benchmark's start-goal pairs.
    seed: int = 0
    benchmark: ReproduceBenchmarkConfig = field(default_factory=ReproduceBenchmarkConfig)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown --profile={self.profile}; choose from {', '.join(PROFILES)}")
        profile = PROFILES[self.profile]
        rows = comma_list(self.rows) if self.rows else profile.rows
        bad = [r for r in rows if r not in ROWS]
        if bad or not rows:
            raise ValueError(f"unknown --rows {bad}; choose from {', '.join(ROWS)}")
        bench = self.benchmark
        bench.inference_backend = bench.inference_backend or profile.bench_backend
        if bench.inference_backend == "onnxruntime" and bench.inference_dtype != "float32":
            raise ValueError(
                "--benchmark.inference_backend=onnxruntime runs the float32 graph: "
                "use --benchmark.inference_dtype=float32"
            )
        if bench.workers is None:
            bench.workers = max(1, min(8, available_cores()))

    @property
    def row_list(self) -> tuple[str, ...]:
        """The rows to run, in the paper's order."""
        rows = comma_list(self.rows) if self.rows else PROFILES[self.profile].rows
        return tuple(r for r in ROWS if r in rows)

    @property
    def run_list(self) -> tuple[str, ...]:
        """The training runs of the rows to run: one per row and training seed."""
        return PROFILES[self.profile].runs(self.row_list)

    @property
    def resolved_inference_dtype(self) -> str | None:
        """The benchmark's inference dtype; None: the checkpoint's own."""
        dtype = self.benchmark.inference_dtype
        return None if dtype == "checkpoint" else dtype


def main(argv: list[str] | None = None) -> int:
    from lerobot_cil.experiments.reproduce_report import write_report

    args = parse_config(ReproduceConfig, argv, "reproduce")
    show_progress_log()
    profile = PROFILES[args.profile]
    # Absolute: the checkpoints' train_config.json must resume from anywhere.
    out = Path(args.output_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    stamp = out / "profile.json"
    if stamp.exists() and json.loads(stamp.read_text()).get("name") != profile.name:
        print(
            f"lerobot-cil reproduce: {out} holds a run of profile "
            f"{json.loads(stamp.read_text()).get('name')!r}; use another --output_dir for {profile.name!r}",
            file=sys.stderr,
        )
        return 2
    stamp.write_text(json.dumps(asdict(profile), indent=2))
    device = args.benchmark.device
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"

    # Wall time per stage, added up over resumed runs (for RESULTS.md).
    timings_path = out / "timings.json"
    timings: dict[str, float] = json.loads(timings_path.read_text()) if timings_path.exists() else {}

    def timed(key: str, fn: Callable[..., Any], *a: object) -> Any:
        t = time.monotonic()
        value = fn(*a)
        timings[key] = timings.get(key, 0.0) + time.monotonic() - t
        timings_path.write_text(json.dumps(timings, indent=2))
        return value

    try:
        run_stages(out, profile, args, device, timed)
    except RuntimeError as e:  # a failed collect or lerobot-train: say which, keep what is done
        print(f"lerobot-cil reproduce: {e}", file=sys.stderr)
        return 1
    # Every run benchmarked in this folder with these settings, also by earlier runs with other --rows.
    rows = current_rows(out, profile, args)
    table = write_report(out, profile, rows, timings)
    print(table)
    print(f"\nwrote {out / 'table.md'}, results.json, success.png, training.png, learning.png, map.png")
    return 0


def run_stages(
    out: Path, profile: Profile, args: ReproduceConfig, device: str, timed: Callable[..., Any]
) -> None:
    datasets = {r: dataset_of(r) for r in args.row_list}
    data_keys = {}
    for spec in {s["name"]: s for s in datasets.values()}.values():
        data_keys[spec["name"]] = timed("collect", collect_stage, spec, profile, out / "data" / spec["name"])
    runs = args.run_list
    for run in runs:
        name = datasets[row_of(run)]["name"]
        timed("train", train_stage, run, profile, out / "data" / name, out / "train" / run, data_keys[name])
    # Every checkpoint on the validation poses, then the chosen one of each run on the benchmark.
    timed(
        "validation",
        run_benchmarks,
        pending(validation_targets(out, profile, args, runs), device),
        args.benchmark.workers,
    )
    for run in runs:
        choose_checkpoint(out, profile, args, run)
    timed(
        "benchmark",
        run_benchmarks,
        pending(benchmark_targets(out, profile, args, runs), device),
        args.benchmark.workers,
    )


def pending(targets: list[tuple[str, str, Path, dict, Path | None]], device: str) -> list[tuple]:
    """The jobs of `run_benchmarks` for the targets not yet done with their settings."""
    jobs = []
    for agent, town, target, settings, checkpoint in targets:
        what = f"{settings['poses']} {agent} in {town}"
        if finished_with(target, settings):
            log.info("%s: done (%s)", what, target)
            continue
        if target.exists():
            log.info("%s: %s was made with other settings, running again", what, target)
        jobs.append((target, settings, checkpoint, device))
    return jobs


def validation_targets(
    out: Path, profile: Profile, args: ReproduceConfig, rows: tuple[str, ...]
) -> list[tuple[str, str, Path, dict, Path | None]]:
    """(row, town1, JSON, settings, checkpoint) of every saved checkpoint of each trained row:
    out/val/<row>/<step>.json."""
    targets = []
    for row in rows if profile.validation_poses > 0 else ():
        for step, checkpoint in saved_checkpoints(out / "train" / row).items():
            settings = benchmark_settings(
                "town1",
                checkpoint,
                profile,
                args.seed,
                args.resolved_inference_dtype,
                args.benchmark.inference_backend,
                "validation",
            )
            targets.append((row, "town1", out / "val" / row / f"{step:06d}.json", settings, checkpoint))
    return targets


def choose_checkpoint(out: Path, profile: Profile, args: ReproduceConfig, row: str) -> Path | None:
    """The checkpoint of a row with the highest validation success (ties: the later one), written
    to out/val/<row>/choice.json with every checkpoint's validation; None before any validation."""
    scores = {}
    for _, _, target, settings, checkpoint in validation_targets(out, profile, args, (row,)):
        if finished_with(target, settings):
            episodes = json.loads(target.read_text())["episodes"]
            step = int(target.stem)
            scores[step] = (sum(e["success"] for e in episodes), len(episodes), checkpoint)
    if not scores:
        return None
    best = max(scores, key=lambda step: (scores[step][0] / scores[step][1], step))
    choice = {
        "row": row,
        "step": best,
        "validation": {
            str(step): {"success": k, "episodes": n} for step, (k, n, _) in sorted(scores.items())
        },
    }
    path = out / "val" / row / "choice.json"
    if not path.exists() or json.loads(path.read_text()) != choice:
        log.info("validation %s: step %d chosen (%d of %d episodes)", row, best, *scores[best][:2])
        path.write_text(json.dumps(choice, indent=2))
    return scores[best][2]


def chosen_checkpoint(out: Path, row: str) -> Path:
    """What the benchmark drives for a row: the validation's choice, or the last checkpoint."""
    try:
        step = int(json.loads((out / "val" / row / "choice.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return checkpoint_of(out / "train" / row)
    return saved_checkpoints(out / "train" / row).get(step, checkpoint_of(out / "train" / row))


def benchmark_targets(
    out: Path, profile: Profile, args: ReproduceConfig, rows: tuple[str, ...]
) -> list[tuple[str, str, Path, dict, Path | None]]:
    """(agent, town, JSON, settings it must have been made with, checkpoint) of the expert and
    each training run in `rows` that has a trained model."""
    dtype, backend = args.resolved_inference_dtype, args.benchmark.inference_backend
    targets = []
    for agent in (EXPERT, *rows):
        checkpoint = None if agent == EXPERT else chosen_checkpoint(out, agent)
        if checkpoint is not None and not (checkpoint / "model.safetensors").exists():
            continue
        for town in TOWNS:
            settings = benchmark_settings(town, checkpoint, profile, args.seed, dtype, backend)
            if agent != EXPERT:
                settings["episode_fields"] = run_fields(out, agent)
            targets.append((agent, town, out / "bench" / agent / f"{town}.json", settings, checkpoint))
    return targets


def current_rows(out: Path, profile: Profile, args: ReproduceConfig) -> tuple[str, ...]:
    """The rows whose benchmarks in this folder, in both towns, were made with this run's settings
    (the same routes, weathers and inference as the expert's): the only ones the report compares.
    A row benchmarked with another --seed, say, is left out, never paired with the others."""
    finished: dict[str, int] = {}
    runs = profile.runs(ROWS)
    for agent, _, target, settings, _ in benchmark_targets(out, profile, args, runs):
        finished[agent] = finished.get(agent, 0) + finished_with(target, settings)
    return tuple(r for r in runs if finished.get(r) == len(TOWNS))


def run_fields(out: Path, run: str) -> dict:
    """What every benchmark episode record of a training run says about the model that drove it:
    its row, training seed, and the checkpoint's step and validation success (None: not
    validated)."""
    try:
        choice = json.loads((out / "val" / run / "choice.json").read_text())
        step = int(choice["step"])
        score = choice["validation"][str(step)]
    except (OSError, ValueError, KeyError):
        step, score = None, None
    return {
        "row": row_of(run),
        "training_seed": training_seed(run),
        "checkpoint_step": step,
        "validation_success": None if score is None else score["success"] / score["episodes"],
    }


def show_progress_log() -> None:
    """Stage messages at INFO. A LeRobot import may already have configured the root logger (a
    module-level warning does that, at WARNING), and then basicConfig alone would show nothing."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log.setLevel(logging.INFO)


def _benchmark_process(threads: int) -> None:
    show_progress_log()
    set_torch_threads(threads)


def _benchmark_job(target: Path, settings: dict, checkpoint: Path | None, device: str) -> Path:
    benchmark_agent(target, settings, checkpoint, device)
    return target


def run_benchmarks(jobs: list[tuple], workers: int) -> None:
    """Runs the (agent, town) benchmarks, `workers` at a time in processes of their own, each with
    its share of the cores (one core each on a 2-core CPU: batch-1 inference and the simulator
    use one core far better than two). Each writes its JSON when done, so a stopped stage keeps
    the finished ones. A failed benchmark does not stop the others; the stage then raises one
    RuntimeError naming every failed one."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            _benchmark_job(*job)
        return
    from concurrent.futures import as_completed

    workers = min(workers, len(jobs))
    threads = threads_per_worker(workers)
    log.info("benchmark: %d jobs in %d processes of %d thread(s)", len(jobs), workers, threads)
    failed = []
    with worker_pool(workers, _benchmark_process, (threads,)) as pool:
        futures = {pool.submit(_benchmark_job, *job): job[0] for job in jobs}
        for future in as_completed(futures):
            try:
                log.info("benchmark: wrote %s", future.result())
            except Exception as e:  # reported below, with the others
                log.error("benchmark %s failed: %s: %s", futures[future], type(e).__name__, e)
                failed.append(f"{futures[future]} ({type(e).__name__}: {e})")
    if failed:
        raise RuntimeError("benchmarks failed: " + "; ".join(failed))


if __name__ == "__main__":
    raise SystemExit(main())
