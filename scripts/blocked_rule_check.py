"""What ending blocked episodes would change, read from benchmark results driven without the rule
(`lerobot-cil benchmark` without `--end_when_blocked_s`: every episode record still lists its
`stalls`, the spells the car stood still after a collision). For each candidate time: the
successes the rule would have failed (it must be 0), the failures it ends early, and the share of
the simulated time it saves.

    .venv/bin/python scripts/blocked_rule_check.py RESULTS.json [...] --blocked_s=5,10,15,20,30
"""

import argparse
import json
from pathlib import Path

from lerobot_cil.sim.blocked import outcome_changes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", type=Path)
    parser.add_argument("--blocked_s", default="5,10,15,20,30")
    args = parser.parse_args()
    episodes = []
    for path in args.results:
        data = json.loads(path.read_text())
        if data["settings"].get("end_when_blocked_s"):
            raise SystemExit(f"{path} was driven with the rule on: its stalls were cut short")
        episodes += data["episodes"]
    total = sum(e["time_s"] for e in episodes)
    failed = sum(not e["success"] for e in episodes)
    print(f"{len(episodes)} episodes ({failed} failed), {total / 60:.1f} simulated minutes")
    for seconds in (float(s) for s in args.blocked_s.split(",")):
        r = outcome_changes(episodes, seconds)
        print(
            f"blocked after {seconds:>4.0f} s: outcomes changed {r['outcomes_changed']}, "
            f"failures ended early {r['failures_ended']} of {failed}, "
            f"simulated time saved {100 * r['seconds_saved'] / total:.0f} %"
        )


if __name__ == "__main__":
    main()
