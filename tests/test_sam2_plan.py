"""What the SAM2 segmenter asks of SAM2, checked with a recording predictor that has SAM2's interface.

The fake follows sam2 1.1.0's own contract where it matters here: `add_new_points_or_box`
puts a box's corners before the points, divides by the video's (W, H) and scales by
`image_size`; `propagate_in_video` visits the frames `SAM2VideoPredictor.propagate_in_video`
visits for (start_frame_idx, max_frame_num_to_track, reverse) and yields (frame, obj_ids,
[N, 1, H, W] logits) in the order objects were first prompted. An object's logits are
`RADIUS_PX - distance` to its click on the frame the pass started from; an object with no
prompt there is lost (SAM2 restarts it without object pointers), so a frame carried from
another target's key frame shows up as a missing target.
"""

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import pytest
import torch

from ipens_plugin.formats.prompts import parse_prompts
from ipens_plugin.segmenters.capture_order import FrameOrderError
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.mask_cache import compute_key, mask_cache_key_parts
from ipens_plugin.segmenters.propagation_plan import plan_groups, propagation_passes
from ipens_plugin.segmenters.residual import ResidualConfig
from ipens_plugin.segmenters.sam2 import SAM2Segmenter, _SAM2Frames

W, H = 96, 40  # non-square, so a swapped x/y or a wrong scale lands elsewhere
N = 12
RADIUS_PX = 6.5  # no two integer pixels lie exactly on a disc's edge
LOST = -1024.0  # sam2's NO_OBJ_SCORE


class RecordingPredictor:
    """SAM2's video-predictor interface (module docstring); records every call."""

    def __init__(self, image_size: int = 64) -> None:
        self.image_size = image_size
        self.device = torch.device("cpu")
        self.adds: List[Tuple[int, int, int]] = []  # (state number, video frame, obj id)
        self.yields: List[Tuple[int, int, int]] = []  # (state number, video frame, pass start)
        self.images: Dict[int, Dict[int, float]] = {}  # state number -> video frame -> image checksum
        self.n_states = 0

    def _number(self, state: dict) -> int:
        if "fake" not in state:
            state["fake"] = {"number": self.n_states, "prompts": {}}
            self.n_states += 1
        return state["fake"]["number"]

    def add_new_points_or_box(self, inference_state, frame_idx, obj_id, points=None, labels=None,
                              clear_old_points=True, normalize_coords=True, box=None):
        number = self._number(inference_state)
        coords = np.zeros((0, 2)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 2)
        kinds = np.zeros(0) if labels is None else np.asarray(labels).reshape(-1)
        if box is not None:
            coords = np.concatenate([np.asarray(box, dtype=np.float64).reshape(2, 2), coords])
            kinds = np.concatenate([[2, 3], kinds])
        size = np.array([inference_state["video_width"], inference_state["video_height"]], dtype=np.float64)
        model = coords / size * self.image_size
        inference_state["fake"]["prompts"].setdefault(obj_id, {})[frame_idx] = (model, kinds)
        self.adds.append((number, int(frame_idx), int(obj_id)))

    def _logits(self, state: dict, obj_id: int, start: int) -> np.ndarray:
        prompt = state["fake"]["prompts"][obj_id].get(start)
        if prompt is None:
            return np.full((state["video_height"], state["video_width"]), LOST)
        model, kinds = prompt
        click = model[kinds == 1][0] if (kinds == 1).any() else model[:2].mean(axis=0)
        size = np.array([state["video_width"], state["video_height"]], dtype=np.float64)
        x, y = click / self.image_size * size
        ys, xs = np.mgrid[0 : state["video_height"], 0 : state["video_width"]]
        return RADIUS_PX - np.hypot(xs - x, ys - y)

    def propagate_in_video(self, inference_state, start_frame_idx=None, max_frame_num_to_track=None, reverse=False):
        number = self._number(inference_state)
        n = inference_state["num_frames"]
        start, count = start_frame_idx, max_frame_num_to_track
        if reverse:
            order = range(start, max(start - count, 0) - 1, -1) if start > 0 else []
        else:
            order = range(start, min(start + count, n - 1) + 1)
        obj_ids = list(inference_state["fake"]["prompts"])
        for frame in order:
            self.images.setdefault(number, {})[frame] = float(inference_state["images"][frame].double().sum())
            self.yields.append((number, frame, start))
            logits = np.stack([self._logits(inference_state, obj, start) for obj in obj_ids])
            yield frame, obj_ids, torch.from_numpy(logits).float()[:, None]


def fake_segmenter(predictor: RecordingPredictor, **options) -> SAM2Segmenter:
    segmenter = SAM2Segmenter("configs/sam2.1/sam2.1_hiera_t.yaml", device="cpu", random_init=True, **options)
    segmenter._predictor = predictor
    return segmenter


def orbit_dataset(root: Path, names: Sequence[str], angles_deg: Sequence[float]) -> Path:
    """A dataset whose frame k is `images/names[k]`, a camera on a circle at `angles_deg[k]`.

    Each image is one grey level, its name's rank among the names, so any mix-up of frames shows.
    """
    (root / "images").mkdir(parents=True, exist_ok=True)
    ranks = {name: k for k, name in enumerate(sorted(names))}
    frames = []
    for name, angle in zip(names, angles_deg):
        cv2.imwrite(str(root / "images" / name), np.full((H, W, 3), 20 + 9 * ranks[name], dtype=np.uint8))
        a = np.radians(angle)
        c2w = np.eye(4)
        c2w[:3, 3] = [np.cos(a), np.sin(a), 0.2]
        frames.append({"file_path": f"images/{name}", "transform_matrix": c2w.tolist()})
    meta = {"fl_x": 50.0, "fl_y": 50.0, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def frame_names(n: int = N) -> List[str]:
    return [f"frame_{k:05d}.png" for k in range(n)]


def full_orbit(n: int = N) -> List[float]:
    return [k * 360.0 / n for k in range(n)]


# ids out of order; clicks near the corners; target 2 overlaps target 5 on purpose (another group).
# Frames are capture positions: the k-th name of frame_names().
CLICKS = {
    9: {0: (90, 3), 6: (4, 36)},
    2: {3: (66, 13)},
    5: {0: (60, 10), 6: (30, 30)},
    4: {9: (10, 4)},
}


def prompts_for(frames: DatasetFrameSource, clicks=CLICKS):
    """Prompts naming their images (so they follow the images through any shuffle); target 9 adds a box."""
    def image(position: int) -> dict:
        return {"image": f"images/{frame_names()[position]}"}

    targets = []
    for target_id, per_frame in clicks.items():
        prompts = [{**image(frame), "points": [[x, y], [x + 20 if x < 50 else x - 20, y]], "point_labels": [1, 0]}
                   for frame, (x, y) in per_frame.items()]
        targets.append({"id": target_id, "label": "leaf", "prompts": prompts})
    if 9 in clicks:  # SAM2 takes the box corners first, then the points
        frame, (x, y) = next(iter(clicks[9].items()))
        targets[0]["prompts"].append({**image(frame), "box": [x - 5, 0, W - 1, y + 8]})
    return parse_prompts({"version": 1, "targets": targets}, frames.dataset.file_paths, frames.dataset.sizes_wh)


def nearest_key(frame: int, keys: Sequence[int], n: int, circular: bool) -> int:
    """The documented rule: the nearest key frame, round the loop when circular; a frame midway takes the earlier."""
    def ahead(a: int, b: int) -> int:  # frames from a forward to b
        return (b - a) % n if circular else (b - a if b >= a else n * 10)
    best = None
    for key in keys:
        forward = ahead(key, frame)  # carried forward from key
        backward = ahead(frame, key)  # carried in reverse from key
        for distance, tie in ((forward, 0), (backward, 1)):
            if best is None or (distance, tie) < best[:2]:
                best = (distance, tie, key)
    return best[2]


def expected_labels(clicks, frame: int, n: int, circular: bool, order: Sequence[int]) -> np.ndarray:
    """Label image of `frame`: each target's disc from its own nearest key frame; the largest logit wins."""
    ys, xs = np.mgrid[0:H, 0:W]
    ids = list(clicks)
    scores = []
    for target_id in ids:
        positions = {order.index(k): k for k in clicks[target_id]}
        key = positions[nearest_key(order.index(frame), sorted(positions), n, circular)]
        x, y = clicks[target_id][key]
        scores.append(RADIUS_PX - np.hypot(xs - x, ys - y))
    scores = np.stack(scores)
    best = scores.argmax(axis=0)
    return np.where(scores.max(axis=0) > 0, np.array(ids)[best], 0).astype(np.uint16)


@pytest.mark.parametrize("closed", [True, False])
def test_every_target_comes_from_its_own_nearest_key_frame_where_it_was_clicked(tmp_path, closed):
    # a full orbit closes the loop; a half orbit does not (its last camera is 165 degrees from the first)
    angles = full_orbit() if closed else [k * 180.0 / N for k in range(N)]
    frames = DatasetFrameSource(orbit_dataset(tmp_path / "data", frame_names(), angles))
    predictor = RecordingPredictor()
    labels = fake_segmenter(predictor).segment(frames, prompts_for(frames))

    assert sorted(labels) == list(range(N))
    for frame in range(N):
        np.testing.assert_array_equal(labels[frame], expected_labels(CLICKS, frame, N, closed, list(range(N))),
                                      err_msg=f"frame {frame}")
    # the clicked pixel of every target on its key frame carries its id (no swap, no double scaling)
    for target_id, per_frame in CLICKS.items():
        for frame, (x, y) in per_frame.items():
            assert labels[frame][y, x] == target_id

    # one inference state per key-frame set ({0, 6}: 9 and 5; {3}: 2; {9}: 4), each (target, frame) sent
    # once, frame by frame, so each state runs the image encoder on each of its key frames once
    assert predictor.n_states == 3
    sent = [(obj, frame) for _, frame, obj in predictor.adds]
    assert len(sent) == len(set(sent)) == sum(len(v) for v in CLICKS.values())
    for number in range(predictor.n_states):
        frames_sent = [frame for state, frame, _ in predictor.adds if state == number]
        assert frames_sent == sorted(frames_sent)
        # every state reaches every frame, key frames at most twice (their reverse and forward pass)
        reached = [frame for state, frame, _ in predictor.yields if state == number]
        assert set(reached) == set(range(N))
        assert all(reached.count(f) == 1 or f in frames_sent for f in set(reached))


def test_shuffled_transforms_json_is_put_back_in_capture_order(tmp_path):
    shuffle = np.random.default_rng(1).permutation(N).tolist()
    ordered = orbit_dataset(tmp_path / "ordered", frame_names(), full_orbit())
    shuffled = orbit_dataset(tmp_path / "shuffled", [frame_names()[k] for k in shuffle], [full_orbit()[k] for k in shuffle])
    expected = _SAM2Frames(DatasetFrameSource(ordered), 64, torch.device("cpu"), (H, W))
    checksums = {float(expected[k].double().sum()): k for k in range(N)}
    results = {}
    for name, root in (("ordered", ordered), ("shuffled", shuffled)):
        frames = DatasetFrameSource(root)
        predictor = RecordingPredictor(image_size=64)
        labels = fake_segmenter(predictor).segment(frames, prompts_for(frames))
        results[name] = {frames.file_path(k): image for k, image in labels.items()}
        # SAM2's time runs in file-name order: video frame j + 1 of every state is the capture successor of frame j
        for seen in predictor.images.values():
            captured = [checksums[seen[j]] for j in sorted(seen)]
            assert len(captured) == N and all((b - a) % N == 1 for a, b in zip(captured, captured[1:]))
    assert results["ordered"].keys() == results["shuffled"].keys()
    for path, image in results["ordered"].items():
        np.testing.assert_array_equal(results["shuffled"][path], image, err_msg=path)


def test_shuffled_frames_without_frame_numbers_fail_with_a_clear_message(tmp_path):
    names = [f"view_{chr(ord('a') + k)}.png" for k in range(N)]  # no numbers to sort by
    shuffle = np.random.default_rng(2).permutation(N).tolist()
    root = orbit_dataset(tmp_path / "data", [names[k] for k in shuffle], [full_orbit()[k] for k in shuffle])
    frames = DatasetFrameSource(root)
    one_click = parse_prompts({"version": 1, "targets": [{"id": 1, "label": "leaf", "prompts": [
        {"frame": 0, "points": [[10, 10]], "point_labels": [1]}]}]}, frames.dataset.file_paths, frames.dataset.sizes_wh)
    predictor = RecordingPredictor()
    with pytest.raises(FrameOrderError, match="not the capture order") as err:
        fake_segmenter(predictor).segment(frames, one_click)
    assert "frame-order dataset" in str(err.value) and "transforms.json order" in str(err.value)
    assert predictor.adds == [] and predictor.yields == []
    # --pipeline.sam2.frame-order dataset takes the order as given
    labels = fake_segmenter(RecordingPredictor(), frame_order="dataset").segment(frames, one_click)
    assert sorted(labels) == list(range(N))
    # and the same frames listed in capture order are accepted as they are
    frames = DatasetFrameSource(orbit_dataset(tmp_path / "ok", names, full_orbit()))
    assert sorted(fake_segmenter(RecordingPredictor()).segment(frames, one_click)) == list(range(N))


def test_circular_setting_overrides_the_cameras(tmp_path):
    frames = DatasetFrameSource(orbit_dataset(tmp_path / "data", frame_names(), full_orbit()))
    # target 3: frame 11 is 3 frames round the seam from key 2 and 5 after key 6
    clicks = {1: {4: (10, 10)}, 3: {2: (80, 30), 6: (50, 20)}}
    results = {}
    for circular in (True, False):
        labels = fake_segmenter(RecordingPredictor(), circular=circular).segment(frames, prompts_for(frames, clicks))
        for frame in range(N):
            np.testing.assert_array_equal(labels[frame], expected_labels(clicks, frame, N, circular, list(range(N))))
        results[circular] = labels[11]
    assert results[True][30, 80] == 3 and results[False][20, 50] == 3


@pytest.mark.parametrize("n", [1, 2, 5, 12, 13])
def test_group_plans_cover_every_frame_once_from_the_nearest_key(n):
    rng = np.random.default_rng(n)
    capture = rng.permutation(n).tolist()
    for circular in (False, True):
        for trial in range(8):
            keys = sorted(set(rng.integers(0, n, size=int(rng.integers(1, 4))).tolist()))
            plan = plan_groups({7: keys}, capture, circular)[0]
            assert sorted(plan.video_frames) == list(range(n))
            source = {}
            for step in plan.passes:
                span = (range(step.start, step.start - step.count - 1, -1) if step.reverse
                        else range(step.start, step.start + step.count + 1))
                assert plan.video_frames[step.start] in keys
                for j in span:
                    frame = plan.video_frames[j]
                    assert frame not in source or frame in keys
                    source[frame] = plan.video_frames[step.start]
            assert sorted(source) == list(range(n))
            positions = sorted(capture.index(k) for k in keys)
            for frame, key in source.items():
                expected = capture[nearest_key(capture.index(frame), positions, n, circular)]
                assert key == expected, (keys, circular, frame)


def test_cache_key_holds_precision_plan_and_cameras(tmp_path):
    root = orbit_dataset(tmp_path / "data", [f"frame_{k:05d}.png" for k in range(N)], [k * 30.0 for k in range(N)])
    frames = DatasetFrameSource(root)
    prompts = prompts_for(frames)
    keys = {}
    for name, options in (("cpu", {}), ("bf16", {"precision": "bfloat16"}), ("open", {"circular": False})):
        segmenter = fake_segmenter(RecordingPredictor(), **options)
        keys[name] = compute_key(mask_cache_key_parts(frames.dataset, prompts, segmenter, ResidualConfig()))
    assert len(set(keys.values())) == 3
    key = fake_segmenter(RecordingPredictor()).cache_key()
    assert "precision=float32" in key and "plan=2" in key and "fill_holes=off" in key
    assert "precision=autocast-bfloat16" in fake_segmenter(RecordingPredictor(), precision="bfloat16").cache_key()
    # the cameras decide the capture-order check and whether the orbit closes: moving them changes the key
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][3]["transform_matrix"][0][3] += 0.5
    (root / "transforms.json").write_text(json.dumps(meta))
    moved = DatasetFrameSource(root)
    segmenter = fake_segmenter(RecordingPredictor())
    assert compute_key(mask_cache_key_parts(moved.dataset, prompts, segmenter, ResidualConfig())) != keys["cpu"]
