"""The stock `lerobot-train` console script, run in a subprocess the way the project's jobs run it."""

import os
import shutil
import subprocess
import sys
from pathlib import Path


def lerobot_train_script() -> str:
    """The `lerobot-train` beside this Python (the same venv), else the one on PATH."""
    beside = Path(sys.executable).with_name("lerobot-train")
    return str(beside) if beside.exists() else (shutil.which("lerobot-train") or "lerobot-train")


def short_run_command(
    policy_args: list[str],
    repo_id: str,
    root: Path,
    output: Path,
    steps: int,
    batch_size: int,
    num_workers: int,
    log_points: int,
) -> list[str]:
    """A run that saves once, at its last step, and logs `log_points` times."""
    return [
        lerobot_train_script(),
        *policy_args,
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--output_dir={output}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // log_points)}",
        f"--num_workers={num_workers}",
        "--wandb.enable=false",
    ]


def run_lerobot_train(command: list[str], tag: str) -> None:
    """Prints the command under `[tag]` and runs it; a failure raises CalledProcessError."""
    print(f"[{tag}] $ " + " ".join(command), flush=True)
    subprocess.run(command, check=True, env={**os.environ, "WANDB_MODE": "disabled"})
