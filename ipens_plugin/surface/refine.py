"""Multi-view photometric refinement of rendered surface points along their camera rays.

A radiance field trained for minutes on a CPU puts dark, weakly textured surfaces (soil,
the pot) 1-3 cm off, consistently in every view, while the photos themselves agree only
at the true depth. So each rendered surface point of frame i is slid along its ray from
camera i: candidate depths every `step` within +-`search` of the rendered one. At each
candidate, a small fronto-parallel patch around the pixel (in frame i's photo) is
compared with the photos of neighbouring frames at the candidate's projections (mean
absolute colour difference, a plane-sweep as in multi-view stereo). A neighbour counts
only where the candidate is not hidden behind that neighbour's own rendered surface by
more than `search`; the cost of a candidate is the mean over the better half of the
neighbours that see it, so an occluder in a few views does not pull a point off. The
point moves to the cheapest candidate.

Everything is in the dataset frame and its units (cm for generated scenes); pixels are
those of the original images (x right, y down, pixel centres at +0.5); cameras are OpenGL
camera-to-world, as in transforms.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from ipens_plugin.geometry.cameras import project_points

REFINE_SEARCH_CM = 3.0
"""Default half-width of the depth search: the field's depth of soil and pot is off by up to about 3 cm."""
REFINE_STEP_CM = 0.1
"""Default spacing of the searched depths, five per tolerance of the accuracy target (0.5 cm)."""
REFINE_VIEWS = 12


@dataclass(frozen=True)
class DepthRefinement:
    """How far and how finely to search along each ray, in dataset units, and against how many frames."""

    search: float
    step: float
    neighbour_count: int = REFINE_VIEWS
    max_angle_deg: float = 60.0
    min_gain: float = 0.0
    """A point moves only where its best cost is below (1 - min_gain) times the cost at its rendered depth."""

    @classmethod
    def in_cm(cls, per_cm: float, search_cm: float = REFINE_SEARCH_CM, step_cm: float = REFINE_STEP_CM,
              neighbour_count: int = REFINE_VIEWS, min_gain: float = 0.0) -> "DepthRefinement":
        """Settings given in cm, for a dataset with `per_cm` units per cm."""
        return cls(search_cm * per_cm, step_cm * per_cm, neighbour_count, min_gain=min_gain)


def neighbour_frames(c2w: np.ndarray, frame: int, count: int, max_angle_deg: float, min_angle_deg: float = 3.0) -> List[int]:
    """Up to `count` frames whose viewing direction is closest to frame `frame`'s, within (min, max] degrees.

    Frames looking almost the same way as the reference give no depth information (no
    baseline), frames beyond `max_angle_deg` see other sides of thin organs.
    """
    forward = -np.asarray(c2w, dtype=np.float64)[:, :3, 2]
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(forward @ forward[frame], -1.0, 1.0)))
    order = np.argsort(angle, kind="stable")
    return [int(j) for j in order if j != frame and min_angle_deg < angle[j] <= max_angle_deg][:count]


def _project(points: Tensor, c2w: np.ndarray, intrinsics: np.ndarray) -> Tuple[Tensor, Tensor]:
    """`geometry.cameras.project_points` for a tensor of any leading shape: pixels [..., 2], z-depth [...]."""
    pixels, z = project_points(points.reshape(-1, 3).numpy(), c2w, intrinsics)
    shape = points.shape[:-1]
    return torch.from_numpy(pixels).reshape(*shape, 2), torch.from_numpy(z).reshape(shape)


def _sample_image(image: Tensor, pixels: Tensor) -> Tensor:
    """Bilinear colours [..., 3] of a [3, H, W] float image at pixel positions [..., 2]."""
    height, width = image.shape[1:]
    grid = torch.stack([pixels[..., 0] / width * 2 - 1, pixels[..., 1] / height * 2 - 1], dim=-1)
    sampled = F.grid_sample(image[None], grid.reshape(1, -1, 1, 2).float(), mode="bilinear", align_corners=False)
    return sampled[0, :, :, 0].T.reshape(*pixels.shape[:-1], 3)


def _as_float_image(image: np.ndarray) -> Tensor:
    return torch.from_numpy(np.asarray(image[..., :3], dtype=np.float32) / 255.0).permute(2, 0, 1)


def refine_points_along_rays(
    points: np.ndarray,
    frame: int,
    c2w: np.ndarray,
    intrinsics: np.ndarray,
    images: Callable[[int], np.ndarray],
    z_depth_maps: Sequence[np.ndarray],
    depth_map_stride: int,
    neighbours: Sequence[int],
    search: float,
    step: float,
    patch_radius_px: int = 1,
    chunk: int = 2048,
    min_gain: float = 0.0,
) -> np.ndarray:
    """[M, 3] refined copies of frame `frame`'s surface points [M, 3] (dataset frame and units).

    Args:
        c2w, intrinsics: [F, 4, 4] OpenGL camera-to-world and [F, 4] fx, fy, cx, cy of every frame.
        images: frame index -> [H, W, 3] uint8 RGB photo at original resolution.
        z_depth_maps: per frame, the rendered z-depth (along the viewing axis, dataset units)
            every `depth_map_stride` pixels; inf where nothing opaque was rendered.
        neighbours: frames to compare with (see `neighbour_frames`); points stay where they
            are when fewer than two neighbours see them.
        search, step: half-width of the searched depth interval and its spacing, dataset units.
        min_gain: a point moves only where the best candidate's cost is below (1 - min_gain)
            times the cost at its rendered depth (0: always to the best candidate).
    """
    if step <= 0 or search <= 0:
        raise ValueError(f"depth refinement: search and step must be positive (got {search}, {step})")
    if not 0.0 <= min_gain < 1.0:
        raise ValueError(f"depth refinement: min_gain must be in [0, 1) (got {min_gain})")
    if len(points) == 0 or len(neighbours) < 2:
        return np.asarray(points, dtype=np.float64).copy()
    c2w = np.asarray(c2w, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    offsets = torch.arange(-search, search + 0.5 * step, step, dtype=torch.float64)
    zero_offset = int(offsets.abs().argmin())
    side = torch.arange(-patch_radius_px, patch_radius_px + 1, dtype=torch.float64)
    patch = torch.stack(torch.meshgrid(side, side, indexing="xy"), dim=-1).reshape(-1, 2)
    centre = len(patch) // 2
    reference = _as_float_image(images(frame))
    others = {j: _as_float_image(images(j)) for j in neighbours}
    occluder_depths = {j: torch.from_numpy(np.asarray(z_depth_maps[j], dtype=np.float64)) for j in neighbours}
    fx, fy, cx, cy = (float(v) for v in intrinsics[frame])
    rotation, origin = torch.from_numpy(c2w[frame, :3, :3]), torch.from_numpy(c2w[frame, :3, 3])
    refined = []
    for start in range(0, len(points), chunk):
        p = torch.from_numpy(np.asarray(points[start : start + chunk], dtype=np.float64))
        pixel, z = _project(p, c2w[frame], intrinsics[frame])
        patch_pixels = pixel[:, None, :] + patch[None]
        rays_cam = torch.stack(
            [(patch_pixels[..., 0] - cx) / fx, -(patch_pixels[..., 1] - cy) / fy, -torch.ones_like(patch_pixels[..., 0])],
            dim=-1,
        )
        ref_colours = _sample_image(reference, patch_pixels)
        # a metric step t along the centre ray changes its z-depth by t * cos(angle to the axis)
        cos_axis = 1.0 / rays_cam[:, centre].norm(dim=-1)
        z_candidates = z[:, None] + offsets[None] * cos_axis[:, None]
        candidates = origin + (rays_cam[:, None] * z_candidates[..., None, None]) @ rotation.T
        costs = []
        for j in neighbours:
            pixel_j, z_j = _project(candidates, c2w[j], intrinsics[j])
            height, width = others[j].shape[1:]
            inside = ((pixel_j[..., 0] >= 0) & (pixel_j[..., 0] < width) & (pixel_j[..., 1] >= 0) & (pixel_j[..., 1] < height)).all(-1)
            depth_map = occluder_depths[j]
            row = (pixel_j[..., centre, 1] // depth_map_stride).long().clamp(0, depth_map.shape[0] - 1)
            col = (pixel_j[..., centre, 0] // depth_map_stride).long().clamp(0, depth_map.shape[1] - 1)
            hidden = z_j[..., centre] > depth_map[row, col] + search
            difference = (_sample_image(others[j], pixel_j) - ref_colours[:, None]).abs().mean(dim=(-1, -2))
            costs.append(torch.where(inside & ~hidden, difference.double(), torch.tensor(float("nan"), dtype=torch.float64)))
        cost = torch.stack(costs, dim=-1)
        views_seeing = (~torch.isnan(cost)).sum(-1)
        best_half = (views_seeing.median(dim=1).values // 2).clamp(min=1)
        ranked = torch.sort(torch.nan_to_num(cost, nan=float("inf")), dim=-1).values
        mean_best = ranked.cumsum(-1).gather(-1, (best_half - 1)[:, None, None].expand(-1, cost.shape[1], 1))[..., 0]
        mean_best = torch.where(views_seeing >= 2, mean_best / best_half[:, None], float("inf"))
        best_cost, best_index = mean_best.min(dim=1)
        rendered_cost = mean_best[:, zero_offset]
        movable = torch.isfinite(best_cost) & (best_cost < (1.0 - min_gain) * rendered_cost)
        shift = torch.where(movable, offsets[best_index], torch.zeros(len(p), dtype=torch.float64))
        direction = rays_cam[:, centre] @ rotation.T
        direction = direction / direction.norm(dim=-1, keepdim=True)
        refined.append((p + direction * shift[:, None]).numpy())
    return np.concatenate(refined)


def refine_frames(
    points_per_frame: Sequence[np.ndarray],
    c2w: np.ndarray,
    intrinsics: np.ndarray,
    images: Callable[[int], np.ndarray],
    z_depth_maps: Sequence[np.ndarray],
    depth_map_stride: int,
    refinement: DepthRefinement,
) -> List[np.ndarray]:
    """`refine_points_along_rays` for the surface points of every frame (index = frame), each against its
    `refinement.neighbour_count` neighbours, with `refinement`'s search settings."""
    refined = []
    for frame in tqdm(range(len(points_per_frame)), desc="refining depths"):
        neighbours = neighbour_frames(c2w, frame, refinement.neighbour_count, refinement.max_angle_deg)
        refined.append(
            refine_points_along_rays(
                points_per_frame[frame], frame, c2w, intrinsics, images, z_depth_maps, depth_map_stride,
                neighbours, refinement.search, refinement.step, min_gain=refinement.min_gain,
            )
        )
    return refined
