"""`ipens-synth OUT --species rice|wheat --seed N [--frames F --width W --height H]`."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ipens_plugin.synth.generate import SynthError, generate_scene


@dataclass
class SynthArgs:
    """Render a procedural potted rice or wheat plant with ground truth (CONTRACTS §6)."""

    out: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="OUT")]
    """Output folder (must be empty or absent unless --overwrite)."""
    species: Literal["rice", "wheat"] = "rice"
    seed: int = 0
    """Same seed (and sizes), byte-identical scene."""
    frames: int = 60
    """Images on the 360 degree orbit."""
    width: int = 320
    """Image width in pixels."""
    height: int = 240
    """Image height in pixels."""
    overwrite: bool = False
    """Replace a non-empty OUT."""


def main(args: SynthArgs) -> int:
    start = time.perf_counter()
    try:
        generate_scene(args.out, args.species, args.seed, args.frames, args.width, args.height,
                       overwrite=args.overwrite, progress=True)
    except SynthError as err:
        print(f"ipens-synth: error: {err}", file=sys.stderr)
        return 2
    print(f"ipens-synth: wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


def entrypoint() -> None:
    sys.exit(main(tyro.cli(SynthArgs)))


if __name__ == "__main__":
    entrypoint()
