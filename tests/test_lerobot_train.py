"""Stock `lerobot-train`, in a subprocess, trains both policy types; checkpoints load back."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import env_observations, load
from helpers import batch_of, build

from lerobot_cil.contract import LEFT
from lerobot_cil.experiments.synthetic import write_command_following_dataset
from lerobot_cil.policies import BranchedCILConfig
from lerobot_cil.policies.processor_cil import COMMAND_KEY

TRUCK_DIAGNOSTICS = ("steering_noise.pos", "takeover.pos")
LEROBOT_TRAIN = str(Path(sys.executable).with_name("lerobot-train"))


def lerobot_train(*args: str, output_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(
        [
            LEROBOT_TRAIN,
            f"--output_dir={output_dir}",
            "--policy.device=cpu",
            "--num_workers=0",
            "--wandb.enable=false",
            "--log_freq=1",
            *args,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    return result


def load_checkpoint(path: Path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(config.type).from_pretrained(path)
    pre, post = make_pre_post_processors(config, pretrained_path=str(path))
    return policy, pre, post


@pytest.mark.parametrize("policy_type", ["cil_branched", "cil_command_input"])
def test_lerobot_train_leaves_a_loadable_checkpoint(three_camera_dataset, tmp_path, policy_type):
    out = tmp_path / "train"
    result = lerobot_train(
        f"--policy.type={policy_type}",
        "--dataset.repo_id=local/three_cameras",
        f"--dataset.root={three_camera_dataset}",
        "--steps=3",
        "--batch_size=4",
        "--save_freq=3",
        output_dir=out,
    )
    assert "mse_steering.pos" in result.stdout + result.stderr  # the policy's own loss terms are logged
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    policy, pre, post = load_checkpoint(checkpoint)
    assert policy.name == policy_type and not policy.training
    assert policy.config.state_names == ["speed.vel", "command.pos"]
    observations, _ = env_observations(LEFT, count=2)
    action = post(policy.select_action(pre(observations)))
    assert action.shape == (2, 2) and torch.isfinite(action).all()


def test_fine_tuning_takes_the_new_datasets_stats_and_columns(three_camera_dataset, tmp_path):
    """`--policy.path` on another robot's data: 4 state columns, speeds 3x as high."""
    first = tmp_path / "first"
    lerobot_train(
        "--policy.type=cil_branched",
        "--policy.dtype=bfloat16",
        "--dataset.repo_id=local/three_cameras",
        f"--dataset.root={three_camera_dataset}",
        "--steps=2",
        "--batch_size=4",
        "--save_freq=2",
        output_dir=first,
    )
    base = first / "checkpoints" / "last" / "pretrained_model"
    truck_root = tmp_path / "truck"
    truck = write_command_following_dataset(
        truck_root,
        repo_id="local/truck_like",
        episodes=1,
        frames_per_episode=12,
        use_videos=False,
        extra_state=TRUCK_DIAGNOSTICS,
        speed_scale=3.0,
        seed=5,
    )
    second = tmp_path / "second"
    lerobot_train(
        f"--policy.path={base}",
        "--dataset.repo_id=local/truck_like",
        f"--dataset.root={truck_root}",
        "--steps=2",
        "--batch_size=4",
        "--save_freq=2",
        output_dir=second,
    )
    tuned, pre, post = load_checkpoint(second / "checkpoints" / "last" / "pretrained_model")
    original, _, _ = load_checkpoint(base)
    assert tuned.config.dtype == "bfloat16"
    changed = [
        not torch.equal(a, b)
        for a, b in zip(tuned.state_dict().values(), original.state_dict().values(), strict=True)
    ]
    assert any(changed), "fine-tuning left every weight as it was"
    # The post-processing's m/s are the new dataset's, not the checkpoint's.
    stats = truck.meta.stats["observation.state"]
    assert tuned.speed_mean.item() == pytest.approx(float(stats["mean"][0]), rel=1e-5)
    assert tuned.speed_std.item() == pytest.approx(float(stats["std"][0]), rel=1e-5)
    assert abs(tuned.speed_mean.item() - original.speed_mean.item()) > 1.0
    # The processors read the new layout: the command from its column, all 4 columns expected.
    assert tuned.config.state_names == ["speed.vel", "command.pos", *TRUCK_DIAGNOSTICS]
    observations, _ = env_observations(LEFT, count=2)
    observations["observation.state"] = torch.tensor([[3.0, LEFT, 0.0, 1.0]] * 2)
    batch = pre(dict(observations))
    assert batch[COMMAND_KEY].tolist() == [LEFT, LEFT]
    assert torch.isfinite(post(tuned.select_action(batch))).all()


def test_save_pretrained_round_trip_with_processors(three_camera_dataset, tmp_path):
    dataset = load(three_camera_dataset, "local/three_cameras")
    policy, pre, post = build(BranchedCILConfig, dataset, crop_top=0.1, brake_threshold=0.05)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, pre2, post2 = load_checkpoint(tmp_path)
    assert loaded.config.crop_top == 0.1 and loaded.config.brake_threshold == 0.05
    assert loaded.speed_mean == policy.speed_mean and loaded.speed_std == policy.speed_std
    policy.eval()
    batch = batch_of(dataset, 3)
    torch.testing.assert_close(
        post2(loaded.select_action(pre2(dict(batch)))), post(policy.select_action(pre(dict(batch))))
    )
    shutil.rmtree(tmp_path)
