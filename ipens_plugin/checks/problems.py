"""One problem a check found: how bad it is, where it is (file, frame, target, field) and what is wrong.

`where` is what a user opens to fix it: the file as given on the command line, then the
frame, target or JSON field, e.g. "prompts.json: targets[3].prompts[0].point_labels".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Literal, Sequence

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Problem:
    """An error stops a training run; a warning is worth reading but the run can go on."""

    severity: Severity
    where: str
    message: str

    def line(self) -> str:
        return f"{self.severity}: {self.where}: {self.message}"


def error(where: str, message: str) -> Problem:
    return Problem("error", where, message)


def warning(where: str, message: str) -> Problem:
    return Problem("warning", where, message)


def located(path: Path, field: str = "") -> str:
    """`where` of a field of a file ("FILE: FIELD"), or of the file itself."""
    return f"{path}: {field}" if field else str(path)


def errors_of(problems: Sequence[Problem]) -> List[Problem]:
    return [p for p in problems if p.severity == "error"]


def report_json(problems: Sequence[Problem]) -> Dict[str, object]:
    """The `ipens-check --json` object: {"ok": no errors, "problems": [{"severity", "where", "message"}]}."""
    return {"ok": not errors_of(problems), "problems": [asdict(p) for p in problems]}
