"""The `ipens-instances` and `ipens-traits` subcommands of ns-export / ipens-export.

Both load a trained IPENS run (its config.yml and checkpoint, mask grid included) through
nerfstudio's `eval_setup`, then write the files of CONTRACTS §4 and §5.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

from nerfstudio.utils.eval_utils import eval_setup
from nerfstudio.utils.rich_utils import CONSOLE

from ipens_plugin.surface.refine import REFINE_SEARCH_CM, REFINE_STEP_CM, REFINE_VIEWS, DepthRefinement
from ipens_plugin.surface.export import InstancePoints, collect_instance_points
from ipens_plugin.pipeline import IPENSPipeline
from ipens_plugin.formats.instances import write_instances
from ipens_plugin.traits.cli import TraitsArgs
from ipens_plugin.traits.cli import run as run_traits
from ipens_plugin.geometry.units import units_per_cm


@dataclass
class IPENSExporter:
    """Shared options: which run, where to write, how densely to sample the views."""

    load_config: Path
    """config.yml of a trained IPENS run."""
    output_dir: Path
    """Folder to write into (refused if it already holds files, unless --overwrite)."""
    stride: int = 2
    """Render every stride-th pixel of each frame (1 = every pixel)."""
    min_opacity: float = 0.9
    """Only pixels whose rendered opacity reaches this become points."""
    score_threshold: float = 0.0
    """A point belongs to the best-scoring target only if that score exceeds this."""
    overwrite: bool = False
    """Replace an existing non-empty output folder."""
    refine_depth: bool = True
    """Slide each point along its ray to where the photos of neighbouring frames agree (docs/how-it-works.md)."""
    refine_search_cm: float = REFINE_SEARCH_CM
    """How far in front of and behind the rendered depth to search, in cm."""
    refine_step_cm: float = REFINE_STEP_CM
    """Spacing of the searched depths, in cm."""
    refine_views: int = REFINE_VIEWS
    """Neighbouring frames (within 60 degrees of viewing direction) each point is compared with."""
    refine_min_gain: float = 0.0
    """A point moves only where the photos agree at least this fraction better than at its rendered depth;
    0.3 suits fields trained 10000 steps or more, whose organ depths are already right (docs/how-it-works.md)."""

    def collect(self, pipeline: IPENSPipeline) -> InstancePoints:
        """The labelled points of a lifted pipeline, with this exporter's settings."""
        per_cm, _ = units_per_cm(pipeline.views.frames.units)
        refinement = (
            DepthRefinement.in_cm(per_cm, self.refine_search_cm, self.refine_step_cm, self.refine_views,
                                  self.refine_min_gain)
            if self.refine_depth else None
        )
        return collect_instance_points(
            pipeline.views,
            pipeline.model.mask_grid,
            stride=self.stride,
            min_opacity=self.min_opacity,
            score_threshold=self.score_threshold,
            dedupe_voxel=0.05 * per_cm,
            refinement=refinement,
        )

    def load(self) -> Tuple[IPENSPipeline, InstancePoints]:
        _, pipeline, _, _ = eval_setup(self.load_config, test_mode="test")
        if not isinstance(pipeline, IPENSPipeline):
            raise SystemExit(f"ns-export: {self.load_config} is not an IPENS run (ns-train ipens / ipens-lite)")
        return pipeline, self.collect(pipeline)

    def write_instances(self, pipeline: IPENSPipeline, instances: InstancePoints, out_dir: Path) -> Path:
        grid = pipeline.model.mask_grid
        targets = [{"id": i, "label": label} for i, label in zip(grid.target_ids, grid.labels)]
        return write_instances(
            out_dir,
            instances.points,
            instances.colours,
            instances.instance,
            instances.score,
            targets,
            pipeline.views.frames.units,
            overwrite=self.overwrite,
        )


@dataclass
class ExportInstances(IPENSExporter):
    """Per-instance coloured point clouds: instances.ply, instances/<id>_<label>.ply, instances.json."""

    def main(self) -> None:
        pipeline, instances = self.load()
        out = self.write_instances(pipeline, instances, self.output_dir)
        counted = int((instances.instance > 0).sum())
        CONSOLE.print(f"[bold]IPENS[/bold]: {len(instances.points)} points ({counted} in targets) -> {out}")


@dataclass
class ExportTraits(IPENSExporter):
    """Trait table traits.csv (CONTRACTS §5), with the instance clouds it was computed from beside it."""

    voxel_cm: Optional[float] = None
    """Voxel edge of trait pre-processing in cm (default: per organ, see docs/traits.md)."""

    def main(self) -> None:
        pipeline, instances = self.load()
        out = self.write_instances(pipeline, instances, self.output_dir)
        run_traits(TraitsArgs(instances=out / "instances.ply", output=out / "traits.csv", voxel_cm=self.voxel_cm))
