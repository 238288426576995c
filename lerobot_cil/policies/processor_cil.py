"""Input and output pipelines of the CIL policies.

Pre: rename -> batch -> read the command (raw, before normalization) -> device -> crop/resize the
cameras to the network's input -> normalize (the speed; images and actions stay as they are).
Post: unnormalize -> clamp to [-1, 1], NaN/inf to neutral -> cpu.
"""

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from torch import Tensor

from lerobot_cil.contract import COMMAND_NAMES, IMAGE_KEY_PREFIX, NUM_COMMANDS, STATE_KEY

# The raw command index, copied out of the state before normalization. The key starts with
# `observation.` because LeRobot's pipeline keeps only such keys in the batch.
COMMAND_KEY = "observation.command"


@ProcessorStepRegistry.register("cil_command_processor")
@dataclass
class CILCommandStep(ObservationProcessorStep):
    """Copies the command column of `observation.state` into an integer tensor, by column name."""

    state_names: list[str] = field(default_factory=list)
    command_column: str = "command.pos"
    num_commands: int = NUM_COMMANDS

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if STATE_KEY not in observation:
            raise KeyError(f"'{STATE_KEY}' (with the column '{self.command_column}') is missing")
        state = torch.as_tensor(observation[STATE_KEY])
        width = len(self.state_names)
        if state.dim() == 0 or state.shape[-1] != width:
            raise ValueError(
                f"'{STATE_KEY}' has shape {tuple(state.shape)}, but the policy was trained on the {width} "
                f"columns {self.state_names}: the robot or env must deliver the same state columns "
                "(for the truck, e.g. --robot.diagnostics_in_state=false matches a 2-column dataset)"
            )
        # Batched (B, D), single (D,), or (1, D) after AddBatchDimension: always rows of D columns.
        command = state.reshape(-1, width)[:, self.state_names.index(self.command_column)].double()
        observation[COMMAND_KEY] = to_command_index(command, self.num_commands)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "state_names": list(self.state_names),
            "command_column": self.command_column,
            "num_commands": self.num_commands,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def to_command_index(command: Tensor, num_commands: int = NUM_COMMANDS) -> Tensor:
    """Float commands (as envs and datasets deliver them) to indices, refusing anything else."""
    bad = ~torch.isfinite(command) | ((command - command.round()).abs() > 1e-3)
    bad |= (command.round() < 0) | (command.round() >= num_commands)
    if bool(bad.any()):
        raise ValueError(
            f"invalid command {command[bad][0].item()}: expected an index 0..{num_commands - 1} "
            f"({', '.join(f'{i} {n}' for i, n in enumerate(COMMAND_NAMES[:num_commands]))})"
        )
    return command.round().long()


@ProcessorStepRegistry.register("cil_image_processor")
@dataclass
class CILImageStep(ObservationProcessorStep):
    """Crops (fractions of the height) and resizes every camera to the network's input size.

    Frames must have the geometry the policy was trained with (`expected_shapes`): a camera
    with another resolution or field of view would silently change what the network sees.
    """

    expected_shapes: dict[str, list[int]] = field(default_factory=dict)
    image_size: list[int] = field(default_factory=lambda: [88, 200])
    crop_top: float = 0.0
    crop_bottom: float = 0.0

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key, expected in self.expected_shapes.items():
            if key in observation:
                observation[key] = self._prepare(key, torch.as_tensor(observation[key]), tuple(expected))
        return observation

    def _prepare(self, key: str, images: Tensor, expected: tuple[int, ...]) -> Tensor:
        if images.dim() == 3:
            images = images.unsqueeze(0)
        if images.dim() != 4:
            raise ValueError(f"'{key}' must be (B, 3, H, W) images, got shape {tuple(images.shape)}")
        if images.shape[1] != 3 and images.shape[-1] == 3:
            images = images.permute(0, 3, 1, 2)  # channel-last frames from a camera or env
        if tuple(images.shape[1:]) != expected:
            raise ValueError(
                f"'{key}' frames are {tuple(images.shape[1:])} (C, H, W) but the policy was trained on "
                f"{expected}: use the same camera resolution, or retrain on frames of this size"
            )
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        height = images.shape[2]
        top = round(height * self.crop_top)
        bottom = height - round(height * self.crop_bottom)
        if top > 0 or bottom < height:
            images = images[:, :, top:bottom]
        if list(images.shape[2:]) != list(self.image_size):
            images = F.interpolate(
                images.float(),
                size=tuple(self.image_size),
                mode="bilinear",
                antialias=True,
                align_corners=False,
            )
        return images

    def get_config(self) -> dict[str, Any]:
        return {
            "expected_shapes": {k: list(v) for k, v in self.expected_shapes.items()},
            "image_size": list(self.image_size),
            "crop_top": self.crop_top,
            "crop_bottom": self.crop_bottom,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = features.get(PipelineFeatureType.OBSERVATION, {})
        for key in self.expected_shapes:
            if key in observation:
                observation[key] = PolicyFeature(
                    type=observation[key].type, shape=(3, *tuple(self.image_size))
                )
        return features


@ProcessorStepRegistry.register("cil_action_safety_processor")
@dataclass
class CILActionSafetyStep(PolicyActionProcessorStep):
    """Actions leave the policy in [-1, 1]; a row with NaN or inf becomes neutral (0, 0)."""

    def action(self, action: PolicyAction) -> PolicyAction:
        return neutralize_non_finite(action)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def neutralize_non_finite(action: Tensor) -> Tensor:
    """Clamp to [-1, 1]; a row holding NaN or inf becomes neutral (straight, no throttle)."""
    finite = torch.isfinite(action).all(dim=-1, keepdim=True)
    return torch.where(finite, action.clamp(-1.0, 1.0), torch.zeros_like(action))


def make_cil_pre_post_processors(
    config: Any,
    dataset_stats: dict[str, dict[str, Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    cameras = {
        key: list(feature.shape)
        for key, feature in config.input_features.items()
        if key.startswith(IMAGE_KEY_PREFIX)
    }
    images = CILImageStep(
        expected_shapes=cameras,
        image_size=list(config.image_size),
        crop_top=config.crop_top,
        crop_bottom=config.crop_bottom,
    )
    input_steps = [steps.rename_observations, steps.add_batch_dim]
    if config.conditioning_type() == "command":
        input_steps.append(
            CILCommandStep(state_names=list(config.state_names), command_column=config.command_column)
        )
    input_steps += [steps.to_device, images, steps.normalize]
    return make_policy_processor_pipelines(
        input_steps=input_steps,
        output_steps=[steps.unnormalize, CILActionSafetyStep(), steps.to_cpu],
    )


def make_cil_branched_pre_post_processors(
    config: Any, dataset_stats: dict[str, dict[str, Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_cil_pre_post_processors(config, dataset_stats)


def make_cil_command_input_pre_post_processors(
    config: Any, dataset_stats: dict[str, dict[str, Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_cil_pre_post_processors(config, dataset_stats)
