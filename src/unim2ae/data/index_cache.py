"""Where the index cache lives and what it is keyed on: the CONTENT of the table files.

The key is a SHA-256 over the name and bytes of every ``*.json`` of the version folder (plus the
version name, ``max_sweeps`` and the cache format), so any edit of a table rebuilds the index, even
one that keeps the file's size and mtime (``cp -p``, ``rsync -a``); the same tables elsewhere (a
moved or copied dataroot) reuse it. Hashing reads every table once per build (measured 580 MB/s on
this project's CPU machine: ~2.5 s for trainval's ~1.4 GB of JSON); nothing is trusted from file
sizes or times.

Location (:func:`default_cache_dir`): ``$UNIM2AE_CACHE_DIR`` when set, else
``$XDG_CACHE_HOME/unim2ae``, else ``~/.cache/unim2ae``: never inside the dataroot unless asked.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from unim2ae.data.errors import DataError

CACHE_ENV = "UNIM2AE_CACHE_DIR"
_CHUNK = 1 << 20


def default_cache_dir() -> Path:
    """``$UNIM2AE_CACHE_DIR``, else ``$XDG_CACHE_HOME/unim2ae``, else ``~/.cache/unim2ae``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "unim2ae"


def tables_digest(version_dir: str | Path) -> str:
    """Hex SHA-256 of every table file's name and content (sorted by name).

    Raises:
        DataError: a table file cannot be read (naming it).
    """
    h = hashlib.sha256()
    for p in sorted(Path(version_dir).glob("*.json")):
        h.update(p.name.encode("utf-8") + b"\0")
        try:
            with open(p, "rb") as f:
                while chunk := f.read(_CHUNK):
                    h.update(chunk)
        except OSError as e:
            raise DataError(p, f"cannot read the table file: {e.strerror or e}") from e
        h.update(b"\0")
    return h.hexdigest()


def cache_path(cache_dir: str | Path, version: str, max_sweeps: int, digest: str, cache_format: int) -> Path:
    """``<cache_dir>/index-<version>-<key>.npz``; the key hashes the tables' digest and the settings."""
    key = hashlib.sha256(f"{digest}|{version}|{max_sweeps}|{cache_format}".encode()).hexdigest()[:20]
    return Path(cache_dir) / f"index-{version}-{key}.npz"
