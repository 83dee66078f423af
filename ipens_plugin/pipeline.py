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
from typing import Callable, List, Literal, Optional, Tuple, Type

import torch
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.rich_utils import CONSOLE
from torch.cuda.amp.grad_scaler import GradScaler

from ipens_plugin.geometry.frames import dataset_to_training_points
from ipens_plugin.datamanager import IPENSDataManagerConfig
from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.surface.views import FieldViews
from ipens_plugin.lifting.lift import RayChunk, VoteAccumulator, lift_sgd, rays_through_box
from ipens_plugin.segmenters.mask_cache import MaskCache, mask_cache_key_parts
from ipens_plugin.model import IPENSModelConfig
from ipens_plugin.formats.prompts import PromptSet, load_prompts
from ipens_plugin.segmenters.residual import ResidualConfig, kernel_for_height
from ipens_plugin.segmenters.base import FrameLabels, Segmenter
from ipens_plugin.segmenters.frames import DatasetFrameSource

ProgressFn = Callable[[str, float], None]
"""Called with a step name and a fraction in [0, 1] during long work (console, viewer panel)."""


@dataclass
class SAM2Options:
    """SAM2 video predictor settings (see docs/segmenters.md for where the checkpoint goes)."""

    config: str = "configs/sam2.1/sam2.1_hiera_l.yaml"
    """Packaged SAM2 config; the paper used sam2.1_hiera_large."""
    checkpoint: Optional[Path] = None
    """Checkpoint file; None looks in $IPENS_SAM2_CHECKPOINT, then ~/.cache/ipens/sam2/."""
    working_resolution: Optional[int] = None
    """Square input size SAM2 runs at (its default is 1024); masks still come back in original pixels."""


@dataclass
class IPENSPipelineConfig(VanillaPipelineConfig):
    """The IPENS stages on top of nerfstudio's pipeline."""

    _target: Type = field(default_factory=lambda: IPENSPipeline)
    datamanager: IPENSDataManagerConfig = field(default_factory=IPENSDataManagerConfig)
    model: IPENSModelConfig = field(default_factory=IPENSModelConfig)
    prompts: Optional[Path] = None
    """Prompts file (CONTRACTS §2), read when training. Without it only the radiance field is trained."""
    segmenter: Literal["weightfree", "sam2", "masks"] = "weightfree"
    """2D segmenter: weight-free (no checkpoint needed), SAM2 (needs a checkpoint), or precomputed masks."""
    masks_dir: Optional[Path] = None
    """Folder of label PNGs for `--pipeline.segmenter masks` (CONTRACTS §3)."""
    sam2: SAM2Options = field(default_factory=SAM2Options)
    residual: bool = True
    """Residual handling (close then open) on every mask, as in the paper."""
    residual_kernel: Optional[int] = None
    """Side in pixels of residual handling's square kernel; default the paper's 5 px per 720 px of image height."""
    lifting: Literal["linear", "sgd"] = "linear"
    """linear: one pass of votes (fast, default); sgd: the paper's SGD on L_proj."""
    lifting_lambda: float = 0.3
    """lambda of L_proj: weight of the penalty for mask outside the 2D mask. A voxel joins target i when more
    than lambda / (1 + lambda) of its weighted views say i: 0.3 (23 %) keeps thin organs that a
    partly transparent field also shows in views of what lies behind them (docs/how-it-works.md)."""
    lifting_class_lambda: Tuple[Tuple[str, float], ...] = (("grain", 0.05),)
    """Per-class lambdas that replace `lifting_lambda` for targets of that label: a grain is 1-2 px in
    most views, so few of the views through its voxels hit it."""
    lifting_lr: float = 0.1
    """SGD learning rate (only for `--pipeline.lifting sgd`)."""
    lifting_chunk_rays: int = 1 << 14
    """Rays rendered at once while lifting (the paper's 2^14)."""
    grid_bounds: Optional[Tuple[float, float, float, float, float, float]] = None
    """Crop of the mask grid: x0 y0 z0 x1 y1 z1 in the dataset frame and units; default the plant's box
    (the volume nearly every camera sees, object_box.py)."""
    mask_cache_dir: Optional[Path] = None
    """Where per-frame masks are cached; default DATA/.ipens_cache/masks."""
    rear_frame_check: bool = True
    """At the start of training, find the rear frames (SSIM, paper Algorithm 2) and say which lack prompts."""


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
            frames = load_dataset_frames(data_dir)
            self.prompts = load_prompts(config.prompts, frames.file_paths, frames.sizes_wh)
            CONSOLE.print(
                f"[bold]IPENS[/bold]: {len(self.prompts.targets)} targets prompted on frames {self.prompts.key_frames()}"
            )
        if config.segmenter == "masks" and config.masks_dir is None:
            raise ValueError("--pipeline.segmenter masks needs --pipeline.masks-dir DIR (CONTRACTS §3)")
        if config.segmenter == "sam2" and self.prompts is not None:
            from ipens_plugin.segmenters.sam2 import find_checkpoint

            find_checkpoint(config.sam2.config, config.sam2.checkpoint)
        if config.residual_kernel is not None:
            ResidualConfig(enabled=config.residual, kernel_size=config.residual_kernel)
        super().__init__(config, device, test_mode, world_size, local_rank, grad_scaler)
        self.data_dir = data_dir
        self._views: Optional[FieldViews] = None
        from ipens_plugin.viewer.panel import IPENSViewerPanel

        self.viewer_panel = IPENSViewerPanel(self)  # nerfstudio's viewer finds it here (viewer_panel.py)

    @property
    def views(self) -> FieldViews:
        """Renderer of dataset frames through this pipeline's model."""
        if self._views is None:
            outputs = self.datamanager.train_dataparser_outputs
            self._views = FieldViews(self.model, self.data_dir, outputs.dataparser_transform, outputs.dataparser_scale)
        return self._views

    def get_train_loss_dict(self, step: int):
        outputs, losses, metrics = super().get_train_loss_dict(step)
        self.datamanager.record_train_errors(outputs["rgb"])
        return outputs, losses, metrics

    def get_training_callbacks(self, attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(attributes)
        if self.config.rear_frame_check and self.prompts is not None:
            callbacks.append(
                TrainingCallback(
                    where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                    func=self._report_rear_frames,
                    iters=(0,),
                )
            )
        return callbacks

    def _report_rear_frames(self, step: int) -> None:
        """Tell the user where occluded targets reappear (rear frames) and which of those lack prompts."""
        from ipens_plugin.prompting.rear_frames import find_rear_frames, rear_frames_without_prompts

        frames = load_dataset_frames(self.data_dir)
        paths = [frames.image_path(i) for i in range(len(frames))]
        rear = find_rear_frames(paths, reference=0, sizes_wh=frames.sizes_wh)
        assert self.prompts is not None
        CONSOLE.print(f"[bold]IPENS[/bold]: {rear_frames_without_prompts(rear, self.prompts).message(frames.file_paths)}")

    def make_segmenter(self) -> Segmenter:
        """The segmenter chosen by `--pipeline.segmenter`."""
        if self.config.segmenter == "masks":
            from ipens_plugin.segmenters.masks import PrecomputedMasksSegmenter

            return PrecomputedMasksSegmenter(self.config.masks_dir, unknown_ids="drop")
        if self.config.segmenter == "sam2":
            from ipens_plugin.segmenters.sam2 import SAM2Segmenter

            options = self.config.sam2
            return SAM2Segmenter(
                config=options.config,
                checkpoint=options.checkpoint,
                working_resolution=options.working_resolution,
                device=str(self.device),
            )
        from ipens_plugin.segmenters.weightfree.segmenter import WeightFreeSegmenter

        return WeightFreeSegmenter(self.views)

    def segment(self, prompts: PromptSet, progress: Optional[ProgressFn] = None) -> FrameLabels:
        """Per-frame label images of every target, from the mask cache when the inputs are unchanged."""
        frames = load_dataset_frames(self.data_dir)
        segmenter = self.make_segmenter()
        kernel = self.config.residual_kernel or kernel_for_height(min(h for _, h in frames.sizes_wh))
        residual = ResidualConfig(enabled=self.config.residual, kernel_size=kernel)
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
        """A short digest of the radiance field's weights: masks carried by the field depend on them."""
        import hashlib

        digest = hashlib.sha256()
        for name, tensor in sorted(self.model.field.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().float().numpy().tobytes()[:4096])
            digest.update(str(float(tensor.detach().float().sum())).encode())
        return digest.hexdigest()[:16]

    def grid_aabb(self) -> torch.Tensor:
        """[2, 3] training-frame box of the mask grid: the object box, or `grid_bounds` moved there."""
        if self.config.grid_bounds is None:
            return self.model.object_aabb.detach().clone().float()
        x0, y0, z0, x1, y1, z1 = self.config.grid_bounds
        corners = torch.tensor(
            [[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=torch.float64
        )
        outputs = self.datamanager.train_dataparser_outputs
        moved = dataset_to_training_points(
            corners, outputs.dataparser_transform.double(), float(outputs.dataparser_scale)
        )
        return torch.stack([moved.min(dim=0).values, moved.max(dim=0).values]).float()

    def ray_chunks(self, aabb: torch.Tensor, progress: Optional[ProgressFn] = None):
        """RayChunks of every training image's rays through the grid's box `aabb`: the field's samples and
        weights with each ray's 2D label (rays that miss the box cannot vote)."""
        cameras = self.datamanager.train_dataset.cameras.to(self.device)
        chunk = self.config.lifting_chunk_rays
        n_images = len(cameras)
        self.model.eval()
        for image_index in range(n_images):
            labels = self.datamanager.camera_labels(image_index).reshape(-1).long()
            if (labels < 0).all():
                continue
            bundle = cameras.generate_rays(camera_indices=image_index, keep_shape=False)
            through = torch.nonzero(rays_through_box(bundle.origins, bundle.directions, aabb))[:, 0]
            for start in range(0, len(through), chunk):
                rays = through[start : start + chunk]
                positions, weights = self.model.sample_weights(bundle[rays])
                yield RayChunk(positions=positions, weights=weights, labels=labels[rays])
            if progress:
                progress("lifting", (image_index + 1) / n_images)

    def lift(self, prompts: PromptSet, progress: Optional[ProgressFn] = None) -> None:
        """Lift the attached masks of every target into the model's N-channel grid."""
        if self.datamanager.mask_target_ids != list(prompts.ids):
            raise ValueError(
                f"IPENS: the attached masks are of targets {self.datamanager.mask_target_ids}, not of the prompts' "
                f"{list(prompts.ids)}; segment_and_lift attaches the right ones"
            )
        aabb = self.grid_aabb().to(self.device)
        resolution = self.config.model.mask_grid_resolution
        n_targets = len(prompts.targets)
        by_class = {label.lower(): value for label, value in self.config.lifting_class_lambda}
        lam = torch.tensor(
            [by_class.get(t.label.lower(), self.config.lifting_lambda) for t in prompts.targets], device=self.device
        )
        start = time.perf_counter()
        if self.config.lifting == "sgd":
            scores = lift_sgd(self.ray_chunks(aabb, progress), n_targets, resolution, aabb, lam, self.config.lifting_lr)
        else:
            accumulator = VoteAccumulator(n_targets, resolution, aabb)
            for chunk in self.ray_chunks(aabb, progress):
                accumulator.add(chunk)
            scores = accumulator.scores(lam)
        self.model.mask_grid.set_scores(scores, aabb, prompts.ids, [t.label for t in prompts.targets])
        CONSOLE.print(
            f"[bold]IPENS[/bold]: lifted {n_targets} targets into a {resolution}^3 grid "
            f"({self.config.lifting}) in {time.perf_counter() - start:.1f} s"
        )

    def segment_and_lift(self, prompts: Optional[PromptSet] = None, progress: Optional[ProgressFn] = None) -> None:
        """Segment every frame from `prompts` (default: the prompts file), attach the masks, lift them."""
        prompts = prompts or self.prompts
        if prompts is None:
            raise ValueError("IPENS: no prompts given (--pipeline.prompts PATH or clicks in the viewer)")
        labels = self.segment(prompts, progress)
        self.datamanager.attach_masks(labels, prompts.ids)
        self.lift(prompts, progress)
        self.prompts = prompts
