"""The training curve in a `lerobot-train` log: what `reproduce` shows while a row trains and what
its report plots afterwards."""

import re
from pathlib import Path

_LOSS_LINE = re.compile(r"step:(\S+)\s.*?(?<![\w.])loss:([-+0-9.eE]+|nan|inf)")
_SUFFIX = {"": 1, "K": 1e3, "M": 1e6, "B": 1e9}


def parse_loss_line(line: str) -> tuple[int, float] | None:
    """(step, loss) from one of lerobot-train's `step:1K smpl:... loss:0.123 ...` log lines."""
    match = _LOSS_LINE.search(line)
    if match is None:
        return None
    number = re.fullmatch(r"([0-9.]+)([KMB]?)", match.group(1))
    if number is None:
        return None
    # lerobot prints big numbers rounded (`12K`): good enough for a curve.
    return int(float(number.group(1)) * _SUFFIX[number.group(2)]), float(match.group(2))


def training_curve(logfile: Path) -> list[tuple[int, float]]:
    if not logfile.exists():
        return []
    points = [parse_loss_line(line) for line in logfile.read_text().splitlines()]
    return [p for p in points if p is not None]
