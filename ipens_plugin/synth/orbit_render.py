"""A tiny renderer of 360° orbits around a green, asymmetric toy plant, for the rear-frame tests and benchmark.

Leaves are 3D curves drawn as tapering strokes, far to near (painter's order), above a brown
pot; the camera circles the plant at a fixed height, frame i at azimuth 360·i/F, looking at
the plant. Walls are either plain (the paper's booth) or a random colourful panorama that
turns with the camera (a textured background as structure from motion needs). Unlike
`generate_scene` it is fast at 1280x720 and gives no ground truth beyond the azimuth of
each frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Literal, Tuple

import cv2
import numpy as np

Walls = Literal["plain", "textured", "vivid"]


def make_plant(seed: int, n_leaves: int = 7) -> List[np.ndarray]:
    """Leaf centre lines, each [K, 3] (x, y up, z), from the pot top outwards, deliberately lopsided."""
    rng = np.random.default_rng(seed)
    leaves = []
    for k in range(n_leaves):
        azimuth = rng.uniform(0, 2 * np.pi)
        tilt = rng.uniform(0.25, 1.0)
        length = rng.uniform(0.6, 1.3)
        droop = rng.uniform(0.3, 0.9)
        t = np.linspace(0, 1, 24)[:, None]
        radial = length * np.sin(tilt) * t
        up = length * np.cos(tilt) * t - droop * length * t**2 * np.sin(tilt)
        twist = 0.4 * rng.uniform(-1, 1) * t
        x = radial * np.cos(azimuth + twist)
        z = radial * np.sin(azimuth + twist)
        leaves.append(np.hstack([x, up + 0.35, z]))
    return leaves


def panorama(seed: int, width: int = 2048, height: int = 512, vivid: bool = False) -> np.ndarray:
    """A random wall texture (BGR) covering 360° of azimuth: grey-beige noise with posters.

    `vivid` makes a harsh stress case instead: a saturated rainbow with as much green as
    anything else.
    """
    rng = np.random.default_rng(seed + 1000)
    base = rng.uniform(0, 255, (height // 16, width // 16, 3)).astype(np.float32)
    if not vivid:
        grey = base.mean(axis=2, keepdims=True)
        base = 0.25 * base + 0.75 * grey
    big = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    fine = rng.uniform(-60, 60, (height, width, 1 if not vivid else 3)).astype(np.float32)
    fine = np.broadcast_to(cv2.GaussianBlur(fine, (0, 0), 1.5).reshape(height, width, -1), (height, width, 3))
    tex = np.clip(big + fine, 0, 255).astype(np.uint8)
    for _ in range(80):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(tex, (x, y), (x + int(rng.integers(10, 80)), y + int(rng.integers(10, 80))), colour, -1)
    return tex


def camera(angle_rad: float, radius: float = 4.0, height: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotation R and centre C (camera x right, y down, z forward)."""
    centre = np.array([radius * np.sin(angle_rad), height, radius * np.cos(angle_rad)])
    target = np.array([0.0, 0.6, 0.0])
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward]), centre


def render_frame(
    leaves: List[np.ndarray], angle_rad: float, width: int, height: int, walls: Walls, tex: np.ndarray
) -> np.ndarray:
    """One BGR frame of the orbit at `angle_rad`."""
    f = 1.1 * width
    cx, cy = width / 2.0, height / 2.0
    rot, centre = camera(angle_rad)
    if walls == "plain":
        img = np.full((height, width, 3), (205, 200, 195), np.uint8)
        img[int(height * 0.78) :] = (170, 170, 170)
    else:
        cols = np.arange(width)
        azimuth = angle_rad + np.arctan((cols - cx) / f)
        u = ((azimuth / (2 * np.pi)) % 1.0) * tex.shape[1]
        v = np.linspace(0, tex.shape[0] - 1, height)
        map_x = np.broadcast_to(u[None, :], (height, width)).astype(np.float32)
        map_y = np.broadcast_to(v[:, None], (height, width)).astype(np.float32)
        img = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    def project(points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        cam = (points - centre) @ rot.T
        return np.stack([f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy], 1), cam[:, 2]

    pot = np.array([[x, y, 0.0] for x, y in ((-0.35, 0.35), (0.35, 0.35), (0.25, -0.05), (-0.25, -0.05))])
    pot_px, _ = project(pot)
    cv2.fillPoly(img, [np.round(pot_px).astype(np.int32)], (40, 70, 120), cv2.LINE_AA)
    strokes = []
    for k, leaf in enumerate(leaves):
        px, depth = project(leaf)
        for j in range(len(leaf) - 1):
            strokes.append((float(depth[j : j + 2].mean()), k, j, px[j], px[j + 1], depth[j]))
    strokes.sort(key=lambda s: -s[0])
    for _, k, j, p0, p1, depth in strokes:
        shade = 0.6 + 0.4 * (k % 3) / 2
        green = (int(40 * shade), int(170 * shade + 3 * j), int(60 * shade))
        thickness = max(1, int(round(0.035 * f / depth * (1.0 - 0.6 * j / 23))))
        cv2.line(img, tuple(np.round(p0).astype(int)), tuple(np.round(p1).astype(int)), green, thickness, cv2.LINE_AA)
    return img


def render_orbit(
    out_dir: Path, n_frames: int, width: int, height: int, walls: Walls, seed: int = 0, ext: str = "png"
) -> List[Path]:
    """Write frame i at azimuth 360·i/F to out_dir/frame_{i:05d}.{ext}; return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    leaves = make_plant(seed)
    tex = panorama(seed, vivid=walls == "vivid")
    paths = []
    for i in range(n_frames):
        img = render_frame(leaves, 2 * np.pi * i / n_frames, width, height, walls, tex)
        path = out_dir / f"frame_{i:05d}.{ext}"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


def circular_centre_deg(frames: List[int], n_frames: int) -> float:
    """Circular mean azimuth (degrees in [0, 360)) of the given frame indices."""
    angles = 2 * np.pi * np.asarray(frames, dtype=np.float64) / n_frames
    return float(np.degrees(np.arctan2(np.sin(angles).mean(), np.cos(angles).mean())) % 360.0)
