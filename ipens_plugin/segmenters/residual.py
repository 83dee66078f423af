"""Residual handling (paper Algorithm 1): close then open a binarised mask.

Closing (dilate, then erode) fills holes and bridges small breaks inside a target;
opening (erode, then dilate) then removes specks the segmenter left in the background.
Both use a k x k ones kernel (k = 5 in the paper). All arrays are in pixels of the
image they came from; nothing is resized here.

The opening is an area opening: a connected part of the closed mask is kept whole when it
covers at least k x k pixels (as much as the kernel; every part a plain opening leaves any
pixel of does), and so is the target's largest part. A plain opening also erases every organ
thinner than k pixels: at 300x400 px (k = 3) it deleted all 51 grains and all 5 stems of a
rice plant from perfect masks, which the export then had no points for. Keeping only the parts
that the opening leaves a pixel of (an opening by reconstruction) still lost a quarter of the
stems' pixels and an eighth of the leaves' of that plant's perfect masks: where a leaf crosses
in front of a stem, the stem's pieces are separate parts 2 px wide. Specks, parts smaller than
the kernel, still go; a sliver as large as the kernel but thinner now stays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Optional

import cv2
import numpy as np

DEFAULT_KERNEL_SIZE = 5
PAPER_IMAGE_HEIGHT_PX = 720
"""The paper's 5x5 kernel was used on 1280x720 frames."""


def kernel_for_height(image_height_px: int, kernel_at_paper_size: int = DEFAULT_KERNEL_SIZE) -> int:
    """The paper's kernel scaled to an image height: odd, at least 1 (1 leaves masks unchanged).

    Opening with a k x k kernel erases every structure thinner than k pixels. At 1280x720 a
    rice stem is wider than 5 px; at 320x240 it is 1-3 px, and the unscaled 5x5 opening
    deletes every stem and most leaves. Scaling keeps the paper's intent at any resolution.
    """
    scaled = kernel_at_paper_size * image_height_px / PAPER_IMAGE_HEIGHT_PX
    return max(1, int(2 * round((scaled - 1) / 2) + 1))


def _kernel(kernel_size: int) -> np.ndarray:
    if not isinstance(kernel_size, (int, np.integer)) or kernel_size < 1:
        raise ValueError(f"residual: kernel_size must be a positive integer, got {kernel_size!r}")
    return np.ones((int(kernel_size), int(kernel_size)), dtype=np.uint8)


def residual_binary(mask: np.ndarray, kernel_size: int = DEFAULT_KERNEL_SIZE) -> np.ndarray:
    """Algorithm 1 on one mask: binarise (> 0), close with a k x k ones kernel, then drop parts under k x k pixels
    (an area opening) except the largest.

    Args:
        mask: [H, W] array of any numeric dtype; every value > 0 is foreground.
        kernel_size: side of the square structuring element, in pixels.

    Returns:
        [H, W] bool mask.
    """
    if mask.ndim != 2:
        raise ValueError(f"residual: expected an [H, W] mask, got shape {mask.shape}")
    kernel = _kernel(kernel_size)
    binary = np.where(mask > 0, 255, 0).astype(np.uint8)
    # cv2's default border for morphology is neutral (erosion sees +inf, dilation -inf
    # outside the image), so a target touching the image edge is not eaten from outside.
    closed = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, kernel)
    n_parts, parts, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    if n_parts <= 1:
        return closed > 0
    keep = stats[:, cv2.CC_STAT_AREA] >= kernel.size
    keep[1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))] = True
    keep[0] = False
    return keep[parts]


def residual_labels(labels: np.ndarray, kernel_size: int = DEFAULT_KERNEL_SIZE) -> np.ndarray:
    """Algorithm 1 on a label image, one target id at a time.

    Each id's mask is closed and opened on its own. Where the results of several ids
    claim one pixel, the pixel keeps its original id if that id is among the claimants
    (a target's own pixels are never given to a neighbour whose closing bridged over
    them); otherwise the smallest claiming id wins, so the result does not depend on
    dictionary or processing order.

    Args:
        labels: [H, W] integer label image, 0 = none of the targets.
        kernel_size: side of the square structuring element, in pixels.

    Returns:
        [H, W] label image of the same dtype.
    """
    if labels.ndim != 2:
        raise ValueError(f"residual: expected an [H, W] label image, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"residual: expected an integer label image, got dtype {labels.dtype}")
    out = np.zeros_like(labels)
    ids = [int(v) for v in np.unique(labels) if v != 0]
    # Ascending ids: a later (larger) id only takes a pixel that is still free or that
    # it originally owned, which is exactly the rule in the docstring.
    for target_id in ids:
        claimed = residual_binary(labels == target_id, kernel_size)
        take = claimed & ((out == 0) | (labels == target_id))
        out[take] = target_id
    return out


@dataclass(frozen=True)
class ResidualConfig:
    """Whether and how residual handling runs on every mask (`--pipeline.residual.*`; on, as in the paper)."""

    enabled: bool = True
    """Close then open every mask (paper Algorithm 1)."""
    kernel_size: Optional[int] = None
    """Side in pixels of the square kernel; None: the paper's 5 px per 720 px of image height."""

    def __post_init__(self) -> None:
        if self.kernel_size is not None:
            _kernel(self.kernel_size)

    def for_height(self, image_height_px: int) -> "ResidualConfig":
        """This config with the kernel fixed for images `image_height_px` tall (an explicit kernel stays)."""
        return self if self.kernel_size is not None else replace(self, kernel_size=kernel_for_height(image_height_px))

    def apply(self, labels: np.ndarray) -> np.ndarray:
        """The label image after residual handling (unchanged when disabled)."""
        if not self.enabled:
            return labels
        return residual_labels(labels, self.for_height(labels.shape[0]).kernel_size)

    def apply_all(self, frame_labels: Dict[int, np.ndarray]) -> Dict[int, np.ndarray]:
        """`apply` on every frame of a FrameLabels dict."""
        return {index: self.apply(labels) for index, labels in frame_labels.items()}

    def cache_key(self) -> str:
        """Settings that change the output, for the mask cache."""
        if not self.enabled:
            return "residual(off)"
        return f"residual(k={self.kernel_size if self.kernel_size is not None else 'per height'}, area opening)"
