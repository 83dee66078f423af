import json
import os

import numpy as np
import pytest

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.segmenters.mask_cache import MaskCache, compute_key, mask_cache_key_parts
from ipens_plugin.formats.prompts import parse_prompts
from ipens_plugin.segmenters.residual import ResidualConfig
from ipens_plugin.segmenters.base import Segmenter
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.masks import PrecomputedMasksSegmenter
from segmenter_helpers import moving_discs, prompts_doc, write_dataset

W, H = 40, 30


class CountingSegmenter(Segmenter):
    """Labels pixels brighter than a threshold with the first target id; counts its runs."""

    name = "threshold"

    def __init__(self, threshold: int = 150) -> None:
        self.threshold = threshold
        self.runs = 0

    def cache_key(self) -> str:
        return f"threshold({self.threshold})"

    def segment(self, frames, prompts):
        self.runs += 1
        target = prompts.ids[0]
        return {
            index: np.where(frames.image(index).max(axis=2) > self.threshold, target, 0).astype(np.uint16)
            for index in range(0, len(frames), 2)  # every other frame: absent frames must stay absent
        }


@pytest.fixture()
def setup(tmp_path):
    root = write_dataset(tmp_path / "data", moving_discs(5, W, H))
    dataset = load_dataset_frames(root)
    frames = DatasetFrameSource(dataset)
    doc = prompts_doc(W, H, 1)
    prompts = parse_prompts(doc, dataset.file_paths, dataset.sizes_wh)
    return tmp_path, dataset, frames, doc, prompts


def _run(cache, dataset, frames, prompts, segmenter, residual=ResidualConfig()):
    parts = mask_cache_key_parts(dataset, prompts, segmenter, residual)
    return cache.get_or_compute(
        parts, lambda: residual.apply_all(segmenter.segment(frames, prompts)), dataset.file_paths
    )


def test_reuse_then_invalidate_on_prompt_segmenter_residual_and_image_change(setup):
    tmp_path, dataset, frames, doc, prompts = setup
    cache = MaskCache(tmp_path / "cache")
    segmenter = CountingSegmenter()
    first = _run(cache, dataset, frames, prompts, segmenter)
    assert cache.last_hit is False and segmenter.runs == 1
    assert sorted(first) == [0, 2, 4]
    second = _run(cache, dataset, frames, prompts, segmenter)
    assert cache.last_hit is True and segmenter.runs == 1
    assert sorted(second) == sorted(first)
    for index in first:
        assert second[index].dtype == np.uint16
        np.testing.assert_array_equal(second[index], first[index])

    doc["targets"][0]["prompts"][0]["points"] = [[5, 5]]
    moved = parse_prompts(doc, dataset.file_paths, dataset.sizes_wh)
    _run(cache, dataset, frames, moved, segmenter)
    assert cache.last_hit is False and segmenter.runs == 2

    _run(cache, dataset, frames, prompts, CountingSegmenter(threshold=100))
    assert cache.last_hit is False
    _run(cache, dataset, frames, prompts, segmenter, ResidualConfig(kernel_size=3))
    assert cache.last_hit is False and segmenter.runs == 3
    _run(cache, dataset, frames, prompts, segmenter, ResidualConfig(enabled=False))
    assert cache.last_hit is False and segmenter.runs == 4

    # touching an image (new mtime) recomputes; the untouched inputs still hit
    _run(cache, dataset, frames, prompts, segmenter)
    assert cache.last_hit is True
    image = dataset.image_path(3)
    stat = image.stat()
    os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    _run(cache, dataset, frames, prompts, segmenter)
    assert cache.last_hit is False


def test_entry_is_a_valid_masks_dir_with_meta(setup):
    tmp_path, dataset, frames, _, prompts = setup
    cache = MaskCache(tmp_path / "cache")
    segmenter = CountingSegmenter()
    labels = _run(cache, dataset, frames, prompts, segmenter)
    key = compute_key(mask_cache_key_parts(dataset, prompts, segmenter, ResidualConfig()))
    entry = cache.entry_dir(key)
    assert sorted(p.name for p in entry.iterdir()) == [
        "frame_00000.png", "frame_00002.png", "frame_00004.png", "meta.json"
    ]
    meta = json.loads((entry / "meta.json").read_text())
    assert meta["key"] == key and meta["frames"] == [[0, "frame_00000"], [2, "frame_00002"], [4, "frame_00004"]]
    assert meta["key_parts"]["segmenter"] == "threshold(150)"
    again = PrecomputedMasksSegmenter(entry).segment(frames, prompts)
    assert sorted(again) == sorted(labels)
    for index in labels:
        np.testing.assert_array_equal(again[index], labels[index])
    assert not [p for p in cache.root.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_failed_compute_leaves_no_entry_and_broken_entry_is_recomputed(setup):
    tmp_path, dataset, frames, _, prompts = setup
    cache = MaskCache(tmp_path / "cache")
    parts = {"anything": 1}

    def boom():
        raise RuntimeError("segmenter crashed")

    with pytest.raises(RuntimeError):
        cache.get_or_compute(parts, boom, dataset.file_paths)
    assert not cache.entry_dir(compute_key(parts)).exists()

    good = {1: np.full((H, W), 3, np.uint16)}
    cache.get_or_compute(parts, lambda: good, dataset.file_paths)
    (cache.entry_dir(compute_key(parts)) / "frame_00001.png").unlink()  # damage the entry
    calls = []
    result = cache.get_or_compute(parts, lambda: calls.append(1) or good, dataset.file_paths)
    assert calls == [1] and cache.last_hit is False
    np.testing.assert_array_equal(result[1], good[1])
    assert cache.load(compute_key(parts)) is not None


def test_key_is_order_independent_and_rejects_bad_labels(setup):
    tmp_path, dataset, *_ = setup
    assert compute_key({"a": 1, "b": [1, 2]}) == compute_key({"b": [1, 2], "a": 1})
    assert compute_key({"a": 1}) != compute_key({"a": 2})
    cache = MaskCache(tmp_path / "cache")
    with pytest.raises(Exception, match="uint16"):
        cache.save("k", {0: np.full((H, W), 70000, np.int64)}, dataset.file_paths)
    assert not cache.entry_dir("k").exists()
