"""Which plants a run must do: a plant is done when its DONE.json carries the hash of what it would run now.

The hash covers everything that decides a plant's outputs (its row's data, prompts and masks, the
steps and their arguments), and files by content (prompts) or size and modification time (captures,
datasets, the YOLO model), so editing a plant's prompts redoes that plant alone, a new `train_args`
redoes every plant, and metadata, cluster, resources and retries redo none.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

from ipens_plugin.trial.config import PlantSteps
from ipens_plugin.trial.manifest import Plant

DONE_FILE = "DONE.json"
PLANTS_DIR = "plants"


def _signature(path: Optional[Path]) -> Optional[List[object]]:
    """Size and modification time of a file, or of a dataset's transforms.json / an image folder's newest file."""
    if path is None:
        return None
    path = Path(path)
    if path.is_dir():
        transforms = path / "transforms.json"
        if transforms.is_file():
            return [str(path), transforms.stat().st_size, transforms.stat().st_mtime_ns]
        stats = [p.stat() for p in path.iterdir() if p.is_file()]
        return [str(path), len(stats), max((s.st_mtime_ns for s in stats), default=0)]
    if path.is_file():
        return [str(path), path.stat().st_size, path.stat().st_mtime_ns]
    return [str(path), None]


def plant_hash(plant: Plant, steps: PlantSteps) -> str:
    """The hash of what decides this plant's outputs (16 hex digits)."""
    prompts = None if plant.prompts is None else [str(plant.prompts), hashlib.sha256(Path(plant.prompts).read_bytes()).hexdigest()]
    inputs = {
        "data": _signature(plant.data),
        "prompts": prompts,
        "masks_dir": None if plant.masks_dir is None else str(plant.masks_dir),
        "steps": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(steps).items()},
        "autoprompt_model": _signature(steps.autoprompt_model) if plant.prompts is None else None,
    }
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def read_done(plant_dir: Path) -> Optional[Dict[str, object]]:
    """A plant folder's DONE.json, or None when the folder is absent or incomplete."""
    try:
        return json.loads((Path(plant_dir) / DONE_FILE).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


@dataclass
class PlantState:
    plant: Plant
    config_hash: str
    state: str
    """"done" (DONE.json matches), "stale" (done under other settings) or "pending" (never done)."""


def plan(plants: List[Plant], steps: PlantSteps, output: Path) -> List[PlantState]:
    """Each plant's state under the current settings."""
    states = []
    for plant in plants:
        wanted = plant_hash(plant, steps)
        done = read_done(Path(output) / PLANTS_DIR / plant.plant_id)
        state = "pending" if done is None else ("done" if done.get("config_hash") == wanted else "stale")
        states.append(PlantState(plant, wanted, state))
    return states
