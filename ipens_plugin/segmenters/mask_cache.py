"""On-disk cache of per-frame label images, keyed by everything that changes them.

Layout: `<cache_root>/<key>/<image stem>.png` (uint16, docs/formats.md §3, so a cache folder
is itself a valid `--pipeline.masks-dir`) plus `<key>/meta.json` (the key parts and the
frame index of every file). The key is a hash of the canonical JSON of its parts:
the dataset (image paths with sizes and mtimes, or content hashes, and the camera poses,
which decide SAM2's frame order and whether the orbit closes), the prompts (docs/formats.md
§2 JSON), the segmenter settings (`Segmenter.cache_key()`, e.g. SAM2's precision and plan
version) and the residual settings. Any change gives a new key and a recomputation; old
entries are left alone.

A cache entry is written into a temporary folder beside it and renamed into place, so
a crash never leaves a half-written entry that a later run would trust.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np

from ipens_plugin.formats.dataset import DatasetFrames
from ipens_plugin.formats.prompts import PromptSet, prompts_to_dict
from ipens_plugin.segmenters.residual import ResidualConfig
from ipens_plugin.segmenters.base import FrameLabels, Segmenter
from ipens_plugin.segmenters.frames import frame_stems
from ipens_plugin.formats.label_images import read_label_png, write_label_png

CACHE_VERSION = 1
META_NAME = "meta.json"


class MaskCacheError(RuntimeError):
    """A cache entry that cannot be written or read back."""


def _canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def compute_key(key_parts: Dict[str, Any]) -> str:
    """Hex key of `key_parts` (JSON-serialisable): equal parts, equal key; key order does not matter."""
    return hashlib.sha256(_canonical_json({"cache_version": CACHE_VERSION, **key_parts}).encode()).hexdigest()[:32]


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def dataset_fingerprint(dataset: DatasetFrames, content_hash: bool = False) -> List[List[Any]]:
    """Per frame: [file_path, size in bytes, mtime in ns] (or [file_path, sha256] with `content_hash`)."""
    entries: List[List[Any]] = []
    for index, file_path in enumerate(dataset.file_paths):
        path = dataset.image_path(index)
        if content_hash:
            entries.append([file_path, _file_sha256(path)])
        else:
            stat = path.stat()
            entries.append([file_path, int(stat.st_size), int(stat.st_mtime_ns)])
    return entries


def cameras_fingerprint(dataset: DatasetFrames) -> str:
    """sha256 of the camera-to-world poses (rounded to 1e-9, so a re-read file gives the same key)."""
    poses = np.ascontiguousarray(np.round(np.asarray(dataset.c2w, dtype=np.float64), 9)) + 0.0  # no -0.0
    return hashlib.sha256(poses.tobytes()).hexdigest()


def mask_cache_key_parts(
    dataset: DatasetFrames,
    prompts: PromptSet,
    segmenter: Segmenter,
    residual: ResidualConfig,
    content_hash: bool = False,
) -> Dict[str, Any]:
    """The key parts the pipeline uses: dataset (images and cameras), prompts, segmenter and residual settings."""
    return {
        "dataset": dataset_fingerprint(dataset, content_hash=content_hash),
        "cameras": cameras_fingerprint(dataset),
        "prompts": prompts_to_dict(prompts),
        "segmenter": segmenter.cache_key(),
        "residual": residual.cache_key(),
    }


class MaskCache:
    """FrameLabels stored under `root`, one folder per key."""

    def __init__(self, root: Union[Path, str]) -> None:
        self.root = Path(root)
        self.last_hit: Optional[bool] = None
        """After `get_or_compute`: True if it read the cache, False if it computed."""

    def entry_dir(self, key: str) -> Path:
        return self.root / key

    def load(self, key: str) -> Optional[FrameLabels]:
        """The stored FrameLabels of `key`, or None when there is no complete entry."""
        entry = self.entry_dir(key)
        meta_path = entry / META_NAME
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("cache_version") != CACHE_VERSION or meta.get("key") != key:
                return None
            return {int(index): read_label_png(entry / f"{stem}.png") for index, stem in meta["frames"]}
        except (ValueError, KeyError, TypeError, OSError):
            return None

    def save(
        self, key: str, labels: FrameLabels, file_paths: Sequence[str], key_parts: Optional[Dict[str, Any]] = None
    ) -> Path:
        """Write `labels` as the entry of `key` atomically; returns the entry folder."""
        stems = frame_stems(file_paths)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key}-", dir=self.root))
        try:
            frames = []
            for index in sorted(labels):
                if not 0 <= index < len(stems):
                    raise MaskCacheError(f"mask cache: frame index {index} outside [0, {len(stems) - 1}]")
                image = np.asarray(labels[index])
                if image.ndim != 2 or not np.issubdtype(image.dtype, np.integer):
                    raise MaskCacheError(
                        f"mask cache: frame {index}: expected an [H, W] integer label image, "
                        f"got {image.dtype} {image.shape}"
                    )
                if image.size and (image.min() < 0 or image.max() > np.iinfo(np.uint16).max):
                    raise MaskCacheError(f"mask cache: frame {index}: ids must fit in uint16")
                try:
                    write_label_png(tmp / f"{stems[index]}.png", image)
                except OSError as err:
                    raise MaskCacheError(f"mask cache: {err}") from err
                frames.append([int(index), stems[index]])
            meta = {"cache_version": CACHE_VERSION, "key": key, "frames": frames, "key_parts": key_parts}
            (tmp / META_NAME).write_text(json.dumps(meta, indent=1) + "\n")
            self._move_into_place(tmp, self.entry_dir(key))
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return self.entry_dir(key)

    def _move_into_place(self, tmp: Path, final: Path) -> None:
        try:
            os.rename(tmp, final)
            return
        except OSError:
            if not final.exists():
                raise
        # Another writer finished first (keep its complete entry), or an old entry is
        # broken (swap it out, then delete it).
        if self.load(final.name) is not None:
            return
        trash = Path(tempfile.mkdtemp(prefix=f".old-{final.name}-", dir=self.root))
        os.rename(final, trash / final.name)
        os.rename(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)

    def get_or_compute(
        self, key_parts: Dict[str, Any], compute: Callable[[], FrameLabels], file_paths: Sequence[str]
    ) -> FrameLabels:
        """The cached FrameLabels of `key_parts`, computing and storing them on a miss.

        Args:
            key_parts: JSON-serialisable inputs that change the masks (see `mask_cache_key_parts`).
            compute: runs the segmenter (and residual handling) on a miss.
            file_paths: `file_path` of every frame, in transforms.json order (names the files).
        """
        key = compute_key(key_parts)
        cached = self.load(key)
        if cached is not None:
            self.last_hit = True
            return cached
        labels = compute()
        self.save(key, labels, file_paths, key_parts)
        self.last_hit = False
        return {int(index): np.asarray(image).astype(np.uint16) for index, image in labels.items()}
