"""One way to write an output file: whole or not at all; and one way to tell finished work.

Every file mfdiag writes goes to a temporary name beside it and is renamed over the
target in one step, so a crash or an interrupt leaves the old file or the new one, never
half of one. Work that a rerun may skip (a dataset's task, one log of several replayed)
ends with a done-marker, a JSON file listing the files it wrote with their checksums,
written last (:func:`marker_holds`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["atomic", "marker_holds", "sha256_of", "write_text"]


@contextmanager
def atomic(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write; it replaces ``path`` when the block ends
    without error, and is removed when it raises (interrupts included)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def marker_holds(
    out: Path, marker: Path, want: dict[str, Any], required: tuple[str, ...] = ()
) -> bool:
    """Whether the done-marker ``marker`` stands: it reads, holds ``want``'s values and the
    ``required`` keys, and every file of its ``files`` (``path`` below ``out``,
    ``sha256``) is there with that checksum. A marker that does not stand is removed, so
    the work is redone (and writes its files again)."""
    if not marker.exists():
        return False
    try:
        data = json.loads(marker.read_text(encoding="utf-8"))
        ok = (
            all(data[key] == value for key, value in want.items())
            and all(key in data for key in required)
            and all(
                (out / f["path"]).is_file() and sha256_of(out / f["path"]) == f["sha256"]
                for f in data["files"]
            )
        )
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        marker.unlink()
    return ok
