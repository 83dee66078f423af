"""The segmenter `--pipeline.segmenter` names, built from the pipeline's settings.

Heavy backends are imported only when chosen: SAM2 pulls in its package, the weight-free
segmenter needs the trained field (`views`, asked for only then).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Literal, Optional, Type

from ipens_plugin.segmenters.base import Segmenter
from ipens_plugin.segmenters.sam2 import SAM2Options, SAM2Segmenter, find_checkpoint
from ipens_plugin.segmenters.weightfree.growth import WeightFreeConfig
from ipens_plugin.surface.views import FieldViews

SegmenterName = Literal["weightfree", "sam2", "masks"]


def masks_folder(masks_dir: Optional[Path]) -> Path:
    """The label-PNG folder the `masks` segmenter reads, or the error that says which flag gives it."""
    if masks_dir is None:
        raise ValueError("--pipeline.segmenter masks needs --pipeline.masks-dir DIR (docs/formats.md §3)")
    return masks_dir


def check_segmenter_inputs(name: SegmenterName, masks_dir: Optional[Path], sam2: SAM2Options) -> None:
    """Fail in a second, before any image is loaded, on a choice that cannot run (no masks folder, no checkpoint)."""
    if name == "masks":
        masks_folder(masks_dir)
    if name == "sam2":
        find_checkpoint(sam2.config, sam2.checkpoint)


def segmenter_class(name: SegmenterName) -> Type[Segmenter]:
    """The class `name` builds (its `depends_on_field` says whether its masks can exist before training)."""
    if name == "masks":
        from ipens_plugin.segmenters.masks import PrecomputedMasksSegmenter

        return PrecomputedMasksSegmenter
    if name == "sam2":
        return SAM2Segmenter
    from ipens_plugin.segmenters.weightfree.segmenter import WeightFreeSegmenter

    return WeightFreeSegmenter


def make_segmenter(
    name: SegmenterName,
    masks_dir: Optional[Path],
    sam2: SAM2Options,
    weightfree: WeightFreeConfig,
    views: Callable[[], FieldViews],
    device: str,
) -> Segmenter:
    """The segmenter called `name`; `views` gives the field's renderer when the weight-free one needs it.

    SAM2Segmenter looks its checkpoint up itself, so a missing one still fails here, once.
    """
    cls = segmenter_class(name)
    if name == "masks":
        return cls(masks_folder(masks_dir), unknown_ids="drop")
    if name == "sam2":
        return SAM2Segmenter.from_options(sam2, device=device)
    return cls(views(), weightfree)
