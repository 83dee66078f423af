"""SAM2 plumbing end to end with a randomly initialised small model (no checkpoint)."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("sam2")

from sam2.utils.misc import _load_img_as_tensor

from ipens_plugin.formats.prompts import parse_prompts
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.sam2 import (
    DEFAULT_CONFIG,
    SAM2CheckpointError,
    SAM2Options,
    SAM2Segmenter,
    find_checkpoint,
    init_state_from_frames,
    merge_logits,
)
from ipens_plugin.segmenters.propagation_plan import Pass, propagation_passes
from segmenter_helpers import moving_discs, prompts_doc, write_dataset

W, H = 80, 56
N_FRAMES = 6
TINY = "configs/sam2.1/sam2.1_hiera_t.yaml"


def test_random_tiny_sam2_forward_and_reverse_several_objects(tmp_path):
    torch.manual_seed(0)
    root = write_dataset(tmp_path / "data", moving_discs(N_FRAMES, W, H))
    frames = DatasetFrameSource(root, cache_size=N_FRAMES)
    doc = prompts_doc(W, H, 1)
    doc["targets"][1]["prompts"][0]["frame"] = 4  # second target keyed on another frame
    doc["targets"][0]["prompts"].append({"frame": 1, "box": [4, 12, 36, 44]})  # points + box on one frame
    prompts = parse_prompts(doc, frames.dataset.file_paths, frames.dataset.sizes_wh)
    assert prompts.key_frames() == [1, 4]
    # the targets have their own key frames, so each is tracked in its own inference state, from frame 1
    # (target 3) and from frame 4 (target 7), forward and in reverse
    segmenter = SAM2Segmenter(TINY, working_resolution=64, random_init=True, device="cpu")
    assert segmenter.predictor.fill_hole_area == 0  # no CUDA extension here, no per-frame warning
    labels = segmenter.segment(frames, prompts)
    assert sorted(labels) == list(range(N_FRAMES))
    for image in labels.values():
        assert image.shape == (H, W) and image.dtype == np.uint16
        assert set(np.unique(image).tolist()) <= {0, 3, 7}
    assert "image_size=64" in segmenter.cache_key() and "random" in segmenter.cache_key()

    # the in-memory state has the keys SAM2's own init_state builds from a JPEG folder,
    # and its frames are preprocessed exactly like SAM2's loader does
    jpeg_dir = tmp_path / "jpeg"
    jpeg_dir.mkdir()
    for k in range(2):
        cv2.imwrite(str(jpeg_dir / f"{k:05d}.jpg"), cv2.cvtColor(frames.image(k), cv2.COLOR_RGB2BGR))
    official = segmenter.predictor.init_state(str(jpeg_dir))
    ours = init_state_from_frames(segmenter.predictor, frames)
    assert set(ours) == set(official)
    assert (ours["video_height"], ours["video_width"]) == (official["video_height"], official["video_width"])
    tensor, height, width = _load_img_as_tensor(str(frames.image_path(2)), 64)
    mean = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
    std = torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    expected = (tensor.float() - mean) / std
    assert (height, width) == (H, W)
    torch.testing.assert_close(ours["images"][2], expected)


def test_missing_checkpoint_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("IPENS_SAM2_CHECKPOINT", raising=False)
    with pytest.raises(SAM2CheckpointError) as err:
        SAM2Segmenter()
    message = str(err.value)
    for expected in ("sam2.1_hiera_large.pt", ".cache/ipens/sam2", "IPENS_SAM2_CHECKPOINT", "weightfree", "'masks'"):
        assert expected in message
    with pytest.raises(SAM2CheckpointError, match="sam2.1_hiera_tiny.pt"):
        find_checkpoint(TINY)

    # found through the environment variable (a folder) and the cache folder
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "sam2.1_hiera_large.pt").write_bytes(b"x")
    monkeypatch.setenv("IPENS_SAM2_CHECKPOINT", str(folder))
    assert find_checkpoint(DEFAULT_CONFIG) == folder / "sam2.1_hiera_large.pt"
    monkeypatch.delenv("IPENS_SAM2_CHECKPOINT")
    cached = Path(tmp_path) / ".cache" / "ipens" / "sam2" / "sam2.1_hiera_tiny.pt"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"x")
    assert find_checkpoint(TINY) == cached


def test_merge_logits_takes_the_largest_positive_logit():
    logits = torch.full((3, 1, 2, 3), -5.0)
    logits[0, 0, 0, 0] = 2.0
    logits[1, 0, 0, 0] = 3.0  # beats object 0
    logits[2, 0, 1, 2] = 0.5
    logits[0, 0, 1, 1] = 0.0  # not > 0
    labels = merge_logits([4, 9, 11], logits)
    np.testing.assert_array_equal(labels, [[9, 0, 0], [0, 0, 11]])
    assert labels.dtype == np.uint16


def test_propagation_passes_cover_every_frame_once_from_its_nearest_key():
    n = 20
    passes = propagation_passes([12, 3, 7], n)
    covered = {}
    for step in passes:
        start, count = step.start, step.count
        frames = range(start, start - count - 1, -1) if step.reverse else range(start, start + count + 1)
        for f in frames:
            if f not in (3, 7, 12):
                assert f not in covered
            covered[f] = start
    assert sorted(covered) == list(range(n))
    for f, start in covered.items():
        assert abs(f - start) == min(abs(f - k) for k in (3, 7, 12))
    assert propagation_passes([0], 5) == [Pass(0, 4, False)]


def test_options_reach_the_segmenter_and_its_cache_key(tmp_path):
    checkpoint = tmp_path / "sam2.1_hiera_tiny.pt"
    checkpoint.write_bytes(b"x")  # looked up, not loaded until the model is needed
    options = SAM2Options(config=TINY, checkpoint=checkpoint, working_resolution=256, precision="bfloat16",
                          offload_state_to_cpu=True, frame_order="dataset", circular=False)
    segmenter = SAM2Segmenter.from_options(options, device="cpu")
    assert (segmenter.offload_state_to_cpu, segmenter.frame_order, segmenter.circular) == (True, "dataset", False)
    key = segmenter.cache_key()
    for part in ("image_size=256", "precision=autocast-bfloat16", "order=dataset", "circular=false", "plan="):
        assert part in key
    with pytest.raises(ValueError, match="precision"):
        SAM2Segmenter(TINY, checkpoint=checkpoint, precision="float16")
