import warnings

import cv2
import numpy as np
import pytest

from ipens_plugin.formats.prompts import parse_prompts
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.formats.label_images import MasksError
from ipens_plugin.segmenters.masks import (UNKNOWN_IDS_DETAILED, PrecomputedMasksSegmenter, UnknownMaskIdsWarning,
                                           unknown_ids_summary)
from segmenter_helpers import moving_discs, prompts_doc, write_dataset

W, H = 48, 32


@pytest.fixture()
def scene(tmp_path):
    root = write_dataset(tmp_path / "data", moving_discs(4, W, H))
    frames = DatasetFrameSource(root, cache_size=2)
    prompts = parse_prompts(prompts_doc(W, H, 0), frames.dataset.file_paths, frames.dataset.sizes_wh)
    masks_dir = tmp_path / "masks"
    masks_dir.mkdir()
    return frames, prompts, masks_dir


def _labels(value: int, dtype=np.uint16) -> np.ndarray:
    labels = np.zeros((H, W), dtype=dtype)
    labels[5:15, 10:20] = value
    return labels


def test_frame_source_reads_rgb_in_original_size(scene):
    frames, _, _ = scene
    image = frames.image(1)
    assert image.shape == (H, W, 3) and image.dtype == np.uint8
    expected = moving_discs(4, W, H)[1]
    np.testing.assert_array_equal(image, expected)  # RGB order, lossless PNG
    assert frames.image(1) is image  # served from the LRU
    frames.image(2), frames.image(3)
    assert frames.image(1) is not image  # evicted after two newer frames
    assert frames.file_path(3) == "images/frame_00003.png"
    with pytest.raises(IndexError):
        frames.image(4)


def test_reads_uint8_and_uint16_and_skips_frames_without_file(scene):
    frames, prompts, masks_dir = scene
    cv2.imwrite(str(masks_dir / "frame_00000.png"), _labels(3, np.uint8))
    cv2.imwrite(str(masks_dir / "frame_00002.png"), _labels(7, np.uint16))
    result = PrecomputedMasksSegmenter(masks_dir).segment(frames, prompts)
    assert sorted(result) == [0, 2]
    for index, value in ((0, 3), (2, 7)):
        assert result[index].dtype == np.uint16 and result[index].shape == (H, W)
        np.testing.assert_array_equal(result[index], _labels(value))


def test_wrong_size_is_an_error(scene):
    frames, prompts, masks_dir = scene
    cv2.imwrite(str(masks_dir / "frame_00001.png"), np.zeros((H // 2, W // 2), np.uint8))
    with pytest.raises(MasksError, match="frame_00001.png is 24x16 px but its image"):
        PrecomputedMasksSegmenter(masks_dir).segment(frames, prompts)


def test_multichannel_is_an_error(scene):
    frames, prompts, masks_dir = scene
    cv2.imwrite(str(masks_dir / "frame_00001.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(MasksError, match="3 channels"):
        PrecomputedMasksSegmenter(masks_dir).segment(frames, prompts)


def test_unknown_ids_error_by_default_and_drop_on_request(scene):
    frames, prompts, masks_dir = scene
    labels = _labels(3)
    labels[20:25, 30:40] = 12
    cv2.imwrite(str(masks_dir / "frame_00003.png"), labels)
    with pytest.raises(MasksError, match=r"ids \[12\] that are not targets"):
        PrecomputedMasksSegmenter(masks_dir).segment(frames, prompts)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = PrecomputedMasksSegmenter(masks_dir, unknown_ids="drop").segment(frames, prompts)
    assert any("12" in str(w.message) and issubclass(w.category, UnknownMaskIdsWarning) for w in caught)
    np.testing.assert_array_equal(result[3], _labels(3))


def test_empty_or_missing_folder_is_an_error(scene, tmp_path):
    frames, prompts, masks_dir = scene
    cv2.imwrite(str(masks_dir / "unrelated.png"), _labels(3))
    with pytest.raises(MasksError, match="no mask for any of the 4 frames.*frame_00000.png"):
        PrecomputedMasksSegmenter(masks_dir).segment(frames, prompts)
    with pytest.raises(MasksError, match="does not exist"):
        PrecomputedMasksSegmenter(tmp_path / "nowhere").segment(frames, prompts)


def test_cache_key_follows_the_files(scene):
    frames, prompts, masks_dir = scene
    cv2.imwrite(str(masks_dir / "frame_00000.png"), _labels(3))
    segmenter = PrecomputedMasksSegmenter(masks_dir)
    before = segmenter.cache_key()
    cv2.imwrite(str(masks_dir / "frame_00001.png"), _labels(7))
    assert segmenter.cache_key() != before


def test_unknown_ids_summary_names_every_id_and_details_the_first_few():
    # the demo's true masks hold 39 organs the prompts leave out: one line per id with its files was a wall of text
    unknown = {i: [f"frame_{k:05d}.png" for k in range(i % 3 + 1)] for i in range(20, 59)}
    text = unknown_ids_summary(unknown)
    assert text.count("e.g.") == UNKNOWN_IDS_DETAILED
    assert all(str(i) in text for i in unknown)
    assert f"and {len(unknown) - UNKNOWN_IDS_DETAILED} more" in text and len(text) < 500
    assert unknown_ids_summary({5: ["a.png"]}) == "5 (in 1 file, e.g. a.png)"
