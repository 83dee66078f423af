"""`ipens-autoprompt DATA --model yolo11-seg.onnx --frames 0,30 --output prompts.json`.

Runs a YOLOv11-seg model exported to ONNX on the key frames of a dataset and writes the
positive-negative-positive prompts of every detected instance (docs/formats.md §2).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Dict, Iterator, List, Literal, Optional, Sequence, Tuple

import cv2
import tyro
from tqdm import tqdm

from ipens_plugin.cli import run_command
from ipens_plugin.prompting.autoprompt.generate import prompts_from_detections
from ipens_plugin.prompting.autoprompt.yolo_onnx import Detection, ModelError, YoloSegModel
from ipens_plugin.formats.dataset import DatasetError, load_dataset_frames
from ipens_plugin.formats.prompts import PromptError, parse_prompts, prompts_to_dict, save_prompts


class AutopromptError(ValueError):
    """Bad input to ipens-autoprompt; the message is shown as one line."""


@dataclass
class AutopromptArgs:
    """Write a prompts file from YOLOv11-seg detections on key frames (positive-negative-positive points)."""

    data: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="DATA")]
    """Dataset folder (transforms.json + images)."""
    model: Path
    """YOLOv11-seg model exported to ONNX (`yolo export model=best.pt format=onnx`)."""
    output: Path
    """Prompts file to write."""
    frames: str = "0"
    """Comma-separated frame indices into transforms.json frames, e.g. 0,30 (front and rear)."""
    names: Optional[str] = None
    """Comma-separated class names in class-id order; needed when the model has no 'names' metadata."""
    conf: float = 0.25
    """Minimum class score of a detection."""
    iou: float = 0.7
    """IoU above which a lower-scoring box of the same class is suppressed."""
    max_det: int = 300
    """At most this many instances per frame."""
    grid_size: int = 3
    """Grid size of the positive grid points (paper: 3)."""
    radius: int = 1
    """Radius of the positive grid (paper: 1)."""
    grid_mode: Literal["scaled", "literal"] = "scaled"
    """'literal': the paper's offsets range(-radius, radius+1, grid_size) (one pixel from the centre);
    'scaled': a (2 radius + 1)^2 grid spaced to the instance's box (see docs/autoprompt.md)."""
    overwrite: bool = False
    """Replace an existing output file."""


def parse_frames(text: str, n_frames: int) -> List[int]:
    """'0,30' -> [0, 30], each checked against the dataset."""
    try:
        frames = [int(t) for t in text.split(",") if t.strip()]
    except ValueError as err:
        raise AutopromptError(f"--frames: expected comma-separated integers, got {text!r}") from err
    if not frames:
        raise AutopromptError("--frames: name at least one frame")
    bad = [f for f in frames if not 0 <= f < n_frames]
    if bad:
        raise AutopromptError(f"--frames: {bad[0]} is not a frame index in [0, {n_frames - 1}]")
    return sorted(set(frames))


def class_names(model: YoloSegModel, names_option: Optional[str]) -> Dict[int, str]:
    """Class names from --names (wins) or the model's metadata, one per class."""
    if names_option is not None:
        names = {i: n.strip() for i, n in enumerate(names_option.split(","))}
        if len(names) != model.n_classes or not all(names.values()):
            raise AutopromptError(f"--names: the model has {model.n_classes} classes, got {len(names)} names")
        return names
    if model.names is None:
        raise AutopromptError("the model has no 'names' metadata; give the class names with --names leaf,panicle,...")
    missing = [k for k in range(model.n_classes) if k not in model.names]
    if missing:
        raise AutopromptError(f"the model's 'names' metadata lacks class {missing[0]}; give --names")
    return model.names


def run(args: AutopromptArgs) -> int:
    if args.output.exists() and not args.overwrite:
        raise AutopromptError(f"{args.output} exists; pass --overwrite to replace it")
    dataset = load_dataset_frames(args.data)
    frames = parse_frames(args.frames, len(dataset))
    model = YoloSegModel(args.model)
    names = class_names(model, args.names)
    counts: Dict[int, int] = {}

    def detect() -> Iterator[Tuple[int, List[Detection]]]:
        for index in tqdm(frames, desc="ipens-autoprompt", unit="frame", disable=len(frames) < 2):
            path = dataset.image_path(index)
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise AutopromptError(f"cannot read image {path} of frame {index}")
            if (image.shape[1], image.shape[0]) != tuple(dataset.sizes_wh[index]):
                raise AutopromptError(
                    f"image {path} is {image.shape[1]}x{image.shape[0]}, transforms.json says "
                    f"{dataset.sizes_wh[index][0]}x{dataset.sizes_wh[index][1]}"
                )
            dets = model.predict(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), conf=args.conf, iou=args.iou, max_det=args.max_det)
            counts[index] = len(dets)
            yield index, dets

    prompts = prompts_from_detections(
        detect(), lambda k: names[k], grid_size=args.grid_size, radius=args.radius, grid_mode=args.grid_mode
    )
    if not prompts.targets:
        raise AutopromptError(f"no instance above --conf {args.conf} on frames {args.frames}; nothing written")
    # The written document must load as a prompts file of this dataset (docs/formats.md §2).
    parse_prompts(prompts_to_dict(prompts), dataset.file_paths, dataset.sizes_wh)
    save_prompts(args.output, prompts)
    per_frame = ", ".join(f"frame {i}: {counts[i]}" for i in frames)
    print(f"ipens-autoprompt: wrote {len(prompts.targets)} targets to {args.output} ({per_frame})")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    errors = (AutopromptError, ModelError, DatasetError, PromptError)
    return run_command("ipens-autoprompt", AutopromptArgs, run, errors, argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
