"""docs/cli.md is generated from the code (scripts/cli_reference.py) and kept up to date."""

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "cli_reference.py"


def test_docs_cli_md_lists_every_subcommand_and_flag_as_the_code_parses_them():
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    text = (SCRIPT.parent.parent / "docs" / "cli.md").read_text()
    from lerobot_cil.cli import SUBCOMMANDS

    assert all(f"## `lerobot-cil {name}`" in text for name in SUBCOMMANDS)
    assert "| `--dataset.root` |" in text and "| `--episodes` | `10` |" in text
