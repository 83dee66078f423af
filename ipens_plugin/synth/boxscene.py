"""A tiny ray-cast test scene for the rig: a textured cube on the floor of a textured room, seen from an orbit.

Independent of the plant generator (`generate_scene`), it gives exact poses and exact depth
(which the generator does not), so the SfM, depth-scale and .bag paths of `ipens_plugin.rig`
can be tested and benchmarked on their own. Units are whatever the caller means (tests use
centimetres).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from ipens_plugin.rig.geometry import CV_TO_GL


@dataclass(frozen=True)
class BoxScene:
    room_half: float = 80.0
    """The room is the cube [-room_half, room_half]^3; z is up."""
    cube_half: float = 8.0
    """Central object: the cube [-cube_half, cube_half]^3 (the "plant" at the origin)."""
    seed: int = 0
    texture_px: int = 384
    marker_side: float = 0.0
    """If > 0: an ArUco DICT_4X4_50 marker (id 0) of this side, centred on the cube's +x face, upright."""


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """[size, size, 3] float texture: a sum of value noise at several scales (plenty of SIFT corners)."""
    tex = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((4, 0.5), (12, 0.3), (40, 0.25), (120, 0.2)):
        small = rng.random((cells, cells, 3)).astype(np.float32)
        tex += weight * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    tex -= tex.min()
    return tex / tex.max()


def _marker_texture(size: int, fraction: float) -> np.ndarray:
    """White face texture with a centred marker covering `fraction` of its side, laid out so that it reads
    unmirrored and upright from outside the +x face (texture rows run along +y, columns along +z)."""
    side = int(round(size * fraction))
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), 0, side)
    seen = np.full((size, size), 255, np.uint8)  # as seen: rows go down (-z), columns go right (+y)
    o = (size - side) // 2
    seen[o : o + side, o : o + side] = marker
    tex = seen[::-1, :].T  # tex[y, z] = seen[row(-z), col(y)]
    return np.repeat(tex[..., None], 3, axis=2).astype(np.float32) / 255.0


def orbit_c2w_gl(n: int, radius: float, height: float, target: Tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """[n, 4, 4] camera-to-world (OpenGL) on a horizontal circle about the z axis, looking at `target`."""
    out = np.zeros((n, 4, 4))
    target = np.asarray(target, np.float64)
    for k in range(n):
        a = 2 * np.pi * k / n
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height])
        back = centre - target
        back /= np.linalg.norm(back)  # OpenGL camera +z points away from what it looks at
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        out[k, :3, :3] = np.stack([right, up, back], axis=1)
        out[k, :3, 3] = centre
        out[k, 3, 3] = 1.0
    return out


def render(
    scene: BoxScene, c2w_gl: np.ndarray, fx: float, fy: float, cx: float, cy: float, width: int, height: int
) -> Tuple[np.ndarray, np.ndarray]:
    """Render one view: (bgr uint8 [H, W, 3], depth [H, W] float32 = z along the optical axis, scene units)."""
    rng = np.random.default_rng(scene.seed)
    textures = [_texture(rng, scene.texture_px) for _ in range(6 + 5)]
    if scene.marker_side > 0:
        textures[6 + 1] = _marker_texture(scene.texture_px, scene.marker_side / (2 * scene.cube_half))
    c2w_cv = c2w_gl @ CV_TO_GL
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dirs_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    dirs = dirs_cam @ c2w_cv[:3, :3].T
    origin = c2w_cv[:3, 3]
    big = scene.room_half
    lo_obj = np.array([-scene.cube_half, -scene.cube_half, -scene.cube_half])
    hi_obj = -lo_obj

    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        # Room: exit distance through the interior of [-big, big]^3.
        t_room = np.minimum.reduce([np.maximum((big - origin[i]) * inv[:, i], (-big - origin[i]) * inv[:, i]) for i in range(3)])
        face_room = np.argmin(
            np.stack([np.maximum((big - origin[i]) * inv[:, i], (-big - origin[i]) * inv[:, i]) for i in range(3)], 1), 1
        )
        # Object: slab entry into the central cube.
        t0 = (lo_obj - origin) * inv
        t1 = (hi_obj - origin) * inv
        t_near = np.minimum(t0, t1)
        t_enter = t_near.max(1)
        t_leave = np.maximum(t0, t1).min(1)
        hit_obj = (t_enter <= t_leave) & (t_enter > 0)
        face_obj = np.argmax(t_near, 1)
    t = np.where(hit_obj, t_enter, t_room)
    points = origin + t[:, None] * dirs
    colour = np.zeros((len(t), 3), np.float32)
    for is_obj, face, half, offset in ((False, face_room, big, 0), (True, face_obj, scene.cube_half, 6)):
        sel_any = hit_obj if is_obj else ~hit_obj
        for axis in range(3):
            sel = sel_any & (face == axis)
            if not sel.any():
                continue
            p = points[sel]
            side = (p[:, axis] > 0).astype(int)
            a, b = [i for i in range(3) if i != axis]
            for s in (0, 1):
                m = side == s
                tex = textures[offset + min(2 * axis + s, 4 if is_obj else 5)]
                rows = (p[m, a] / half * 0.5 + 0.5) * (scene.texture_px - 1)
                cols = (p[m, b] / half * 0.5 + 0.5) * (scene.texture_px - 1)
                idx = np.flatnonzero(sel)[m]
                for c in range(3):
                    colour[idx, c] = map_coordinates(tex[..., c], [rows, cols], order=1, mode="nearest")
    bgr = (np.clip(colour, 0, 1) * 255).astype(np.uint8).reshape(height, width, 3)
    depth = (t * dirs_cam[:, 2]).astype(np.float32).reshape(height, width)
    return bgr, depth
