"""The real SAM2 model (randomly initialised hiera-t, no checkpoint): what reaches it, and its dtypes."""

import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("sam2")

from ipens_plugin.formats.prompts import parse_prompts
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.sam2 import SAM2Segmenter, build_predictor, init_state_from_frames, precision_context
from segmenter_helpers import moving_discs, write_dataset

W, H = 96, 40  # non-square
N_FRAMES = 6
TINY = "configs/sam2.1/sam2.1_hiera_t.yaml"
SIZE = 64  # the smallest working resolution: a test of meaning, not of masks


def test_prompts_reach_track_step_in_model_pixels_once_per_key_frame(tmp_path):
    torch.manual_seed(0)
    frames = DatasetFrameSource(write_dataset(tmp_path / "data", moving_discs(4, W, H)), cache_size=4)
    box = [70, 1, 95, 20]
    doc = {"version": 1, "targets": [
        {"id": 9, "label": "grain", "prompts": [
            {"frame": 0, "points": [[93, 2], [80, 5]], "point_labels": [1, 0]},
            {"frame": 0, "box": box},
            {"frame": 3, "points": [[5, 37]], "point_labels": [1]}]},
        {"id": 2, "label": "leaf", "prompts": [
            {"frame": 3, "points": [[48, 20]], "point_labels": [1]},
            {"frame": 0, "points": [[30, 33]], "point_labels": [1]}]},
    ]}
    prompts = parse_prompts(doc, frames.dataset.file_paths, frames.dataset.sizes_wh)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        segmenter = SAM2Segmenter(TINY, working_resolution=SIZE, random_init=True, device="cpu")
        predictor = segmenter.predictor
    assert predictor.fill_hole_area == 0  # its kernel is CUDA-only
    assert not [w for w in caught if "_C" in str(w.message)]  # and on a CPU nothing warns about it

    seen, encoded, phase = [], [], ["prompting"]
    track_step, forward_image, propagate = predictor.track_step, predictor.forward_image, predictor.propagate_in_video

    def spy_track_step(*args, **kwargs):
        if kwargs.get("point_inputs") is not None:
            seen.append((kwargs["frame_idx"], kwargs["point_inputs"]["point_coords"][0].cpu().numpy().copy()))
        return track_step(*args, **kwargs)

    def spy_forward_image(image):
        encoded.append(phase[0])
        return forward_image(image)

    def spy_propagate(*args, **kwargs):
        phase[0] = "propagating"
        yield from propagate(*args, **kwargs)

    predictor.track_step, predictor.forward_image, predictor.propagate_in_video = (
        spy_track_step, spy_forward_image, spy_propagate)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        labels = segmenter.segment(frames, prompts)
    assert not [w for w in caught if "_C" in str(w.message)]

    def model_px(points):  # SAM2's own mapping: pixels / [W, H] * image_size
        return np.asarray(points, dtype=np.float64) / [W, H] * SIZE

    expected = [
        (0, model_px([box[:2], box[2:], [93, 2], [80, 5]])),  # a box's corners come first
        (3, model_px([[5, 37]])),
        (3, model_px([[48, 20]])),
        (0, model_px([[30, 33]])),
    ]
    assert len(seen) == len(expected)  # each (target, frame) once
    for frame, coords in expected:
        assert sum(f == frame and c.shape == coords.shape and np.allclose(c, coords, atol=1e-4) for f, c in seen) == 1
    # both targets share key frames {0, 3}: prompted frame by frame, the image encoder runs once per key frame
    assert encoded.count("prompting") == 2
    assert sorted(labels) == list(range(4))
    for image in labels.values():
        assert image.shape == (H, W) and image.dtype == np.uint16 and set(np.unique(image)) <= {0, 2, 9}


def test_prompt_calls_without_returned_masks_track_the_same(tmp_path, monkeypatch):
    # IPENS's predictor skips the all-object, full-resolution masks SAM2's prompt calls return;
    # with SAM2's own consolidation back in place every label image is the same
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    frames = DatasetFrameSource(write_dataset(tmp_path / "data", moving_discs(3, W, H)), cache_size=3)
    doc = {"version": 1, "targets": [
        {"id": 1, "label": "leaf", "prompts": [{"frame": 0, "points": [[20, 20]], "point_labels": [1]},
                                               {"frame": 2, "points": [[40, 20]], "point_labels": [1]}]},
        {"id": 2, "label": "leaf", "prompts": [{"frame": 0, "box": [60, 5, 90, 30]}]}]}
    prompts = parse_prompts(doc, frames.dataset.file_paths, frames.dataset.sizes_wh)
    torch.manual_seed(1)
    segmenter = SAM2Segmenter(TINY, working_resolution=SIZE, random_init=True, device="cpu")
    ours = segmenter.segment(frames, prompts)
    monkeypatch.setattr(type(segmenter.predictor), "_consolidate_temp_output_across_obj",
                        SAM2VideoPredictor._consolidate_temp_output_across_obj)
    theirs = segmenter.segment(frames, prompts)
    assert sorted(ours) == sorted(theirs) == list(range(3))
    for frame in ours:
        np.testing.assert_array_equal(ours[frame], theirs[frame])
    assert any(image.any() for image in ours.values())  # something was segmented to compare


def reverse_from_an_unprompted_key_frame(predictor, state):
    """Object 3 prompted on frame 1, object 7 on frame 4, then a reverse pass from 4.

    At frame 3 object 3 has no prompt at or after it, so with `only_obj_ptrs_in_the_past_for_eval`
    no float32 object pointer joins its memory: the memory is SAM2's stored bfloat16 features alone.
    """
    with torch.inference_mode():
        predictor.add_new_points_or_box(state, frame_idx=1, obj_id=3, points=np.array([[24.0, 20.0]], np.float32),
                                        labels=np.array([1], np.int32))
        predictor.add_new_points_or_box(state, frame_idx=4, obj_id=7, points=np.array([[70.0, 13.0]], np.float32),
                                        labels=np.array([1], np.int32))
        out = list(predictor.propagate_in_video(state, start_frame_idx=4, max_frame_num_to_track=1, reverse=True))
    assert [f for f, _, _ in out] == [4, 3]
    return state["output_dict_per_obj"][0]["non_cond_frame_outputs"][3]["maskmem_features"].dtype


def test_reverse_pass_from_a_key_frame_without_the_objects_prompt_keeps_one_dtype(tmp_path, monkeypatch):
    from sam2.build_sam import build_sam2_video_predictor

    torch.manual_seed(0)
    frames = DatasetFrameSource(write_dataset(tmp_path / "data", moving_discs(N_FRAMES, W, H)), cache_size=N_FRAMES)
    # the case is real: SAM2's own predictor, without autocast, mixes dtypes in memory attention
    plain = build_sam2_video_predictor(TINY, None, device="cpu", hydra_overrides_extra=[f"++model.image_size={SIZE}"])
    plain.fill_hole_area = 0
    with pytest.raises(RuntimeError, match="dtype"):
        reverse_from_an_unprompted_key_frame(plain, init_state_from_frames(plain, frames))

    ours = build_predictor(TINY, device="cpu", image_size=SIZE, random_init=True)
    # no autocast, and the model reports a CUDA device (as on a GPU; after init_state SAM2 takes
    # its devices from the state and the tensors): no CPU-only workaround may be what saves it
    state = init_state_from_frames(ours, frames)
    monkeypatch.setattr(type(ours), "device", property(lambda self: torch.device("cuda")))
    assert reverse_from_an_unprompted_key_frame(ours, state) == torch.float32
    monkeypatch.undo()

    # under autocast (what CUDA runs by default; here the CPU's) the memory stays bfloat16 and mixes nothing
    with precision_context("bfloat16", "cpu"):
        assert reverse_from_an_unprompted_key_frame(ours, init_state_from_frames(ours, frames)) == torch.bfloat16
