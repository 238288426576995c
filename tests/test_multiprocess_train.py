"""`torchrun --nproc_per_node=2` runs stock `lerobot-train` with 2 CPU ranks (gloo), and both ranks
end with the same weights (parameters; batch-norm running stats are rank 0's at every forward
under DDP, so each rank's last batch leaves its own). About 12 s per policy on 2 cores."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

TORCHRUN = str(Path(sys.executable).with_name("torchrun"))
RANK_SCRIPT = Path(__file__).with_name("ddp_train.py")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Both policies share the training path; the default run keeps the paper's branched one.
@pytest.mark.parametrize(
    "policy_type", ["cil_branched", pytest.param("cil_command_input", marks=pytest.mark.slow)]
)
def test_two_ranks_train_to_identical_weights(three_camera_dataset, tmp_path, policy_type):
    env = {
        **os.environ,
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",  # 2 ranks on 2 cores
        "CIL_RANK_WEIGHTS_DIR": str(tmp_path),
    }
    result = subprocess.run(
        [
            TORCHRUN,
            "--nproc_per_node=2",
            "--master_addr=127.0.0.1",
            f"--master_port={free_port()}",
            str(RANK_SCRIPT),
            f"--policy.type={policy_type}",
            "--policy.device=cpu",
            "--dataset.repo_id=local/three_cameras",
            f"--dataset.root={three_camera_dataset}",
            f"--output_dir={tmp_path / 'train'}",
            "--num_workers=0",
            "--wandb.enable=false",
            "--steps=3",
            "--batch_size=2",
            "--save_freq=3",
            "--log_freq=1",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=400,
    )
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-6000:]
    assert "x 2" in log, log[-3000:]  # lerobot-train logs "Effective batch size: 2 x 2"
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    assert ranks[0].keys() == ranks[1].keys() and ranks[0]
    for name, value in ranks[0].items():
        assert torch.equal(value, ranks[1][name]), f"{name} differs between the ranks"
    # The checkpoint that rank 0 saved holds those weights too.
    from safetensors.torch import load_file

    saved = load_file(tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    for name, value in ranks[0].items():
        assert torch.equal(saved[name], value), name
