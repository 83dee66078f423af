"""The trial config: what every plant runs, on which cluster, with what resources (TRIAL.toml or flags).

A TOML file gives the defaults and every flag overrides it, so `ipens-trial run TRIAL.toml` and
`ipens-trial run --manifest plants.csv --output TRIAL_OUT` are the same command. Only `steps` (and
each plant's own row) decide what a plant's outputs are; `cluster`, `resources` and `retries` decide
where and how often it runs, so changing them redoes nothing (see `ipens_plugin.trial.plan`).
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Type, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

Config = TypeVar("Config")


class TrialConfigError(ValueError):
    """A trial config, manifest or output folder the user must fix."""


@dataclass
class PlantSteps:
    """The commands every plant runs, and their extra arguments (shell-quoted strings)."""

    method: Literal["ipens-lite", "ipens"] = "ipens-lite"
    """`ipens-lite` on CPU nodes, `ipens` (the paper's settings) on GPU nodes."""
    train_args: str = ""
    """Extra `ns-train` arguments, e.g. "--max-num-iterations 10000" or "--machine.device-type cuda"."""
    export_args: str = ""
    """Extra `ns-export ipens-instances` arguments, e.g. "--refine-min-gain 0.3"."""
    rig_args: str = ""
    """Extra `ipens-rig process` arguments for rows whose data is a capture, e.g. "--orbit-radius 50 --units cm"."""
    autoprompt_model: Optional[Path] = None
    """YOLOv11-seg ONNX model for `ipens-autoprompt`, used for rows with an empty `prompts` cell."""
    autoprompt_args: str = "--frames 0"
    """Extra `ipens-autoprompt` arguments (key frames, class names, thresholds)."""
    test_command: Optional[str] = None
    """For tests and benchmarks only: one command (shell-quoted; `{plant_id}` and `{data}` filled in) run in
    the plant's folder instead of every step above; it must write traits.csv there."""


@dataclass
class PlantResources:
    """What one plant holds while it runs (Dask worker resources `CPU` and `GPU`)."""

    cpus: int = 2
    """CPU cores per plant: one local worker per `cpus` cores; torch in the steps uses this many threads."""
    gpus: int = 0
    """GPUs per plant (1 for the `ipens` preset on GPU nodes); workers then declare `GPU=1`."""


@dataclass
class ClusterConfig:
    """Where plants run: an embedded LocalCluster, an HPC scheduler through dask-jobqueue, or a running scheduler."""

    kind: Literal["local", "slurm", "pbs", "htcondor", "address"] = "local"
    address: Optional[str] = None
    """Scheduler address for `kind = "address"` (its workers need `--resources "CPU=N"`, see docs/scale-out.md)."""
    workers: Optional[int] = None
    """local: worker processes (default: usable cores // resources.cpus). jobqueue: most jobs submitted at once
    (default: one per pending plant slot, at most 100)."""
    dashboard_address: str = "127.0.0.1:8787"
    """Where the Dask dashboard listens (another port is taken if this one is busy; ":0" for any)."""
    host: str = "127.0.0.1"
    """local: the interface the scheduler and workers listen on (127.0.0.1 keeps the trial on this machine)."""
    cores: Optional[int] = None
    """jobqueue: cores per job (default: resources.cpus, one plant per job)."""
    memory: Optional[str] = None
    """jobqueue: memory per job (default "8GB"); local: memory limit per worker (default: Dask's share)."""
    walltime: Optional[str] = None
    queue: Optional[str] = None
    account: Optional[str] = None
    job_extra_directives: List[str] = field(default_factory=list)
    """Extra scheduler directives, e.g. ["--gres=gpu:1"] (SLURM) or ["-l ngpus=1"] (PBS)."""
    job_script_prologue: List[str] = field(default_factory=list)
    """Shell lines run before the worker starts, e.g. ["module load cuda", "source /path/.venv/bin/activate"]."""
    interface: Optional[str] = None
    """jobqueue: network interface of the scheduler and workers, e.g. "ib0"."""
    local_directory: Optional[str] = None
    """jobqueue: node-local scratch for Dask's own files."""
    disk: Optional[str] = None
    """htcondor: disk per job (required by HTCondor), e.g. "10GB"."""
    python: Optional[str] = None
    """jobqueue: the Python that runs the worker on the nodes (default: this one)."""


@dataclass
class TrialConfig:
    """A whole trial: the plants (manifest), what each runs, where, and where the results go."""

    manifest: Optional[Path] = None
    """CSV with one row per plant: plant_id, data, prompts (may be empty), masks_dir (optional), metadata..."""
    output: Optional[Path] = None
    """TRIAL_OUT: plants/<plant_id>/, trial_traits.csv/.parquet, failures.csv, progress.jsonl, trial_summary.png."""
    group_by: str = "genotype"
    """Metadata column whose groups trial_summary.png compares (all plants one group if the manifest lacks it)."""
    retries: int = 2
    """Reruns of a plant whose worker died (Dask reschedules it) or whose step was killed by a signal; bad data is
    not retried."""
    steps: PlantSteps = field(default_factory=PlantSteps)
    resources: PlantResources = field(default_factory=PlantResources)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)


def _from_dict(config_type: Type[Config], values: Dict[str, Any], where: str) -> Config:
    """A dataclass from TOML values; unknown keys and nested tables are checked, paths resolved by the caller."""
    if not isinstance(values, dict):
        raise TrialConfigError(f"{where}: expected a table, got {values!r}")
    hints = typing.get_type_hints(config_type)
    names = {f.name for f in dataclasses.fields(config_type)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise TrialConfigError(f"{where}: unknown setting(s) {unknown}; known: {sorted(names)}")
    kwargs: Dict[str, Any] = {}
    for name, value in values.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, f"{where}[{name}]")
        elif hint in (Path, Optional[Path]):
            kwargs[name] = Path(value)
        else:
            kwargs[name] = value
    return config_type(**kwargs)


def load_trial_toml(path: Path) -> TrialConfig:
    """TRIAL.toml as a TrialConfig; relative paths in it are relative to the file's folder."""
    try:
        values = tomllib.loads(Path(path).read_text())
    except FileNotFoundError as err:
        raise TrialConfigError(f"trial config {path} not found") from err
    except tomllib.TOMLDecodeError as err:
        raise TrialConfigError(f"trial config {path}: {err}") from err
    config = _from_dict(TrialConfig, values, str(path))
    base = Path(path).resolve().parent
    for owner, name in ((config, "manifest"), (config, "output"), (config.steps, "autoprompt_model")):
        value = getattr(owner, name)
        if value is not None and not value.is_absolute():
            setattr(owner, name, base / value)
    return config


def config_as_dict(config: TrialConfig) -> Dict[str, Any]:
    """The config as JSON-ready values (paths as strings), for the trial snapshot."""

    def plain(value: Any) -> Any:
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


def config_from_dict(values: Dict[str, Any]) -> TrialConfig:
    """The inverse of `config_as_dict` (the snapshot written by `ipens-trial run`)."""
    return _from_dict(TrialConfig, values, "trial snapshot")
