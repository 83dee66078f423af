"""Structure from motion with pycolmap for an orbit of images: SIFT, orbit-aware matching, incremental mapping.

Matching: small sets (<= `exhaustive_max` images) are matched exhaustively. Larger ones are
matched sequentially with wrap-around: each image against its `overlap` successors and its
successors at quadratic offsets (1, 2, 4, 8, ...), all modulo N, so the last frames of a 360 degree
orbit meet the first ones (loop closure without a vocabulary tree).
All images share one camera (one RealSense colour sensor at one setting).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ipens_plugin.rig.errors import RigError


@dataclass
class CameraGuess:
    """What is known about the camera before SfM; None = let COLMAP guess (focal = 1.2 max(w, h))."""

    model: str = "SIMPLE_RADIAL"
    params: Optional[List[float]] = None
    """In the order of the COLMAP model, e.g. PINHOLE: fx, fy, cx, cy."""
    fixed: bool = False
    """Keep `params` as given (calibrated factory intrinsics): an orbit constrains fx and fy separately
    only weakly, and a free fy/fx trades off against the camera tilt."""


@dataclass
class SfmResult:
    """One reconstruction: poses by image name, the shared camera, and the 2D-3D observations."""

    names: List[str]
    """Registered image names, in input order."""
    w2c_cv: np.ndarray
    """[N, 3, 4] world-to-camera, OpenCV camera axes, SfM units."""
    camera_model: str
    camera_params: np.ndarray
    width: int
    height: int
    observations: Dict[str, Tuple[np.ndarray, np.ndarray]]
    """name -> (xy_px [M, 2], xyz [M, 3]) of keypoints with a triangulated 3D point."""
    n_input: int
    n_points3d: int
    mean_reproj_error_px: float
    seconds: Dict[str, float]
    """Wall time of extraction, matching and mapping."""


def orbit_pairs(n: int, overlap: int, wrap: bool = True) -> List[Tuple[int, int]]:
    """Index pairs for sequential matching of an orbit: successors 1..overlap plus 2^k, modulo n if `wrap`."""
    steps = set(range(1, overlap + 1))
    k = 1
    while 2**k < n:
        steps.add(2**k)
        k += 1
    pairs = set()
    for i in range(n):
        for s in steps:
            j = i + s
            if j >= n:
                if not wrap:
                    continue
                j %= n
            if i != j:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def run_sfm(
    image_dir: Path,
    names: Sequence[str],
    work_dir: Path,
    camera: CameraGuess,
    num_threads: int = 2,
    max_image_size: int = 1600,
    max_num_features: int = 8192,
    exhaustive_max: int = 40,
    overlap: int = 10,
    refine_principal_point: bool = False,
    quiet: bool = True,
) -> SfmResult:
    """Run the pycolmap pipeline on `names` under `image_dir`; database and models go to `work_dir`."""
    import pycolmap

    if quiet:
        pycolmap.logging.minloglevel = 2
    work_dir.mkdir(parents=True, exist_ok=True)
    seconds: Dict[str, float] = {}
    t = time.perf_counter()
    database = work_dir / "database.db"
    if database.exists():
        database.unlink()

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    if camera.params is not None:
        reader.camera_params = ",".join(f"{p:.10g}" for p in camera.params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.max_image_size = max_image_size
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_num_features
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=list(names),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )

    seconds["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    if len(names) <= exhaustive_max:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pairs_file = work_dir / "pairs.txt"
        pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in orbit_pairs(len(names), overlap)))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = pairs_file
        pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)

    seconds["match"] = time.perf_counter() - t
    t = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.multiple_models = False
    options.ba_refine_principal_point = refine_principal_point and not camera.fixed
    options.ba_refine_focal_length = not camera.fixed
    options.ba_refine_extra_params = not camera.fixed
    options.mapper.abs_pose_refine_focal_length = not camera.fixed
    options.mapper.abs_pose_refine_extra_params = not camera.fixed
    options.extract_colors = False
    options.random_seed = 0
    models_dir = work_dir / "sparse"
    models_dir.mkdir(exist_ok=True)
    with tqdm(total=len(names), desc="registering", unit="image", disable=None, leave=False) as bar:
        recs = pycolmap.incremental_mapping(
            database, image_dir, models_dir, options=options, next_image_callback=lambda: bar.update(1)
        )
    if not recs:
        raise RigError(f"structure from motion found no initial image pair among {len(names)} key frames (too little texture or overlap?)")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    seconds["map"] = time.perf_counter() - t
    return _result_from_reconstruction(rec, names, seconds)


def _result_from_reconstruction(rec, names: Sequence[str], seconds: Dict[str, float]) -> SfmResult:
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    reg = [n for n in names if n in by_name]
    if not reg:
        raise RigError("structure from motion registered no images")
    cams = {by_name[n].camera_id for n in reg}
    if len(cams) != 1:
        raise RigError(f"structure from motion used {len(cams)} cameras; expected one shared camera")
    cam = rec.cameras[cams.pop()]
    w2c = np.stack([by_name[n].cam_from_world().matrix() for n in reg])
    observations = {}
    for n in reg:
        img = by_name[n]
        xy, xyz = [], []
        for p2d in img.points2D:
            if p2d.has_point3D():
                xy.append(p2d.xy)
                xyz.append(rec.points3D[p2d.point3D_id].xyz)
        observations[n] = (np.asarray(xy, np.float64).reshape(-1, 2), np.asarray(xyz, np.float64).reshape(-1, 3))
    return SfmResult(
        names=reg,
        w2c_cv=w2c,
        camera_model=cam.model.name,
        camera_params=np.asarray(cam.params, np.float64),
        width=int(cam.width),
        height=int(cam.height),
        observations=observations,
        n_input=len(names),
        n_points3d=int(rec.num_points3D()),
        mean_reproj_error_px=float(rec.compute_mean_reprojection_error()),
        seconds=seconds,
    )


def nerfstudio_intrinsics(model: str, params: np.ndarray, width: int, height: int) -> dict:
    """COLMAP camera -> transforms.json intrinsics (fl_x, fl_y, cx, cy, w, h, distortion where estimated)."""
    p = [float(v) for v in params]
    out: dict = {"w": int(width), "h": int(height)}
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        out.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], camera_model="OPENCV")
        if model == "SIMPLE_RADIAL":
            out.update(k1=p[3], k2=0.0, p1=0.0, p2=0.0)
        elif model == "RADIAL":
            out.update(k1=p[3], k2=p[4], p1=0.0, p2=0.0)
    elif model == "PINHOLE":
        out.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], camera_model="OPENCV")
    elif model == "OPENCV":
        out.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], p1=p[6], p2=p[7], camera_model="OPENCV")
    else:
        raise RigError(f"camera model {model} has no nerfstudio equivalent here; use PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV")
    return out
