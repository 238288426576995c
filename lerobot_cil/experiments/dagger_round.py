"""`lerobot-cil dagger-round`: one round of DAgger in cil_town, measured on the same routes.

    lerobot-cil dagger-round --policy.path=outputs/train/.../pretrained_model \
        --dataset.root=data/cil_town1 --dataset.repo_id=local/cil_town1 \
        --output=outputs/dagger --episodes_per_task=2 --tasks=one_turn,navigation --steps=300

1. benchmark the policy on the routes (`lerobot-cil benchmark`'s plan: town, tasks, seed);
2. drive the same routes with expert takeovers and record the corrections (`lerobot-cil dagger`);
3. join the training dataset and the corrections with LeRobot's `aggregate_datasets`;
4. fine-tune with the stock `lerobot-train --policy.path=` on the union (a subprocess);
5. benchmark the fine-tuned policy on the same routes; print success before and after.

Collecting corrections on the routes that are then measured is what one round of DAgger on a
fixed route set means; `--correction_seed` collects on other routes instead, to measure how it
carries over. Every stage writes under `--output` and is redone only when its output is missing.
"""

import argparse
import json
import shutil
from pathlib import Path

from lerobot_cil.sim.dagger import TakeoverRule, collect_corrections
from lerobot_cil.training.lerobot_train import run_lerobot_train, short_run_command

CORRECTIONS_REPO = "local/cil_corrections"
UNION_REPO = "local/cil_dagger_union"


def success_rate(result: dict) -> float:
    return float(result["results"]["pooled"]["success_rate"])


def evaluate(args: argparse.Namespace, checkpoint: Path, path: Path) -> dict:
    from lerobot_cil.sim import benchmark
    from lerobot_cil.sim.agents import PolicyAgent

    if path.exists():
        return json.loads(path.read_text())
    agent = PolicyAgent(str(checkpoint))
    return benchmark.run(
        path, args.town, agent, args.episodes_per_task, args.seed, ("train",), args.task_list
    )


def union(base: Path, base_repo: str, corrections: Path, out: Path) -> None:
    """The training set of the next round: LeRobot's own aggregation, base episodes first."""
    from lerobot.datasets.aggregate import aggregate_datasets

    if (out / "meta" / "info.json").exists():
        return
    shutil.rmtree(out, ignore_errors=True)
    aggregate_datasets([base_repo, CORRECTIONS_REPO], UNION_REPO, roots=[base, corrections], aggr_root=out)


def fine_tune(args: argparse.Namespace, dataset: Path, output: Path) -> Path:
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    if checkpoint.exists():
        return checkpoint
    shutil.rmtree(output, ignore_errors=True)
    command = short_run_command(
        [f"--policy.path={args.policy_path}"],
        UNION_REPO,
        dataset,
        output,
        args.steps,
        args.batch_size,
        args.num_workers,
        log_points=10,
    )
    run_lerobot_train(command, "dagger-round")
    return checkpoint


def run_round(args: argparse.Namespace) -> dict:
    out: Path = args.output
    out.mkdir(parents=True, exist_ok=True)
    before = evaluate(args, Path(args.policy_path), out / "before.json")
    corrections = out / "corrections"
    totals_path = out / "corrections.json"
    if not totals_path.exists():
        from lerobot_cil.sim.agents import PolicyAgent

        shutil.rmtree(corrections, ignore_errors=True)
        totals = collect_corrections(
            PolicyAgent(args.policy_path),
            args.dataset_root,
            corrections,
            args.town,
            args.episodes_per_task,
            args.seed if args.correction_seed is None else args.correction_seed,
            args.task_list,
            rule=TakeoverRule(args.max_lateral_m, args.hold_s),
            repo_id=CORRECTIONS_REPO,
        )
        totals_path.write_text(json.dumps(totals, indent=2))
    totals = json.loads(totals_path.read_text())
    if totals["recorded_episodes"] == 0:
        raise RuntimeError("the expert never took over: no corrections to train on")
    union(args.dataset_root, args.dataset_repo_id, corrections, out / "union")
    checkpoint = fine_tune(args, out / "union", out / "train")
    after = evaluate(args, checkpoint, out / "after.json")
    summary = {
        "success_before": success_rate(before),
        "success_after": success_rate(after),
        "episodes": len(before["episodes"]),
        "corrections": totals,
        "checkpoint": str(checkpoint),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lerobot-cil dagger-round", description=__doc__.split("\n")[0])
    parser.add_argument("--policy.path", dest="policy_path", required=True)
    parser.add_argument("--dataset.root", dest="dataset_root", type=Path, required=True)
    parser.add_argument("--dataset.repo_id", dest="dataset_repo_id", required=True)
    parser.add_argument("--output", type=Path, default=Path("outputs/dagger"))
    parser.add_argument("--town", default="town1")
    parser.add_argument("--episodes_per_task", type=int, default=2)
    parser.add_argument("--tasks", default="one_turn,navigation")
    parser.add_argument("--seed", type=int, default=0, help="the benchmark's routes")
    parser.add_argument("--correction_seed", type=int, default=None, help="default: --seed")
    parser.add_argument("--steps", type=int, default=300, help="fine-tuning steps")
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--num_workers", type=int, default=1)
    parser.add_argument("--max_lateral_m", type=float, default=TakeoverRule.max_lateral_m)
    parser.add_argument("--hold_s", type=float, default=TakeoverRule.hold_s)
    args = parser.parse_args(argv)
    args.task_list = tuple(t for t in args.tasks.split(",") if t)
    return args


def main(argv: list[str] | None = None) -> int:
    summary = run_round(parse_args(argv))
    c = summary["corrections"]
    print(
        f"DAgger round on {summary['episodes']} routes: success {summary['success_before']:.1f}% before, "
        f"{summary['success_after']:.1f}% after ({c['takeovers']} takeovers, "
        f"{c['intervention_frames']} correction frames added)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
