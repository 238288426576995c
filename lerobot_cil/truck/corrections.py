"""`lerobot-cil truck-corrections`: a `lerobot-rollout` recording of the truck as training data.

    lerobot-rollout --strategy.type=episodic --policy.path=... --robot.type=traxxas \
        --robot.record_sticks=true --dataset.repo_id=local/rollout_drive --dataset.root=data/rollout ...
    lerobot-cil truck-corrections --dataset.root=data/rollout --dataset.repo_id=local/rollout_drive \
        --root=data/corrections --repo_id=local/truck_corrections

Stock `lerobot-rollout` records the policy's action on every frame, also while the driver has
taken over and the truck ran on the sticks. This rewrites the recording so that frames with
`takeover.pos` = 1 carry the driver's sticks (`stick_steering.pos`, `stick_throttle.pos`, recorded
by `--robot.record_sticks=true`) as `action`; `takeover.pos` stays the intervention mark (the
drive report reads it as such). The features stay the rollout's, which are those of a
`lerobot-record` drive with the same robot settings, so the two aggregate; `--drop_sticks=true`
removes the stick columns, to aggregate with drives recorded without `record_sticks`. (The
network reads only `speed.vel` and `command.pos` of the state, by name: the stick columns are
carried, never an input.)

HG-DAgger, like `lerobot-cil dagger` in the simulator: by default only the takeover frames are
kept, each takeover its own episode (the policy's own actions teach it nothing);
`--record_autonomous=true` keeps every frame, the policy's action where it drove.
"""

import argparse
from pathlib import Path

import numpy as np

from lerobot_cil.cli import add_bool_flag
from lerobot_cil.contract import ACTION_KEY, IMAGE_KEY_PREFIX, STATE_KEY
from lerobot_cil.dataset import create_dataset
from lerobot_cil.truck.traxxas import STICK_COLUMNS, TAKEOVER_COLUMN


def relabel(
    source_root: Path,
    source_repo: str,
    root: Path,
    repo_id: str,
    record_autonomous: bool = False,
    drop_sticks: bool = False,
) -> dict[str, int]:
    """Writes the corrections dataset at `root`; returns frame and episode counts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import DEFAULT_FEATURES

    source = LeRobotDataset(source_repo, root=source_root)
    names = list(source.meta.features[STATE_KEY]["names"])
    missing = [c for c in (TAKEOVER_COLUMN, *STICK_COLUMNS) if c not in names]
    if missing:
        raise ValueError(
            f"{source_root} has no {missing} in observation.state: record the rollout with "
            "--robot.record_sticks=true (and --robot.diagnostics_in_state=true)"
        )
    keep = [i for i, n in enumerate(names) if not (drop_sticks and n in STICK_COLUMNS)]
    sticks = [names.index(c) for c in STICK_COLUMNS]
    takeover = names.index(TAKEOVER_COLUMN)
    features = {k: dict(v) for k, v in source.meta.features.items() if k not in DEFAULT_FEATURES}
    features[STATE_KEY] = {**features[STATE_KEY], "shape": (len(keep),), "names": [names[i] for i in keep]}
    cameras = [k for k in features if k.startswith(IMAGE_KEY_PREFIX)]
    use_videos = any(features[k]["dtype"] == "video" for k in cameras)
    out = create_dataset(repo_id, root, source.meta.fps, features, source.meta.robot_type, use_videos)
    counts = {"takeover_frames": 0, "autonomous_frames": 0}
    pending, episode = 0, None

    def close() -> None:
        nonlocal pending
        if pending:
            out.save_episode()
            pending = 0

    for i in range(len(source)):
        item = source[i]
        if episode is not None and int(item["episode_index"]) != episode:
            close()  # a window never spans two recorded episodes
        episode = int(item["episode_index"])
        state = item[STATE_KEY].numpy().astype(np.float32)
        human = state[takeover] > 0.5
        counts["takeover_frames" if human else "autonomous_frames"] += 1
        if not (human or record_autonomous):
            close()  # the takeover ended: the policy drives again
            continue
        action = state[sticks] if human else item[ACTION_KEY].numpy()
        frame = {k: (item[k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for k in cameras}
        frame.update({STATE_KEY: state[keep], ACTION_KEY: action.astype(np.float32), "task": item["task"]})
        frame.update({k: item[k].numpy() for k in features if k not in frame})
        out.add_frame(frame)
        pending += 1
    close()
    out.finalize()
    return {**counts, "episodes": out.meta.total_episodes}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-cil truck-corrections", description=__doc__.split("\n")[0])
    parser.add_argument("--dataset.root", dest="source_root", type=Path, required=True)
    parser.add_argument("--dataset.repo_id", dest="source_repo", required=True)
    parser.add_argument("--root", type=Path, required=True, help="new dataset directory")
    parser.add_argument("--repo_id", default="local/truck_corrections")
    add_bool_flag(parser, "--record_autonomous", "keep the policy's frames too (its own action)")
    add_bool_flag(parser, "--drop_sticks", "remove the stick columns (to join drives recorded without them)")
    args = parser.parse_args(argv)
    try:
        counts = relabel(
            args.source_root,
            args.source_repo,
            args.root,
            args.repo_id,
            args.record_autonomous,
            args.drop_sticks,
        )
    except (ValueError, FileExistsError) as e:
        print(f"lerobot-cil truck-corrections: {e}")
        return 1
    print(
        f"{counts['takeover_frames']} takeover frames (the driver's sticks as action), "
        f"{counts['autonomous_frames']} policy frames; {counts['episodes']} episodes in {args.root}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
