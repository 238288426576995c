"""The fast training path: compiled network, fused Adam, bfloat16 where the hardware has it.

Numerics first: a compiled bfloat16 step computes the loss and gradients of the eager float32
step within bfloat16's tolerance. Then the rules: compiling waits, falls back, keeps inference
and odd batch sizes eager, and `dtype="auto"` follows the CPU.
"""

import copy
import logging

import pytest
import torch
from conftest import load
from helpers import batch_of, build

from lerobot_cil.policies import BranchedCILConfig
from lerobot_cil.policies import configuration_cil as configuration
from lerobot_cil.policies.training_compiler import TrainingCompiler, compiles_training

# No randomness inside the step, so that two runs of it see the same computation.
DETERMINISTIC = dict(
    conv_dropout=0.0,
    fc_dropout=0.0,
    branch_dropout=0.0,
    use_augmentation=False,
    side_camera_probability=0.0,
)


@pytest.fixture(scope="module")
def dataset(three_camera_dataset):
    return load(three_camera_dataset, "local/three_cameras")


def loss_and_grads(policy, batch) -> tuple[float, dict[str, torch.Tensor]]:
    policy.train()
    policy.zero_grad()
    loss, _ = policy.forward(batch)
    loss.backward()
    return loss.item(), {n: p.grad.detach().clone() for n, p in policy.named_parameters()}


def test_compiled_bfloat16_step_matches_eager_float32(dataset):
    # The shallow image module at the paper's input: the same layer kinds, a quicker compile.
    def make(**overrides):
        return build(BranchedCILConfig, dataset, image_module="shallow", **DETERMINISTIC, **overrides)

    reference, pre, _ = make(dtype="float32", compile_model=False)
    eager_bf16, _, _ = make(dtype="bfloat16", compile_model=False)
    fast, _, _ = make(dtype="bfloat16", compile_after_steps=0)
    for policy in (eager_bf16, fast):
        policy.load_state_dict(copy.deepcopy(reference.state_dict()))
    batch = pre(batch_of(dataset, 16))
    ref_loss, ref_grads = loss_and_grads(reference, batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # what lerobot-train's Accelerator wraps it in
        bf16_loss, bf16_grads = loss_and_grads(eager_bf16, batch)
        fast_loss, fast_grads = loss_and_grads(fast, batch)
    assert fast.training_network is not None and fast.training_network.compiled is not None
    assert not fast.training_network.failed

    def error(grads: dict[str, torch.Tensor], name: str | None = None) -> float:
        names = [name] if name else list(ref_grads)
        diff = torch.cat([(grads[n] - ref_grads[n]).flatten() for n in names])
        return float(diff.norm() / torch.cat([ref_grads[n].flatten() for n in names]).norm())

    # The stated tolerance. Loss: within 1 % of float32. Gradients: bfloat16 keeps 8 bits of
    # mantissa, and batch norm's backward subtracts nearly equal sums, so even eager bfloat16
    # autocast (the path before compiling) is 15-40 % off float32 in a conv layer's gradient norm.
    # The compiled step must be no further off than that over all parameters (margin 25 % + 0.02),
    # and per parameter within twice that error + 0.08 (it rounds at other places than eager; a
    # branch head's bias, fed by the one or two samples of its command in the batch, once came
    # out 0.063 off against eager's 0.006 in a CI run, so + 0.05 was too tight there).
    assert fast_loss == pytest.approx(ref_loss, rel=0.01)
    assert bf16_loss == pytest.approx(ref_loss, rel=0.01)
    assert error(fast_grads) <= 1.25 * error(bf16_grads) + 0.02
    for name in (n for n, g in ref_grads.items() if g.norm() > 0):  # a head no sample used: 0
        assert error(fast_grads, name) <= 2 * error(bf16_grads, name) + 0.08, name


class Recorder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.calls: list[int] = []

    def forward(self, x):
        self.calls.append(x.shape[0])
        return x * 2


def test_compiler_waits_then_compiles_the_batch_size_it_saw(monkeypatch):
    compiled_calls: list[int] = []

    def fake_compile(fn, dynamic=None):
        def compiled(x):
            compiled_calls.append(x.shape[0])
            return fn(x)

        return compiled

    monkeypatch.setattr(torch, "compile", fake_compile)
    module = Recorder()
    compiler = TrainingCompiler(module, after_steps=2)
    for size in (8, 8, 8, 8, 3, 8):
        assert torch.equal(compiler(torch.ones(size)), torch.full((size,), 2.0))
    assert compiled_calls == [8, 8, 8]  # calls 3, 4 and 6; the batch of 3 ran eager
    assert compiler.batch_size == 8 and module.calls == [8, 8, 8, 8, 3, 8]


def test_a_failed_compile_falls_back_to_eager(monkeypatch, caplog):
    def broken_compile(fn, dynamic=None):
        def compiled(*args):
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

        return compiled

    monkeypatch.setattr(torch, "compile", broken_compile)
    compiler = TrainingCompiler(Recorder(), after_steps=0)
    with caplog.at_level(logging.WARNING):
        out = compiler(torch.ones(4))
    assert torch.equal(out, torch.full((4,), 2.0)) and compiler.failed
    assert "torch.compile failed" in caplog.text and "No working C++ compiler" in caplog.text
    assert torch.equal(compiler(torch.ones(4)), torch.full((4,), 2.0))


def test_inference_never_goes_through_the_compiler(dataset, monkeypatch):
    policy, pre, _ = build(BranchedCILConfig, dataset, dtype="bfloat16", compile_after_steps=0)
    monkeypatch.setattr(policy.training_network, "__call__", None)  # would raise if called
    with torch.no_grad():
        policy.select_action(pre(batch_of(dataset, 2)))
    assert policy.training_network.calls == 0


def test_dtype_auto_follows_the_cpu(monkeypatch):
    monkeypatch.setattr(configuration, "fast_bfloat16", lambda device: True)
    config = BranchedCILConfig(device="cpu")
    assert config.dtype == "bfloat16" and config.resolved_inference_dtype() == "float32"
    monkeypatch.setattr(configuration, "fast_bfloat16", lambda device: False)
    assert BranchedCILConfig(device="cpu").dtype == "float32"
    assert BranchedCILConfig(device="cpu", dtype="bfloat16").dtype == "bfloat16"  # asked for: kept
    assert (
        BranchedCILConfig(device="cpu", inference_dtype="bfloat16").resolved_inference_dtype() == "bfloat16"
    )
    with pytest.raises(ValueError, match="dtype must be auto, float32 or bfloat16"):
        BranchedCILConfig(device="cpu", dtype="float16")
    with pytest.raises(ValueError, match="compile_after_steps"):
        BranchedCILConfig(device="cpu", compile_after_steps=-1)


def test_compiles_only_where_it_was_measured_to_pay():
    def compiles(**overrides) -> bool:
        return compiles_training(BranchedCILConfig(device="cpu", **overrides))

    assert compiles(dtype="bfloat16")
    assert not compiles(dtype="float32")  # inductor's float32 CPU step measured 2.7x slower
    assert not compiles(dtype="bfloat16", compile_model=False)


def test_fused_adam_takes_the_default_adams_steps():
    torch.manual_seed(0)
    model = torch.nn.Linear(8, 4)
    reference = copy.deepcopy(model)
    preset = BranchedCILConfig(device="cpu").get_optimizer_preset()
    fused = preset.build(model.parameters())
    assert fused.defaults["fused"] is True
    plain = torch.optim.Adam(reference.parameters(), lr=preset.lr, betas=preset.betas)
    for _ in range(5):
        x = torch.randn(16, 8)
        for m, opt in ((model, fused), (reference, plain)):
            opt.zero_grad()
            m(x).pow(2).sum().backward()
            opt.step()
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
