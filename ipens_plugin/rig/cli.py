"""`ipens-rig`: record a RealSense orbit (`capture`) and turn a recording into a posed dataset (`process`)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import tyro
from tqdm import tqdm
from typing_extensions import Annotated

from ipens_plugin.cli import run_command
from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.process import ProcessOptions, process
from ipens_plugin.rig.realsense import connected_devices, record_bag
from ipens_plugin.rig.sources import BAG_SUFFIXES


@dataclass
class Capture:
    """Record colour (and depth) from a connected RealSense camera to a recording (.db3; .bag with librealsense < 2.56)."""

    out: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="OUT")]
    """The recording to write; without a .db3/.bag suffix, .db3 is added."""
    seconds: float = 20.0
    fps: int = 30
    width: int = 1280
    height: int = 720
    depth: bool = True
    """Record the depth stream too (gives metric scale in `process`)."""
    serial: Optional[str] = None
    """Serial number of the camera to use when several are connected."""
    overwrite: bool = False

    def run(self) -> None:
        out = self.out if self.out.suffix.lower() in BAG_SUFFIXES else self.out.with_name(self.out.name + ".db3")
        if out.exists() and not self.overwrite:
            raise RigError(f"{out} exists; pass --overwrite to replace it")
        if self.seconds <= 0:
            raise RigError(f"--seconds must be positive, got {self.seconds}")
        if not connected_devices():
            raise RigError("no RealSense camera found: connect one over USB 3 (check `rs-enumerate-devices`)")
        out.parent.mkdir(parents=True, exist_ok=True)
        partial = out.with_name(f".{out.stem}.partial{out.suffix}")
        with tqdm(total=int(self.seconds * self.fps), desc="recording", unit="frame") as bar:
            try:
                n = record_bag(partial, self.seconds, self.fps, self.width, self.height, self.depth, self.serial, bar.update)
            except BaseException:
                partial.unlink(missing_ok=True)
                raise
        if not partial.exists():
            raise RigError(f"the camera produced no recording at {partial}")
        partial.replace(out)
        print(f"recorded {n} framesets ({self.width}x{self.height} @ {self.fps} fps{', depth' if self.depth else ''}) to {out}")


@dataclass
class Process:
    """Key frames, structure from motion and metric scale: a .bag, video or image folder to a nerfstudio dataset."""

    input: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="INPUT")]
    """A RealSense .bag, a video file or a folder of images."""
    out: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="OUT")]
    """The dataset folder to write (transforms.json, images/)."""
    options: Annotated[ProcessOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=ProcessOptions)

    def run(self) -> None:
        t = time.perf_counter()
        report = process(self.input, self.out, self.options)
        for note in report.notes:
            print(f"note: {note}")
        radius = "" if report.orbit_radius is None else f", orbit radius {report.orbit_radius:.4g} {report.units}"
        print(
            f"wrote {report.out}: {report.n_registered}/{report.n_keyframes} key frames registered, "
            f"scale from {report.scale_source}, units {report.units}{radius} ({time.perf_counter() - t:.1f} s)"
        )


Command = Union[
    Annotated[Capture, tyro.conf.subcommand("capture")],
    Annotated[Process, tyro.conf.subcommand("process")],
]


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_command("ipens-rig", Command, lambda command: command.run(), (RigError,), argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
