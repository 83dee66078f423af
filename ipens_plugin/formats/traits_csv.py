"""The trait table, traits.csv (docs/formats.md §5): its columns, writing and reading.

One row per organ; the required columns come first, then the extras that say how each
figure was found. Empty cells are figures that could not be computed (the `note` says why).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Dict, Iterable, List

from ipens_plugin.formats.atomic import atomic_write_text

REQUIRED_COLUMNS = ["id", "label", "n_points", "units", "volume", "area", "length", "width"]
EXTRA_COLUMNS = ["confidence", "method", "area_hull", "area_repaired", "area_subdivided", "area_mesh", "width_mesh", "volume_alpha",
                 "volume_ellipsoid", "noise_sigma", "volume_voxels", "volume_hull", "length_walk", "width_max_raw",
                 "arap_energy", "alpha", "voxel_size", "n_points_used", "note"]
COLUMNS = REQUIRED_COLUMNS + EXTRA_COLUMNS
TEXT_COLUMNS = ("label", "units", "method", "note")


def _fmt(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return str(value)


def traits_csv_text(rows: Iterable[Dict[str, object]]) -> str:
    """CSV text with the docs/formats.md §5 columns first, then the extras."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_fmt(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def write_traits_csv(path, rows: Iterable[Dict[str, object]]) -> None:
    """Write the trait table atomically."""
    atomic_write_text(path, traits_csv_text(rows))


def read_traits_csv(path) -> List[Dict[str, object]]:
    """Rows of a traits.csv, numbers as floats (None where empty), id as int."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}")
        rows = []
        for r in reader:
            out: Dict[str, object] = {}
            for k, v in r.items():
                if k in TEXT_COLUMNS:
                    out[k] = v
                elif k == "id":
                    out[k] = int(v)
                else:
                    try:
                        out[k] = float(v) if v != "" else None
                    except ValueError:
                        out[k] = v
            rows.append(out)
    return rows
