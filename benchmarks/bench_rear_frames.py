"""Rear-frame finder: accuracy on generated orbits and speed at 1280x720.

Prints
1. for generated rice and wheat orbits (ipens-synth, textured booth walls) of 60 and 120
   frames: the reported first..last, the angle of its centre relative to the reference and
   the error against 180° (target: within ±15°), for the plant-region finder (default) and
   for the paper's whole-frame SSIM (`region="full"`);
2. for 120 frames at 1280x720: wall time of `find_rear_frames` (target <= 3 s on 2 cores),
   and, in the same run over the same files, a serial full-resolution SSIM of every frame
   and its mirror against the reference (scikit-image's SSIM), with the speed-up ratio
   (target >= 10x).

The 1280x720 frames come from the toy-plant orbit renderer `ipens_plugin.synth.orbit_render`
(textured walls with fine noise, so PNG decoding costs what it costs on real photos); the
generator is too slow at that size to be part of a benchmark.

    .venv/bin/python benchmarks/bench_rear_frames.py [--seeds 0] [--width 320 --height 240]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import List, Tuple

import cv2
import numpy as np

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.prompting.rear_frames import find_rear_frames, to_grey
from ipens_plugin.synth.generate import generate_scene
from ipens_plugin.synth.orbit_render import render_orbit


def centre_deg(first: int, last: int, reference: int, n: int) -> float:
    middle = first + ((last - first) % n) / 2.0
    return ((middle - reference) * 360.0 / n) % 360.0


def error_deg(angle: float) -> float:
    return abs((angle - 180.0 + 180.0) % 360.0 - 180.0)


def accuracy(cache: Path, seeds: List[int], width: int, height: int) -> None:
    print(f"== Accuracy on ipens-synth orbits ({width}x{height}, textured walls), reference frame 0")
    print(f"{'scene':<26} {'region':<6} {'first..last':>12} {'frames':>6} {'centre':>8} {'error':>7}")
    worst = {"plant": 0.0, "full": 0.0}
    for species in ("rice", "wheat"):
        for n in (60, 120):
            for seed in seeds:
                out = cache / f"{species}_{n}_s{seed}_{width}x{height}"
                if not (out / "transforms.json").is_file():
                    t0 = time.perf_counter()
                    generate_scene(out, species, seed, n, width, height, overwrite=True)
                    print(f"  (generated {out.name} in {time.perf_counter() - t0:.0f} s)")
                data = load_dataset_frames(out)
                paths = [data.image_path(i) for i in range(len(data))]
                for region in ("plant", "full"):
                    rear = find_rear_frames(paths, reference=0, region=region, sizes_wh=data.sizes_wh)
                    if rear.first is None:
                        print(f"{out.name:<26} {region:<6} {'none':>12} {0:>6} {'-':>8} {'-':>7}")
                        worst[region] = float("inf")
                        continue
                    c = centre_deg(rear.first, rear.last, 0, n)
                    e = error_deg(c)
                    worst[region] = max(worst[region], e)
                    span = f"{rear.first}..{rear.last}"
                    print(f"{out.name:<26} {region:<6} {span:>12} {len(rear.frames):>6} {c:>7.1f}° {e:>6.1f}°")
    print(f"worst centre error: plant {worst['plant']:.1f}° (target <= 15°), paper's whole-frame {worst['full']:.1f}°")


def serial_full_resolution(paths: List[Path]) -> Tuple[float, float]:
    """(wall, CPU) seconds of the naive method: read, grey, SSIM of frame and mirror at full
    size, one frame after the other."""
    from skimage.metrics import structural_similarity

    t0, c0 = time.perf_counter(), time.process_time()
    ref = to_grey(cv2.imread(str(paths[0])))
    for p in paths:
        g = to_grey(cv2.imread(str(p)))
        m = np.ascontiguousarray(g[:, ::-1])
        kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0)
        _ = structural_similarity(ref, m, **kw) - structural_similarity(ref, g, **kw)
    return time.perf_counter() - t0, time.process_time() - c0


def speed(cache: Path, repeats: int) -> None:
    print(f"\n== Speed: 120 frames at 1280x720 on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print("   (wall seconds depend on what else runs; CPU seconds are this process's user+system time)")
    for ext in ("png", "jpg"):
        folder = cache / f"speed_1280x720_{ext}"
        paths = sorted(folder.glob(f"*.{ext}"))
        if len(paths) != 120:
            paths = render_orbit(folder, 120, 1280, 720, "textured", seed=0, ext=ext)
        sizes = [(1280, 720)] * len(paths)
        walls, cpus = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            rear = find_rear_frames(paths, reference=0, sizes_wh=sizes)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        fast, fast_cpu = statistics.median(walls), statistics.median(cpus)
        skim, skim_cpu = serial_full_resolution(paths)
        print(f"[{ext}] find_rear_frames: {fast:.2f} s wall, {fast_cpu:.2f} s CPU (median of {repeats}; target <= 3 s), "
              f"rear {rear.first}..{rear.last}, centre {centre_deg(rear.first, rear.last, 0, 120):.1f}°")
        print(f"[{ext}] serial full-resolution SSIM, scikit-image:   {skim:.2f} s wall, {skim_cpu:.2f} s CPU "
              f"-> ratio {skim / fast:.1f}x wall, {skim_cpu / fast_cpu:.1f}x CPU (target >= 10x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/ipens-bench-rear-frames"))
    parser.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0])
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-accuracy", action="store_true")
    args = parser.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    if not args.skip_accuracy:
        accuracy(args.cache, args.seeds, args.width, args.height)
    speed(args.cache, args.repeats)


if __name__ == "__main__":
    main()
