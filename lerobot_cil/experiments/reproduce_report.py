"""The report of `lerobot-cil reproduce`: Table-1-style markdown, the JSON behind it, and plots.

Everything is read back from the stage outputs in the run folder, so the report can be rebuilt
at any time without running anything again.
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cil.experiments.recipes import dataset_of, recipe, row_of, seed_index, training_seed
from lerobot_cil.training.train_log import training_curve

# The paper's Table 1 (Codevilla et al., ICRA 2018): success rate % in Town 1 / Town 2, then
# km per infraction in Town 1 / Town 2. CARLA, 50 start-goal pairs at least 1 km apart per town.
PAPER: dict[str, tuple[float, float, float, float]] = {
    "non_conditional": (20, 26, 5.76, 0.89),
    "goal_conditional": (24, 30, 1.87, 1.22),
    "branched": (88, 64, 2.34, 1.18),
    "command_input": (78, 52, 3.97, 1.30),
    "no_noise": (56, 22, 1.31, 0.54),
    "no_augmentation": (80, 0, 4.03, 0.36),
    "shallow": (46, 14, 0.96, 0.42),
}
LABELS = {
    "non_conditional": "Non-conditional",
    "goal_conditional": "Goal-conditional",
    "branched": "Ours branched",
    "command_input": "Ours cmd. input",
    "no_noise": "Ours no noise",
    "no_augmentation": "Ours no aug.",
    "shallow": "Ours shallow net",
    "expert": "Expert (ceiling)",
}
TOWNS = ("town1", "town2")
HEADLINE_TASK = "navigation_dynamic"  # the paper's Table 1 column: navigation in traffic


def label(run: str) -> str:
    """A training run's name in the tables: its row's, and its seed after the first."""
    k = seed_index(run)
    return LABELS[row_of(run)] + (f" (seed {k + 1})" if k else "")


# A car that has covered less than this when its episode ends never got going (see `aggregate`).
NEVER_MOVED_M = 1.0


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate, in %; unlike the normal approximation it
    stays inside [0, 100] and is honest at 0 or n successes."""
    if n == 0:
        return (0.0, 100.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # Exact at the ends: rounding can leave centre - half a hair above 0 at 0 successes.
    low = 0.0 if successes == 0 else 100.0 * max(0.0, centre - half)
    high = 100.0 if successes == n else 100.0 * min(1.0, centre + half)
    return (low, high)


def aggregate(result: dict[str, Any]) -> dict[str, Any]:
    """One Table 1 cell pair from a benchmark JSON: success over all its episodes (with its
    interval and per task), and km driven per infraction of any kind (None: none in `km_driven`
    km). `never_moved` counts episodes in which the car did not start from standstill at all
    (the inertia problem of behaviour cloning: at speed 0 the model predicts braking)."""
    episodes = result["episodes"]
    km = sum(e["distance_m"] for e in episodes) / 1000.0
    infractions = int(sum(sum(e["infractions"].values()) for e in episodes))
    successes = int(sum(bool(e["success"]) for e in episodes))
    tasks: dict[str, dict[str, int]] = {}
    weathers: dict[str, dict[str, Any]] = {}
    splits: dict[str, dict[str, int]] = {}
    for e in episodes:
        for cell in (
            tasks.setdefault(e["task"], {"successes": 0, "episodes": 0}),
            weathers.setdefault(e["weather"], {"split": e["split"], "successes": 0, "episodes": 0}),
            splits.setdefault(e["split"], {"successes": 0, "episodes": 0}),
        ):
            cell["successes"] += bool(e["success"])
            cell["episodes"] += 1
    return {
        "episodes": len(episodes),
        "successes": successes,
        "success_rate": 100.0 * successes / len(episodes) if episodes else math.nan,
        "success_wilson95": list(wilson_interval(successes, len(episodes))),
        "by_task": tasks,
        "by_weather": weathers,
        "by_split": splits,
        "never_moved": int(sum(e["distance_m"] < NEVER_MOVED_M for e in episodes)),
        # The blocked rule's margin (sim/blocked.py): episodes it ended, and the longest stand-still
        # after a collision that a car drove out of to its goal (it must stay below the rule's time).
        "ended_blocked": int(sum(e["end"] == "blocked" for e in episodes)),
        "longest_stall_before_success_s": max(
            (length for e in episodes if e["success"] for _, length in e.get("stalls", [])), default=0.0
        ),
        "km_driven": km,
        "infractions": infractions,
        "km_per_infraction": km / infractions if infractions else None,
    }


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar test: the probability, if neither row is better, of a split of
    the discordant episodes (those one row completes and the other does not) at least this
    uneven; a binomial test of `only_a` out of `only_a + only_b` at 1/2."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims as a paired test: `better` drives at least as well as `worse` on
    the episodes of `towns`, `tasks` (None: every task the profile has) and weather `split` (None:
    both). `primary`: one of the paper's five claims, fixed before the run (the claims register
    in recipes/RESULTS.md); the others are read as secondary, for their detail."""

    claim: str
    better: str
    worse: str
    towns: tuple[str, ...] = TOWNS
    tasks: tuple[str, ...] | None = None
    split: str | None = None
    primary: str | None = None  # the claim's number among the paper's five


# "Routes with a turn": the baselines need no command where there is no choice to make.
TURN_TASKS = ("one_turn", "navigation", "navigation_dynamic")
CLAIMS: tuple[Claim, ...] = (
    Claim(
        "branched > non-conditional on routes with a turn",
        "branched",
        "non_conditional",
        tasks=TURN_TASKS,
        primary="1a",
    ),
    Claim(
        "branched > goal-conditional on routes with a turn",
        "branched",
        "goal_conditional",
        tasks=TURN_TASKS,
        primary="1b",
    ),
    Claim("branched > command input", "branched", "command_input", primary="2"),
    Claim("no noise injection < branched", "branched", "no_noise", primary="3"),
    Claim("no augmentation < branched, in town2", "branched", "no_augmentation", ("town2",), primary="4"),
    Claim("shallow < branched", "branched", "shallow", primary="5"),
    Claim("branched > command input, in town1", "branched", "command_input", ("town1",)),
    Claim("branched > command input, in town2", "branched", "command_input", ("town2",)),
    Claim(
        "branched > command input, navigation in traffic", "branched", "command_input", tasks=(HEADLINE_TASK,)
    ),
    Claim("no noise injection < branched, in town2", "branched", "no_noise", ("town2",)),
    Claim("no augmentation < branched, held-out weathers", "branched", "no_augmentation", split="test"),
    Claim("no augmentation < branched, in town1", "branched", "no_augmentation", ("town1",)),
    Claim("shallow < branched, in town2", "branched", "shallow", ("town2",)),
)

Outcomes = dict[tuple[str, str, str, str], bool]  # (town, task, route_id, weather) -> success


def _outcomes(
    out: Path, agent: str, towns: tuple[str, ...], tasks: tuple[str, ...] | None, split: str | None
) -> Outcomes | None:
    outcomes = {}
    for town in towns:
        path = out / "bench" / agent / f"{town}.json"
        if not path.exists():
            return None
        for e in json.loads(path.read_text())["episodes"]:
            if (tasks is None or e["task"] in tasks) and (split is None or e["split"] == split):
                outcomes[town, e["task"], e["route_id"], e["weather"]] = bool(e["success"])
    return outcomes


def sign_test_by_pose(a: Outcomes, b: Outcomes) -> tuple[int, int, float]:
    """The paired test at the level of start-goal poses, for when the weathers of one pose are not
    independent draws: per pose (town, route), which row completed it under more weathers (a
    pose of navigation_dynamic is its navigation pose, driven again); an exact two-sided sign
    test over the poses where they differ (ties dropped). Returns (poses where a did better,
    poses where b did better, p)."""
    return seeded_sign_test_by_pose([a], [b])


def seeded_sign_test_by_pose(a: list[Outcomes], b: list[Outcomes]) -> tuple[int, int, float]:
    """`sign_test_by_pose` over several training seeds of each row: per pose, each row's successes
    averaged over its seeds (its runs), so that a pose counts once however many seeds drove it.
    Give both rows as many seeds: if the two rows are equally good, the sign of the difference
    is then as likely + as -; with 3 seeds against 1 it is not (at a pose either completes one
    time in five, the 3-seed mean is above the single outcome twice as often as below it)."""
    score: dict[tuple[str, str], float] = {}
    for runs, sign in ((a, 1.0), (b, -1.0)):
        for outcomes in runs:
            for key, success in outcomes.items():
                pose = (key[0], key[2])
                score[pose] = score.get(pose, 0.0) + sign * float(success) / len(runs)
    better = sum(v > 1e-9 for v in score.values())
    worse = sum(v < -1e-9 for v in score.values())
    return better, worse, mcnemar_exact(better, worse)


def verdict(better: int, worse: int, p: float) -> str:
    """A claim read from its pose-level test: supported, reversed (the other row ahead), or not
    resolved, at p < 0.05."""
    if p < 0.05:
        return "supported" if better > worse else "reversed"
    return "not resolved"


def paper_claims(claims: list[dict[str, Any]]) -> dict[str, Any]:
    """The paper's five claims from their tests (`Claim.primary`): a claim with parts (1a, 1b) is
    supported when every part is, reversed when any part is, otherwise not resolved; one whose
    tests are missing from this run is not tested. Counts the resolved ones."""
    parts: dict[str, list[str]] = {}
    for c in claims:
        if c.get("primary"):
            parts.setdefault(c["primary"].rstrip("ab"), []).append(c["verdict"])
    verdicts = {}
    for number in ("1", "2", "3", "4", "5"):
        found = parts.get(number, [])
        needed = 2 if number == "1" else 1
        if len(found) < needed or "not tested" in found:
            verdicts[number] = "not tested"
        elif "reversed" in found:
            verdicts[number] = "reversed"
        elif all(v == "supported" for v in found):
            verdicts[number] = "supported"
        else:
            verdicts[number] = "not resolved"
    resolved = sum(v in ("supported", "reversed") for v in verdicts.values())
    return {
        "verdicts": verdicts,
        "resolved": resolved,
        "tested": sum(v != "not tested" for v in verdicts.values()),
    }


def paired_claims(out: Path, runs: tuple[str, ...]) -> list[dict[str, Any]]:
    """Each claim of `CLAIMS` whose two rows were benchmarked on its episodes, on the training
    seeds both rows have (seed k of one against seed k of the other: 3 against 3 for branched and
    command input, the first seed of branched against the one of a row trained once): the
    episodes only the better row completes, only the worse one does, and the exact McNemar
    p-value (seeds paired in order); the same question per start-goal pose, seeds averaged
    (`seeded_sign_test_by_pose`), which gives the verdict; each seed's success; and, for a row
    with more seeds than the other, the verdict of each of its further seeds against the other
    row (`other_seeds`, a check of the verdict's robustness, not a test of its own)."""
    claims = []
    for c in CLAIMS:
        runs_a = [r for r in runs if row_of(r) == c.better]
        runs_b = [r for r in runs if row_of(r) == c.worse]
        if not runs_a or not runs_b:
            continue  # a row this run did not benchmark
        a = [_outcomes(out, r, c.towns, c.tasks, c.split) for r in runs_a]
        b = [_outcomes(out, r, c.towns, c.tasks, c.split) for r in runs_b]
        head = dict(claim=c.claim, primary=c.primary, better=c.better, worse=c.worse)
        if not all(a + b) or len({frozenset(o.keys()) for o in a + b}) != 1:
            # Said, not dropped: e.g. a profile without held-out weathers cannot test that claim.
            why = (
                "no such episodes in this profile" if not all(a + b) else "the rows drove different episodes"
            )
            claims.append(
                dict(
                    **head,
                    episodes=0,
                    untested=why,
                    supported=False,
                    supported_by_poses=False,
                    verdict="not tested",
                )
            )
            continue
        n = min(len(a), len(b))
        extra = [([x], b[:n]) for x in a[n:]] + [(a[:n], [y]) for y in b[n:]]
        a, b = a[:n], b[:n]
        pairs = list(zip(a, b, strict=True))
        only_a = sum(x[k] and not y[k] for x, y in pairs for k in x)
        only_b = sum(y[k] and not x[k] for x, y in pairs for k in x)
        p = mcnemar_exact(only_a, only_b)
        poses_better, poses_worse, p_poses = seeded_sign_test_by_pose(a, b)
        rate = [[100.0 * sum(o.values()) / len(o) for o in side] for side in (a, b)]
        other_seeds = [verdict(*seeded_sign_test_by_pose(x, y)) for x, y in extra]
        claims.append(
            dict(
                **head,
                episodes=len(a[0]),
                seeds=[len(a), len(b)],
                better_success=float(np.mean(rate[0])),
                worse_success=float(np.mean(rate[1])),
                better_success_by_seed=rate[0],
                worse_success_by_seed=rate[1],
                seed_pairs_ahead=sum(x > y for x in rate[0] for y in rate[1]),
                seed_pairs=len(rate[0]) * len(rate[1]),
                only_better=only_a,
                only_worse=only_b,
                p=p,
                supported=bool(p < 0.05 and only_a > only_b),
                poses=len({(k[0], k[2]) for k in a[0]}),
                poses_better=poses_better,
                poses_worse=poses_worse,
                p_poses=p_poses,
                supported_by_poses=bool(p_poses < 0.05 and poses_better > poses_worse),
                verdict=verdict(poses_better, poses_worse, p_poses),
                seeds_benchmarked=[len(runs_a), len(runs_b)],
                other_seeds=other_seeds,
            )
        )
    return claims


def _km_cell(cell: dict[str, Any]) -> str:
    value = cell["km_per_infraction"]
    return f">{cell['km_driven']:.2f}" if value is None else f"{value:.2f}"


def _frames(out: Path, name: str) -> int | None:
    info = out / "data" / name / "meta" / "info.json"
    return json.loads(info.read_text()).get("total_frames") if info.exists() else None


def validation_choice(out: Path, row: str) -> dict[str, Any] | None:
    """`reproduce`'s out/val/<row>/choice.json: each checkpoint's validation, the one chosen."""
    path = out / "val" / row / "choice.json"
    return json.loads(path.read_text()) if path.exists() else None


def collect_results(out: Path, profile, rows: tuple[str, ...], timings: dict[str, float]) -> dict[str, Any]:
    agents: dict[str, Any] = {}
    for agent in ("expert", *rows):
        entry: dict[str, Any] = {"label": label(agent)}
        for town in TOWNS:
            path = out / "bench" / agent / f"{town}.json"
            entry[town] = aggregate(json.loads(path.read_text())) if path.exists() else None
        if agent != "expert":
            row = row_of(agent)
            curve = training_curve(out / "train" / f"{agent}.log")
            data = dataset_of(row)["name"]
            entry.update(
                row=row,
                training_seed=training_seed(agent),
                recipe=f"recipes/{row}.json",
                policy=recipe(row)["policy"],
                dataset=data,
                dataset_frames=_frames(out, data),
                final_loss=curve[-1][1] if curve else None,
                validation=validation_choice(out, agent),
                paper=dict(
                    zip(
                        (
                            "success_town1",
                            "success_town2",
                            "km_per_infraction_town1",
                            "km_per_infraction_town2",
                        ),
                        PAPER[row],
                        strict=True,
                    )
                ),
            )
        agents[agent] = entry
    return {
        "profile": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(profile).items()},
        "agents": agents,
        "seeds": seed_summary(agents),
        "claims": (claims := paired_claims(out, rows)),
        "paper_claims": paper_claims(claims),
        "timings_s": timings,
        "note": "success_rate in %, km_per_infraction = km driven / infractions of any kind (null: none)",
    }


def _task_rate(cell: dict[str, Any] | None, task: str | None) -> float | None:
    """Success % of a town's benchmark, over every task (None) or one."""
    if not cell:
        return None
    if task is None:
        return cell["success_rate"]
    t = cell["by_task"].get(task)
    return 100.0 * t["successes"] / t["episodes"] if t else None


def seed_summary(agents: dict[str, Any]) -> dict[str, Any]:
    """Per row trained with several seeds: each seed's success per town (all tasks, and the
    headline task where the profile has it), their mean, standard deviation and range."""
    summary: dict[str, Any] = {}
    rows = [a for a in agents if a != "expert"]
    for row in dict.fromkeys(agents[a]["row"] for a in rows):
        runs = [a for a in rows if agents[a]["row"] == row]
        if len(runs) < 2:
            continue
        entry: dict[str, Any] = {"runs": runs, "training_seeds": [agents[a]["training_seed"] for a in runs]}
        for town in TOWNS:
            for task in (None, HEADLINE_TASK):
                rates = [_task_rate(agents[a][town], task) for a in runs]
                if any(r is None for r in rates):
                    continue
                entry[town if task is None else f"{town} {task}"] = {
                    "by_seed": rates,
                    "mean": float(np.mean(rates)),
                    "sd": float(np.std(rates, ddof=1)),
                    "min": float(min(rates)),
                    "max": float(max(rates)),
                }
        summary[row] = entry
    return summary


def table_markdown(results: dict[str, Any]) -> str:
    p = results["profile"]
    frames = {a["dataset"]: a["dataset_frames"] for a in results["agents"].values() if "dataset" in a}
    data = ", ".join(f"`{k}` {v if v is not None else '?'} frames" for k, v in frames.items())
    lines = [
        f"# Table 1 in cil_town (profile `{p['name']}`)",
        "",
        f"Ours: data {data} (town1, training weathers, {p['cameras']}); training {p['steps']} steps of "
        f"batch {p['batch_size']}; benchmark {p['episodes_per_task']} start-goal pose(s) per task "
        f"({', '.join(p['tasks'])}) and town, each under "
        + ("one weather of each" if p.get("weather_plan") == "rotated" else "every weather of its")
        + f" split(s) (town1: {', '.join(p['weathers'])}; town2: "
        f"{', '.join(p.get('town2_weathers') or p['weathers'])}), the same episodes for every row"
        + (
            f"; an episode ends as failed once the car has stood still {p['end_when_blocked_s']:g} s "
            "after a collision."
            if p.get("end_when_blocked_s")
            else "."
        ),
        "Paper: CARLA, 2 h of driving, 50 start-goal pairs at least 1 km apart per town.",
        "Success rate in %; km per infraction of any kind ('>x': none in x km).",
        "",
    ]
    headline = HEADLINE_TASK in p["tasks"]
    lines += [
        "| Model | Success town1 | Success town2 | km/infr. town1 | km/infr. town2 "
        + ("| Navigation in traffic T1 / T2 " if headline else "")
        + "| Paper success T1 / T2 | Paper km/infr. T1 / T2 |",
        "|---|---:|---:|---:|---:|" + ("---:|" if headline else "") + "---:|---:|",
    ]
    order = [a for a in results["agents"] if a != "expert"] + ["expert"]
    for agent in order:
        entry = results["agents"][agent]
        cells = []
        for key in ("success", "km"):
            for town in TOWNS:
                cell = entry[town]
                if cell is None:
                    cells.append("—")
                else:
                    cells.append(f"{cell['success_rate']:.0f}%" if key == "success" else _km_cell(cell))
        if headline:
            rates = [_task_rate(entry[t], HEADLINE_TASK) for t in TOWNS]
            cells.append(" / ".join("—" if r is None else f"{r:.0f}%" for r in rates))
        paper = PAPER.get(row_of(agent))
        paper_cells = (
            [f"{paper[0]:.0f}% / {paper[1]:.0f}%", f"{paper[2]:.2f} / {paper[3]:.2f}"]
            if paper
            else ["—", "—"]
        )
        lines.append(f"| {entry['label']} | " + " | ".join(cells + paper_cells) + " |")
    episodes = {
        t: results["agents"]["expert"][t]["episodes"] for t in TOWNS if results["agents"]["expert"][t]
    }
    lines += ["", f"Episodes per agent and town: {episodes}."]
    chosen = {a: results["agents"][a].get("validation") for a in order if a != "expert"}
    if any(chosen.values()):
        lines += [
            "",
            f"Checkpoint benchmarked: the best on the validation poses ({p['validation_poses']} per task, "
            f"{', '.join(p['validation_tasks'])}, in town1, none a benchmark pose; ties: the later), "
            "success per checkpoint step (`learning.png`):",
            "",
        ]
        for agent, choice in chosen.items():
            if choice:
                steps = ", ".join(
                    f"{'**' if int(k) == choice['step'] else ''}{k}: {v['success']}/{v['episodes']}"
                    f"{'**' if int(k) == choice['step'] else ''}"
                    for k, v in choice["validation"].items()
                )
                lines.append(f"- {results['agents'][agent]['label']}: {steps}")
        lines.append("")
    if results["timings_s"]:
        spent = ", ".join(f"{k} {v / 60:.1f} min" for k, v in results["timings_s"].items())
        lines.append(f"Wall time (all runs in this folder): {spent}.")
    lines += ["", *_task_table(results, order), "", *_weather_table(results, order)]
    lines += _seed_table(results)
    if p.get("end_when_blocked_s"):
        cells = [results["agents"][a][t] for a in order for t in TOWNS if results["agents"][a][t]]
        lines += [
            "",
            f"Episodes ended as blocked ({p['end_when_blocked_s']:g} s still after a collision): "
            f"{sum(c['ended_blocked'] for c in cells)} of {sum(c['episodes'] for c in cells)}; the longest "
            "stand-still after a collision that a car drove out of to reach its goal: "
            f"{max(c['longest_stall_before_success_s'] for c in cells):.1f} s.",
        ]
    if results.get("claims"):
        verdicts = results["paper_claims"]["verdicts"]
        lines += [
            "",
            "The paper's five claims (1: 1a and 1b both): "
            + "; ".join(f"{k} {v}" for k, v in verdicts.items())
            + f". Resolved: {results['paper_claims']['resolved']} of 5.",
        ]
        lines += [
            "",
            "The paper's claims, tested paired (the same episodes for both rows; a row trained with "
            "several seeds enters with the seeds the other row has too, seed k against seed k; a "
            "further seed is checked alone, last column). By episode: an exact McNemar test on the "
            "episodes one row completes and the other does not (seeds paired in order); a start-goal "
            "pose driven under several weathers, and by several seeds, gives episodes that are not "
            "independent, so this p is optimistic. By pose: an exact sign test on the poses one row "
            "completes more often than the other, each row's successes at a pose averaged over its "
            "seeds (ties dropped): the conservative reading, and the verdict. Claims 1a-5 are the "
            "paper's five, fixed before the run; the others are secondary:",
            "",
            "| # | Claim | episodes | seeds | success first / second | seed pairs first ahead "
            "| only the first | only the second | p | poses: first / second better of | p (poses) "
            "| verdict (poses) | further seeds, each alone |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
        ]
        for c in results["claims"]:
            number = c.get("primary") or ""
            if c.get("untested"):
                lines.append(f"| {number} | {c['claim']} | not tested: {c['untested']} |" + " — |" * 10)
                continue
            lines.append(
                f"| {number} | {c['claim']} | {c['episodes']} | {c['seeds'][0]} / {c['seeds'][1]} "
                f"| {c['better_success']:.0f}% / {c['worse_success']:.0f}% "
                f"| {c['seed_pairs_ahead']} of {c['seed_pairs']} "
                f"| {c['only_better']} | {c['only_worse']} | {c['p']:.2g} "
                f"| {c['poses_better']} / {c['poses_worse']} of {c['poses']} | {c['p_poses']:.2g} "
                f"| {c['verdict']} | {', '.join(c['other_seeds']) or '—'} |"
            )
    return "\n".join(lines) + "\n"


def _seed_table(results: dict[str, Any]) -> list[str]:
    """Each seed of the rows trained with several, and their mean, spread and range."""
    if not results.get("seeds"):
        return []
    keys = [k for k in next(iter(results["seeds"].values())) if k not in ("runs", "training_seeds")]
    lines = [
        "",
        "Rows trained with several seeds (success %, each seed, then mean ± standard deviation and range):",
        "",
        "| Row | training seeds | " + " | ".join(keys) + " |",
        "|---|---|" + "---:|" * len(keys),
    ]
    for row, entry in results["seeds"].items():
        cells = []
        for k in keys:
            c = entry.get(k)
            cells.append(
                "—"
                if c is None
                else " / ".join(f"{r:.0f}" for r in c["by_seed"])
                + f": {c['mean']:.0f} ± {c['sd']:.0f} [{c['min']:.0f}, {c['max']:.0f}]"
            )
        seeds = ", ".join(str(x) for x in entry["training_seeds"])
        lines.append(f"| {LABELS[row]} | {seeds} | " + " | ".join(cells) + " |")
    return lines


def _task_table(results: dict[str, Any], order: list[str]) -> list[str]:
    """Routes completed per task and town, the 95 % interval of each town's rate, and how many
    episodes the car never started."""
    tasks = list(results["profile"]["tasks"])
    head = [f"{town} {task}" for town in TOWNS for task in tasks]
    lines = [
        "Per task (routes completed / driven), each town's success with its 95 % Wilson interval, "
        "and episodes in which the car never started from standstill:",
        "",
        "| Model | "
        + " | ".join(head)
        + " | "
        + " | ".join(f"{t} (95 % interval)" for t in TOWNS)
        + " | never moved T1 / T2 |",
        "|---|" + "---:|" * (len(head) + len(TOWNS) + 1),
    ]
    for agent in order:
        entry = results["agents"][agent]
        cells = []
        for town in TOWNS:
            by_task = (entry[town] or {}).get("by_task", {})
            cells += [
                f"{by_task[t]['successes']}/{by_task[t]['episodes']}" if t in by_task else "—" for t in tasks
            ]
        for town in TOWNS:
            cell = entry[town]
            cells.append(
                f"{cell['success_rate']:.0f}% [{cell['success_wilson95'][0]:.0f}, {cell['success_wilson95'][1]:.0f}]"
                if cell
                else "—"
            )
        moved = [str(entry[t]["never_moved"]) if entry[t] else "—" for t in TOWNS]
        lines.append(f"| {entry['label']} | " + " | ".join(cells) + f" | {' / '.join(moved)} |")
    return lines


def _weather_table(results: dict[str, Any], order: list[str]) -> list[str]:
    """Success per weather in each town (training weathers first, then held-out ones), and per
    split where a town has both."""
    columns = []
    for town in TOWNS:
        cells = [entry[town] or {} for entry in results["agents"].values()]
        by_weather = {w: c["split"] for cell in cells for w, c in cell.get("by_weather", {}).items()}
        ordered = sorted(by_weather, key=lambda w: (by_weather[w] != "train", w))
        columns += [(town, "weather", w, by_weather[w]) for w in ordered]
        splits = sorted({s for cell in cells for s in cell.get("by_split", {})}, key=lambda s: s != "train")
        if len(splits) > 1:
            columns += [(town, "split", s, s) for s in splits]
    if not columns:
        return []
    head = [
        f"{town} {name}{' (held out)' if split == 'test' and kind == 'weather' else ''}"
        + (" weathers, all" if kind == "split" else "")
        for town, kind, name, split in columns
    ]
    lines = [
        "Per weather (episodes completed / driven"
        + (
            "):"
            if results["profile"].get("weather_plan") == "rotated"
            else "; every pose of the town under each weather):"
        ),
        "",
        "| Model | " + " | ".join(head) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for agent in order:
        entry = results["agents"][agent]
        cells = []
        for town, kind, name, _ in columns:
            cell = (entry[town] or {}).get("by_weather" if kind == "weather" else "by_split", {}).get(name)
            cells.append(f"{cell['successes']}/{cell['episodes']}" if cell else "—")
        lines.append(f"| {entry['label']} | " + " | ".join(cells) + " |")
    return lines


def plot_success(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = [a for a in results["agents"] if a != "expert"] + ["expert"]  # the table's order
    x = np.arange(len(agents))
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(agents)), 4))
    for k, (town, color) in enumerate(zip(TOWNS, ("tab:blue", "tab:orange"), strict=True)):
        cells = [results["agents"][a][town] or {} for a in agents]
        ours = [c.get("success_rate", math.nan) for c in cells]  # NaN: not benchmarked
        lo, hi = zip(*(c.get("success_wilson95", (math.nan, math.nan)) for c in cells), strict=True)
        errors = np.clip(
            [np.subtract(ours, lo), np.subtract(hi, ours)], 0.0, None
        )  # the 95 % Wilson interval
        ax.bar(x + (k - 0.5) * 0.38, ours, 0.38, color=color, label=f"ours, {town} (95 % interval)")
        ax.errorbar(x + (k - 0.5) * 0.38, ours, yerr=errors, fmt="none", ecolor="0.3", capsize=3, lw=1)
        paper = [PAPER[row_of(a)][k] if row_of(a) in PAPER else math.nan for a in agents]
        ax.scatter(x + (k - 0.5) * 0.38, paper, marker="_", s=300, color="black", zorder=3)
    ax.scatter([], [], marker="_", s=300, color="black", label="paper (CARLA)")
    ax.set_xticks(x, [label(a) for a in agents], rotation=30, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"Table 1 in cil_town, profile {results['profile']['name']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_training(out: Path, rows: tuple[str, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for row in rows:
        curve = training_curve(out / "train" / f"{row}.log")
        if curve:
            steps, losses = zip(*curve, strict=True)
            ax.plot(steps, losses, marker="." if len(curve) < 20 else None, label=label(row))
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (lerobot-train log)")
    if ax.lines and all(min(line.get_ydata()) > 0 for line in ax.lines):
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_learning(out: Path, rows: tuple[str, ...], batch_size: int, path: Path) -> None:
    """One panel per row: training loss and validation success against samples seen, so that a
    reader sees whether more compute would have helped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(4, max(1, len(rows)))
    lines = math.ceil(max(1, len(rows)) / columns)
    fig, axes = plt.subplots(lines, columns, figsize=(3.6 * columns, 2.9 * lines), squeeze=False)
    for ax in axes.flat[len(rows) :]:
        ax.axis("off")
    for ax, row in zip(axes.flat, rows, strict=False):
        ax.set_title(label(row), fontsize=9)
        ax.set_xlabel("samples seen", fontsize=8)
        curve = training_curve(out / "train" / f"{row}.log")
        if curve:
            steps, losses = zip(*curve, strict=True)
            ax.plot([s * batch_size for s in steps], losses, color="tab:blue", lw=1)
        ax.set_ylabel("training loss", color="tab:blue", fontsize=8)
        choice = validation_choice(out, row)
        if choice:
            twin = ax.twinx()
            points = sorted(
                (int(k), 100 * v["success"] / v["episodes"]) for k, v in choice["validation"].items()
            )
            twin.plot([k * batch_size for k, _ in points], [v for _, v in points], "o-", color="tab:orange")
            best = next(v for k, v in points if k == choice["step"])
            twin.plot([choice["step"] * batch_size], [best], "*", ms=14, color="tab:red", label="chosen")
            twin.set_ylim(-3, 103)
            twin.set_ylabel("validation success %", color="tab:orange", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compose_map(out: Path, rows: tuple[str, ...], path: Path) -> str | None:
    """The benchmark maps of the branched model (or the first row there is), towns side by side."""
    from PIL import Image

    for agent in ("branched", *rows):
        images = [out / "bench" / agent / f"{t}.png" for t in TOWNS]
        if all(p.exists() for p in images):
            panels = [Image.open(p).convert("RGB") for p in images]
            width = sum(p.width for p in panels) + 10 * (len(panels) - 1)
            mosaic = Image.new("RGB", (width, max(p.height for p in panels)), (255, 255, 255))
            left = 0
            for panel in panels:
                mosaic.paste(panel, (left, 0))
                left += panel.width + 10
            mosaic.save(path)
            return agent
    return None


def write_report(out: Path, profile, rows: tuple[str, ...], timings: dict[str, float]) -> str:
    results = collect_results(out, profile, rows, timings)
    results["map_agent"] = compose_map(out, rows, out / "map.png")
    (out / "results.json").write_text(json.dumps(results, indent=2))
    table = table_markdown(results)
    (out / "table.md").write_text(table)
    plot_success(results, out / "success.png")
    plot_training(out, rows, out / "training.png")
    plot_learning(out, rows, profile.batch_size, out / "learning.png")
    return table
