"""Every image of the dataset, decoded in full as training will decode it, and compared with transforms.json.

A truncated file often has an intact header, so only a full decode finds it. PIL is what
nerfstudio reads images with, so an image that passes here also loads when caching.
Decoding runs in threads (PIL releases the GIL while decoding).
"""

from __future__ import annotations

import hashlib
import io
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from PIL import Image

from ipens_plugin.checks.problems import Problem, error, warning
from ipens_plugin.formats.dataset import DatasetFrames
from ipens_plugin.prompting.rear_frames import default_workers


@dataclass(frozen=True)
class DecodedImage:
    """What a full decode of one image file says: its size and content hash, or why it failed."""

    size_wh: Optional[Tuple[int, int]]
    digest: Optional[str]
    failure: Optional[str]


def decode_image(path: Path) -> DecodedImage:
    """Read and fully decode one image file (pixels, not just the header)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        return DecodedImage(None, None, f"cannot read the file ({err.strerror or err})")
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            size = image.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        return DecodedImage(None, None, f"cannot decode the image ({err})")
    return DecodedImage((int(size[0]), int(size[1])), hashlib.blake2b(data, digest_size=16).hexdigest(), None)


def image_where(frames: DatasetFrames, index: int) -> str:
    return f"{frames.image_path(index)} (frames[{index}])"


def check_images(
    frames: DatasetFrames, workers: Optional[int] = None, progress: Optional[Callable[[int], None]] = None
) -> Tuple[List[Problem], bool]:
    """Problems of the images (missing, undecodable, size unlike transforms.json, identical files)
    and whether every image decoded."""
    n_workers = default_workers() if workers is None else max(1, workers)

    def decode(index: int) -> DecodedImage:
        result = decode_image(frames.image_path(index))
        if progress is not None:
            progress(1)
        return result

    with ThreadPoolExecutor(max_workers=n_workers) as pool:
        decoded = list(pool.map(decode, range(len(frames))))
    problems: List[Problem] = []
    for index, result in enumerate(decoded):
        where = image_where(frames, index)
        if result.failure is not None:
            problems.append(error(where, result.failure))
        elif result.size_wh != frames.sizes_wh[index]:
            (w, h), (tw, th) = result.size_wh, frames.sizes_wh[index]  # type: ignore[misc]
            problems.append(error(where, f"the image is {w}x{h} px but transforms.json says w={tw}, h={th}"))
    problems += _identical_images(frames, [d.digest for d in decoded])
    return problems, all(d.failure is None for d in decoded)


def _identical_images(frames: DatasetFrames, digests: Sequence[Optional[str]]) -> List[Problem]:
    """Two frames holding the same bytes: a copy left in by mistake (its pose is then wrong for one of them)."""
    first: Dict[str, int] = {}
    problems = []
    for index, digest in enumerate(digests):
        if digest is None:
            continue
        if digest in first:
            problems.append(warning(image_where(frames, index), f"the same image as frame {first[digest]} "
                                                                f"({frames.file_paths[first[digest]]})"))
        else:
            first[digest] = index
    return problems

