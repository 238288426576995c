"""The paper's central claim in miniature: with the command, the network can be told where to go."""

import pytest
import torch
from conftest import env_observations, load
from helpers import FAST_FIT, build, fit

from lerobot_cil.contract import COMMAND_NAMES, LEFT, RIGHT
from lerobot_cil.experiments.synthetic import expert_action
from lerobot_cil.policies import BranchedCILConfig, CommandInputCILConfig

STEPS = 120
# Each policy trains in the machine's default precision ("auto": bfloat16 where the CPU multiplies it
# in hardware, float32 elsewhere). Forced bfloat16 is emulated on an AVX2-only CPU: this file took
# over 20 minutes on a 2-core Zen 1 that way. They train the shallow image module: the claim is about
# the command, not the conv stack, and the paper's network took 86-145 s a test there (shallow: 14 s;
# mean steering error 0.05-0.09 with the command, against 0.6-0.8 on a turn without it).


@pytest.fixture(scope="module")
def frames(command_dataset):
    dataset = load(command_dataset, "local/command_following")
    everything = next(iter(torch.utils.data.DataLoader(dataset, batch_size=len(dataset))))
    return dataset, {k: v for k, v in everything.items() if isinstance(v, torch.Tensor)}


def steering_by_command(policy, pre, post) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
    """Predicted and expert steering on held-out frames, per command."""
    result = {}
    for command in range(len(COMMAND_NAMES)):
        observations, scenes = env_observations(command, count=32, seed=100 + command)
        with torch.inference_mode():
            action = post(policy.select_action(pre(observations)))
        target = torch.tensor([expert_action(s)[0] for s in scenes])
        result[command] = (action[:, 0], target)
    return result


def test_branched_policy_steers_the_way_the_command_says(frames):
    dataset, data = frames
    policy, pre, post = build(BranchedCILConfig, dataset, image_module="shallow", dtype="auto", **FAST_FIT)
    fit(policy, pre, data, steps=STEPS)
    steering = steering_by_command(policy, pre, post)
    for command, (predicted, target) in steering.items():
        error = (predicted - target).abs().mean().item()
        assert error < 0.25, f"{COMMAND_NAMES[command]}: mean steering error {error:.3f}"
    assert steering[LEFT][0].mean() < -0.3
    assert steering[RIGHT][0].mean() > 0.3
    assert (steering[LEFT][0] < steering[RIGHT][0]).float().mean() > 0.95


def test_non_conditional_policy_cannot_obey(frames):
    dataset, data = frames
    policy, pre, post = build(
        CommandInputCILConfig, dataset, conditioning="none", image_module="shallow", dtype="auto", **FAST_FIT
    )
    fit(policy, pre, data, steps=STEPS)
    steering = steering_by_command(policy, pre, post)
    # At an intersection it sees the same road whatever the command: it can only average.
    gap = (steering[RIGHT][0].mean() - steering[LEFT][0].mean()).item()
    assert gap < 0.3, f"a model without the command separated left and right by {gap:.2f}"
    worst = max((p - t).abs().mean().item() for p, t in (steering[LEFT], steering[RIGHT]))
    assert worst > 0.3
