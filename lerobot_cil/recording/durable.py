"""Every episode whose save returned is on disk, whatever happens next.

LeRobot 0.6 keeps a dataset's parquet writers open for the whole session and writes their footers
only in `finalize()`, so a recording killed before then leaves files nothing can open, and every
episode of the session with them. `install()` changes how stock `LeRobotDataset` saves an episode,
not where: the layout stays LeRobot's v3, so the hub and every stock tool read it unchanged.

- Each saved episode closes its data and metadata files; the next episode opens the next file, the
  way a resumed recording does (one data, one metadata and one video file per camera per episode).
- Files are written under a `.partial` name that no LeRobot glob matches, fsynced, then renamed.
- `info.json` is written last, atomically: stock readers take the dataset's length from it, so an
  episode becomes visible only once everything it points to is complete.
- A save that fails on storage (disk full, read-only media) raises `RecordingStorageError` naming
  what is still intact; `finalize()` then cannot fail, so `lerobot-record` goes on to disconnect the
  robot (neutral, overrides released).
- `LeRobotDataset.resume` refuses a dataset left by a crash and names `lerobot-cil repair-dataset`.

Installed by the `traxxas` robot and by `lerobot-cil collect`; call `install()` to make any other
recording process durable. It is idempotent.
"""

from __future__ import annotations

import errno
import functools
import logging
import os
import time
import types
from pathlib import Path
from typing import Any

from lerobot_cil.recording import atomic
from lerobot_cil.recording.repair import plan_repair

logger = logging.getLogger(__name__)

# Off switch, to measure stock LeRobot beside it (`power-cut-test --durable=false`).
DURABLE_ENV = "LEROBOT_CIL_DURABLE"
# Where each save that returned appends "<episode> <total frames> <seconds the save took>": the
# ground truth a kill test checks, and what a save costs.
SAVE_JOURNAL_ENV = "LEROBOT_CIL_SAVE_JOURNAL"
REPAIR_HINT = "lerobot-cil repair-dataset --dataset.root={root}"
_INSTALLED = False


class RecordingStorageError(OSError):
    """An episode could not be saved because of the storage; the ones saved before are intact."""


class DatasetNeedsRepair(RuntimeError):
    """A dataset left by an interrupted recording: repair it before recording more into it."""


def _atomic_parquet_writer_class() -> type:
    import pyarrow.parquet as pq

    class AtomicParquetWriter(pq.ParquetWriter):
        """A ParquetWriter that writes `where.partial` and renames it to `where` on close."""

        def __init__(self, where: str | Path, schema: Any, **kwargs: Any) -> None:
            self.final_path = Path(where)
            super().__init__(str(atomic.partial_path(self.final_path)), schema, **kwargs)

        def close(self) -> None:
            was_open = self.is_open
            super().close()
            if was_open:
                atomic.commit_file(atomic.partial_path(self.final_path), self.final_path)

    return AtomicParquetWriter


def _parquet_module_with(writer_class: type) -> types.ModuleType:
    """`pyarrow.parquet` as LeRobot's writer modules see it, with `ParquetWriter` replaced."""
    import pyarrow.parquet as pq

    module = types.ModuleType("pyarrow.parquet (durable)")
    module.__dict__.update(pq.__dict__)
    module.ParquetWriter = writer_class
    return module


def storage_problem(root: Path, exc: BaseException) -> int | None:
    """The errno of why the storage under `root` cannot take a save (None if it can, as far as
    it tells)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO):
        return exc.errno
    try:
        fs = os.statvfs(root)
    except OSError as stat_error:
        return stat_error.errno  # the dataset's folder is gone (media pulled out)
    if fs.f_flag & os.ST_RDONLY:
        return errno.EROFS
    if fs.f_bavail * fs.f_frsize < 1 << 20:
        return errno.ENOSPC
    return None


def install() -> None:
    """Make every `LeRobotDataset` this process records durable (see the module docstring)."""
    global _INSTALLED
    if _INSTALLED:
        return
    import datasets
    import pyarrow.parquet as pq
    from lerobot.datasets import dataset_metadata, dataset_writer, io_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH

    Writer = dataset_writer.DatasetWriter
    Meta = dataset_metadata.LeRobotDatasetMetadata
    if os.environ.get(DURABLE_ENV, "1") == "0":
        logger.warning("%s=0: recording with stock LeRobot's writers, which a kill can lose", DURABLE_ENV)
        stock_save = Writer.save_episode

        def journalled_save(self: Any, *args: Any, **kwargs: Any) -> None:
            saved, started = self._meta.total_episodes, time.perf_counter()
            stock_save(self, *args, **kwargs)
            journal_save(saved, self._meta.total_frames, time.perf_counter() - started)

        Writer.save_episode = journalled_save
        _INSTALLED = True
        return

    parquet = _parquet_module_with(_atomic_parquet_writer_class())
    dataset_writer.pq = parquet
    dataset_metadata.pq = parquet
    io_utils.write_json = atomic.write_json_atomic  # write_info and write_stats look it up there
    dataset_metadata.write_tasks = lambda tasks, root: atomic.write_parquet_atomic(
        tasks, Path(root) / DEFAULT_TASKS_PATH
    )

    writer_init = Writer.__init__

    @functools.wraps(writer_init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        writer_init(self, *args, **kwargs)
        if self._batch_encoding_size > 1:
            logger.warning(
                "video_encoding_batch_size=%d set to 1: an episode is durable only once its videos "
                "are encoded, so each save encodes its own",
                self._batch_encoding_size,
            )
            self._batch_encoding_size = 1

    save_data = Writer._save_episode_data

    @functools.wraps(save_data)
    def _save_episode_data(self: Any, episode_buffer: dict) -> dict:
        metadata = save_data(self, episode_buffer)
        self.close_writer()  # the episode's data file is complete on disk
        self._latest_episode = None  # so the next episode opens the next file, as on resume
        return metadata

    save_video = Writer._save_episode_video

    @functools.wraps(save_video)
    def _save_episode_video(self: Any, video_key: str, episode_index: int, *args: Any, **kwargs: Any) -> dict:
        metadata = save_video(self, video_key, episode_index, *args, **kwargs)
        path = self._root / self._meta.video_path.format(
            video_key=video_key,
            chunk_index=metadata[f"videos/{video_key}/chunk_index"],
            file_index=metadata[f"videos/{video_key}/file_index"],
        )
        atomic.fsync_path(path)
        atomic.fsync_path(path.parent)
        return metadata

    save_episode = Writer.save_episode

    @functools.wraps(save_episode)
    def durable_save_episode(
        self: Any, episode_data: dict | None = None, parallel_encoding: bool = True
    ) -> None:
        saved, started = self._meta.total_episodes, time.perf_counter()
        try:
            # Cameras encoded one after another, never in a process pool: a pool's workers outlive
            # a killed recorder (blocked for good, ~570 MB each), and on 2 cores the pool measured
            # 3-4x slower per save than encoding in-process.
            save_episode(self, episode_data, parallel_encoding=False)
        except Exception as exc:
            # A full or read-only disk shows up in many guises (a truncated PNG the image writer
            # could only log, an encoder error): ask the storage itself.
            code = storage_problem(Path(self._root), exc)
            if code is None:
                raise
            raise RecordingStorageError(
                code,
                f"could not save episode {saved} to {self._root}: {os.strerror(code)}. "
                f"The {saved} episode(s) saved before are intact. Free space or remount the media "
                f"read-write, then `{REPAIR_HINT.format(root=self._root)}` before --resume=true",
            ) from exc
        journal_save(saved, self._meta.total_frames, time.perf_counter() - started)

    finalize = Writer.finalize

    @functools.wraps(finalize)
    def durable_finalize(self: Any) -> None:
        # Every saved episode is already closed on disk: a storage error here loses nothing, and
        # must not stop lerobot-record's `finally` from disconnecting the robot.
        try:
            finalize(self)
        except OSError as exc:
            self._finalized = True
            logger.error(
                "closing the dataset at %s failed (%s); the saved episodes are intact", self._root, exc
            )

    save_metadata = Meta._save_episode_metadata

    @functools.wraps(save_metadata)
    def _save_episode_metadata(self: Any, episode_dict: dict) -> None:
        save_metadata(self, episode_dict)
        self._close_writer()  # flush the one buffered row: the episode's metadata file is complete
        row = self.latest_episode
        path = self.root / DEFAULT_EPISODES_PATH.format(
            chunk_index=row["meta/episodes/chunk_index"][0], file_index=row["meta/episodes/file_index"][0]
        )
        table = pq.read_table(path)
        table = table.select([name for name in table.column_names if not name.startswith("stats/")])
        committed = datasets.Dataset(table)
        if self.episodes is not None and len(self.episodes) > 0:
            committed = datasets.concatenate_datasets([self.episodes, committed.cast(self.episodes.features)])
        self.episodes = committed
        self.latest_episode = None  # the next episode's metadata goes to the next file

    resume = LeRobotDataset.resume.__func__

    @functools.wraps(resume)
    def durable_resume(cls: type, repo_id: str, root: str | Path | None = None, *args: Any, **kwargs: Any):
        if root is not None and Path(root).is_dir():
            refuse_unrepaired(Path(root))
        return resume(cls, repo_id, root, *args, **kwargs)

    Writer.__init__ = __init__
    Writer._save_episode_data = _save_episode_data
    Writer._save_episode_video = _save_episode_video
    Writer.save_episode = durable_save_episode
    Writer.finalize = durable_finalize
    Meta._save_episode_metadata = _save_episode_metadata
    LeRobotDataset.resume = classmethod(durable_resume)
    _INSTALLED = True


def journal_save(episode: int, total_frames: int, seconds: float) -> None:
    """Note a save that returned, where $LEROBOT_CIL_SAVE_JOURNAL says (the kill test reads it)."""
    path = os.environ.get(SAVE_JOURNAL_ENV)
    if path:
        with open(path, "a") as f:
            f.write(f"{episode} {total_frames} {seconds:.4f}\n")


def refuse_unrepaired(root: Path) -> None:
    """Raise `DatasetNeedsRepair` if `root` holds what an interrupted recording leaves."""
    plan = plan_repair(root)
    if not plan.clean:
        raise DatasetNeedsRepair(
            f"{root} was left by an interrupted recording ({plan.summary()}); resuming would "
            f"number past a gap or mix in a lost episode. Run `{REPAIR_HINT.format(root=root)}` first"
        )
