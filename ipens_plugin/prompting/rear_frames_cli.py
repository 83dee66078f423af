"""`ipens-rear-frames DATA [--reference 0] [--json]`: which frames see the plant from behind.

Prints the first and last rear frame (indices into the `frames` of transforms.json) and the
frames in between that passed; with --json exactly one JSON object
{"first": i, "last": j, "frames": [...], "reference": r} (first/last null when none).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional, Sequence

import tyro
from tqdm import tqdm

from ipens_plugin.cli import run_command
from ipens_plugin.formats.dataset import DatasetError, load_dataset_frames
from ipens_plugin.prompting.rear_frames import DEFAULT_MAX_SIDE_PX, DEFAULT_RELATIVE, DEFAULT_THRESHOLD, find_rear_frames


@dataclass
class RearFramesArgs:
    """Find the rear frames of a 360-degree orbit (SSIM of mirrored frames, paper Algorithm 2)."""

    data: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="DATA")]
    """Dataset folder (transforms.json + images)."""
    reference: int = 0
    """Front reference frame (index into transforms.json frames)."""
    json: bool = False
    """Print one JSON object {"first", "last", "frames", "reference"} and nothing else on stdout."""
    threshold: float = DEFAULT_THRESHOLD
    """A rear frame's s_mirror - s_raw must exceed this."""
    relative: float = DEFAULT_RELATIVE
    """... and reach this fraction of the best frame's score."""
    region: Literal["plant", "full"] = "plant"
    """'plant': compare only the plant (robust to textured walls); 'full': whole frames, as in the paper."""
    max_side: int = DEFAULT_MAX_SIDE_PX
    """Long side in pixels of the down-scaled frames."""
    workers: Optional[int] = None
    """Threads (default: one per core)."""


def run(args: RearFramesArgs) -> int:
    dataset = load_dataset_frames(args.data)
    if not 0 <= args.reference < len(dataset):
        raise DatasetError(f"--reference {args.reference} is not a frame index in [0, {len(dataset) - 1}]")
    paths = [dataset.image_path(i) for i in range(len(dataset))]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"image {missing[0]} of transforms.json does not exist")
    with tqdm(total=len(paths), desc="ipens-rear-frames", unit="frame", disable=args.json, file=sys.stderr) as bar:
        rear = find_rear_frames(
            paths,
            reference=args.reference,
            threshold=args.threshold,
            relative=args.relative,
            region=args.region,
            max_side_px=args.max_side,
            sizes_wh=dataset.sizes_wh,
            workers=args.workers,
            progress=bar.update,
        )
    if args.json:
        print(json.dumps(rear.to_json()))
        return 0
    if rear.first is None:
        print(f"No rear frames behind reference frame {rear.reference} (compared: {rear.region}).")
        return 0
    print(f"Reference frame: {rear.reference} ({dataset.file_paths[rear.reference]})")
    print(f"First rear frame: {rear.first} ({dataset.file_paths[rear.first]})")
    print(f"Last rear frame:  {rear.last} ({dataset.file_paths[rear.last]})")
    print(f"Best rear frame:  {rear.best} ({dataset.file_paths[rear.best]}); {len(rear.frames)} rear frames, compared: {rear.region}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    errors = (DatasetError, FileNotFoundError, ValueError)
    return run_command("ipens-rear-frames", RearFramesArgs, run, errors, argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
