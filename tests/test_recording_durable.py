"""A recording survives SIGKILL: every saved episode loads with stock LeRobotDataset, and
`repair-dataset` brings a crashed dataset back to its complete episodes. Real recorders in
subprocesses (`lerobot-cil collect`), killed for real; the truck's `lerobot-record` has its own file
(tests/test_truck_recording.py)."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import tmpfs

from lerobot_cil.recording.durable import DURABLE_ENV, SAVE_JOURNAL_ENV, DatasetNeedsRepair, install
from lerobot_cil.recording.power_cut import PowerCutConfig, collect_command, journal, load_episodes, run
from lerobot_cil.recording.repair import RepairError, apply_repair, plan_repair

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}

# Runs `lerobot-cil` with every durable file commit counted, SIGKILLing itself (and its children)
# just before or just after commit number KILL_AT, or at frame KILL_AT_FRAME: a kill at each step of
# a save, or mid-episode, where the test says, not only where chance puts it.
KILL_AT_COMMIT = """
import os, signal, sys
import lerobot_cil.recording.atomic as atomic
real, count = atomic.commit_file, [0]
def commit(partial, final):
    count[0] += 1
    kill = count[0] == int(os.environ["KILL_AT"])
    if kill and os.environ["KILL_WHEN"] == "before":
        os.killpg(0, signal.SIGKILL)
    real(partial, final)
    if kill and os.environ["KILL_WHEN"] == "after":
        os.killpg(0, signal.SIGKILL)
atomic.commit_file = commit
if os.environ.get("KILL_AT_FRAME"):  # or mid-episode: at the recording's n-th frame
    from lerobot.datasets.dataset_writer import DatasetWriter
    add_frame, frames = DatasetWriter.add_frame, [0]
    def counted(self, frame):
        add_frame(self, frame)
        frames[0] += 1
        if frames[0] == int(os.environ["KILL_AT_FRAME"]):
            os.killpg(0, signal.SIGKILL)
    DatasetWriter.add_frame = counted
from lerobot_cil.cli import main
sys.exit(main(sys.argv[1:]))
"""
# Commits of a collect: info.json at creation (1); episode 0: tasks, data, info.json (the video
# settings), metadata, info.json, stats (2-7); episode 1: data, metadata, info.json, stats (8-11).


def kill_after_saves(command: list[str], log: Path, saves: int, durable: bool = True) -> None:
    """Run `command`, SIGKILL it as soon as `saves` episode saves have returned."""
    env = {**ENV, SAVE_JOURNAL_ENV: str(log), DURABLE_ENV: "1" if durable else "0"}
    process = subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    deadline = time.monotonic() + 240
    while len(journal(log)) < saves:
        assert process.poll() is None, process.stderr.read().decode()[-3000:]
        assert time.monotonic() < deadline, "the recorder never saved"
        time.sleep(0.005)
    os.killpg(process.pid, signal.SIGKILL)  # the recorder and its children, as a power cut
    process.wait()


def blank_frame(features: dict) -> dict:
    frame: dict = {"task": "drive"}
    for key, spec in features.items():
        if spec["dtype"] in ("video", "image"):
            frame[key] = np.zeros(spec["shape"], np.uint8)
        elif key not in ("index", "episode_index", "frame_index", "timestamp", "task_index"):
            frame[key] = np.zeros(spec["shape"], np.float32)
    return frame


def tree_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode() + path.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """4 episodes of 20 frames, three cameras as video, collected to the end (durable writers)."""
    root = tmp_path_factory.mktemp("finished") / "dataset"
    subprocess.run(collect_command(root, 4, frames=20), env=ENV, check=True, capture_output=True, timeout=300)
    return root


def copy_of(finished: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished, tmp_path / "dataset"))


def test_durable_layout_is_stock_v3_one_file_per_episode_and_nothing_to_repair(finished):
    info = json.loads((finished / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4
    assert len(list((finished / "data").glob("*/*.parquet"))) == 4
    assert len(list((finished / "meta/episodes").glob("*/*.parquet"))) == 4
    assert len(list((finished / "videos/observation.images.center").glob("*/*.mp4"))) == 4
    assert not list(finished.rglob("*.partial"))
    episodes, lengths, error = load_episodes(finished)
    assert error is None and episodes == 4 and lengths == [20] * 4
    assert plan_repair(finished).clean


def test_a_collect_killed_mid_episode_keeps_every_saved_episode_and_resumes_after_repair(tmp_path):
    root, log = tmp_path / "dataset", tmp_path / "saves"
    command = [sys.executable, "-c", KILL_AT_COMMIT, *collect_command(root, 6, frames=30)[3:]]
    env = {**ENV, SAVE_JOURNAL_ENV: str(log), "KILL_AT": "0", "KILL_WHEN": "never", "KILL_AT_FRAME": "70"}
    result = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=300, start_new_session=True
    )
    assert result.returncode == -9, result.stderr[-3000:]  # killed at episode 2's 10th frame
    saved = journal(log)
    episodes, lengths, error = load_episodes(root)  # as the kill left it, no repair
    assert error is None and episodes >= 2 and lengths[:2] == [30, 30], (error, saved)

    plan = plan_repair(root)
    assert not plan.clean and plan.kept == episodes
    # Resuming a crashed dataset would mix the lost episode's staged frames into the next one.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    install()
    with pytest.raises(DatasetNeedsRepair, match=r"lerobot-cil repair-dataset --dataset\.root="):
        LeRobotDataset.resume("local/power_cut", root=root)
    dropped = apply_repair(plan)
    assert dropped is not None and dropped.parent.name == "dataset.dropped"
    assert plan_repair(root).clean  # idempotent

    resumed = LeRobotDataset.resume("local/power_cut", root=root)
    for _ in range(5):
        resumed.add_frame(blank_frame(resumed.features))
    resumed.save_episode()
    resumed.finalize()
    again = LeRobotDataset("local/power_cut", root=root)
    assert again.num_episodes == episodes + 1
    assert [again.meta.episodes[e]["episode_index"] for e in range(episodes + 1)] == list(range(episodes + 1))
    assert int(again[len(again) - 1]["episode_index"]) == episodes
    assert len(again) == again.meta.episodes[episodes]["dataset_to_index"]


def test_stock_writers_lose_the_whole_session_which_repair_refuses_clearly(tmp_path):
    root, log = tmp_path / "dataset", tmp_path / "saves"
    kill_after_saves(collect_command(root, 6, frames=20), log, saves=2, durable=False)
    assert len(journal(log)) >= 2
    episodes, _, error = load_episodes(root)
    assert episodes == 0 and error is not None  # footerless parquet: the saved episodes are gone
    with pytest.raises(RepairError, match="nothing to keep"):
        apply_repair(plan_repair(root))
    result = subprocess.run(
        [sys.executable, "-m", "lerobot_cil.cli", "repair-dataset", f"--dataset.root={root}"],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert result.returncode == 1 and "nothing to keep" in result.stderr


@pytest.mark.parametrize("damage", ["footerless_data", "missing_video", "truncated_video", "orphans"])
def test_repair_keeps_the_longest_complete_prefix(finished, tmp_path, damage):
    root = copy_of(finished, tmp_path)
    data = sorted((root / "data").glob("*/*.parquet"))
    video = sorted((root / "videos/observation.images.left").glob("*/*.mp4"))
    if damage == "footerless_data":  # what a writer killed before close leaves
        data[2].write_bytes(data[2].read_bytes()[:-200])
        keep = 2
    elif damage == "missing_video":
        video[1].unlink()
        keep = 1
    elif damage == "truncated_video":
        video[3].write_bytes(video[3].read_bytes()[:300])
        keep = 3
    else:  # an interrupted save: a data file with no metadata, a temporary encode, a partial file
        shutil.copy(data[3], root / "data/chunk-000/file-004.parquet")
        (root / "tmpabc123").mkdir()
        (root / "meta/episodes/chunk-000/file-004.parquet.partial").write_bytes(b"PAR1")
        keep = 4
    before = tree_digest(root)
    dry = subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot_cil.cli",
            "repair-dataset",
            f"--dataset.root={root}",
            "--dry_run=true",
        ],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert dry.returncode == 0 and "dry run: nothing changed" in dry.stdout, dry.stderr
    assert tree_digest(root) == before
    plan = plan_repair(root)
    assert plan.kept == keep and not plan.clean, plan.summary()
    apply_repair(plan)
    episodes, lengths, error = load_episodes(root)
    assert error is None and episodes == keep and lengths == [20] * keep
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == keep and info["total_frames"] == 20 * keep
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [20 * keep]
    assert plan_repair(root).clean
    moved = list((tmp_path / "dataset.dropped").rglob("*"))
    assert moved, "nothing is deleted: what the repair dropped is kept aside"


def test_a_repair_killed_half_way_finishes_when_run_again(finished, tmp_path, monkeypatch):
    import lerobot_cil.recording.atomic as atomic
    import lerobot_cil.recording.repair as repair

    root = copy_of(finished, tmp_path)
    sorted((root / "videos/observation.images.center").glob("*/*.mp4"))[2].unlink()
    plan = plan_repair(root)
    commits = []
    real_commit = atomic.commit_file

    def power_cut_on_the_second_file(partial: Path, final: Path) -> None:
        commits.append(final)
        if len(commits) == 2:
            raise KeyboardInterrupt("power cut")
        real_commit(partial, final)

    monkeypatch.setattr(atomic, "commit_file", power_cut_on_the_second_file)
    monkeypatch.setattr(repair, "commit_file", power_cut_on_the_second_file)
    with pytest.raises(KeyboardInterrupt):
        apply_repair(plan)
    monkeypatch.undo()
    assert commits[0].name == "info.json"  # info.json was rewritten, the rest not yet
    again = plan_repair(root)
    assert again.kept == 2 and not again.clean
    apply_repair(again)
    assert plan_repair(root).clean
    episodes, _, error = load_episodes(root)
    assert error is None and episodes == 2


def test_kill_harness_small_version_loses_nothing(tmp_path):
    """The README's figures come from the full run (`lerobot-cil power-cut-test --kills=50`)."""
    summary = run(
        PowerCutConfig(kills=2, episodes=3, frames=20, output_dir=str(tmp_path / "power_cut"), train_every=2)
    )
    assert summary["kills"] == 2
    assert summary["episodes_lost"] == 0 and summary["not_idempotent"] == 0, summary
    assert summary["trained"] in ("1 of 1", "0 of 0")


SECOND_SAVE = {8: "data", 9: "metadata", 10: "info.json", 11: "stats"}
FIRST_SAVE_METADATA = 5


# Each distinct state a kill can leave (after commit n is before commit n + 1). The default run
# keeps the two that differ most: files committed without info.json (the repair's orphans), and
# info.json committed before the stats.
SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    ("commit", "when"),
    [
        pytest.param(8, "before", marks=SLOW),
        pytest.param(8, "after", marks=SLOW),
        (9, "after"),
        (10, "after"),
        pytest.param(11, "after", marks=SLOW),
    ],
)
def test_a_kill_at_each_step_of_a_save_leaves_a_loadable_dataset(tmp_path, commit, when):
    root = tmp_path / "dataset"
    command = collect_command(root, 3, frames=10)
    command = [sys.executable, "-c", KILL_AT_COMMIT, *command[3:], "--cameras=center"]
    env = {**ENV, "KILL_AT": str(commit), "KILL_WHEN": when}
    result = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=300, start_new_session=True
    )
    assert result.returncode == -9, result.stderr[-3000:]  # it died where it was told to
    visible = 2 if commit > 10 or (commit == 10 and when == "after") else 1  # info.json commits it
    episodes, lengths, error = load_episodes(root)
    assert error is None and episodes == visible and lengths == [10] * visible, (SECOND_SAVE[commit], error)
    plan = plan_repair(root)
    if not plan.clean:
        apply_repair(plan)
    episodes, lengths, error = load_episodes(root)
    assert error is None and episodes >= visible and lengths == [10] * episodes
    assert plan_repair(root).clean


def test_a_kill_between_the_first_episodes_metadata_and_info_keeps_a_dataset_that_trains(tmp_path):
    """The repair keeps an episode whose save had not returned; info.json then said 0 tasks, and
    stock LeRobot loads no task table for that: the repair counts the tasks again."""
    root = tmp_path / "dataset"
    command = [
        sys.executable,
        "-c",
        KILL_AT_COMMIT,
        *collect_command(root, 3, frames=10)[3:],
        "--cameras=center",
    ]
    env = {**ENV, "KILL_AT": str(FIRST_SAVE_METADATA), "KILL_WHEN": "after"}
    result = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=300, start_new_session=True
    )
    assert result.returncode == -9, result.stderr[-3000:]
    assert json.loads((root / "meta/info.json").read_text())["total_tasks"] == 0
    apply_repair(plan_repair(root))
    assert json.loads((root / "meta/info.json").read_text())["total_tasks"] == 1
    episodes, lengths, error = load_episodes(root)  # reads frames, which needs the task table
    assert error is None and episodes == 1 and lengths == [10]


def test_repair_of_a_stock_dataset_cuts_a_shared_file_and_keeps_the_original(tmp_path):
    """Stock LeRobot packs episodes into one file: an episode without its metadata row (its
    file lost it) is cut off the data file, whose original goes aside, not away."""
    import pyarrow.parquet as pq

    root = tmp_path / "dataset"
    env = {**ENV, DURABLE_ENV: "0"}
    subprocess.run(collect_command(root, 3, frames=20), env=env, check=True, capture_output=True, timeout=300)
    (meta,) = sorted((root / "meta/episodes").glob("*/*.parquet"))
    table = pq.read_table(meta)
    pq.write_table(table.slice(0, 2), meta)
    assert plan_repair(root).truncate  # the one data file holds episode 2's rows too
    dropped = apply_repair(plan_repair(root))
    episodes, lengths, error = load_episodes(root)
    assert error is None and episodes == 2 and lengths == [20, 20]
    (original,) = sorted(dropped.rglob("data/*/*.parquet"))
    assert pq.read_metadata(original).num_rows == 60  # all three episodes' rows, as they were
    assert plan_repair(root).clean


def test_repair_on_a_mount_point_and_on_read_only_media(finished, tmp_path):
    """The dataset is the root of its own disk (a USB stick): dropped files cross to the disk the
    sibling folder is on. Read-only media are refused with what to do."""
    with tmpfs(tmp_path / "stick") as disk:
        shutil.copytree(finished, disk, dirs_exist_ok=True)
        sorted((disk / "videos/observation.images.right").glob("*/*.mp4"))[3].unlink()
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        with pytest.raises(RepairError, match="read-only media: remount it read-write"):
            apply_repair(plan_repair(disk))
        subprocess.run(["mount", "-o", "remount,rw", str(disk)], check=True)
        dropped = apply_repair(plan_repair(disk))
        assert dropped.parent == tmp_path / "stick.dropped" and any(dropped.rglob("*.parquet"))
        episodes, _, error = load_episodes(disk)
        assert error is None and episodes == 3
