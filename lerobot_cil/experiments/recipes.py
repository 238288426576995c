"""The Table 1 recipes in `recipes/`: one stock `lerobot-train --config_path=` file per row, and
`collect.json`, the `lerobot-cil collect` settings of the datasets they train on."""

import json
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def collect_specs() -> dict[str, dict]:
    """recipes/collect.json: {name: lerobot-cil collect settings}."""
    data = json.loads((RECIPES / "collect.json").read_text())
    return {d["name"]: d for d in data["datasets"]}


def recipe(row: str) -> dict:
    return json.loads((RECIPES / f"{row}.json").read_text())


def dataset_of(row: str) -> dict:
    """The collect settings of the dataset the row's recipe trains on (matched by repo_id)."""
    repo_id = recipe(row)["dataset"]["repo_id"]
    for spec in collect_specs().values():
        if spec["repo_id"] == repo_id:
            return spec
    raise ValueError(f"recipes/{row}.json trains on {repo_id}, which recipes/collect.json does not define")
