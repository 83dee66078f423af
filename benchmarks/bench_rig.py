"""Benchmark of `ipens-rig process`: recovered poses and scale against the truth, and processing time.

Cases (each prints registered frames, rotation / translation errors after a similarity
alignment, scale error, and seconds):
- synth-video: an `ipens-synth` scene rendered as a 12 fps MJPG video with every other frame
  blurred, key frames at 6 fps (the sharp ones), scale from --orbit-radius;
- synth-large: the same at a larger size (default 120 key frames at 640x480, the paper's 20 s at
  6 fps), for the processing time;
- box-depth: the ray-cast room (`ipens_plugin.synth.boxscene`) as a RealSense recording with
  depth, scale from the depth stream (the generator has no depth).
Targets (issue 8): all frames registered, median rotation error <= 1 deg, median translation
error <= 2 % of the orbit radius, scale within 2 %.

    python benchmarks/bench_rig.py [--frames 24 --size 320x240 --large-frames 120 --large-size 640x480]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.rig.geometry import compare_poses, fit_circle_3d
from ipens_plugin.rig.process import ProcessOptions, process
from ipens_plugin.rig.realsense import write_recording
from ipens_plugin.synth.boxscene import BoxScene, orbit_c2w_gl, render
from ipens_plugin.synth.generate import generate_scene


def write_video(path: Path, frames, fps: float, blur_every_other: bool) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for f in frames:
        writer.write(f)
        if blur_every_other:
            writer.write(cv2.GaussianBlur(f, (0, 0), 4.0))
    writer.release()


def report(name: str, out: Path, truth_c2w: np.ndarray, n_truth: int, seconds: float, scale_source: str) -> dict:
    data = load_dataset_frames(out)
    # Frame k of the dataset is key frame k; unregistered ones are missing, so match by name.
    idx = [int(Path(p).stem.split("_")[-1]) for p in data.file_paths]
    cmp = compare_poses(data.c2w, truth_c2w[idx])
    row = {
        "case": name,
        "registered": f"{len(data)}/{n_truth}",
        "rot_med_deg": float(np.median(cmp.rotation_error_deg)),
        "rot_max_deg": float(np.max(cmp.rotation_error_deg)),
        "trans_med_pct": 100 * float(np.median(cmp.translation_error)),
        "trans_max_pct": 100 * float(np.max(cmp.translation_error)),
        "scale_err_pct": 100 * abs(cmp.scale - 1.0) if data.units != "unit" else float("nan"),
        "scale_source": scale_source,
        "seconds": seconds,
    }
    ok = (
        len(data) == n_truth
        and row["rot_med_deg"] <= 1.0
        and row["trans_med_pct"] <= 2.0
        and (np.isnan(row["scale_err_pct"]) or row["scale_err_pct"] <= 2.0)
    )
    row["meets_targets"] = "yes" if ok else "NO"
    print(
        f"{name:12s} registered {row['registered']:>7s}  rot med {row['rot_med_deg']:.3f} max {row['rot_max_deg']:.3f} deg  "
        f"trans med {row['trans_med_pct']:.2f} max {row['trans_max_pct']:.2f} % radius  "
        f"scale err {row['scale_err_pct']:.2f} % ({scale_source})  {seconds:.1f} s  targets: {row['meets_targets']}",
        flush=True,
    )
    return row


def synth_case(name: str, work: Path, frames: int, width: int, height: int, threads: int) -> dict:
    t = time.perf_counter()
    scene = generate_scene(work / f"{name}-scene", "rice", 0, frames, width, height)
    gen_s = time.perf_counter() - t
    truth = load_dataset_frames(scene)
    if truth.units != "cm":
        print(f"note: the generator wrote units {truth.units!r}, expected 'cm'")
    images = [cv2.imread(str(truth.image_path(k))) for k in range(len(truth))]
    radius = fit_circle_3d(truth.c2w[:, :3, 3]).radius
    video = work / f"{name}.avi"
    write_video(video, images, 12.0, blur_every_other=True)
    print(f"{name}: generated {frames} views {width}x{height} in {gen_s:.1f} s, true orbit radius {radius:.3f} {truth.units}")
    opts = ProcessOptions(fps=6.0, orbit_radius=radius, units="cm", threads=threads)
    t = time.perf_counter()
    done = process(video, work / f"{name}-out", opts)
    print(f"{name}: stage seconds " + ", ".join(f"{k} {v:.1f}" for k, v in done.seconds.items()))
    return report(name, work / f"{name}-out", truth.c2w, len(truth), time.perf_counter() - t, "orbit-radius")


def box_depth_case(work: Path, frames: int, width: int, height: int, threads: int) -> dict:
    f = 0.8 * width
    poses = orbit_c2w_gl(frames, 30.0, 15.0)
    views = [render(BoxScene(), p, f, f, width / 2, height / 2, width, height) for p in poses]
    rec = work / "box.db3"
    write_recording(rec, [v[0] for v in views], [v[1] / 100.0 for v in views], f, f, width / 2, height / 2, fps=6)
    t = time.perf_counter()
    process(rec, work / "box-out", ProcessOptions(fps=6.0, units="cm", threads=threads))
    return report("box-depth", work / "box-out", poses, frames, time.perf_counter() - t, "depth")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--large-frames", type=int, default=120)
    parser.add_argument("--large-size", default="640x480")
    parser.add_argument("--skip-large", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    lw, lh = (int(v) for v in args.large_size.split("x"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_rig_") as tmp:
        work = Path(tmp)
        rows.append(synth_case("synth-video", work, args.frames, w, h, args.threads))
        rows.append(box_depth_case(work, args.frames, w, h, args.threads))
        if not args.skip_large:
            rows.append(synth_case("synth-large", work, args.large_frames, lw, lh, args.threads))
    return 0 if all(r["meets_targets"] == "yes" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
