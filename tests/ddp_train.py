"""Run under torchrun: stock `lerobot-train` (its own `main`, the arguments as given), then save
this rank's parameters to `$CIL_RANK_WEIGHTS_DIR/rank<RANK>.pt`, so a test can compare ranks.

Only the main process writes a checkpoint, so the other rank's weights are caught here: the
policy that lerobot-train's `make_policy` returns is kept (DDP trains that very module).
"""

import os
import sys
from pathlib import Path

import torch
from lerobot.scripts import lerobot_train

made = []
make_policy = lerobot_train.make_policy


def keep_policy(*args, **kwargs):
    policy = make_policy(*args, **kwargs)
    made.append(policy)
    return policy


if __name__ == "__main__":
    lerobot_train.make_policy = keep_policy
    sys.argv = ["lerobot-train", *sys.argv[1:]]
    lerobot_train.main()
    parameters = {name: p.detach().cpu() for name, p in made[0].named_parameters()}
    out = Path(os.environ["CIL_RANK_WEIGHTS_DIR"]) / f"rank{os.environ['RANK']}.pt"
    torch.save(parameters, out)
