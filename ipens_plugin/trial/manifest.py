"""The trial manifest: one CSV row per plant, checked before any plant runs.

Known columns: `plant_id` (unique, letters, digits, `.`, `_`, `-`: it names a folder), `data` (a
nerfstudio dataset folder or a capture `ipens-rig process` takes), `prompts` (a prompts file, or
empty for `ipens-autoprompt`) and optional `masks_dir` (label PNGs of another tool, docs/formats.md
§3). Every other column (genotype, treatment, replicate, date...) is metadata, copied into every
output row. Relative paths are relative to the manifest's folder.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

from ipens_plugin.trial.config import TrialConfigError

KNOWN_COLUMNS = ("plant_id", "data", "prompts", "masks_dir")
_PLANT_ID = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]*$")


@dataclass
class Plant:
    """One manifest row: what the plant's steps read, and the metadata its output rows carry."""

    plant_id: str
    data: Path
    prompts: Optional[Path] = None
    masks_dir: Optional[Path] = None
    metadata: Dict[str, str] = field(default_factory=dict)


@dataclass
class Manifest:
    plants: List[Plant]
    metadata_columns: List[str]
    """In the manifest's own order: the first columns of every trial table."""


def read_manifest(path: Path, have_autoprompt_model: bool) -> Manifest:
    """Read and check the manifest; every problem is reported at once, before any work starts."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            columns = [c.strip() for c in (reader.fieldnames or [])]
            rows = [{(k or "").strip(): (v or "").strip() for k, v in row.items()} for row in reader]
    except FileNotFoundError as err:
        raise TrialConfigError(f"manifest {path} not found") from err
    missing = [c for c in ("plant_id", "data") if c not in columns]
    if missing:
        raise TrialConfigError(f"manifest {path}: missing column(s) {missing} (has {columns})")
    base = path.resolve().parent
    problems: List[str] = []
    plants: List[Plant] = []
    seen: Dict[str, int] = {}
    metadata_columns = [c for c in columns if c not in KNOWN_COLUMNS]

    def resolve(value: str) -> Optional[Path]:
        return None if not value else (Path(value) if Path(value).is_absolute() else base / value)

    for line, row in enumerate(rows, start=2):
        plant_id = row.get("plant_id", "")
        where = f"line {line}"
        if not _PLANT_ID.match(plant_id):
            problems.append(f"{where}: plant_id {plant_id!r} must be letters, digits, '.', '_' or '-' (no spaces)")
        elif plant_id in seen:
            problems.append(f"{where}: plant_id {plant_id!r} repeats line {seen[plant_id]}")
        seen.setdefault(plant_id, line)
        data, prompts, masks_dir = resolve(row.get("data", "")), resolve(row.get("prompts", "")), resolve(row.get("masks_dir", ""))
        if data is None:
            problems.append(f"{where}: plant {plant_id!r} has no data")
        elif not data.exists():
            problems.append(f"{where}: plant {plant_id!r}: data {data} not found")
        if prompts is not None and not prompts.is_file():
            problems.append(f"{where}: plant {plant_id!r}: prompts {prompts} not found")
        if prompts is None and not have_autoprompt_model:
            problems.append(f"{where}: plant {plant_id!r} has no prompts and the trial names no steps.autoprompt_model")
        if masks_dir is not None and not masks_dir.is_dir():
            problems.append(f"{where}: plant {plant_id!r}: masks_dir {masks_dir} not found")
        metadata = {c: row.get(c, "") for c in metadata_columns}
        plants.append(Plant(plant_id, data or base, prompts, masks_dir, metadata))
    if not rows:
        problems.append("no plants")
    if problems:
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        raise TrialConfigError(f"manifest {path}: {shown}")
    return Manifest(plants, metadata_columns)
