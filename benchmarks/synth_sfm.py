"""Does structure from motion register correct poses on an ipens-synth scene?

Runs COLMAP (pycolmap: SIFT, exhaustive matching, incremental mapping) on the images of
a generated scene, aligns the recovered camera centres to the true ones with a similarity
transform, and prints how many frames registered and the centre / viewing-direction
errors (cm, degrees). Usage:

    .venv/bin/python benchmarks/synth_sfm.py [--scene DIR] [--species rice] [--seed 0]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.synth import generate_scene


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple:
    """Similarity (s, R, t) minimising |s R src + t - dst|."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = np.trace(np.diag(sig) @ d) / (a ** 2).sum(1).mean()
    return scale, rot, mu_d - scale * rot @ mu_s


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scene", type=Path)
    parser.add_argument("--species", default="rice")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="synth_sfm."))
    scene = args.scene or generate_scene(work / "scene", args.species, args.seed)
    frames = load_dataset_frames(scene)
    db = work / "db.db"
    start = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    pycolmap.extract_features(db, scene / "images", camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    maps = pycolmap.incremental_mapping(db, scene / "images", work / "sparse")
    elapsed = time.perf_counter() - start
    if not maps:
        print(f"sfm: nothing registered ({elapsed:.0f} s)")
        return
    rec = max(maps.values(), key=lambda r: r.num_reg_images())
    names = [Path(p).name for p in frames.file_paths]
    est, true, est_dir, true_dir = [], [], [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        k = names.index(image.name)
        w2c = image.cam_from_world().matrix()
        rot = w2c[:3, :3]
        est.append(-rot.T @ w2c[:3, 3])
        est_dir.append(rot.T @ np.array([0.0, 0.0, 1.0]))  # COLMAP looks down +z
        true.append(frames.c2w[k][:3, 3])
        true_dir.append(-frames.c2w[k][:3, 2])  # OpenGL looks down -z
    est, true = np.asarray(est), np.asarray(true)
    scale, rot, shift = umeyama(est, true)
    aligned = (scale * (rot @ est.T)).T + shift
    centre_err = np.linalg.norm(aligned - true, axis=1)
    dirs = (rot @ np.asarray(est_dir).T).T
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", dirs, np.asarray(true_dir)), -1, 1)))
    camera = next(iter(rec.cameras.values()))
    print(f"sfm: focal (fx, fy) {camera.params[0]:.1f}, {camera.params[1]:.1f} px; true {frames.intrinsics[0][0]:.1f}")
    print(f"sfm: registered {len(est)}/{len(frames)} frames in {elapsed:.0f} s; "
          f"centre error median {np.median(centre_err):.2f} cm, max {centre_err.max():.2f} cm; "
          f"view direction error median {np.median(angle):.2f} deg, max {angle.max():.2f} deg")


if __name__ == "__main__":
    main()
