"""Atomic file writes: a crash never leaves a half-written output behind."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(final_path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `final_path`; rename it into place only if the block succeeds."""
    final_path = Path(final_path)
    final_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final_path.name}.", suffix=".tmp", dir=final_path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final_path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(final_path: Path, text: str) -> None:
    """Write `text` to `final_path` atomically."""
    with atomic_path(final_path) as tmp:
        tmp.write_text(text)


def atomic_write_bytes(final_path: Path, data: bytes) -> None:
    """Write `data` to `final_path` atomically."""
    with atomic_path(final_path) as tmp:
        tmp.write_bytes(data)


def replace_directory(built: Path, final: Path) -> None:
    """Rename the finished folder `built` to `final`; an old `final` is moved aside first, deleted after."""
    if not final.exists():
        os.replace(built, final)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".old", dir=final.parent))
    os.replace(final, old / final.name)
    try:
        os.replace(built, final)
    except OSError:
        os.replace(old / final.name, final)
        raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_directory(final: Path) -> Iterator[Path]:
    """Yield an empty folder beside `final`; it becomes `final` only if the block succeeds.

    Callers decide beforehand whether an existing `final` may be replaced; it is replaced
    whole, never mixed with new files.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        built = work / final.name
        built.mkdir()
        yield built
        replace_directory(built, final)
    finally:
        shutil.rmtree(work, ignore_errors=True)
