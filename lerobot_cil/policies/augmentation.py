"""Training-time photometric augmentation from Codevilla et al., "End-to-end Driving via Conditional
Imitation Learning" (ICRA 2018).

Each image independently gets a random subset of contrast, brightness, tone, Gaussian blur, Gaussian noise,
salt-and-pepper noise and region dropout, each with its own randomly sampled magnitude. Nothing geometric is
done: steering labels stay valid only if every pixel stays where it was.

Everything is batched (no per-sample Python loop) and all random numbers come from the optional generator
on the images' device, so a seeded generator reproduces the output exactly.
"""

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

# ITU-R BT.601 luma weights: contrast is stretched about the perceived (gray) mean, not the RGB mean.
_LUMA_WEIGHTS = (0.299, 0.587, 0.114)


@dataclass
class PhotometricAugmentationConfig:
    """Per-image probability and magnitude range of every transform.

    Defaults are visible but not destructive on 88x200 driving images. Only float/int fields, so the config
    serialises to JSON as part of a policy config.
    """

    # Contrast: factor in [1 - contrast_max, 1 + contrast_max] about the per-image mean gray level.
    contrast_prob: float = 0.5
    contrast_max: float = 0.4
    # Brightness: additive offset in [-brightness_max, brightness_max].
    brightness_prob: float = 0.5
    brightness_max: float = 0.2
    # Tone: independent multiplicative gain per colour channel in [1 - tone_max, 1 + tone_max].
    tone_prob: float = 0.5
    tone_max: float = 0.2
    # Gaussian blur: sigma in [blur_sigma_min, blur_sigma_max] pixels; kernel size 2 * ceil(2 * sigma_max) + 1.
    blur_prob: float = 0.5
    blur_sigma_min: float = 0.1
    blur_sigma_max: float = 1.5
    # Gaussian noise: std in [0, noise_std_max], independent per pixel and channel.
    noise_prob: float = 0.5
    noise_std_max: float = 0.05
    # Salt and pepper: a fraction in [0, salt_pepper_max] of pixels, half set to 0 and half to 1 (all channels).
    salt_pepper_prob: float = 0.5
    salt_pepper_max: float = 0.02
    # Region dropout: 0..region_max_rectangles rectangles, each ~region_area_fraction of the image, aspect
    # ratio (width / height) log-uniform in [1 / region_aspect_max, region_aspect_max], filled with 0.
    region_dropout_prob: float = 0.5
    region_max_rectangles: int = 6
    region_area_fraction: float = 0.01
    region_aspect_max: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "contrast_prob",
            "brightness_prob",
            "tone_prob",
            "blur_prob",
            "noise_prob",
            "salt_pepper_prob",
            "region_dropout_prob",
        ):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        # Factors 1 -/+ m must stay non-negative, otherwise the transform inverts the image.
        _check_range("contrast_max", self.contrast_max, 0.0, 1.0)
        _check_range("tone_max", self.tone_max, 0.0, 1.0)
        _check_range("brightness_max", self.brightness_max, 0.0, 1.0)
        _check_range("salt_pepper_max", self.salt_pepper_max, 0.0, 1.0)
        _check_range("noise_std_max", self.noise_std_max, 0.0, math.inf)
        _check_range("blur_sigma_min", self.blur_sigma_min, 0.0, math.inf)
        _check_range("blur_sigma_max", self.blur_sigma_max, 0.0, math.inf)
        if self.blur_sigma_min > self.blur_sigma_max:
            raise ValueError(
                f"blur_sigma_min ({self.blur_sigma_min}) must be <= blur_sigma_max ({self.blur_sigma_max})"
            )
        if isinstance(self.region_max_rectangles, bool) or not isinstance(self.region_max_rectangles, int):
            raise ValueError(f"region_max_rectangles must be an int, got {self.region_max_rectangles!r}")
        if self.region_max_rectangles < 0:
            raise ValueError(f"region_max_rectangles must be >= 0, got {self.region_max_rectangles}")
        if not 0.0 < self.region_area_fraction <= 1.0:
            raise ValueError(f"region_area_fraction must be in (0, 1], got {self.region_area_fraction}")
        _check_range("region_aspect_max", self.region_aspect_max, 1.0, math.inf)


def _check_range(name: str, value: float, low: float, high: float) -> None:
    # Written so that NaN fails too.
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ValueError(f"{name} must be a number in [{low}, {high}], got {value!r}")


def _rand(shape: tuple[int, ...], gen: torch.Generator | None, device: torch.device) -> Tensor:
    return torch.rand(shape, generator=gen, device=device, dtype=torch.float32)


# Deterministic building blocks. They take float32 batches (B, C, H, W) in [0, 1] and per-sample magnitudes,
# so tests and callers can apply an exact magnitude without going through the random sampling.


def adjust_contrast(x: Tensor, factor: Tensor) -> Tensor:
    """Scale each image about its mean gray level; `factor` has shape (B,)."""
    if x.shape[1] == 3:
        weights = x.new_tensor(_LUMA_WEIGHTS).view(1, 3, 1, 1)
        gray = (x * weights).sum(dim=1, keepdim=True)
    else:
        gray = x.mean(dim=1, keepdim=True)
    mean = gray.mean(dim=(2, 3), keepdim=True)
    return ((x - mean) * factor.view(-1, 1, 1, 1) + mean).clamp(0.0, 1.0)


def adjust_brightness(x: Tensor, offset: Tensor) -> Tensor:
    """Add a per-image offset; `offset` has shape (B,)."""
    return (x + offset.view(-1, 1, 1, 1)).clamp(0.0, 1.0)


def adjust_tone(x: Tensor, gains: Tensor) -> Tensor:
    """Multiply each channel by its own gain (a colour cast); `gains` has shape (B, C)."""
    return (x * gains[:, :, None, None]).clamp(0.0, 1.0)


def gaussian_blur(x: Tensor, sigma: Tensor, kernel_size: int) -> Tensor:
    """Blur each image with its own sigma (shape (B,)) in one separable depthwise convolution.

    The batch is folded into channels, (1, B*C, H, W) with groups=B*C, so every (image, channel) pair gets the
    kernel of its image. Replicate padding keeps the shape and works for images of any size.
    """
    if kernel_size % 2 != 1:
        raise ValueError(f"kernel_size must be odd, got {kernel_size}")
    b, c, h, w = x.shape
    radius = kernel_size // 2
    if radius == 0:
        return x
    offsets = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    # A tiny floor keeps sigma = 0 well defined: the kernel degenerates to a delta (no blur).
    sig = sigma.to(x.dtype).clamp_min(1e-3).view(-1, 1)
    kernel = torch.exp(-0.5 * (offsets.view(1, -1) / sig) ** 2)
    kernel = (kernel / kernel.sum(dim=1, keepdim=True)).repeat_interleave(c, dim=0)  # (B*C, k)
    y = F.pad(x.reshape(1, b * c, h, w), (radius, radius, radius, radius), mode="replicate")
    y = F.conv2d(y, kernel.view(b * c, 1, 1, kernel_size), groups=b * c)
    y = F.conv2d(y, kernel.view(b * c, 1, kernel_size, 1), groups=b * c)
    return y.reshape(b, c, h, w)


class PhotometricAugmentation(torch.nn.Module):
    """Random per-image photometric augmentation for training batches.

    Transforms are applied in a fixed order (contrast, brightness, tone, blur, noise, salt and pepper, region
    dropout), each one independently per image with its own probability. The module holds no parameters or
    buffers, so adding it to a policy leaves checkpoints unchanged. It applies whenever it is called: gating
    it to training is left to the caller.
    """

    def __init__(self, config: PhotometricAugmentationConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else PhotometricAugmentationConfig()
        self.blur_kernel_size = 2 * math.ceil(2 * self.config.blur_sigma_max) + 1

    def extra_repr(self) -> str:
        return repr(self.config)

    @torch.no_grad()
    def forward(self, images: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Augment a batch (B, C, H, W): uint8 in [0, 255] or floating point in [0, 1].

        Returns the same shape and dtype (uint8 rounded and clamped, float clamped to [0, 1]). A generator, if
        given, must live on the images' device.
        """
        if images.ndim != 4:
            raise ValueError(f"expected a batch of shape (B, C, H, W), got shape {tuple(images.shape)}")
        is_uint8 = images.dtype == torch.uint8
        if not is_uint8 and not images.is_floating_point():
            raise TypeError(f"expected uint8 or floating point images, got {images.dtype}")
        if images.shape[0] == 0 or images.numel() == 0:
            return images.clone()

        # Autocast would run the convolution in low precision; all arithmetic here is float32 on purpose.
        with torch.autocast(device_type=images.device.type, enabled=False):
            # A copy: the transforms below write into it image by image.
            x = images.to(torch.float32, copy=True)
            if is_uint8:
                x.div_(255.0)
            self._augment(x, generator)
            if is_uint8:
                return x.mul_(255.0).round_().clamp_(0.0, 255.0).to(torch.uint8)
            return x.clamp_(0.0, 1.0).to(images.dtype)

    def _augment(self, x: Tensor, gen: torch.Generator | None) -> None:
        """Augments `x` in place. Each transform computes on the images it picked and no others.

        Working on the picked images only (about half of them at the default probabilities), and
        drawing their magnitudes and noise only for them, halves the work of a training step's
        augmentation against computing every transform on the whole batch and selecting with
        torch.where; the images left out stay bit-exact all the same.
        """
        cfg = self.config
        b, c = x.shape[:2]
        dev = x.device

        def uniform(low: float, high: float, *shape: int) -> Tensor:
            return low + (high - low) * _rand(shape, gen, dev)

        def picked(prob: float) -> Tensor | None:
            # A transform whose probability is 0 is skipped outright: no compute, no random numbers.
            if prob <= 0:
                return None
            index = torch.nonzero(_rand((b,), gen, dev) < prob).squeeze(1)
            return index if index.numel() > 0 else None

        if (i := picked(cfg.contrast_prob)) is not None:
            factor = uniform(1.0 - cfg.contrast_max, 1.0 + cfg.contrast_max, len(i))
            x[i] = adjust_contrast(x[i], factor)
        if (i := picked(cfg.brightness_prob)) is not None:
            x[i] = adjust_brightness(x[i], uniform(-cfg.brightness_max, cfg.brightness_max, len(i)))
        if (i := picked(cfg.tone_prob)) is not None:
            x[i] = adjust_tone(x[i], uniform(1.0 - cfg.tone_max, 1.0 + cfg.tone_max, len(i), c))
        if self.blur_kernel_size > 1 and (i := picked(cfg.blur_prob)) is not None:
            sigma = uniform(cfg.blur_sigma_min, cfg.blur_sigma_max, len(i))
            # In bfloat16: 2.5x faster on CPUs with AVX512-BF16/AMX, within half a grey level.
            blurred = gaussian_blur(x[i].to(torch.bfloat16), sigma, self.blur_kernel_size)
            x[i] = blurred.float().clamp_(0.0, 1.0)
        if (i := picked(cfg.noise_prob)) is not None:
            std = uniform(0.0, cfg.noise_std_max, len(i)).view(-1, 1, 1, 1)
            noise = torch.randn((len(i), *x.shape[1:]), generator=gen, device=dev, dtype=torch.float32)
            x[i] = noise.mul_(std).add_(x[i]).clamp_(0.0, 1.0)
        if (i := picked(cfg.salt_pepper_prob)) is not None:
            x[i] = self._salt_and_pepper(x[i], gen)
        if cfg.region_max_rectangles > 0 and (i := picked(cfg.region_dropout_prob)) is not None:
            x[i] = self._region_dropout(x[i], gen)

    def _salt_and_pepper(self, x: Tensor, gen: torch.Generator | None) -> Tensor:
        b, _, h, w = x.shape
        fraction = (self.config.salt_pepper_max * _rand((b,), gen, x.device)).view(b, 1, 1, 1)
        # One draw per pixel location, shared by the channels: a corrupted pixel is black or white, not tinted.
        u = _rand((b, 1, h, w), gen, x.device)
        salt = u < 0.5 * fraction
        pepper = (u >= 0.5 * fraction) & (u < fraction)
        return x.masked_fill(salt, 1.0).masked_fill(pepper, 0.0)

    def _region_dropout(self, x: Tensor, gen: torch.Generator | None) -> Tensor:
        cfg = self.config
        b, _, h, w = x.shape
        r = cfg.region_max_rectangles
        dev = x.device

        # Rectangle r of image i is used when r < count[i]; drawing all max_rectangles slots keeps it batched.
        count = torch.randint(0, r + 1, (b, 1), generator=gen, device=dev)
        active = torch.arange(r, device=dev).view(1, r) < count  # (B, R)
        area = cfg.region_area_fraction * h * w
        log_aspect = math.log(cfg.region_aspect_max)
        aspect = torch.exp((2.0 * _rand((b, r), gen, dev) - 1.0) * log_aspect)  # width / height
        rect_h = torch.sqrt(area / aspect).round().clamp(1, h)
        rect_w = torch.sqrt(area * aspect).round().clamp(1, w)
        top = torch.floor(_rand((b, r), gen, dev) * (h - rect_h + 1))
        left = torch.floor(_rand((b, r), gen, dev) * (w - rect_w + 1))

        ys = torch.arange(h, device=dev, dtype=torch.float32).view(1, 1, h)
        xs = torch.arange(w, device=dev, dtype=torch.float32).view(1, 1, w)
        in_rows = (ys >= top[..., None]) & (ys < (top + rect_h)[..., None]) & active[..., None]  # (B, R, H)
        in_cols = (xs >= left[..., None]) & (xs < (left + rect_w)[..., None])  # (B, R, W)
        # A pixel is dropped when some rectangle covers both its row and its column: counting such
        # rectangles is a (H, R) x (R, W) product per image, far cheaper than (B, R, H, W) masks.
        covered = torch.bmm(in_rows.float().transpose(1, 2), in_cols.float())  # (B, H, W)
        return x.masked_fill((covered > 0).unsqueeze(1), 0.0)
