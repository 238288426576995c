"""A small generated driving dataset in which only the command tells which way to go.

Each frame is a drawn road seen from the car: a lane whose centre is offset from the car, and,
when a command other than `follow` is active, a crossing road ahead. The expert's steering is
the command's turn plus a correction towards the lane centre; its throttle holds a target speed
that is lower for turns. At an intersection the image cannot say whether to turn left, go
straight or turn right: a non-conditional network can only average, a conditional one obeys.
It stands in for the simulator where a tiny, fast, fully controlled dataset is what is needed.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_cil.contract import (
    ACTION_KEY,
    FOLLOW,
    LEFT,
    NUM_COMMANDS,
    RIGHT,
    STATE_KEY,
    image_key,
)
from lerobot_cil.dataset import contract_features, create_dataset

TURN_STEERING = {FOLLOW: 0.0, LEFT: -0.6, 2: 0.0, RIGHT: 0.6}  # 2 = straight
TARGET_SPEED = {FOLLOW: 6.0, LEFT: 3.0, 2: 6.0, RIGHT: 3.0}  # m/s
LANE_GAIN = 0.3  # steering per unit of lane offset, back towards the centre
SPEED_GAIN = 0.4  # throttle per m/s of speed error
SIDE_CAMERA_SHIFT = 0.35  # a +-30 degree camera sees the road shifted by this share of the width


@dataclass
class Scene:
    offset: float  # lane offset of the car in [-1, 1] (positive: car right of the lane centre)
    command: int
    speed: float  # m/s
    style: int  # colour variant


def expert_action(scene: Scene) -> tuple[float, float]:
    steering = TURN_STEERING[scene.command] - LANE_GAIN * scene.offset
    throttle = SPEED_GAIN * (TARGET_SPEED[scene.command] - scene.speed)
    return float(np.clip(steering, -1, 1)), float(np.clip(throttle, -1, 1))


_STYLES = [  # (sky, ground, road, marking) RGB
    ((150, 190, 235), (70, 130, 60), (90, 90, 95), (240, 240, 240)),
    ((190, 190, 200), (110, 120, 80), (70, 70, 75), (230, 220, 120)),
    ((120, 150, 200), (60, 100, 70), (105, 100, 100), (250, 250, 250)),
]


def render(scene: Scene, height: int = 88, width: int = 200, camera_shift: float = 0.0) -> np.ndarray:
    """An H x W x 3 uint8 frame. `camera_shift` moves the road sideways (side cameras)."""
    sky, ground, road, marking = (np.array(c, dtype=np.uint8) for c in _STYLES[scene.style % len(_STYLES)])
    frame = np.empty((height, width, 3), dtype=np.uint8)
    horizon = int(height * 0.35)
    frame[:horizon] = sky
    frame[horizon:] = ground
    rows = np.arange(horizon, height)
    depth = (rows - horizon + 1) / (height - horizon)  # 0 at the horizon, 1 at the bottom
    # A car right of the lane centre sees the lane to its left, more so close to the car.
    centre = width * (0.5 + camera_shift) - scene.offset * width * 0.3 * depth
    half = width * (0.04 + 0.36 * depth)
    cols = np.arange(width)[None, :]
    on_road = np.abs(cols - centre[:, None]) < half[:, None]
    frame[horizon:][on_road] = road
    dash = ((rows // 4) % 2 == 0)[:, None]
    on_marking = (np.abs(cols - centre[:, None]) < np.maximum(1.0, half[:, None] * 0.04)) & dash
    frame[horizon:][on_marking] = marking
    if scene.command != FOLLOW:  # a crossing road ahead
        top = horizon + int((height - horizon) * 0.25)
        frame[top : top + max(2, (height - horizon) // 6)] = road
    return frame


def random_scenes(rng: np.random.Generator, count: int, command: int | None = None) -> list[Scene]:
    """Independent scenes, for held-out evaluation."""
    return [
        Scene(
            offset=float(rng.uniform(-0.8, 0.8)),
            command=int(rng.integers(NUM_COMMANDS)) if command is None else command,
            speed=float(rng.uniform(0.0, 8.0)),
            style=int(rng.integers(len(_STYLES))),
        )
        for _ in range(count)
    ]


def drive(rng: np.random.Generator, frames: int) -> list[Scene]:
    """One episode: a smooth lane offset and speed, commands held for a while, `follow` most often."""
    scenes = []
    offset, speed, style = rng.uniform(-0.5, 0.5), rng.uniform(0, 8), int(rng.integers(len(_STYLES)))
    command, remaining = FOLLOW, 0
    for _ in range(frames):
        if remaining == 0:
            command = int(rng.choice(NUM_COMMANDS, p=[0.4, 0.2, 0.2, 0.2]))
            remaining = int(rng.integers(5, 15))
        remaining -= 1
        offset = float(np.clip(offset + rng.normal(0, 0.12), -0.9, 0.9))
        speed = float(np.clip(speed + rng.normal(0, 0.6), 0.0, 9.0))
        scenes.append(Scene(offset, command, speed, style))
    return scenes


def frame_dict(scene: Scene, cameras: tuple[str, ...], height: int, width: int, extra_state: int = 0) -> dict:
    shifts = {"center": 0.0, "left": SIDE_CAMERA_SHIFT, "right": -SIDE_CAMERA_SHIFT}
    frame = {image_key(c): render(scene, height, width, shifts[c]) for c in cameras}
    frame[STATE_KEY] = np.array([scene.speed, scene.command, *[0.0] * extra_state], dtype=np.float32)
    frame[ACTION_KEY] = np.array(expert_action(scene), dtype=np.float32)
    frame["task"] = "drive and obey the command"
    return frame


def observation_batch(scenes: list[Scene], height: int = 88, width: int = 200) -> dict:
    """Centre frames and state of `scenes` as a batch, the way an env hands them to a policy."""
    import torch

    frames = [frame_dict(s, ("center",), height, width) for s in scenes]
    key = image_key("center")
    images = torch.stack([torch.from_numpy(f[key]).permute(2, 0, 1) for f in frames])
    state = torch.stack([torch.from_numpy(f[STATE_KEY]) for f in frames])
    return {key: images.float() / 255.0, STATE_KEY: state}


def write_command_following_dataset(
    root: str | Path,
    repo_id: str = "local/cil_synthetic",
    episodes: int = 8,
    frames_per_episode: int = 100,
    cameras: tuple[str, ...] = ("center",),
    image_size: tuple[int, int] = (88, 200),
    use_videos: bool = True,
    fps: int = 10,
    seed: int = 0,
    extra_state: tuple[str, ...] = (),
    speed_scale: float = 1.0,
):
    """Writes the dataset with stock `LeRobotDataset.create` and returns it (finalized).

    `extra_state` adds state columns (zeros) after speed and command, and `speed_scale` scales the
    recorded speeds: another robot's layout and speed range, for fine-tuning tests.
    """
    height, width = image_size
    rng = np.random.default_rng(seed)
    features = contract_features(cameras, image_size, use_videos, extra_state)
    dataset = create_dataset(repo_id, root, fps, features, robot_type="cil_synthetic", use_videos=use_videos)
    for _ in tqdm(range(episodes), desc="Generating episodes", unit="episode"):
        for scene in drive(rng, frames_per_episode):
            scene.speed *= speed_scale
            dataset.add_frame(frame_dict(scene, cameras, height, width, len(extra_state)))
        dataset.save_episode()
    dataset.finalize()
    return dataset
