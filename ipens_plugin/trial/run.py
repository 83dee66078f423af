"""`ipens-trial run`: plan, submit the plants that are not done, follow them as they complete, write the tables.

The client holds one small future per pending plant and nothing else (results are a few numbers),
so its memory does not grow with the trial. Progress goes to a tqdm bar over `as_completed` and,
one JSON object a line, to progress.jsonl. Ctrl-C cancels what runs; done plants stay done and the
same command resumes.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence, TextIO, Tuple

from distributed import as_completed
from tqdm import tqdm

from ipens_plugin.trial.cluster import plant_resources, trial_client
from ipens_plugin.trial.config import TrialConfig, TrialConfigError
from ipens_plugin.trial.manifest import Manifest, read_manifest
from ipens_plugin.trial.plan import PLANTS_DIR, PlantState, plan
from ipens_plugin.trial.plant import PlantJob, PlantResult, StepFailed, attempts_made, run_plant
from ipens_plugin.trial.summary import write_summary
from ipens_plugin.trial.tables import (current_plants, group_column, read_failures, read_snapshot, write_failures,
                                      write_snapshot, write_trait_tables)

PROGRESS = "progress.jsonl"
SUMMARY = "trial_summary.png"
_LOCK = ".ipens-trial.lock"
_TOPIC = "ipens-trial"


def planned(config: TrialConfig) -> Tuple[Manifest, List[PlantState]]:
    """The manifest read and checked, and every plant's state under `config`."""
    if config.manifest is None or config.output is None:
        raise TrialConfigError("name the manifest and the output folder (in TRIAL.toml, or --manifest and --output)")
    if config.resources.cpus < 1 or config.resources.gpus < 0 or config.retries < 0:
        raise TrialConfigError("resources.cpus must be >= 1, resources.gpus and retries >= 0")
    manifest = read_manifest(config.manifest, config.steps.autoprompt_model is not None)
    if config.steps.autoprompt_model is not None and not config.steps.autoprompt_model.is_file():
        raise TrialConfigError(f"steps.autoprompt_model {config.steps.autoprompt_model} not found")
    return manifest, plan(manifest.plants, config.steps, config.output)


def _event(stream: TextIO, event: str, **fields: object) -> None:
    stream.write(json.dumps({"time": round(time.time(), 3), "event": event, **fields}) + "\n")
    stream.flush()


class _Lock:
    """One `ipens-trial run` per output folder at a time (it clears leftovers of killed attempts)."""

    def __init__(self, output: Path) -> None:
        self.path = output / _LOCK

    def __enter__(self) -> "_Lock":
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pid = self.path.read_text().strip()
            if pid.isdigit() and Path(f"/proc/{pid}").exists():
                raise TrialConfigError(f"another ipens-trial run (pid {pid}) is writing {self.path.parent}") from None
            self.path.unlink()
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        return self

    def __exit__(self, *exc: object) -> None:
        self.path.unlink(missing_ok=True)


def _clear_leftovers(output: Path) -> int:
    """Remove the temporary folders of attempts that were killed before they could clean up."""
    leftovers = [p for p in (output / PLANTS_DIR).glob(".*.tmp") if p.is_dir()] if (output / PLANTS_DIR).is_dir() else []
    for path in leftovers:
        shutil.rmtree(path, ignore_errors=True)
    return len(leftovers)


def finish_tables(output: Path) -> int:
    """trial_traits.csv/.parquet and trial_summary.png from the plant folders; returns the organ rows."""
    snapshot = read_snapshot(output)
    rows = write_trait_tables(output, snapshot)
    write_summary(output / SUMMARY, rows, group_column(snapshot))
    return len(rows)


def _failure(plant_id: str, output: Path, run_id: str, error: str, log: str) -> Dict[str, object]:
    return {"plant_id": plant_id, "attempts": attempts_made(output, plant_id, run_id), "error": error, "log": log}


def run_trial(config: TrialConfig, progress: bool = True) -> int:
    """Run every plant that is not done; returns 0 when all are done, 1 when some failed, 130 when interrupted."""
    manifest, states = planned(config)
    output = Path(config.output).resolve()
    output.mkdir(parents=True, exist_ok=True)
    with _Lock(output), open(output / PROGRESS, "a") as events:
        run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        write_snapshot(output, config, states, manifest.metadata_columns)
        cleared = _clear_leftovers(output)
        todo = [s for s in states if s.state != "done"]
        skipped = len(states) - len(todo)
        _event(events, "run", run_id=run_id, plants=len(states), todo=len(todo), skipped=skipped, cleared=cleared)
        print(f"ipens-trial: {len(states)} plants: {skipped} done already, {len(todo)} to run"
              + (f" ({sum(s.state == 'stale' for s in todo)} with changed settings)" if todo else ""), file=sys.stderr)
        failures: List[Dict[str, object]] = []
        interrupted = False
        if todo:
            failures, interrupted = _run_plants(config, todo, output, run_id, events, skipped, progress)
        write_failures(output, failures)
        n_rows = finish_tables(output)
        n_done = len(current_plants(output, read_snapshot(output)))
        _event(events, "interrupted" if interrupted else "finished", run_id=run_id, done=n_done, failed=len(failures),
               organ_rows=n_rows)
    print(f"ipens-trial: {n_done} of {len(states)} plants done, {len(failures)} failed, "
          f"{n_rows} organ rows in {output / 'trial_traits.csv'}", file=sys.stderr)
    if interrupted:
        print("ipens-trial: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 1 if failures else 0


def _run_plants(config: TrialConfig, todo: Sequence[PlantState], output: Path, run_id: str, events: TextIO,
                skipped: int, progress: bool) -> Tuple[List[Dict[str, object]], bool]:
    """Submit `todo` and follow it; returns (failures, interrupted)."""
    failures: List[Dict[str, object]] = []
    done = 0
    with trial_client(config.cluster, config.resources, config.retries, len(todo), output / "dask-logs") as client:
        print(f"ipens-trial: Dask dashboard at {client.dashboard_link}", file=sys.stderr)
        _event(events, "cluster", dashboard=client.dashboard_link, scheduler=client.scheduler.address)
        futures = {}
        for state in todo:
            job = PlantJob(state.plant, config.steps, state.config_hash, output, run_id, config.resources.cpus,
                           config.retries)
            future = client.submit(_plant_task, job, key=f"plant-{state.plant.plant_id}-{run_id}", pure=False,
                                   resources=plant_resources(config.resources), retries=config.retries)
            futures[future.key] = (future, state.plant.plant_id)
        key_to_plant = {key: plant_id for key, (_, plant_id) in futures.items()}
        running: Dict[str, str] = {}  # plant_id -> worker, from the workers' "started" events

        def started(event: Tuple[float, Dict[str, str]]) -> None:
            message = event[1]
            if message.get("run_id") == run_id:
                running[message["plant_id"]] = message["worker"]
                _event(events, "running", plant_id=message["plant_id"], worker=message["worker"])

        client.subscribe_topic(_TOPIC, started)
        bar = tqdm(total=len(todo), desc="plants", unit="plant", disable=not progress, dynamic_ncols=True)
        completed = as_completed([f for f, _ in futures.values()])

        def show() -> None:
            bar.set_postfix_str(f"done {done} running {len(running)} failed {len(failures)} skipped {skipped}"
                                f" | {' '.join(sorted(running)[:6])}")

        try:
            while not completed.is_empty() or completed.has_ready():
                if not completed.has_ready():
                    show()
                    time.sleep(0.5)
                    continue
                future = next(completed)
                plant_id = key_to_plant[future.key]
                running.pop(plant_id, None)
                try:
                    result: PlantResult = future.result()
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as err:  # a worker lost past Dask's allowed-failures, or a bug
                    error = f"{type(err).__name__}: {err}"
                    logs = sorted((output / "logs" / plant_id).glob(f"{run_id}-attempt-*.log"))
                    result = PlantResult(plant_id, False, error, str(logs[-1]) if logs else "")
                # Released at once: a result still wanted when its worker dies would be recomputed (the plant rerun).
                del futures[future.key]
                future.release()
                if result.ok:
                    done += 1
                    _event(events, "done", plant_id=plant_id, worker=result.worker, step_seconds=result.step_seconds,
                           started=result.started, finished=result.finished)
                else:
                    failures.append(_failure(plant_id, output, run_id, result.error, result.log))
                    _event(events, "failed", plant_id=plant_id, error=result.error, log=result.log)
                    bar.write(f"ipens-trial: {plant_id} failed: {result.error} (log: {result.log})")
                show()
                bar.update(1)
        except KeyboardInterrupt:
            bar.close()
            client.cancel([f for f, _ in futures.values()], force=True)
            return failures, True
        bar.close()
    return failures, False


def _plant_task(job: PlantJob) -> PlantResult:
    """What a worker runs: tell the client the plant started (the bar's "running"), then run it."""
    from distributed import get_worker

    worker = get_worker()
    worker.log_event(_TOPIC, {"run_id": job.run_id, "plant_id": job.plant.plant_id, "worker": worker.address})
    return run_plant(job)


def run_one(config: TrialConfig, plant_id: str) -> PlantResult:
    """One plant exactly as a worker runs it (for SLURM job arrays, Snakemake, Nextflow); `gather` collects it."""
    manifest, states = planned(config)
    state = next((s for s in states if s.plant.plant_id == plant_id), None)
    if state is None:
        raise TrialConfigError(f"plant {plant_id!r} is not in {config.manifest}")
    output = Path(config.output).resolve()
    output.mkdir(parents=True, exist_ok=True)
    write_snapshot(output, config, states, manifest.metadata_columns)
    if state.state == "done":
        print(f"ipens-trial: {plant_id} is done already", file=sys.stderr)
        return PlantResult(plant_id, True, "", str(output / PLANTS_DIR / plant_id / "log.txt"))
    run_id = f"one-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    result = run_plant(PlantJob(state.plant, config.steps, state.config_hash, output, run_id, config.resources.cpus, 0))
    if not result.ok:
        raise StepFailed(f"{plant_id}: {result.error} (log: {result.log})")
    return result


def status_lines(output: Path) -> List[str]:
    """`ipens-trial status`: counts per state, the failures with their errors, what runs now."""
    snapshot = read_snapshot(output)
    done = {p["plant_id"] for p in current_plants(output, snapshot)}
    failures = {f["plant_id"]: f for f in read_failures(output) if f["plant_id"] not in done}
    plants = [p["plant_id"] for p in snapshot["plants"]]
    waiting = [p for p in plants if p not in done and p not in failures]
    lock = Path(output) / _LOCK
    lines = [f"{len(plants)} plants: {len(done)} done, {len(failures)} failed, {len(waiting)} not done"
             + (f" (a run is in progress, pid {lock.read_text().strip()})" if lock.exists() else "")]
    lines += [f"failed {pid}: {f['error']} (attempts {f['attempts']}, log {f['log']})" for pid, f in failures.items()]
    if waiting:
        lines.append("not done: " + " ".join(waiting[:20]) + (" ..." if len(waiting) > 20 else ""))
    return lines
