"""The simulator's steps/s in this tree against older commits', side by side.

    git worktree add /tmp/base 4fe8e56
    .venv/bin/python scripts/compare_sim_step.py --old=/tmp/base --rounds=4

Each round runs every tree in turn (the old ones first, then this one), each in a fresh process
of this venv's Python with that tree first on PYTHONPATH, through the tree's own
`lerobot_cil.sim.throughput` helpers on town1: 20 steps to warm up (they load this tree's
compiled loops), then 600 steps of the expert among 15 cars and 25 walkers without cameras, 400
renders of 3 cameras alone (empty streets), and 500 whole steps with 3 cameras. It prints every
round, then each tree's medians, and the ratios of this tree's medians to each old tree's. The
machine should be otherwise idle; alternating the trees lets them share its noise.
"""

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
FIGURES = ("without cameras", "render 3 cam", "step 3 cam")

# Run in each tree's process. Older trees' `_drive` takes (town, steps, seed, renderer) and drives
# 15 cars and 25 walkers itself; newer ones take the counts and return (rate, rendering share).
MEASURE = """
import inspect, json
from lerobot_cil.contract import CAMERA_NAMES
from lerobot_cil.sim import throughput
from lerobot_cil.sim.render import TownRenderer
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.weather import weather

town = make_town("town1")
if "vehicles" in inspect.signature(throughput._drive).parameters:
    drive = lambda n, r=None: throughput._drive(town, n, 0, 15, 25, r)[0]
else:
    drive = lambda n, r=None: throughput._drive(town, n, 0, r)
drive(20)
out = {"without cameras": drive(600)}
renderer = TownRenderer(town, CAMERA_NAMES)
renderer.set_weather(weather("clear_noon"))
throughput._render_only(renderer, town, 20)
out["render 3 cam"] = throughput._render_only(renderer, town, 400)
out["step 3 cam"] = drive(500, renderer)
print(json.dumps(out))
"""


def measure(tree: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run(
        [sys.executable, "-c", MEASURE], cwd=tree, env=env, capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise SystemExit(f"{tree}: the measurement failed:\n{done.stderr[-3000:]}")
    import json

    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--old", action="append", required=True, help="a worktree of an older commit (repeatable)"
    )
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args()
    trees = [Path(p).resolve() for p in args.old] + [HERE]
    for tree in trees[:-1]:
        if not (tree / "lerobot_cil" / "sim" / "throughput.py").is_file():
            parser.error(f"--old={tree} is not a worktree of this project (no lerobot_cil/sim/throughput.py)")
    runs: dict[Path, list[dict[str, float]]] = {tree: [] for tree in trees}
    for k in range(args.rounds):
        for tree in trees:
            figures = measure(tree)
            runs[tree].append(figures)
            shown = "  ".join(f"{name} {figures[name]:6.0f}" for name in FIGURES)
            print(f"round {k + 1}  {tree.name:<16} {shown}  steps/s", flush=True)
    medians = {
        tree: {name: statistics.median(r[name] for r in runs[tree]) for name in FIGURES} for tree in trees
    }
    print("\nmedians (steps/s):")
    for tree in trees:
        print(f"  {tree.name:<16} " + "  ".join(f"{name} {medians[tree][name]:6.0f}" for name in FIGURES))
    for tree in trees[:-1]:
        ratios = "  ".join(f"{name} {medians[HERE][name] / medians[tree][name]:.2f}x" for name in FIGURES)
        print(f"this tree / {tree.name}: {ratios}")
    within = [r["without cameras"] / r["render 3 cam"] for r in runs[HERE]]
    print(
        f"this tree, without cameras / render 3 cam within each round: {min(within):.1f}-{max(within):.1f}x"
    )


if __name__ == "__main__":
    main()
