"""`ipens-synth OUT --species rice|wheat --seed N [--frames F --width W --height H]`."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional, Sequence

import tyro

from ipens_plugin.cli import run_command
from ipens_plugin.synth.generate import SynthError, generate_scene


@dataclass
class SynthArgs:
    """Render a procedural potted rice or wheat plant with ground truth (docs/formats.md §6)."""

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
    framing: Literal["centred", "high"] = "centred"
    """centred: the plant fills the middle of every frame; high: the cameras look at the plant's base and the
    panicle stands at (and in some views just beyond) the top edge, as in a booth set up for the pot."""
    overwrite: bool = False
    """Replace a non-empty OUT."""


def run(args: SynthArgs) -> int:
    start = time.perf_counter()
    generate_scene(args.out, args.species, args.seed, args.frames, args.width, args.height,
                   overwrite=args.overwrite, progress=True, framing=args.framing)
    print(f"ipens-synth: wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_command("ipens-synth", SynthArgs, run, (SynthError,), argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
