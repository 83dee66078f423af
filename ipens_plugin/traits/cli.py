"""`ipens-traits INSTANCES --output traits.csv`: the trait table (docs/formats.md §5) of a labelled cloud.

INSTANCES is an instances.ply (labels and units from the instances.json beside it), an export
folder, a folder of per-instance `<id>_<label>.ply` files, or a CloudCompare-style PLY whose
scalar field (`scalar_instance`, `instance`, `label`, ...) holds instance ids.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import tyro

from ipens_plugin.cli import run_command
from ipens_plugin.formats.instances import PlyError
from ipens_plugin.formats.traits_csv import traits_csv_text
from ipens_plugin.traits.table import write_trait_table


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


def run(args: TraitsArgs) -> int:
    rows = write_trait_table(args.instances, args.output, args.units, args.voxel_cm, args.overwrite, not args.quiet)
    if not args.quiet:
        print(traits_csv_text(rows), end="")
        print(f"ipens-traits: wrote {len(rows)} rows to {args.output}", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    errors = (PlyError, FileExistsError, FileNotFoundError, ValueError)
    return run_command("ipens-traits", TraitsArgs, run, errors, argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
