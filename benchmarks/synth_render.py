"""Render time of ipens-synth scenes (target: 60 frames at 240x320 in under a minute on 2 cores).

Times `generate_scene` end to end and the render loop alone (printed by the generator),
for both species. Usage: .venv/bin/python benchmarks/synth_render.py [--frames 60]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from ipens_plugin.synth import generate_scene


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for species in ("rice", "wheat"):
            start = time.perf_counter()
            out = generate_scene(Path(tmp) / species, species, 0, args.frames, args.width, args.height, progress=True)
            total = time.perf_counter() - start
            truth = json.loads((out / "gt" / "instances.json").read_text())["instances"]
            classes = [i["class"] for i in truth]
            print(f"{species}: {args.frames} frames {args.width}x{args.height}: {total:.1f} s in all; "
                  f"{len(truth)} instances ({', '.join(f'{c} {classes.count(c)}' for c in sorted(set(classes)))})")


if __name__ == "__main__":
    main()
