"""IPENSModel: nerfacto's radiance field plus the N-channel mask grid.

The radiance field is nerfstudio's nerfacto (the paper's choice); `ipens-lite` configures
it for a CPU, with plane fields built in place of nerfacto's hash-grid field and proposal
networks (`field_backend="planes"`; no hash grid is built, so its settings are unused
there). The model adds:
- `object_aabb`, the plant's box in the training frame (from the datamanager, see
  `geometry/boxes.py`): the mask grid's default region, the plane field's fine region and
  where training adds exploring samples (`fields/box_sampling.py`);
- `mask_grid`, saved in the checkpoint, filled by lifting (see `lifting/lift.py`);
- `sample_weights`, the no-grad density pass lifting and export need (no colour MLP);
- per-ray mask outputs `ipens_masks` [R, N] and `ipens_instances` (an RGB view of the
  instances in their colours) whenever the grid is filled and the model is not training;
- `box_depth` and `box_accumulation` [R, 1], the median depth and opacity of the samples
  inside `surface_box` (see `surface/box_depth.py`), whenever that box is set and not training.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, Literal, Optional, Tuple, Type

import nerfstudio.models.nerfacto as nerfacto_module
import torch
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from torch import Tensor

from ipens_plugin.compat import no_lpips_download
from ipens_plugin.datamanager import OBJECT_AABB_KEY
from ipens_plugin.fields.box_sampling import BoxExploringProposalSampler
from ipens_plugin.fields.distortion_loss import distortion_loss
from ipens_plugin.fields.photo_prior import box_lattice, colour_agreement, prior_log_density
from ipens_plugin.fields.plane_field import PlaneDensityField, PlaneField
from ipens_plugin.formats.palette import instance_colours
from ipens_plugin.lifting.grid import MaskGrid
from ipens_plugin.lifting.lift import assign_instances, render_masks
from ipens_plugin.fields.target_opacity import TARGET_RAYS_KEY, target_opacity_loss
from ipens_plugin.surface.box_depth import in_box_median_depth, in_box_opacity


@dataclass
class IPENSModelConfig(NerfactoModelConfig):
    """nerfacto plus the mask grid."""

    _target: Type = field(default_factory=lambda: IPENSModel)
    field_backend: Literal["nerfacto", "planes"] = "nerfacto"
    """nerfacto: nerfstudio's hash-grid field (the paper's); planes: the CPU-practical plane field."""
    plane_resolutions: Tuple[int, ...] = (64, 128, 256)
    """Feature-plane resolutions of the plane field (only with field_backend=planes)."""
    plane_object_resolutions: Tuple[int, ...] = ()
    """Resolutions of the plane field's fine planes over the object box (none: scene planes only)."""
    plane_density_grid_resolution: int = 0
    """Voxels per side of the plane field's log-density grid over the object box (0: none)."""
    plane_direction_sh_levels: int = 4
    """Spherical-harmonic levels of the view direction in the plane field's colour (1: view-independent)."""
    plane_channels: int = 8
    """Feature channels per plane resolution of the plane field."""
    proposal_plane_resolutions: Tuple[int, ...] = (32, 64)
    """Feature-plane resolutions of each proposal network (only with field_backend=planes)."""
    proposal_plane_object_resolutions: Tuple[int, ...] = ()
    """Resolutions of each proposal network's planes over the object box."""
    proposal_density_grid_resolution: int = 0
    """Voxels per side of each proposal network's log-density grid over the object box (0: none)."""
    num_box_samples_per_ray: int = 0
    """Stratified samples added, while training, where each ray crosses the plant's box, so the field finds
    organs its proposal network has not learned yet (fields/box_sampling.py; 0: nerfacto's sampling)."""
    target_opacity_loss_mult: float = 0.0
    """Weight of the loss that makes rays on the targets' masks opaque inside the plant's box, when the masks
    exist before training (fields/target_opacity.py; 0: none)."""
    photo_prior_log_density: float = 0.0
    """Log-density the box's grids start with where most views agree on a point's colour, before training
    (fields/photo_prior.py; 0: they start at 0; 6 found wheat spikes the field had painted onto the wall, and
    left rice worse). Needs the plane field's log-density grids."""
    mask_grid_resolution: int = 128
    """Voxels per side of the N-channel mask grid."""
    mask_score_threshold: float = 0.0
    """A point or ray belongs to the best-scoring target only if that score exceeds this."""


class IPENSModel(NerfactoModel):
    """nerfacto with an N-channel mask grid."""

    config: IPENSModelConfig

    def populate_modules(self) -> None:
        object_aabb = self.kwargs["metadata"].get(OBJECT_AABB_KEY, self.scene_box.aabb)
        self.register_buffer("object_aabb", torch.as_tensor(object_aabb).detach().clone().float())
        fields = self._plane_fields() if self.config.field_backend == "planes" else contextlib.nullcontext()
        with no_lpips_download(), fields, self._box_exploring_sampler():
            super().populate_modules()
        self.mask_grid = MaskGrid(self.config.mask_grid_resolution, self.object_aabb)
        self._captured: Optional[Tuple[Tensor, RaySamples]] = None
        self.mask_outputs = True
        """Whether eval renders include the masks; surface renders (export, segmenters) switch it off."""
        self.surface_box: Optional[Tensor] = None
        """[2, 3] training-frame box whose in-box depth and opacity eval renders add (None: not rendered)."""
        self.renderer_expected_depth.register_forward_hook(self._capture_final_samples, with_kwargs=True)

    @contextlib.contextmanager
    def _plane_fields(self) -> Iterator[None]:
        """While nerfacto builds its modules, its field and proposal networks are plane fields.

        nerfacto's `populate_modules` names `NerfactoField` and `HashMLPDensityField` from its
        module; standing in for them there means no hash grid is built only to be thrown away,
        and the rest (samplers, renderers, losses, `density_fns`) is nerfacto's own.
        """
        cfg = self.config

        def plane_field(*_: Any, **__: Any) -> PlaneField:
            return PlaneField(
                self.object_aabb,
                resolutions=cfg.plane_resolutions,
                object_resolutions=cfg.plane_object_resolutions,
                density_grid_resolution=cfg.plane_density_grid_resolution,
                direction_sh_levels=cfg.plane_direction_sh_levels,
                channels=cfg.plane_channels,
                hidden_dim=cfg.hidden_dim,
                hidden_dim_color=cfg.hidden_dim_color,
                average_init_density=cfg.average_init_density,
            )

        def plane_proposal(*_: Any, **__: Any) -> PlaneDensityField:
            return PlaneDensityField(
                self.object_aabb,
                resolutions=cfg.proposal_plane_resolutions,
                object_resolutions=cfg.proposal_plane_object_resolutions,
                density_grid_resolution=cfg.proposal_density_grid_resolution,
                average_init_density=cfg.average_init_density,
            )

        original = nerfacto_module.NerfactoField, nerfacto_module.HashMLPDensityField
        nerfacto_module.NerfactoField, nerfacto_module.HashMLPDensityField = plane_field, plane_proposal
        try:
            yield
        finally:
            nerfacto_module.NerfactoField, nerfacto_module.HashMLPDensityField = original

    @contextlib.contextmanager
    def _box_exploring_sampler(self) -> Iterator[None]:
        """While nerfacto builds its modules, its proposal sampler is one that also samples the plant's box
        when training (`num_box_samples_per_ray`); the same stand-in as `_plane_fields`."""
        original = nerfacto_module.ProposalNetworkSampler
        nerfacto_module.ProposalNetworkSampler = functools.partial(
            BoxExploringProposalSampler, box_aabb=self.object_aabb, num_box_samples=self.config.num_box_samples_per_ray
        )
        try:
            yield
        finally:
            nerfacto_module.ProposalNetworkSampler = original

    def _capture_final_samples(self, _module: torch.nn.Module, _args: tuple, kwargs: dict, _output: Tensor) -> None:
        """Keep the weights nerfacto renders with, so masks and box depths reuse them instead of a second pass."""
        if not self.training and (self._renders_masks or self.surface_box is not None):
            self._captured = (kwargs["weights"], kwargs["ray_samples"])

    @property
    def _renders_masks(self) -> bool:
        """Whether eval renders add the per-target masks: the grid is filled and mask outputs are on."""
        return self.mask_outputs and not self.mask_grid.is_empty

    @torch.no_grad()
    def start_density_from_photos(self, c2w_opengl: Tensor, intrinsics_fxfycxcy: Tensor, images: Tensor) -> None:
        """Offset the log-density grids over the box where the training views agree on a colour
        (`photo_prior_log_density`); the share is read on the proposal grid's lattice and interpolated
        to the field's."""
        grids = [module.encoding.density_grid for module in (*self.proposal_networks, self.field)
                 if getattr(getattr(module, "encoding", None), "density_grid", None) is not None]
        if not grids:
            raise ValueError("--pipeline.model.photo-prior-log-density needs the plane field's log-density grids "
                             "(ipens-lite, or --pipeline.model.field-backend planes with "
                             "--pipeline.model.plane-density-grid-resolution above 0)")
        resolution = min(grid.shape[-1] for grid in grids)
        lattice = box_lattice(self.object_aabb.cpu(), resolution)
        share = colour_agreement(lattice.reshape(-1, 3), c2w_opengl.cpu(), intrinsics_fxfycxcy.cpu(), images.cpu())
        offset = prior_log_density(share, self.config.photo_prior_log_density).view(1, 1, *lattice.shape[:3])
        for grid in grids:
            size = grid.shape[-3:]
            scaled = offset if tuple(size) == tuple(offset.shape[-3:]) else torch.nn.functional.interpolate(
                offset, size=size, mode="trilinear", align_corners=True)
            grid.add_(scaled.to(grid.device))

    @torch.no_grad()
    def sample_weights(self, ray_bundle: RayBundle) -> Tuple[Tensor, Tensor]:
        """Sample positions [R, S, 3] (training frame) and their rendering weights [R, S]; density only."""
        if self.collider is not None:  # near/far as in Model.forward; camera rays come without them
            ray_bundle = self.collider(ray_bundle)
        ray_samples, _, _ = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        density, _ = self.field.get_density(ray_samples)
        weights = ray_samples.get_weights(density)
        return ray_samples.frustums.get_positions(), weights[..., 0]

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor]:
        outputs = super().get_outputs(ray_bundle)
        if self._captured is None:
            return outputs
        weights, ray_samples = self._captured
        self._captured = None
        positions = ray_samples.frustums.get_positions()
        if self._renders_masks:
            masks = render_masks(self.mask_grid.scores, self.mask_grid.aabb, positions, weights[..., 0])
            outputs["ipens_masks"] = masks
            outputs["ipens_instances"] = self.instance_rgb(outputs["rgb"], masks)
        if self.surface_box is not None:
            t_mid = ((ray_samples.frustums.starts + ray_samples.frustums.ends) / 2)[..., 0]
            depth, opacity = in_box_median_depth(weights[..., 0], positions, t_mid, self.surface_box.to(positions.device))
            outputs["box_depth"] = depth[:, None]
            outputs["box_accumulation"] = opacity[:, None]
        return outputs

    def get_metrics_dict(self, outputs: Dict[str, Any], batch: Dict[str, Any]) -> Dict[str, Any]:
        """nerfacto's metrics, its distortion loss computed with prefix sums (same value, `distortion_loss.py`)."""
        original = nerfacto_module.distortion_loss
        nerfacto_module.distortion_loss = distortion_loss
        try:
            return super().get_metrics_dict(outputs, batch)
        finally:
            nerfacto_module.distortion_loss = original

    def get_loss_dict(self, outputs: Dict[str, Any], batch: Dict[str, Any], metrics_dict: Optional[Dict] = None):
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and self.config.target_opacity_loss_mult > 0 and TARGET_RAYS_KEY in batch:
            ray_samples = outputs["ray_samples_list"][-1]
            opacity = in_box_opacity(outputs["weights_list"][-1][..., 0], ray_samples.frustums.get_positions(),
                                     self.object_aabb)
            loss_dict["target_opacity_loss"] = self.config.target_opacity_loss_mult * target_opacity_loss(
                opacity, batch[TARGET_RAYS_KEY].to(opacity.device))
        return loss_dict

    def instance_rgb(self, rgb: Tensor, masks: Tensor) -> Tensor:
        """Each ray in its instance's colour over a dimmed render; rays of no target stay dimmed."""
        instance, _ = assign_instances(masks, self.config.mask_score_threshold)
        palette = torch.as_tensor(
            instance_colours([0] + self.mask_grid.target_ids), dtype=rgb.dtype, device=rgb.device
        ) / 255.0
        coloured = palette[instance]
        assigned = (instance > 0)[:, None].to(rgb.dtype)
        return assigned * (0.75 * coloured + 0.25 * rgb) + (1 - assigned) * 0.35 * rgb

    def get_image_metrics_and_images(self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]):
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if "lpips" in metrics and metrics["lpips"] != metrics["lpips"]:
            del metrics["lpips"]
        return metrics, images
