"""The capture booth, the camera orbit and the ray-cast renderer.

World frame: z up, cm. The booth is a closed box (floor z=0, ceiling, four walls) with
its own non-repeating colour noise on each face; the plant stands at the origin. The
camera circles the plant (a 360 degree robot-arm orbit) at a slight elevation, looking
at the plant's centre; `orbit_cameras` returns camera-to-world matrices in the OpenGL
convention of transforms.json (x right, y up, looking down -z).

Rendering (`Renderer.render`) casts rays with Open3D's `RaycastingScene`: colour is the
mean of a 2x2 grid of sub-pixel rays, shaded Lambert + ambient under fixed lights (so a
surface looks the same from every view, as under the booth's lamps), with the plant and
pot casting shadows of the key light; the instance mask
comes from the single ray through each pixel centre (pixel (i, j) spans [i, i+1) x
[j, j+1), its centre ray passes through (i + 0.5, j + 0.5)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np
import open3d as o3d

from ipens_plugin.synth import noise
from ipens_plugin.synth.plant import Plant

BOOTH_HALF_WIDTH_CM = 100.0
BOOTH_HEIGHT_CM = 200.0
TEXTURE_SIZE = 1024
VERTICAL_FOV_DEG = 55.0
FINEST_CELLS = 192
"""Finest noise octave, in cells across a 200 cm booth face (~1 cm): features for SfM at a few
pixels, nothing sub-pixel that a radiance field could only blur."""

LIGHTS = [  # (direction towards the light, intensity)
    (np.array([0.35, -0.45, 1.0]), 0.55),
    (np.array([-0.6, 0.5, 0.35]), 0.30),
    (np.array([0.2, 0.6, -0.4]), 0.12),
]
AMBIENT = 0.32
SHADOW_KEEP = 0.25
"""Share of the key light that reaches a point in the plant's or pot's shadow (soft bounce light)."""

WALL_PALETTE = np.array([
    [0.78, 0.46, 0.36], [0.36, 0.42, 0.66], [0.88, 0.80, 0.74], [0.26, 0.23, 0.27], [0.62, 0.35, 0.55],
], dtype=np.float32)
FLOOR_PALETTE = np.array([
    [0.45, 0.40, 0.40], [0.20, 0.22, 0.32], [0.70, 0.62, 0.58], [0.55, 0.30, 0.25],
], dtype=np.float32)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera, pixels (x right, y down)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def booth_textures(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """[6, size, size, 3] float32 colour textures: floor, ceiling, walls -x, +x, -y, +y."""
    faces = []
    for face in range(6):
        palette = FLOOR_PALETTE if face == 0 else WALL_PALETTE
        fields = np.stack([noise.fbm_2d(rng, size, base_cells=int(rng.integers(2, 5)), max_cells=FINEST_CELLS)
                           for _ in palette], -1)
        weights = np.exp(25.0 * (fields - fields.max(-1, keepdims=True)))
        weights /= weights.sum(-1, keepdims=True)
        colour = weights @ palette
        detail = noise.fbm_2d(rng, size, base_cells=24, falloff=0.85, max_cells=FINEST_CELLS)
        colour *= (0.6 + 0.8 * detail)[..., None]
        faces.append(np.clip(colour, 0.0, 1.0))
    return np.stack(faces).astype(np.float32)


def booth_mesh() -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, face index 0..5 per triangle) of the closed booth box."""
    h, top = BOOTH_HALF_WIDTH_CM, BOOTH_HEIGHT_CM
    quads = [
        [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)],
        [(-h, -h, top), (h, -h, top), (h, h, top), (-h, h, top)],
        [(-h, -h, 0), (-h, h, 0), (-h, h, top), (-h, -h, top)],
        [(h, -h, 0), (h, h, 0), (h, h, top), (h, -h, top)],
        [(-h, -h, 0), (h, -h, 0), (h, -h, top), (-h, -h, top)],
        [(-h, h, 0), (h, h, 0), (h, h, top), (-h, h, top)],
    ]
    verts = np.array(quads, dtype=np.float64).reshape(-1, 3)
    faces = np.concatenate([[[4 * q, 4 * q + 1, 4 * q + 2], [4 * q, 4 * q + 2, 4 * q + 3]] for q in range(6)])
    return verts, faces.astype(np.int64), np.repeat(np.arange(6), 2)


def booth_uv(points: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Texture coordinates in [0, 1]^2 of booth hit `points` [N, 3] on booth `face` [N]."""
    h, top = BOOTH_HALF_WIDTH_CM, BOOTH_HEIGHT_CM
    x = (points[:, 0] + h) / (2 * h)
    y = (points[:, 1] + h) / (2 * h)
    z = points[:, 2] / top
    u = np.where(face < 2, x, np.where(face < 4, y, x))
    v = np.where(face < 2, y, z)
    return np.stack([u, v], -1)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world (OpenGL: x right, y up, -z forward) at `eye` looking at `target`, z up."""
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -forward, eye
    return c2w


def make_camera(width: int, height: int) -> Camera:
    fy = 0.5 * height / np.tan(np.radians(VERTICAL_FOV_DEG) / 2)
    return Camera(width, height, float(fy), float(fy), width / 2.0, height / 2.0)


def project(points: np.ndarray, c2w: np.ndarray, cam: Camera) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] (x right, y down) and depth [N] of world `points` in an OpenGL camera."""
    w2c = np.linalg.inv(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    depth = -pc[:, 2]
    u = cam.fx * pc[:, 0] / depth + cam.cx
    v = -cam.fy * pc[:, 1] / depth + cam.cy
    return np.stack([u, v], -1), depth


def orbit_cameras(plant: Plant, cam: Camera, frames: int, rng: np.random.Generator,
                  elevation_deg: float = 12.0, aim_height_fraction: float = 0.5,
                  top_margin_px: float = 4.0) -> np.ndarray:
    """[frames, 4, 4] camera-to-world on a 360 degree orbit around the plant, far enough to keep it in view.

    The cameras look at the plant's axis at `aim_height_fraction` of its height: 0.5 centres it;
    a low aim puts the top of the plant (the panicle) near the top edge of every frame, as a
    booth camera set up for the pot does. A negative `top_margin_px` lets the top of the plant
    leave the frame by up to that much in the views where it stands highest.
    """
    verts = plant.plant_vertices()
    lo, hi = verts.min(0), verts.max(0)
    target = np.array([0.0, 0.0, lo[2] + aim_height_fraction * (hi[2] - lo[2])])
    start = rng.uniform(0.0, 2 * np.pi)
    angles = start + 2 * np.pi * np.arange(frames) / frames
    # a robot arm's orbit is not perfectly level: a gentle +-3 degree wave in elevation also
    # breaks the focal-length / tilt ambiguity a perfectly planar orbit leaves to SfM
    elev = np.radians(elevation_deg + 3.0 * np.sin(2.0 * (angles - start) + rng.uniform(0, 2 * np.pi)))
    margin = 4.0
    subset = verts[:: max(1, len(verts) // 4000)]
    radius = 55.0
    for _ in range(40):
        poses = []
        for a, e in zip(angles, elev):
            eye = target + radius * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
            poses.append(look_at(eye, target))
        fits = True
        for c2w in poses[:: max(1, frames // 24)]:
            uv, depth = project(subset, c2w, cam)
            if (depth <= 1.0).any() or (uv[:, 0] < margin).any() or (uv[:, 0] > cam.width - margin).any() \
                    or (uv[:, 1] < top_margin_px).any() or (uv[:, 1] > cam.height - margin).any():
                fits = False
                break
        if fits or radius >= 0.95 * BOOTH_HALF_WIDTH_CM:
            break
        radius *= 1.04
    return np.stack(poses)


class Renderer:
    """Ray-casts one plant in the booth; holds the merged mesh and per-triangle attributes."""

    def __init__(self, plant: Plant, rng: np.random.Generator) -> None:
        bv, bf, bface = booth_mesh()
        verts: List[np.ndarray] = [bv]
        faces: List[np.ndarray] = [bf]
        instance = [np.zeros(len(bf), dtype=np.int32)]
        material = [bface.astype(np.int32)]
        albedo = [np.zeros((len(bf), 3), dtype=np.float32)]
        offset = len(bv)
        textured = [(v, f, c, 0, 0.5) for v, f, c in plant.props]
        textured += [(*o.geometry(), o.albedo, o.instance_id, 0.25) for o in plant.organs]
        strength = [np.zeros(len(bf), dtype=np.float32)]
        for v, f, colour, iid, amp in textured:
            verts.append(v)
            faces.append(f + offset)
            offset += len(v)
            instance.append(np.full(len(f), iid, dtype=np.int32))
            material.append(np.full(len(f), 6, dtype=np.int32))
            albedo.append(np.tile(np.asarray(colour, dtype=np.float32), (len(f), 1)))
            strength.append(np.full(len(f), amp, dtype=np.float32))
        self.vertices = np.concatenate(verts)
        self.faces = np.concatenate(faces).astype(np.int64)
        self.tri_instance = np.concatenate(instance)
        self.tri_material = np.concatenate(material)
        self.tri_albedo = np.concatenate(albedo)
        self.tri_strength = np.concatenate(strength)
        self.vertex_normals = _vertex_normals(self.vertices, self.faces).astype(np.float32)
        self.textures = booth_textures(rng)
        self.noise_lo, self.noise_hi = noise.box_bounds(self.vertices[len(bv):], 1.0)
        self.noise = noise.fbm_3d(rng, (128, 128, 128), base_cells=4)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)), o3d.core.Tensor(self.faces.astype(np.uint32))
        )
        n_booth = len(bv)
        self.shadow_scene = o3d.t.geometry.RaycastingScene()
        self.shadow_scene.add_triangles(
            o3d.core.Tensor(self.vertices[n_booth:].astype(np.float32)),
            o3d.core.Tensor((self.faces[len(bf):] - n_booth).astype(np.uint32)),
        )
        key = LIGHTS[0][0]
        self.key_light = (key / np.linalg.norm(key)).astype(np.float32)
        self.light_matrix = np.stack([i * d / np.linalg.norm(d) for d, i in LIGHTS], axis=1).astype(np.float32)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.concatenate([origins, dirs], -1).astype(np.float32)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        return {k: hits[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs")}

    def surface_colour(self, points: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Unlit albedo [N, 3] at surface `points` [N, 3] on triangles `tri` [N]."""
        colour = np.empty((len(points), 3), dtype=np.float32)
        material = self.tri_material[tri]
        booth = material < 6
        if booth.any():
            uv = booth_uv(points[booth], material[booth])
            colour[booth] = _sample_atlas(self.textures, material[booth], uv)
        other = ~booth
        if other.any():
            n = noise.sample_trilinear(self.noise, points[other], self.noise_lo, self.noise_hi)
            amp = self.tri_strength[tri[other]]
            colour[other] = self.tri_albedo[tri[other]] * (1.0 + amp * (2.0 * n - 1.0))[:, None]
        return colour

    def render(self, c2w: np.ndarray, cam: Camera, supersample: int = 2) -> Tuple[np.ndarray, np.ndarray]:
        """(RGB uint8 [H, W, 3], instance mask uint16 [H, W]) seen from camera-to-world `c2w`."""
        h, w = cam.height, cam.width
        offsets = (np.arange(supersample) + 0.5) / supersample
        jj, ii = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        px = np.stack([ii + ox for oy in offsets for ox in offsets])
        py = np.stack([jj + oy for oy in offsets for ox in offsets])
        hits, dirs = self._cast_pixels(px, py, c2w, cam)
        colour = self._shade(hits, dirs, c2w[:3, 3]).reshape(len(px), h * w, 3).mean(axis=0)
        centre_hits, _ = self._cast_pixels(ii + 0.5, jj + 0.5, c2w, cam)
        prim = centre_hits["primitive_ids"].astype(np.int64)
        valid = prim < len(self.faces)
        mask = np.zeros(h * w, dtype=np.uint16)
        mask[valid] = self.tri_instance[prim[valid]]
        rgb = np.clip(np.round(np.power(np.clip(colour, 0, 1), 1 / 1.15) * 255.0), 0, 255).astype(np.uint8)
        return rgb.reshape(h, w, 3), mask.reshape(h, w)

    def _cast_pixels(self, px: np.ndarray, py: np.ndarray, c2w: np.ndarray, cam: Camera) -> Tuple[dict, np.ndarray]:
        d_cam = np.stack([(px - cam.cx) / cam.fx, -(py - cam.cy) / cam.fy, -np.ones_like(px)], -1).reshape(-1, 3)
        dirs = d_cam @ c2w[:3, :3].T
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
        return self.cast(origins, dirs), dirs

    def _shade(self, hits: dict, dirs: np.ndarray, eye: np.ndarray) -> np.ndarray:
        prim = hits["primitive_ids"].astype(np.int64)
        valid = prim < len(self.faces)
        out = np.zeros((len(prim), 3), dtype=np.float32)
        tri = prim[valid]
        d = dirs[valid].astype(np.float32)
        points = eye.astype(np.float32) + d * hits["t_hit"][valid][:, None]
        bary = hits["primitive_uvs"][valid]
        f = self.faces[tri]
        vn = self.vertex_normals
        normal = (1 - bary[:, :1] - bary[:, 1:]) * vn[f[:, 0]] + bary[:, :1] * vn[f[:, 1]] + bary[:, 1:] * vn[f[:, 2]]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        facing = np.einsum("ij,ij->i", normal, d) > 0
        normal[facing] *= -1.0
        light = normal @ self.light_matrix
        np.maximum(light, 0.0, out=light)
        lit = light[:, 0] > 0
        origins = points[lit] + 0.02 * normal[lit]
        rays = np.concatenate([origins, np.broadcast_to(self.key_light, origins.shape)], -1)
        shadowed = self.shadow_scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(rays))).numpy()
        light[np.flatnonzero(lit)[shadowed], 0] *= SHADOW_KEEP
        shade = AMBIENT + light.sum(axis=1)
        out[valid] = self.surface_colour(points, tri) * shade[:, None]
        return out


def _sample_atlas(textures: np.ndarray, face: np.ndarray, uv: np.ndarray) -> np.ndarray:
    out = np.empty((len(uv), 3), dtype=np.float32)
    for k in np.unique(face):
        sel = face == k
        out[sel] = noise.sample_bilinear(textures[k], uv[sel])
    return out


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
