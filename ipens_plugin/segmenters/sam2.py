"""SAM2 video segmentation (the paper's segmenter), fed from memory, runnable on a CPU.

Uses the official `sam2` package (1.1.0): `build_sam2_video_predictor`,
`add_new_points_or_box` and `propagate_in_video`. Every target is one SAM2 object
(object id = target id), all prompted on their key frames in one inference state.
Each frame is then taken from its nearest key frame: forward from a key frame up to
the midpoint to the next one, in reverse down to the midpoint to the previous one
(and to the ends of the sequence before the first and after the last key frame).
Per frame, the objects' logits (at original pixel size) are merged into one label
image: the object with the largest logit wins where that logit is > 0.

Two things differ from SAM2's own demo path:
- Frames come from a FrameSource, not a JPEG folder: `init_state_from_frames` builds
  the same inference state as `SAM2VideoPredictor.init_state`, with a lazy frame list
  that resizes and normalises each image exactly as SAM2's loader does.
- On a CPU, memory features are kept in float32 (`FloatMemorySAM2VideoPredictor`) since
  SAM2 stores them as bfloat16 and mixed-dtype memory attention fails there; and hole
  filling is off when the CUDA extension `sam2._C` is missing (it would warn every frame).

Checkpoints cannot be downloaded at run time. The checkpoint is looked up, in order:
the `checkpoint` argument; `$IPENS_SAM2_CHECKPOINT` (a .pt file, or a folder holding
it); `~/.cache/ipens/sam2/<name>.pt`, where <name> follows the config (e.g.
`sam2.1_hiera_large.pt` for the default `configs/sam2.1/sam2.1_hiera_l.yaml`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import torch
from PIL import Image

from ipens_plugin.formats.prompts import PromptSet
from ipens_plugin.segmenters.base import FrameLabels, FrameSource, Segmenter
from ipens_plugin.segmenters.frames import frame_size_wh

DEFAULT_CONFIG = "configs/sam2.1/sam2.1_hiera_l.yaml"
CHECKPOINT_ENV = "IPENS_SAM2_CHECKPOINT"
CHECKPOINT_DIR = Path("~/.cache/ipens/sam2")
# SAM2's loader normalises with the ImageNet mean and std (sam2.utils.misc.load_video_frames).
IMG_MEAN = (0.485, 0.456, 0.406)
IMG_STD = (0.229, 0.224, 0.225)


@dataclass
class SAM2Options:
    """SAM2 video predictor settings (`--pipeline.sam2.*`; docs/segmenters.md says where the checkpoint goes)."""

    config: str = DEFAULT_CONFIG
    """Packaged SAM2 config; the paper used sam2.1_hiera_large."""
    checkpoint: Optional[Path] = None
    """Checkpoint file; None looks in $IPENS_SAM2_CHECKPOINT, then ~/.cache/ipens/sam2/."""
    working_resolution: Optional[int] = None
    """Square input size SAM2 runs at (its default is 1024); masks still come back in original pixels."""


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


@lru_cache(maxsize=1)
def _float_memory_predictor_class() -> type:
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    class FloatMemorySAM2VideoPredictor(SAM2VideoPredictor):
        """SAM2VideoPredictor that keeps memory features in float32 on a CPU.

        SAM2 casts each frame's `maskmem_features` to bfloat16 before storing it (to save
        GPU memory); on a CPU, without autocast, memory attention then mixes float32 and
        bfloat16 and fails. These two methods are the only places SAM2 stores them.
        """

        def _run_single_frame_inference(self, *args: Any, **kwargs: Any) -> Tuple[Dict[str, Any], torch.Tensor]:
            out, pred_masks = super()._run_single_frame_inference(*args, **kwargs)
            if out["maskmem_features"] is not None and self.device.type == "cpu":
                out["maskmem_features"] = out["maskmem_features"].float()
            return out, pred_masks

        def _run_memory_encoder(self, *args: Any, **kwargs: Any) -> Tuple[torch.Tensor, Any]:
            features, pos_enc = super()._run_memory_encoder(*args, **kwargs)
            if self.device.type == "cpu":
                features = features.float()
            return features, pos_enc

    return FloatMemorySAM2VideoPredictor


def float_memory_predictor(**kwargs: Any) -> Any:
    """Hydra `_target_` for the model: a FloatMemorySAM2VideoPredictor (sam2 imported only here)."""
    return _float_memory_predictor_class()(**kwargs)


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
    overrides = [f"++model._target_={__name__}.{float_memory_predictor.__name__}"]
    if image_size is not None:
        _check_image_size(image_size)
        overrides.append(f"++model.image_size={int(image_size)}")
    predictor = build_sam2_video_predictor(
        config, ckpt_path=ckpt_path, device=str(device), hydra_overrides_extra=overrides
    )
    # build_sam2_video_predictor appends its own `fill_hole_area=8` after any override we
    # pass, and the constructor only stores the value, so switch it off here.
    if not cuda_extension_available():
        predictor.fill_hole_area = 0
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


def merge_logits(obj_ids: List[int], logits: torch.Tensor) -> np.ndarray:
    """[N, 1, H, W] (or [N, H, W]) object logits -> [H, W] uint16 label image.

    A pixel gets the id of the object with the largest logit, if that logit is > 0;
    otherwise 0. Ties go to the object listed first.
    """
    scores = logits.reshape(len(obj_ids), *logits.shape[-2:]).float()
    best, index = scores.max(dim=0)
    ids = torch.tensor(obj_ids, dtype=torch.int64, device=scores.device)
    labels = torch.where(best > 0, ids[index], torch.zeros_like(index))
    return labels.cpu().numpy().astype(np.uint16)


def propagation_plan(key_frames: List[int], n_frames: int) -> List[Tuple[int, int, bool]]:
    """(start frame, number of further frames, reverse) passes so every frame comes from its nearest key frame.

    Between key frames a and b, frames a..(a+b)//2 go forward from a and the rest in
    reverse from b; before the first key frame in reverse, after the last forward.
    """
    keys = sorted(set(key_frames))
    if not keys:
        raise ValueError("sam2: no key frames")
    plan: List[Tuple[int, int, bool]] = []
    for i, key in enumerate(keys):
        low = 0 if i == 0 else (keys[i - 1] + key) // 2 + 1
        high = n_frames - 1 if i == len(keys) - 1 else (key + keys[i + 1]) // 2
        if key > low:
            plan.append((key, key - low, True))
        plan.append((key, high - key, False))
    return plan


def _grouped_prompts(
    prompts: PromptSet,
) -> List[Tuple[int, int, np.ndarray, np.ndarray, Optional[np.ndarray]]]:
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
            random_init: random weights, no checkpoint (plumbing tests only).
        """
        self.config = config
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if working_resolution is not None:
            _check_image_size(working_resolution)
        self.working_resolution = working_resolution
        self.offload_state_to_cpu = offload_state_to_cpu
        self.random_init = random_init
        self.checkpoint = None if random_init else find_checkpoint(config, checkpoint)
        self._predictor: Any = None

    def cache_key(self) -> str:
        if self.random_init:
            weights = "random"
        else:
            stat = Path(self.checkpoint).stat()
            weights = f"{Path(self.checkpoint).resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
        holes = "on" if cuda_extension_available() else "off"
        return f"sam2({self.config};{weights};image_size={self.working_resolution or 'default'};fill_holes={holes})"

    @property
    def predictor(self) -> Any:
        if self._predictor is None:
            self._predictor = build_predictor(
                self.config, self.checkpoint, self.device, self.working_resolution, random_init=self.random_init
            )
        return self._predictor

    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        predictor = self.predictor
        state = init_state_from_frames(predictor, frames, self.offload_state_to_cpu)
        with torch.inference_mode():
            for target_id, frame_idx, points, labels, box in _grouped_prompts(prompts):
                predictor.add_new_points_or_box(
                    state,
                    frame_idx=frame_idx,
                    obj_id=target_id,
                    points=points if len(points) else None,
                    labels=labels if len(points) else None,
                    box=box,
                )
            result: FrameLabels = {}
            for start, count, reverse in propagation_plan(prompts.key_frames(), len(frames)):
                for frame_idx, obj_ids, logits in predictor.propagate_in_video(
                    state, start_frame_idx=start, max_frame_num_to_track=count, reverse=reverse
                ):
                    result[int(frame_idx)] = merge_logits(list(obj_ids), logits)
        return dict(sorted(result.items()))
