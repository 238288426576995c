"""The simulator's tools end to end: collect -> stock LeRobotDataset -> stock lerobot-train ->
stock lerobot-eval on env type `cil_town`, and the CoRL2017-style benchmark."""

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("panda3d")

from lerobot_cil.contract import COMMAND_NAMES
from lerobot_cil.sim import benchmark, collect
from lerobot_cil.sim.agents import ExpertAgent
from lerobot_cil.sim.config_env import CilTownEnvConfig
from lerobot_cil.sim.env import CilTownEnv

PYTHON = sys.executable
LEROBOT_TRAIN = str(Path(sys.executable).with_name("lerobot-train"))
ENV = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
# The plain console script: plugin discovery registers `cil_town` before it parses --env.type.
LEROBOT_EVAL = [str(Path(sys.executable).with_name("lerobot-eval"))]


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim") / "town1"
    rc = collect.main(
        [
            "--town=town1",
            "--episodes=2",
            "--noise_fraction=0.3",
            "--dataset.repo_id=local/sim_town1",
            f"--dataset.root={root}",
            "--seed=0",
            "--max_steps=12",
            "--vehicles=4",
        ]
    )
    assert rc == 0
    return root


def test_collected_dataset_loads_with_stock_lerobot_dataset(sim_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/sim_town1", root=sim_dataset)
    assert dataset.num_episodes == 2 and len(dataset) == 24
    features = dataset.meta.features
    assert features["observation.state"]["names"] == ["speed.vel", "command.pos"]
    assert features["action"]["names"] == ["steering.pos", "throttle.pos"]
    for camera in ("center", "left", "right"):
        assert features[f"observation.images.{camera}"]["shape"] == (88, 200, 3)
        assert features[f"observation.images.{camera}"]["dtype"] == "image"  # PNG: trains fastest
    item = dataset[5]
    assert item["observation.images.center"].shape == (3, 88, 200)
    assert item["observation.images.center"].float().std() > 0.05
    commands = torch.stack([dataset[i]["observation.state"][1] for i in range(len(dataset))])
    assert set(commands.tolist()) <= {0.0, 1.0, 2.0, 3.0}
    actions = torch.stack([dataset[i]["action"] for i in range(len(dataset))])
    assert actions.abs().max() <= 1.0 and actions[:, 1].max() > 0  # the expert accelerates from standstill
    # meta/cil_collect.json says what the frames hold.
    stats = collect.read_stats(sim_dataset)
    assert stats["episodes"] == 2 and stats["frames"] == 24
    assert stats["frames_per_command"] == {n: int((commands == i).sum()) for i, n in enumerate(COMMAND_NAMES)}
    speeds = torch.stack([dataset[i]["observation.state"][0] for i in range(len(dataset))])
    at_rest = speeds < collect.STANDSTILL_SPEED
    go = int((at_rest & (actions[:, 1] > 0)).sum())
    assert stats["standstill_frames"] == {"wait": int(at_rest.sum()) - go, "go": go}
    assert stats["standstill_share"] == pytest.approx(float(at_rest.float().mean()))
    assert set(stats["junction_traversals"]) == {"left", "straight", "right"}
    assert stats["collected_with"] == {
        "town": "town1", "routes": "junctions", "seed": 0, "noise_fraction": 0.3, "max_steps": 12, "fps": 10
    }  # fmt: skip


def test_junction_traversals_count_each_turn_of_the_route_once():
    from lerobot_cil.sim.tasks import junction_route
    from lerobot_cil.sim.town import make_town

    town = make_town("town1")
    route = junction_route(town, np.random.default_rng(1), 200.0)
    assert len(route.turns) >= 3
    totals = collect.empty_totals()
    s = np.linspace(0.0, route.path.length, 400)  # progress in steps of about half a metre
    for before, after in itertools.pairwise(s):
        collect.count_traversals(totals, route, float(before), float(after))
    wanted = {name: sum(COMMAND_NAMES[c] == name for _, c, _, _ in route.turns) for name in COMMAND_NAMES[1:]}
    assert collect.dataset_stats(totals)["junction_traversals"] == wanted
    # standing still, or stopping short of a junction's exit, traverses nothing
    empty = collect.empty_totals()
    _, _, s_enter, s_exit = route.turns[0]
    collect.count_traversals(empty, route, s_enter, s_exit - 0.1)
    collect.count_traversals(empty, route, s_exit - 0.1, s_exit - 0.1)
    assert sum(collect.dataset_stats(empty)["junction_traversals"].values()) == 0


def test_collect_refuses_bad_flags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        collect.main(["--town=town7", f"--dataset.root={tmp_path / 'x'}"])
    assert "unknown --town=town7" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect.main(["--noise_fraction=1.5", f"--dataset.root={tmp_path / 'x'}"])


@pytest.fixture(scope="module")
def checkpoint(sim_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    result = subprocess.run(
        [
            LEROBOT_TRAIN,
            "--policy.type=cil_branched",
            "--policy.device=cpu",
            "--dataset.repo_id=local/sim_town1",
            f"--dataset.root={sim_dataset}",
            "--steps=2",
            "--batch_size=4",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
            "--log_freq=1",
            f"--output_dir={out}",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_on_a_collected_dataset(checkpoint):
    assert (checkpoint / "model.safetensors").exists()
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "cil_branched" and config["state_names"] == ["speed.vel", "command.pos"]


def test_gym_env_layout_and_success_flag():
    env = CilTownEnv("town2", route_task="straight", cameras=("center", "left"), episode_length=6)
    obs, info = env.reset(seed=3)
    assert obs["pixels"]["center"].shape == (88, 200, 3) and obs["agent_pos"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert obs["agent_pos"][1] == env.sim.command  # the planner's command, as `command.pos`
    done, steps = False, 0
    while not done:
        obs, _reward, terminated, truncated, info = env.step(np.array([0.0, 0.6], dtype=np.float32))
        done, steps = terminated or truncated, steps + 1
    assert steps == 6 and truncated and not info["is_success"] and obs["agent_pos"][0] > 0
    assert env.render().shape == (88, 400, 3)
    env.close()
    with pytest.raises(ValueError, match="unknown cil_town task"):
        CilTownEnvConfig(task="town3")


def test_lerobot_eval_runs_an_episode_with_a_saved_policy(checkpoint, tmp_path):
    out = tmp_path / "eval"
    result = subprocess.run(
        [
            *LEROBOT_EVAL,
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=cil_town",
            "--env.task=town2",
            "--env.route_task=straight",
            "--env.episode_length=8",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",  # two environments side by side (SyncVectorEnv)
            f"--output_dir={out}",
            "--seed=0",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert "pc_success" in info["overall"] and len(info["per_task"][0]["metrics"]["successes"]) == 2
    assert list((out / "videos").rglob("*.mp4"))


def test_benchmark_with_a_policy_checkpoint(checkpoint, tmp_path):
    output = tmp_path / "policy.json"
    rc = benchmark.main(
        [
            "--town=town2",
            f"--policy.path={checkpoint}",
            "--episodes_per_task=1",
            "--tasks=straight",
            "--weathers=test",
            "--workers=2",  # each process builds the agent from its recipe
            f"--output_file={output}",
        ]
    )
    assert rc == 0
    result = json.loads(output.read_text())
    row = result["results"]["test"]["straight"]
    assert row["episodes"] == 2 and 0.0 <= row["success_rate"] <= 100.0  # one pose, both held-out weathers
    assert set(row["km_per_infraction"]) == {
        "collision_vehicle",
        "collision_pedestrian",
        "collision_static",
        "opposite_lane",
        "sidewalk",
    }
    assert result["settings"]["agent"] == str(checkpoint)
    assert (result["settings"]["backend"], result["settings"]["dtype"]) == ("torch", "float32")


def test_benchmark_on_onnxruntime_acts_as_torch_does_under_a_named_weather(checkpoint, tmp_path):
    from lerobot_cil.sim.agents import PolicyAgent
    from lerobot_cil.sim.render import TownRenderer
    from lerobot_cil.sim.town import make_town
    from lerobot_cil.sim.weather import weather
    from lerobot_cil.sim.world import Simulation

    # The agent's action through onnxruntime (float32 graph) is torch's, frame by frame.
    torch_agent = PolicyAgent(str(checkpoint), "cpu", "float32", "torch")
    onnx_agent = PolicyAgent(str(checkpoint), "cpu", "float32", "onnxruntime")
    town = make_town("town1")
    plan = benchmark.benchmark_plan(town, ("one_turn",), 1, 0, ("clear_noon",))
    renderer = TownRenderer(town, torch_agent.cameras)
    renderer.set_weather(weather("clear_noon"))
    try:
        sim = Simulation(town, plan[0].route, seed=0, renderer=renderer)
        for agent in (torch_agent, onnx_agent):
            agent.reset(sim)
        for _ in range(20):
            a, b = torch_agent.act(sim), onnx_agent.act(sim)
            assert np.allclose(a, b, atol=1e-3), (a, b)
            sim.step(*a)
    finally:
        renderer.close()
    assert onnx_agent.policy._onnx_runner is not None and torch_agent.policy._onnx_runner is None
    # From the command line: the JSON says which ran; a weather given by name keeps its split.
    output = tmp_path / "onnx.json"
    argv = [
        f"--policy.path={checkpoint}",
        "--episodes_per_task=1",
        "--tasks=straight",
        "--weathers=wet_sunset",
    ]
    assert benchmark.main([*argv, "--policy.inference_backend=onnxruntime", f"--output_file={output}"]) == 0
    result = json.loads(output.read_text())
    assert (result["settings"]["backend"], result["settings"]["dtype"]) == ("onnxruntime", "float32")
    ((episode),) = result["episodes"]
    assert (episode["weather"], episode["split"]) == ("wet_sunset", "test")


def test_benchmark_refuses_onnxruntime_in_bfloat16(checkpoint, capsys):
    argv = [
        f"--policy.path={checkpoint}",
        "--policy.inference_backend=onnxruntime",
        "--policy.inference_dtype=bfloat16",
    ]
    with pytest.raises(SystemExit):
        benchmark.main(argv)
    assert "runs the float32 graph" in capsys.readouterr().err


def test_benchmark_workers_drive_the_same_episodes_in_plan_order(tmp_path, capsys):
    argv = [
        "--town=town2",
        "--expert",
        "--episodes_per_task=2",
        "--tasks=straight,one_turn",
        "--weathers=clear_noon",
    ]
    outputs = {}
    for workers in (1, 3):
        outputs[workers] = tmp_path / f"workers{workers}.json"
        assert benchmark.main([*argv, f"--workers={workers}", f"--output_file={outputs[workers]}"]) == 0
    alone, shared = (json.loads(outputs[w].read_text()) for w in (1, 3))
    assert len(shared["episodes"]) == 4 and shared["episodes"] == alone["episodes"]  # every field, in order
    assert shared["results"] == alone["results"]
    with pytest.raises(SystemExit):
        benchmark.main([*argv, "--workers=0"])
    assert "--workers must be >= 1" in capsys.readouterr().err


def test_a_failing_benchmark_worker_stops_the_benchmark_and_writes_nothing(tmp_path):
    output = tmp_path / "none.json"
    with pytest.raises(ValueError, match="no agent here"):
        benchmark.run(output, "town1", Refusing(), 1, 0, ("clear_noon",), ("straight", "one_turn"), workers=2)
    assert not output.exists()
    # An agent whose recipe would build another class is refused before any worker starts.
    with pytest.raises(ValueError, match="no recipe"):
        benchmark.run(
            output, "town1", Unbuildable(), 1, 0, ("clear_noon",), ("straight", "one_turn"), workers=2
        )


class Refusing(ExpertAgent):
    """An agent whose copy in a worker process cannot be built."""

    def __init__(self, in_worker: bool = False):
        if in_worker:
            raise ValueError("no agent here")
        super().__init__()
        self.recipe = (Refusing, (True,))


class Unbuildable(ExpertAgent):
    """A subclass that keeps its base class's recipe."""


def test_benchmark_with_the_expert(tmp_path):
    output = tmp_path / "results.json"
    tasks = ("straight", "one_turn", "navigation", "navigation_dynamic")
    rc = benchmark.main(
        [
            "--town=town1",
            "--expert",
            "--episodes_per_task=1",
            f"--tasks={','.join(tasks)}",
            f"--output_file={output}",
        ]
    )
    assert rc == 0
    result = json.loads(output.read_text())
    for split in ("train", "test"):
        for task in tasks:
            assert result["results"][split][task]["success_rate"] == 100.0
    # CoRL2017's protocol: every pose under every weather of each split (4 + 2), per weather too.
    episodes = result["episodes"]
    assert len(episodes) == len(tasks) * 6
    assert (
        set(result["results"]["weathers"]) == {e["weather"] for e in episodes}
        and len(result["results"]["weathers"]) == 6
    )
    assert result["results"]["pooled"]["episodes"] == len(episodes)
    for task in tasks:
        ids = {e["route_id"] for e in episodes if e["task"] == task}
        assert len(ids) == 1  # --episodes_per_task=1: one start-goal pose ...
        assert len({e["weather"] for e in episodes if e["task"] == task}) == 6  # ... under every weather
    dynamic = next(e for e in episodes if e["task"] == "navigation_dynamic")
    static = next(e for e in episodes if e["task"] == "navigation")
    assert dynamic["route_id"] == static["route_id"] and dynamic["route_length_m"] == static["route_length_m"]
    for e in episodes:
        assert {"task", "weather", "split", "route_id", "success", "route_length_m", "distance_m", "time_s",
                "infractions", "commands", "intersections", "pedestrians_crossed_ahead", "end"} <= set(e)  # fmt: skip
        assert e["end"] == "goal" and [d["taken"] for d in e["intersections"]] == [
            d["command"] for d in e["intersections"]
        ]
    one_turn = next(e for e in episodes if e["task"] == "one_turn")
    assert len([c for c in one_turn["commands"] if c in ("left", "right")]) == 1
    from PIL import Image

    assert Image.open(output.with_suffix(".png")).size[0] > 500
    with pytest.raises(SystemExit):
        benchmark.main(["--town=town1", f"--output_file={output}"])  # neither --expert nor --policy.path


def test_a_tasks_routes_do_not_depend_on_the_other_tasks_asked_for():
    from lerobot_cil.sim.town import make_town

    town = make_town("town1")
    alone = benchmark.benchmark_plan(town, ("one_turn",), 3, 0, ("train",))
    together = benchmark.benchmark_plan(town, ("straight", "one_turn"), 3, 0, ("train",))
    together = [p for p in together if p.task == "one_turn"]
    assert len(alone) == len(together) == 3 * 4  # 3 poses x 4 training weathers
    for a, b in zip(alone, together, strict=True):
        assert np.array_equal(a.route.path.points, b.route.path.points) and a.route_id == b.route_id
    # and a different task gets different routes from the same seed
    straight = benchmark.benchmark_plan(town, ("straight",), 3, 0, ("train",))
    assert not np.array_equal(straight[0].route.path.points, alone[0].route.path.points)
    # navigation_dynamic drives the navigation poses
    both = benchmark.benchmark_plan(town, ("navigation", "navigation_dynamic"), 2, 0, ("test",))
    poses = {(p.task, p.route_id): p.route.path.points for p in both}
    for k in ("navigation-000", "navigation-001"):
        assert np.array_equal(poses[("navigation", k)], poses[("navigation_dynamic", k)])


@pytest.mark.parametrize(("town_name", "count"), [("town1", 8), ("town2", 2)])  # town2: few straight roads
def test_validation_poses_are_never_benchmark_poses(town_name, count):
    """Model choices are made on the validation poses: none is the same start-goal pose as one the
    benchmark drives (up to the full profile's 50 per task), and each is driven once, under the
    weathers in turn."""
    from lerobot_cil.sim.tasks import TASKS, fits_task, same_pose, task_poses
    from lerobot_cil.sim.town import make_town
    from lerobot_cil.sim.weather import TRAIN_WEATHERS

    town = make_town(town_name)
    tasks = ("straight", "one_turn", "navigation")
    val = benchmark.benchmark_plan(town, tasks, count, 0, ("train",), "validation")
    assert len(val) == 3 * count and len({e.route_id for e in val}) == 3 * count
    for task in tasks:
        rng = np.random.default_rng([0, TASKS.index(task)])
        test = task_poses(town, task, benchmark.BENCHMARK_POSE_POOL, rng, at_most=True)
        # the pool holds the benchmark's own poses ...
        bench = [e.route for e in benchmark.benchmark_plan(town, (task,), 2, 0, ("clear_noon",))]
        assert all(any(np.array_equal(b.path.points, t.path.points) for t in test) for b in bench)
        # ... and no validation pose is one of them
        assert not any(same_pose(v.route, t) for v in val if v.task == task for t in test)
    assert all(fits_task(town, e.task, e.route.roads) for e in val)
    straight = [e.weather for e in val if e.task == "straight"]
    assert straight == [TRAIN_WEATHERS[k % len(TRAIN_WEATHERS)] for k in range(count)]
    again = benchmark.benchmark_plan(town, tasks, count, 0, ("train",), "validation")
    assert all(
        np.array_equal(a.route.path.points, b.route.path.points) for a, b in zip(val, again, strict=True)
    )


def test_benchmark_cli_drives_the_validation_poses(tmp_path):
    output = tmp_path / "val.json"
    argv = ["--town=town1", "--expert=true", "--tasks=straight", "--weathers=train", "--episodes_per_task=2"]
    assert benchmark.main([*argv, "--poses=validation", f"--output_file={output}"]) == 0
    result = json.loads(output.read_text())
    assert result["settings"]["poses"] == "validation"
    assert [e["route_id"] for e in result["episodes"]] == ["val-straight-000", "val-straight-001"]
    assert all(e["success"] for e in result["episodes"])
    with pytest.raises(SystemExit):
        benchmark.main([*argv, "--poses=test", f"--output_file={output}"])


def test_benchmark_old_flag_names_still_work_with_a_warning(monkeypatch, capsys):
    from lerobot_cil.cli import parse_config

    monkeypatch.delenv("LEROBOT_CIL_STRICT_FLAGS", raising=False)
    argv = ["--expert", "--policy.dtype=bfloat16", "--output=old.json"]
    cfg = parse_config(benchmark.BenchmarkConfig, argv, "benchmark")
    assert (cfg.expert, cfg.policy.inference_dtype, cfg.output_file) == (True, "bfloat16", "old.json")
    err = capsys.readouterr().err
    assert "--policy.dtype is now --policy.inference_dtype" in err and "--output is now --output_file" in err
    with pytest.raises(SystemExit):
        parse_config(benchmark.BenchmarkConfig, ["--expert=true", "--policy.path=x"], "benchmark")
    assert "exclude each other" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_config(benchmark.BenchmarkConfig, ["--expert=true", "--policy.onnx_path=exp"], "benchmark")
    assert "--policy.onnx_path is driven by onnxruntime" in capsys.readouterr().err
    # The policy config's own inference_dtype values are the benchmark's too.
    assert parse_config(benchmark.BenchmarkConfig, ["--expert=true", "--policy.inference_dtype=auto"], "b")


def test_collect_with_workers_makes_the_same_dataset(tmp_path):
    """--workers=2: two processes, shards merged by LeRobot's aggregation, the same frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    def run(workers: int) -> LeRobotDataset:
        root = tmp_path / f"workers{workers}"
        argv = [
            "--town=town2",
            "--episodes=2",
            "--max_steps=5",
            "--dataset.video=true",
        ]  # three cameras, AV1 video
        assert (
            collect.main(
                [*argv, "--dataset.repo_id=local/w", f"--dataset.root={root}", f"--workers={workers}"]
            )
            == 0
        )
        return LeRobotDataset("local/w", root=root)

    one, two = run(1), run(2)
    assert collect.read_stats(one.root) == collect.read_stats(two.root)  # the shards' counts add up
    assert one.num_episodes == two.num_episodes == 2 and len(one) == len(two) == 10
    assert not (tmp_path / "workers2.shards").exists()
    assert not (tmp_path / "workers2.merging").exists()  # merged beside the root, renamed into place
    for key in ("observation.state", "action", "noise.steering", "episode_index", "frame_index"):
        a = torch.stack([one[i][key] for i in range(len(one))])
        b = torch.stack([two[i][key] for i in range(len(two))])
        assert torch.equal(a, b), key
    # The same frames, encoded to lossy AV1 by separate processes and decoded: the encodes agree
    # to well within a grey level on average (a CI run once saw a single pixel more than 2 grey
    # levels apart, so the check is on the mean), on every frame and camera.
    for camera in ("center", "left", "right"):
        key = f"observation.images.{camera}"
        for i in range(len(one)):
            assert (one[i][key] - two[i][key]).abs().mean() < 1 / 255, (camera, i)


def test_the_rotated_weather_plan_drives_every_pose_once_per_split():
    """`weather_plan="rotated"`: the same poses as CoRL2017's plan, each under one training and one
    held-out weather, the weathers in turn, every weather used; navigation_dynamic's poses keep
    their navigation pose's weathers."""
    from lerobot_cil.sim.town import make_town
    from lerobot_cil.sim.weather import TEST_WEATHERS, TRAIN_WEATHERS

    town = make_town("town1")
    tasks = ("straight", "navigation", "navigation_dynamic")
    full = benchmark.benchmark_plan(town, tasks, 4, 0, ("train", "test"))
    rotated = benchmark.benchmark_plan(town, tasks, 4, 0, ("train", "test"), weather_plan="rotated")
    assert len(rotated) == 3 * 4 * 2 and len(full) == 3 * 4 * 6
    assert {(e.task, e.route_id) for e in rotated} == {(e.task, e.route_id) for e in full}
    for task in tasks:
        mine = [e for e in rotated if e.task == task]
        for split, names in (("train", TRAIN_WEATHERS), ("test", TEST_WEATHERS)):
            ws = [e.weather for e in mine if e.split == split]
            assert len(ws) == 4 and set(ws) == set(names)
    # Over 8 poses every pairing of a training and a held-out weather occurs once.
    eight = benchmark.benchmark_plan(town, ("one_turn",), 8, 0, ("train", "test"), weather_plan="rotated")
    pairs = {(e.route_id, e.split): e.weather for e in eight}
    assert len({(pairs[r, "train"], pairs[r, "test"]) for r, _ in pairs}) == 8
    # A weather named in two splits is driven once per pose.
    twice = benchmark.benchmark_plan(
        town, ("one_turn",), 4, 0, ("train", "clear_noon"), weather_plan="rotated"
    )
    assert len(twice) == 4 and len({e.route_id for e in twice}) == 4
    weathers = {(e.route_id, e.split): e.weather for e in rotated if e.task == "navigation"}
    assert weathers == {(e.route_id, e.split): e.weather for e in rotated if e.task == "navigation_dynamic"}
    with pytest.raises(ValueError, match="weather_plan"):
        benchmark.benchmark_plan(town, tasks, 4, 0, ("train",), weather_plan="some")
