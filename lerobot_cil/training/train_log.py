"""The training curve in a `lerobot-train` log: what `reproduce` shows while a row trains and what
its report plots afterwards.

lerobot-train logs `step:1K smpl:32K ... loss:0.123` every `log_freq` steps, with the step and
sample counts rounded by `format_big_number` (every step from 1,000 to 1,499 reads `1K`). The
exact step of a loss line is recovered from its place in the log: one run logs steps that are
consecutive multiples of its `log_freq`, so a run is fixed by its first logged step, found from
(in this order) the line `reproduce` writes before each run (`run_marker`), lerobot-train's
exact `Checkpoint policy after step N` lines, a fresh run's `'resume': False` (it starts at 0) or,
failing those, the rounded values themselves; every step found is checked against the rounded
value printed with it. A resumed run appends to the same log and starts again after the step of
the checkpoint it resumed, so its steps may repeat the end of the run before.
"""

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

_LOSS_LINE = re.compile(r"step:(\S+)\s.*?(?<![\w.])loss:([-+0-9.eE]+|nan|inf)")
_NUMBER = re.compile(r"([0-9.]+)([KMB]?)")
_SUFFIX = {"": 1, "K": 1e3, "M": 1e6, "B": 1e9}
_MARKER = re.compile(r"\[lerobot-cil\] lerobot-train starts after step (\d+), log_freq (\d+)")
_CHECKPOINT = re.compile(r"Checkpoint policy after step (\d+)")
_LOG_FREQ = re.compile(r"'log_freq': (\d+)")  # in the config lerobot-train prints first
_RESUME = re.compile(r"'resume': (True|False)")


def run_marker(after_step: int, log_freq: int) -> str:
    """The line written into a log before a lerobot-train run's own output: where it starts."""
    return f"[lerobot-cil] lerobot-train starts after step {after_step}, log_freq {log_freq}"


def next_logged_step(step: int, log_freq: int) -> int:
    """The first step after `step` that lerobot-train logs (it logs when step % log_freq == 0)."""
    return (step // log_freq + 1) * log_freq


def _printed(text: str) -> tuple[float, float] | None:
    """(value, unit) of a number as `format_big_number` prints it: `12K` is (12000, 1000)."""
    number = _NUMBER.fullmatch(text)
    if number is None:
        return None
    unit = _SUFFIX[number.group(2)]
    return float(number.group(1)) * unit, unit


def parse_loss_line(line: str) -> tuple[int, float] | None:
    """(step as printed, rounded above 999, loss) from one of lerobot-train's
    `step:1K smpl:... loss:0.123 ...` log lines."""
    match = _LOSS_LINE.search(line)
    if match is None:
        return None
    printed = _printed(match.group(1))
    return None if printed is None else (int(printed[0]), float(match.group(2)))


@dataclass
class _Run:
    """The loss lines of one lerobot-train run in a log, and what the log says about its steps."""

    after_step: int | None = None  # from the marker: the run's first logged step follows it
    log_freq: int | None = None
    resume: bool | None = None
    has_config: bool = False
    printed: list[str] = field(default_factory=list)  # each loss line's step as printed
    losses: list[float] = field(default_factory=list)
    anchors: list[tuple[int, int]] = field(default_factory=list)  # (loss lines before it, checkpoint step)

    def first_step_candidates(self, log_freq: int, previous_last: int) -> list[int]:
        """Possible steps of the first loss line, most likely first."""
        if self.after_step is not None:
            return [next_logged_step(self.after_step, log_freq)]
        for before, step in self.anchors:
            # The checkpoint comes after the step's own log line: the last line before it is
            # the last multiple of log_freq up to `step`.
            last = step // log_freq * log_freq
            return [last - (before - 1) * log_freq if before else next_logged_step(step, log_freq)]
        if self.resume is False:
            return [log_freq]
        # A resumed run without a marker: every multiple of log_freq that prints as its first line
        # did; it resumed from a checkpoint no later than where the log left off, so the latest
        # of those up to there first.
        value, unit = _printed(self.printed[0]) or (0.0, 1.0)
        low, high = math.ceil((value - unit / 2) / log_freq), math.floor((value + unit / 2) / log_freq)
        steps = [k * log_freq for k in range(max(1, low), high + 1)]
        limit = previous_last + log_freq
        return [s for s in reversed(steps) if s <= limit] + [s for s in steps if s > limit]


def _infer_log_freq(printed: list[str]) -> int | None:
    """The spacing of the first two loss lines, when they are below 1,000 (printed exactly)."""
    exact = [int(t) for t in printed[:2] if t.isdigit()]
    return exact[1] - exact[0] if len(exact) == 2 and exact[1] > exact[0] else None


def _exact_steps(run: _Run, log_freq: int | None, previous_last: int) -> list[int]:
    from lerobot.utils.utils import format_big_number  # how lerobot-train printed them

    freq = run.log_freq or log_freq or _infer_log_freq(run.printed)
    if freq:
        for first in run.first_step_candidates(freq, previous_last):
            steps = [first + k * freq for k in range(len(run.printed))]
            if all(format_big_number(s) == t for s, t in zip(steps, run.printed, strict=True)):
                return steps
    # Nothing fits (a line lost, another format): the printed values, rounded as they are.
    return [int((_printed(t) or (0.0, 1.0))[0]) for t in run.printed]


def _runs(lines: list[str]) -> list[_Run]:
    runs = [_Run()]
    for line in lines:
        run = runs[-1]
        if marker := _MARKER.search(line):
            runs.append(_Run(after_step=int(marker.group(1)), log_freq=int(marker.group(2))))
            continue
        if freq := _LOG_FREQ.search(line):
            # A config printed after loss lines or after another config: a new run in the log.
            if run.printed or run.has_config:
                runs.append(run := _Run())
            run.has_config = True
            run.log_freq = run.log_freq or int(freq.group(1))
        if resume := _RESUME.search(line):
            run.resume = resume.group(1) == "True"
        if checkpoint := _CHECKPOINT.search(line):
            run.anchors.append((len(run.printed), int(checkpoint.group(1))))
        match = _LOSS_LINE.search(line)
        if match is not None and _printed(match.group(1)) is not None:
            run.printed.append(match.group(1))
            run.losses.append(float(match.group(2)))
    return [r for r in runs if r.printed]


def training_curve(logfile: Path, log_freq: int | None = None) -> list[tuple[int, float]]:
    """(exact step, loss) of every loss line of a lerobot-train log, in the log's order (a
    resumed run's steps may repeat the end of the run before it). `log_freq`: for a log that
    does not say it (lerobot-train prints it with its config; `reproduce` in its marker)."""
    if not logfile.exists():
        return []
    curve: list[tuple[int, float]] = []
    for run in _runs(logfile.read_text().splitlines()):
        steps = _exact_steps(run, log_freq, curve[-1][0] if curve else 0)
        curve += zip(steps, run.losses, strict=True)
    return curve
