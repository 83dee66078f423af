"""The `ipens-instances` and `ipens-traits` subcommands of ns-export / ipens-export.

Both load a trained IPENS run (its config.yml and checkpoint, mask grid included) through
nerfstudio's `eval_setup`, then call the library's export (`surface/export.py`) and trait
table (`traits/table.py`), which write the files of docs/formats.md §4 and §5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import tyro
from nerfstudio.utils.eval_utils import eval_setup
from nerfstudio.utils.rich_utils import CONSOLE

from ipens_plugin.pipeline import IPENSPipeline
from ipens_plugin.surface.export import ExportSettings, InstancePoints, export_instances
from ipens_plugin.traits.table import write_trait_table


@dataclass
class IPENSExporter:
    """Which run, where to write, and the export's settings (flags without a prefix)."""

    load_config: Path
    """config.yml of a trained IPENS run."""
    output_dir: Path
    """Folder to write into (refused if it already holds files, unless --overwrite)."""
    overwrite: bool = False
    """Replace an existing non-empty output folder."""
    settings: tyro.conf.OmitArgPrefixes[ExportSettings] = field(default_factory=ExportSettings)

    def export(self) -> InstancePoints:
        """Load the run and write its instance export into `output_dir`."""
        _, pipeline, _, _ = eval_setup(self.load_config, test_mode="test")
        if not isinstance(pipeline, IPENSPipeline):
            raise SystemExit(f"ns-export: {self.load_config} is not an IPENS run (ns-train ipens / ipens-lite)")
        return export_instances(pipeline.views, pipeline.model.mask_grid, self.settings, self.output_dir,
                                self.overwrite, pipeline.view_masks())



@dataclass
class ExportInstances(IPENSExporter):
    """Per-instance coloured point clouds: instances.ply, instances/<id>_<label>.ply, instances.json."""

    def main(self) -> None:
        instances = self.export()
        CONSOLE.print(f"[bold]IPENS[/bold]: {instances.summary()} -> {self.output_dir}")


@dataclass
class ExportTraits(IPENSExporter):
    """Trait table traits.csv (docs/formats.md §5), with the instance clouds it was computed from beside it."""

    voxel_cm: Optional[float] = None
    """Voxel edge of trait pre-processing in cm (default: per organ, see docs/traits.md)."""

    def main(self) -> None:
        instances = self.export()
        output = self.output_dir / "traits.csv"
        rows = write_trait_table(self.output_dir / "instances.ply", output, voxel_cm=self.voxel_cm)
        CONSOLE.print(f"[bold]IPENS[/bold]: {instances.summary()}; {len(rows)} organs -> {output}")
