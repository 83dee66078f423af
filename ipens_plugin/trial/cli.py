"""`ipens-trial run|one|gather|status`: a whole trial of plants on Dask (docs/scale-out.md).

  ipens-trial run TRIAL.toml                         every plant not done yet; again to resume
  ipens-trial run --manifest plants.csv --output TRIAL_OUT
  ipens-trial one TRIAL.toml PLANT_ID                one plant as a worker runs it (job arrays, Snakemake)
  ipens-trial gather TRIAL_OUT                       rebuild the trial tables from the plant folders
  ipens-trial status TRIAL_OUT

Every TRIAL.toml setting may be given (or overridden) as a flag; `--help` after a subcommand lists them.
Settings whose values start with "-" (ns-train arguments, job directives) take the `--flag=VALUE` form.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Union

import tyro
from typing_extensions import Annotated

from ipens_plugin.cli import run_command
from ipens_plugin.trial.config import TrialConfig, TrialConfigError, load_trial_toml
from ipens_plugin.trial.plant import StepFailed
from ipens_plugin.trial.run import finish_tables, run_one, run_trial, status_lines

_Toml = Annotated[Optional[Path], tyro.conf.Positional, tyro.conf.arg(metavar="TRIAL.toml")]


@dataclass
class Run:
    """Run every plant of the trial that is not done yet; the same command again resumes."""

    trial: _Toml = None
    """The trial config; flags override its settings."""
    config: Annotated[TrialConfig, tyro.conf.arg(name="")] = field(default_factory=TrialConfig)
    quiet: bool = False
    """No progress bar."""

    def run(self) -> int:
        return run_trial(self.config, progress=not self.quiet)


@dataclass
class One:
    """Run one plant exactly as a worker would (SLURM job arrays, Snakemake, Nextflow); then `gather`."""

    trial: _Toml
    plant_id: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="PLANT_ID")]
    config: Annotated[TrialConfig, tyro.conf.arg(name="")] = field(default_factory=TrialConfig)

    def run(self) -> int:
        result = run_one(self.config, self.plant_id)
        print(f"ipens-trial: {self.plant_id} done ({sum(result.step_seconds.values()):.0f} s of steps)", file=sys.stderr)
        return 0


@dataclass
class Gather:
    """Rebuild trial_traits.csv/.parquet and trial_summary.png from the plant folders (after `one` jobs)."""

    output: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="TRIAL_OUT")]

    def run(self) -> int:
        rows = finish_tables(self.output)
        print(f"ipens-trial: {rows} organ rows in {self.output / 'trial_traits.csv'}", file=sys.stderr)
        return 0


@dataclass
class Status:
    """How many plants are done, failed (and why) or still to run."""

    output: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="TRIAL_OUT")]

    def run(self) -> int:
        print("\n".join(status_lines(self.output)))
        return 0


def _with_toml_defaults(argv: List[str]) -> type:
    """The subcommands, `run` and `one` defaulting to the TOML named right after them (flags then override it)."""
    run_default, one_default = Run(), None
    if len(argv) >= 2 and argv[0] in ("run", "one") and argv[1].endswith(".toml"):
        config = load_trial_toml(Path(argv[1]))
        if argv[0] == "run":
            run_default = Run(trial=Path(argv[1]), config=config)
        elif len(argv) >= 3:
            one_default = One(trial=Path(argv[1]), plant_id=argv[2], config=config)
    one = Annotated[One, tyro.conf.subcommand("one")] if one_default is None else \
        Annotated[One, tyro.conf.subcommand("one", default=one_default)]
    return Union[  # type: ignore[return-value]
        Annotated[Run, tyro.conf.subcommand("run", default=run_default)],
        one,
        Annotated[Gather, tyro.conf.subcommand("gather")],
        Annotated[Status, tyro.conf.subcommand("status")],
    ]


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    errors = (TrialConfigError, StepFailed, FileExistsError, FileNotFoundError)
    try:
        command_type = _with_toml_defaults(argv)
    except TrialConfigError as err:
        print(f"ipens-trial: error: {err}", file=sys.stderr)
        return 2
    return run_command("ipens-trial", command_type, lambda command: command.run(), errors, argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
