"""One plant, as a worker (or `ipens-trial one`) runs it: every step a subprocess, the folder renamed into place at the end.

The steps are the commands a user runs by hand (one `ns-train` per process, as nerfstudio's
maintainers advise), so a plant's log reads like a shell session. The plant is built in a temporary
folder beside its final one (`atomic_directory`): a killed or failed attempt never leaves a folder
with a DONE.json. A step killed by a signal (out of memory, a node going away) raises, so Dask
retries the plant; a step that fails on its own (bad data) is returned as a failure, not retried.

Every attempt opens its own log first thing, so the logs count the attempts that really started.
The retry limit is kept here, on that count: Dask charges a lost worker to every plant assigned to
it, also those only waiting there for a free slot, which never ran (see `ipens_plugin.trial.cluster`).
"""

from __future__ import annotations

import ctypes
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Deque, Dict, Sequence

from ipens_plugin.runtime import OPENMP_SPIN_COUNT
from ipens_plugin.formats.atomic import atomic_directory, atomic_write_text
from ipens_plugin.trial.config import PlantSteps
from ipens_plugin.trial.manifest import Plant
from ipens_plugin.trial.plan import DONE_FILE, PLANTS_DIR, read_done

LOGS_DIR = "logs"
_PR_SET_PDEATHSIG = 1


class StepKilled(RuntimeError):
    """A step ended by a signal: the plant is worth another attempt (Dask `retries`)."""


class StepFailed(RuntimeError):
    """A step exited with an error of its own: the plant's data or settings are at fault."""

    def __init__(self, message: str, output: str = "") -> None:
        super().__init__(message)
        self.output = output


@dataclass
class PlantJob:
    """Everything a worker needs for one plant (pickled to it)."""

    plant: Plant
    steps: PlantSteps
    config_hash: str
    output: Path
    run_id: str
    cpus: int = 2
    retries: int = 2
    """Attempts beyond the first that this run may make (a worker died, a step was killed)."""


@dataclass
class PlantResult:
    plant_id: str
    ok: bool
    error: str
    log: str
    step_seconds: Dict[str, float] = field(default_factory=dict)
    started: float = 0.0
    """Wall clock (time.time()) when the worker began the plant, and when it finished: for overhead figures."""
    finished: float = 0.0
    worker: str = ""


def _command(name: str) -> str:
    """An IPENS or nerfstudio command of this Python's environment (the worker's), else from PATH."""
    beside = Path(sys.executable).parent / name
    return str(beside) if beside.exists() else (shutil.which(name) or name)


def _die_with_parent() -> None:
    """Runs in the child before exec: the step dies with the worker (Linux), so a killed worker leaves no orphan."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def _run_step(name: str, args: Sequence[str], cwd: Path, log, env: Dict[str, str]) -> str:
    """Run one step with its output appended to the log; returns its stdout+stderr tail."""
    log.write(f"\n$ {shlex.join(args)}\n")
    log.flush()
    with subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                          preexec_fn=_die_with_parent) as proc:
        lines: Deque[str] = deque(maxlen=40)
        assert proc.stdout is not None
        for line in proc.stdout:
            log.write(line)
            lines.append(line)
        code = proc.wait()
    log.flush()
    tail = "".join(lines)
    if code < 0:
        raise StepKilled(f"{name} was killed by signal {-code}")
    if code != 0:
        last = [ln.strip() for ln in lines if ln.strip()]
        raise StepFailed(f"{name} failed (exit {code}): {last[-1] if last else 'no output'}", tail)
    return tail


def _check_problems(output: str) -> str:
    """The errors of `ipens-check --json` as one line."""
    try:
        report = json.loads(output.strip().splitlines()[-1])
        errors = [f"{p['where']}: {p['message']}" for p in report["problems"] if p["severity"] == "error"]
    except (ValueError, KeyError, IndexError, TypeError):
        return output.strip().splitlines()[-1] if output.strip() else "no output"
    return "; ".join(errors) or "failed"


def _plant_steps(job: PlantJob, work: Path, log, env: Dict[str, str], times: Dict[str, float]) -> None:
    """The pipeline of docs/scale-out.md, one subprocess per step, every output inside `work`."""
    plant, steps = job.plant, job.steps

    def step(name: str, args: Sequence[str]) -> str:
        t = time.perf_counter()
        try:
            return _run_step(name, args, work, log, env)
        finally:
            times[name] = round(time.perf_counter() - t, 3)

    if steps.test_command is not None:
        step("test_command", [a.format(plant_id=plant.plant_id, data=plant.data) for a in shlex.split(steps.test_command)])
        return
    data = Path(plant.data)
    if not (data / "transforms.json").is_file():
        step("rig", [_command("ipens-rig"), "process", str(data), "data", *shlex.split(steps.rig_args)])
        data = Path("data")
    check = [_command("ipens-check"), str(data), "--json"]
    check += ["--prompts", str(plant.prompts)] if plant.prompts is not None else []
    check += ["--masks-dir", str(plant.masks_dir)] if plant.masks_dir is not None else []
    try:
        step("check", check)
    except StepFailed as err:
        raise StepFailed(f"check failed: {_check_problems(err.output)}", err.output) from err
    prompts = plant.prompts
    if prompts is None:
        step("autoprompt", [_command("ipens-autoprompt"), str(data), "--model", str(steps.autoprompt_model),
                            "--output", "prompts.json", *shlex.split(steps.autoprompt_args)])
        prompts = Path("prompts.json")
    train = [_command("ns-train"), steps.method, "--data", str(data), "--output-dir", "runs",
             "--experiment-name", "field", "--timestamp", "final", "--vis", "tensorboard",
             "--pipeline.prompts", str(prompts)]
    if plant.masks_dir is not None:
        train += ["--pipeline.segmenter", "masks", "--pipeline.masks-dir", str(plant.masks_dir)]
    step("train", train + shlex.split(steps.train_args))
    config = Path("runs") / "field" / steps.method / "final" / "config.yml"
    step("export", [_command("ns-export"), "ipens-instances", "--load-config", str(config), "--output-dir", "organs",
                    *shlex.split(steps.export_args)])
    step("traits", [_command("ipens-traits"), str(Path("organs") / "instances.ply"), "--output", "traits.csv", "--quiet"])


def attempt_log_path(output: Path, plant_id: str, run_id: str, attempt: int) -> Path:
    """The log of a plant's attempt `attempt` (from 1) in run `run_id`."""
    folder = Path(output) / LOGS_DIR / plant_id
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{run_id}-attempt-{attempt}.log"


def attempts_made(output: Path, plant_id: str, run_id: str) -> int:
    return len(list((Path(output) / LOGS_DIR / plant_id).glob(f"{run_id}-attempt-*.log")))


def run_plant(job: PlantJob) -> PlantResult:
    """Run one plant's steps into a temporary folder and rename it to plants/<plant_id> when all succeeded."""
    started = time.time()
    plant_id = job.plant.plant_id
    worker = f"{socket.gethostname()}:{os.getpid()}"
    final = Path(job.output) / PLANTS_DIR / plant_id
    done = read_done(final)
    if done is not None and done.get("config_hash") == job.config_hash:  # e.g. an `ipens-trial one` job got there first
        return PlantResult(plant_id, True, "", str(final / "log.txt"), done["step_seconds"], started, time.time(), worker)
    made = attempts_made(job.output, plant_id, job.run_id)
    if made > job.retries:
        last = attempt_log_path(job.output, plant_id, job.run_id, made)
        return PlantResult(plant_id, False, f"gave up after {made} attempts: each ended with its worker lost or a step "
                           "killed by a signal (out of memory?)", str(last), {}, started, time.time(), worker)
    log_path = attempt_log_path(job.output, plant_id, job.run_id, made + 1)
    env = dict(os.environ, OMP_NUM_THREADS=str(job.cpus), MKL_NUM_THREADS=str(job.cpus), PYTHONUNBUFFERED="1")
    env.setdefault("GOMP_SPINCOUNT", OPENMP_SPIN_COUNT)  # workers share a node: see ipens_plugin/runtime.py
    times: Dict[str, float] = {}
    with open(log_path, "w") as log:
        log.write(f"# plant {plant_id}, worker {worker}, config {job.config_hash}, run {job.run_id}\n")
        log.flush()
        try:
            with atomic_directory(final) as work:
                _plant_steps(job, work, log, env, times)
                if not (work / "traits.csv").is_file():
                    raise StepFailed("the steps wrote no traits.csv")
                shutil.copyfile(log_path, work / "log.txt")
                done = {"plant_id": plant_id, "ipens_version": version("ipens"), "config_hash": job.config_hash,
                        "step_seconds": times, "worker": worker, "run_id": job.run_id,
                        "started": started, "finished": time.time(), "metadata": job.plant.metadata}
                atomic_write_text(work / DONE_FILE, json.dumps(done, indent=2) + "\n")
        except StepFailed as err:
            log.write(f"\n# failed: {err}\n")
            return PlantResult(plant_id, False, str(err), str(log_path), times, started, time.time(), worker)
        log.write(f"\n# done in {time.time() - started:.1f} s\n")
    return PlantResult(plant_id, True, "", str(final / "log.txt"), times, started, time.time(), worker)
