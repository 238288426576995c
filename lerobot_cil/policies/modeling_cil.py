"""The conditional imitation learning networks and their LeRobot policies.

`BranchedCILPolicy` (cil_branched): image, speed -> joint features -> one head per command, the
command picking the head. `CommandInputCILPolicy` (cil_command_input): the command (or a goal
vector, or nothing) is one more input module and a single head follows. Both predict the speed
from the image features as an auxiliary task.
"""

import math
from contextlib import nullcontext

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_cil.contract import (
    ACTION_KEY,
    NUM_COMMANDS,
    SIDE_CAMERA_YAW_SIGN,
    STATE_KEY,
    STEERING_COLUMN,
    THROTTLE_COLUMN,
    image_key,
)
from lerobot_cil.policies.augmentation import PhotometricAugmentation
from lerobot_cil.policies.configuration_cil import (
    BranchedCILConfig,
    CILConfig,
    CommandInputCILConfig,
    ConvSpec,
)
from lerobot_cil.policies.onnx_backend import OnnxRunner, load_runner
from lerobot_cil.policies.processor_cil import COMMAND_KEY, neutralize_non_finite
from lerobot_cil.policies.training_compiler import TrainingCompiler, compiles_training


def fc_stack(in_features: int, sizes: tuple[int, ...], dropout: float) -> nn.Sequential:
    """Fully connected hidden layers: Linear -> Dropout -> ReLU, as in the paper."""
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(in_features, size), nn.Dropout(dropout), nn.ReLU(inplace=True)]
        in_features = size
    return nn.Sequential(*layers)


def head(in_features: int, hidden: tuple[int, ...], out_features: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(fc_stack(in_features, hidden, dropout), nn.Linear(hidden[-1], out_features))


class ImageModule(nn.Module):
    """Conv layers (no padding, batch norm, dropout, ReLU) then fully connected layers."""

    def __init__(
        self,
        image_size: tuple[int, int],
        conv_layers: tuple[ConvSpec, ...],
        fc_sizes: tuple[int, ...],
        conv_dropout: float,
        fc_dropout: float,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for out_channels, kernel, stride in conv_layers:
            layers += [
                nn.Conv2d(channels, out_channels, kernel, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
                nn.Dropout2d(conv_dropout) if conv_dropout > 0 else nn.Identity(),
                nn.ReLU(inplace=True),
            ]
            channels = out_channels
        self.convs = nn.Sequential(*layers)
        height, width = image_size
        for _, kernel, stride in conv_layers:
            height, width = (height - kernel) // stride + 1, (width - kernel) // stride + 1
        if height < 1 or width < 1:
            raise ValueError(f"image_size {image_size} is too small for {len(conv_layers)} conv layers")
        self.flat_features = channels * height * width  # 8192 for the paper's 88x200 input
        self.fc = fc_stack(self.flat_features, fc_sizes, fc_dropout)
        self.out_features = fc_sizes[-1]

    def forward(self, images: Tensor) -> Tensor:
        return self.fc(torch.flatten(self.convs(images), 1))


class CILNetwork(nn.Module):
    """image (+ speed) (+ command or goal) -> joint layer -> one or several action heads."""

    def __init__(self, config: CILConfig, num_heads: int, condition_dim: int):
        super().__init__()
        self.image = ImageModule(
            config.image_size, config.conv_layers, config.image_fc, config.conv_dropout, config.fc_dropout
        )
        joint_in = self.image.out_features
        self.speed = None
        if config.use_speed_input:
            self.speed = fc_stack(1, config.speed_fc_sizes, config.fc_dropout)
            joint_in += config.speed_fc_sizes[-1]
        self.condition = None
        if condition_dim > 0:
            sizes = getattr(config, "command_fc_sizes", (128, 128))
            self.condition = fc_stack(condition_dim, sizes, config.fc_dropout)
            joint_in += sizes[-1]
        self.joint = fc_stack(joint_in, (config.joint_fc_size,), config.fc_dropout)
        action_dim = config.output_features[ACTION_KEY].shape[0]
        self.heads = nn.ModuleList(
            head(config.joint_fc_size, config.branch_fc_sizes, action_dim, config.branch_dropout)
            for _ in range(num_heads)
        )
        self.speed_head = None
        if config.predict_speed:
            self.speed_head = head(
                self.image.out_features, config.speed_branch_fc_sizes, 1, config.branch_dropout
            )

    def forward(
        self, images: Tensor, speed: Tensor | None, condition: Tensor | None
    ) -> tuple[Tensor, Tensor | None]:
        """Returns the actions of every head (B, heads, action_dim) and the predicted speed (B, 1)."""
        image_features = self.image(images)
        features = [image_features]
        if self.speed is not None:
            features.append(self.speed(speed))
        if self.condition is not None:
            features.append(self.condition(condition))
        joint = self.joint(torch.cat(features, dim=1))
        actions = torch.stack([h(joint) for h in self.heads], dim=1)
        predicted_speed = self.speed_head(image_features) if self.speed_head is not None else None
        return actions, predicted_speed


def command_balancing_weights(commands: Tensor, num_commands: int) -> Tensor:
    """Per-sample weights summing to 1 that give each command present in the batch an equal share.

    The weighted mean of a batch's losses equals the plain mean over a batch holding the same number
    of samples of each of those commands, which is what the paper's balanced minibatches compute.
    """
    counts = torch.bincount(commands, minlength=num_commands).to(torch.float32)
    present = (counts > 0).sum()
    return 1.0 / (present * counts[commands])


def _speed_stats(config: CILConfig, dataset_stats: dict | None) -> tuple[float, float] | None:
    """(mean, std) of the speed column in the dataset's state statistics, if there are any."""
    if not dataset_stats or STATE_KEY not in dataset_stats:
        return None
    if config.speed_column not in (config.state_names or []):
        return None
    i = config.state_index(config.speed_column)
    mean = float(torch.as_tensor(dataset_stats[STATE_KEY]["mean"]).flatten()[i])
    std = float(torch.as_tensor(dataset_stats[STATE_KEY]["std"]).flatten()[i])
    return mean, std


class CILPolicy(PreTrainedPolicy):
    """What both CIL architectures share: inputs by name, loss, augmentation, safe inference."""

    config_class = CILConfig
    name = "cil"

    def __init__(self, config: CILConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config: CILConfig = config
        self.network = CILNetwork(config, self.num_heads(), self.condition_dim())
        self.training_network: TrainingCompiler | None = None
        if compiles_training(config):
            self.training_network = TrainingCompiler(self.network, config.compile_after_steps)
        self.augment = PhotometricAugmentation(config.augmentation) if config.use_augmentation else None
        action_names = config.action_names or []
        self.steering_index = action_names.index(STEERING_COLUMN) if STEERING_COLUMN in action_names else None
        self.throttle_index = action_names.index(THROTTLE_COLUMN) if THROTTLE_COLUMN in action_names else None
        weights = [config.action_loss_weights.get(n, 1.0) for n in action_names]
        self.register_buffer(
            "action_loss_weights", torch.tensor(weights, dtype=torch.float32), persistent=False
        )
        # Speed statistics, for the post-processing that reasons in m/s (the input is normalized).
        # Saved with the weights, for inference without a dataset; a dataset's own win (below).
        self._dataset_speed_stats = _speed_stats(config, dataset_stats)
        mean, std = self._dataset_speed_stats or (0.0, 1.0)
        self.register_buffer("speed_mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("speed_std", torch.tensor(std, dtype=torch.float32))
        # Frames at rest seen in training (waiting, moving off), for balance_standstill. Not saved:
        # a resumed run counts afresh.
        self.register_buffer("standstill_counts", torch.zeros(2, dtype=torch.float32), persistent=False)
        self._onnx_runner: OnnxRunner | None = None

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):  # type: ignore[override]
        """A checkpoint, with a dataset given (lerobot-train's `--policy.path`): fine-tuning.

        The weights come from the checkpoint; the speed statistics come from the dataset, which the
        preprocessor normalizes with. lerobot-train would load the checkpoint's processors and
        replace only their normalization stats, keeping the old state columns and camera shapes;
        CIL processors hold nothing learned, so clearing `pretrained_path` here (after the weights
        are loaded, before lerobot-train builds the processors) makes it build them afresh from
        the config, which `set_dataset_feature_metadata` updated from the new dataset.

        With the onnxruntime backend the session is built here too (after the speed statistics,
        which the graph holds), so a bad model file fails before `lerobot-rollout` connects the
        robot, not at the first action.
        """
        policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        if policy._dataset_speed_stats is not None:
            mean, std = policy._dataset_speed_stats
            policy.speed_mean.fill_(mean)
            policy.speed_std.fill_(std)
        if kwargs.get("dataset_meta") is not None:
            policy.config.pretrained_path = None
        if policy.config.inference_backend == "onnxruntime":
            policy.onnx_runner()
        return policy

    # --- architecture hooks --------------------------------------------------------------------

    def num_heads(self) -> int:
        return 1

    def condition_dim(self) -> int:
        return 0

    def condition_input(self, batch: dict[str, Tensor], state: Tensor | None) -> Tensor | None:
        return None

    def select_heads(self, actions: Tensor, batch: dict[str, Tensor]) -> Tensor:
        return actions[:, 0]

    # --- LeRobot policy interface ----------------------------------------------------------------

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """Nothing to reset: the policy is reactive (one frame in, one action out)."""

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss: squared errors on the sample's own branch, weighted per command."""
        images, target = self._training_images_and_target(batch)
        if self.augment is not None and self.training:
            images = self.augment(images)
        actions, predicted_speed = self._run_network(images, batch, self.config.dtype)
        prediction = self.select_heads(actions, batch).float()
        squared = (prediction - target) ** 2
        per_sample = (squared * self.action_loss_weights).sum(dim=1)
        speed_error = None
        if predicted_speed is not None:
            speed_error = (predicted_speed.float().squeeze(1) - self._speed(batch).squeeze(1)) ** 2
            per_sample = per_sample + self.config.speed_loss_weight * speed_error
        weights = self._sample_weights(batch, per_sample, target)
        loss = (weights * per_sample).sum()
        info = {
            f"mse_{name}": (weights * squared[:, i]).sum().item()
            for i, name in enumerate(self.config.action_names or [])
        }
        if speed_error is not None:
            info["mse_speed"] = (weights * speed_error).sum().item()
        if reduction == "none":
            # lerobot-train's sample weighting takes a per-sample loss and averages it itself.
            return weights * per_sample * per_sample.shape[0], info
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, action_dim) actions in [-1, 1]; non-finite outputs become neutral (0, 0)."""
        if self.training:  # eval() walks every module: ~0.1 ms of a 2 ms call when done each time
            self.eval()
        if self.config.inference_backend == "onnxruntime":
            return neutralize_non_finite(self.onnx_runner().run(batch))
        return self.infer(batch)

    def infer(self, batch: dict[str, Tensor]) -> Tensor:
        """select_action's computation in torch, post-processing included: what the ONNX export traces."""
        images = self._center_images(batch)
        actions, predicted_speed = self._run_network(images, batch, self.config.resolved_inference_dtype())
        action = self.select_heads(actions, batch).float()
        action = self._post_process(action, batch, predicted_speed)
        return neutralize_non_finite(action)

    def onnx_runner(self) -> OnnxRunner:
        """The onnxruntime session of the `onnxruntime` backend, built once: from `onnx_path`, or
        exported from the weights as they are now (later changes to the weights do not reach it)."""
        if self._onnx_runner is None:
            self._onnx_runner = load_runner(self)
        return self._onnx_runner

    # --- pieces ------------------------------------------------------------------------------------

    def _run_network(
        self, images: Tensor, batch: dict[str, Tensor], dtype: str
    ) -> tuple[Tensor, Tensor | None]:
        if self.config.channels_last:
            # Channels-last activations make the CPU convolutions ~1.4x faster. The weights stay
            # contiguous: channels-last parameters give channels-last optimizer state, which
            # safetensors refuses to save in a checkpoint.
            images = images.contiguous(memory_format=torch.channels_last)
        state = self._state(batch)
        speed = self._speed(batch) if self.config.use_speed_input else None
        condition = self.condition_input(batch, state)
        autocast = (
            torch.autocast(images.device.type, dtype=torch.bfloat16) if dtype == "bfloat16" else nullcontext()
        )
        network = self.network
        if self.training and torch.is_grad_enabled() and self.training_network is not None:
            network = self.training_network
        with autocast:
            return network(images, speed, condition)

    def _state(self, batch: dict[str, Tensor]) -> Tensor | None:
        if STATE_KEY not in batch or not self.config.state_names:
            return None
        return batch[STATE_KEY].reshape(-1, len(self.config.state_names)).float()

    def _speed(self, batch: dict[str, Tensor]) -> Tensor:
        state = self._state(batch)
        if state is None:
            raise KeyError(
                f"'{STATE_KEY}' with the column '{self.config.speed_column}' is missing from the batch"
            )
        i = self.config.state_index(self.config.speed_column)
        return state[:, i : i + 1]

    def _commands(self, batch: dict[str, Tensor]) -> Tensor:
        if COMMAND_KEY not in batch:
            raise KeyError(
                f"'{COMMAND_KEY}' is missing: run the batch through the policy's preprocessor "
                "(make_pre_post_processors), which reads it from the state column "
                f"'{self.config.command_column}'."
            )
        return batch[COMMAND_KEY].reshape(-1).long()

    def _center_images(self, batch: dict[str, Tensor]) -> Tensor:
        key = self.config.camera_key
        if key not in batch:
            cameras = sorted(k for k in batch if k.startswith("observation.images."))
            raise KeyError(f"The policy needs '{key}', the batch has {cameras or 'no cameras'}")
        return batch[key]

    def _training_images_and_target(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The centre frames, with a share replaced by side-camera frames and a corrected steering."""
        images = self._center_images(batch)
        target = batch[ACTION_KEY].reshape(images.shape[0], -1).float()
        # By name, not position: the sign of each camera's correction comes from which way it looks.
        sides = [(image_key(c), SIDE_CAMERA_YAW_SIGN[c]) for c in self.config.side_cameras]
        sides = [(key, sign) for key, sign in sides if key in batch]
        p = self.config.side_camera_probability
        if not self.training or not sides or p == 0 or self.steering_index is None:
            return images, target
        n = images.shape[0]
        use_side = torch.rand(n, device=images.device) < p
        which = torch.randint(0, len(sides), (n,), device=images.device)
        correction = self.side_camera_correction(self._speed_m_s(batch))
        shift = torch.zeros(n, device=images.device)
        images = images.clone()
        for i, (key, sign) in enumerate(sides):
            chosen = use_side & (which == i)
            # Copying only the chosen frames costs a quarter of a whole-batch torch.where each.
            index = torch.nonzero(chosen).squeeze(1)
            images[index] = batch[key][index]
            # A camera turned left sees the road as if the car had turned left: steer back right.
            shift = shift + sign * correction * chosen.float()
        target = target.clone()
        s = self.steering_index
        target[:, s] = (target[:, s] + shift).clamp(-1.0, 1.0)
        return images, target

    def side_camera_correction(self, speed: Tensor) -> Tensor:
        """The steering added to a side camera's label (turned left: +, steer right), per sample."""
        cfg = self.config
        yaw = math.radians(cfg.side_camera_angle_deg)
        if cfg.side_camera_label == "constant":
            return torch.full_like(speed, cfg.side_camera_steering_gain * yaw)
        # Pure pursuit of a point `lookahead` ahead on the lane, seen `yaw` off the heading.
        lookahead = (
            cfg.side_camera_lookahead_gain * speed.clamp(min=0) + cfg.side_camera_lookahead_offset
        ).clamp(min=cfg.side_camera_lookahead_min)
        wheel = torch.atan(2 * cfg.side_camera_wheelbase * math.sin(yaw) / lookahead)
        return (wheel / math.radians(cfg.side_camera_max_steer_deg)).clamp(max=1.0)

    def _speed_m_s(self, batch: dict[str, Tensor]) -> Tensor:
        """(B,) speed in m/s (the batch's is normalized), zeros where the policy reads no speed."""
        if self.config.speed_column not in (self.config.state_names or []) or self._state(batch) is None:
            n = batch[self.config.camera_key].shape[0]
            return torch.zeros(n, device=batch[self.config.camera_key].device)
        return self._speed(batch).squeeze(1) * self.speed_std + self.speed_mean

    def _sample_weights(self, batch: dict[str, Tensor], per_sample: Tensor, target: Tensor) -> Tensor:
        n = per_sample.shape[0]
        # The paper balances the batches of the command-conditional models only.
        if self.config.balance_commands and self.config.conditioning_type() == "command":
            weights = command_balancing_weights(self._commands(batch), NUM_COMMANDS)
        else:
            weights = torch.full((n,), 1.0 / n, device=per_sample.device)
        if self.config.balance_standstill and self.training and self.throttle_index is not None:
            weights = self._balance_standstill(weights, batch, target[:, self.throttle_index])
        return weights

    def _balance_standstill(self, weights: Tensor, batch: dict[str, Tensor], throttle: Tensor) -> Tensor:
        """Moving-off frames at rest weighted up to the waiting ones' total (running counts)."""
        at_rest = self._speed_m_s(batch) < self.config.standstill_speed
        go = at_rest & (throttle > 0)
        self.standstill_counts += torch.stack([(at_rest & ~go).sum(), go.sum()]).to(self.standstill_counts)
        # In tensors, so that a GPU step never waits for the counts; a batch without a moving-off
        # frame keeps its weights (renormalized: the same up to rounding).
        waiting, moving_off = self.standstill_counts
        factor = (waiting / moving_off.clamp(min=1.0)).clamp(1.0, self.config.standstill_max_weight)
        weights = torch.where(go, weights * factor, weights)
        return weights / weights.sum()

    def _post_process(
        self, action: Tensor, batch: dict[str, Tensor], predicted_speed: Tensor | None
    ) -> Tensor:
        """The authors' agent's corrections: small brakes dropped, speed cap, no false stops."""
        cfg = self.config
        t = self.throttle_index
        if t is None:
            return action
        action = action.clone()
        throttle = action[:, t]
        if cfg.brake_threshold > 0:
            throttle = torch.where((throttle < 0) & (throttle > -cfg.brake_threshold), 0.0, throttle)
        needs_speed = cfg.max_speed is not None or (cfg.avoid_stopping and predicted_speed is not None)
        if needs_speed and self._state(batch) is not None:
            speed = self._speed(batch).squeeze(1) * self.speed_std + self.speed_mean
            if cfg.max_speed is not None:
                throttle = torch.where(speed >= cfg.max_speed, throttle.clamp(max=0.0), throttle)
            if cfg.avoid_stopping and predicted_speed is not None:
                expected = predicted_speed.float().squeeze(1) * self.speed_std + self.speed_mean
                stuck = (speed < cfg.avoid_stopping_speed) & (expected > cfg.avoid_stopping_predicted_speed)
                throttle = torch.where(stuck, throttle.clamp(min=cfg.avoid_stopping_throttle), throttle)
        action[:, t] = throttle
        return action


class BranchedCILPolicy(CILPolicy):
    """cil_branched: the command is a switch between specialised heads."""

    config_class = BranchedCILConfig
    name = "cil_branched"

    def num_heads(self) -> int:
        return self.config.num_branches

    def select_heads(self, actions: Tensor, batch: dict[str, Tensor]) -> Tensor:
        commands = self._commands(batch).to(actions.device)
        # An exported graph cannot hold this check; the onnxruntime backend makes it before each run.
        if not torch.onnx.is_in_onnx_export() and int(commands.max()) >= actions.shape[1]:
            raise ValueError(f"command {int(commands.max())} has no branch ({actions.shape[1]} branches)")
        index = commands.view(-1, 1, 1).expand(-1, 1, actions.shape[2])
        return actions.gather(1, index).squeeze(1)


class CommandInputCILPolicy(CILPolicy):
    """cil_command_input: the command (or goal, or nothing) is one more input; a single head."""

    config_class = CommandInputCILConfig
    name = "cil_command_input"

    def condition_dim(self) -> int:
        cfg: CommandInputCILConfig = self.config  # type: ignore[assignment]
        if cfg.conditioning == "command":
            return cfg.num_commands
        if cfg.conditioning == "goal":
            return len(cfg.goal_columns)
        return 0

    def condition_input(self, batch: dict[str, Tensor], state: Tensor | None) -> Tensor | None:
        cfg: CommandInputCILConfig = self.config  # type: ignore[assignment]
        if cfg.conditioning == "command":
            return F.one_hot(self._commands(batch), cfg.num_commands).float()
        if cfg.conditioning == "goal":
            assert state is not None
            return state[:, [cfg.state_index(c) for c in cfg.goal_columns]]
        return None
