"""`ipens-trial` through dask-jobqueue: a real one-node SLURM on 127.0.0.1 runs a 2-plant trial; the job scripts of SLURM, PBS and HTCondor.

The SLURM (Debian's slurm-wlm, munge; scripts/setup_env.sh installs them) is started inside the
test: its own munge key and socket, a slurm.conf in a temporary folder, free ports, daemons as
root (CI runs as root), stopped afterwards.
"""

import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ipens_plugin.synth import generate_scene
from ipens_plugin.trial.cluster import jobqueue_cluster
from ipens_plugin.trial.config import ClusterConfig, PlantResources

BIN = Path(sys.executable).parent
SBIN_PATH = os.environ.get("PATH", "") + ":/usr/sbin:/usr/bin:/sbin"
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "sinfo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(pid_file: Path) -> None:
    if pid_file.is_file():
        try:
            os.kill(int(pid_file.read_text().split()[0]), signal.SIGTERM)
        except (ProcessLookupError, ValueError):
            pass


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    missing = [d for d in DAEMONS if shutil.which(d, path=SBIN_PATH) is None]
    if missing:
        pytest.skip(f"SLURM is not installed ({', '.join(missing)} missing; IPENS_WITH_SLURM=1 bash scripts/setup_env.sh installs slurm-wlm and munge)")
    if os.geteuid() != 0:
        pytest.skip("the one-node SLURM runs its daemons as root (CI runs as root)")
    root = tmp_path_factory.mktemp("slurm")
    for folder in ("munge", "state", "spool", "log"):
        (root / folder).mkdir()
    (root / "munge").chmod(0o700)
    key = root / "munge" / "key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    sock = root / "munge" / "sock"
    host = socket.gethostname().split(".")[0]
    conf = root / "slurm.conf"
    conf.write_text(f"""ClusterName=ipenstest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={sock}
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} RealMemory=4000 State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    env = dict(os.environ, SLURM_CONF=str(conf), PATH=SBIN_PATH)
    started = time.monotonic()
    try:
        subprocess.run(["munged", "--force", f"--socket={sock}", f"--key-file={key}", f"--pid-file={root}/munge/pid",
                        f"--log-file={root}/munge/log", f"--seed-file={root}/munge/seed"], env=env, check=True, timeout=30)
        subprocess.run(["slurmctld"], env=env, check=True, timeout=30)
        subprocess.run(["slurmd"], env=env, check=True, timeout=30)
        while time.monotonic() - started < 60:
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True, timeout=10).stdout
            if state.strip() == "idle":
                break
            time.sleep(0.5)
        else:
            logs = "\n".join((root / "log" / f).read_text()[-1500:] for f in ("slurmctld.log", "slurmd.log") if (root / "log" / f).exists())
            pytest.fail(f"the one-node SLURM did not come up within 60 s:\n{logs}")
        yield env, root
    finally:
        for pid_file in (root / "slurmd.pid", root / "slurmctld.pid", root / "munge" / "pid"):
            _stop(pid_file)


def test_a_two_plant_trial_runs_through_slurm(slurm, tmp_path):
    env, _ = slurm
    for seed, plant in enumerate(("s1", "s2"), start=3):
        generate_scene(tmp_path / plant, "wheat", seed=seed, frames=8, width=128, height=96)
    (tmp_path / "plants.csv").write_text(
        "plant_id,data,prompts,masks_dir,treatment\n"
        + "".join(f"{p},{p},{p}/prompts.json,{p}/gt/masks,{t}\n" for p, t in (("s1", "dry"), ("s2", "wet")))
    )
    (tmp_path / "trial.toml").write_text(
        'manifest = "plants.csv"\noutput = "OUT"\ngroup_by = "treatment"\n'
        '[steps]\ntrain_args = "--max-num-iterations 10 --pipeline.datamanager.train-num-rays-per-batch 512 '
        '--pipeline.model.mask-grid-resolution 16 '
        '--pipeline.rear-frame-check False"\n'
        '[resources]\ncpus = 1\n'
        '[cluster]\nkind = "slurm"\ncores = 1\nmemory = "1GB"\nwalltime = "00:15:00"\ninterface = "lo"\n'
        'workers = 2\ndashboard_address = ":0"\njob_script_prologue = ["export IPENS_TRIAL_ON_SLURM=1"]\n'
    )
    result = subprocess.run([str(BIN / "ipens-trial"), "run", str(tmp_path / "trial.toml"), "--quiet"],
                            env=env, capture_output=True, text=True, timeout=600)
    out = tmp_path / "OUT"
    job_logs = sorted((out / "dask-logs").glob("*"))
    assert result.returncode == 0, result.stderr[-3000:] + "".join(p.read_text()[-1500:] for p in job_logs)
    with open(out / "trial_traits.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {(r["plant_id"], r["treatment"]) for r in rows} == {("s1", "dry"), ("s2", "wet")}
    # the workers were SLURM jobs: their logs carry SLURM's job ids
    assert job_logs and all(p.name.startswith("dask-worker-") for p in job_logs)


def test_the_job_scripts_carry_the_settings(tmp_path):
    cluster = ClusterConfig(kind="slurm", cores=8, memory="32GB", walltime="04:00:00", queue="gpu", account="plants",
                            job_extra_directives=["--gres=gpu:1"], job_script_prologue=["module load cuda"],
                            dashboard_address=":0", interface="lo")
    with jobqueue_cluster(cluster, PlantResources(cpus=8, gpus=1), tmp_path) as slurm_cluster:
        script = slurm_cluster.job_script()
    for line in ("#SBATCH -p gpu", "#SBATCH -A plants", "#SBATCH --cpus-per-task=8", "#SBATCH -t 04:00:00",
                 "#SBATCH --gres=gpu:1", "module load cuda", "--resources CPU=8,GPU=1", "--nthreads 8", sys.executable):
        assert line in script, (line, script)
    with jobqueue_cluster(ClusterConfig(kind="pbs", memory="8GB", queue="workq", dashboard_address=":0", interface="lo"),
                          PlantResources(cpus=2), tmp_path) as pbs_cluster:
        script = pbs_cluster.job_script()
    assert "#PBS -q workq" in script and "ncpus=2" in script and "--resources CPU=2" in script
    with pytest.raises(ValueError, match="disk"):
        jobqueue_cluster(ClusterConfig(kind="htcondor", dashboard_address=":0"), PlantResources(), tmp_path)
    with jobqueue_cluster(ClusterConfig(kind="htcondor", disk="10GB", dashboard_address=":0", interface="lo"),
                          PlantResources(cpus=2), tmp_path) as condor_cluster:
        script = condor_cluster.job_script()
    assert "RequestCpus = MY.DaskWorkerCores" in script and "--resources CPU=2" in script
