"""The one table of length units: what a dataset's `"units"` name means in centimetres and metres.

Dataset coordinates carry the unit of transforms.json's `"units"` (docs/formats.md §1).
Every size that IPENS states physically (voxel edges, cost limits, search ranges) is in
centimetres and goes through `units_per_cm`; the rig states its scale per metre.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

DEFAULT_UNITS = "unit"
"""Unit name when nothing says otherwise: the scale is arbitrary (docs/formats.md §1)."""

UNITS_PER_CM: Dict[str, float] = {
    "cm": 1.0, "centimeter": 1.0, "centimetre": 1.0, "centimeters": 1.0, "centimetres": 1.0,
    "mm": 10.0, "millimeter": 10.0, "millimetre": 10.0, "millimeters": 10.0, "millimetres": 10.0,
    "m": 0.01, "meter": 0.01, "metre": 0.01, "meters": 0.01, "metres": 0.01,
    "in": 1.0 / 2.54, "inch": 1.0 / 2.54, "inches": 1.0 / 2.54,
}


def units_per_cm(units: str) -> Tuple[float, Optional[str]]:
    """How many dataset units make a centimetre, and a note when the unit is unknown (then taken as cm)."""
    factor = UNITS_PER_CM.get(str(units).strip().lower())
    if factor is None:
        return 1.0, f"units {units!r} unknown; default sizes assume cm"
    return factor, None


def units_per_metre(units: str) -> float:
    """How many of `units` make a metre (a known unit only: the rig writes datasets in them)."""
    return 100.0 * UNITS_PER_CM[units]
