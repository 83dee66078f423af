"""The Dask cluster a trial runs on: an embedded LocalCluster, a dask-jobqueue cluster (SLURM, PBS, HTCondor) or a running scheduler.

Every worker declares the resource `CPU` (its cores) and, on GPU nodes, `GPU`; every plant asks for
`resources.cpus` CPUs (and `resources.gpus` GPUs), so Dask never runs more plants on a worker
than its cores hold. The scheduler runs inside `ipens-trial run` (except for `address`). A plant
whose worker dies is rescheduled by Dask; Dask counts such a loss against every plant assigned
to the worker, also those only waiting there for a free slot, so its `allowed-failures` is set
well above `retries` and the plant's own attempt count keeps the limit (`ipens_plugin.trial.plant`).
"""

from __future__ import annotations

import logging
import math
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator

import dask
from distributed import Client

from ipens_plugin.trial.config import ClusterConfig, PlantResources, TrialConfigError

_JOBQUEUE_MAX_JOBS = 100
_LOSSES_WHILE_WAITING = 10
"""Worker losses a plant may see while it waits on a worker, beyond its own attempts, before Dask gives up on it."""


def plant_resources(resources: PlantResources) -> Dict[str, float]:
    """What one plant asks of a worker."""
    wanted: Dict[str, float] = {"CPU": resources.cpus}
    if resources.gpus:
        wanted["GPU"] = resources.gpus
    return wanted


def local_workers(cluster: ClusterConfig, resources: PlantResources) -> int:
    """One worker per plant slot: usable cores // cpus per plant (at least one)."""
    if cluster.workers is not None:
        return cluster.workers
    return max(1, len(os.sched_getaffinity(0)) // resources.cpus)


def jobqueue_cluster(cluster: ClusterConfig, resources: PlantResources, log_directory: Path):
    """The dask-jobqueue cluster of `cluster.kind`, its settings passed through (None: the library's default)."""
    from dask_jobqueue import HTCondorCluster, PBSCluster, SLURMCluster

    cls = {"slurm": SLURMCluster, "pbs": PBSCluster, "htcondor": HTCondorCluster}[cluster.kind]
    cores = cluster.cores or resources.cpus
    declared = f"CPU={cores}" + (f",GPU={resources.gpus}" if resources.gpus else "")
    options = {
        "cores": cores, "processes": 1, "memory": cluster.memory or "8GB", "walltime": cluster.walltime,
        "queue": cluster.queue, "account": cluster.account, "interface": cluster.interface,
        "local_directory": cluster.local_directory, "job_extra_directives": cluster.job_extra_directives,
        "job_script_prologue": cluster.job_script_prologue, "python": cluster.python or sys.executable,
        "worker_extra_args": ["--resources", declared], "log_directory": str(log_directory),
        "scheduler_options": {"dashboard_address": cluster.dashboard_address},
    }
    if cluster.kind == "htcondor":
        if cluster.disk is None:
            raise TrialConfigError("cluster.kind htcondor needs cluster.disk (e.g. \"10GB\")")
        options["disk"] = cluster.disk
        options.pop("queue")
        options.pop("account")
    return cls(**{k: v for k, v in options.items() if v is not None})


def jobs_for(cluster: ClusterConfig, resources: PlantResources, n_plants: int) -> int:
    """Jobs to ask for: enough slots for every pending plant, at most `cluster.workers` (default 100)."""
    per_job = max(1, (cluster.cores or resources.cpus) // resources.cpus)
    return max(1, min(cluster.workers or _JOBQUEUE_MAX_JOBS, math.ceil(n_plants / per_job)))


@contextmanager
def trial_client(cluster: ClusterConfig, resources: PlantResources, retries: int, n_plants: int,
                 log_directory: Path) -> Iterator[Client]:
    """A connected client for the trial; the cluster it started (if any) is closed on the way out."""
    with dask.config.set({"distributed.scheduler.allowed-failures": retries + _LOSSES_WHILE_WAITING}):
        if cluster.kind == "address":
            if not cluster.address:
                raise TrialConfigError("cluster.kind address needs cluster.address (e.g. tcp://head:8786)")
            with Client(cluster.address) as client:
                yield client
            return
        if cluster.kind == "local":
            from distributed import LocalCluster

            declared = {"CPU": resources.cpus, **({"GPU": resources.gpus} if resources.gpus else {})}
            options = {"memory_limit": cluster.memory} if cluster.memory else {}
            made = LocalCluster(n_workers=local_workers(cluster, resources), threads_per_worker=1, processes=True,
                                resources=declared, host=cluster.host, dashboard_address=cluster.dashboard_address,
                                silence_logs=logging.CRITICAL, **options)
        else:
            made = jobqueue_cluster(cluster, resources, log_directory)
            made.scale(jobs=jobs_for(cluster, resources, n_plants))
        with made, Client(made) as client:
            yield client
