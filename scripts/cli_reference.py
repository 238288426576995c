"""docs/cli.md from the code: every `lerobot-cil` subcommand with its flags and their defaults.

    .venv/bin/python scripts/cli_reference.py           # rewrite docs/cli.md
    .venv/bin/python scripts/cli_reference.py --check   # exit 1 if docs/cli.md is out of date

Each subcommand's `main` is run until it builds its parser (argparse) or names its config class
(draccus), and stopped there: what is listed is exactly what the command parses.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
import typing
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parent.parent
OUTPUT = ROOT / "docs" / "cli.md"


class _Parsed(Exception):
    """Raised in place of parsing, carrying what would have parsed."""

    def __init__(self, what: object):
        self.what = what


def _capture_argparse(self: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
    raise _Parsed(self)


def _capture_draccus(*args: object, config_class: type | None = None, **kwargs: object) -> None:
    raise _Parsed(config_class)


def parser_of(module_name: str) -> object:
    module = importlib.import_module(module_name)
    with (
        mock.patch.object(argparse.ArgumentParser, "parse_args", _capture_argparse),
        mock.patch.object(argparse.ArgumentParser, "parse_known_args", _capture_argparse),
        mock.patch("draccus.parse", _capture_draccus),
    ):
        try:
            module.main([])
        except _Parsed as parsed:
            return parsed.what
    raise RuntimeError(f"{module_name}.main never built a parser")


def _show(value: object) -> str:
    if value is None or value == "":
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return str(value)


def argparse_rows(parser: argparse.ArgumentParser) -> list[tuple[str, str, str]]:
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        flag = max(action.option_strings, key=len)
        default = "(required)" if action.required else _show(action.default)
        what = (action.help or "").replace("%(default)s", _show(action.default))
        if action.choices is not None:
            what = f"{what} (one of: {', '.join(str(c) for c in action.choices)})".strip()
        rows.append((flag, default, what))
    return rows


def draccus_rows(config: type, prefix: str = "") -> list[tuple[str, str, str]]:
    rows = []
    hints = typing.get_type_hints(config)
    for field in dataclasses.fields(config):
        kind = hints.get(field.name, field.type)
        if field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        else:
            default = None
        if dataclasses.is_dataclass(default) or (isinstance(kind, type) and dataclasses.is_dataclass(kind)):
            choice = getattr(default, "type", None)  # a registered choice (--robot.type=traxxas)
            if isinstance(choice, str):
                rows.append((f"--{prefix}{field.name}.type", choice, "registered type"))
            rows += draccus_rows(
                type(default) if dataclasses.is_dataclass(default) else kind, f"{prefix}{field.name}."
            )
            continue
        if isinstance(default, dict) and any(dataclasses.is_dataclass(v) for v in default.values()):
            default = "{" + ", ".join(default) + "} (see the config class)"
        name = getattr(kind, "__name__", str(kind)).replace("typing.", "")
        rows.append((f"--{prefix}{field.name}", _show(default), name))
    return rows


def reference() -> str:
    from lerobot_cil.cli import SUBCOMMANDS

    lines = [
        "# `lerobot-cil` command reference",
        "",
        "Generated from the code by `scripts/cli_reference.py`; a test fails when it is out of date.",
        "Run `lerobot-cil <subcommand> --help` for the same on the command line.",
        "",
    ]
    for name, (module_name, description) in SUBCOMMANDS.items():
        parsed = parser_of(module_name)
        if isinstance(parsed, argparse.ArgumentParser):
            rows, style = argparse_rows(parsed), "argparse"
        else:
            rows, style = draccus_rows(parsed), "draccus"  # type: ignore[arg-type]
        lines += [f"## `lerobot-cil {name}`", "", f"{description[0].upper()}{description[1:]}.", ""]
        lines += [f"| flag | default | {'what' if style == 'argparse' else 'type'} |", "|---|---|---|"]
        lines += [
            f"| `{flag}` | {f'`{default}`' if default else ''} | {what.replace('|', '/')} |"
            for flag, default, what in rows
        ]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    text = reference()
    if "--check" in argv:
        if not OUTPUT.exists() or OUTPUT.read_text() != text:
            print(
                f"{OUTPUT} is out of date: run `.venv/bin/python scripts/cli_reference.py`", file=sys.stderr
            )
            return 1
        return 0
    OUTPUT.parent.mkdir(exist_ok=True)
    OUTPUT.write_text(text)
    print(f"wrote {OUTPUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
