"""YOLOv11-seg decoding and positive-negative-positive prompts, on a real ONNX graph.

The graph is a small torch module exported with torch.onnx.export: it emits planted
anchors (boxes, class scores, mask coefficients) and prototypes that draw known shapes, in
the exact layout of a YOLOv11-seg export (output0 [1, 4+nc+32, 8400], output1 [1, 32, 160,
160]). Expected boxes, masks and points are worked out by hand below from the planted
values and the letterbox of a 1280x720 image (scale 0.5, 140 grey rows above).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Optional

import cv2
import numpy as np
import onnx
import pytest
import torch

from ipens_plugin.prompting.autoprompt.cli import main as autoprompt_main
from ipens_plugin.prompting.autoprompt.pnp_points import NEGATIVE_ANGLES_DEG, pnp_points
from ipens_plugin.prompting.autoprompt.yolo_onnx import YoloSegModel, letterbox
from ipens_plugin.formats.prompts import load_prompts

NC = 2
NAMES = {0: "leaf", 1: "panicle"}
IMAGE_W, IMAGE_H = 1280, 720


class PlantedYolo(torch.nn.Module):
    """Outputs fixed predictions; the image enters the graph (times zero) so it is a real input."""

    def __init__(self, pred: np.ndarray, protos: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("pred", torch.from_numpy(pred))
        self.register_buffer("protos", torch.from_numpy(protos))

    def forward(self, images: torch.Tensor):
        touch = images.mean() * 0.0
        return self.pred + touch, self.protos + touch


def planted_outputs(size: int = 640):
    """Planted anchors and prototypes, laid out for a 640 input and scaled to `size`, so that
    in image pixels every input size gives the same boxes and shapes."""
    k = size / 640.0
    n_anchors = sum((size // s) ** 2 for s in (8, 16, 32))
    ps = size // 4
    pred = np.zeros((1, 4 + NC + 32, n_anchors), np.float32)
    pred[0, 0:4, :] = np.array([320, 320, 10, 10], np.float32)[:, None]
    pred[0, 4:6, :] = 0.01

    def plant(anchor: int, box, cls: int, score: float, proto: Optional[int]) -> None:
        pred[0, 0:4, anchor] = np.asarray(box, np.float32) * k
        pred[0, 4 + cls, anchor] = score
        if proto is not None:
            pred[0, 4 + NC + proto, anchor] = 1.0

    protos = np.zeros((1, 32, ps, ps), np.float32)
    jy, jx = (np.mgrid[0:ps, 0:ps].astype(np.float32) + 0.5) / k  # pixel centres, in 160-grid units
    # Prototype 0: a rectangle, proto px x in [40, 60), y in [70, 80).
    protos[0, 0] = np.where((jx > 40) & (jx < 60) & (jy > 70) & (jy < 80), 8.0, -8.0)
    # Prototype 1: a disc of radius 15 around (51, 75), as a signed distance (bilinear-exact).
    protos[0, 1] = 15.0 - np.hypot(jx - 51, jy - 75)
    # Prototype 2: a ring of radius 10 +- 4 around (125, 62.5): its centroid is in the hole.
    protos[0, 2] = 4.0 - np.abs(np.hypot(jx - 125, jy - 62.5) - 10.0)
    plant(10, (200, 300, 100, 80), 0, 0.90, 0)  # D1 leaf
    plant(11, (205, 302, 100, 80), 0, 0.80, 0)  # same class, IoU ~0.87 with D1 -> suppressed
    plant(12, (205, 302, 100, 80), 1, 0.70, 1)  # D3 panicle: same box, other class -> kept
    plant(13, (500, 250, 128, 128), 1, 0.85, 2)  # D4 panicle ring
    plant(14, (400, 400, 50, 50), 0, 0.20, 0)  # below conf 0.25
    return pred, protos


def export(path: Path, size: int = 640, names: Optional[Dict[int, str]] = NAMES) -> Path:
    pred, protos = planted_outputs(size)
    module = PlantedYolo(pred, protos).eval()
    torch.onnx.export(
        module, (torch.zeros(1, 3, size, size),), str(path),
        input_names=["images"], output_names=["output0", "output1"], opset_version=17, dynamo=False,
    )
    if names is not None:
        model = onnx.load(str(path))
        entry = model.metadata_props.add()
        entry.key, entry.value = "names", repr(names)
        onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return export(tmp_path_factory.mktemp("onnx") / "planted.onnx")


@pytest.fixture(scope="module")
def detections(model_path):
    model = YoloSegModel(model_path)
    image = np.full((IMAGE_H, IMAGE_W, 3), 90, np.uint8)
    return model, model.predict(image, conf=0.25, iou=0.7)


def test_letterbox_keeps_aspect_and_pads_114():
    image = np.full((IMAGE_H, IMAGE_W, 3), 7, np.uint8)
    canvas, lb = letterbox(image, (640, 640))
    assert canvas.shape == (640, 640, 3)
    assert (lb.scale, lb.pad_x, lb.pad_y) == (0.5, 0, 140)
    assert (canvas[:140] == 114).all() and (canvas[500:] == 114).all() and (canvas[140:500] == 7).all()
    assert np.allclose(lb.to_image([[150, 260]]), [[300, 240]])


def test_model_layout_and_metadata(detections):
    model, _ = detections
    outs = {o.name: o.shape for o in model.session.get_outputs()}
    assert outs["output0"] == [1, 4 + NC + 32, 8400] and outs["output1"] == [1, 32, 160, 160]
    assert model.input_wh == (640, 640) and model.n_classes == 2 and model.names == NAMES


def test_decoded_boxes_scores_classes(detections):
    _, dets = detections
    # Conf filter drops anchor 14 and the background; class-wise NMS drops anchor 11 only.
    assert [(d.class_id, round(d.score, 3)) for d in dets] == [(0, 0.9), (1, 0.85), (1, 0.7)]
    # Letterbox px (cx, cy, w, h) -> xyxy -> image px: x / 0.5, (y - 140) / 0.5.
    assert np.allclose(dets[0].box_px, (300, 240, 500, 400))
    assert np.allclose(dets[1].box_px, (872, 92, 1128, 348))
    assert np.allclose(dets[2].box_px, (310, 244, 510, 404))


def test_masks_in_image_pixels(detections):
    _, dets = detections
    v, u = np.mgrid[0:IMAGE_H, 0:IMAGE_W]
    cu, cv_ = u + 0.5, v + 0.5
    # Rectangle: proto x in (40, 60) -> image x in (320, 480); proto y in (70, 80) -> letterbox
    # (280, 320) -> image (280, 360). Bilinear crossing lies exactly on those edges; only the
    # corners round off (there the value mixes three outside prototype pixels with one inside).
    rect = (cu > 320) & (cu < 480) & (cv_ > 280) & (cv_ < 360)
    assert not (dets[0].mask & ~rect).any()
    missing_y, missing_x = np.nonzero(rect & ~dets[0].mask)
    near_x = np.minimum(np.abs(missing_x + 0.5 - 320), np.abs(missing_x + 0.5 - 480))
    near_y = np.minimum(np.abs(missing_y + 0.5 - 280), np.abs(missing_y + 0.5 - 360))
    assert len(missing_x) < 40 and (near_x < 4).all() and (near_y < 4).all()
    # Disc: centre proto (51, 75) -> image (408, 320), radius 15 * 8 = 120; cropped to the box.
    disc = np.hypot(cu - 408, cv_ - 320) < 120
    in_box = (cu >= 310) & (cu < 510) & (cv_ >= 244) & (cv_ < 404)
    expected = disc & in_box
    assert not np.array_equal(disc, expected)  # the box really crops the disc
    diff = dets[2].mask ^ expected
    assert diff.sum() <= 0.01 * expected.sum()
    assert not (dets[2].mask & ~in_box).any()
    # Ring: centre proto (125, 62.5) -> image (1000, 220), radius 80 +- 32, inside its box.
    rho = np.hypot(cu - 1000, cv_ - 220)
    ring = np.abs(rho - 80) < 32
    assert (dets[1].mask ^ ring).sum() <= 0.01 * ring.sum()


def _ray_exit(cx: float, cy: float, angle_deg: float, x0: int, y0: int, x1: int, y1: int) -> float:
    """Distance from (cx, cy) along the image-angle ray to the last pixel of [x0..x1] x [y0..y1]."""
    dx, dy = np.cos(np.radians(angle_deg)), -np.sin(np.radians(angle_deg))
    ts = []
    for d, c, lo, hi in ((dx, cx, x0, x1), (dy, cy, y0, y1)):
        if abs(d) > 1e-9:
            ts.append(((hi if d > 0 else lo) - c) / d)
    return min(ts)


def test_pnp_points_on_the_rectangle(detections):
    _, dets = detections
    leaf = dets[0]
    pts = pnp_points(leaf.mask, leaf.box_px, grid_size=3, radius=1, grid_mode="scaled")
    labels = pts.labels.tolist()
    assert labels == [1, 0, 0, 0, 0, 0, 1, 1]
    points = pts.points_px.astype(int)
    # Mask pixels x 320..479, y 280..359: contour centroid (399.5, 319.5) -> (400, 320).
    assert points[0].tolist() == [400, 320]
    # Negatives: on the five rays, margin max(3, 0.05 * hypot(200, 160)) beyond the rectangle.
    margin = 0.05 * np.hypot(200, 160)
    for (x, y), angle in zip(points[1:6], NEGATIVE_ANGLES_DEG):
        t = _ray_exit(400, 320, angle, 320, 280, 479, 359) + margin
        ex, ey = 400 + t * np.cos(np.radians(angle)), 320 - t * np.sin(np.radians(angle))
        assert abs(x - ex) <= 1.5 and abs(y - ey) <= 1.5, (angle, x, y, ex, ey)
        assert not leaf.mask[y, x]
    # Positives: spacing min(200, 160) / 4 = 40; of the 3x3 grid only the middle row is
    # strictly inside (y = 280 is on the contour, y = 360 outside).
    assert sorted(map(tuple, points[6:].tolist())) == [(360, 320), (440, 320)]
    # The paper's literal loop range(-1, 2, 3) gives offsets [-1] on each axis.
    lit = pnp_points(leaf.mask, leaf.box_px, grid_mode="literal")
    assert lit.points_px[6:].astype(int).tolist() == [[399, 320], [400, 319]]
    assert np.allclose(pts.box_px, leaf.box_px)


def test_pnp_centre_falls_back_inside_a_ring(detections):
    _, dets = detections
    ring = dets[1]
    pts = pnp_points(ring.mask, ring.box_px)
    x, y = pts.points_px[0].astype(int)
    assert ring.mask[y, x]  # the centroid (1000, 220) is in the hole; the fallback is not
    assert abs(np.hypot(x + 0.5 - 1000, y + 0.5 - 220) - 80) < 4  # on the ring's medial circle
    for (nx, ny), lab in zip(pts.points_px.astype(int), pts.labels):
        assert ring.mask[ny, nx] == bool(lab)


def test_input_size_read_from_model(tmp_path):
    model = YoloSegModel(export(tmp_path / "small.onnx", size=320, names=None))
    outs = [o.shape for o in model.session.get_outputs()]
    assert model.input_wh == (320, 320) and model.names is None
    assert outs == [[1, 4 + NC + 32, 2100], [1, 32, 80, 80]]
    dets = model.predict(np.zeros((IMAGE_H, IMAGE_W, 3), np.uint8))
    # Scale 0.25 and 70 grey rows, boxes planted at half the 640 values: the same image boxes.
    assert np.allclose(dets[0].box_px, (300, 240, 500, 400))
    v, u = np.mgrid[0:IMAGE_H, 0:IMAGE_W] + 0.5
    rect = (u > 320) & (u < 480) & (v > 280) & (v < 360)
    assert (dets[0].mask ^ rect).sum() <= 0.02 * rect.sum()


def _dataset(root: Path, n: int = 2) -> Path:
    (root / "images").mkdir(parents=True)
    frames = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"frame_{i:05d}.png"), np.full((IMAGE_H, IMAGE_W, 3), 90, np.uint8))
        frames.append({"file_path": f"images/frame_{i:05d}.png", "transform_matrix": np.eye(4).tolist()})
    meta = {"fl_x": 1000, "fl_y": 1000, "cx": 640, "cy": 360, "w": IMAGE_W, "h": IMAGE_H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def test_cli_writes_a_valid_prompts_file(tmp_path, model_path, capsys):
    data = _dataset(tmp_path / "data")
    out = tmp_path / "prompts.json"
    argv = [str(data), "--model", str(model_path), "--frames", "0,1", "--output", str(out)]
    assert autoprompt_main(argv) == 0
    ds_paths = [f"images/frame_{i:05d}.png" for i in range(2)]
    prompts = load_prompts(out, ds_paths, [(IMAGE_W, IMAGE_H)] * 2)
    assert [t.label for t in prompts.targets] == ["leaf", "panicle", "panicle"] * 2
    assert prompts.ids == [1, 2, 3, 4, 5, 6] and prompts.key_frames() == [0, 1]
    first = prompts.targets[0].prompts[0]
    assert first.points_px[0].tolist() == [400, 320] and first.box_px == (300, 240, 500, 400)
    # An existing output is never replaced silently.
    before = out.read_text()
    assert autoprompt_main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_text() == before
    assert autoprompt_main(argv + ["--overwrite", "--frames", "1"]) == 0
    assert load_prompts(out, ds_paths, [(IMAGE_W, IMAGE_H)] * 2).key_frames() == [1]


def test_cli_needs_names_without_metadata(tmp_path, capsys):
    data = _dataset(tmp_path / "data", n=1)
    bare = export(tmp_path / "bare.onnx", names=None)
    out = tmp_path / "p.json"
    argv = [str(data), "--model", str(bare), "--frames", "0", "--output", str(out)]
    assert autoprompt_main(argv) == 2 and "--names" in capsys.readouterr().err and not out.exists()
    assert autoprompt_main(argv + ["--names", "stem,grain"]) == 0
    assert [t["label"] for t in json.loads(out.read_text())["targets"]] == ["stem", "grain", "grain"]
    assert autoprompt_main([str(data), "--model", str(bare), "--frames", "5", "--output", str(tmp_path / "q.json")]) == 2


def test_pnp_grid_on_a_thin_diagonal_leaf():
    """A 100x100 box holding a thin diagonal leaf: the polygon test keeps the grid on the leaf."""
    v, u = np.mgrid[0:100, 0:100]
    leaf = np.abs(u - v) < 6
    pts = pnp_points(leaf, (0.0, 0.0, 100.0, 100.0))
    points = pts.points_px.astype(int)
    assert points[0].tolist() == [50, 50]
    # Spacing max(3, 100 / 4) = 25: of the 8 grid offsets only (-25, -25) and (25, 25) are on the leaf.
    positives = sorted(map(tuple, points[pts.labels == 1][1:].tolist()))
    assert positives == [(25, 25), (75, 75)]
    # The upward ray leaves the leaf at y = 45 (5 px up), the margin is 0.05 * hypot(100, 100).
    negatives = points[pts.labels == 0]
    assert len(negatives) == 5 and negatives[0].tolist() == [50, int(round(50 - 5 - 0.05 * np.hypot(100, 100)))]
    assert not leaf[negatives[:, 1], negatives[:, 0]].any()
