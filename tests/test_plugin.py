"""LeRobot discovers the plugin by its distribution name; registering stays light."""

import subprocess
import sys

import numpy as np
import torch
from conftest import env_observations
from helpers import build

from lerobot_cil.contract import FOLLOW
from lerobot_cil.dataset import contract_features


def test_lerobot_plugin_discovery_registers_every_type():
    code = (
        "import sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "register_third_party_plugins()\n"
        "assert 'lerobot_policy_cil' in sys.modules, 'plugin not discovered'\n"
        "known = PreTrainedConfig.get_known_choices()\n"
        "assert {'cil_branched', 'cil_command_input'} <= set(known), known\n"
        "from lerobot.robots import RobotConfig\n"
        "from lerobot.teleoperators import TeleoperatorConfig\n"
        "assert 'traxxas' in RobotConfig.get_known_choices()\n"
        "assert 'traxxas_rc' in TeleoperatorConfig.get_known_choices()\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert 'cil_town' in EnvConfig.get_known_choices()\n"
        "heavy = [m for m in ('cv2', 'pymavlink', 'panda3d', 'zmq') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]


def test_goal_conditional_baseline_reads_its_goal_columns(tmp_path):
    """The goal vector comes from named state columns, wherever they sit."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = contract_features(
        ["center"], (88, 200), use_videos=False, extra_state=("heading.pos", "goal.x", "goal.y")
    )
    dataset = LeRobotDataset.create(
        "local/goal", fps=10, features=features, root=tmp_path / "goal", use_videos=False
    )
    rng = np.random.default_rng(0)
    for _ in range(6):
        dataset.add_frame(
            {
                "observation.images.center": rng.integers(0, 255, (88, 200, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=5).astype(np.float32),
                "action": rng.uniform(-1, 1, 2).astype(np.float32),
                "task": "drive",
            }
        )
    dataset.save_episode()
    dataset.finalize()
    from lerobot_cil.policies import CommandInputCILConfig

    policy, pre, post = build(
        CommandInputCILConfig, dataset, conditioning="goal", goal_columns=("goal.x", "goal.y")
    )
    assert policy.network.condition[0].in_features == 2
    observations, _ = env_observations(FOLLOW, count=2)
    observations["observation.state"] = torch.tensor([[1.0, 0.0, 9.0, 2.0, 3.0], [4.0, 1.0, 9.0, 5.0, 6.0]])
    batch = pre(observations)
    goal = policy.condition_input(batch, policy._state(batch))
    torch.testing.assert_close(goal, batch["observation.state"][:, 3:])
    assert post(policy.select_action(batch)).shape == (2, 2)
