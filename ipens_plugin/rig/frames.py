"""Frame sources (video file, image folder, RealSense .bag) and key-frame selection with blur rejection.

Key frames are taken at a target rate: time is cut into windows of 1/fps seconds and the
sharpest frame of each window is kept (sharpness = variance of the Laplacian). A kept frame
that is still much blurrier than the key frames around it (motion blur during a jerk of the
arm, a focus hunt) is dropped as well; that comparison across windows uses the Laplacian
variance normalised by the image variance, so that a view with more plain wall or with a
high-contrast marker in it is not mistaken for a blurred or a sharp one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import cv2
import numpy as np

from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.realsense import open_bag
from ipens_plugin.rig.sources import BAG_SUFFIXES, CaptureSource, RawFrame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SHARPNESS_MAX_WIDTH_PX = 640
"""Sharpness is measured on a copy at most this wide: cheaper, and less sensitive to sensor noise."""


def _grey_small(bgr: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
    if grey.shape[1] > SHARPNESS_MAX_WIDTH_PX:
        f = SHARPNESS_MAX_WIDTH_PX / grey.shape[1]
        grey = cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    return grey.astype(np.float32)


def sharpness(bgr: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper), on a copy at most 640 px wide."""
    return float(cv2.Laplacian(_grey_small(bgr), cv2.CV_32F).var())


def normalised_sharpness(bgr: np.ndarray) -> float:
    """Variance of the Laplacian over the variance of the grey image: blur lowers it by 10x or more, while
    what the view happens to contain (a plain wall, a high-contrast marker) moves it far less than it moves
    the raw variance; used to compare frames of different windows."""
    grey = _grey_small(bgr)
    return float(cv2.Laplacian(grey, cv2.CV_32F).var() / max(float(grey.var()), 1e-6))


def open_video(path: Path) -> CaptureSource:
    """A video file through cv2.VideoCapture; fails now (not mid-way) if it cannot be decoded."""
    cap = cv2.VideoCapture(str(path))
    ok, first = cap.read() if cap.isOpened() else (False, None)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()
    if not ok or first is None:
        raise RigError(f"cannot read video {path}: OpenCV could not decode a frame")
    if not np.isfinite(fps) or fps <= 0:
        raise RigError(f"video {path} reports no frame rate; extract its frames to a folder and pass --source-fps")

    def frames() -> Iterator[RawFrame]:
        cap = cv2.VideoCapture(str(path))
        k = 0
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield RawFrame(index=k, time_s=k / fps, bgr=bgr)
                k += 1
        finally:
            cap.release()

    return CaptureSource(kind="video", path=path, fps=fps, n_frames=count or None, frames=frames)


def open_image_folder(path: Path, source_fps: Optional[float]) -> CaptureSource:
    """The images of a folder in name order; `source_fps` (if known) lets key frames be taken at a rate."""
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise RigError(f"image folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)})")

    def frames() -> Iterator[RawFrame]:
        shape = None
        for k, file in enumerate(files):
            bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if bgr is None:
                raise RigError(f"cannot read image {file}")
            if shape is not None and bgr.shape != shape:
                raise RigError(f"image {file} is {bgr.shape[1]}x{bgr.shape[0]}, the others {shape[1]}x{shape[0]}: one camera, one size")
            shape = bgr.shape
            yield RawFrame(index=k, time_s=None if source_fps is None else k / source_fps, bgr=bgr)

    return CaptureSource(kind="images", path=path, fps=source_fps, n_frames=len(files), frames=frames)


def open_source(path: Path, source_fps: Optional[float] = None) -> CaptureSource:
    """Open a RealSense recording (.bag/.db3), a video file or an image folder by what `path` is."""
    path = Path(path)
    if not path.exists():
        raise RigError(f"input {path} does not exist")
    if path.is_dir():
        return open_image_folder(path, source_fps)
    if path.suffix.lower() in BAG_SUFFIXES:
        return open_bag(path)
    source = open_video(path)
    if source_fps is not None:
        source.fps = source_fps
    return source


@dataclass
class KeyFrame:
    """A selected frame, written to disk."""

    source_index: int
    window: int
    sharpness: float
    """Variance of the Laplacian (picks the frame within a window)."""
    relative_sharpness: float
    """`normalised_sharpness` (compares key frames of neighbouring windows)."""
    image_path: Path
    depth_path: Optional[Path] = None


def window_of(frame: RawFrame, target_fps: float, source_fps: Optional[float]) -> int:
    """Sampling window of a frame; each image is its own window without a time.

    A frame counts at the middle of its own frame interval, t + 0.5 / source_fps, so timestamp
    jitter (RealSense stores milliseconds) never moves it across a window boundary, and a
    source at the key-frame rate gives every frame its own window.
    """
    if frame.time_s is None:
        return frame.index
    half = 0.5 / source_fps if source_fps else 0.0
    return int(np.floor((frame.time_s + half) * target_fps))


def select_keyframes(
    frames: Iterator[RawFrame],
    target_fps: float,
    work_dir: Path,
    min_relative_sharpness: float = 0.35,
    source_fps: Optional[float] = None,
    neighbours: int = 2,
    progress: Optional[Callable[[], None]] = None,
) -> List[KeyFrame]:
    """Keep the sharpest frame of each 1/target_fps window, then drop blurred outliers.

    Streams: only the best frame of the current window is held in memory. Frames go to
    `work_dir` as PNG (colour) and .npy (depth, metres). A key frame is dropped if its
    normalised sharpness is below `min_relative_sharpness` times the median of the
    `neighbours` key frames on each side.
    """
    if target_fps <= 0:
        raise RigError(f"--fps must be positive, got {target_fps}")
    work_dir.mkdir(parents=True, exist_ok=True)
    kept: List[KeyFrame] = []
    best: Optional[RawFrame] = None
    best_score, best_window = -1.0, None

    def flush() -> None:
        if best is None:
            return
        name = f"key_{len(kept):05d}"
        image_path = work_dir / f"{name}.png"
        if not cv2.imwrite(str(image_path), best.bgr):
            raise RigError(f"cannot write {image_path}")
        depth_path = None
        if best.depth_m is not None:
            depth_path = work_dir / f"{name}.npy"
            np.save(depth_path, best.depth_m.astype(np.float32))
        kept.append(
            KeyFrame(best.index, int(best_window), best_score, normalised_sharpness(best.bgr), image_path, depth_path)
        )

    for frame in frames:
        if progress is not None:
            progress()
        win = window_of(frame, target_fps, source_fps)
        if win != best_window:
            flush()
            best, best_score, best_window = None, -1.0, win
        score = sharpness(frame.bgr)
        if score > best_score:
            best, best_score = frame, score
    flush()

    scores = np.array([k.relative_sharpness for k in kept])
    result = []
    for i, key in enumerate(kept):
        around = np.r_[scores[max(0, i - neighbours) : i], scores[i + 1 : i + 1 + neighbours]]
        if len(around) and key.relative_sharpness < min_relative_sharpness * float(np.median(around)):
            key.image_path.unlink()
            if key.depth_path is not None:
                key.depth_path.unlink()
            continue
        result.append(key)
    return result
