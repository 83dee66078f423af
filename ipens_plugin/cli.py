"""The rule every `ipens-*` command keeps: bad input ends in one clear line on stderr and exit code 2.

Each command parses its tyro dataclass and runs; the errors it names as the user's (a missing
file, a malformed input, an output that would be overwritten) are printed as
`NAME: error: MESSAGE`, without a traceback, so a breeder reads what to fix. Anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from typing import Callable, Optional, Sequence, Tuple, Type, TypeVar

import tyro

Args = TypeVar("Args")


def run_command(
    name: str,
    args_type: Type[Args],
    run: Callable[[Args], Optional[int]],
    user_errors: Tuple[Type[BaseException], ...],
    argv: Optional[Sequence[str]] = None,
    description: Optional[str] = None,
) -> int:
    """Parse `argv` into `args_type`, call `run`, and turn `user_errors` into one line and exit code 2."""
    args = tyro.cli(args_type, args=argv, description=description)
    try:
        return run(args) or 0
    except user_errors as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return 2
