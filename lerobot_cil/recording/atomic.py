"""Files written whole or not at all: under a `.partial` name that no LeRobot glob matches,
fsynced, then renamed, and the rename fsynced. Every durable write goes through `commit_file`."""

import json
import os
from pathlib import Path
from typing import Any

PARTIAL_SUFFIX = ".partial"


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_file(partial: Path, final: Path) -> None:
    """`partial` becomes `final` in one step, its bytes and the rename both on the disk."""
    fsync_path(partial)
    os.replace(partial, final)
    fsync_path(final.parent)


def partial_path(final: Path) -> Path:
    return final.with_name(final.name + PARTIAL_SUFFIX)


def write_json_atomic(data: Any, fpath: Path) -> None:
    """LeRobot's `write_json` (same text), through a `.partial` file and a rename."""
    fpath = Path(fpath)
    fpath.parent.mkdir(exist_ok=True, parents=True)
    partial = partial_path(fpath)
    with open(partial, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=4, ensure_ascii=False)
    commit_file(partial, fpath)


def write_parquet_atomic(frame: Any, path: Path) -> None:
    """`frame.to_parquet(path)` (a pandas frame), through a `.partial` file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_path(path)
    frame.to_parquet(partial)
    commit_file(partial, path)
