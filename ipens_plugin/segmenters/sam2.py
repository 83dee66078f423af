"""SAM2 video segmentation (the paper's segmenter), fed from memory, runnable on a CPU.

Uses the official `sam2` package (1.1.0): `build_sam2_video_predictor`,
`add_new_points_or_box` and `propagate_in_video`. Every target is one SAM2 object
(object id = target id). SAM2 treats a frame's index as time, so the frames are put in
capture order first (`capture_order.py`; a camera path that is not continuous is an
error). Targets are grouped by their own set of key frames, and each group is tracked in
its own inference state, so every frame of every target is carried from that target's
own nearest key frame (`propagation_plan.py`, which says why); on a closed orbit the
frames after the last key frame are carried on from the first. Prompts are added frame
by frame: SAM2 caches the image features of one frame only
(`SAM2VideoPredictor._get_image_feature`), so K key frames cost K backbone passes
whatever the number of targets. Per frame, the objects' logits (at original pixel size)
of all groups are merged into one label image: the object with the largest logit wins
where that logit is > 0.

Precision: on CUDA SAM2 runs under `torch.autocast("cuda", dtype=torch.bfloat16)`, as
sam2's own `benchmark.py` does. SAM2 stores every frame's memory features as bfloat16
(`_run_single_frame_inference`, `_run_memory_encoder`); without autocast, memory attention
then gets bfloat16 against float32 weights whenever no float32 object pointer joins the
memory (a reverse pass from a frame where an object has no prompt at or after it), so
whenever autocast is off, whatever the device, the memory is kept in float32
(`IPENSVideoPredictor`).

Frames come from a FrameSource, not a JPEG folder: `init_state_from_frames` builds the
same inference state as `SAM2VideoPredictor.init_state`, with a lazy frame list that
resizes and normalises each image exactly as SAM2's loader does. SAM2's small-hole
filling needs its CUDA-only `_C` extension; it is on where that runs (CUDA with `_C`) and
off elsewhere, with one warning where CUDA lacks `_C`.

Checkpoints cannot be downloaded at run time. The checkpoint is looked up, in order:
the `checkpoint` argument; `$IPENS_SAM2_CHECKPOINT` (a .pt file, or a folder holding
it); `~/.cache/ipens/sam2/<name>.pt`, where <name> follows the config (e.g.
`sam2.1_hiera_large.pt` for the default `configs/sam2.1/sam2.1_hiera_l.yaml`).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, ContextManager, Dict, List, Literal, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from PIL import Image

from ipens_plugin.formats.prompts import PromptSet
from ipens_plugin.segmenters.base import FrameLabels, FrameSource, Segmenter
from ipens_plugin.segmenters.capture_order import CaptureOrder, camera_path_breaks, capture_order
from ipens_plugin.segmenters.frames import DatasetFrameSource, ReorderedFrames, frame_size_wh
from ipens_plugin.segmenters.propagation_plan import PLAN_VERSION, GroupPlan, plan_groups

DEFAULT_CONFIG = "configs/sam2.1/sam2.1_hiera_l.yaml"
CHECKPOINT_ENV = "IPENS_SAM2_CHECKPOINT"
CHECKPOINT_DIR = Path("~/.cache/ipens/sam2")
# SAM2's loader normalises with the ImageNet mean and std (sam2.utils.misc.load_video_frames).
IMG_MEAN = (0.485, 0.456, 0.406)
IMG_STD = (0.229, 0.224, 0.225)

Precision = Literal["auto", "bfloat16", "float32"]
FrameOrder = Literal["capture", "dataset"]


@dataclass
class SAM2Options:
    """SAM2 video predictor settings (`--pipeline.sam2.*`; docs/segmenters.md says where the checkpoint goes)."""

    config: str = DEFAULT_CONFIG
    """Packaged SAM2 config; the paper used sam2.1_hiera_large."""
    checkpoint: Optional[Path] = None
    """Checkpoint file; None looks in $IPENS_SAM2_CHECKPOINT, then ~/.cache/ipens/sam2/."""
    working_resolution: Optional[int] = None
    """Square input size SAM2 runs at (its default is 1024); masks still come back in original pixels."""
    precision: Precision = "auto"
    """auto: bfloat16 autocast on CUDA (as SAM2's own benchmark), float32 elsewhere."""
    offload_state_to_cpu: bool = False
    """Keep SAM2's per-frame memory in CPU memory (for hundreds of targets on a small GPU; slower)."""
    frame_order: FrameOrder = "capture"
    """capture: sort frames by the numbers in their file names and check the camera path is continuous;
    dataset: transforms.json order as it is, unchecked."""
    circular: Optional[bool] = None
    """Track across the seam of a closed orbit (last frame next to the first); None: when the cameras close the loop."""


class SAM2CheckpointError(FileNotFoundError):
    """No SAM2 checkpoint where IPENS looks for one."""


def checkpoint_name(config: str) -> str:
    """The official checkpoint file name for a packaged SAM2 config (e.g. sam2.1_hiera_large.pt)."""
    from sam2.build_sam import HF_MODEL_ID_TO_FILENAMES

    for config_name, ckpt_name in HF_MODEL_ID_TO_FILENAMES.values():
        if config_name == config:
            return ckpt_name
    return Path(config).stem + ".pt"


def find_checkpoint(config: str = DEFAULT_CONFIG, checkpoint: Optional[Union[Path, str]] = None) -> Path:
    """The checkpoint file for `config`, or one SAM2CheckpointError that says where to put it."""
    name = checkpoint_name(config)
    candidates: List[Path] = []
    if checkpoint is not None:
        candidates.append(Path(checkpoint).expanduser())
    else:
        env = os.environ.get(CHECKPOINT_ENV)
        if env:
            env_path = Path(env).expanduser()
            candidates.append(env_path / name if env_path.is_dir() else env_path)
        candidates.append(CHECKPOINT_DIR.expanduser() / name)
    for path in candidates:
        if path.is_file():
            return path
    looked = ", ".join(str(p) for p in candidates)
    raise SAM2CheckpointError(
        f"sam2: no checkpoint for {config} (looked at: {looked}). SAM2 weights are not downloaded "
        f"at run time: place {name} (from the official SAM2 release) in {CHECKPOINT_DIR}/ or point "
        f"${CHECKPOINT_ENV} or --pipeline.sam2.checkpoint at it. Segmenters that need no checkpoint: "
        "'weightfree' (default of the demo) and 'masks' (precomputed label images)."
    )


def cuda_extension_available() -> bool:
    """Whether SAM2's compiled `_C` extension (used by its hole filling) is importable."""
    try:
        from sam2 import _C  # noqa: F401
    except ImportError:
        return False
    return True


def autocast_dtype(precision: Precision, device: Union[str, torch.device]) -> Optional[torch.dtype]:
    """The autocast dtype SAM2 runs under (None: no autocast, float32 throughout)."""
    device_type = torch.device(device).type
    if precision == "bfloat16" or (precision == "auto" and device_type == "cuda"):
        return torch.bfloat16
    if precision in ("auto", "float32"):
        return None
    raise ValueError(f"sam2: precision must be auto, bfloat16 or float32, got {precision!r}")


def precision_context(precision: Precision, device: Union[str, torch.device]) -> ContextManager[Any]:
    """`torch.autocast` for `precision` on `device`, or a no-op for float32."""
    dtype = autocast_dtype(precision, device)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def hole_filling_available(device: Union[str, torch.device]) -> bool:
    """SAM2's hole filling runs only on CUDA tensors, through `_C` (`sam2.utils.misc.get_connected_components`)."""
    return torch.device(device).type == "cuda" and cuda_extension_available()


@lru_cache(maxsize=1)
def _predictor_class() -> type:
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    class IPENSVideoPredictor(SAM2VideoPredictor):
        """SAM2VideoPredictor with float32 memory whenever autocast is off, and prompt calls that return no masks.

        Memory: SAM2 casts each frame's `maskmem_features` to bfloat16 before storing it (to
        save GPU memory); without autocast, memory attention then mixes float32 and bfloat16
        and fails unless a float32 object pointer joins the memory (module docstring).
        `_run_single_frame_inference` and `_run_memory_encoder` are the only places SAM2
        stores them. Under autocast they stay bfloat16.

        Prompts: every `add_new_points_or_box` call consolidates the masks of *all* objects
        at the video's resolution for its return value (`_consolidate_temp_output_across_obj`
        with `consolidate_at_video_res=True`), which IPENS never reads: T targets on K frames
        cost T²·K full-resolution masks. On 2 shared CPU cores (hiera-t at 64 px, 1280×720
        frames, 120 targets on 2 frames, one run each) prompting took 294 CPU-s with them and
        30 without; at 30 targets the difference was lost in the load's noise. In sam2 1.1.0
        only the prompt calls consolidate at video resolution; propagation reads each
        object's own outputs, so the masks it yields are unchanged (tests/test_sam2_model.py).
        """

        def _float_memory(self, features: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
            if features is None or torch.is_autocast_enabled(self.device.type):
                return features
            return features.float()

        def _run_single_frame_inference(self, *args: Any, **kwargs: Any) -> Tuple[Dict[str, Any], torch.Tensor]:
            out, pred_masks = super()._run_single_frame_inference(*args, **kwargs)
            out["maskmem_features"] = self._float_memory(out["maskmem_features"])
            return out, pred_masks

        def _run_memory_encoder(self, *args: Any, **kwargs: Any) -> Tuple[torch.Tensor, Any]:
            features, pos_enc = super()._run_memory_encoder(*args, **kwargs)
            return self._float_memory(features), pos_enc

        def _consolidate_temp_output_across_obj(
            self, inference_state: Dict[str, Any], frame_idx: int, is_cond: bool, consolidate_at_video_res: bool = False
        ) -> Dict[str, torch.Tensor]:
            if not consolidate_at_video_res:
                return super()._consolidate_temp_output_across_obj(inference_state, frame_idx, is_cond, False)
            size = (0, 1, inference_state["video_height"], inference_state["video_width"])
            return {"pred_masks_video_res": torch.empty(size, device=inference_state["storage_device"])}

    return IPENSVideoPredictor


def ipens_video_predictor(**kwargs: Any) -> Any:
    """Hydra `_target_` for the model: an IPENSVideoPredictor (sam2 imported only here)."""
    return _predictor_class()(**kwargs)


def _check_image_size(image_size: int) -> None:
    if not isinstance(image_size, int) or image_size < 64 or image_size % 32:
        raise ValueError(f"sam2: working resolution must be a multiple of 32 and >= 64, got {image_size!r}")


def build_predictor(
    config: str = DEFAULT_CONFIG,
    checkpoint: Optional[Union[Path, str]] = None,
    device: Union[str, torch.device] = "cpu",
    image_size: Optional[int] = None,
    random_init: bool = False,
) -> Any:
    """A SAM2 video predictor via `sam2.build_sam.build_sam2_video_predictor`.

    Args:
        config: a config packaged with sam2, e.g. `configs/sam2.1/sam2.1_hiera_t.yaml`.
        checkpoint: a .pt file; None looks it up (module docstring).
        device: torch device of the model.
        image_size: the model's working resolution in pixels (square; SAM2's default
            1024); smaller is faster and coarser. A multiple of 32.
        random_init: build with random weights and no checkpoint (tests and plumbing).
    """
    from sam2.build_sam import build_sam2_video_predictor

    ckpt_path = None if random_init else str(find_checkpoint(config, checkpoint))
    overrides = [f"++model._target_={__name__}.{ipens_video_predictor.__name__}"]
    if image_size is not None:
        _check_image_size(image_size)
        overrides.append(f"++model.image_size={int(image_size)}")
    predictor = build_sam2_video_predictor(
        config, ckpt_path=ckpt_path, device=str(device), hydra_overrides_extra=overrides
    )
    # build_sam2_video_predictor appends its own `fill_hole_area=8` after any override we
    # pass, and the constructor only stores the value, so switch it off here where it
    # cannot run (it would warn on every frame, sam2.utils.misc.fill_holes_in_mask_scores).
    if not hole_filling_available(device):
        predictor.fill_hole_area = 0
        if torch.device(device).type == "cuda":
            warnings.warn(
                "sam2: its CUDA extension sam2._C is not installed, so small holes in SAM2's masks are not "
                "filled (residual handling fills them anyway); reinstall sam2 with SAM2_BUILD_CUDA=1 to have it",
                stacklevel=2,
            )
    return predictor


class _SAM2Frames:
    """The frames of a FrameSource as SAM2's loader would give them, computed on access.

    Each item is a [3, S, S] float32 tensor: RGB resized to the model's square
    image_size with PIL's default filter, scaled to [0, 1], minus IMG_MEAN, over IMG_STD
    (as `sam2.utils.misc._load_img_as_tensor` and `load_video_frames_from_jpg_images`).
    The predictor reads one frame at a time, so nothing but that frame is held.
    """

    def __init__(self, frames: FrameSource, image_size: int, device: torch.device, size_hw: Tuple[int, int]) -> None:
        self.frames = frames
        self.size_hw = size_hw
        self.image_size = image_size
        self.device = device
        self.mean = torch.tensor(IMG_MEAN, dtype=torch.float32)[:, None, None]
        self.std = torch.tensor(IMG_STD, dtype=torch.float32)[:, None, None]

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> torch.Tensor:
        rgb = np.ascontiguousarray(self.frames.image(index))
        if rgb.shape[:2] != self.size_hw:
            raise ValueError(
                f"sam2: frame {index} is {rgb.shape[1]}x{rgb.shape[0]} px, frame 0 is "
                f"{self.size_hw[1]}x{self.size_hw[0]}; a SAM2 video needs one image size"
            )
        resized = np.asarray(Image.fromarray(rgb).resize((self.image_size, self.image_size)))
        image = torch.from_numpy(resized / 255.0).permute(2, 0, 1).float()
        return ((image - self.mean) / self.std).to(self.device)


@torch.inference_mode()
def init_state_from_frames(predictor: Any, frames: FrameSource, offload_state_to_cpu: bool = False) -> Dict[str, Any]:
    """The inference state of `SAM2VideoPredictor.init_state` (sam2 1.1.0), from a FrameSource.

    Same keys and meaning as there; only `images` differs (a lazy `_SAM2Frames` instead
    of a preloaded tensor, indexed the same way) and the original size comes from the
    first frame (all frames must share it). Points are given to `add_new_points_or_box` in original pixels.
    """
    width, height = frame_size_wh(frames, 0)
    device = predictor.device
    state: Dict[str, Any] = {
        "images": _SAM2Frames(frames, predictor.image_size, device, (height, width)),
        "num_frames": len(frames),
        "offload_video_to_cpu": False,
        "offload_state_to_cpu": offload_state_to_cpu,
        "video_height": height,
        "video_width": width,
        "device": device,
        "storage_device": torch.device("cpu") if offload_state_to_cpu else device,
        "point_inputs_per_obj": {},
        "mask_inputs_per_obj": {},
        "cached_features": {},
        "constants": {},
        "obj_id_to_idx": {},
        "obj_idx_to_id": {},
        "obj_ids": [],
        "output_dict_per_obj": {},
        "temp_output_dict_per_obj": {},
        "frames_tracked_per_obj": {},
    }
    return state


def best_object(obj_ids: Sequence[int], logits: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """[N, 1, H, W] (or [N, H, W]) object logits -> ([H, W] largest logit, [H, W] int64 label).

    A pixel's label is the id of the object with the largest logit, if that logit is > 0;
    otherwise 0. Ties go to the object listed first.
    """
    scores = logits.reshape(len(obj_ids), *logits.shape[-2:]).float()
    best, index = scores.max(dim=0)
    ids = torch.tensor(list(obj_ids), dtype=torch.int64, device=scores.device)
    return best, torch.where(best > 0, ids[index], torch.zeros_like(index))


def merge_logits(obj_ids: Sequence[int], logits: torch.Tensor) -> np.ndarray:
    """[N, 1, H, W] (or [N, H, W]) object logits -> [H, W] uint16 label image (`best_object`)."""
    return best_object(obj_ids, logits)[1].cpu().numpy().astype(np.uint16)


class MergedLabels:
    """Label images merged over several SAM2 runs (one per key-frame group): the largest logit wins.

    Per frame it keeps the label image and the winning logit (6 bytes a pixel and frame in
    all). Within one run ties go to the target earlier in the prompts file; between runs to
    the run merged first.
    """

    def __init__(self, target_ids: Sequence[int]) -> None:
        self.rank = {int(target_id): k for k, target_id in enumerate(target_ids)}
        self.labels: Dict[int, np.ndarray] = {}
        self.scores: Dict[int, torch.Tensor] = {}

    def add(self, frame: int, obj_ids: Sequence[int], logits: torch.Tensor) -> None:
        """Merge one run's [N, 1, H, W] logits of dataset frame `frame` (objects in SAM2's order)."""
        order = sorted(range(len(obj_ids)), key=lambda k: self.rank[int(obj_ids[k])])
        best, labels = best_object([int(obj_ids[k]) for k in order], logits[order])
        score = torch.where(labels > 0, best, torch.zeros_like(best)).cpu()
        labels = labels.cpu()
        if frame in self.labels:
            wins = score > self.scores[frame]
            score = torch.where(wins, score, self.scores[frame])
            labels = torch.where(wins, labels, torch.from_numpy(self.labels[frame].astype(np.int64)))
        self.scores[frame] = score
        self.labels[frame] = labels.numpy().astype(np.uint16)

    def result(self) -> FrameLabels:
        return dict(sorted(self.labels.items()))


PromptInput = Tuple[int, int, np.ndarray, np.ndarray, Optional[np.ndarray]]
"""(target id, dataset frame, points [P, 2] px, point labels [P], box [4] px or None)."""


def _grouped_prompts(prompts: PromptSet) -> List[PromptInput]:
    """One SAM2 input per (target, frame): points of all its prompts there together, at most one box.

    SAM2 replaces an object's inputs on a frame at each call (a box must come first),
    so several prompts of one target on one frame are merged into one call.
    """
    grouped = []
    for target in prompts.targets:
        for frame_idx in sorted({p.frame_index for p in target.prompts}):
            here = [p for p in target.prompts if p.frame_index == frame_idx]
            boxes = [p.box_px for p in here if p.box_px is not None]
            if len(boxes) > 1:
                raise ValueError(
                    f"sam2: target {target.id}: {len(boxes)} boxes on frame {frame_idx}; SAM2 takes one box "
                    "per object and frame (use points for the rest)"
                )
            points = np.concatenate([p.points_px for p in here]).astype(np.float32).reshape(-1, 2)
            labels = np.concatenate([p.point_labels for p in here]).astype(np.int32)
            box = np.asarray(boxes[0], dtype=np.float32) if boxes else None
            grouped.append((target.id, frame_idx, points, labels, box))
    return grouped


def frames_in_capture_order(frames: FrameSource, frame_order: FrameOrder = "capture") -> CaptureOrder:
    """The capture order of `frames` (capture_order.py); poses come from a DatasetFrameSource, else none."""
    file_paths = [frames.file_path(k) for k in range(len(frames))]
    centres = frames.camera_centres() if isinstance(frames, DatasetFrameSource) else None
    if frame_order == "capture":
        return capture_order(file_paths, centres)
    if frame_order == "dataset":
        closed = centres is not None and camera_path_breaks(centres)[1]
        return CaptureOrder(tuple(range(len(frames))), "transforms.json", closed_loop=closed)
    raise ValueError(f"sam2: frame_order must be capture or dataset, got {frame_order!r}")


class SAM2Segmenter(Segmenter):
    """Frames + prompts -> per-frame label images with the SAM2 video predictor."""

    name = "sam2"

    def __init__(
        self,
        config: str = DEFAULT_CONFIG,
        checkpoint: Optional[Union[Path, str]] = None,
        device: Optional[str] = None,
        working_resolution: Optional[int] = None,
        offload_state_to_cpu: bool = False,
        precision: Precision = "auto",
        frame_order: FrameOrder = "capture",
        circular: Optional[bool] = None,
        random_init: bool = False,
    ) -> None:
        """
        Args:
            config: packaged SAM2 config (default: the paper's sam2.1 hiera large).
            checkpoint: a .pt file; None looks it up (module docstring). The lookup runs
                here, so a missing checkpoint fails before any heavy work.
            device: torch device; None = "cuda" when available, else "cpu".
            working_resolution: the model's square input size in pixels (SAM2's
                `image_size`, default 1024; a multiple of 32). Masks are always returned
                at original pixel size.
            offload_state_to_cpu: keep SAM2's per-frame memory on the CPU (saves GPU memory).
            precision: auto (bfloat16 autocast on CUDA, float32 elsewhere), bfloat16 or float32.
            frame_order: capture (file-name numbers, checked camera path) or dataset (as listed).
            circular: track across a closed orbit's seam; None decides from the cameras.
            random_init: random weights, no checkpoint (plumbing tests only).
        """
        self.config = config
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if working_resolution is not None:
            _check_image_size(working_resolution)
        self.working_resolution = working_resolution
        self.offload_state_to_cpu = offload_state_to_cpu
        autocast_dtype(precision, self.device)  # a bad value fails here, not after the model is built
        self.precision = precision
        self.frame_order = frame_order
        self.circular = circular
        self.random_init = random_init
        self.checkpoint = None if random_init else find_checkpoint(config, checkpoint)
        self._predictor: Any = None

    @classmethod
    def from_options(cls, options: SAM2Options, device: Optional[str] = None) -> "SAM2Segmenter":
        """The segmenter `--pipeline.sam2.*` describes."""
        return cls(
            config=options.config,
            checkpoint=options.checkpoint,
            device=device,
            working_resolution=options.working_resolution,
            offload_state_to_cpu=options.offload_state_to_cpu,
            precision=options.precision,
            frame_order=options.frame_order,
            circular=options.circular,
        )

    def cache_key(self) -> str:
        if self.random_init:
            weights = "random"
        else:
            stat = Path(self.checkpoint).stat()
            weights = f"{Path(self.checkpoint).resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
        holes = "on" if hole_filling_available(self.device) else "off"
        dtype = autocast_dtype(self.precision, self.device)
        precision = "float32" if dtype is None else f"autocast-{str(dtype).replace('torch.', '')}"
        circular = "auto" if self.circular is None else str(self.circular).lower()
        return (
            f"sam2({self.config};{weights};image_size={self.working_resolution or 'default'};fill_holes={holes};"
            f"precision={precision};plan={PLAN_VERSION};order={self.frame_order};circular={circular})"
        )

    @property
    def predictor(self) -> Any:
        if self._predictor is None:
            self._predictor = build_predictor(
                self.config, self.checkpoint, self.device, self.working_resolution, random_init=self.random_init
            )
        return self._predictor

    def plan(self, frames: FrameSource, prompts: PromptSet) -> List[GroupPlan]:
        """The per-group videos and passes for `prompts` over `frames` (fails fast on a broken frame order)."""
        order = frames_in_capture_order(frames, self.frame_order)
        circular = order.closed_loop if self.circular is None else self.circular
        key_frames = {t.id: [p.frame_index for p in t.prompts] for t in prompts.targets}
        return plan_groups(key_frames, order.frames, circular)

    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        plans = self.plan(frames, prompts)
        predictor = self.predictor
        inputs = _grouped_prompts(prompts)
        merged = MergedLabels(prompts.ids)
        with torch.inference_mode(), precision_context(self.precision, self.device):
            for plan in plans:
                video = ReorderedFrames(frames, plan.video_frames)
                video_index = {frame: j for j, frame in enumerate(plan.video_frames)}
                state = init_state_from_frames(predictor, video, self.offload_state_to_cpu)
                # frame by frame, so each key frame goes through the image encoder once
                mine = sorted(
                    (item for item in inputs if item[0] in plan.target_ids),
                    key=lambda item: (video_index[item[1]], plan.target_ids.index(item[0])),
                )
                for target_id, frame_idx, points, labels, box in mine:
                    predictor.add_new_points_or_box(
                        state,
                        frame_idx=video_index[frame_idx],
                        obj_id=target_id,
                        points=points if len(points) else None,
                        labels=labels if len(points) else None,
                        box=box,
                    )
                for step in plan.passes:
                    for frame_idx, obj_ids, logits in predictor.propagate_in_video(
                        state, start_frame_idx=step.start, max_frame_num_to_track=step.count, reverse=step.reverse
                    ):
                        merged.add(plan.video_frames[int(frame_idx)], list(obj_ids), logits)
                del state
        return merged.result()
