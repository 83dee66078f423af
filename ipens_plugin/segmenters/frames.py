"""A FrameSource over a dataset folder: images read lazily, RGB uint8, original size."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Dict, List, Sequence, Tuple, Union

import cv2
import numpy as np

from ipens_plugin.formats.dataset import DatasetError, DatasetFrames, load_dataset_frames
from ipens_plugin.segmenters.base import FrameSource


class DatasetFrameSource:
    """The images of a nerfstudio dataset by frame index (implements FrameSource).

    Images are decoded on demand with OpenCV (any depth or alpha is dropped: 8-bit RGB),
    in their original resolution and stored pixel order: an EXIF orientation tag is
    ignored, as nerfstudio's and PIL's loaders ignore it, so masks line up with the images
    the field is trained on. They are checked against the size in transforms.json,
    since prompts and masks are validated against that size. `cache_size` keeps the
    most recently read images in memory (0 = no cache); segmenters visit frames
    several times (forward and reverse passes), so a few frames of cache pay off.
    """

    def __init__(self, dataset: Union[DatasetFrames, Path, str], cache_size: int = 0) -> None:
        self.dataset = dataset if isinstance(dataset, DatasetFrames) else load_dataset_frames(Path(dataset))
        if cache_size < 0:
            raise ValueError(f"frames: cache_size must be >= 0, got {cache_size}")
        self.cache_size = int(cache_size)
        self._cache: "OrderedDict[int, np.ndarray]" = OrderedDict()

    def __len__(self) -> int:
        return len(self.dataset)

    def file_path(self, index: int) -> str:
        return self.dataset.file_paths[index]

    def size_wh(self, index: int) -> Tuple[int, int]:
        """(width, height) in pixels from transforms.json, without reading the image."""
        return self.dataset.sizes_wh[index]

    def image_path(self, index: int) -> Path:
        return self.dataset.image_path(index)

    def image(self, index: int) -> np.ndarray:
        """[H, W, 3] uint8 RGB of frame `index`, original resolution."""
        if not 0 <= index < len(self):
            raise IndexError(f"frames: index {index} outside [0, {len(self) - 1}]")
        cached = self._cache.get(index)
        if cached is not None:
            self._cache.move_to_end(index)
            return cached
        path = self.image_path(index)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise DatasetError(f"frames: cannot read image {path} (frame {index})")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        width, height = self.size_wh(index)
        if rgb.shape[:2] != (height, width):
            raise DatasetError(
                f"frames: {path} is {rgb.shape[1]}x{rgb.shape[0]} px but transforms.json says "
                f"{width}x{height} (frame {index})"
            )
        rgb.setflags(write=False)
        if self.cache_size:
            self._cache[index] = rgb
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return rgb

    def camera_centres(self) -> np.ndarray:
        """[F, 3] camera centres in the dataset frame, transforms.json order."""
        return self.dataset.c2w[:, :3, 3]


class ReorderedFrames:
    """Frames of another FrameSource in another order: index i is frame `order[i]` there (a video's time order)."""

    def __init__(self, frames: FrameSource, order: Sequence[int]) -> None:
        self.frames = frames
        self.order = tuple(int(i) for i in order)

    def __len__(self) -> int:
        return len(self.order)

    def image(self, index: int) -> np.ndarray:
        return self.frames.image(self.order[index])

    def file_path(self, index: int) -> str:
        return self.frames.file_path(self.order[index])

    def size_wh(self, index: int) -> Tuple[int, int]:
        return frame_size_wh(self.frames, self.order[index])


def frame_size_wh(frames: FrameSource, index: int) -> Tuple[int, int]:
    """(width, height) of a frame: from the source's `size_wh` when it has one, else from its image."""
    size_wh = getattr(frames, "size_wh", None)
    if callable(size_wh):
        width, height = size_wh(index)
        return int(width), int(height)
    height, width = frames.image(index).shape[:2]
    return int(width), int(height)


def frame_stems(file_paths: Sequence[str]) -> List[str]:
    """Image file stem of every frame (the mask file name of docs/formats.md §3); stems must be unique."""
    stems = [Path(p).stem for p in file_paths]
    first: Dict[str, int] = {}
    for index, stem in enumerate(stems):
        if stem in first:
            raise DatasetError(
                f"frames: frames {first[stem]} ({file_paths[first[stem]]}) and {index} ({file_paths[index]}) "
                f"share the file stem '{stem}', so their masks (<stem>.png) would collide"
            )
        first[stem] = index
    return stems
