"""torch.compile for the training step, once training is under way, and eager everywhere else.

Compiled by inductor, the network's batch norm, dropout and ReLU become a few fused kernels
around the convolutions, forward and backward: on a 2-core CPU in bfloat16 the network's
forward + backward at batch 120 takes about 0.8x the eager time (the whole step about 0.9x).
Compiling costs 20-30 s there with a warm inductor cache (about 60 s cold), so it waits
`after_steps` training passes: smoke runs and tests never pay it, long runs amortize it.
Only the batch size seen at compile time runs compiled (an epoch's shorter last batch runs eager
rather than compiling again), inference always runs eager, and a failed compile (no C++ compiler,
say) falls back to eager with a warning instead of stopping the training.
"""

import logging
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

logger = logging.getLogger(__name__)


def compiles_training(config: Any) -> bool:
    """Whether the policy's training passes go through torch.compile: asked for (`compile_model`),
    and where it was measured to pay. On a CPU that is bfloat16 only: compiled in float32 the
    step measured 2.7x slower than eager (inductor's float32 convolution path), so float32 on a
    CPU stays eager. CUDA compiles in both; Apple's mps does not."""
    if not config.compile_model:
        return False
    kind = torch.device(config.device or "cpu").type
    return kind == "cuda" or (kind == "cpu" and config.dtype == "bfloat16")


class TrainingCompiler:
    """Calls `module` eagerly for the first `after_steps` calls, compiled after that."""

    def __init__(self, module: nn.Module, after_steps: int):
        self.module = module
        self.after_steps = after_steps
        self.calls = 0
        self.batch_size: int | None = None
        self.compiled: Callable[..., Any] | None = None
        self.failed = False
        self._compile_started: float | None = None

    def __call__(self, images: torch.Tensor, *args: Any) -> Any:
        self.calls += 1
        if self.failed or self.calls <= self.after_steps:
            return self.module(images, *args)
        if self.compiled is None:
            return self._compile_and_call(images, *args)
        if self._compile_started is not None:
            # The previous call compiled the forward pass; its backward compiled on first use.
            logger.info(
                "torch.compile warm-up: %.1f s (forward and backward compiled, one step run)",
                time.perf_counter() - self._compile_started,
            )
            self._compile_started = None
        if images.shape[0] != self.batch_size:
            return self.module(images, *args)
        return self.compiled(images, *args)

    def _compile_and_call(self, images: torch.Tensor, *args: Any) -> Any:
        self.batch_size = int(images.shape[0])
        logger.info(
            "Compiling the network's training step with torch.compile (batch %d) after %d eager "
            "steps; this step takes longer",
            self.batch_size,
            self.after_steps,
        )
        self._compile_started = time.perf_counter()
        # The bound method, not the module: an OptimizedModule attribute would enter the state dict.
        compiled = torch.compile(self.module.forward, dynamic=False)
        try:
            out = compiled(images, *args)
        except Exception as error:  # inductor needs a working C++ compiler; anything else alike
            first_line = (str(error).strip().splitlines() or [""])[0]
            logger.warning(
                "torch.compile failed (%s: %s); training goes on eagerly", type(error).__name__, first_line
            )
            self.failed = True
            self._compile_started = None
            return self.module(images, *args)
        self.compiled = compiled
        return out
