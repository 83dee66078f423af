"""Seconds from command start to refusal, per fault, for `ipens-check` and `ns-train ipens-lite` (issue: 15 s).

Generates a rice scene, breaks one copy per fault and times both commands on it (wall clock,
the process started fresh each time). Also times the floor no check can go below: starting
Python and importing nerfstudio's `ns-train`, with this plugin's start-up fix and without it.
Prints one row per fault and the machine's load.

    .venv/bin/python benchmarks/bench_checks.py [--frames 60] [--no-train]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import numpy as np

from ipens_plugin.synth import generate_scene

BIN = Path(sys.executable).parent
STOCK_STUBS = "import ipens_plugin.compat as c; c.fast_external_method_stubs = lambda: None; "


def _edit_json(path: Path, change: Callable[[dict], None]) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _first_image(scene: Path) -> Path:
    return scene / json.loads((scene / "transforms.json").read_text())["frames"][1]["file_path"]


def _scale_pose(doc: dict) -> None:
    pose = np.asarray(doc["frames"][2]["transform_matrix"])
    pose[:3, :3] *= 1.2
    doc["frames"][2]["transform_matrix"] = pose.tolist()


def _set(keys: List, value) -> Callable[[dict], None]:
    def change(doc: dict) -> None:
        node = doc
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
    return change


FAULTS: Dict[str, Callable[[Path], None]] = {
    "unknown frame": lambda s: _edit_json(s / "prompts.json", _set(["targets", 0, "prompts", 0, "frame"], 999)),
    "point outside image": lambda s: _edit_json(s / "prompts.json", _set(["targets", 0, "prompts", 0, "points", 0], [9999, 1])),
    "wrong version": lambda s: _edit_json(s / "prompts.json", _set(["version"], 2)),
    "missing point_labels": lambda s: _edit_json(s / "prompts.json", lambda d: d["targets"][0]["prompts"][0].pop("point_labels")),
    "duplicate id": lambda s: _edit_json(s / "prompts.json", lambda d: d["targets"][1].update(id=d["targets"][0]["id"])),
    "broken prompts JSON": lambda s: (s / "prompts.json").write_text('{"version": 1, "targets": ['),
    "truncated image": lambda s: _truncate(_first_image(s)),
    "missing image": lambda s: _first_image(s).unlink(),
    "pose not a rotation": lambda s: _edit_json(s / "transforms.json", _scale_pose),
}


def _timed(args: List[str], cwd: Path) -> Tuple[float, float, int]:
    """Wall seconds, CPU seconds (user + system: what the wall time is on an idle machine, the
    imports being single-threaded) and exit code of one fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, result.returncode


def _cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--no-train", action="store_true", help="time ipens-check only")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        pristine = generate_scene(root / "pristine", "rice", seed=0, frames=args.frames)
        print(f"machine: {_cpu_name()}, {os.cpu_count()} cores; "
              f"load average at start {os.getloadavg()[0]:.1f}; scene: {args.frames} frames 320x240")
        floor, floor_cpu, _ = _timed([sys.executable, "-c", "import nerfstudio.scripts.train"], root)
        stock, stock_cpu, _ = _timed([sys.executable, "-c", STOCK_STUBS + "import nerfstudio.scripts.train"], root)
        clean, clean_cpu, code = _timed([str(BIN / "ipens-check"), str(pristine), "--prompts",
                                         str(pristine / "prompts.json"), "--json"], root)
        print(f"floor (python + import of ns-train's modules): {floor:.1f} s wall, {floor_cpu:.1f} s CPU; "
              f"ipens-check of the clean scene (rear frames included): {clean:.2f} s wall, {clean_cpu:.2f} s CPU, "
              f"exit {code}")
        print(f"floor with nerfstudio's stock external-method stubs (ipens_plugin/compat.py "
              f"fast_external_method_stubs off): {stock:.1f} s wall, {stock_cpu:.1f} s CPU, {stock / floor:.2f}x")
        print(f"{'fault':<22} {'ipens-check wall/CPU s':>22} {'exit':>4} {'ns-train wall/CPU s':>20} {'exit':>4} "
              f"{'output dir':>10}")
        for name, make in FAULTS.items():
            scene = Path(shutil.copytree(pristine, root / name.replace(" ", "_")))
            make(scene)
            check_s, check_cpu, check_code = _timed([str(BIN / "ipens-check"), str(scene), "--prompts",
                                                     str(scene / "prompts.json"), "--json"], root)
            row = f"{name:<22} {check_s:>13.2f} / {check_cpu:>5.2f} {check_code:>4}"
            if not args.no_train:
                outputs = root / f"out_{scene.name}"
                train_s, train_cpu, train_code = _timed([str(BIN / "ns-train"), "ipens-lite", "--data", str(scene),
                                              "--pipeline.prompts", str(scene / "prompts.json"),
                                              "--output-dir", str(outputs), "--vis", "tensorboard"], root)
                row += (f" {train_s:>12.1f} / {train_cpu:>5.1f} {train_code:>4} "
                        f"{'left' if outputs.exists() else 'none':>10}")
            print(row, flush=True)
        print(f"load average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
