"""Building policies the way lerobot-train does: make_policy + make_pre_post_processors."""

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

# Faster to fit on tiny data than the paper's defaults, same network. Eager: compiling would
# cost more than these short fits take (tests/test_training_speed.py covers the compiled step).
FAST_FIT = dict(
    optimizer_lr=1e-3,
    conv_dropout=0.0,
    fc_dropout=0.1,
    branch_dropout=0.0,
    use_augmentation=False,
    compile_model=False,
)


def build(config_cls: type, dataset, **overrides: Any):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    config = config_cls(device="cpu", **overrides)
    policy = make_policy(config, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    return policy, pre, post


def batch_of(dataset, size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=size, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    batch = next(iter(loader))
    return {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}


def fit(policy, pre, frames: dict[str, torch.Tensor], steps: int, batch_size: int = 32, seed: int = 0):
    """Adam on random minibatches of an in-memory copy of the dataset."""
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(policy.parameters(), lr=policy.config.optimizer_lr)
    policy.train()
    n = len(next(iter(frames.values())))
    for _ in range(steps):
        index = torch.randint(0, n, (batch_size,))
        loss, _ = policy.forward(pre({k: v[index] for k, v in frames.items()}))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    return policy


@contextmanager
def tmpfs(path: Path, size: str = "64m") -> Iterator[Path]:
    """A small disk of its own at `path` (a tmpfs; root only, else the test is skipped): to fill
    up, remount read-only, or stand in for a USB stick."""
    import pytest

    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)
