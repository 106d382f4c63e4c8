"""Results kept on disk between processes: the phantom's built anatomies, drive calibrations and
lung cuts.

Each is a pickle under `cache_dir()/<kind>/<sha256 of its code digest and key>.pickle`. The code
digest covers the source of the modules that compute the result and the versions of the
libraries they use, so a changed computation never loads an old result; the key covers its
inputs. A file is written under a temporary name and renamed (a reader never sees half of one),
one that cannot be read is computed again, and the `bound` most recently used of a kind are kept.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import threading
from pathlib import Path

CACHE_DIR_ENV = "TWIN_CACHE_DIR"
"""Environment variable: the folder of the kept results (default $XDG_CACHE_HOME/twin, else
~/.cache/twin); "off" keeps none."""


def cache_dir() -> Path | None:
    """The folder of the results kept between processes, or None (CACHE_DIR_ENV = "off")."""
    value = os.environ.get(CACHE_DIR_ENV, "")
    if value == "off":
        return None
    if value:
        return Path(value)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "twin"


@functools.cache
def code_digest(modules: tuple[str, ...], libraries: tuple[str, ...]) -> bytes:
    """sha256 of the bytes of these files of twin.phantom (e.g. "sim.py") and of the libraries'
    installed versions; read once a process."""
    digest = hashlib.sha256()
    for name in modules:
        digest.update((Path(__file__).parent / name).read_bytes())
    for library in libraries:
        digest.update(f"{library} {importlib.metadata.version(library)}".encode())
    return digest.digest()


def kept_path(kind: str, digest: bytes, key: str) -> Path | None:
    """Where the result of `key` (computed by the code of `digest`) is kept, or None (none kept)."""
    folder = cache_dir()
    if folder is None:
        return None
    return folder / kind / f"{hashlib.sha256(digest + key.encode()).hexdigest()}.pickle"


def load_kept(path: Path | None):
    """The kept result, or None: missing, or unreadable (computed again)."""
    if path is None or not path.is_file():
        return None
    try:
        with path.open("rb") as file:
            kept = pickle.load(file)
        os.utime(path)  # recently used
        return kept
    except Exception:  # noqa: BLE001 - a truncated or foreign file is computed again, never trusted
        return None


def keep(path: Path | None, value, bound: int) -> None:
    """Write the result for later processes and drop the least recently used beyond `bound`; a
    folder that cannot be written keeps nothing."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.partial")
        with partial.open("wb") as file:
            pickle.dump(value, file, protocol=pickle.HIGHEST_PROTOCOL)
        partial.replace(path)
        kept = sorted(path.parent.glob("*.pickle"), key=lambda p: p.stat().st_mtime)
        for old in kept[:max(len(kept) - bound, 0)]:
            old.unlink(missing_ok=True)
    except OSError:  # also a file another process removed first
        pass
