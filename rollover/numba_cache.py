"""Numba's on-disk cache, keyed by the project's sources, so no entry point ever runs stale machine code.

Numba checks only the file of each cached function, not the kernels it inlines from other modules
(rig/control/controller.py's controller_step compiles rig/control/estimation.py's filter into itself): a
cache kept in __pycache__ would run the old machine code after an edit there. Importing this module (every
module of the project that uses numba does, before numba) therefore points NUMBA_CACHE_DIR, unless the user
set it, at a directory named by a hash of every .py file of the project's packages, so any edit starts a
fresh cache. Hashing the ~0.8 MB of sources takes a few milliseconds, once per process.

numba.core.config reads NUMBA_CACHE_DIR when numba is imported and again at each compilation, but the
cache locator of a function is chosen when it is decorated; if numba is already imported, its config is
reloaded here so functions decorated afterwards use the keyed directory.

Standard library only: `python rollover/numba_cache.py` prints the directory (the Makefile uses it).
"""
from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

PACKAGES = ("sim", "rig", "firmware_proto", "validation", "runformat", "rollover")
"""The project's packages whose sources name the cache (those whose code numba compiles or that feed it)."""

APP_NAME = "rollover-hil-rig"


def source_key(root: Path, packages: tuple[str, ...] = PACKAGES) -> str:
    """12 hex digits of a SHA-1 over the relative path and contents of every .py file of `packages`."""
    digest = hashlib.sha1()
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(b"\0")
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()[:12]


def user_cache_root() -> Path:
    """$XDG_CACHE_HOME/rollover-hil-rig, or ~/.cache/rollover-hil-rig."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / APP_NAME


def keyed_cache_dir(root: Path | None = None, cache_root: Path | None = None) -> Path:
    """The cache directory for the sources under `root` (default: the tree this module is in)."""
    root = Path(__file__).resolve().parent.parent if root is None else root
    cache_root = user_cache_root() if cache_root is None else cache_root
    return cache_root / f"numba-{source_key(root)}"


def _writable(directory: Path) -> bool:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(directory, os.W_OK | os.X_OK)


def configure() -> str:
    """Set NUMBA_CACHE_DIR to the keyed directory unless it is already set; return the one in force.

    If the user cache directory cannot be created, a per-user directory under the temporary directory is
    used instead (numba would otherwise fall back silently to the unkeyed __pycache__).
    """
    explicit = os.environ.get("NUMBA_CACHE_DIR")
    if explicit:
        return explicit
    directory = keyed_cache_dir()
    if not _writable(directory):
        fallback = Path(tempfile.gettempdir()) / f"{APP_NAME}-{os.getuid()}"
        directory = keyed_cache_dir(cache_root=fallback)
        _writable(directory)
    os.environ["NUMBA_CACHE_DIR"] = str(directory)
    if "numba" in sys.modules:
        from numba.core import config

        config.reload_config()  # type: ignore[no-untyped-call]
    return str(directory)


CACHE_DIR = configure()
"""The numba cache directory of this process (explicit NUMBA_CACHE_DIR, or the source-keyed one)."""


def main() -> None:
    """`python rollover/numba_cache.py`: print the cache directory in force (the Makefile's test-vcan uses it)."""
    print(CACHE_DIR)


if __name__ == "__main__":
    main()
