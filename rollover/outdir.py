"""Output directories: checked once, before any work, by really creating them and a file in them.

Every command and library function that writes a directory of results goes through check_output_dir, so a
directory the system refuses for any reason (a path through a regular file, a name too long, a read-only
or pseudo file system such as /proc or /sys, no permission, a broken link) is one InputError naming the
path, the reason and what was expected, raised before a study or a run starts rather than a traceback
after it. Permission bits alone do not answer the question (root ignores them, and /proc says writable),
so the check makes the missing directories and a probe file, and, unless asked to keep the directory,
removes what it made: a refused or later failing command leaves nothing behind.
"""
from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from rollover.errors import InputError


def shown(path: object) -> str:
    """A path for a one-line message: shortened in the middle when it is very long."""
    text = str(path)
    return text if len(text) <= 120 else f"{text[:60]}...{text[-40:]} ({len(text)} chars)"


def _reason(exc: OSError, path: Path) -> str:
    if exc.errno in (errno.ENOTDIR, errno.EEXIST):
        probe = path
        try:
            while probe != probe.parent:
                if probe.is_symlink() and not probe.exists():
                    return f"{shown(probe)} is a broken link"
                if probe.exists() and not probe.is_dir():
                    return f"{shown(probe)} is a file"
                probe = probe.parent
        except OSError:
            pass
        return "a part of the path is a file"
    return exc.strerror or str(exc)


def check_output_dir(path: os.PathLike[str] | str, what: str = "output directory", create: bool = False) -> Path:
    """`path` as a Path once it is certain a directory can be made there and written to; kept if `create`.

    `what` names it in the message (a command-line option such as '--out', or 'the campaign directory').
    Any OSError on the way (stat, mkdir, writing the probe file) is an InputError:
    '<what> <path>: expected a directory this user can write to, but <reason>'.
    """
    path = Path(path)
    made: list[Path] = []
    try:
        if not str(path):
            raise InputError(f"{what}: expected a directory, got an empty path")
        missing = []
        probe = path
        while not probe.exists() and probe != probe.parent:
            missing.append(probe)
            probe = probe.parent
        existing = os.stat(probe)  # its times are put back: checking writes nothing, not even an mtime
        for directory in reversed(missing):
            directory.mkdir()
            made.append(directory)
        if not path.is_dir():
            raise OSError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(path))
        handle, name = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(handle)
        os.unlink(name)
    except OSError as exc:
        _remove(made)
        raise InputError(f"{what} {shown(path)}: expected a directory this user can write to, "
                         f"but {_reason(exc, path)}") from None
    except ValueError as exc:  # a NUL byte in the name
        _remove(made)
        raise InputError(f"{what} {shown(path)}: expected a path this system can use, but {exc}") from None
    except BaseException:
        _remove(made)
        raise
    if not create:
        _remove(made)
        try:
            os.utime(probe, ns=(existing.st_atime_ns, existing.st_mtime_ns))
        except OSError:
            pass
    return path


def make_output_dir(path: os.PathLike[str] | str, what: str = "output directory") -> Path:
    """Create the output directory (and its parents), or an InputError naming it and the reason."""
    return check_output_dir(path, what, create=True)


def _remove(made: list[Path]) -> None:
    for directory in reversed(made):
        try:
            directory.rmdir()
        except OSError:
            break
