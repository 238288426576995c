"""Configurations of the conditional imitation learning policies.

Defaults follow the paper's "Network Details" section (Codevilla et al., ICRA 2018): a 200x88 image,
8 conv layers and 2 FC-512 layers for the image module, a speed module FC 128-128, a joint FC-512
layer, one FC 256-256 branch per command, a speed-prediction branch, and Adam at lr 2e-4 with
batches of 120. Every row of the paper's Table 1 that is about the model is an option here.
"""

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import torch
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamConfig, OptimizerConfig
from lerobot.optim.optimizers import OptimizerParams
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_cil.contract import (
    ACTION_KEY,
    COMMAND_COLUMN,
    COMMAND_NAMES,
    IMAGE_KEY_PREFIX,
    NUM_COMMANDS,
    SIDE_CAMERA_YAW_SIGN,
    SPEED_COLUMN,
    STATE_KEY,
    STEERING_COLUMN,
    THROTTLE_COLUMN,
    image_key,
)
from lerobot_cil.policies.augmentation import PhotometricAugmentationConfig
from lerobot_cil.policies.precision import fast_bfloat16


@OptimizerConfig.register_subclass("adam_fused")
@dataclass
class FusedAdamConfig(AdamConfig):
    """Adam with PyTorch's fused kernel: the same update in one pass over the parameters.

    On a CPU the fused step of the paper's 7 M parameters takes about a quarter of the default
    (for-each) implementation's time. Devices without a fused kernel get the default one.
    """

    fused: bool = True

    def build(self, params: OptimizerParams) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        params = list(params)  # may be a generator, and a failed first try would consume it
        try:
            return torch.optim.Adam(params, **kwargs)
        except RuntimeError:  # e.g. "fused=True requires all the params to be ... supported devices"
            kwargs["fused"] = False
            return torch.optim.Adam(params, **kwargs)


# One conv layer of the image module: (out_channels, kernel_size, stride).
ConvSpec = tuple[int, int, int]

# The paper's image module: kernel 5 then 3, stride 2 at layers 1, 3 and 5, 32 -> 256 channels.
PAPER_CONV_LAYERS: tuple[ConvSpec, ...] = (
    (32, 5, 2),
    (32, 3, 1),
    (64, 3, 2),
    (64, 3, 1),
    (128, 3, 2),
    (128, 3, 1),
    (256, 3, 1),
    (256, 3, 1),
)
# The "shallow net" ablation of Table 1 (the paper gives no details): half the conv layers, one FC.
SHALLOW_CONV_LAYERS: tuple[ConvSpec, ...] = ((32, 5, 2), (64, 3, 2), (128, 3, 2), (256, 3, 2))


@dataclass
class CILConfig(PreTrainedConfig):
    """Options shared by both CIL architectures.

    Inputs are selected by name: the camera `observation.images.<camera>`, and the columns
    `speed_column`, `command_column` and `goal_columns` of `observation.state`, whose names are
    read from the dataset (`state_names`, filled in by `lerobot-train`). Other state columns are
    ignored. The command is never normalized; the speed is (STATE: MEAN_STD).
    """

    # Inputs and outputs, by name.
    camera: str = "center"
    side_cameras: tuple[str, ...] = ("left", "right")  # matched by name: each one's yaw is known
    speed_column: str = SPEED_COLUMN
    command_column: str = COMMAND_COLUMN
    state_names: list[str] | None = None
    action_names: list[str] | None = None

    # Image geometry: frames are cropped (fractions of the height) then resized to `image_size`
    # inside the preprocessor, so datasets may hold larger frames than the network's input.
    image_size: tuple[int, int] = (88, 200)  # (height, width)
    crop_top: float = 0.0
    crop_bottom: float = 0.0

    # Network.
    image_module: Literal["paper", "shallow"] = "paper"
    image_fc_sizes: tuple[int, ...] = (512, 512)
    use_speed_input: bool = True  # the paper's truck did without: its speed estimate was too noisy
    speed_fc_sizes: tuple[int, ...] = (128, 128)
    joint_fc_size: int = 512
    branch_fc_sizes: tuple[int, ...] = (256, 256)
    predict_speed: bool = True
    speed_branch_fc_sizes: tuple[int, ...] = (256, 256)
    conv_dropout: float = 0.2
    fc_dropout: float = 0.5
    branch_dropout: float = 0.5

    # Loss: sum over outputs of lambda * squared error, on the sample's own branch only.
    action_loss_weights: dict[str, float] = field(
        default_factory=lambda: {STEERING_COLUMN: 1.0, THROTTLE_COLUMN: 1.0}
    )
    speed_loss_weight: float = 0.05
    # Give every command present in a batch the same total weight, as the paper's balanced batches do.
    balance_commands: bool = True

    # Training-time photometric augmentation (never geometric).
    use_augmentation: bool = True
    augmentation: PhotometricAugmentationConfig = field(default_factory=PhotometricAugmentationConfig)

    # Side cameras: when their frames are in the batch, this share of the samples is drawn from a
    # side camera instead of the centre one, with the steering label corrected towards the road
    # (right for the left camera). "pursuit": by what a pure-pursuit driver (the simulator's
    # expert) adds for a heading error of the camera's yaw at the frame's speed,
    # atan(2 wheelbase sin(yaw) / lookahead) / max_steer with lookahead = max(lookahead_min,
    # lookahead_gain * speed + lookahead_offset): 0.97 at rest, 0.77 at 5.5 m/s for 30 degrees
    # and the defaults (the simulator car's wheelbase and steering lock, the expert's lookahead).
    # "constant": side_camera_steering_gain * yaw (radians), 0.31 for 30 degrees.
    side_camera_probability: float = 0.5
    side_camera_angle_deg: float = 30.0
    side_camera_label: Literal["pursuit", "constant"] = "pursuit"
    side_camera_steering_gain: float = 0.6
    side_camera_wheelbase: float = 2.7  # m
    side_camera_max_steer_deg: float = 35.0  # road-wheel angle at steering +-1
    side_camera_lookahead_min: float = 4.0  # m
    side_camera_lookahead_gain: float = 0.6  # s
    side_camera_lookahead_offset: float = 2.0  # m
    # The inertia problem: at standstill the expert mostly waits (for walkers, for a car crossing
    # the junction) and moves off in few frames, so short training runs learn that a car at rest
    # stays at rest. With balance_standstill the frames at rest whose label moves off (throttle
    # above 0) get, in total, the weight of those that wait (throttle at or below 0), from the
    # running counts of both seen in training; one such frame weighs at most
    # standstill_max_weight times what it would otherwise.
    balance_standstill: bool = True
    standstill_speed: float = 0.5  # m/s: "at rest" below it
    standstill_max_weight: float = 10.0

    # Inference post-processing known from the authors' CARLA agent (off by default).
    brake_threshold: float = 0.0  # negative throttle smaller than this in magnitude becomes 0
    max_speed: float | None = None  # m/s; at or above it positive throttle is cut
    avoid_stopping: bool = False  # push the car on when it stands but predicts it should move
    avoid_stopping_speed: float = 0.5  # m/s: "standing" below this
    avoid_stopping_predicted_speed: float = 1.5  # m/s: "should move" above this
    avoid_stopping_throttle: float = 0.5

    # Speed: float32 or bfloat16 autocast (lerobot-train reads `dtype` for its mixed precision).
    # "auto" becomes bfloat16 where the device multiplies it in hardware (CUDA with bf16, a CPU with
    # AMX or AVX512-BF16) and float32 elsewhere; the saved config records which.
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    # Inference (select_action): "auto" is float32 on a CPU, where batch-1 bfloat16 autocast is
    # slower (8.4 vs 11.5 ms measured; casting the weights costs more than it saves), `dtype` elsewhere.
    inference_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    channels_last: bool = True
    # torch.compile the network's training passes after this many eager ones (inference stays
    # eager); see lerobot_cil/policies/training_compiler.py. Off on Apple's mps.
    compile_model: bool = True
    compile_after_steps: int = 100

    # What computes `select_action` (lerobot-rollout, lerobot-eval, the benchmark): "torch", or
    # "onnxruntime" running the ONNX graph of the whole inference path after the preprocessor,
    # post-processing included, always in float32. With `onnx_path` (a `lerobot-cil export`
    # output folder or its model.onnx) that file is used, after checking that it was exported
    # from these weights and settings; without, the graph is exported from the loaded weights
    # when the policy loads (about a second for the paper's network, parity-checked, not saved).
    inference_backend: Literal["torch", "onnxruntime"] = "torch"
    onnx_path: str | None = None
    onnx_threads: int | None = None  # onnxruntime's intra-op threads; None: one per physical core

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Optimizer (paper: Adam, lr 2e-4, minibatches of 120; set --batch_size=120 in lerobot-train).
    optimizer_lr: float = 2e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0

    # Nothing is pushed unless asked, so `lerobot-train` needs no --policy.repo_id.
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()  # resolves `device` first
        if self.dtype == "auto":
            self.dtype = "bfloat16" if fast_bfloat16(self.device) else "float32"
        if self.compile_after_steps < 0:
            raise ValueError(f"compile_after_steps must be >= 0, got {self.compile_after_steps}")
        for name in ("dtype", "inference_dtype"):
            if getattr(self, name) not in ("auto", "float32", "bfloat16"):
                raise ValueError(f"{name} must be auto, float32 or bfloat16, got {getattr(self, name)!r}")
        if self.normalization_mapping.get("ACTION", NormalizationMode.IDENTITY) != NormalizationMode.IDENTITY:
            raise ValueError(
                "CIL policies predict actions in the contract's [-1, 1] range directly; "
                "normalization_mapping['ACTION'] must be IDENTITY "
                f"(got {self.normalization_mapping['ACTION']})."
            )
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"image_size must be (height, width) > 0, got {self.image_size}")
        if not (self.crop_top >= 0.0 and self.crop_bottom >= 0.0 and self.crop_top + self.crop_bottom < 1.0):
            raise ValueError(
                f"crop_top and crop_bottom are fractions of the height with a sum below 1, "
                f"got {self.crop_top} and {self.crop_bottom}"
            )
        for name in ("conv_dropout", "fc_dropout", "branch_dropout", "side_camera_probability"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if self.side_camera_label not in ("pursuit", "constant"):
            raise ValueError(f"side_camera_label must be pursuit or constant, got {self.side_camera_label!r}")
        if (
            min(self.side_camera_wheelbase, self.side_camera_max_steer_deg, self.side_camera_lookahead_min)
            <= 0
        ):
            raise ValueError(
                "side_camera_wheelbase, side_camera_max_steer_deg and side_camera_lookahead_min must be > 0"
            )
        if self.standstill_max_weight < 1.0 or self.standstill_speed <= 0:
            raise ValueError(
                f"standstill_max_weight must be >= 1 and standstill_speed > 0, got "
                f"{self.standstill_max_weight} and {self.standstill_speed}"
            )
        if self.brake_threshold < 0:
            raise ValueError(f"brake_threshold must be >= 0, got {self.brake_threshold}")
        # The augmentation works on [0, 1] pixels (it clamps, and salt-and-pepper writes 0 and 1)
        # and runs inside the policy, after the preprocessor: normalized images would break it.
        if self.normalization_mapping.get("VISUAL", NormalizationMode.IDENTITY) != NormalizationMode.IDENTITY:
            raise ValueError(
                "CIL policies take images in [0, 1] and augment them in that range; "
                "normalization_mapping['VISUAL'] must be IDENTITY "
                f"(got {self.normalization_mapping['VISUAL']})."
            )
        unknown = [c for c in self.side_cameras if c not in SIDE_CAMERA_YAW_SIGN]
        if unknown:
            raise ValueError(
                f"side_cameras {unknown} are not the contract's side cameras {list(SIDE_CAMERA_YAW_SIGN)}: "
                "the steering correction needs to know which way each camera is turned"
            )
        if self.inference_backend not in ("torch", "onnxruntime"):
            raise ValueError(
                f"inference_backend must be 'torch' or 'onnxruntime', got {self.inference_backend!r}"
            )
        if self.onnx_threads is not None and self.onnx_threads < 1:
            raise ValueError(f"onnx_threads must be at least 1, got {self.onnx_threads}")
        if self.onnx_path is not None and self.inference_backend != "onnxruntime":
            # A model file that would silently go unused is most likely a forgotten flag.
            raise ValueError(
                f"onnx_path={self.onnx_path!r} is only read with --policy.inference_backend=onnxruntime"
            )

    # --- what LeRobot asks of a policy config -------------------------------------------------

    def conditioning_type(self) -> Literal["command", "goal", "none"]:
        return "command"

    @property
    def conv_layers(self) -> tuple[ConvSpec, ...]:
        return SHALLOW_CONV_LAYERS if self.image_module == "shallow" else PAPER_CONV_LAYERS

    @property
    def image_fc(self) -> tuple[int, ...]:
        return self.image_fc_sizes[:1] if self.image_module == "shallow" else self.image_fc_sizes

    @property
    def camera_key(self) -> str:
        return image_key(self.camera)

    @property
    def side_camera_keys(self) -> tuple[str, ...]:
        return tuple(image_key(c) for c in self.side_cameras)

    @property
    def goal_column_names(self) -> tuple[str, ...]:
        return ()

    def resolved_inference_dtype(self) -> str:
        if self.inference_dtype != "auto":
            return self.inference_dtype
        return "float32" if torch.device(self.device or "cpu").type == "cpu" else self.dtype

    def get_optimizer_preset(self) -> AdamConfig:
        return FusedAdamConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def set_dataset_feature_metadata(self, dataset_features: dict[str, Any]) -> None:
        """Called by LeRobot's `make_policy` with the dataset's features: keep the column names.

        When fine-tuning (`--policy.path`), `make_policy` keeps the checkpoint's input features;
        the state and camera entries are taken from the new dataset here, so that its column
        layout and frame size are the ones the processors and the checks see.
        """
        fresh = dataset_to_policy_features(dataset_features)
        for key in [STATE_KEY, *(k for k in self.input_features if k.startswith(IMAGE_KEY_PREFIX))]:
            if key in fresh and key in self.input_features:
                self.input_features[key] = fresh[key]
        state = dataset_features.get(STATE_KEY)
        if state is not None and state.get("names"):
            self.state_names = _flat_names(state["names"])
        action = dataset_features.get(ACTION_KEY)
        if action is not None and action.get("names"):
            self.action_names = _flat_names(action["names"])

    def required_state_columns(self) -> list[str]:
        columns = []
        if self.use_speed_input or self.predict_speed:
            columns.append(self.speed_column)
        if self.conditioning_type() == "command":
            columns.append(self.command_column)
        columns.extend(self.goal_column_names)
        return columns

    def validate_features(self) -> None:
        """Fail early, naming what is missing, instead of training on the wrong inputs."""
        images = sorted(k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL)
        if self.camera_key not in self.input_features:
            raise ValueError(
                f"The CIL policy needs the camera '{self.camera_key}', but the dataset has "
                f"{images or 'no cameras'}. Record it, or pick one with --policy.camera=<name>."
            )
        shape = self.input_features[self.camera_key].shape
        if len(shape) != 3 or shape[0] != 3:
            raise ValueError(f"'{self.camera_key}' must hold RGB frames (3, H, W), got shape {tuple(shape)}")
        required = self.required_state_columns()
        if required:
            if STATE_KEY not in self.input_features:
                raise ValueError(
                    f"The CIL policy reads {required} from '{STATE_KEY}', which the dataset does not have."
                )
            if not self.state_names:
                raise ValueError(
                    f"The column names of '{STATE_KEY}' are unknown, so {required} cannot be found. "
                    "The dataset's features must name them (the contract: ['speed.vel', 'command.pos', ...])."
                )
            state_dim = self.input_features[STATE_KEY].shape[0]
            if len(self.state_names) != state_dim:
                raise ValueError(
                    f"'{STATE_KEY}' has {state_dim} values but {len(self.state_names)} names {self.state_names}"
                )
            missing = [c for c in required if c not in self.state_names]
            if missing:
                hint = (
                    " A dataset without commands can only train a non-conditional model "
                    "(--policy.type=cil_command_input --policy.conditioning=none)."
                    if self.command_column in missing
                    else ""
                )
                raise ValueError(
                    f"'{STATE_KEY}' has the columns {self.state_names}, but the policy needs {missing}.{hint}"
                )
        action = self.output_features.get(ACTION_KEY)
        if action is None:
            raise ValueError(f"The dataset has no '{ACTION_KEY}' feature to imitate.")
        names = self.action_names or [STEERING_COLUMN, THROTTLE_COLUMN][: action.shape[0]]
        if len(names) != action.shape[0]:
            raise ValueError(f"'{ACTION_KEY}' has {action.shape[0]} values but names {names}")
        self.action_names = list(names)
        unknown = [k for k in self.action_loss_weights if k not in names]
        if unknown:
            raise ValueError(f"action_loss_weights names {unknown}, which are not action columns {names}")

    @property
    def present_side_camera_keys(self) -> tuple[str, ...]:
        return tuple(k for k in self.side_camera_keys if k in self.input_features)

    def state_index(self, column: str) -> int:
        assert self.state_names is not None
        return self.state_names.index(column)

    def image_feature(self) -> PolicyFeature:
        return self.input_features[self.camera_key]


@PreTrainedConfig.register_subclass("cil_branched")
@dataclass
class BranchedCILConfig(CILConfig):
    """The paper's `branched` network: the command selects one of `num_branches` heads."""

    num_branches: int = NUM_COMMANDS

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_command_count("num_branches", self.num_branches)


@PreTrainedConfig.register_subclass("cil_command_input")
@dataclass
class CommandInputCILConfig(CILConfig):
    """The paper's `command input` network, and the two baselines built on the same layout.

    conditioning="command": the one-hot command goes through its own module (FC 128-128) whose
        output is concatenated with the image and speed features.
    conditioning="goal": the same, with a goal vector read from `goal_columns` of the state
        (the goal-conditional baseline).
    conditioning="none": no command at all (the non-conditional baseline).
    """

    conditioning: Literal["command", "goal", "none"] = "command"
    num_commands: int = NUM_COMMANDS
    command_fc_sizes: tuple[int, ...] = (128, 128)
    goal_columns: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.conditioning not in ("command", "goal", "none"):
            raise ValueError(f"conditioning must be 'command', 'goal' or 'none', got {self.conditioning!r}")
        if self.conditioning == "goal" and not self.goal_columns:
            raise ValueError(
                "conditioning='goal' needs goal_columns, the state columns holding the goal vector "
                "(e.g. --policy.goal_columns='[goal.x, goal.y]')"
            )
        _check_command_count("num_commands", self.num_commands)

    def conditioning_type(self) -> Literal["command", "goal", "none"]:
        return self.conditioning

    @property
    def goal_column_names(self) -> tuple[str, ...]:
        return tuple(self.goal_columns) if self.conditioning == "goal" else ()


def _check_command_count(name: str, value: int) -> None:
    """Datasets, processors, balancing and the simulator all speak the contract's 4 commands."""
    if value != NUM_COMMANDS:
        raise ValueError(
            f"{name} must be {NUM_COMMANDS}, one per command of the dataset contract "
            f"({', '.join(f'{i} {n}' for i, n in enumerate(COMMAND_NAMES))}); got {value}. "
            "Map other command sets onto these when recording or converting."
        )


def _flat_names(names: Any) -> list[str]:
    """Dataset feature names are a list, or (older layouts) a dict holding one list."""
    if isinstance(names, dict):
        names = next(iter(names.values()))
    return [str(n) for n in names]
