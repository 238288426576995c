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


# A row trained with more than one seed has a run per seed: the first is named as the row (its
# folders and results are those of a one-seed run), the others `<row>_seed<k>`.
SEED_SUFFIX = "_seed"


def run_names(rows: tuple[str, ...], seeds: dict[str, int]) -> tuple[str, ...]:
    """The training runs of `rows`, `seeds[row]` of each (1 if not given), row by row."""
    return tuple(f"{row}{SEED_SUFFIX}{k}" if k else row for row in rows for k in range(seeds.get(row, 1)))


def row_of(run: str) -> str:
    """The Table 1 row a training run belongs to."""
    return run.split(SEED_SUFFIX)[0]


def seed_index(run: str) -> int:
    """0 for a row's first run, k for `<row>_seed<k>`."""
    return int(run.split(SEED_SUFFIX)[1]) if SEED_SUFFIX in run else 0


def training_seed(run: str) -> int:
    """The `lerobot-train --seed` of a run: its recipe's seed plus its seed index."""
    return int(recipe(row_of(run)).get("seed", 1000)) + seed_index(run)
