"""IPENSPipeline: train the field, segment the frames from the prompts, lift the masks into the grid.

Prompts are validated in the constructor, before nerfstudio loads a single image, so a
bad click fails in a second. `segment_and_lift` is the paper's IPENS model stage; the
trainer calls it once the radiance field is trained (or at once for a loaded one), and
the viewer calls it again after new clicks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Tuple, Type

import numpy as np
import torch
import tyro
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.math import intersect_aabb
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor
from torch.cuda.amp.grad_scaler import GradScaler
from tqdm import tqdm

from ipens_plugin.datamanager import IPENSDataManagerConfig, channel_map, pinhole_intrinsics
from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.formats.prompts import PromptSet, load_prompts
from ipens_plugin.geometry.boxes import box_holding_targets
from ipens_plugin.geometry.frames import dataset_to_training_points
from ipens_plugin.legacy_config import upgrade_pipeline_state
from ipens_plugin.lifting.lift import LiftingConfig, RayChunk, VoteAccumulator, lift_sgd
from ipens_plugin.lifting.ray_selection import lifting_ray_weights
from ipens_plugin.model import IPENSModelConfig
from ipens_plugin.segmenters.base import FrameLabels, Segmenter
from ipens_plugin.segmenters.choose import SegmenterName, check_segmenter_inputs, make_segmenter, segmenter_class
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.mask_cache import MaskCache, mask_cache_key_parts
from ipens_plugin.segmenters.residual import ResidualConfig
from ipens_plugin.segmenters.sam2 import SAM2Options
from ipens_plugin.segmenters.weightfree.growth import WeightFreeConfig
from ipens_plugin.surface.box_depth import in_box_median_points
from ipens_plugin.surface.render_cache import RenderCache
from ipens_plugin.surface.view_votes import ViewMasks
from ipens_plugin.surface.views import FieldViews

ProgressFn = Callable[[str, float], None]
"""Called with a step name and a fraction in [0, 1] during long work (console, viewer panel)."""


@dataclass
class IPENSPipelineConfig(VanillaPipelineConfig):
    """The IPENS stages on top of nerfstudio's pipeline."""

    _target: Type = field(default_factory=lambda: IPENSPipeline)
    datamanager: IPENSDataManagerConfig = field(default_factory=IPENSDataManagerConfig)
    model: IPENSModelConfig = field(default_factory=IPENSModelConfig)
    prompts: Optional[Path] = None
    """Prompts file (docs/formats.md §2), read when training. Without it only the radiance field is trained."""
    segmenter: SegmenterName = "weightfree"
    """2D segmenter: weight-free (no checkpoint needed), SAM2 (needs a checkpoint), or precomputed masks."""
    masks_dir: Optional[Path] = None
    """Folder of label PNGs for `--pipeline.segmenter masks` (docs/formats.md §3)."""
    sam2: SAM2Options = field(default_factory=SAM2Options)
    weightfree: WeightFreeConfig = field(default_factory=WeightFreeConfig)
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    lifting: LiftingConfig = field(default_factory=LiftingConfig)
    mask_cache_dir: Optional[Path] = None
    """Where per-frame masks are cached; default DATA/.ipens_cache/masks."""
    render_cache_dir: Optional[Path] = None
    """Where the trained field's frame renders are cached for segmentation and export (surface/render_cache.py);
    default DATA/.ipens_cache/renders."""
    rear_frame_check: bool = True
    """Before training (with the other input checks, docs/checks.md), find the rear frames (SSIM, paper
    Algorithm 2) and say which lack prompts."""
    viewer_panel: tyro.conf.Suppress[Optional[Callable[["IPENSPipeline"], Any]]] = None
    """Builds the viewer's IPENS panel for this pipeline (set by the method presets; the pipeline never
    imports the viewer). nerfstudio's viewer finds the panel as the pipeline's `viewer_panel` attribute."""

    def __setstate__(self, state: Dict[str, Any]) -> None:
        """Load a config.yml of an earlier release: its flat settings move into today's nested ones."""
        self.__dict__.update(upgrade_pipeline_state(state, type(self)))


def rays_through_box(origins: Tensor, directions: Tensor, aabb: Tensor) -> Tensor:
    """[R] bool: whether each ray (origin [R, 3], direction [R, 3], t >= 0) passes through box `aabb` [2, 3].

    A ray that misses the grid's box adds nothing to any voxel, so lifting skips its density pass.
    """
    t_min, _ = intersect_aabb(origins, directions, aabb.reshape(-1), invalid_value=float("inf"))
    return torch.isfinite(t_min)


def prompts_file(path: Path, data_dir: Path) -> PromptSet:
    """The prompts file `path` read against the dataset's frames."""
    frames = load_dataset_frames(data_dir)
    return load_prompts(path, frames.file_paths, frames.sizes_wh)


class IPENSPipeline(VanillaPipeline):
    """nerfstudio's VanillaPipeline plus segmentation and lifting."""

    config: IPENSPipelineConfig

    def __init__(
        self,
        config: IPENSPipelineConfig,
        device: str,
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        grad_scaler: Optional[GradScaler] = None,
    ) -> None:
        self.prompts: Optional[PromptSet] = None
        data_dir = Path(config.datamanager.data or config.datamanager.dataparser.data)
        if config.prompts is not None and test_mode == "val":
            self.prompts = prompts_file(config.prompts, data_dir)
            CONSOLE.print(
                f"[bold]IPENS[/bold]: {len(self.prompts.targets)} targets prompted on frames {self.prompts.key_frames()}"
            )
        if self.prompts is not None or config.segmenter == "masks":
            check_segmenter_inputs(config.segmenter, config.masks_dir, config.sam2)
        super().__init__(config, device, test_mode, world_size, local_rank, grad_scaler)
        self.data_dir = data_dir
        self._views: Optional[FieldViews] = None
        self.viewer_panel = config.viewer_panel(self) if config.viewer_panel is not None else None
        """nerfstudio's viewer installs this ViewerElement (and ViewerControl) it finds on the pipeline."""

    @property
    def views(self) -> FieldViews:
        """Renderer of dataset frames through this pipeline's model."""
        if self._views is None:
            outputs = self.datamanager.train_dataparser_outputs
            cache = RenderCache(self.config.render_cache_dir or self.data_dir / ".ipens_cache" / "renders")
            self._views = FieldViews(self.model, self.data_dir, outputs.dataparser_transform, outputs.dataparser_scale,
                                     cache, self.field_fingerprint)
        return self._views

    def get_train_loss_dict(self, step: int):
        outputs, losses, metrics = super().get_train_loss_dict(step)
        self.datamanager.record_train_errors(outputs["rgb"])
        return outputs, losses, metrics

    def start_field_from_photos(self) -> None:
        """Before training a fresh field: its box's density starts where the training views agree on a colour
        (`--pipeline.model.photo-prior-log-density`, fields/photo_prior.py)."""
        if self.model.config.photo_prior_log_density <= 0:
            return
        dataset = self.datamanager.train_dataset
        cameras = dataset.cameras
        images = [dataset[i]["image"][..., :3] for i in range(len(dataset))]
        if len({tuple(image.shape) for image in images}) > 1:
            raise ValueError("--pipeline.model.photo-prior-log-density needs training images of one size")
        images = torch.stack(images)
        CONSOLE.print("[bold]IPENS[/bold]: starting the field's density where the views agree on a colour")
        self.model.start_density_from_photos(
            cameras.camera_to_worlds, pinhole_intrinsics(cameras), images
        )

    def make_segmenter(self) -> Segmenter:
        """The segmenter chosen by `--pipeline.segmenter`."""
        cfg = self.config
        return make_segmenter(cfg.segmenter, cfg.masks_dir, cfg.sam2, cfg.weightfree, lambda: self.views, str(self.device))

    def segment(self, prompts: PromptSet, progress: Optional[ProgressFn] = None) -> FrameLabels:
        """Per-frame label images of every target, from the mask cache when the inputs are unchanged."""
        frames = load_dataset_frames(self.data_dir)
        segmenter = self.make_segmenter()
        residual = self.config.residual.for_height(min(h for _, h in frames.sizes_wh))
        cache = MaskCache(self.config.mask_cache_dir or self.data_dir / ".ipens_cache" / "masks")
        key_parts = mask_cache_key_parts(frames, prompts, segmenter, residual)
        if segmenter.depends_on_field:
            key_parts["field"] = self.field_fingerprint()

        def compute() -> FrameLabels:
            if progress:
                progress("segmenting", 0.0)
            return residual.apply_all(segmenter.segment(DatasetFrameSource(frames), prompts))

        start = time.perf_counter()
        labels = cache.get_or_compute(key_parts, compute, frames.file_paths)
        source = "cache" if cache.last_hit else f"{segmenter.name} in {time.perf_counter() - start:.1f} s"
        CONSOLE.print(f"[bold]IPENS[/bold]: masks of {len(labels)} frames from {source}")
        return labels

    def field_fingerprint(self) -> str:
        """A short digest of the radiance field's and proposal networks' weights: renders, and masks carried by
        the field, depend on them."""
        import hashlib

        digest = hashlib.sha256()
        weights = {**self.model.field.state_dict(prefix="field."),
                   **self.model.proposal_networks.state_dict(prefix="proposal_networks.")}
        for name, tensor in sorted(weights.items()):
            digest.update(name.encode())
            digest.update(tensor.detach().reshape(-1)[:1024].cpu().float().numpy().tobytes())
            digest.update(str(float(tensor.detach().float().sum())).encode())
        return digest.hexdigest()[:16]

    def grid_aabb(self) -> torch.Tensor:
        """[2, 3] training-frame box of the mask grid: the object box, or `grid_bounds` moved there."""
        if self.config.lifting.grid_bounds is None:
            return self.model.object_aabb.detach().clone().float()
        x0, y0, z0, x1, y1, z1 = self.config.lifting.grid_bounds
        corners = torch.tensor(
            [[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=torch.float64
        )
        outputs = self.datamanager.train_dataparser_outputs
        moved = dataset_to_training_points(
            corners, outputs.dataparser_transform.double(), float(outputs.dataparser_scale)
        )
        return torch.stack([moved.min(dim=0).values, moved.max(dim=0).values]).float()

    def target_surfaces(self, prompts: PromptSet, limit: Tensor, stride: int = 2,
                        progress: Optional[ProgressFn] = None) -> List[np.ndarray]:
        """Per target, training-frame surface points [P, 3] of its masked pixels (every `stride`-th pixel of
        each training image) and of its positive clicks.

        A pixel's surface point is its ray's median sample inside `limit` (the scene box, so the booth's
        walls beyond the cameras stay out), where the field makes the ray at least half opaque there.
        """
        cameras = self.datamanager.train_dataset.cameras.to(self.device)
        frames = load_dataset_frames(self.data_dir)
        clicks: Dict[int, List[Tuple[int, float, float]]] = {}
        for channel, target in enumerate(prompts.targets, start=1):
            for prompt in target.prompts:
                for (x_px, y_px), label in zip(prompt.points_px, prompt.point_labels):
                    if label == 1:
                        clicks.setdefault(prompt.frame_index, []).append((channel, float(x_px), float(y_px)))
        found: List[List[Tensor]] = [[] for _ in prompts.targets]
        chunk = self.config.lifting.chunk_rays
        self.model.eval()
        frame_of_image = self.datamanager.train_frame_indices()
        for image_index, frame_index in enumerate(tqdm(frame_of_image, desc="lifting: the targets' surfaces")):
            labels = self.datamanager.camera_labels(image_index).long()
            height, width = labels.shape
            sampled = torch.zeros_like(labels, dtype=torch.bool)
            sampled[::stride, ::stride] = True
            pixels = torch.nonzero((labels > 0) & sampled)
            channels = labels[pixels[:, 0], pixels[:, 1]]
            frame_width, frame_height = frames.sizes_wh[frame_index]
            for channel, x_px, y_px in clicks.get(frame_index, []):
                y = min(int(y_px * height / frame_height), height - 1)
                x = min(int(x_px * width / frame_width), width - 1)
                pixels = torch.cat([pixels, torch.tensor([[y, x]], device=pixels.device)])
                channels = torch.cat([channels, torch.tensor([channel], device=channels.device)])
            if not len(pixels):
                continue
            bundle = cameras.generate_rays(camera_indices=image_index, keep_shape=False)
            flat = pixels[:, 0] * width + pixels[:, 1]
            for start in range(0, len(flat), chunk):
                rays = flat[start : start + chunk]
                positions, weights = self.model.sample_weights(bundle[rays])
                points, opacity = in_box_median_points(weights, positions, limit)
                opaque = opacity >= 0.5
                for channel in torch.unique(channels[start : start + chunk][opaque]).tolist():
                    found[channel - 1].append(points[opaque][channels[start : start + chunk][opaque] == channel])
            if progress:
                progress("finding the targets' surfaces", (image_index + 1) / len(frame_of_image))
        return [torch.cat(parts).cpu().numpy() if parts else np.zeros((0, 3)) for parts in found]

    def lifting_box(self, prompts: PromptSet, progress: Optional[ProgressFn] = None) -> Tuple[Tensor, List[int]]:
        """The mask grid's box for lifting `prompts`, and how many surface points each target's masks showed.

        The box is `grid_aabb`, grown to hold the surfaces the targets' masks mark (geometry/boxes.py). With
        `--pipeline.lifting.grid-bounds` the box is the user's: it only says which targets reach outside it."""
        aabb = self.grid_aabb().to(self.device)
        limit = self.datamanager.train_dataset.scene_box.aabb.to(self.device).float()
        surfaces = self.target_surfaces(prompts, limit, progress=progress)
        fixed = self.config.lifting.grid_bounds is not None
        cell = ((aabb[1] - aabb[0]) / (self.config.model.mask_grid_resolution - 1)).max().item()
        grown, outside = box_holding_targets(
            aabb.cpu().numpy(), surfaces, aabb.cpu().numpy() if fixed else limit.cpu().numpy(), margin=2 * cell
        )
        reaching = [
            f"{target.id} ({target.label}, {100 * fraction:.0f} %)"
            for target, fraction in zip(prompts.targets, outside)
            if fraction >= 0.1
        ]
        if reaching:
            action = (
                "they lose what lies outside --pipeline.lifting.grid-bounds" if fixed
                else "the mask grid's box grows to hold them"
            )
            CONSOLE.print(
                f"[bold yellow]IPENS[/bold yellow]: the masked surfaces of targets {', '.join(reaching)} lie outside "
                f"the plant's box; {action}"
            )
        return torch.from_numpy(grown).float().to(self.device), [len(points) for points in surfaces]

    def ray_chunks(self, aabb: torch.Tensor, progress: Optional[ProgressFn] = None):
        """RayChunks of the training images' rays through the grid's box `aabb`: the field's samples and
        weights (times the ray's vote weight, lifting/ray_selection.py) with each ray's 2D label (rays that
        miss the box cannot vote)."""
        cameras = self.datamanager.train_dataset.cameras.to(self.device)
        lifting = self.config.lifting
        chunk = lifting.chunk_rays
        n_images = len(cameras)
        self.model.eval()
        for image_index in tqdm(range(n_images), desc="lifting: votes of every image's rays"):
            labels = self.datamanager.camera_labels(image_index).long()
            if (labels < 0).all():
                continue
            vote_weight = lifting_ray_weights(labels, image_index, lifting.near_target_px, lifting.far_ray_stride)
            vote_weight, labels = vote_weight.reshape(-1), labels.reshape(-1)
            bundle = cameras.generate_rays(camera_indices=image_index, keep_shape=False)
            through = torch.nonzero(rays_through_box(bundle.origins, bundle.directions, aabb) & (vote_weight > 0))[:, 0]
            for start in range(0, len(through), chunk):
                rays = through[start : start + chunk]
                positions, weights = self.model.sample_weights(bundle[rays])
                yield RayChunk(positions=positions, weights=weights * vote_weight[rays, None], labels=labels[rays])
            if progress:
                progress("lifting", (image_index + 1) / n_images)

    def lift(self, prompts: PromptSet, progress: Optional[ProgressFn] = None) -> None:
        """Lift the attached masks of every target into the model's N-channel grid."""
        if self.datamanager.mask_target_ids != list(prompts.ids):
            raise ValueError(
                f"IPENS: the attached masks are of targets {self.datamanager.mask_target_ids}, not of the prompts' "
                f"{list(prompts.ids)}; segment_and_lift attaches the right ones"
            )
        aabb, surface_pixels = self.lifting_box(prompts, progress)
        resolution = self.config.model.mask_grid_resolution
        n_targets = len(prompts.targets)
        lifting = self.config.lifting
        lam = lifting.lambdas([t.label for t in prompts.targets]).to(self.device)
        start = time.perf_counter()
        if lifting.method == "sgd":
            scores = lift_sgd(self.ray_chunks(aabb, progress), n_targets, resolution, aabb, lam, lifting.sgd_lr)
        else:
            accumulator = VoteAccumulator(n_targets, resolution, aabb)
            for chunk in self.ray_chunks(aabb, progress):
                accumulator.add(chunk)
            scores = accumulator.scores(lam)
        self.model.mask_grid.set_scores(scores, aabb, prompts.ids, [t.label for t in prompts.targets], surface_pixels)
        CONSOLE.print(
            f"[bold]IPENS[/bold]: lifted {n_targets} targets into a {resolution}^3 grid "
            f"({lifting.method}) in {time.perf_counter() - start:.1f} s"
        )

    def view_masks(self) -> Optional[ViewMasks]:
        """The masks the grid was lifted from, for the export's vote at each point (surface/view_votes.py): those
        of the lifted prompts (the prompts file when none were given in this process), from the mask cache or
        segmented again; None without prompts, or when the grid holds other targets than the prompts."""
        grid = self.model.mask_grid
        prompts = self.prompts
        if prompts is None and self.config.prompts is not None:
            prompts = prompts_file(self.config.prompts, self.data_dir)
        if prompts is None or grid.is_empty or list(prompts.ids) != list(grid.target_ids):
            return None
        channels = {index: channel_map(labels, grid.target_ids, labels.shape)
                    for index, labels in self.segment(prompts).items()}
        return ViewMasks(frame_channels=channels, lambdas=self.config.lifting.lambdas(grid.labels).numpy())

    def segment_before_training(self) -> bool:
        """Segment the prompts now and attach the masks when the segmenter needs no field (`masks`, `sam2`), so
        that training draws part of its rays on the targets (target_sampling.py); False when it cannot."""
        if self.prompts is None or segmenter_class(self.config.segmenter).depends_on_field:
            return False
        self.datamanager.attach_masks(self.segment(self.prompts), self.prompts.ids)
        return True

    def segment_and_lift(self, prompts: Optional[PromptSet] = None, progress: Optional[ProgressFn] = None) -> None:
        """Segment every frame from `prompts` (default: the prompts file), attach the masks, lift them."""
        prompts = prompts or self.prompts
        if prompts is None:
            raise ValueError("IPENS: no prompts given (--pipeline.prompts PATH or clicks in the viewer)")
        labels = self.segment(prompts, progress)
        self.datamanager.attach_masks(labels, prompts.ids)
        self.lift(prompts, progress)
        self.prompts = prompts
