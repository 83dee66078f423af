"""What Dask costs a trial: scheduling overhead per plant, 4 plants on 2 workers against one after another, client memory.

  .venv/bin/python benchmarks/bench_trial.py [--steps 30] [--rows 400]

1. Four generated wheat plants (real ipens-check, ns-train ipens-lite, ns-export, ipens-traits) on an
   embedded LocalCluster of 2 workers. Per plant, the overhead is what the plant's slot spent on
   anything but its own steps: the wait between the slot freeing (or the cluster being up) and the
   plant starting, plus the worker-side time around the steps (temporary folder, log, DONE.json).
   It is printed against the plant's step times (target: <= 2 %), with the one-off cluster start.
2. The same four plants one after another with `ipens-trial one` (no Dask at all), same machine, same
   run: the ratio of the two wall times.
3. Peak RSS of the `ipens-trial run` process itself (client and scheduler; workers are other
   processes) for 4 and for `--rows` manifest rows of the tests' instant step (`steps.test_command`).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Tuple

BIN = Path(sys.executable).parent
FAKE_TRAITS = "id,label,n_points,units,volume,area,length,width\n1,leaf,100,cm,,3.5,10,0.5\n"


def _write_trial(root: Path, plants: List[Tuple[str, str]], output: str, extra_steps: str = "", workers: int = 2,
                 cpus: int = 1, train_args: str = "") -> Path:
    with open(root / f"{output}.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["plant_id", "data", "prompts", "masks_dir", "genotype"])
        for i, (plant_id, scene) in enumerate(plants):
            masks = f"{scene}/gt/masks" if (root / scene / "gt" / "masks").is_dir() else ""
            writer.writerow([plant_id, scene, f"{scene}/prompts.json", masks, f"g{i % 3}"])
    toml = root / f"{output}.toml"
    toml.write_text(f'manifest = "{output}.csv"\noutput = "{output}"\n[steps]\ntrain_args = "{train_args}"\n{extra_steps}'
                    f'[resources]\ncpus = {cpus}\n[cluster]\nworkers = {workers}\ndashboard_address = ":0"\n')
    return toml


def _run(args: List[str]) -> float:
    start = time.perf_counter()
    result = subprocess.run([str(BIN / "ipens-trial"), *args], capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"ipens-trial {' '.join(args)} failed:\n{result.stderr[-3000:]}")
    return time.perf_counter() - start


def _overheads(output: Path) -> Tuple[List[Tuple[str, float, float]], float]:
    """[(plant, overhead s, step s)] from progress.jsonl, and the cluster start (s)."""
    events = [json.loads(line) for line in (output / "progress.jsonl").read_text().splitlines()]
    run = next(e for e in events if e["event"] == "run")
    ready = next(e for e in events if e["event"] == "cluster")["time"]
    per_worker: Dict[str, List[dict]] = defaultdict(list)
    for e in events:
        if e["event"] == "done":
            per_worker[e["worker"]].append(e)
    rows = []
    for done in per_worker.values():
        free = ready
        for e in sorted(done, key=lambda e: e["started"]):
            steps = sum(e["step_seconds"].values())
            rows.append((e["plant_id"], (e["started"] - free) + (e["finished"] - e["started"] - steps), steps))
            free = e["finished"]
    return sorted(rows), ready - run["time"]


def _peak_rss_mib(args: List[str]) -> float:
    """VmHWM of the ipens-trial process, read until it exits."""
    proc = subprocess.Popen([str(BIN / "ipens-trial"), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = 0
    while proc.poll() is None:
        try:
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]))
        except FileNotFoundError:
            break
        time.sleep(0.05)
    if proc.wait() != 0:
        sys.exit(f"ipens-trial {' '.join(args)} failed:\n{proc.stderr.read()[-3000:]}")
    return peak / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="ns-train iterations per plant")
    parser.add_argument("--rows", type=int, default=400, help="manifest rows of the memory figure")
    parser.add_argument("--parts", nargs="+", choices=("plants", "memory"), default=["plants", "memory"],
                        help="plants: figures 1 and 2 (real plants, minutes); memory: figure 3 (instant steps)")
    args = parser.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # figures as they come, also into a file
    from ipens_plugin.synth import generate_scene

    train_args = f"--max-num-iterations {args.steps} --pipeline.model.mask-grid-resolution 16 --pipeline.rear-frame-check False"
    with tempfile.TemporaryDirectory(prefix="bench_trial_") as tmp:
        root = Path(tmp)
        plants = []
        for seed in range(3, 7):
            generate_scene(root / f"scene{seed}", "wheat", seed=seed, frames=8, width=128, height=96)
            plants.append((f"plant{seed}", f"scene{seed}"))
        if "plants" in args.parts:
            _plant_figures(root, plants, args.steps, train_args)
        if "memory" in args.parts:
            _memory_figures(root, args.rows)


def _plant_figures(root: Path, plants: List[Tuple[str, str]], steps: int, train_args: str) -> None:
    """Figures 1 and 2: scheduling overhead per plant, and 2 workers against one plant after another."""
    toml = _write_trial(root, plants, "parallel", train_args=train_args)
    wall_parallel = _run(["run", str(toml), "--quiet"])
    rows, cluster_start = _overheads(root / "parallel")
    print(f"4 plants, LocalCluster of 2 workers (1 CPU each), {steps} ns-train steps: {wall_parallel:.1f} s wall, "
          f"cluster start {cluster_start:.1f} s")
    for plant, overhead, step_s in rows:
        print(f"  {plant}: steps {step_s:6.1f} s, scheduling overhead {overhead:5.2f} s = {100 * overhead / step_s:4.1f} %")
    total_overhead, total_steps = sum(r[1] for r in rows), sum(r[2] for r in rows)
    print(f"  all plants: overhead {total_overhead:.2f} s over {total_steps:.1f} s of steps = "
          f"{100 * total_overhead / total_steps:.2f} % (target <= 2 %)")

    toml = _write_trial(root, plants, "sequential", train_args=train_args, cpus=2, workers=1)
    wall_sequential = sum(_run(["one", str(toml), plant]) for plant, _ in plants)
    print(f"the same 4 plants one after another (`ipens-trial one`, 2 threads each): {wall_sequential:.1f} s; "
          f"sequential / parallel = {wall_sequential / wall_parallel:.2f}")


def _memory_figures(root: Path, rows: int) -> None:
    """Figure 3: peak RSS of ipens-trial for 4 and `rows` manifest rows of an instant step."""
    (root / "fake.csv").write_text(FAKE_TRAITS)
    fake = f'test_command = "cp {root / "fake.csv"} traits.csv"\n'
    for n in (4, rows):
        toml = _write_trial(root, [(f"p{i:04d}", "scene3") for i in range(n)], f"fake{n}", extra_steps=fake)
        start = time.perf_counter()
        peak = _peak_rss_mib(["run", str(toml), "--quiet"])
        print(f"{n:4d} manifest rows of an instant step: peak RSS of ipens-trial {peak:.0f} MiB "
              f"({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
