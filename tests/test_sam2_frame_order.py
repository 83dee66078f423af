"""Capture order from file names and camera paths, and images read in their stored pixel order."""

import json

import cv2
import numpy as np
import pytest
from PIL import Image

from ipens_plugin.formats.dataset import DatasetError
from ipens_plugin.segmenters.capture_order import FrameOrderError, camera_path_breaks, capture_order, order_by_names
from ipens_plugin.segmenters.frames import DatasetFrameSource, ReorderedFrames


def circle(angles_deg, radius=1.0, height=0.0):
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, height)], axis=1)


def test_names_sort_by_their_numbers_as_numbers():
    paths = ["images/frame_10.jpg", "images/frame_2.jpg", "images/frame_1.jpg"]
    assert order_by_names(paths) == [2, 1, 0]  # not the text order, which puts 10 before 2
    stamps = ["IMG_20240611_101502.jpg", "IMG_20240611_095959.jpg", "IMG_20240612_000001.jpg"]
    assert order_by_names(stamps) == [1, 0, 2]
    assert order_by_names(["a.png", "b1.png"]) is None  # a name without a number: no order from names


def test_a_shuffled_orbit_is_sorted_by_name_and_closes_the_loop():
    rng = np.random.default_rng(0)
    n = 24
    shuffle = rng.permutation(n)
    paths = [f"images/frame_{k:05d}.png" for k in shuffle]
    order = capture_order(paths, circle(shuffle * 360.0 / n))
    assert [shuffle[i] for i in order.frames] == list(range(n))
    assert order.source == "file names" and order.closed_loop
    # three quarters of an orbit does not close; no poses: no check and no loop
    assert not capture_order(paths, circle(shuffle * 270.0 / n)).closed_loop
    assert capture_order(paths, None) == type(order)(order.frames, "file names", False)


def test_a_broken_camera_path_is_an_error_that_names_the_jump():
    n = 12
    angles = np.arange(n) * 360.0 / n
    # two rings: frames 0-5 low, 6-11 high; the step between them is far above a camera's nearest neighbour
    centres = np.concatenate([circle(angles[:6] * 2, height=0.0), circle(angles[:6] * 2, height=4.0)])
    paths = [f"images/frame_{k:05d}.png" for k in range(n)]
    with pytest.raises(FrameOrderError, match="frame_00005.png -> images/frame_00006.png"):
        capture_order(paths, centres)
    breaks, closed = camera_path_breaks(centres)
    assert breaks == [5] and not closed
    # names without numbers, listed out of order: the message says transforms.json order was used
    shuffle = np.random.default_rng(1).permutation(n)
    with pytest.raises(FrameOrderError, match="transforms.json order"):
        capture_order([f"images/view_{chr(97 + k)}.png" for k in shuffle], circle(angles[shuffle]))
    # repeated poses (a still camera) and tiny paths have nothing to judge by
    assert camera_path_breaks(np.zeros((5, 3))) == ([], False)
    assert camera_path_breaks(circle([0, 90])) == ([], False)


def test_reordered_frames_read_through(tmp_path):
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    frames = []
    for k in range(3):
        cv2.imwrite(str(root / "images" / f"f{k}.png"), np.full((4, 6, 3), 10 * k, dtype=np.uint8))
        frames.append({"file_path": f"images/f{k}.png", "transform_matrix": np.eye(4).tolist()})
    (root / "transforms.json").write_text(json.dumps({"fl_x": 5, "fl_y": 5, "cx": 3, "cy": 2, "w": 6, "h": 4,
                                                      "frames": frames}))
    view = ReorderedFrames(DatasetFrameSource(root), [2, 0, 1])
    assert len(view) == 3 and view.file_path(0) == "images/f2.png" and view.size_wh(1) == (6, 4)
    assert int(view.image(0)[0, 0, 0]) == 20 and int(view.image(2)[0, 0, 0]) == 10


def test_exif_orientation_is_ignored_like_nerfstudio_and_pil_do(tmp_path):
    # a portrait phone photo: pixels stored 60 wide and 40 high, EXIF orientation 6 ("rotate 90 to view")
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    pixels = np.zeros((40, 60, 3), dtype=np.uint8)
    pixels[:10, :20] = (250, 0, 0)  # a red patch top left in stored order
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(pixels).save(root / "images" / "frame_00000.jpg", exif=exif.tobytes(), quality=95)
    meta = {"fl_x": 50, "fl_y": 50, "cx": 30, "cy": 20, "w": 60, "h": 40,
            "frames": [{"file_path": "images/frame_00000.jpg", "transform_matrix": np.eye(4).tolist()}]}
    (root / "transforms.json").write_text(json.dumps(meta))
    assert cv2.imread(str(root / "images" / "frame_00000.jpg")).shape[:2] == (60, 40)  # OpenCV's default rotates
    try:
        image = DatasetFrameSource(root).image(0)
    except DatasetError as err:
        pytest.fail(f"the stored pixel order was not kept: {err}")
    stored = np.asarray(Image.open(root / "images" / "frame_00000.jpg").convert("RGB"))  # what nerfstudio trains on
    assert image.shape == (40, 60, 3)
    assert np.abs(image.astype(int) - stored).max() <= 2  # one JPEG, two decoders
    assert image[5, 10, 0] > 200 and image[35, 50, 0] < 50
