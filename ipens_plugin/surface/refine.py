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
point moves to the cheapest candidate, found coarse to fine (`COARSE_FACTOR`).

Every candidate of every patch pixel projects into a neighbour by float32 multiply-adds (`_NeighbourView`): with
the coarse-to-fine search, a frame of 9 000 points takes 0.5 s instead of 2.8 s on 2 cores of
an Intel Xeon.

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
COARSE_FACTOR = 3
"""The search tries every 3rd depth, then the depths within 2 steps of the cheapest of those: 26 instead of
61 candidates at the defaults. On 26 671 points of a 3000-step rice field, 71.82 % against 71.86 % of the
exhaustive search end within 0.5 cm of the true surface (every 5th depth: 71.48 %)."""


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


def _sample_image(image: Tensor, pixels: Tensor) -> Tensor:
    """Bilinear colours [..., 3] of a [3, H, W] float image at pixel positions [..., 2]."""
    height, width = image.shape[1:]
    grid = torch.stack([pixels[..., 0] / width * 2 - 1, pixels[..., 1] / height * 2 - 1], dim=-1)
    sampled = F.grid_sample(image[None], grid.reshape(1, -1, 1, 2).float(), mode="bilinear", align_corners=False)
    return sampled[0, :, :, 0].T.reshape(*pixels.shape[:-1], 3)


def _as_float_image(image: np.ndarray) -> Tensor:
    return torch.from_numpy(np.asarray(image[..., :3], dtype=np.float32) / 255.0).permute(2, 0, 1)


def _mean_of_best(cost: Tensor, best_half: Tensor) -> Tensor:
    """[P, K] mean cost over each point's `best_half` [P] cheapest neighbours of cost [P, K, J] (NaN: unseen);
    inf where fewer than two neighbours see the candidate."""
    views_seeing = (~torch.isnan(cost)).sum(-1)
    ranked = torch.sort(torch.nan_to_num(cost, nan=float("inf")), dim=-1).values
    total = ranked.cumsum(-1).gather(-1, (best_half - 1)[:, None, None].expand(-1, cost.shape[1], 1))[..., 0]
    return torch.where(views_seeing >= 2, total / best_half[:, None], float("inf"))


@dataclass(frozen=True)
class _NeighbourView:
    """A neighbour frame as the plane sweep needs it: its photo, occluder depths, and frame i's rays in its camera.

    A candidate at z-depth z on a ray d (camera i's coordinates) sits at `offset + (turn @ d) * z` in
    this camera's coordinates, so every candidate of every patch pixel projects with a few
    multiply-adds instead of a full world-to-camera transform (which was half the refinement's time).
    """

    photo: Tensor
    occluder_z_depth: Tensor
    offset: Tensor
    turn: Tensor
    intrinsics: Tuple[float, float, float, float]

    @classmethod
    def of(cls, j: int, c2w: np.ndarray, intrinsics: np.ndarray, rotation_i: np.ndarray, origin_i: np.ndarray,
           images: Callable[[int], np.ndarray], z_depth_maps: Sequence[np.ndarray]) -> "_NeighbourView":
        rotation_j, origin_j = c2w[j, :3, :3], c2w[j, :3, 3]
        return cls(
            photo=_as_float_image(images(j)),
            occluder_z_depth=torch.from_numpy(np.asarray(z_depth_maps[j], dtype=np.float32)),
            offset=torch.from_numpy(rotation_j.T @ (origin_i - origin_j)).float(),
            turn=torch.from_numpy(rotation_j.T @ rotation_i).float(),
            intrinsics=tuple(float(v) for v in intrinsics[j]),
        )

    def patch_cost(self, rays_cam: Tensor, z_candidates: Tensor, ref_colours: Tensor, centre: int,
                   search: float, depth_map_stride: int) -> Tensor:
        """[P, K] mean absolute colour difference of each point's patch (rays [P, Q, 3] in camera i,
        colours [P, Q, 3]) at each candidate z-depth [P, K]; NaN where the patch leaves this photo or the
        candidate lies more than `search` behind this frame's own rendered surface."""
        fx, fy, cx, cy = self.intrinsics
        turned = rays_cam @ self.turn.T  # [P, Q, 3]
        z = z_candidates[:, :, None]  # [P, K, 1]
        local_x = self.offset[0] + turned[:, None, :, 0] * z
        local_y = self.offset[1] + turned[:, None, :, 1] * z
        depth = -(self.offset[2] + turned[:, None, :, 2] * z)  # [P, K, Q]
        x, y = cx + fx * local_x / depth, cy - fy * local_y / depth
        height, width = self.photo.shape[1:]
        inside = ((x >= 0) & (x < width) & (y >= 0) & (y < height)).all(-1)
        depth_map = self.occluder_z_depth
        row = torch.div(y[..., centre], depth_map_stride, rounding_mode="floor").long().clamp(0, depth_map.shape[0] - 1)
        col = torch.div(x[..., centre], depth_map_stride, rounding_mode="floor").long().clamp(0, depth_map.shape[1] - 1)
        hidden = depth[..., centre] > depth_map[row, col] + search
        difference = (_sample_image(self.photo, torch.stack([x, y], dim=-1)) - ref_colours[:, None]).abs().mean(dim=(-1, -2))
        return torch.where(inside & ~hidden, difference, torch.tensor(float("nan")))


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
    factor = COARSE_FACTOR if len(offsets) >= 3 * COARSE_FACTOR else 1
    coarse_indices = torch.arange(zero_offset % factor, len(offsets), factor)
    coarse_zero = int((coarse_indices == zero_offset).nonzero()[0, 0])
    fine_window = torch.arange(-factor + 1, factor)
    side = torch.arange(-patch_radius_px, patch_radius_px + 1, dtype=torch.float32)
    patch = torch.stack(torch.meshgrid(side, side, indexing="xy"), dim=-1).reshape(-1, 2)
    centre = len(patch) // 2
    reference = _as_float_image(images(frame))
    fx, fy, cx, cy = (float(v) for v in intrinsics[frame])
    rotation, origin = c2w[frame, :3, :3], c2w[frame, :3, 3]
    views = [_NeighbourView.of(j, c2w, intrinsics, rotation, origin, images, z_depth_maps) for j in neighbours]
    refined = []
    for start in range(0, len(points), chunk):
        p = np.asarray(points[start : start + chunk], dtype=np.float64)
        pixel, z = project_points(p, c2w[frame], intrinsics[frame])
        patch_pixels = torch.from_numpy(pixel).float()[:, None, :] + patch[None]
        rays_cam = torch.stack(
            [(patch_pixels[..., 0] - cx) / fx, -(patch_pixels[..., 1] - cy) / fy, -torch.ones_like(patch_pixels[..., 0])],
            dim=-1,
        )
        ref_colours = _sample_image(reference, patch_pixels)
        # a metric step t along the centre ray changes its z-depth by t * cos(angle to the axis)
        cos_axis = 1.0 / rays_cam[:, centre].norm(dim=-1)
        z = torch.from_numpy(z).float()

        def costs_at(candidates: Tensor) -> Tensor:
            """[P, K, J] cost of each point at its candidate offsets [P, K] in each neighbour."""
            z_candidates = z[:, None] + candidates.float() * cos_axis[:, None]
            return torch.stack(
                [view.patch_cost(rays_cam, z_candidates, ref_colours, centre, search, depth_map_stride) for view in views],
                dim=-1,
            ).double()

        coarse = offsets[coarse_indices].expand(len(p), -1)
        coarse_cost = costs_at(coarse)
        best_half = ((~torch.isnan(coarse_cost)).sum(-1).median(dim=1).values // 2).clamp(min=1)
        coarse_mean = _mean_of_best(coarse_cost, best_half)
        rendered_cost = coarse_mean[:, coarse_zero]
        around = coarse_indices[coarse_mean.argmin(dim=1)][:, None] + fine_window[None]
        fine = offsets[around.clamp(0, len(offsets) - 1)]
        fine_mean = _mean_of_best(costs_at(fine), best_half)
        best_cost, best_index = fine_mean.min(dim=1)
        movable = torch.isfinite(best_cost) & (best_cost < (1.0 - min_gain) * rendered_cost)
        best_offset = fine.gather(1, best_index[:, None])[:, 0]
        shift = torch.where(movable, best_offset, torch.zeros(len(p), dtype=torch.float64)).numpy()
        direction = rays_cam[:, centre].double().numpy() @ rotation.T
        direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
        refined.append(p + direction * shift[:, None])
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
