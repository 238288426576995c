"""The network's layout, the processors' shapes and dtypes, safety of the outputs, clear errors."""

import math

import pytest
import torch
from conftest import env_observations, load
from helpers import batch_of, build
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_cil.contract import LEFT, RIGHT, STRAIGHT
from lerobot_cil.policies import BranchedCILConfig, CommandInputCILConfig
from lerobot_cil.policies.modeling_cil import BranchedCILPolicy, CommandInputCILPolicy
from lerobot_cil.policies.processor_cil import COMMAND_KEY


@pytest.fixture(scope="module")
def dataset(three_camera_dataset):
    return load(three_camera_dataset, "local/three_cameras")


@pytest.fixture(scope="module")
def branched(dataset):
    return build(BranchedCILConfig, dataset)


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_branched_network_is_the_papers(branched):
    policy, _, _ = branched
    assert isinstance(policy, BranchedCILPolicy)
    convs = [m for m in policy.network.image.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [5, 3, 3, 3, 3, 3, 3, 3]
    assert [c.stride[0] for c in convs] == [2, 1, 2, 1, 2, 1, 1, 1]
    assert [c.out_channels for c in convs] == [32, 32, 64, 64, 128, 128, 256, 256]
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in policy.network.image.convs) == 8
    assert policy.network.image.flat_features == 8192
    assert [m.out_features for m in policy.network.image.fc if isinstance(m, torch.nn.Linear)] == [512, 512]
    assert [m.out_features for m in policy.network.speed if isinstance(m, torch.nn.Linear)] == [128, 128]
    assert len(policy.network.heads) == 4
    assert policy.network.speed_head is not None
    assert 6.8e6 < n_params(policy) < 7.2e6


def test_command_input_and_ablations(dataset):
    command_input, _, _ = build(CommandInputCILConfig, dataset)
    assert isinstance(command_input, CommandInputCILPolicy)
    assert len(command_input.network.heads) == 1
    assert command_input.network.condition[0].in_features == 4  # one-hot command
    shallow, _, _ = build(BranchedCILConfig, dataset, image_module="shallow")
    assert sum(isinstance(m, torch.nn.Conv2d) for m in shallow.network.image.convs) == 4
    no_speed, _, _ = build(BranchedCILConfig, dataset, use_speed_input=False, predict_speed=False)
    assert no_speed.network.speed is None and no_speed.network.speed_head is None


@pytest.mark.parametrize("size", [1, 5])
def test_processor_shapes_from_dataset_batches(dataset, branched, size):
    policy, pre, post = branched
    batch = pre(batch_of(dataset, size))
    assert batch["observation.images.center"].shape == (size, 3, 88, 200)
    assert batch["observation.images.center"].dtype == torch.float32
    assert batch[COMMAND_KEY].dtype == torch.int64 and batch[COMMAND_KEY].shape == (size,)
    policy.train()
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert {"mse_steering.pos", "mse_throttle.pos", "mse_speed"} <= set(info)
    action = post(policy.select_action(batch))
    assert action.shape == (size, 2) and action.dtype == torch.float32


def test_single_env_frame_with_float_command(branched):
    """An env or robot hands over one unbatched frame, uint8 channel-last, state as float64."""
    policy, pre, post = branched
    observations, _ = env_observations(STRAIGHT, count=1)
    frame = (observations["observation.images.center"][0].permute(1, 2, 0) * 255).to(torch.uint8)
    state = torch.tensor([3.0, float(STRAIGHT)], dtype=torch.float64)
    batch = pre({"observation.images.center": frame, "observation.state": state})
    assert batch[COMMAND_KEY].tolist() == [STRAIGHT]
    assert batch["observation.images.center"].shape == (1, 3, 88, 200)
    action = post(policy.select_action(batch))
    assert action.shape == (1, 2) and torch.isfinite(action).all()


def test_larger_frames_are_cropped_and_resized(tmp_path):
    from lerobot_cil.experiments.synthetic import write_command_following_dataset

    root = tmp_path / "large"
    big = write_command_following_dataset(root, episodes=1, frames_per_episode=4, image_size=(120, 240))
    policy, pre, post = build(BranchedCILConfig, big, crop_top=0.2)
    batch = pre(batch_of(big, 2))
    assert batch["observation.images.center"].shape == (2, 3, 88, 200)
    assert post(policy.select_action(batch)).shape == (2, 2)


def test_invalid_command_is_refused(branched):
    _, pre, _ = branched
    observations, _ = env_observations(LEFT, count=2)
    for bad in (7.0, 1.5, float("nan"), -1.0):
        observations["observation.state"][:, 1] = bad
        with pytest.raises(ValueError, match="invalid command"):
            pre(dict(observations))


def test_state_with_other_columns_is_refused(branched):
    """A 4-column truck state fed to a policy trained on 2 columns must not be read as 2 rows."""
    _, pre, _ = branched
    observations, _ = env_observations(LEFT, count=1)
    observations["observation.state"] = torch.tensor([[3.0, 1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"trained on the 2 columns \['speed\.vel', 'command\.pos'\]"):
        pre(observations)


def test_wrong_image_size_is_a_clear_error(branched):
    _, pre, _ = branched
    observations, _ = env_observations(LEFT, count=1)
    observations["observation.images.center"] = torch.rand(1, 3, 480, 640)
    with pytest.raises(ValueError, match=r"\(3, 480, 640\).*trained on \(3, 88, 200\)"):
        pre(observations)


def test_missing_camera_at_inference(branched):
    policy, pre, _ = branched
    observations, _ = env_observations(LEFT, count=1)
    observations["observation.images.front"] = observations.pop("observation.images.center")
    with pytest.raises(KeyError, match=r"observation\.images\.center"):
        policy.select_action(pre(observations))


def _features(dataset):
    from lerobot.policies.factory import dataset_to_policy_features

    return dataset_to_policy_features(dataset.meta.features)


def test_dataset_without_command_column(dataset):
    features = dict(dataset.meta.features)
    features["observation.state"] = {**features["observation.state"], "names": ["speed.vel", "gear.pos"]}
    config = BranchedCILConfig(device="cpu")
    config.input_features = {k: v for k, v in _features(dataset).items() if v.type is not FeatureType.ACTION}
    config.output_features = {"action": _features(dataset)["action"]}
    config.set_dataset_feature_metadata(features)
    with pytest.raises(ValueError, match=r"needs \['command\.pos'\].*non-conditional"):
        BranchedCILPolicy(config)
    # A non-conditional model does not need the command.
    baseline = CommandInputCILConfig(device="cpu", conditioning="none")
    baseline.input_features, baseline.output_features = config.input_features, config.output_features
    baseline.set_dataset_feature_metadata(features)
    CommandInputCILPolicy(baseline)


def test_dataset_without_camera(dataset):
    config = BranchedCILConfig(device="cpu")
    features = _features(dataset)
    config.input_features = {"observation.state": features["observation.state"]}
    config.output_features = {"action": features["action"]}
    config.set_dataset_feature_metadata(dataset.meta.features)
    with pytest.raises(ValueError, match=r"needs the camera 'observation\.images\.center'.*no cameras"):
        BranchedCILPolicy(config)
    config.input_features["observation.images.front"] = PolicyFeature(FeatureType.VISUAL, (3, 88, 200))
    with pytest.raises(ValueError, match=r"--policy\.camera"):
        BranchedCILPolicy(config)


def test_non_finite_outputs_become_neutral(branched):
    policy, pre, post = branched
    observations, _ = env_observations(RIGHT, count=3)
    batch = pre(observations)
    batch["observation.images.center"][1] = float("nan")
    action = post(policy.select_action(batch))
    assert torch.isfinite(action).all()
    assert action[1].tolist() == [0.0, 0.0]
    assert (action.abs() <= 1).all()
    # The postprocessor enforces the same on whatever reaches it.
    assert post(torch.tensor([[float("inf"), 0.5], [3.0, -2.0]])).tolist() == [[0.0, 0.0], [1.0, -1.0]]


def test_inference_post_processing_flags(dataset):
    policy, pre, _ = build(BranchedCILConfig, dataset)
    observations, _ = env_observations(STRAIGHT, count=4)
    observations["observation.state"][:, 0] = 0.0  # standing still
    batch = pre(observations)
    state = batch["observation.state"]
    head = policy.network.heads[STRAIGHT][-1]
    speed_head = policy.network.speed_head[-1]
    with torch.no_grad():  # make the straight head brake lightly and the speed branch say "go"
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0, -0.05]))
        speed_head.weight.zero_()
        speed_head.bias.fill_((5.0 - policy.speed_mean.item()) / policy.speed_std.item())
    assert policy.select_action(batch)[:, 1].allclose(torch.tensor(-0.05))
    policy.config.brake_threshold = 0.1
    assert (policy.select_action(batch)[:, 1] == 0).all()
    policy.config.avoid_stopping = True
    assert (policy.select_action(batch)[:, 1] == policy.config.avoid_stopping_throttle).all()
    policy.config.avoid_stopping, policy.config.brake_threshold = False, 0.0
    with torch.no_grad():
        head.bias.copy_(torch.tensor([0.0, 0.8]))
    batch["observation.state"] = state.clone()
    batch["observation.state"][:, 0] = (9.0 - policy.speed_mean) / policy.speed_std
    policy.config.max_speed = 8.0
    assert (policy.select_action(batch)[:, 1] == 0).all()


@pytest.mark.parametrize("label", ["constant", "pursuit"])
@pytest.mark.parametrize("side_cameras", [("left", "right"), ("right", "left")])
def test_side_cameras_shift_the_steering_label(dataset, side_cameras, label):
    """Each side camera gets its own correction, whatever the order it is listed in."""
    policy, pre, _ = build(
        BranchedCILConfig,
        dataset,
        side_camera_probability=1.0,
        use_augmentation=False,
        side_cameras=side_cameras,
        side_camera_label=label,
    )
    batch = pre(batch_of(dataset, 8))
    policy.train()
    torch.manual_seed(0)
    images, target = policy._training_images_and_target(batch)
    original = batch["action"][:, 0]
    speed = batch["observation.state"][:, 0] * policy.speed_std + policy.speed_mean
    shift = pursuit_correction(speed, math.radians(30))
    if label == "constant":
        shift = torch.full_like(speed, 0.6 * math.radians(30))
    from_left = (images == batch["observation.images.left"]).flatten(1).all(1)
    from_right = (images == batch["observation.images.right"]).flatten(1).all(1)
    assert (from_left | from_right).all() and from_left.any() and from_right.any()
    assert target[from_left, 0].allclose((original[from_left] + shift[from_left]).clamp(-1, 1))
    assert target[from_right, 0].allclose((original[from_right] - shift[from_right]).clamp(-1, 1))
    policy.eval()
    images, target = policy._training_images_and_target(batch)
    assert images is batch["observation.images.center"] and target[:, 0].equal(original)


def pursuit_correction(speed, yaw: float):
    """The simulator expert's pure-pursuit steering for a heading error `yaw` (its own formula)."""
    lookahead = torch.clamp(0.6 * speed + 2.0, min=4.0)
    return torch.atan(2 * 2.7 * math.sin(yaw) / lookahead) / math.radians(35.0)


def test_pursuit_side_camera_label_is_what_the_expert_would_steer(dataset):
    """0.31 for the constant label at 30 degrees; the pursuit label, from the expert's own
    controller: at 5.5 m/s 0.77 (the issue's estimate), more at rest, less when fast, and it
    follows the simulator's expert, driven with its heading turned by the camera's yaw."""
    from lerobot_cil.sim.expert import Expert
    from lerobot_cil.sim.planner import route_from_roads
    from lerobot_cil.sim.town import make_town
    from lerobot_cil.sim.vehicle import Vehicle, VehicleState

    policy, _, _ = build(BranchedCILConfig, dataset)
    constant, _, _ = build(BranchedCILConfig, dataset, side_camera_label="constant")
    speeds = torch.tensor([0.0, 5.5, 7.0])
    got = policy.side_camera_correction(speeds)
    assert got.tolist() == pytest.approx([0.97, 0.77, 0.67], abs=0.01)
    assert constant.side_camera_correction(speeds).tolist() == pytest.approx([0.314] * 3, abs=1e-3)
    # The expert on a straight lane, once aligned, once turned 30 degrees left (as the left
    # camera looks): the difference of its steering is the label's correction.
    town = make_town("town1")
    road = max(town.lanes, key=lambda r: (town.lanes[r].tangents @ town.lanes[r].tangents[0]).min())
    route = route_from_roads(town, [road], 1.0, town.lanes[road].length - 1.0)
    (x, y), (tx, ty) = route.path.points[3], route.path.tangents[3]
    for speed in (0.0, 5.5):
        steer = []
        for turn in (0.0, math.radians(30)):
            vehicle = Vehicle(VehicleState(float(x), float(y), math.atan2(ty, tx) + turn, speed))
            steer.append(Expert(route).act(vehicle)[0])
        expected = float(policy.side_camera_correction(torch.tensor([speed]))[0])
        assert steer[1] - steer[0] == pytest.approx(expected, abs=0.03), speed


def test_standstill_balancing_weighs_moving_off_like_waiting(dataset):
    """Frames at rest that move off get the waiting ones' total weight (capped), only in
    training and only with balance_standstill; the weights still sum to 1."""
    policy, pre, _ = build(BranchedCILConfig, dataset, use_augmentation=False)
    off, _, _ = build(BranchedCILConfig, dataset, use_augmentation=False, balance_standstill=False)
    batch = pre(batch_of(dataset, 8))
    n = batch["action"].shape[0]
    state = batch["observation.state"].clone()
    at_rest = torch.tensor([True, True, True, True, True, False, False, False])[:n]
    speed = torch.where(at_rest, 0.0, 6.0)
    state[:, 0] = (speed - policy.speed_mean) / policy.speed_std
    batch["observation.state"] = state
    batch[COMMAND_KEY] = torch.zeros(n, dtype=torch.long)  # one command: plain weights 1/n
    target = batch["action"].reshape(n, -1).float().clone()
    target[:, 1] = torch.tensor([-1.0, -1.0, -1.0, -1.0, 0.5, 0.3, 0.3, 0.3])[:n]  # 4 wait, 1 goes
    per_sample = torch.ones(n)
    for p in (policy, off):
        p.train()
    weights = policy._sample_weights(batch, per_sample, target)
    assert weights.sum() == pytest.approx(1.0)
    assert weights[4] == pytest.approx(4 * weights[5]) and weights[0] == pytest.approx(weights[5])
    assert off._sample_weights(batch, per_sample, target).tolist() == pytest.approx([1 / n] * n)
    policy.eval()
    assert policy._sample_weights(batch, per_sample, target).tolist() == pytest.approx([1 / n] * n)
    policy.train()
    policy.config.standstill_max_weight = 2.0
    capped = policy._sample_weights(batch, per_sample, target)
    assert capped[4] == pytest.approx(2 * capped[5])


def test_augmentation_only_while_training(dataset):
    policy, pre, _ = build(BranchedCILConfig, dataset, conv_dropout=0.0, fc_dropout=0.0, branch_dropout=0.0)
    batch = pre(batch_of(dataset, 4))
    policy.eval()
    with torch.no_grad():
        assert policy.forward(batch)[0] == policy.forward(batch)[0]
    calls = []
    policy.augment.register_forward_hook(lambda *args: calls.append(1))
    policy.forward(batch)
    assert not calls
    policy.train()
    policy.forward(batch)
    assert calls


def test_bfloat16_matches_float32_closely(dataset):
    policy, pre, _ = build(BranchedCILConfig, dataset)
    batch = pre(batch_of(dataset, 4))
    reference = policy.select_action(batch)
    policy.config.dtype = "bfloat16"
    fast = policy.select_action(batch)
    assert (fast - reference).abs().max() < 0.05


def test_config_validation():
    with pytest.raises(ValueError, match="IDENTITY"):
        BranchedCILConfig(normalization_mapping={"ACTION": "MEAN_STD"})
    with pytest.raises(ValueError, match="goal_columns"):
        CommandInputCILConfig(conditioning="goal")
    with pytest.raises(ValueError, match="crop"):
        BranchedCILConfig(crop_top=0.6, crop_bottom=0.5)
    # Everything downstream (datasets, balancing, the simulator) has the contract's 4 commands.
    with pytest.raises(ValueError, match=r"num_branches must be 4.*0 follow, 1 left, 2 straight, 3 right"):
        BranchedCILConfig(num_branches=3)
    with pytest.raises(ValueError, match="num_commands must be 4"):
        CommandInputCILConfig(num_commands=5)
    # The augmentation works on [0, 1] pixels inside the policy, after the preprocessor.
    with pytest.raises(ValueError, match=r"normalization_mapping\['VISUAL'\] must be IDENTITY"):
        BranchedCILConfig(normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MEAN_STD"})
    with pytest.raises(ValueError, match="which way each camera is turned"):
        BranchedCILConfig(side_cameras=("left", "rear"))
