"""`ipens-check DATA [--prompts P] [--masks-dir D] [--json]`: find every fault of a plant's inputs before training.

Prints one line per problem (severity, file / frame / target / field, what is wrong) and a
summary; with --json exactly one JSON object
{"ok": bool, "problems": [{"severity": "error"|"warning", "where": str, "message": str}]}
on stdout. Exit code 0 when there is no error (warnings allowed), 2 otherwise. It reads,
never writes: nothing in DATA changes. docs/checks.md lists the checks.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Sequence

import tyro
from tqdm import tqdm

from ipens_plugin.checks.preflight import check_inputs
from ipens_plugin.checks.problems import errors_of, report_json
from ipens_plugin.cli import run_command


@dataclass
class CheckArgs:
    """Check a dataset, its prompts file and masks folder; list every problem (exit 2 on any error)."""

    data: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="DATA")]
    """Dataset folder (transforms.json + images)."""
    prompts: Optional[Path] = None
    """Prompts file (docs/formats.md §2), as given to --pipeline.prompts."""
    masks_dir: Optional[Path] = None
    """Label-PNG folder (docs/formats.md §3), as given to --pipeline.masks-dir."""
    json: bool = False
    """Print one JSON object {"ok", "problems"} and nothing else on stdout."""


def run(args: CheckArgs) -> int:
    with tqdm(desc="ipens-check", unit="image", disable=args.json, file=sys.stderr, leave=False) as bar:
        problems = check_inputs(args.data, args.prompts, args.masks_dir, progress=bar.update)
    n_errors = len(errors_of(problems))
    if args.json:
        print(json.dumps(report_json(problems)))
    else:
        for problem in problems:
            print(problem.line())
        n_warnings = len(problems) - n_errors
        verdict = "ready to train" if not n_errors else "not ready to train"
        print(f"ipens-check: {args.data}: {n_errors} error(s), {n_warnings} warning(s): {verdict}")
    return 2 if n_errors else 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_command("ipens-check", CheckArgs, run, (), argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
