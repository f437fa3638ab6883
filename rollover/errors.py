"""The project's one error base class, and the two kinds of error a user can meet.

Every exception the project raises on purpose derives from `ProjectError`. It lives in this tiny
top-level package, which sim, firmware_proto, validation and rig all import and which imports nothing,
so no arrow of the data flow turns round and the `rig` entry point can catch Ctrl-C before numpy and
numba load (0.5-1 s). sim re-exports the classes (sim.InputError, ...). The command line (rig.cli) maps the two kinds to exit codes:

    InputError  a file, option or value that cannot be used: one line naming it, the value and what was
                expected; exit 2
    RunFailed   a run that started and could not complete (the plant diverged, the car refused to arm, ...):
                exit 1

Anything else that escapes is a bug and keeps its traceback. Subclasses that used to be ValueError (or
RuntimeError, OSError) keep that base too, so existing `except ValueError` callers still work; the CLI never
catches ValueError itself.
"""
from __future__ import annotations


class ProjectError(Exception):
    """Base class of every exception the project raises on purpose."""


class InputError(ProjectError):
    """Bad input (a file, an option, a value, a log): the message names it, the value and what was expected."""


class RunFailed(ProjectError):
    """A run or computation that started on good input and could not complete; the message says why."""
