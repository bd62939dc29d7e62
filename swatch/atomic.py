"""Atomic file writes and checksums shared by every stage.

A reader must never see half a file: everything swatch writes goes to a unique temporary name in
the destination directory, is flushed to disk, and is renamed over the target (`os.replace`
is atomic on POSIX). A failed write removes its temporary file.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically (parent directories are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def json_bytes(obj: Any, sort_keys: bool = True) -> bytes:
    """The one JSON encoding swatch writes (indent 1, no NaN, trailing newline)."""
    return (json.dumps(obj, indent=1, sort_keys=sort_keys, allow_nan=False) + "\n").encode()


def write_json_atomic(path: str | Path, obj: Any, sort_keys: bool = True) -> None:
    """Write `obj` as JSON to `path` atomically."""
    write_bytes_atomic(path, json_bytes(obj, sort_keys))


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while blk := fh.read(chunk):
            h.update(blk)
    return h.hexdigest()
