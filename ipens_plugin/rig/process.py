"""`ipens-rig process`: key frames -> pycolmap SfM -> oriented, metric nerfstudio dataset.

Output frame (dataset frame of transforms.json, see `geometry.orbit_frame`): +z is the normal
of the plane of the camera orbit pointing to the cameras' up side, the origin is where the
orbit's optical axes meet its axis (the plant), +x points to the first camera. Units: those
of the scale source (`units`), or "unit" without one.

Everything is built in a temporary folder beside OUT and renamed into place at the end, so a
failure leaves no half-written dataset.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional

import cv2
import numpy as np
from tqdm import tqdm

from ipens_plugin.formats.atomic import replace_directory
from ipens_plugin.geometry.units import DEFAULT_UNITS, units_per_metre
from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.frames import open_source, select_keyframes
from ipens_plugin.rig.geometry import Similarity, depth_scale_ratio, orbit_frame, sample_depth, w2c_cv_to_c2w_gl
from ipens_plugin.rig.sfm import CameraGuess, SfmResult, nerfstudio_intrinsics, run_sfm
from ipens_plugin.rig.sources import CaptureSource

Units = Literal["mm", "cm", "m"]
CameraModel = Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV", "PINHOLE", "SIMPLE_PINHOLE"]


@dataclass
class ProcessOptions:
    fps: float = 6.0
    """Key-frame rate (frames per second of the recording)."""
    source_fps: Optional[float] = None
    """Rate of an image folder (or to override a video's); without it every image is a candidate key frame."""
    orbit_radius: Optional[float] = None
    """Known radius of the camera orbit (distance of the camera centres from the turntable/arm axis), in --units."""
    marker_size: Optional[float] = None
    """Known side of an ArUco marker visible in the scene (black square edge), in --units."""
    marker_dict: str = "DICT_4X4_50"
    marker_id: Optional[int] = None
    """Only this marker id (default: every marker of the dictionary has the given size)."""
    units: Units = "cm"
    """Unit of --orbit-radius / --marker-size, and of the output when the scale comes from depth."""
    depth: bool = True
    """Use the depth stream of a .bag for metric scale when no other scale source is given."""
    camera_model: CameraModel = "SIMPLE_RADIAL"
    """COLMAP camera model for video/images; a .bag uses its factory intrinsics (PINHOLE/OPENCV) as the start."""
    focal_px: Optional[float] = None
    """Known focal length in pixels (video/images); default: COLMAP's guess, refined by bundle adjustment."""
    refine_intrinsics: bool = False
    """Let bundle adjustment refine a .bag's factory intrinsics (default: keep them, they are calibrated)."""
    min_relative_sharpness: float = 0.35
    """Drop a key frame less sharp than this fraction of its neighbours' median sharpness (blur)."""
    min_keyframes: int = 8
    min_registered_fraction: float = 0.5
    """Fail if SfM registers fewer than this fraction of the key frames."""
    max_image_size: int = 1600
    max_num_features: int = 8192
    exhaustive_max: int = 40
    """Match all pairs up to this many key frames; above it, sequential matching with wrap-around."""
    overlap: int = 10
    threads: int = 2
    """CPU threads for pycolmap."""
    orient: bool = True
    """Re-orient to the orbit frame (see module doc); off = COLMAP's own arbitrary frame."""
    overwrite: bool = False
    verbose: bool = False


@dataclass
class ProcessReport:
    out: Path
    n_keyframes: int
    n_registered: int
    units: str
    scale_source: str
    scale: float
    orbit_radius: Optional[float]
    seconds: Dict[str, float] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise RigError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RigError(f"output {out} is not empty; pass --overwrite to replace it")


def _camera_guess(source: CaptureSource, opts: ProcessOptions, width: int, height: int) -> CameraGuess:
    intr = source.intrinsics
    if intr is not None and (intr.width, intr.height) == (width, height):
        if any(abs(c) > 1e-9 for c in intr.coeffs[:4]):
            k1, k2, p1, p2 = intr.coeffs[:4]
            return CameraGuess("OPENCV", [intr.fx, intr.fy, intr.cx, intr.cy, k1, k2, p1, p2], not opts.refine_intrinsics)
        return CameraGuess("PINHOLE", [intr.fx, intr.fy, intr.cx, intr.cy], not opts.refine_intrinsics)
    if opts.focal_px is None:
        return CameraGuess(opts.camera_model)
    f, cx, cy = opts.focal_px, width / 2.0, height / 2.0
    params = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [f, f, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, 0.0],
        "RADIAL": [f, cx, cy, 0.0, 0.0],
        "OPENCV": [f, f, cx, cy, 0.0, 0.0, 0.0, 0.0],
    }[opts.camera_model]
    return CameraGuess(opts.camera_model, params)


def _sfm_depth(w2c: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ w2c[2, :3] + w2c[2, 3]


def _depth_scale(sfm: SfmResult, depth_files: Dict[str, Optional[Path]]) -> tuple:
    sensor, model = [], []
    for name, w2c in zip(sfm.names, sfm.w2c_cv):
        path = depth_files.get(name)
        if path is None:
            continue
        xy, xyz = sfm.observations[name]
        if len(xy) == 0:
            continue
        sensor.append(sample_depth(np.load(path), xy))
        model.append(_sfm_depth(w2c, xyz))
    if not sensor:
        raise RigError("depth scale: no registered key frame has a depth image")
    return depth_scale_ratio(np.concatenate(sensor), np.concatenate(model))


def _k_and_dist(intr: dict) -> tuple:
    k = np.array([[intr["fl_x"], 0, intr["cx"]], [0, intr["fl_y"], intr["cy"]], [0, 0, 1.0]])
    dist = np.array([intr.get(key, 0.0) for key in ("k1", "k2", "p1", "p2")])
    return k, dist


def process(input_path: Path, out: Path, opts: ProcessOptions) -> ProcessReport:
    """Turn a .bag, video or image folder into a posed nerfstudio dataset at `out` (see module doc)."""
    out = Path(out).absolute()
    _check_out(out, opts.overwrite)
    if opts.orbit_radius is not None and opts.marker_size is not None:
        raise RigError("give one scale source: --orbit-radius or --marker-size, not both")
    for name in ("orbit_radius", "marker_size"):
        value = getattr(opts, name)
        if value is not None and not value > 0:
            raise RigError(f"--{name.replace('_', '-')} must be positive, got {value}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.rig-", dir=out.parent))
    try:
        report = _process_into(Path(input_path), tmp, out, opts)
        replace_directory(tmp / "dataset", out)
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_sfm_or_fail(*args, **kwargs) -> SfmResult:
    """`run_sfm`, with pycolmap's own failures (unreadable image, degenerate camera) as one-line RigErrors."""
    try:
        return run_sfm(*args, **kwargs)
    except RuntimeError as exc:
        if isinstance(exc, RigError):
            raise
        raise RigError(f"structure from motion failed: {str(exc).strip().splitlines()[-1]}") from exc


def _process_into(input_path: Path, tmp: Path, out: Path, opts: ProcessOptions) -> ProcessReport:
    seconds: Dict[str, float] = {}
    notes: List[str] = []
    t = time.perf_counter()
    source = open_source(input_path, opts.source_fps)
    bar = tqdm(total=source.n_frames, desc="key frames", unit="frame", disable=None, leave=False)
    keys = select_keyframes(
        source.frames(),
        opts.fps,
        tmp / "keys",
        opts.min_relative_sharpness,
        source_fps=source.fps,
        progress=lambda: bar.update(1),
    )
    bar.close()
    seconds["keyframes"] = time.perf_counter() - t
    if len(keys) < opts.min_keyframes:
        raise RigError(
            f"only {len(keys)} key frames from {input_path} at {opts.fps:g} fps (need at least {opts.min_keyframes}); "
            "record longer, raise --fps or give --source-fps for an image folder"
        )

    dataset = tmp / "dataset"
    images = dataset / "images"
    images.mkdir(parents=True)
    names = [f"frame_{i:05d}.png" for i in range(len(keys))]
    depth_files: Dict[str, Optional[Path]] = {}
    for name, key in zip(names, keys):
        os.replace(key.image_path, images / name)
        depth_files[name] = key.depth_path
    h, w = cv2.imread(str(images / names[0])).shape[:2]

    t = time.perf_counter()
    sfm = run_sfm_or_fail(
        images,
        names,
        tmp / "colmap",
        _camera_guess(source, opts, w, h),
        num_threads=opts.threads,
        max_image_size=opts.max_image_size,
        max_num_features=opts.max_num_features,
        exhaustive_max=opts.exhaustive_max,
        overlap=opts.overlap,
        quiet=not opts.verbose,
    )
    seconds.update({f"sfm_{k}": v for k, v in sfm.seconds.items()})
    n_reg = len(sfm.names)
    if n_reg < opts.min_registered_fraction * len(names):
        raise RigError(
            f"structure from motion registered only {n_reg} of {len(names)} key frames "
            f"(< {opts.min_registered_fraction:.0%}); the orbit needs more texture, overlap or sharper frames"
        )
    if n_reg < len(names):
        notes.append(f"{len(names) - n_reg} key frames not registered; left out of the dataset")
        for name in set(names) - set(sfm.names):
            (images / name).unlink()

    c2w = w2c_cv_to_c2w_gl(sfm.w2c_cv)
    to_orbit, circle = orbit_frame(c2w) if n_reg >= 3 else (None, None)
    if circle is not None and circle.rms > 0.1 * circle.radius:
        notes.append(
            f"camera centres fit a circle poorly (rms {circle.rms / circle.radius:.0%} of the radius): not a clean orbit"
        )
    if opts.orient and to_orbit is not None:
        c2w = to_orbit.apply_c2w(c2w)
    intr = nerfstudio_intrinsics(sfm.camera_model, sfm.camera_params, sfm.width, sfm.height)

    scale, units, scale_source = 1.0, opts.units, "none"
    if opts.orbit_radius is not None:
        if circle is None:
            raise RigError("orbit-radius scale needs at least 3 registered key frames")
        scale, scale_source = opts.orbit_radius / circle.radius, "orbit-radius"
    elif opts.marker_size is not None:
        from ipens_plugin.rig.marker import detect_markers, marker_scale

        detections = [detect_markers(cv2.imread(str(images / n)), opts.marker_dict, opts.marker_id) for n in sfm.names]
        k, dist = _k_and_dist(intr)
        found = marker_scale(detections, sfm.w2c_cv, k, dist, opts.marker_size)
        scale, scale_source = found.scale, f"marker ({found.n_markers} markers in {found.n_views} views)"
    elif source.has_depth and opts.depth:
        ratio, n_used = _depth_scale(sfm, depth_files)
        scale, scale_source = ratio * units_per_metre(opts.units), f"depth ({n_used} keypoints)"
    else:
        units = DEFAULT_UNITS
        notes.append('no scale source (depth, --orbit-radius or --marker-size): units are arbitrary, "units": "unit"')
    c2w = Similarity(scale=scale, rotation=np.eye(3), translation=np.zeros(3)).apply_c2w(c2w)

    meta = {"camera_model": intr.pop("camera_model"), **intr, "units": units}
    meta["frames"] = [
        {"file_path": f"images/{name}", "transform_matrix": m.tolist()} for name, m in zip(sfm.names, c2w)
    ]
    meta["ipens_rig"] = {
        "input": str(input_path),
        "input_kind": source.kind,
        "keyframe_fps": opts.fps,
        "n_keyframes": len(names),
        "n_registered": n_reg,
        "scale_source": scale_source,
        "scale_units_per_sfm_unit": scale,
        "orbit_radius": None if circle is None else circle.radius * scale,
        "oriented": bool(opts.orient and to_orbit is not None),
        "mean_reprojection_error_px": sfm.mean_reproj_error_px,
        "n_points3d": sfm.n_points3d,
        "seconds": {k: round(v, 2) for k, v in seconds.items()},
    }
    (dataset / "transforms.json").write_text(json.dumps(meta, indent=2))
    return ProcessReport(
        out=out,
        n_keyframes=len(names),
        n_registered=n_reg,
        units=units,
        scale_source=scale_source,
        scale=scale,
        orbit_radius=None if circle is None else circle.radius * scale,
        seconds=seconds,
        notes=notes,
    )
