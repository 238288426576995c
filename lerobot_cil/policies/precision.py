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
def cpuinfo() -> dict[str, str]:
    """The first CPU's fields in /proc/cpuinfo ("model name", "flags", ...); empty where there is none."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_model_and_flags() -> tuple[str, frozenset[str]]:
    """The CPU model name and feature flags from /proc/cpuinfo (empty flags where there is none)."""
    fields = cpuinfo()
    return fields.get("model name") or platform.processor() or "unknown", frozenset(
        fields.get("flags", "").split()
    )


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


# Multiply-accumulates per cycle and core, times 2 for FLOPs: AMX's TMUL does a 16x32 by 32x16
# bfloat16 tile product (8192 MACs) every 16 cycles; AVX512-BF16's VDPBF16PS 32 MACs per FMA
# port (2 ports); AVX512 float32 FMA 16 per port (2 ports); AVX2 8 per port (2 ports).
_FLOPS_PER_CYCLE = {"amx_bf16": 1024, "avx512_bf16": 128, "avx512f": 64, "avx2": 32}


def flops_per_cycle(unit: str) -> int:
    """FLOPs per cycle and core of `unit` on this CPU. AMD's Zen and Zen+ (family 17h, models below
    30h) run each 256-bit FMA as two 128-bit halves: half the AVX2 rate of later cores. Zen 4
    (family 19h, the first AMD cores with AVX-512) runs each 512-bit instruction on its two 256-bit
    pipes at once: one VDPBF16PS or VFMADD on a zmm register per cycle, half the AVX-512 rate of
    Intel's two 512-bit ports (measured on an EPYC Zen 4: 3.5 G of either per second and core)."""
    fields = cpuinfo()
    amd = fields.get("vendor_id") == "AuthenticAMD"
    family, model = fields.get("cpu family"), fields.get("model", "")
    zen1 = amd and family == "23" and model.isdigit() and int(model) < 0x30
    zen4 = amd and family == "25"  # family 19h with AVX-512 is Zen 4 (Zen 3 has none)
    halved = (unit == "avx2" and zen1) or (unit in ("avx512_bf16", "avx512f") and zen4)
    return _FLOPS_PER_CYCLE[unit] // 2 if halved else _FLOPS_PER_CYCLE[unit]


def _cpu_ghz() -> float | None:
    try:
        return float(cpuinfo()["cpu MHz"]) / 1000
    except (KeyError, ValueError):
        return None


def peak_flops(device: str | torch.device, dtype: str) -> tuple[float | None, str]:
    """The CPU's theoretical peak FLOP/s for `dtype` and how it was derived (None off a CPU, or
    where the clock is unknown): cores x clock x FLOPs per cycle and core of its best unit."""
    if torch.device(device).type != "cpu":
        return None, "no peak derived for this device"
    from lerobot_cil.runtime.machine import available_cores

    flags = cpu_model_and_flags()[1]
    units = ("amx_bf16", "avx512_bf16", "avx512f", "avx2") if dtype == "bfloat16" else ("avx512f", "avx2")
    unit = next((u for u in units if u in flags), None)
    ghz = _cpu_ghz()
    if unit is None or ghz is None:
        return None, "no peak derived: unknown vector unit or clock"
    cores = available_cores()
    per_cycle = flops_per_cycle(unit)
    peak = cores * ghz * 1e9 * per_cycle
    return peak, f"{cores} cores x {ghz:.2f} GHz (cpu MHz) x {per_cycle} FLOP/cycle ({unit})"
