"""The weight-free segmenter: renders every frame through the field and grows the clicks over it.

The steps are plain functions in `growth.py`; this class only renders the frames (and
refines their depths) and hands the arrays to `segment_surfaces`.
"""

from __future__ import annotations

from tqdm import tqdm

from ipens_plugin.formats.prompts import PromptSet
from ipens_plugin.geometry.units import units_per_cm
from ipens_plugin.segmenters.base import FrameLabels, FrameSource, Segmenter
from ipens_plugin.segmenters.weightfree.growth import WeightFreeConfig, segment_surfaces
from ipens_plugin.surface.refine import DepthRefinement
from ipens_plugin.surface.views import FieldViews


class WeightFreeSegmenter(Segmenter):
    """Clicks grown over the radiance field's surface, carried to every frame through its depth."""

    name = "weightfree"
    depends_on_field = True

    def __init__(self, views: FieldViews, config: WeightFreeConfig = WeightFreeConfig(), render_stride: int = 1) -> None:
        self.views = views
        self.config = config
        self.render_stride = render_stride
        """Render every `render_stride`-th pixel; labels are upsampled (nearest) and refined on the photo."""

    def cache_key(self) -> str:
        return f"weightfree({self.config}, render_stride={self.render_stride})"

    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        scale, _ = units_per_cm(self.views.frames.units)
        box = self.views.model.object_aabb
        surfaces = [
            self.views.render(i, self.render_stride, box_training=box)
            for i in tqdm(range(len(frames)), desc="weight-free: rendering frames")
        ]
        if self.config.refine_depth:
            surfaces = self.views.refine_surfaces(surfaces, box, self.config.min_cloud_opacity, DepthRefinement.in_cm(scale))
        images = [frames.image(i) for i in range(len(frames))]
        return segment_surfaces(surfaces, images, prompts, self.config, scale)
