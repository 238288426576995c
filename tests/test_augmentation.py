"""Tests for the paper's photometric augmentation (lerobot_cil/policies/augmentation.py)."""

import dataclasses

import pytest
import torch

from lerobot_cil.policies.augmentation import (
    PhotometricAugmentation,
    PhotometricAugmentationConfig,
    adjust_brightness,
    adjust_contrast,
    adjust_tone,
    gaussian_blur,
)

torch.set_num_threads(1)

PROB_FIELDS = (
    "contrast_prob",
    "brightness_prob",
    "tone_prob",
    "blur_prob",
    "noise_prob",
    "salt_pepper_prob",
    "region_dropout_prob",
)
H, W = 32, 48


def only(prob_field: str | None, prob: float = 1.0, **kwargs) -> PhotometricAugmentationConfig:
    """A config with every transform off except `prob_field` (at probability `prob`)."""
    probs = {name: 0.0 for name in PROB_FIELDS}
    if prob_field is not None:
        probs[prob_field] = prob
    return PhotometricAugmentationConfig(**probs, **kwargs)


def all_on(**kwargs) -> PhotometricAugmentationConfig:
    return PhotometricAugmentationConfig(**{name: 1.0 for name in PROB_FIELDS}, **kwargs)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_images(b: int = 8, h: int = H, w: int = W, seed: int = 0) -> torch.Tensor:
    """Smooth-ish random colour images well inside [0, 1], so small changes don't clip."""
    g = gen(seed)
    base = 0.3 + 0.4 * torch.rand(b, 3, 1, 1, generator=g)
    return (base + 0.1 * torch.rand(b, 3, h, w, generator=g)).clamp(0, 1)


def checkerboard(b: int = 4, h: int = H, w: int = W) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    board = ((ys + xs) % 2).float()
    return board.expand(b, 3, h, w).clone()


# --- dtype, shape, range ---------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_float_shape_dtype_range(dtype: torch.dtype) -> None:
    x = torch.rand(6, 3, H, W, generator=gen()).to(dtype)
    out = PhotometricAugmentation(all_on())(x, gen(1))
    assert out.shape == x.shape
    assert out.dtype == dtype
    assert out.min() >= 0 and out.max() <= 1
    assert not torch.equal(out, x)


def test_uint8_shape_dtype_range() -> None:
    x = torch.randint(0, 256, (6, 3, H, W), generator=gen(), dtype=torch.uint8)
    out = PhotometricAugmentation(all_on())(x, gen(1))
    assert out.shape == x.shape
    assert out.dtype == torch.uint8
    assert not torch.equal(out, x)


def test_uint8_matches_float_path() -> None:
    x = torch.randint(0, 256, (4, 3, H, W), generator=gen(), dtype=torch.uint8)
    aug = PhotometricAugmentation(all_on())
    out_u8 = aug(x, gen(3))
    out_f = aug(x.float() / 255, gen(3))
    assert (out_u8.float() - out_f * 255).abs().max() <= 0.5 + 1e-3


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.float16])
def test_all_probabilities_zero_is_identity(dtype: torch.dtype) -> None:
    if dtype == torch.uint8:
        x = torch.randint(0, 256, (5, 3, H, W), generator=gen(), dtype=torch.uint8)
    else:
        x = torch.rand(5, 3, H, W, generator=gen()).to(dtype)
    out = PhotometricAugmentation(only(None))(x, gen(1))
    assert out.dtype == dtype
    assert torch.equal(out, x)


def test_probability_zero_transform_is_bit_exact_for_unselected_images() -> None:
    x = random_images(32)
    out = PhotometricAugmentation(only("contrast_prob", prob=0.5))(x, gen(2))
    same = (out == x).flatten(1).all(dim=1)
    assert 0 < same.sum() < 32  # some images untouched (bit-exact), some changed


def test_rejects_bad_inputs() -> None:
    aug = PhotometricAugmentation()
    with pytest.raises(ValueError):
        aug(torch.rand(3, H, W))
    with pytest.raises(TypeError):
        aug(torch.zeros(1, 3, H, W, dtype=torch.int64))


def test_no_state_dict_entries() -> None:
    aug = PhotometricAugmentation()
    assert len(aug.state_dict()) == 0
    assert list(aug.parameters()) == []
    policy_like = torch.nn.Sequential(torch.nn.Linear(2, 2))
    before = set(policy_like.state_dict())
    policy_like.add_module("augment", aug)
    assert set(policy_like.state_dict()) == before


def test_works_without_generator() -> None:
    x = random_images(4)
    out = PhotometricAugmentation(all_on())(x)
    assert out.shape == x.shape and out.min() >= 0 and out.max() <= 1


def test_under_bf16_autocast() -> None:
    x = random_images(4)
    aug = PhotometricAugmentation(all_on())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = aug(x, gen(5))
    assert out.dtype == torch.float32
    assert out.min() >= 0 and out.max() <= 1
    # Internally float32: identical to the result without autocast.
    torch.testing.assert_close(out, aug(x, gen(5)))


# --- each transform alone --------------------------------------------------------------------------------


def test_brightness_positive_offset_raises_mean() -> None:
    x = random_images(4)
    out = adjust_brightness(x, torch.full((4,), 0.1))
    torch.testing.assert_close(out.mean(dim=(1, 2, 3)), x.mean(dim=(1, 2, 3)) + 0.1)


def test_brightness_module_is_uniform_per_image_offset() -> None:
    x = random_images(16)
    out = PhotometricAugmentation(only("brightness_prob", brightness_max=0.2))(x, gen(1))
    diff = (out - x).flatten(1)
    offsets = diff.mean(dim=1)
    # Same offset on every pixel of an image (nothing clips with these images), within the range.
    torch.testing.assert_close(diff, offsets[:, None].expand_as(diff), atol=1e-5, rtol=0)
    assert offsets.abs().max() <= 0.2 + 1e-5
    assert (offsets > 0).any() and (offsets < 0).any()


def test_contrast_stretches_std_about_mean() -> None:
    x = random_images(4)
    out = adjust_contrast(x, torch.full((4,), 1.5))
    assert torch.all(out.std(dim=(1, 2, 3)) > 1.4 * x.std(dim=(1, 2, 3)))
    # Scaled about the gray mean, which a pure scaling keeps in place.
    luma = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    torch.testing.assert_close((out * luma).sum(1).mean((1, 2)), (x * luma).sum(1).mean((1, 2)))
    lower = adjust_contrast(x, torch.full((4,), 0.5))
    assert torch.all(lower.std(dim=(1, 2, 3)) < 0.6 * x.std(dim=(1, 2, 3)))


def test_contrast_module_ratio_within_range() -> None:
    x = random_images(16)
    out = PhotometricAugmentation(only("contrast_prob", contrast_max=0.4))(x, gen(1))
    ratio = out.std(dim=(1, 2, 3)) / x.std(dim=(1, 2, 3))
    assert torch.all(ratio >= 0.6 - 1e-3) and torch.all(ratio <= 1.4 + 1e-3)
    assert (ratio > 1.05).any() and (ratio < 0.95).any()


def test_tone_changes_channel_ratios() -> None:
    x = random_images(4)
    gains = torch.tensor([1.2, 1.0, 0.8]).expand(4, 3)
    out = adjust_tone(x, gains)
    torch.testing.assert_close(out.mean(dim=(2, 3)) / x.mean(dim=(2, 3)), gains)


def test_tone_module_per_channel_gains_within_range() -> None:
    x = random_images(16)
    out = PhotometricAugmentation(only("tone_prob", tone_max=0.2))(x, gen(1))
    ratio = out.mean(dim=(2, 3)) / x.mean(dim=(2, 3))  # (B, C)
    assert torch.all(ratio >= 0.8 - 1e-4) and torch.all(ratio <= 1.2 + 1e-4)
    # Red/green ratio changes, i.e. a colour cast rather than a plain brightness change.
    rg_in = x[:, 0].mean((1, 2)) / x[:, 1].mean((1, 2))
    rg_out = out[:, 0].mean((1, 2)) / out[:, 1].mean((1, 2))
    assert ((rg_out / rg_in - 1).abs() > 0.02).sum() >= 8


def test_blur_reduces_checkerboard_high_frequency() -> None:
    x = checkerboard(3)
    out = gaussian_blur(x, torch.tensor([0.5, 0.7, 1.0]), kernel_size=7)
    var = out.var(dim=(1, 2, 3))
    assert torch.all(var < 0.5 * x.var(dim=(1, 2, 3)))
    interior_var = out[..., 3:-3, 3:-3].var(dim=(1, 2, 3))  # away from the padded border
    assert interior_var[0] > interior_var[1] > interior_var[2]  # stronger blur, less high-frequency energy
    # Horizontal neighbour differences measure the Nyquist-frequency energy directly.
    hf = (out[..., 1:] - out[..., :-1]).abs().mean(dim=(1, 2, 3))
    assert torch.all(hf < 0.5)
    torch.testing.assert_close(out.mean(dim=(1, 2, 3)), x.mean(dim=(1, 2, 3)), atol=0.02, rtol=0)


def test_blur_zero_sigma_is_identity() -> None:
    x = random_images(2)
    torch.testing.assert_close(gaussian_blur(x, torch.zeros(2), kernel_size=7), x)


def test_blur_module_blurs_every_image() -> None:
    x = checkerboard(8)
    out = PhotometricAugmentation(only("blur_prob", blur_sigma_min=0.5, blur_sigma_max=1.5))(x, gen(1))
    var = out.var(dim=(1, 2, 3))
    assert torch.all(var < 0.5 * x.var(dim=(1, 2, 3)))
    assert var.unique().numel() == 8  # each image its own sigma


def test_gaussian_noise_std_within_range() -> None:
    x = torch.full((16, 3, H, W), 0.5)
    out = PhotometricAugmentation(only("noise_prob", noise_std_max=0.05))(x, gen(1))
    residual = (out - x).flatten(1)
    std = residual.std(dim=1)
    assert torch.all(std <= 0.05 * 1.1)
    assert (std > 0.01).sum() >= 8
    assert residual.mean().abs() < 2e-3


def test_salt_and_pepper_fraction() -> None:
    b = 32
    x = torch.full((b, 3, 64, 64), 0.5)
    out = PhotometricAugmentation(only("salt_pepper_prob", salt_pepper_max=0.2))(x, gen(1))
    salt = (out == 1).all(dim=1).flatten(1).float().mean(dim=1)
    pepper = (out == 0).all(dim=1).flatten(1).float().mean(dim=1)
    # Every pixel is untouched or fully black/white; nothing in between.
    assert torch.all((out == 0.5) | (out == 0) | (out == 1))
    assert torch.all(salt + pepper <= 0.2 + 0.01)
    assert 0.07 < (salt + pepper).mean() < 0.13  # fraction ~ U[0, 0.2], mean 0.1
    # Half salt, half pepper. Per image each share is binomial over 4096 pixels (the difference has
    # a std of about 0.007 at the largest fraction), so the per-image bound is ~4 std; pooled, ~0.002.
    torch.testing.assert_close(salt, pepper, atol=0.03, rtol=0)
    assert abs(float(salt.mean() - pepper.mean())) < 0.006
    # The per-image fraction varies, i.e. it is sampled per image.
    assert (salt + pepper).std() > 0.02


def test_region_dropout_single_rectangle_area() -> None:
    b = 24
    x = random_images(b, h=88, w=200)
    cfg = only("region_dropout_prob", region_max_rectangles=1, region_area_fraction=0.01)
    out = PhotometricAugmentation(cfg)(x, gen(1))
    zero = (out == 0).all(dim=1)  # (B, H, W)
    frac = zero.flatten(1).float().mean(dim=1)
    with_rect = frac > 0
    assert 0 < with_rect.sum() < b  # 0 or 1 rectangle per image
    assert torch.all((frac[with_rect] > 0.007) & (frac[with_rect] < 0.013))
    for mask in zero[with_rect]:  # the zeroed pixels form one filled rectangle
        rows = mask.any(dim=1).nonzero().squeeze(1)
        cols = mask.any(dim=0).nonzero().squeeze(1)
        assert mask[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1].all()
        assert mask.sum() == (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)
    # Everything outside the rectangles is untouched.
    assert torch.equal(out * (~zero[:, None]), x * (~zero[:, None]))


def test_region_dropout_many_rectangles() -> None:
    b = 48
    x = random_images(b, h=88, w=200)
    out = PhotometricAugmentation(only("region_dropout_prob", region_max_rectangles=6))(x, gen(1))
    frac = (out == 0).all(dim=1).flatten(1).float().mean(dim=1)
    assert torch.all(frac <= 6 * 0.013)
    assert 0.02 < frac.mean() < 0.04  # count ~ U{0..6}: about 3 rectangles of 1% on average
    assert frac.unique().numel() > 4


# --- randomness ------------------------------------------------------------------------------------------


def test_per_sample_randomness() -> None:
    x = random_images(1).expand(16, 3, H, W).clone()
    out = PhotometricAugmentation()(x, gen(1))  # default probabilities 0.5
    flat = out.flatten(1)
    distinct = {tuple(row.tolist()) for row in flat[:, :64]}
    assert len(distinct) >= 12
    assert not torch.allclose(flat[0], flat[1])


def test_per_sample_subsets() -> None:
    x = random_images(1).expand(64, 3, H, W).clone()
    out = PhotometricAugmentation(only("brightness_prob", prob=0.5))(x, gen(1))
    changed = (out != x).flatten(1).any(dim=1)
    assert 16 < changed.sum() < 48


def test_seed_reproducibility() -> None:
    x = random_images(8)
    aug = PhotometricAugmentation(all_on())
    assert torch.equal(aug(x, gen(7)), aug(x, gen(7)))
    assert not torch.equal(aug(x, gen(7)), aug(x, gen(8)))


# --- no geometric change ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "prob_field", ["contrast_prob", "brightness_prob", "tone_prob", "blur_prob", "noise_prob"]
)
def test_bright_pixel_stays_in_place(prob_field: str) -> None:
    b = 8
    x = torch.zeros(b, 3, H, W)
    rows = torch.arange(b) * 3 + 2
    cols = torch.arange(b) * 5 + 3
    x[torch.arange(b), :, rows, cols] = 1.0
    out = PhotometricAugmentation(only(prob_field))(x, gen(1))
    flat_idx = out.flatten(2).argmax(dim=2)  # (B, C)
    expected = (rows * W + cols)[:, None].expand(b, 3)
    assert torch.equal(flat_idx, expected)


def test_pixel_replacing_transforms_do_not_move_pixels() -> None:
    x = random_images(8)
    sp = PhotometricAugmentation(only("salt_pepper_prob", salt_pepper_max=0.2))(x, gen(1))
    assert torch.all((sp == x) | (sp == 0) | (sp == 1))
    rd = PhotometricAugmentation(only("region_dropout_prob"))(x, gen(1))
    assert torch.all((rd == x) | (rd == 0))


# --- config ----------------------------------------------------------------------------------------------


def test_default_config_is_json_friendly() -> None:
    cfg = PhotometricAugmentationConfig()
    for field in dataclasses.fields(cfg):
        assert type(getattr(cfg, field.name)) in (int, float, bool)
    assert PhotometricAugmentation(cfg).blur_kernel_size == 7


@pytest.mark.parametrize(
    "overrides",
    [
        {"contrast_prob": 1.5},
        {"noise_prob": -0.1},
        {"region_dropout_prob": float("nan")},
        {"contrast_max": -0.1},
        {"contrast_max": 1.2},
        {"brightness_max": -0.2},
        {"tone_max": 2.0},
        {"noise_std_max": -0.01},
        {"salt_pepper_max": -0.01},
        {"blur_sigma_min": -1.0},
        {"blur_sigma_min": 2.0, "blur_sigma_max": 1.0},
        {"region_max_rectangles": -1},
        {"region_max_rectangles": 2.5},
        {"region_area_fraction": 0.0},
        {"region_aspect_max": 0.5},
    ],
)
def test_invalid_config_raises(overrides: dict) -> None:
    with pytest.raises(ValueError):
        PhotometricAugmentationConfig(**overrides)


# --- realistic batch -------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_full_size_batch(dtype: torch.dtype) -> None:
    x = torch.rand(120, 3, 88, 200, generator=gen())
    if dtype == torch.uint8:
        x = (x * 255).round().to(torch.uint8)
    out = PhotometricAugmentation()(x, gen(1))
    assert out.shape == x.shape and out.dtype == dtype
    if dtype == torch.float32:
        assert out.min() >= 0 and out.max() <= 1
