"""One line per `lerobot-cil benchmark` result (e.g. a checkpoint's validation): success per task,
episodes in which the car never moved, commanded turns taken at intersections (a left the car
missed is commanded again after the replan, so it can count more than once) and km per infraction.

    .venv/bin/python scripts/summarize_validation.py OUT/val/*/[0-9]*.json
"""

import json
import sys
from pathlib import Path

from lerobot_cil.experiments.reproduce_report import NEVER_MOVED_M


def summary(path: Path) -> str:
    episodes = json.loads(path.read_text())["episodes"]
    tasks: dict[str, list[int]] = {}
    turns = {name: [0, 0] for name in ("left", "straight", "right")}
    for e in episodes:
        tasks.setdefault(e["task"], [0, 0])
        tasks[e["task"]][0] += e["success"]
        tasks[e["task"]][1] += 1
        for crossing in e["intersections"]:
            if crossing["command"] in turns:
                turns[crossing["command"]][0] += crossing["taken"] == crossing["command"]
                turns[crossing["command"]][1] += 1
    km = sum(e["distance_m"] for e in episodes) / 1000
    infractions = sum(sum(e["infractions"].values()) for e in episodes)
    return " ".join(
        [
            f"{path.parent.name}/{path.stem}:",
            f"success {sum(e['success'] for e in episodes)}/{len(episodes)}",
            *(f"{task} {k}/{n}" for task, (k, n) in tasks.items()),
            f"never_moved {sum(e['distance_m'] < NEVER_MOVED_M for e in episodes)}",
            *(f"{name} {k}/{n}" for name, (k, n) in turns.items()),
            f"km_per_infraction {km / infractions:.3f}" if infractions else f"km_per_infraction >{km:.3f}",
        ]
    )


if __name__ == "__main__":
    for name in sys.argv[1:]:
        print(summary(Path(name)))
