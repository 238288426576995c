"""The CPU facts the precision choice and the peak-FLOP figure are derived from."""

import pytest

from lerobot_cil.policies import precision

ZEN1 = {
    "vendor_id": "AuthenticAMD",
    "cpu family": "23",
    "model": "1",
    "flags": "fma avx2",
    "cpu MHz": "2000.0",
}
XEON = {"vendor_id": "GenuineIntel", "cpu family": "6", "model": "143", "flags": "avx2 avx512f amx_bf16 avx512_bf16", "cpu MHz": "2100.0"}  # fmt: skip


@pytest.fixture
def cpu(monkeypatch):
    def use(fields):
        monkeypatch.setattr(precision, "cpuinfo", lambda: fields)
        monkeypatch.setattr("lerobot_cil.runtime.machine.available_cores", lambda: 2)

    return use


@pytest.mark.parametrize(
    ("model", "per_cycle"),
    [("1", 16), ("17", 16), ("24", 16), ("32", 16), ("49", 32), ("113", 32)],  # decimal, as cpuinfo has them
)
def test_zen1_and_zen_plus_avx2_peak_is_half_of_later_cores(cpu, model, per_cycle):
    # Zen 1 and Zen+ are family 17h models 01h-20h (1, 17, 24, 32); Zen 2 starts at 31h (49).
    cpu({**ZEN1, "model": model})
    peak, how = precision.peak_flops("cpu", "float32")
    assert peak == pytest.approx(2 * 2.0e9 * per_cycle) and f"{per_cycle} FLOP/cycle (avx2)" in how


ZEN4 = {"vendor_id": "AuthenticAMD", "cpu family": "25", "model": "17", "flags": "avx2 avx512f avx512_bf16", "cpu MHz": "2600.0"}  # fmt: skip


def test_zen4_runs_avx512_at_half_the_rate_of_two_512_bit_ports(cpu):
    # One zmm VDPBF16PS (32 MACs) or VFMADD (16) per cycle and core on Zen 4; AVX2 is not halved.
    cpu(ZEN4)
    peak, how = precision.peak_flops("cpu", "bfloat16")
    assert peak == pytest.approx(2 * 2.6e9 * 64) and "64 FLOP/cycle (avx512_bf16)" in how
    peak, how = precision.peak_flops("cpu", "float32")
    assert peak == pytest.approx(2 * 2.6e9 * 32) and "32 FLOP/cycle (avx512f)" in how
    assert precision.flops_per_cycle("avx2") == 32
    cpu({**ZEN4, "vendor_id": "GenuineIntel", "cpu family": "6"})  # two 512-bit ports: the full rate
    assert precision.flops_per_cycle("avx512_bf16") == 128 and precision.flops_per_cycle("avx512f") == 64


def test_the_best_unit_for_each_dtype(cpu):
    cpu(XEON)
    assert "(amx_bf16)" in precision.peak_flops("cpu", "bfloat16")[1]
    assert "(avx512f)" in precision.peak_flops("cpu", "float32")[1]
    assert precision.cpu_has_fast_bfloat16()
    cpu(ZEN1)
    assert not precision.cpu_has_fast_bfloat16()  # bfloat16 would be emulated: auto trains in float32


def test_no_cpuinfo_gives_no_peak(cpu):
    cpu({})
    assert precision.peak_flops("cpu", "float32") == (None, "no peak derived: unknown vector unit or clock")
    assert precision.cpu_model_and_flags()[1] == frozenset()
