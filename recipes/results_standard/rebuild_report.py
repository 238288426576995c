"""Rebuilds the standard run's report from its benchmark JSONs with this commit's report code,
without the stale-row check: two rows' checkpoints and training logs were overwritten by an
accidental re-run after their benchmarks (see RESULTS.md); their benchmark JSONs, and their
final losses from the run's own first results.json, are the originals."""

import json
from pathlib import Path

from lerobot_cil.experiments import reproduce
from lerobot_cil.experiments import reproduce_report as rr

out = Path("outputs/reproduce_standard")
original = json.loads(Path(__file__).with_name("first_report_results.json").read_text())
timings = json.loads((out / "timings.json").read_text())
profile = reproduce.PROFILES["standard"]
rows = reproduce.ROWS
overwritten = ("non_conditional", "goal_conditional")
results = rr.collect_results(out, profile, rows, timings)
for row in overwritten:
    results["agents"][row]["final_loss"] = original["agents"][row]["final_loss"]
    results["agents"][row]["training_log_overwritten"] = True
results["map_agent"] = rr.compose_map(out, rows, out / "map.png")
(out / "results.json").write_text(json.dumps(results, indent=2))
(out / "table.md").write_text(rr.table_markdown(results))
rr.plot_success(results, out / "success.png")
rr.plot_training(out, tuple(r for r in rows if r not in overwritten), out / "training.png")
print((out / "table.md").read_text())
