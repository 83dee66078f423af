"""The one small interface every 2D segmenter implements.

A segmenter turns the images of a dataset plus a PromptSet into label images: for each
frame it has an opinion on, an [H, W] uint16 array in original pixels whose value is the
target id (0 = none of the targets). A frame it leaves out carries no information
(docs/formats.md §3), which is different from "all background".
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Dict, Protocol

import numpy as np

from ipens_plugin.formats.prompts import PromptSet

FrameLabels = Dict[int, np.ndarray]
"""frame index (into transforms.json frames) -> [H, W] uint16 label image."""


class FrameSource(Protocol):
    """The images of a dataset, by frame index, in original resolution."""

    def __len__(self) -> int: ...

    def image(self, index: int) -> np.ndarray:
        """[H, W, 3] uint8 RGB."""
        ...

    def file_path(self, index: int) -> str:
        """`file_path` of the frame in transforms.json."""
        ...


class Segmenter(ABC):
    """Frames + prompts -> per-frame label images."""

    name: str = "segmenter"
    depends_on_field: bool = False
    """True when the masks depend on the trained radiance field (then the cache is keyed by it too)."""

    @abstractmethod
    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        """Segment every target of `prompts` in the frames it can see."""

    def cache_key(self) -> str:
        """Settings that change the output, for the mask cache (override when there are any)."""
        return self.name
