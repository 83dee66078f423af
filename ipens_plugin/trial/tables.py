"""The trial's tables, rebuilt from the plant folders: trial_traits.csv and .parquet, failures.csv, the snapshot.

One row per organ: `plant_id` and the manifest's metadata columns first, then the trait table's
columns (docs/formats.md §5, `units` among them). Only plants done under the current settings
count, so a table never mixes results of different settings. The snapshot (trial.json) records
the settings and each plant's expected hash, so `ipens-trial gather` and `status` need nothing else.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from ipens_plugin.formats.atomic import atomic_path, atomic_write_text
from ipens_plugin.formats.traits_csv import COLUMNS, TEXT_COLUMNS, read_traits_csv
from ipens_plugin.trial.config import TrialConfig, TrialConfigError, config_as_dict
from ipens_plugin.trial.plan import PLANTS_DIR, PlantState, read_done

SNAPSHOT = "trial.json"
TRAITS_CSV = "trial_traits.csv"
TRAITS_PARQUET = "trial_traits.parquet"
FAILURES_CSV = "failures.csv"
FAILURE_COLUMNS = ["plant_id", "attempts", "error", "log"]


def write_snapshot(output: Path, config: TrialConfig, states: Sequence[PlantState], metadata_columns: List[str]) -> None:
    """trial.json: the settings, the metadata columns and every plant's row and expected hash."""
    plants = [{"plant_id": s.plant.plant_id, "config_hash": s.config_hash, "metadata": s.plant.metadata} for s in states]
    snapshot = {"config": config_as_dict(config), "metadata_columns": metadata_columns, "plants": plants}
    atomic_write_text(Path(output) / SNAPSHOT, json.dumps(snapshot, indent=2) + "\n")


def read_snapshot(output: Path) -> Dict[str, object]:
    try:
        return json.loads((Path(output) / SNAPSHOT).read_text())
    except FileNotFoundError as err:
        raise TrialConfigError(f"{output} is not a trial folder (no {SNAPSHOT}; `ipens-trial run` writes it)") from err


def current_plants(output: Path, snapshot: Dict[str, object]) -> List[Dict[str, object]]:
    """The snapshot's plants whose folder is done under the snapshot's settings."""
    done = []
    for plant in snapshot["plants"]:
        record = read_done(Path(output) / PLANTS_DIR / plant["plant_id"])
        if record is not None and record.get("config_hash") == plant["config_hash"]:
            done.append(plant)
    return done


def trial_rows(output: Path, snapshot: Dict[str, object]) -> List[Dict[str, object]]:
    """Every organ row of every current plant, its plant's metadata first."""
    rows = []
    for plant in current_plants(output, snapshot):
        for organ in read_traits_csv(Path(output) / PLANTS_DIR / plant["plant_id"] / "traits.csv"):
            rows.append({"plant_id": plant["plant_id"], **plant["metadata"], **{c: organ.get(c) for c in COLUMNS}})
    return rows


def _cell(value: object) -> str:
    if value is None:
        return ""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def write_trait_tables(output: Path, snapshot: Dict[str, object]) -> List[Dict[str, object]]:
    """trial_traits.csv and trial_traits.parquet (same rows, same columns); returns the rows."""
    rows = trial_rows(output, snapshot)
    columns = ["plant_id", *snapshot["metadata_columns"], *COLUMNS]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    atomic_write_text(Path(output) / TRAITS_CSV, buf.getvalue())
    metadata = {"plant_id", *snapshot["metadata_columns"]}

    def column_type(name: str) -> pa.DataType:
        if name in metadata or name in TEXT_COLUMNS:
            return pa.string()
        return pa.int64() if name == "id" else pa.float64()

    schema = pa.schema([(c, column_type(c)) for c in columns])
    table = pa.table({c: pa.array([row.get(c) for row in rows], type=schema.field(c).type) for c in columns}, schema=schema)
    with atomic_path(Path(output) / TRAITS_PARQUET) as tmp:
        pq.write_table(table, tmp)
    return rows


def write_failures(output: Path, failures: Sequence[Dict[str, object]]) -> None:
    """failures.csv: the plants that failed in the latest run and are not done since."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, FAILURE_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(failures)
    atomic_write_text(Path(output) / FAILURES_CSV, buf.getvalue())


def read_failures(output: Path) -> List[Dict[str, str]]:
    try:
        with open(Path(output) / FAILURES_CSV, newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def group_column(snapshot: Dict[str, object]) -> Optional[str]:
    """The metadata column the summary compares, if the manifest has it."""
    wanted = snapshot["config"]["group_by"]
    return wanted if wanted in snapshot["metadata_columns"] else None
