"""The capture rig (`ipens-rig`): pose conventions, alignment, orbit fitting, key frames, and real SfM runs.

The SfM cases run pycolmap for real on small rendered orbits (24 frames at 320x240): the team's
scene generator (`ipens_plugin.synth`, rendered as a video) for the pose and scale targets, and
a ray-cast textured room (`ipens_plugin.synth.boxscene`, exact depth) for RealSense recordings.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.rig.cli import main
from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.frames import select_keyframes, sharpness, window_of
from ipens_plugin.rig.geometry import (
    Similarity,
    c2w_gl_to_w2c_cv,
    compare_poses,
    depth_scale_ratio,
    fit_circle_3d,
    orbit_frame,
    rotation_angle_deg,
    umeyama,
    w2c_cv_to_c2w_gl,
)
from ipens_plugin.rig.marker import detect_markers, marker_scale
from ipens_plugin.rig.realsense import open_bag, pair_by_timestamp, write_recording
from ipens_plugin.rig.sfm import orbit_pairs
from ipens_plugin.rig.sources import RawFrame
from ipens_plugin.synth.boxscene import BoxScene, orbit_c2w_gl, render
from ipens_plugin.synth.generate import generate_scene

W, H, F = 320, 240, 260.0
N_VIEWS = 24
RADIUS, HEIGHT = 30.0, 15.0
MARKER_CM = 10.0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()


# --- conventions -------------------------------------------------------------------------------


def test_colmap_to_nerfstudio_projects_the_same_pixels():
    """A point projected by pycolmap (OpenCV camera, world-to-camera) lands on the same pixel through the
    converted camera-to-world matrix with nerfstudio's OpenGL pinhole (camera looks down -z, y up)."""
    rng = np.random.default_rng(0)
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 0.0, W, H)
    camera.params = [F, F * 1.1, W / 2 + 3.0, H / 2 - 5.0]
    fx, fy, cx, cy = camera.params
    for _ in range(5):
        w2c = pycolmap.Rigid3d(pycolmap.Rotation3d(random_rotation(rng)), rng.normal(size=3))
        c2w_gl = w2c_cv_to_c2w_gl(w2c.matrix())
        # Points in front of the camera, given in camera coordinates then moved to the world.
        cam_pts = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20), rng.uniform(2, 5, 20)])
        world = (cam_pts - w2c.translation) @ w2c.rotation.matrix()
        expected = camera.img_from_cam(w2c * world)
        # nerfstudio side: into the OpenGL camera frame, then x = fx X/(-Z) + cx, y = -fy Y/(-Z) + cy.
        gl = (world - c2w_gl[:3, 3]) @ c2w_gl[:3, :3]
        assert np.all(gl[:, 2] < 0), "the camera must look down -z in OpenGL"
        got = np.column_stack([fx * gl[:, 0] / -gl[:, 2] + cx, -fy * gl[:, 1] / -gl[:, 2] + cy])
        np.testing.assert_allclose(got, expected, atol=1e-8)
        np.testing.assert_allclose(c2w_gl_to_w2c_cv(c2w_gl)[:3], w2c.matrix(), atol=1e-12)
        # The camera centre is pycolmap's projection centre.
        np.testing.assert_allclose(c2w_gl[:3, 3], w2c.inverse().translation, atol=1e-12)


def test_umeyama_recovers_a_similarity_and_never_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    rot = random_rotation(rng)
    dst = 2.5 * src @ rot.T + [1.0, -2.0, 3.0] + rng.normal(scale=1e-3, size=(50, 3))
    sim = umeyama(src, dst)
    assert sim.scale == pytest.approx(2.5, rel=1e-3)
    assert rotation_angle_deg(sim.rotation, rot) < 0.05
    np.testing.assert_allclose(sim.apply_points(src), dst, atol=5e-3)
    mirrored = umeyama(src, src * [1, 1, -1])
    assert np.linalg.det(mirrored.rotation) == pytest.approx(1.0)


def test_circle_fit_on_a_tilted_noisy_arc():
    rng = np.random.default_rng(2)
    rot = random_rotation(rng)
    a = np.linspace(0, 1.5 * np.pi, 40)
    local = np.column_stack([12 * np.cos(a), 12 * np.sin(a), np.zeros_like(a)])
    pts = local @ rot.T + [3.0, 4.0, 5.0] + rng.normal(scale=0.05, size=(40, 3))
    circle = fit_circle_3d(pts)
    assert circle.radius == pytest.approx(12, rel=0.01)
    np.testing.assert_allclose(circle.centre, [3, 4, 5], atol=0.1)
    assert abs(abs(circle.normal @ rot[:, 2]) - 1) < 1e-3


def test_orbit_frame_undoes_an_arbitrary_similarity():
    """An orbit looking at the origin, moved by a random similarity, is brought back: z up, origin at the target."""
    truth = orbit_c2w_gl(N_VIEWS, RADIUS, HEIGHT)
    rng = np.random.default_rng(3)
    moved = Similarity(0.37, random_rotation(rng), rng.normal(size=3) * 10).apply_c2w(truth)
    to_orbit, circle = orbit_frame(moved)
    back = to_orbit.apply_c2w(moved)
    assert circle.radius == pytest.approx(RADIUS * 0.37, rel=1e-9)
    np.testing.assert_allclose(back[:, :3, 3] / 0.37, truth[:, :3, 3], atol=1e-7)
    assert np.max(rotation_angle_deg(back[:, :3, :3], truth[:, :3, :3])) < 1e-6


def test_depth_scale_ignores_holes_and_outliers():
    rng = np.random.default_rng(4)
    sfm = rng.uniform(1, 3, 400)
    sensor = 0.42 * sfm * (1 + rng.normal(scale=0.01, size=400))
    sensor[:60] = 0.0  # holes
    sensor[60:100] *= 3.0  # flying pixels
    scale, n = depth_scale_ratio(sensor, sfm)
    assert n == 340
    assert scale == pytest.approx(0.42, rel=0.01)
    with pytest.raises(ValueError):
        depth_scale_ratio(np.zeros(100), sfm[:100])


def test_orbit_pairs_close_the_loop():
    pairs = set(orbit_pairs(30, overlap=3))
    assert {(0, 1), (0, 3), (0, 29), (0, 27), (0, 16)} <= pairs
    assert (0, 5) not in pairs


# --- key frames ----------------------------------------------------------------------------------


def test_keyframes_pick_the_sharpest_frame_of_each_window_and_drop_blurred_windows(tmp_path: Path):
    """12 fps source, 4 fps key frames: 3 frames a window, one of them sharp; window 5 is all blurred."""
    scene = BoxScene()
    poses = orbit_c2w_gl(8, RADIUS, HEIGHT)
    sharp = [render(scene, p, F, F, W / 2, H / 2, W, H)[0] for p in poses]
    frames, expected = [], []
    for win, img in enumerate(sharp):
        for j in range(3):
            k = 3 * win + j
            is_sharp = j == (win % 3) and win != 5
            bgr = img if is_sharp else cv2.GaussianBlur(img, (0, 0), 3.0 + j)
            frames.append(RawFrame(index=k, time_s=k / 12.0, bgr=bgr))
            if is_sharp:
                expected.append(k)
    assert sharpness(sharp[0]) > 3 * sharpness(cv2.GaussianBlur(sharp[0], (0, 0), 3.0))
    keys = select_keyframes(iter(frames), 4.0, tmp_path / "keys", source_fps=12.0)
    assert [k.source_index for k in keys] == expected
    assert sorted(p.name for p in (tmp_path / "keys").iterdir()) == sorted(k.image_path.name for k in keys)


def test_keyframe_windows_survive_millisecond_timestamps():
    """A 6 fps recording sampled at 6 fps keeps every frame, though its times are rounded to milliseconds."""
    frames = [RawFrame(index=k, time_s=round(k / 6.0, 3), bgr=np.zeros((2, 2, 3), np.uint8)) for k in range(60)]
    assert [window_of(f, 6.0, 6.0) for f in frames] == list(range(60))
    assert [window_of(f, 2.0, 6.0) for f in frames] == [k // 3 for k in range(60)]


# --- end to end ------------------------------------------------------------------------------------


def render_orbit(n: int = N_VIEWS):
    poses = orbit_c2w_gl(n, RADIUS, HEIGHT)
    views = [render(BoxScene(marker_side=MARKER_CM), p, F, F, W / 2, H / 2, W, H) for p in poses]
    return poses, [v[0] for v in views], [v[1] for v in views]


@pytest.fixture(scope="module")
def box_orbit():
    return render_orbit()


def write_video(path: Path, frames, fps: float) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


@pytest.fixture(scope="module")
def synth_video_run(tmp_path_factory):
    """An ipens-synth rice scene (24 views, 320x240, cm) as a 12 fps video, every other frame blurred;
    processed at 6 fps with the true orbit radius as the scale source."""
    tmp = tmp_path_factory.mktemp("synth")
    scene = generate_scene(tmp / "scene", "rice", 0, N_VIEWS, W, H)
    truth = load_dataset_frames(scene)
    images = [cv2.imread(str(truth.image_path(k))) for k in range(len(truth))]
    video = []
    for img in images:
        video += [img, cv2.GaussianBlur(img, (0, 0), 4.0)]
    write_video(tmp / "orbit.avi", video, 12.0)
    radius = fit_circle_3d(truth.c2w[:, :3, 3]).radius
    out = tmp / "ds"
    code = main(["process", str(tmp / "orbit.avi"), str(out), "--orbit-radius", f"{radius:.6f}", "--units", "cm"])
    return code, out, truth, images


def test_synth_video_poses_and_scale(synth_video_run):
    """Targets of issue 8: all frames registered, median rotation error <= 1 deg, median translation error
    <= 2 % of the orbit radius, scale within 2 %; and the sharp frame of each pair was kept."""
    code, out, truth, images = synth_video_run
    assert code == 0
    data = load_dataset_frames(out)
    assert len(data) == len(truth) and data.units == "cm"
    cmp = compare_poses(data.c2w, truth.c2w)
    assert np.median(cmp.rotation_error_deg) <= 1.0
    assert np.median(cmp.translation_error) <= 0.02
    assert cmp.scale == pytest.approx(1.0, abs=0.02)
    assert data.intrinsics[0, 0] == pytest.approx(truth.intrinsics[0, 0], rel=0.02)
    for k in range(len(data)):
        kept = cv2.imread(str(data.image_path(k))).astype(np.float32)
        blurred = cv2.GaussianBlur(images[k], (0, 0), 4.0)
        assert np.abs(kept - images[k]).mean() < 0.5 * np.abs(kept - blurred).mean()  # the sharp one of the pair
    # Orbit frame: the output equals the true cameras put in the orbit frame, with no alignment at all.
    to_orbit, _ = orbit_frame(truth.c2w)
    expected = to_orbit.apply_c2w(truth.c2w)
    assert np.median(np.linalg.norm(data.c2w[:, :3, 3] - expected[:, :3, 3], axis=1)) < 0.02 * cmp.radius
    assert np.median(rotation_angle_deg(data.c2w[:, :3, :3], expected[:, :3, :3])) < 1.0
    assert np.all(data.c2w[:, 2, 3] > 0), "the cameras look down on the plant from above the origin"


def test_nerfstudio_reads_the_dataset(synth_video_run):
    code, out, truth, _ = synth_video_run
    assert code == 0
    nerfstudio_parser = pytest.importorskip("nerfstudio.data.dataparsers.nerfstudio_dataparser")
    parsed = nerfstudio_parser.NerfstudioDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    assert len(parsed.image_filenames) == len(truth)
    assert float(parsed.cameras.fx[0]) == pytest.approx(load_dataset_frames(out).intrinsics[0, 0])


def test_process_recording_takes_scale_from_depth(box_orbit, tmp_path: Path):
    """A RealSense recording (software device) with depth in metres: metric scale without any option."""
    poses, frames, depths = box_orbit
    rec = tmp_path / "orbit.db3"
    write_recording(rec, frames, [d / 100.0 for d in depths], F, F, W / 2, H / 2, fps=6)
    out = tmp_path / "ds"
    assert main(["process", str(rec), str(out), "--max-num-features", "2048"]) == 0
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["units"] == "cm" and meta["ipens_rig"]["scale_source"].startswith("depth")
    data = load_dataset_frames(out)
    assert len(data) == N_VIEWS
    assert all(cv2.absdiff(cv2.imread(str(data.image_path(k))), frames[k]).mean() < 1 for k in range(N_VIEWS))
    cmp = compare_poses(data.c2w, poses)
    assert np.median(cmp.rotation_error_deg) < 1.0
    assert np.median(cmp.translation_error) < 0.02
    assert cmp.scale == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(data.c2w[:, :3, 3], poses[:, :3, 3], atol=0.02 * RADIUS)


def test_a_slow_reader_gets_every_frame_of_a_recording(tmp_path: Path):
    """Playback waits for whoever reads it: a reader that spends 50 ms on each frame still gets all 24,
    in order, with its depth (librealsense's syncer dropped everything past 16 framesets behind)."""
    n, w, h = 24, 64, 48
    frames = [np.full((h, w, 3), 10 * k, np.uint8) for k in range(n)]
    depths_m = [np.full((h, w), 0.25 + 0.01 * k, np.float32) for k in range(n)]
    rec = tmp_path / "slow.db3"
    write_recording(rec, frames, depths_m, 50.0, 50.0, w / 2, h / 2, fps=30)
    source = open_bag(rec)
    early = source.frames()
    assert [int(next(early).bgr[0, 0, 0]) for _ in range(3)] == [0, 10, 20]
    early.close()  # stopping part way must not hang the playback's callbacks
    got = []
    for frame in source.frames():
        time.sleep(0.05)
        got.append(frame)
    assert [int(f.bgr[h // 2, w // 2, 0]) for f in got] == [10 * k for k in range(n)]
    np.testing.assert_allclose([f.depth_m[h // 2, w // 2] for f in got], [0.25 + 0.01 * k for k in range(n)], atol=1e-3)
    np.testing.assert_allclose([f.time_s for f in got], np.arange(n) / 30.0, atol=1e-6)


def test_pairing_by_timestamp_leaves_a_colour_frame_without_its_lost_depth_frame():
    """Colour every 33 ms, the depth frame of the third one lost: that one goes alone, the others keep theirs."""
    read = [(True, 0.0, "c0"), (False, 1.0, "d0"), (True, 33.0, "c1"), (False, 34.0, "d1"), (True, 66.0, "c2"),
            (True, 100.0, "c3"), (False, 99.0, "d3"), (False, 133.0, "d4"), (True, 134.0, "c4"), (True, 166.0, "c5")]
    pairs = list(pair_by_timestamp(read, tolerance_ms=16.0, max_waiting=64, has_depth=True))
    assert pairs == [("c0", "d0"), ("c1", "d1"), ("c2", None), ("c3", "d3"), ("c4", "d4"), ("c5", None)]
    colour_only = [(True, 33.0 * k, f"c{k}") for k in range(3)]
    assert list(pair_by_timestamp(colour_only, 16.0, 64, has_depth=False)) == [("c0", None), ("c1", None), ("c2", None)]


def test_pairing_by_timestamp_waits_for_a_stream_that_runs_behind():
    """Playback feeds each stream from its own thread, so colour can arrive a dozen frames before
    the depth of the same instant: every colour frame still gets its depth, whichever stream is
    ahead; a stream that stops only holds `max_waiting` frames."""
    n, lag = 30, 12
    colour = [(True, 33.0 * k, f"c{k}") for k in range(n)]
    depth = [(False, 33.0 * k + 1.0, f"d{k}") for k in range(n)]
    for ahead, behind in ((colour, depth), (depth, colour)):
        read = ahead[:lag] + [f for pair in zip(behind, ahead[lag:]) for f in pair] + behind[n - lag:]
        pairs = list(pair_by_timestamp(read, tolerance_ms=16.0, max_waiting=64, has_depth=True))
        assert pairs == [(f"c{k}", f"d{k}") for k in range(n)]
    read_so_far = []

    def depth_stalled():
        for f in colour:
            read_so_far.append(f)
            yield f

    first = next(pair_by_timestamp(depth_stalled(), tolerance_ms=16.0, max_waiting=8, has_depth=True))
    assert first == ("c0", None) and len(read_so_far) == 9


def test_marker_scale_from_true_poses(box_orbit):
    """Detection + triangulation alone: the marker's side from exact cameras."""
    poses, frames, _ = box_orbit
    detections = [detect_markers(f, "DICT_4X4_50", None) for f in frames]
    assert sum(len(d) for d in detections) >= 6
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    found = marker_scale(detections, c2w_gl_to_w2c_cv(poses)[:, :3], k, np.zeros(4), MARKER_CM)
    assert found.scale == pytest.approx(1.0, abs=0.01)


def test_image_folder_without_scale_then_with_a_marker(box_orbit, tmp_path: Path):
    """12 images around the marker: no scale source gives "unit"; --marker-size (with --overwrite) gives cm."""
    poses, frames, _ = box_orbit
    order = list(range(18, 24)) + list(range(0, 6))
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k, i in enumerate(order):
        cv2.imwrite(str(folder / f"{k:03d}.jpg"), frames[i], [cv2.IMWRITE_JPEG_QUALITY, 95])
    out = tmp_path / "ds"
    res = run_cli("process", str(folder), str(out), "--max-num-features", "2048")
    assert res.returncode == 0, res.stderr
    assert "no scale source" in res.stdout
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["units"] == "unit" and meta["ipens_rig"]["scale_source"] == "none"
    assert len(meta["frames"]) == 12
    args = ["process", str(folder), str(out), "--max-num-features", "2048", "--marker-size", str(MARKER_CM)]
    assert main(args) == 2  # OUT is not empty now
    assert main(args + ["--overwrite"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "imgs"]  # no temporary or old folder left
    data = load_dataset_frames(out)
    assert data.units == "cm" and len(data) == 12
    cmp = compare_poses(data.c2w, poses[order])
    assert np.median(cmp.rotation_error_deg) < 1.0
    assert cmp.scale == pytest.approx(1.0, abs=0.02)


# --- bad input -------------------------------------------------------------------------------------


def run_cli(*args: str):
    return subprocess.run([sys.executable, "-m", "ipens_plugin.rig.cli", *args], capture_output=True, text=True)


def test_unreadable_video_fails_cleanly(tmp_path: Path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    res = run_cli("process", str(bad), str(tmp_path / "ds"))
    assert res.returncode == 2
    assert "cannot read video" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "ds").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["broken.mp4"]


def test_too_few_frames_and_non_empty_output(box_orbit, tmp_path: Path):
    _, frames, _ = box_orbit
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"{k}.png"), frames[k])
    with pytest.raises(RigError, match="only 3 key frames"):
        from ipens_plugin.rig.process import ProcessOptions, process

        process(folder, tmp_path / "ds", ProcessOptions())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imgs"]
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("mine")
    assert main(["process", str(folder), str(taken)]) == 2
    assert (taken / "keep.txt").read_text() == "mine"


def test_sfm_registering_under_half_fails_and_leaves_nothing(box_orbit, tmp_path: Path, capsys):
    """10 orbit frames among 14 blank ones: at most 10 of 24 register, under half."""
    _, frames, _ = box_orbit
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(N_VIEWS):
        if k < 10:
            img = frames[k]
        else:
            img = np.full((H, W, 3), 90 + 5 * k, np.uint8)  # a blank wall: nothing to match
        cv2.imwrite(str(folder / f"{k:03d}.png"), img)
    out = tmp_path / "ds"
    assert main(["process", str(folder), str(out), "--min-relative-sharpness", "0", "--max-num-features", "1024"]) == 2
    assert "registered only" in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imgs"]


def test_capture_without_a_camera_is_one_line(tmp_path: Path):
    res = run_cli("capture", str(tmp_path / "rec"), "--seconds", "1")
    if res.returncode == 0:
        pytest.skip("a RealSense camera is connected")
    assert res.returncode == 2
    assert "no RealSense camera found" in res.stderr and "Traceback" not in res.stderr
    assert not any(tmp_path.iterdir())
