"""Shared fixtures: small LeRobot datasets in the contract's schema, written once per session."""

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_cil.synthetic import observation_batch, random_scenes, write_command_following_dataset

# torchcodec cannot load without the system FFmpeg; LeRobot then falls back to PyAV with a long
# warning on every dataset. The fallback is what these tests exercise.
logging.getLogger("lerobot").setLevel(logging.ERROR)


@pytest.fixture(scope="session")
def three_camera_dataset(tmp_path_factory) -> Path:
    """2 episodes x 20 frames, center/left/right as AV1 video: what the truck and simulator record."""
    root = tmp_path_factory.mktemp("datasets") / "three_cameras"
    write_command_following_dataset(
        root,
        repo_id="local/three_cameras",
        episodes=2,
        frames_per_episode=20,
        cameras=("center", "left", "right"),
    )
    return root


@pytest.fixture(scope="session")
def command_dataset(tmp_path_factory) -> Path:
    """6 episodes x 80 frames of the command-following task, one camera, image storage."""
    root = tmp_path_factory.mktemp("datasets") / "command_following"
    write_command_following_dataset(
        root, repo_id="local/command_following", episodes=6, frames_per_episode=80, use_videos=False, seed=1
    )
    return root


def load(root: Path, repo_id: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def env_observations(command: int, count: int, seed: int = 123) -> tuple[dict[str, torch.Tensor], list]:
    """A batch of held-out frames as an env would hand them over (float images, float state)."""
    scenes = random_scenes(np.random.default_rng(seed), count, command=command)
    return observation_batch(scenes), scenes
