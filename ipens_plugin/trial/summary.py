"""trial_summary.png: each trait's distribution per group (genotype, treatment...), because breeders compare groups.

One panel per organ class and trait that has values (grain volume, leaf area, leaf length...), a
box per group with every organ as a dot over it, so a handful of plants and a thousand read alike.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ipens_plugin.formats.atomic import atomic_path

TRAITS = ("volume", "area", "length", "width")
_POWER = {"volume": "³", "area": "²", "length": "", "width": ""}


def trait_groups(rows: Sequence[Dict[str, object]], group_by: Optional[str]) -> Dict[Tuple[str, str], Dict[str, List[float]]]:
    """{(organ label, trait): {group: values}} for every pair with at least one value."""
    panels: Dict[Tuple[str, str], Dict[str, List[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        group = str(row.get(group_by) or "?") if group_by else "all plants"
        for trait in TRAITS:
            value = row.get(trait)
            if isinstance(value, float) and np.isfinite(value):
                panels[(str(row.get("label") or "?").lower(), trait)][group].append(value)
    return {key: dict(groups) for key, groups in sorted(panels.items())}


def write_summary(path: Path, rows: Sequence[Dict[str, object]], group_by: Optional[str]) -> int:
    """Draw the picture atomically; returns the number of panels (0: a picture that says there is nothing yet)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = trait_groups(rows, group_by)
    units = next((str(r["units"]) for r in rows if r.get("units")), "unit")
    n = max(1, len(panels))
    cols = min(3, n)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4.2 * cols, 3.4 * ((n + cols - 1) // cols)),
                             squeeze=False)
    rng = np.random.default_rng(0)
    for ax, ((label, trait), groups) in zip(axes.flat, panels.items()):
        names = sorted(groups)
        ax.boxplot([groups[g] for g in names], showfliers=False)
        for i, g in enumerate(names, start=1):
            ax.plot(i + rng.uniform(-0.15, 0.15, len(groups[g])), groups[g], ".", alpha=0.5, color="tab:green")
        ax.set_xticks(range(1, len(names) + 1), [f"{g}\n(n={len(groups[g])})" for g in names])
        ax.set_title(f"{label} {trait}")
        ax.set_ylabel(f"{trait} ({units}{_POWER[trait]})")
    if not panels:
        axes.flat[0].text(0.5, 0.5, "no trait values yet", ha="center", va="center")
        axes.flat[0].set_axis_off()
    for ax in list(axes.flat)[max(1, len(panels)):]:
        ax.set_visible(False)
    fig.suptitle(f"Traits per {group_by}" if group_by else "Traits of all plants")
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return len(panels)
