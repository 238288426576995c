"""`lerobot-cil reproduce`: the Table 1 recipes parse as stock LeRobot configs, the tiny profile
runs end to end (collect -> lerobot-train -> benchmark -> table and plots) and a second run
resumes without redoing any stage; the goal columns of the goal-conditional row."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("panda3d")

from lerobot_cil.experiments import reproduce
from lerobot_cil.experiments.recipes import collect_specs, dataset_of, recipe
from lerobot_cil.experiments.reproduce_report import (
    PAPER,
    aggregate,
    mcnemar_exact,
    paired_claims,
    wilson_interval,
)
from lerobot_cil.sim.env import CilTownEnv
from lerobot_cil.sim.world import GOAL_COLUMNS, goal_in_car_frame
from lerobot_cil.training.train_log import parse_loss_line, run_marker, training_curve

RECIPES = Path(__file__).resolve().parent.parent / "recipes"


@pytest.mark.parametrize("row", reproduce.ROWS)
def test_recipe_parses_as_a_train_pipeline_config(row, tmp_path):
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_cil  # noqa: F401  (registers the policy types)

    config = draccus.parse(
        TrainPipelineConfig,
        config_path=str(RECIPES / f"{row}.json"),
        args=[f"--dataset.root={tmp_path}", "--steps=7"],
    )
    assert config.dataset.root == str(tmp_path) and config.steps == 7  # CLI overrides win
    assert config.batch_size == 120 and config.policy.optimizer_lr == 2e-4 and not config.policy.push_to_hub
    policy = config.policy
    expected = {
        "branched": ("cil_branched", "command"),
        "command_input": ("cil_command_input", "command"),
        "non_conditional": ("cil_command_input", "none"),
        "goal_conditional": ("cil_command_input", "goal"),
        "no_noise": ("cil_branched", "command"),
        "no_augmentation": ("cil_branched", "command"),
        "shallow": ("cil_branched", "command"),
    }[row]
    assert (policy.type, policy.conditioning_type()) == expected
    assert policy.use_augmentation == (row != "no_augmentation")
    assert policy.image_module == ("shallow" if row == "shallow" else "paper")
    if row == "goal_conditional":
        assert tuple(policy.goal_columns) == GOAL_COLUMNS
    data = dataset_of(row)
    assert data["goal_columns"] == (row == "goal_conditional")  # the others: the contract's state
    assert data["town"] == "town1" and data["weather"] == "train"
    assert data["noise_fraction"] == (0.0 if row == "no_noise" else 0.1)
    assert row in PAPER


@pytest.mark.parametrize("profile", list(reproduce.PROFILES))
def test_collect_settings_are_valid_collect_flags(profile, tmp_path):
    from lerobot_cil.cli import parse_config
    from lerobot_cil.sim.collect import CollectConfig

    for spec in collect_specs().values():
        argv = reproduce.collect_argv(spec, reproduce.PROFILES[profile], tmp_path / "d")
        args = parse_config(CollectConfig, argv, "collect")
        assert args.town == "town1" and args.weathers == "train"
        assert args.goal_columns == (spec["name"] == "town1_goal")
        assert args.episodes == reproduce.PROFILES[profile].episodes
        assert args.noise_fraction == (0.0 if spec["name"].endswith("no_noise") else 0.1)


def test_goal_vector_is_in_the_cars_frame():
    # Facing +y (north): a goal 10 m north is 10 m ahead; one 5 m west is 5 m to the left.
    assert np.allclose(goal_in_car_frame(0.0, 0.0, np.pi / 2, np.array([0.0, 10.0])), [10.0, 0.0], atol=1e-6)
    assert np.allclose(goal_in_car_frame(0.0, 0.0, np.pi / 2, np.array([-5.0, 0.0])), [0.0, 5.0], atol=1e-6)
    assert np.allclose(goal_in_car_frame(1.0, 2.0, 0.0, np.array([4.0, 1.0])), [3.0, -1.0], atol=1e-6)


def test_env_delivers_the_goal_columns():
    from lerobot_cil.sim.config_env import CilTownEnvConfig

    env = CilTownEnv("town2", route_task="straight", goal_in_state=True, episode_length=2)
    obs, _ = env.reset(seed=1)
    assert obs["agent_pos"].shape == (4,) and env.observation_space.contains(obs)
    s = env.sim.ego.state
    assert np.allclose(obs["agent_pos"][2:], goal_in_car_frame(s.x, s.y, s.yaw, env.sim.goal))
    assert obs["agent_pos"][2] > 5.0  # a straight route: the goal lies ahead
    env.close()
    assert CilTownEnvConfig(goal_in_state=True).features["agent_pos"].shape == (4,)
    assert CilTownEnvConfig().features["agent_pos"].shape == (2,)


def test_reproduce_benchmarks_through_the_benchmark_commands_own_path(tmp_path):
    import dataclasses

    from lerobot_cil.sim import benchmark

    profile = dataclasses.replace(
        reproduce.PROFILES["quick"], tasks=("straight",), weathers=("test",), episodes_per_task=1
    )
    settings = reproduce.benchmark_settings("town2", None, profile, seed=3, dtype="float32")
    ours = reproduce.benchmark_agent(tmp_path / "reproduce.json", settings, None, "cpu")
    cli = tmp_path / "cli.json"
    argv = ["--town=town2", "--expert", "--episodes_per_task=1", "--tasks=straight", "--weathers=test"]
    assert benchmark.main([*argv, "--seed=3", f"--output_file={cli}"]) == 0
    theirs = json.loads(cli.read_text())
    assert set(ours) == set(theirs) and ours["episodes"] == theirs["episodes"]  # one layout, one path
    assert [e["weather"] for e in ours["episodes"]] == ["wet_sunset", "foggy_morning"]
    assert reproduce.finished_with(tmp_path / "reproduce.json", settings)


def test_parse_loss_line():
    line = "INFO 2026-12-12 11:00:00 ot_train.py:641 step:12K smpl:384K ep:800 epch:3.10 loss:0.153 grdn:1.2"
    assert parse_loss_line(line) == (12000, 0.153)
    small = "step:3 smpl:12 ep:0 epch:0.25 loss:1.099 mse_steering.pos:0.5"
    assert parse_loss_line(small) == (3, 1.099)
    assert parse_loss_line("Creating dataset") is None


def _loss_lines(steps: range, loss: float = 0.5) -> list[str]:
    from lerobot.utils.utils import format_big_number

    return [
        f"INFO ot_train.py:641 step:{format_big_number(s)} smpl:{format_big_number(32 * s)} loss:{loss}"
        for s in steps
    ]


def test_training_curve_recovers_exact_steps_past_1k(tmp_path):
    """lerobot-train prints every step from 1,000 to 1,499 as `1K`: the curve counts lines instead."""
    log = tmp_path / "row.log"
    config = "INFO {'log_freq': 25, 'resume': False, 'save_freq': 500}"
    log.write_text("\n".join([config, *_loss_lines(range(25, 1501, 25))]) + "\n")
    steps = [step for step, _ in training_curve(log)]
    assert steps == list(range(25, 1501, 25))
    # A resumed run, after reproduce's marker: it starts after its checkpoint's step (1,000).
    resumed = [
        run_marker(1000, 25),
        "INFO {'log_freq': 25, 'resume': True}",
        *_loss_lines(range(1025, 2001, 25), 0.1),
    ]
    log.write_text("\n".join([config, *_loss_lines(range(25, 1201, 25)), *resumed]) + "\n")
    curve = training_curve(log)
    assert [s for s, _ in curve] == [*range(25, 1201, 25), *range(1025, 2001, 25)]
    assert curve[-1] == (2000, 0.1)
    # Without marker or config, lerobot-train's exact checkpoint lines anchor the steps.
    checkpointed = [*_loss_lines(range(975, 1501, 25)), "INFO Checkpoint policy after step 1500"]
    log.write_text("\n".join(checkpointed) + "\n")
    assert [s for s, _ in training_curve(log, log_freq=25)] == list(range(975, 1501, 25))


def test_the_benchmark_drives_the_checkpoint_validation_chose(tmp_path):
    """Not the last one: the earlier step wins on validation here; a validation made with other
    settings (another model's) does not count."""
    profile = reproduce.PROFILES["standard"]
    bench = reproduce.ReproduceBenchmarkConfig(inference_dtype="float32", inference_backend="onnxruntime")
    args = reproduce.ReproduceConfig(profile="standard", output_dir=str(tmp_path), seed=0, benchmark=bench)
    run = tmp_path / "train" / "branched"
    successes = {500: 2, 1000: 3, 1500: 1}
    for step, k in successes.items():
        model = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        model.mkdir(parents=True)
        (model / "model.safetensors").write_bytes(f"weights of step {step}".encode())
        settings = reproduce.benchmark_settings(
            "town1", model, profile, 0, "float32", "onnxruntime", "validation"
        )
        if step == 1500:
            settings = {**settings, "model": "another model"}  # stale: must be ignored
            k = 4
        val = tmp_path / "val" / "branched" / f"{step:06d}.json"
        val.parent.mkdir(parents=True, exist_ok=True)
        val.write_text(json.dumps({"settings": settings, "episodes": [{"success": i < k} for i in range(4)]}))
    (run / "checkpoints" / "last").symlink_to("001500")
    chosen = reproduce.choose_checkpoint(tmp_path, profile, args, "branched")
    assert chosen == run / "checkpoints" / "001000" / "pretrained_model"
    choice = json.loads((tmp_path / "val" / "branched" / "choice.json").read_text())
    assert choice["step"] == 1000 and set(choice["validation"]) == {"500", "1000"}
    assert reproduce.chosen_checkpoint(tmp_path, "branched") == chosen
    targets = reproduce.benchmark_targets(tmp_path, profile, args, ("branched",))
    assert {t[4] for t in targets if t[0] == "branched"} == {chosen}
    # A tie goes to the later checkpoint.
    (tmp_path / "val" / "branched" / "000500.json").write_text(
        (tmp_path / "val" / "branched" / "000500.json").read_text().replace("false", "true", 1)
    )
    assert reproduce.choose_checkpoint(tmp_path, profile, args, "branched") == chosen


def test_wilson_interval_on_known_values():
    # Wilson (1927) / Newcombe (1998), 95 %: 20 of 32 -> [45.3, 77.1]; 0 of 32 -> [0, 10.7]
    lo, hi = wilson_interval(20, 32)
    assert (round(lo, 1), round(hi, 1)) == (45.3, 77.1)
    lo, hi = wilson_interval(0, 32)
    assert lo == 0.0 and round(hi, 1) == 10.7
    assert wilson_interval(32, 32)[1] == 100.0 and round(wilson_interval(32, 32)[0], 1) == 89.3
    # Exactly 0 and 100 at the ends for any n (at 0 of 108, rounding once left 1.7e-16 %, and
    # the success plot's error bars refused the negative length).
    for n in range(1, 200):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 100.0


def test_aggregate_counts_per_task_and_cars_that_never_started():
    def episode(
        task, success, distance, infractions=0, weather="clear_noon", split="train", end=None, stalls=()
    ):
        return {
            "task": task,
            "weather": weather,
            "split": split,
            "success": success,
            "end": end or ("goal" if success else "timeout"),
            "distance_m": distance,
            "infractions": {"sidewalk": infractions},
            "stalls": [list(x) for x in stalls],
        }

    cell = aggregate(
        {
            "episodes": [
                episode("straight", True, 80.0),
                episode("straight", False, 0.2),  # stood still until the timeout
                episode("one_turn", False, 40.0, infractions=2, weather="wet_sunset", split="test"),
                episode("one_turn", True, 90.0, weather="wet_sunset", split="test", stalls=[(3.0, 4.5)]),
            ]
        }
    )
    assert cell["ended_blocked"] == 0 and cell["longest_stall_before_success_s"] == 4.5
    blocked = aggregate({"episodes": [episode("straight", False, 30.0, end="blocked", stalls=[(2.0, 10.0)])]})
    assert blocked["ended_blocked"] == 1 and blocked["longest_stall_before_success_s"] == 0.0
    assert cell["successes"] == 2 and cell["success_rate"] == 50.0
    assert cell["by_task"] == {
        "straight": {"successes": 1, "episodes": 2},
        "one_turn": {"successes": 1, "episodes": 2},
    }
    assert cell["by_weather"] == {
        "clear_noon": {"split": "train", "successes": 1, "episodes": 2},
        "wet_sunset": {"split": "test", "successes": 1, "episodes": 2},
    }
    assert cell["by_split"] == {
        "train": {"successes": 1, "episodes": 2},
        "test": {"successes": 1, "episodes": 2},
    }
    assert cell["never_moved"] == 1
    assert cell["infractions"] == 2 and math.isclose(cell["km_driven"], 0.2102)


def test_exact_mcnemar_on_known_values():
    assert mcnemar_exact(5, 0) == 2 / 2**5  # all five discordant episodes one way: 0.0625
    assert math.isclose(mcnemar_exact(9, 7), 2 * 26333 / 2**16)  # sum of C(16, 0..7) = 26333
    assert mcnemar_exact(7, 9) == mcnemar_exact(9, 7) and mcnemar_exact(0, 0) == 1.0


def test_paired_claims_compare_the_same_episodes(tmp_path):
    def write(agent, town, successes):
        episodes = [
            {
                "task": "one_turn",
                "route_id": f"one_turn-{k:03d}",
                "weather": "clear_noon",
                "split": "train",
                "success": ok,
            }
            for k, ok in enumerate(successes)
        ]
        path = tmp_path / "bench" / agent / f"{town}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"episodes": episodes}))

    for town in ("town1", "town2"):
        write("branched", town, [True] * 6 + [False] * 2)
        write("non_conditional", town, [False] * 6 + [True, False])
    rows = ("branched", "non_conditional")
    (claim,) = [c for c in paired_claims(tmp_path, rows) if "non-conditional" in c["claim"]]
    assert (claim["episodes"], claim["only_better"], claim["only_worse"]) == (16, 12, 2)
    assert math.isclose(claim["p"], mcnemar_exact(12, 2)) and claim["supported"]
    # One weather per pose here, so the pose-level test sees the same split.
    assert (claim["poses"], claim["poses_better"], claim["poses_worse"]) == (16, 12, 2)
    assert claim["supported_by_poses"]
    assert not [c for c in paired_claims(tmp_path, rows) if "command input" in c["claim"]]  # not benchmarked
    # A claim the profile cannot test is said, not dropped: here no held-out weathers, and a row
    # that drove other episodes.
    write("no_augmentation", "town1", [True] * 8)
    write("no_augmentation", "town2", [True] * 7)
    claims = {c["claim"]: c for c in paired_claims(tmp_path, (*rows, "no_augmentation"))}
    assert (
        claims["no augmentation < branched, held-out weathers"]["untested"]
        == "no such episodes in this profile"
    )
    assert claims["no augmentation < branched, in town2"]["untested"] == "the rows drove different episodes"
    assert not claims["no augmentation < branched, in town2"]["supported"]


def test_a_claim_with_seeds_averages_them_per_pose_and_reports_each(tmp_path):
    """Three seeds of branched against three of command input: a pose counts once, each row's
    successes there averaged over its seeds; the episode test pairs the seeds in order."""

    def write(agent, successes):
        for town in ("town1", "town2"):
            episodes = [
                {
                    "task": "straight",
                    "route_id": f"straight-{k:03d}",
                    "weather": w,
                    "split": split,
                    "success": ok,
                }
                for k, ok in enumerate(successes)
                for w, split in (("clear_noon", "train"), ("wet_sunset", "test"))
            ]
            path = tmp_path / "bench" / agent / f"{town}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"episodes": episodes}))

    # 10 poses per town. Branched's seeds complete poses 0-5, 0-5 and 0-2; command input's 0-3,
    # 0-3 and 0-9 (one lucky seed).
    runs = (
        "branched",
        "branched_seed1",
        "branched_seed2",
        "command_input",
        "command_input_seed1",
        "command_input_seed2",
    )
    for run, n in zip(runs, (6, 6, 3, 4, 4, 10), strict=True):
        write(run, [k < n for k in range(10)])
    (claim,) = [c for c in paired_claims(tmp_path, runs) if c["claim"] == "branched > command input"]
    assert claim["primary"] == "2" and claim["seeds"] == [3, 3] and claim["episodes"] == 40
    assert claim["better_success_by_seed"] == [60.0, 60.0, 30.0]
    assert claim["worse_success_by_seed"] == [40.0, 40.0, 100.0]
    assert (claim["seed_pairs_ahead"], claim["seed_pairs"]) == (4, 9)
    # Per pose and town, seeds averaged: 0-2 tie (1 against 1), 3 command input (2/3 against 1),
    # 4-5 branched (2/3 against 1/3), 6-9 command input (0 against 1/3).
    assert (claim["poses"], claim["poses_better"], claim["poses_worse"]) == (20, 4, 10)
    assert claim["verdict"] == "not resolved" and not claim["supported_by_poses"]
    # Episodes, seeds paired in order: (60 vs 40) twice, then (30 vs 100).
    assert (claim["only_better"], claim["only_worse"]) == (2 * 2 * 2 * 2, 2 * 2 * 7)


def test_the_paper_claims_combine_their_parts():
    from lerobot_cil.experiments.reproduce_report import paper_claims

    def claims(**verdicts):
        return [{"primary": k.replace("c", ""), "verdict": v} for k, v in verdicts.items()]

    both = paper_claims(
        claims(c1a="supported", c1b="supported", c2="reversed", c3="not resolved", c4="supported")
    )
    assert both["verdicts"] == {
        "1": "supported",
        "2": "reversed",
        "3": "not resolved",
        "4": "supported",
        "5": "not tested",
    }
    assert (both["resolved"], both["tested"]) == (3, 4)
    assert paper_claims(claims(c1a="supported", c1b="not resolved"))["verdicts"]["1"] == "not resolved"
    assert paper_claims(claims(c1a="supported", c1b="reversed"))["verdicts"]["1"] == "reversed"
    assert paper_claims(claims(c1a="supported"))["verdicts"]["1"] == "not tested"  # 1b missing


def test_the_pose_level_test_counts_a_pose_once_whatever_its_weathers():
    from lerobot_cil.experiments.reproduce_report import sign_test_by_pose

    weathers = ("clear_noon", "overcast", "wet_dark", "sunset")
    # Pose 0: a completes it under 4 weathers, b under 1; pose 1: both under 2 (a tie, dropped);
    # pose 2: b under 3, a under 2.
    counts = {0: (4, 1), 1: (2, 2), 2: (2, 3)}
    a, b = {}, {}
    for pose, (na, nb) in counts.items():
        for k, w in enumerate(weathers):
            key = ("town1", "one_turn", f"one_turn-{pose:03d}", w)
            a[key], b[key] = k < na, k < nb
    assert sign_test_by_pose(a, b) == (1, 1, 1.0)
    # Ten poses that a completes under every weather and b under none: p = 2 / 2**10.
    a = {("town2", "straight", f"straight-{p:03d}", w): True for p in range(10) for w in weathers}
    b = dict.fromkeys(a, False)
    assert sign_test_by_pose(a, b) == (10, 0, 2 / 2**10)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    assert reproduce.main(["--profile=tiny", f"--output_dir={out}"]) == 0
    return out


def test_tiny_profile_end_to_end(tiny_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tiny_run
    profile = reproduce.PROFILES["tiny"]
    rows = profile.runs(profile.rows)  # branched twice (two training seeds), goal_conditional
    assert rows == ("branched", "branched_seed1", "goal_conditional")
    for name in (
        "table.md",
        "results.json",
        "success.png",
        "training.png",
        "learning.png",
        "map.png",
        "profile.json",
    ):
        assert (out / name).stat().st_size > 0, name
    for name, state in (("town1", []), ("town1_goal", list(GOAL_COLUMNS))):
        dataset = LeRobotDataset(f"local/cil_{name}", root=out / "data" / name)
        assert dataset.meta.features["observation.state"]["names"] == ["speed.vel", "command.pos", *state]
    results = json.loads((out / "results.json").read_text())
    assert set(results["agents"]) == {"expert", *rows}
    for agent in ("expert", *rows):
        for town in ("town1", "town2"):
            cell = results["agents"][agent][town]
            assert cell["episodes"] == 4  # one pose under each of the 4 training weathers
            assert math.isfinite(cell["success_rate"]) and 0.0 <= cell["success_rate"] <= 100.0
            assert math.isfinite(cell["km_driven"]) and cell["km_driven"] >= 0.0
            bench = json.loads((out / "bench" / agent / f"{town}.json").read_text())
            assert bench["results"]["train"]["straight"]["episodes"] == 4
    assert results["agents"]["expert"]["town1"]["success_rate"] == 100.0  # the ceiling drives
    for row in rows:
        assert results["agents"][row]["final_loss"] is not None
        assert training_curve(out / "train" / f"{row}.log")  # the curve comes from the log
    assert results["map_agent"] == "branched"
    # Each checkpoint (steps 1 and 2) drove the validation poses; the best one the benchmark.
    for row in rows:
        scores = {}
        for step in (1, 2):
            val = json.loads((out / "val" / row / f"{step:06d}.json").read_text())
            assert val["settings"]["poses"] == "validation" and len(val["episodes"]) == 2
            assert all(e["route_id"].startswith("val-straight-") for e in val["episodes"])
            scores[step] = sum(e["success"] for e in val["episodes"])
        choice = json.loads((out / "val" / row / "choice.json").read_text())
        assert choice["step"] == max(scores, key=lambda k: (scores[k], k))
        assert results["agents"][row]["validation"] == choice
        chosen = out / "train" / row / "checkpoints" / f"{choice['step']:06d}" / "pretrained_model"
        bench = json.loads((out / "bench" / row / "town1.json").read_text())
        assert bench["settings"]["model"] == reproduce.fingerprint(chosen)
    table = (out / "table.md").read_text().splitlines()
    for label in ("Ours branched", "Goal-conditional", "Expert (ceiling)"):
        line = next(t for t in table if t.startswith(f"| {label} |"))
        success = [c.strip() for c in line.split("|")[2:4]]
        assert all(c.endswith("%") and math.isfinite(float(c[:-1])) for c in success), line
    assert "| 88% / 64% |" in next(t for t in table if t.startswith("| Ours branched |"))
    # The second seed: its own lerobot-train --seed, its fields in every episode, the seeds table.
    for run, seed in (("branched", 1000), ("branched_seed1", 1001)):
        config = reproduce.checkpoint_of(out / "train" / run) / "train_config.json"
        assert json.loads(config.read_text())["seed"] == seed
    for run, seed in (("branched", 1000), ("branched_seed1", 1001)):
        choice = json.loads((out / "val" / run / "choice.json").read_text())
        for e in json.loads((out / "bench" / run / "town2.json").read_text())["episodes"]:
            assert (e["row"], e["training_seed"], e["checkpoint_step"]) == ("branched", seed, choice["step"])
            score = choice["validation"][str(choice["step"])]
            assert e["validation_success"] == score["success"] / score["episodes"]
    assert results["seeds"]["branched"]["training_seeds"] == [1000, 1001]
    assert any(t.startswith("| Ours branched (seed 2) |") for t in table)
    assert any(t.startswith("| Ours branched | 1000, 1001 |") for t in table)


def test_every_agent_of_a_run_drove_the_same_episodes(tiny_run):
    # What the paired tests rest on, read from the run's own JSONs: the same poses, weathers and
    # routes for every row and the expert, and settings that differ only by who drove.
    def episodes(agent, town):
        bench = json.loads((tiny_run / "bench" / agent / f"{town}.json").read_text())
        keys = [
            (e["task"], e["route_id"], e["weather"], e["split"], round(e["route_length_m"], 6))
            for e in bench["episodes"]
        ]
        return keys, bench["settings"]

    for town in ("town1", "town2"):
        reference, expert = episodes("expert", town)
        assert len(set(reference)) == len(reference) == 4
        profile = reproduce.PROFILES["tiny"]
        for row in profile.runs(profile.rows):
            keys, settings = episodes(row, town)
            assert keys == reference, row
            assert {k for k in settings if settings[k] != expert.get(k)} == {
                "agent",
                "model",
                "dtype",
                "backend",
                "episode_fields",
            }


def test_the_benchmark_command_drives_a_goal_conditional_checkpoint(tiny_run, tmp_path):
    """Its state columns come from the checkpoint: [speed, command, goal.x, goal.y] here."""
    from lerobot_cil.sim import benchmark
    from lerobot_cil.sim.agents import PolicyAgent

    checkpoint = reproduce.checkpoint_of(tiny_run / "train" / "goal_conditional")
    agent = PolicyAgent(str(checkpoint))
    assert agent.state_names == ("speed.vel", "command.pos", *GOAL_COLUMNS)
    assert agent.policy.config.resolved_inference_dtype() == "float32"  # batch-1 inference in float32
    output = tmp_path / "goal.json"
    argv = [f"--policy.path={checkpoint}", "--town=town1", "--tasks=straight", "--weathers=test"]
    assert benchmark.main([*argv, "--episodes_per_task=1", f"--output_file={output}"]) == 0
    assert json.loads(output.read_text())["results"]["test"]["straight"]["episodes"] == 2


def test_second_run_resumes_without_redoing_any_stage(tiny_run, monkeypatch, caplog):
    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    from lerobot_cil.sim import collect

    monkeypatch.setattr(collect, "main", must_not_run)
    monkeypatch.setattr(reproduce.subprocess, "Popen", must_not_run)  # lerobot-train
    # The benchmarks run in worker processes, where a patched benchmark_agent would not reach:
    # the stage must find nothing to do.
    monkeypatch.setattr(reproduce, "run_benchmarks", lambda jobs, workers: jobs and must_not_run())
    checkpoint = reproduce.checkpoint_of(tiny_run / "train" / "branched") / "model.safetensors"
    before = checkpoint.stat().st_mtime_ns
    assert reproduce.main(["--profile=tiny", f"--output_dir={tiny_run}"]) == 0
    assert checkpoint.stat().st_mtime_ns == before
    assert (tiny_run / "table.md").exists()
    # Each stage says what it found (at INFO, whatever a LeRobot import did to the root logger).
    assert "train branched: done" in caplog.text and "benchmark expert in town1: done" in caplog.text


def test_parallel_benchmarks_report_every_failure_and_keep_the_rest(tmp_path):
    # Two worker processes: a good job (the expert) and one whose checkpoint does not exist; the
    # good one's JSON is written, and the stage fails naming the bad one.
    profile = reproduce.PROFILES["tiny"]
    good = tmp_path / "expert.json"
    settings = reproduce.benchmark_settings("town1", None, profile, 0, None)
    bad = tmp_path / "missing.json"
    missing = tmp_path / "no_such_checkpoint"
    bad_settings = {**settings, "agent": str(missing), "dtype": "float32", "backend": "torch"}
    with pytest.raises(RuntimeError, match=r"missing\.json"):
        reproduce.run_benchmarks(
            [(good, settings, None, "cpu"), (bad, bad_settings, missing, "cpu")], workers=2
        )
    assert json.loads(good.read_text())["settings"]["agent"] == "expert"
    assert not bad.exists()


def test_a_folder_of_another_profile_is_refused(tiny_run, capsys):
    assert reproduce.main(["--profile=quick", f"--output_dir={tiny_run}"]) == 2
    assert "profile 'tiny'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["--profile=tiny", f"--output_dir={tiny_run}", "--rows=branched,bogus"])


def test_the_old_flag_names_still_work_with_a_warning(monkeypatch, capsys):
    from lerobot_cil.cli import parse_config

    monkeypatch.delenv("LEROBOT_CIL_STRICT_FLAGS")
    argv = ["--output=out", "--benchmark_dtype=bfloat16", "--workers", "3", "--device=cpu"]
    cfg = parse_config(reproduce.ReproduceConfig, argv, "reproduce")
    assert cfg.output_dir == "out" and cfg.benchmark.inference_dtype == "bfloat16"
    assert cfg.benchmark.workers == 3 and cfg.benchmark.device == "cpu"
    assert "--benchmark_dtype is now --benchmark.inference_dtype" in capsys.readouterr().err


def test_a_changed_setting_reruns_only_what_it_changes(tiny_run, monkeypatch):
    """Resume is keyed: another --seed re-runs the benchmarks (never reports the old numbers),
    but not the data or the training."""

    def must_not_run(*args, **kwargs):
        raise AssertionError("a stage that the seed does not change ran again")

    from lerobot_cil.sim import collect

    monkeypatch.setattr(collect, "main", must_not_run)
    monkeypatch.setattr(reproduce.subprocess, "Popen", must_not_run)
    ran = []
    real = reproduce.benchmark_agent
    monkeypatch.setattr(reproduce, "benchmark_agent", lambda *a: ran.append(a[0]) or real(*a))
    out = tiny_run
    # One process, so that the patched benchmark_agent is the one that runs.
    argv = ["--profile=tiny", f"--output_dir={out}", "--seed=1", "--rows=branched", "--benchmark.workers=1"]
    assert reproduce.main(argv) == 0
    assert sorted(p.parent.name + "/" + p.name for p in ran) == [
        "branched/000001.json",  # the validation poses change with the seed (none a benchmark pose)
        "branched/000002.json",
        "branched/town1.json",
        "branched/town2.json",
        "branched_seed1/000001.json",  # --rows=branched: every training seed of the row
        "branched_seed1/000002.json",
        "branched_seed1/town1.json",
        "branched_seed1/town2.json",
        "expert/town1.json",
        "expert/town2.json",
    ]
    assert json.loads((out / "bench" / "branched" / "town1.json").read_text())["settings"]["seed"] == 1


@pytest.mark.slow
def test_a_stopped_training_row_resumes_from_its_checkpoint(tiny_run, tmp_path):
    import dataclasses

    profile = dataclasses.replace(reproduce.PROFILES["tiny"], steps=2, save_freq=1)
    run = tmp_path / "branched"
    key = {"collect": "the tiny data"}
    reproduce.train_stage("branched", profile, tiny_run / "data" / "town1", run, key)
    assert reproduce.trained_steps(run) == 2
    # As if stopped after the first checkpoint: `last` points at step 1.
    last = run / "checkpoints" / "last"
    last.unlink()
    last.symlink_to(next(p for p in (run / "checkpoints").iterdir() if p.name.endswith("1")).name)
    assert reproduce.trained_steps(run) == 1
    reproduce.train_stage("branched", profile, tiny_run / "data" / "town1", run, key)
    assert reproduce.trained_steps(run) == 2
    log = run.with_suffix(".log")
    assert "'resume': True" in log.read_text()  # stock lerobot-train resumed ...
    steps = [step for step, _ in training_curve(log)]
    assert steps == [1, 2, 2]  # ... at step 1, and the log goes on


def test_a_failing_lerobot_train_is_reported(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(reproduce, "collect_stage", lambda *a: None)
    monkeypatch.setattr(reproduce, "lerobot_train_script", lambda: "false")  # exits 1
    assert reproduce.main(["--profile=tiny", f"--output_dir={tmp_path}", "--rows=shallow"]) == 1
    assert "lerobot-train failed for shallow" in capsys.readouterr().err
    assert (tmp_path / "train" / "shallow.log").exists() and not (tmp_path / "table.md").exists()


@pytest.mark.parametrize("profile", sorted(reproduce.PROFILES))
def test_profile_policy_overrides_name_fields_of_every_rows_policy(profile, tmp_path):
    # The quick profile's lighter dropout reaches lerobot-train as --policy.* flags; a renamed
    # config field would otherwise only fail three quarters of an hour into a run.
    from dataclasses import fields

    from lerobot.configs import PreTrainedConfig

    import lerobot_cil  # noqa: F401

    p = reproduce.PROFILES[profile]
    for row in p.rows:
        command = reproduce.fresh_train_command(row, p, tmp_path / "data", tmp_path / row)
        assert command[1] == f"--config_path={RECIPES / f'{row}.json'}"
        assert f"--steps={p.steps}" in command
        assert command[len(command) - len(p.train_args) :] == list(p.train_args)
        names = {f.name for f in fields(PreTrainedConfig.get_choice_class(recipe(row)["policy"]["type"]))}
        for flag in p.train_args:
            key, _, value = flag.removeprefix("--").partition("=")
            assert key.startswith("policy.") and key.removeprefix("policy.") in names, flag
            assert value, flag


@pytest.mark.parametrize("profile", sorted(reproduce.PROFILES))
def test_every_row_of_a_profile_shares_data_steps_and_routes(profile, tmp_path):
    from lerobot_cil.experiments.reproduce import TOWNS, benchmark_settings, collect_argv, fresh_train_command

    p = reproduce.PROFILES[profile]
    # Data: every row's dataset is collected with the same flags, but for the row's own change
    # (the goal columns of goal_conditional, no noise for no_noise): the same seed, so the same
    # routes, traffic and weathers.
    own = ("--dataset.repo_id", "--dataset.root", "--goal_columns", "--noise_fraction")
    flags = {
        row: [a for a in collect_argv(dataset_of(row), p, tmp_path) if not a.startswith(own)]
        for row in p.rows
    }
    assert all(f == flags[p.rows[0]] for f in flags.values()), flags
    assert any(f.startswith("--seed=") for f in flags[p.rows[0]])
    # Training: the same steps, batch, workers and regularization flags after each row's recipe,
    # and recipes that agree on everything but the row's own policy change.
    commands = {row: fresh_train_command(row, p, tmp_path / "data", tmp_path / "run")[2:] for row in p.rows}
    assert all(c == commands[p.rows[0]] for c in commands.values())
    shared = ("batch_size", "steps", "seed", "num_workers", "save_freq", "log_freq")
    for row in p.rows:
        r = recipe(row)
        assert {k: r[k] for k in shared} == {k: recipe("branched")[k] for k in shared}, row
        assert (r["policy"]["optimizer_lr"], r["policy"]["dtype"]) == (2e-4, "auto"), row
    # Routes: a row's benchmark key differs from another's only by which model drives.
    checkpoints = []
    for row in p.rows[:2]:
        (tmp_path / row).mkdir()
        (tmp_path / row / "model.safetensors").write_bytes(row.encode())
        checkpoints.append(tmp_path / row)
    for town in TOWNS:
        a, b = (benchmark_settings(town, c, p, 0, "float32", p.bench_backend) for c in checkpoints)
        assert {k for k in a if a[k] != b[k]} == {"agent", "model"}
        expert = benchmark_settings(town, None, p, 0, "float32")
        assert {k for k in a if a[k] != expert[k]} == {"agent", "model", "dtype", "backend"}


def test_the_standard_profile_has_the_episodes_for_a_10_point_interval():
    # A 95 % Wilson interval no wider than +-10 points at any success rate (widest at 50 %) needs
    # about 96 episodes per row and town; the standard profile drives at least that many, with
    # straight, one-turn and navigation routes, under training and held-out weathers.
    from lerobot_cil.experiments.reproduce import TOWNS
    from lerobot_cil.sim.weather import weather_names

    p = reproduce.PROFILES["standard"]
    assert {"straight", "one_turn", "navigation"} <= set(p.tasks)
    # CoRL2017's four conditions: training town / new town, training / held-out weathers.
    assert p.splits("town1") == p.splits("town2") == ("train", "test")
    for town in TOWNS:
        n = len(p.tasks) * p.episodes_per_task * sum(len(weather_names(s)) for s in p.splits(town))
        low, high = wilson_interval(n // 2, n)
        assert (high - low) / 2 <= 10.0, (town, n)
    assert set(p.rows) == set(reproduce.ROWS)


def test_the_training_key_holds_no_absolute_path():
    # A moved checkout or output folder must not make resume delete and retrain finished rows.
    p = reproduce.PROFILES["standard"]
    key = json.dumps(reproduce.train_key("branched", p, {"collect": ["--seed=0"]}))
    assert str(RECIPES.parent) not in key and "DATA" in key
    assert reproduce.train_key("branched", p, {}) != reproduce.train_key(
        "shallow", p, {}
    )  # the recipe counts


def test_the_standard_profile_benchmarks_many_poses_with_seeds_in_traffic():
    """Issue 30's design: the two leading rows with 3 seeds, 30 poses per town each under one
    training and one held-out weather, navigation in traffic on the navigation poses."""
    from lerobot_cil.sim import benchmark
    from lerobot_cil.sim.town import make_town

    profile = reproduce.PROFILES["standard"]
    runs = profile.runs(profile.rows)
    assert len(runs) == 11 and {"command_input_seed2", "branched_seed2"} <= set(runs)
    for town_name in reproduce.TOWNS:
        town = make_town(town_name)
        plan = benchmark.benchmark_plan(
            town,
            profile.tasks,
            profile.episodes_per_task,
            0,
            profile.splits(town_name),
            "benchmark",
            profile.weather_plan,
        )
        assert len(plan) == 80 and len({e.route_id for e in plan}) == 30
        assert {e.split for e in plan} == {"train", "test"} and "navigation_dynamic" in {e.task for e in plan}
    settings = reproduce.benchmark_settings("town2", None, profile, 0, None)
    assert settings["weather_plan"] == "rotated" and settings["end_when_blocked_s"] == 10.0
