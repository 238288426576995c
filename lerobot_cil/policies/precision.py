"""Which precision and optimizer kernels are fast on the machine the policy trains on.

bfloat16 autocast is what makes a CPU training step fast where the CPU multiplies bfloat16 in
hardware (AMX tiles, or at least AVX512-BF16): there it roughly halves the step. Without them the
same autocast runs emulated and is slower than float32, so `dtype="auto"` picks per machine.
"""

import platform
from functools import cache
from pathlib import Path

import torch


@cache
def cpu_model_and_flags() -> tuple[str, frozenset[str]]:
    """The CPU model name and feature flags from /proc/cpuinfo (empty flags where there is none)."""
    model, flags = "", frozenset[str]()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and not model:
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = frozenset(value.split())
    return model or platform.processor() or "unknown", flags


def cpu_has_fast_bfloat16() -> bool:
    flags = cpu_model_and_flags()[1]
    return "amx_bf16" in flags or "avx512_bf16" in flags


def fast_bfloat16(device: str | torch.device) -> bool:
    """True where bfloat16 autocast beats float32 for the CIL networks on `device`."""
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if kind == "cpu":
        return cpu_has_fast_bfloat16()
    return False
