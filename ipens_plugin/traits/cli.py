"""`ipens-traits INSTANCES --output traits.csv`: the trait table (CONTRACTS §5) of a labelled cloud.

INSTANCES is an instances.ply (labels and units from the instances.json beside it), an export
folder, a folder of per-instance `<id>_<label>.ply` files, or a CloudCompare-style PLY whose
scalar field (`scalar_instance`, `instance`, `label`, ...) holds instance ids.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import tyro
from tqdm import tqdm

from ipens_plugin.formats.instances import PlyError, read_labelled_cloud
from ipens_plugin.formats.traits_csv import traits_csv_text, write_traits_csv
from ipens_plugin.traits.table import compute_traits


@dataclass
class TraitsArgs:
    """Compute organ traits (volume, area, length, width) per instance of a labelled point cloud."""

    instances: tyro.conf.Positional[Path]
    """instances.ply, an export folder, a folder of <id>_<label>.ply files, or a CloudCompare PLY."""
    output: Path = Path("traits.csv")
    """CSV to write (refused if it exists, unless --overwrite)."""
    overwrite: bool = False
    units: Optional[str] = None
    """Override the units (default: from instances.json, else 'unit')."""
    voxel_cm: Optional[float] = None
    """Override every organ's voxel edge (cm; converted to the dataset units)."""
    quiet: bool = False
    """No progress bar and no table on stdout."""


def traits_rows(points: np.ndarray, instance: np.ndarray, labels_by_id: Dict[int, str], units: str,
                voxel_cm: Optional[float] = None, progress: bool = True) -> List[Dict[str, object]]:
    """One row per target id (those in labels_by_id and those present in `instance`, 0 excluded)."""
    ids = sorted(set(int(i) for i in labels_by_id) | set(int(i) for i in np.unique(instance) if i > 0))
    rows = []
    for tid in tqdm(ids, desc="ipens-traits", unit="instance", disable=not progress, file=sys.stderr):
        rows.append(compute_traits(points[instance == tid], labels_by_id.get(tid, "unknown"), units, tid, voxel_cm))
    return rows


def run(args: TraitsArgs) -> int:
    if args.output.exists() and not args.overwrite:
        raise FileExistsError(f"{args.output} exists; pass --overwrite to replace it")
    cloud = read_labelled_cloud(args.instances)
    units = args.units or cloud.units
    rows = traits_rows(cloud.points, cloud.instance, cloud.labels_by_id, units, args.voxel_cm, not args.quiet)
    if not rows:
        raise ValueError(f"{args.instances}: no instances (every point has instance 0)")
    write_traits_csv(args.output, rows)
    if not args.quiet:
        print(traits_csv_text(rows), end="")
        print(f"ipens-traits: wrote {len(rows)} rows to {args.output}", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = tyro.cli(TraitsArgs, args=argv, description=__doc__)
    try:
        return run(args)
    except (PlyError, FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"ipens-traits: error: {err}", file=sys.stderr)
        return 2


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
