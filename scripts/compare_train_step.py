"""The training step of this tree against an older commit's, side by side in one process.

    git worktree add /tmp/old 4fe8e56
    .venv/bin/python scripts/compare_train_step.py --old=/tmp/old --old_dtype=bfloat16

Both policies are built from this tree (the network code is unchanged since 4fe8e56); the old
one gets the old tree's augmentation module, its side-camera selection (two whole-batch
torch.where) and the default (for-each) Adam, eager, in `--old_dtype`. The new one is this tree's
default path. Steps alternate old/new so both see the same machine load; the medians and their
ratio are printed. The machine should be otherwise idle.
"""

import argparse
import importlib.util
import json
import math
import time
import types
from contextlib import nullcontext

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_cil  # noqa: F401  (registers the policy types)
from lerobot_cil.contract import ACTION_KEY, COMMAND_COLUMN, SPEED_COLUMN, STATE_KEY, image_key
from lerobot_cil.experiments.synthetic import write_command_following_dataset


def old_side_cameras(self, batch):
    """4fe8e56's selection of side-camera frames: two torch.where over the whole batch."""
    images = self._center_images(batch)
    target = batch[ACTION_KEY].reshape(images.shape[0], -1).float()
    n = images.shape[0]
    use_side = torch.rand(n) < self.config.side_camera_probability
    which = torch.randint(0, 2, (n,))
    left, right = use_side & (which == 0), use_side & (which == 1)
    images = torch.where(left.view(-1, 1, 1, 1), batch[image_key("left")], images)
    images = torch.where(right.view(-1, 1, 1, 1), batch[image_key("right")], images)
    shift = self.config.side_camera_steering_gain * math.radians(self.config.side_camera_angle_deg)
    target = target.clone()
    target[:, 0] = (target[:, 0] + shift * (left.float() - right.float())).clamp(-1, 1)
    return images, target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old", required=True, help="a worktree of the old commit")
    parser.add_argument("--old_dtype", default="bfloat16", choices=["float32", "bfloat16"])
    parser.add_argument("--steps", type=int, default=20, help="timed steps of each")
    parser.add_argument("--batch_size", type=int, default=120)
    parser.add_argument("--root", default="/tmp/compare_train_step_data")
    args = parser.parse_args()

    root = args.root
    try:
        meta = LeRobotDatasetMetadata("local/compare", root=root)
    except Exception:
        write_command_following_dataset(
            root, episodes=2, frames_per_episode=20, cameras=("center", "left", "right"), use_videos=False
        )
        meta = LeRobotDatasetMetadata("local/compare", root=root)
    spec = importlib.util.spec_from_file_location(
        "old_augmentation", f"{args.old}/lerobot_cil/policies/augmentation.py"
    )
    assert spec is not None and spec.loader is not None
    old_augmentation = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old_augmentation)

    config_class = PreTrainedConfig.get_choice_class("cil_branched")
    new_config = config_class(device="cpu", compile_after_steps=0)  # the default path, compiled now
    new = make_policy(new_config, ds_meta=meta)
    old_config = config_class(device="cpu", dtype=args.old_dtype, compile_model=False)
    old = make_policy(old_config, ds_meta=meta)
    old.load_state_dict(new.state_dict())
    old.augment = old_augmentation.PhotometricAugmentation(old_augmentation.PhotometricAugmentationConfig())
    old._training_images_and_target = types.MethodType(old_side_cameras, old)
    optimizers = {
        "old": torch.optim.Adam(old.parameters(), lr=old_config.optimizer_lr),
        "new": new_config.get_optimizer_preset().build(new.get_optim_params()),
    }
    policies = {"old": old, "new": new}

    g = torch.Generator().manual_seed(0)
    b = args.batch_size
    names = meta.features[STATE_KEY]["names"]
    state = torch.zeros(b, len(names))
    state[:, names.index(COMMAND_COLUMN)] = torch.randint(0, 4, (b,), generator=g).float()
    state[:, names.index(SPEED_COLUMN)] = torch.rand(b, generator=g) * 10
    raw = {image_key(c): torch.rand(b, 3, 88, 200, generator=g) for c in ("center", "left", "right")}
    raw |= {STATE_KEY: state, ACTION_KEY: torch.rand(b, 2, generator=g) * 2 - 1, "task": ["drive"] * b}
    batch = make_pre_post_processors(new_config, dataset_stats=meta.stats)[0](raw)

    def step(name: str) -> float:
        policy, optimizer = policies[name], optimizers[name]
        bf16 = policy.config.dtype == "bfloat16"
        with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext():
            loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optimizer.step()
        optimizer.zero_grad()
        return loss.item()

    for policy in policies.values():
        policy.train()
    start = time.perf_counter()
    step("new")
    step("new")
    warmup = time.perf_counter() - start
    step("old")
    times: dict[str, list[float]] = {"old": [], "new": []}
    for i in range(args.steps):
        for name in ("old", "new") if i % 2 == 0 else ("new", "old"):
            start = time.perf_counter()
            step(name)
            times[name].append(time.perf_counter() - start)
    median = {k: 1000 * sorted(v)[len(v) // 2] for k, v in times.items()}
    print(
        json.dumps(
            {
                "old_dtype": args.old_dtype,
                "new_dtype": new_config.dtype,
                "new_compile_warmup_s": round(warmup, 1),
                "old_step_ms": round(median["old"], 1),
                "new_step_ms": round(median["new"], 1),
                "speedup": round(median["old"] / median["new"], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
