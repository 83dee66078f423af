"""`ipens-trial` on a real LocalCluster (2 workers) running real ns-train ipens-lite on generated plants.

One trial, shared by the tests: three plants and one corrupt capture. While it runs, the worker of
plant `a` is killed once (it must be rerun) and that of plant `b` twice (past `retries = 1`: it
must land in failures.csv), then a second run finishes `b`, and a third one, with a changed
manifest, does no plant work at all.
"""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from ipens_plugin.formats.traits_csv import COLUMNS
from ipens_plugin.synth import generate_scene
from ipens_plugin.trial.config import load_trial_toml
from ipens_plugin.trial.manifest import read_manifest
from ipens_plugin.trial.plan import plan
from ipens_plugin.trial.summary import trait_groups, write_summary

BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow

# The trial's bookkeeping is under test, not the field: the shortest training that writes a checkpoint.
TRAIN_ARGS = ("--max-num-iterations 10 --pipeline.datamanager.train-num-rays-per-batch 512 "
              "--pipeline.model.mask-grid-resolution 16 --pipeline.rear-frame-check False")
METADATA = {"a": ("IR64", "1"), "b": ("IR64", "2"), "c": ("Nipponbare", "1"), "bad": ("Nipponbare", "2")}


def trial(*args, timeout=1800):
    return subprocess.run([str(BIN / "ipens-trial"), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def write_manifest(path: Path, plants=("a", "b", "c", "bad"), genotype_of_c="Nipponbare"):
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["plant_id", "data", "prompts", "masks_dir", "genotype", "replicate"])
        for plant in plants:
            genotype, replicate = METADATA[plant]
            genotype = genotype_of_c if plant == "c" else genotype
            if plant == "bad":
                writer.writerow([plant, "broken.mp4", "scenes/a/prompts.json", "", genotype, replicate])
            else:
                scene = f"scenes/{plant}"
                writer.writerow([plant, scene, f"{scene}/prompts.json", f"{scene}/gt/masks", genotype, replicate])


class WorkerKiller(threading.Thread):
    """Kills the worker process running a plant once its ns-train is set up, `times[plant]` times.

    (Not sooner: a worker killed in its first seconds, before its nanny has heard it started, is
    not restarted by Dask.)"""

    def __init__(self, output: Path, times: dict):
        super().__init__(daemon=True)
        self.output, self.times, self.killed, self.stop = output, times, [], threading.Event()

    def run(self):
        pending = {(plant, n) for plant, k in self.times.items() for n in range(1, k + 1)}
        while pending and not self.stop.is_set():
            for plant, n in sorted(pending):
                logs = list((self.output / "logs" / plant).glob(f"*-attempt-{n}.log"))
                text = logs[0].read_text() if logs else ""
                if "Saving config" in text:
                    pid = int(re.search(r"worker [^:]+:(\d+)", text).group(1))
                    os.kill(pid, signal.SIGKILL)
                    self.killed.append((plant, n, pid))
                    pending.discard((plant, n))
            time.sleep(0.2)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("trial")
    for seed, plant in enumerate(("a", "b", "c"), start=3):
        generate_scene(root / "scenes" / plant, "wheat", seed=seed, frames=8, width=128, height=96)
    (root / "broken.mp4").write_bytes(np.random.default_rng(0).bytes(4096))
    write_manifest(root / "plants.csv")
    (root / "trial.toml").write_text(
        'manifest = "plants.csv"\noutput = "OUT"\nretries = 1\n'
        f'[steps]\ntrain_args = "{TRAIN_ARGS}"\n'
        '[resources]\ncpus = 1\n'
        '[cluster]\nworkers = 2\ndashboard_address = ":0"\n'
    )
    out = root / "OUT"
    killer = WorkerKiller(out, {"a": 1, "b": 2})
    killer.start()
    first = trial("run", root / "trial.toml", "--quiet")
    killer.stop.set()
    snapshot_first = {p: (out / "plants" / p / "DONE.json").read_text() for p in ("a", "c") if (out / "plants" / p).exists()}
    failures_first = list(csv.DictReader(open(out / "failures.csv")))
    hidden_after_first = sorted(p.name for p in (out / "plants").iterdir() if p.name.startswith("."))
    second = trial("run", root / "trial.toml", "--quiet")
    return {"root": root, "out": out, "first": first, "second": second, "killed": killer.killed,
            "done_first": snapshot_first, "failures_first": failures_first, "hidden_after_first": hidden_after_first}


def rows_of(path: Path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_first_run_completes_the_good_plants_and_reports_the_rest(runs):
    assert runs["first"].returncode == 1, runs["first"].stderr[-3000:]
    assert sorted(runs["done_first"]) == ["a", "c"], runs["first"].stderr[-3000:]
    failed = {row["plant_id"]: row for row in runs["failures_first"]}
    assert sorted(failed) == ["b", "bad"]
    assert "gave up after 2 attempts" in failed["b"]["error"] and failed["b"]["attempts"] == "2"
    # the corrupt capture fails alone, at its first step, with the reason from ipens-rig
    assert failed["bad"]["attempts"] == "1" and failed["bad"]["error"].startswith("rig failed")
    assert Path(failed["bad"]["log"]).is_file() and "ipens-rig" in Path(failed["bad"]["log"]).read_text()


def test_a_killed_worker_has_its_plant_rerun_and_no_half_folder_promoted(runs):
    out = runs["out"]
    assert [k[:2] for k in runs["killed"] if k[0] == "a"] == [("a", 1)]
    logs = sorted((out / "logs" / "a").glob("*-attempt-*.log"))
    assert len(logs) == 2
    first, second = (log.read_text() for log in logs)
    pids = [re.search(r"worker [^:]+:(\d+)", text).group(1) for text in (first, second)]
    assert pids[0] != pids[1]  # rerun by another worker process
    assert "# done" not in first and "# done" in second
    plant = out / "plants" / "a"
    done = json.loads((plant / "DONE.json").read_text())
    assert set(done["step_seconds"]) == {"check", "train", "export", "traits"}
    assert done["ipens_version"] and done["metadata"] == {"genotype": "IR64", "replicate": "1"}
    assert (plant / "organs" / "instances.ply").is_file() and (plant / "runs" / "field" / "ipens-lite" / "final" / "config.yml").is_file()
    assert (plant / "log.txt").read_text().startswith(second.split("\n# done")[0])
    # the killed attempts' temporary folders stay hidden, and the next run clears them
    assert runs["hidden_after_first"] and all(name.endswith(".tmp") for name in runs["hidden_after_first"])
    assert not [p for p in (out / "plants").iterdir() if p.name.startswith(".")]


def test_a_second_run_finishes_the_exhausted_plant_and_skips_the_done_ones(runs):
    out = runs["out"]
    second = runs["second"]
    assert second.returncode == 1 and "2 done already, 2 to run" in second.stderr
    assert {p: (out / "plants" / p / "DONE.json").read_text() for p in ("a", "c")} == runs["done_first"]
    assert (out / "plants" / "b" / "DONE.json").is_file()
    assert [row["plant_id"] for row in rows_of(out / "failures.csv")] == ["bad"]
    events = [json.loads(line) for line in (out / "progress.jsonl").read_text().splitlines()]
    runs_started = [e for e in events if e["event"] == "run"]
    assert len(runs_started) == 2 and runs_started[1]["cleared"] >= 1
    assert {e["plant_id"] for e in events if e["event"] == "done"} == {"a", "b", "c"}


def test_every_organ_row_carries_its_plants_metadata(runs):
    out = runs["out"]
    rows = rows_of(out / "trial_traits.csv")
    assert list(rows[0]) == ["plant_id", "genotype", "replicate", *COLUMNS]
    for plant in ("a", "b", "c"):
        organs = rows_of(out / "plants" / plant / "traits.csv")
        mine = [r for r in rows if r["plant_id"] == plant]
        assert len(mine) == len(organs) > 0
        assert all((r["genotype"], r["replicate"]) == METADATA[plant] for r in mine)
        assert [r["id"] for r in mine] == [o["id"] for o in organs] and {r["units"] for r in mine} == {"cm"}
    table = pq.read_table(out / "trial_traits.parquet")
    assert table.column_names == list(rows[0]) and table.num_rows == len(rows)
    assert table.column("plant_id").to_pylist() == [r["plant_id"] for r in rows]
    assert str(table.schema.field("volume").type) == "double" and str(table.schema.field("id").type) == "int64"
    picture = np.asarray(Image.open(out / "trial_summary.png"))
    assert picture.ndim == 3 and picture.shape[0] > 100


def test_a_run_with_nothing_to_do_starts_no_cluster_and_takes_new_metadata(runs):
    root, out = runs["root"], runs["out"]
    write_manifest(root / "plants.csv", plants=("a", "b", "c"), genotype_of_c="Kasalath")
    before = {p: (out / "plants" / p / "DONE.json").read_text() for p in ("a", "b", "c")}
    third = trial("run", root / "trial.toml", "--quiet")
    assert third.returncode == 0, third.stderr[-2000:]
    assert "3 done already, 0 to run" in third.stderr and "dashboard" not in third.stderr
    assert {p: (out / "plants" / p / "DONE.json").read_text() for p in ("a", "b", "c")} == before
    rows = rows_of(out / "trial_traits.csv")
    assert {r["genotype"] for r in rows if r["plant_id"] == "c"} == {"Kasalath"}
    assert rows_of(out / "failures.csv") == []
    status = trial("status", out)
    assert status.returncode == 0 and status.stdout.startswith("3 plants: 3 done, 0 failed, 0 not done")


def test_a_changed_setting_redoes_only_the_plants_it_affects(runs):
    root, out = runs["root"], runs["out"]
    config = load_trial_toml(root / "trial.toml")
    plants = read_manifest(config.manifest, False).plants
    states = lambda cfg, ps: {s.plant.plant_id: s.state for s in plan(ps, cfg.steps, out)}  # noqa: E731
    assert states(config, plants) == {"a": "done", "b": "done", "c": "done"}
    prompts = root / "scenes" / "b" / "prompts.json"
    original = prompts.read_text()
    try:
        prompts.write_text(json.dumps({**json.loads(original), "version": 1}, indent=1))
        assert states(config, plants) == {"a": "done", "b": "stale", "c": "done"}
    finally:
        prompts.write_text(original)
    config.cluster.workers, config.resources.cpus, config.retries = 7, 4, 9
    assert set(states(config, plants).values()) == {"done"}
    config.steps.export_args = "--refine-min-gain 0.3"
    assert set(states(config, plants).values()) == {"stale"}


def test_one_and_gather_work_from_the_plant_folders(runs):
    root, out = runs["root"], runs["out"]
    (out / "trial_traits.csv").unlink()
    one = trial("one", root / "trial.toml", "c")
    assert one.returncode == 0 and "done already" in one.stderr
    unknown = trial("one", root / "trial.toml", "nope")
    assert unknown.returncode == 2 and "'nope' is not in" in unknown.stderr.strip().splitlines()[-1]
    gather = trial("gather", out)
    assert gather.returncode == 0
    assert {r["plant_id"] for r in rows_of(out / "trial_traits.csv")} == {"a", "b", "c"}


def test_a_bad_manifest_fails_before_any_work_in_one_line(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "plants.csv").write_text("plant_id,data,prompts\nplant 1,d,\nx,d,\nx,missing,\n")
    result = trial("run", "--manifest", tmp_path / "plants.csv", "--output", tmp_path / "OUT")
    assert result.returncode == 2 and not (tmp_path / "OUT").exists()
    line = result.stderr.strip()
    assert "\n" not in line and line.startswith("ipens-trial: error: manifest")
    assert "'plant 1'" in line and "repeats line 3" in line and "missing not found" in line and "autoprompt_model" in line


def test_the_summary_compares_groups_per_organ_and_trait(tmp_path):
    rows = [{"label": "leaf", "area": 3.0, "length": 10.0, "genotype": "IR64", "units": "cm"},
            {"label": "leaf", "area": 5.0, "length": None, "genotype": "Kasalath", "units": "cm"},
            {"label": "grain", "volume": 0.02, "genotype": "IR64", "units": "cm"}]
    groups = trait_groups(rows, "genotype")
    assert groups == {("grain", "volume"): {"IR64": [0.02]}, ("leaf", "area"): {"IR64": [3.0], "Kasalath": [5.0]},
                      ("leaf", "length"): {"IR64": [10.0]}}
    assert write_summary(tmp_path / "s.png", rows, "genotype") == 3
    assert write_summary(tmp_path / "empty.png", [], None) == 0 and (tmp_path / "empty.png").stat().st_size > 0
