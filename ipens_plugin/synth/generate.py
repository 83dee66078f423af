"""`generate_scene`: write one synthetic capture (docs/formats.md §1, §2, §3, §6) to a folder.

Output (all world coordinates in cm, dataset frame = world frame, z up):
    OUT/transforms.json        nerfstudio cameras (OPENCV, no distortion), "units": "cm"
    OUT/images/frame_%05d.png  RGB renders on a 360 degree orbit
    OUT/prompts.json           2 positive + 2 negative clicks per visible target on
                               frame 0 and on the rear frame F // 2 (docs/formats.md §2)
    OUT/gt/masks/<stem>.png    uint16 instance id per pixel (0 = pot, soil, booth)
    OUT/gt/instances.json      {"units", "species", "seed", "height_cm", "trait_definitions",
                               "instances": [{"id", "class", "tiller", "traits"}]}
    OUT/gt/surface.ply         area-uniform labelled surface samples of the plant, pot and
                               soil (not the booth): x y z float32, red green blue uint8,
                               instance int32 (binary little-endian)

The whole folder is built beside OUT and renamed into place, so OUT is either the old
content or a complete scene. Everything is a function of (species, seed, frames, width,
height, framing): the same arguments give byte-identical files.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Tuple

import cv2
import numpy as np
from scipy import ndimage
from tqdm import tqdm

from ipens_plugin.formats.atomic import atomic_directory
from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts, save_prompts
from ipens_plugin.synth import noise
from ipens_plugin.synth import organs as og
from ipens_plugin.synth.plant import Plant, build_plant
from ipens_plugin.synth.scene import Camera, Renderer, make_camera, orbit_cameras

SURFACE_POINTS = 200_000
MIN_POINTS = {"grain": 60, "panicle": 300, "leaf": 300, "stem": 300}
MIN_VISIBLE_PX = {"grain": 4, "panicle": 15, "leaf": 15, "stem": 15}


TRAIT_DEFINITIONS = {
    "leaf": "length: midrib arc length; width: maximal width across the blade; area: one-sided blade area",
    "grain": "volume: ellipsoid volume (the closed mesh encloses the same volume)",
    "panicle": "volume: enclosed volume of the closed spike mesh",
    "stem": "length: arc length of the instance's main axis (rice main tiller: culm + panicle rachis; "
            "culm_length: culm alone)",
}


Framing = Literal["centred", "high"]
FRAMINGS: Dict[str, Callable[[int], Dict[str, float]]] = {
    "centred": lambda height_px: {},
    "high": lambda height_px: {"aim_height_fraction": 0.1, "top_margin_px": -0.03 * height_px},
}
"""Orbit settings per framing (synth/scene.py: orbit_cameras), given the image height. "high" is a booth
camera set up for the pot: it looks at the plant's base, so the panicle stands at the top edge of the
frames and leaves them by up to 3 % of the height in the views where it stands highest."""


class SynthError(ValueError):
    """Bad arguments for a synthetic scene (the command turns it into exit code 2)."""


def _rngs(seed: int, n: int) -> List[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def generate_scene(
    out_dir: Path,
    species: str = "rice",
    seed: int = 0,
    frames: int = 60,
    width: int = 320,
    height: int = 240,
    overwrite: bool = False,
    progress: bool = False,
    framing: Framing = "centred",
) -> Path:
    """Render a synthetic plant capture with ground truth into `out_dir`; returns `out_dir`.

    Refuses (SynthError) to replace a non-empty `out_dir` unless `overwrite`.
    """
    out_dir = Path(out_dir)
    if species not in og.SPECIES:
        raise SynthError(f"species must be one of {', '.join(og.SPECIES)}, got {species!r}")
    if frames < 2 or width < 16 or height < 16:
        raise SynthError(f"need frames >= 2 and an image of at least 16x16 px, got {frames} frames {width}x{height}")
    if out_dir.exists() and not out_dir.is_dir():
        raise SynthError(f"{out_dir} exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise SynthError(f"{out_dir} is not empty; pass --overwrite to replace it")
    with atomic_directory(out_dir) as tmp:
        _write_scene(tmp, species, seed, frames, width, height, progress, framing)
    return out_dir


def build_scene(species: str, seed: int, frames: int, width: int, height: int,
                framing: Framing = "centred") -> Tuple[Plant, Renderer, Camera, np.ndarray]:
    """The scene of (species, seed) without writing anything: plant, renderer, camera, poses [F, 4, 4]."""
    plant_rng, texture_rng, orbit_rng, _, _ = _rngs(seed, 5)
    plant = build_plant(species, plant_rng)
    renderer = Renderer(plant, texture_rng)
    camera = make_camera(width, height)
    poses = orbit_cameras(plant, camera, frames, orbit_rng, **FRAMINGS[framing](height))
    return plant, renderer, camera, poses


def _write_scene(root: Path, species: str, seed: int, frames: int, width: int, height: int, progress: bool,
                 framing: Framing) -> None:
    plant, renderer, camera, poses = build_scene(species, seed, frames, width, height, framing)
    _, _, _, surface_rng, prompt_rng = _rngs(seed, 5)
    (root / "images").mkdir()
    (root / "gt" / "masks").mkdir(parents=True)
    masks: Dict[int, np.ndarray] = {}
    frame_entries = []
    start = time.perf_counter()
    for k in tqdm(range(frames), desc="rendering", disable=not progress):
        rgb, mask = renderer.render(poses[k], camera)
        name = f"frame_{k:05d}.png"
        cv2.imwrite(str(root / "images" / name), np.ascontiguousarray(rgb[..., ::-1]))
        cv2.imwrite(str(root / "gt" / "masks" / name), mask)
        if k in (0, frames // 2):
            masks[k] = mask
        frame_entries.append({"file_path": f"images/{name}",
                              "transform_matrix": [[round(float(v), 8) for v in row] for row in poses[k]]})
    render_s = time.perf_counter() - start
    transforms = {
        "camera_model": "OPENCV",
        "fl_x": camera.fx, "fl_y": camera.fy, "cx": camera.cx, "cy": camera.cy,
        "w": camera.width, "h": camera.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "units": "cm",
        "frames": frame_entries,
    }
    (root / "transforms.json").write_text(json.dumps(transforms, indent=2) + "\n")
    instances = {"units": "cm", "species": species, "seed": int(seed), "height_cm": round(plant.height_cm, 4),
                 "trait_definitions": TRAIT_DEFINITIONS, "instances": plant.instances()}
    (root / "gt" / "instances.json").write_text(json.dumps(instances, indent=2) + "\n")
    write_surface_ply(root / "gt" / "surface.ply", *surface_samples(plant, renderer, surface_rng))
    labels = {o.instance_id: o.label for o in plant.organs}
    save_prompts(root / "prompts.json", clicks_from_masks(masks, labels, prompt_rng))
    if progress:
        print(f"ipens-synth: rendered {frames} frames at {width}x{height} in {render_s:.1f} s")


def surface_samples(plant: Plant, renderer: Renderer, rng: np.random.Generator,
                    n_points: int = SURFACE_POINTS) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform labelled samples of organs, pot and soil: points [N, 3], colours uint8 [N, 3], instance [N]."""
    geoms = [(v, f) for v, f, _ in plant.props] + [o.geometry() for o in plant.organs]
    ids = [0] * len(plant.props) + [o.instance_id for o in plant.organs]
    mins = [MIN_POINTS["stem"]] * len(plant.props) + [MIN_POINTS[o.label] for o in plant.organs]
    colours = [c for _, _, c in plant.props] + [o.albedo for o in plant.organs]
    pts, inst, src = og.sample_surface([g[0] for g in geoms], [g[1] for g in geoms], ids, rng, n_points, mins)
    base = np.asarray(colours, dtype=np.float32)[src[:, 0]]
    n = noise.sample_trilinear(renderer.noise, pts, renderer.noise_lo, renderer.noise_hi)
    amp = np.where(inst == 0, 0.5, 0.25).astype(np.float32)
    rgb = np.clip(np.round(base * (1.0 + amp * (2.0 * n - 1.0))[:, None] * 255.0), 0, 255).astype(np.uint8)
    return pts.astype(np.float32), rgb, inst.astype(np.int32)


def write_surface_ply(path: Path, points: np.ndarray, colours: np.ndarray, instance: np.ndarray) -> None:
    """Binary little-endian PLY with x y z float32, red green blue uint8, instance int32."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                      ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("instance", "<i4")])
    data = np.empty(len(points), dtype=dtype)
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    data["red"], data["green"], data["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    data["instance"] = instance
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "property int instance\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())


def read_surface_ply(path: Path) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, 3] float32, colours [N, 3] uint8, instance [N] int32) of a `write_surface_ply` file."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    count = int(next(line.split()[-1] for line in raw[:end].decode().splitlines() if line.startswith("element vertex")))
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                      ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("instance", "<i4")])
    data = np.frombuffer(raw[end:], dtype=dtype, count=count)
    pts = np.stack([data["x"], data["y"], data["z"]], -1)
    rgb = np.stack([data["red"], data["green"], data["blue"]], -1)
    return pts, rgb, data["instance"].copy()


def _pick_clicks(mask: np.ndarray, target: int, rng: np.random.Generator) -> Optional[np.ndarray]:
    """[4, 2] pixel clicks (x, y): two deep inside the target, two just outside it; None if too small."""
    inside = mask == target
    inside_dt = ndimage.distance_transform_edt(np.pad(inside, 1))[1:-1, 1:-1]
    ys, xs = np.nonzero(inside)
    depth = inside_dt[ys, xs]
    first = int(np.argmax(depth))
    p1 = np.array([xs[first], ys[first]])
    extent = max(np.ptp(xs), np.ptp(ys), 1)
    dist1 = np.hypot(xs - p1[0], ys - p1[1])
    score = depth / depth.max() * np.minimum(1.0, dist1 / (0.35 * extent))
    second = int(np.argmax(score))
    p2 = np.array([xs[second], ys[second]])
    outside_dt = ndimage.distance_transform_edt(~inside)
    ring = (outside_dt >= 2.0) & (outside_dt <= 5.0)
    ry, rx = np.nonzero(ring)
    if len(rx) < 2:
        return None
    n1 = int(rng.integers(len(rx)))
    q1 = np.array([rx[n1], ry[n1]])
    n2 = int(np.argmax(np.hypot(rx - q1[0], ry - q1[1])))
    q2 = np.array([rx[n2], ry[n2]])
    return np.stack([p1, p2, q1, q2]).astype(np.float32)


def clicks_from_masks(masks: Dict[int, np.ndarray], labels: Dict[int, str], rng: np.random.Generator) -> PromptSet:
    """Clicks as a user gives them on the key frames `masks` {frame index: label image}."""
    targets = []
    for tid in sorted(labels):
        prompts = []
        for frame in sorted(masks):
            mask = masks[frame]
            if int((mask == tid).sum()) < MIN_VISIBLE_PX[labels[tid]]:
                continue
            points = _pick_clicks(mask, tid, rng)
            if points is not None:
                prompts.append(FramePrompt(frame, points, np.array([1, 1, 0, 0], dtype=np.int64)))
        if prompts:
            targets.append(TargetPrompts(id=tid, label=labels[tid], prompts=tuple(prompts)))
    return PromptSet(targets=tuple(targets))

