"""The simulator's steps/s in this tree against older commits', side by side.

    git worktree add /tmp/base 4fe8e56
    .venv/bin/python scripts/compare_sim_step.py --old=/tmp/base --rounds=4
    .venv/bin/python scripts/compare_sim_step.py --old=/tmp/base --rounds=12 --in_one_process

Every tree is measured through its own `lerobot_cil.sim.throughput` helpers on town1: the expert
among 15 cars and 25 walkers without cameras, renders of 3 cameras alone (empty streets), and
whole steps with 3 cameras, after a warm-up that loads the tree's compiled loops.

By default each round runs every tree in turn, always in the same order (the old ones first,
then this one), each in a fresh process of this venv's Python with that tree first on PYTHONPATH: 600 steps without
cameras, 400 renders, 500 whole steps.

`--in_one_process` loads every tree into this one process instead, each as a renamed copy of its
package (`lerobot_cil_<n>`, in a temporary folder), and alternates them in short blocks (300
steps without cameras, 150 renders, 150 whole steps, after one such block not counted, which
compiles the copies' loops), the order reversed every other round. The
trees then share the machine's noise second by second, which on a shared VM swings 2x between
fresh processes; but they also share one process's memory and Panda3D engine (each renderer is
drawn only when its tree renders).

Each timed block starts with a full garbage collection (`gc.collect()`), in both modes. A fresh
process imports LeRobot and torch through the package and holds some 334,000 objects that
Python's collector tracks, so one full collection takes about 0.15 s here (the one-process copies
import neither). The first comes soon after the imports, at a moment that depends on how a tree
allocates; landing in a 600-step block of a tree that runs 4,700 steps/s, it halved that block's
figure. A long run (collection, a benchmark) pays one near its start; over the next 100,000 steps
without cameras there were 11 young-generation collections and no full one (21 ms in all).

It prints every round, each tree's medians, the ratios of this tree's medians to each old
tree's, and the ratio of this tree's rate without cameras to its render rate. The machine should
be otherwise idle.
"""

import argparse
import gc
import importlib
import inspect
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
FIGURES = ("without cameras", "render 3 cam", "step 3 cam")

# Run in each tree's process. Older trees' `_drive` takes (town, steps, seed, renderer) and drives
# 15 cars and 25 walkers itself; newer ones take the counts and return (rate, rendering share).
MEASURE = """
import gc, inspect, json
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
gc.collect()  # see the module's docstring
out = {"without cameras": drive(600)}
renderer = TownRenderer(town, CAMERA_NAMES)
renderer.set_weather(weather("clear_noon"))
throughput._render_only(renderer, town, 20)
gc.collect()
out["render 3 cam"] = throughput._render_only(renderer, town, 400)
gc.collect()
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
    return json.loads(done.stdout.strip().splitlines()[-1])


def in_separate_processes(trees: list[Path], rounds: int) -> dict[Path, list[dict[str, float]]]:
    runs: dict[Path, list[dict[str, float]]] = {tree: [] for tree in trees}
    for k in range(rounds):
        for tree in trees:
            runs[tree].append(measure(tree))
            report(k, tree, runs[tree][-1])
    return runs


def renamed_copy(tree: Path, name: str, folder: Path) -> None:
    """`tree`'s lerobot_cil package as package `name` under `folder`, its own imports renamed; an
    empty `__init__` (the real one registers LeRobot types, which two copies cannot both do)."""
    target = folder / name
    shutil.copytree(tree / "lerobot_cil", target, ignore=shutil.ignore_patterns("__pycache__"))
    for source in target.rglob("*.py"):
        source.write_text(re.sub(r"\blerobot_cil\b", name, source.read_text()))
    (target / "__init__.py").write_text("")


class _Loaded:
    """One tree's simulator, loaded under its renamed package, with its town and two renderers:
    one for whole steps, which places cars and walkers, and one that only ever draws the empty
    streets (the render-alone figure, as in a fresh process)."""

    def __init__(self, package: str):
        def load(module: str):
            return importlib.import_module(f"{package}.{module}")

        self.throughput = load("sim.throughput")
        self.town = load("sim.town").make_town("town1")
        cameras, clear_noon = load("contract").CAMERA_NAMES, load("sim.weather").weather("clear_noon")
        self.renderer, self.empty_streets = (
            load("sim.render").TownRenderer(self.town, cameras) for _ in "12"
        )
        for renderer in (self.renderer, self.empty_streets):
            renderer.set_weather(clear_noon)
        self._counts = "vehicles" in inspect.signature(self.throughput._drive).parameters
        # The copies' compiled loops are not cached yet: one whole block, not counted, compiles
        # them all (some run only when a walker starts to cross or a junction is near).
        self.block()

    def drive(self, steps: int, renderer=None) -> float:
        if self._counts:
            return self.throughput._drive(self.town, steps, 0, 15, 25, renderer)[0]
        return self.throughput._drive(self.town, steps, 0, renderer)

    def block(self) -> dict[str, float]:
        gc.collect()  # see the module's docstring
        out = {"without cameras": self.drive(300)}
        gc.collect()
        out["render 3 cam"] = self.throughput._render_only(self.empty_streets, self.town, 150)
        gc.collect()
        out["step 3 cam"] = self.drive(150, self.renderer)
        return out


def in_one_process(trees: list[Path], rounds: int) -> dict[Path, list[dict[str, float]]]:
    folder = Path(tempfile.mkdtemp(prefix="compare_sim_step_"))
    try:
        for n, tree in enumerate(trees):
            renamed_copy(tree, f"lerobot_cil_{n}", folder)
        sys.path.insert(0, str(folder))
        loaded = {tree: _Loaded(f"lerobot_cil_{n}") for n, tree in enumerate(trees)}
        runs: dict[Path, list[dict[str, float]]] = {tree: [] for tree in trees}
        for k in range(rounds):
            for tree in trees if k % 2 == 0 else trees[::-1]:
                runs[tree].append(loaded[tree].block())
                report(k, tree, runs[tree][-1])
        return runs
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def report(k: int, tree: Path, figures: dict[str, float]) -> None:
    shown = "  ".join(f"{name} {figures[name]:6.0f}" for name in FIGURES)
    print(f"round {k + 1}  {tree.name:<16} {shown}  steps/s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--old", action="append", required=True, help="a worktree of an older commit (repeatable)"
    )
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument(
        "--in_one_process", action="store_true", help="alternate the trees in short blocks in this process"
    )
    args = parser.parse_args()
    trees = [Path(p).resolve() for p in args.old] + [HERE]
    for tree in trees[:-1]:
        if not (tree / "lerobot_cil" / "sim" / "throughput.py").is_file():
            parser.error(f"--old={tree} is not a worktree of this project (no lerobot_cil/sim/throughput.py)")
    if len({tree.name for tree in trees}) < len(trees):
        parser.error("the trees' folders need different names: the report names each tree by its folder")
    runs = (in_one_process if args.in_one_process else in_separate_processes)(trees, args.rounds)
    medians = {
        tree: {name: statistics.median(r[name] for r in runs[tree]) for name in FIGURES} for tree in trees
    }
    print("\nmedians (steps/s):")
    for tree in trees:
        print(f"  {tree.name:<16} " + "  ".join(f"{name} {medians[tree][name]:6.0f}" for name in FIGURES))
    for tree in trees[:-1]:
        ratios = "  ".join(f"{name} {medians[HERE][name] / medians[tree][name]:.2f}x" for name in FIGURES)
        print(f"this tree / {tree.name}: {ratios}")
        steps = sorted(a["step 3 cam"] / b["step 3 cam"] for a, b in zip(runs[HERE], runs[tree], strict=True))
        print(
            f"  step 3 cam, round by round: {steps[0]:.2f}-{steps[-1]:.2f}x, median {statistics.median(steps):.2f}x"
        )
    within = sorted(r["without cameras"] / r["render 3 cam"] for r in runs[HERE])
    print(
        f"this tree, without cameras / render 3 cam within each round: {within[0]:.1f}-{within[-1]:.1f}x,"
        f" median {statistics.median(within):.1f}x"
    )


if __name__ == "__main__":
    main()
