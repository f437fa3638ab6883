"""Controllers by name: `load_controller(spec)` for the built-in laws, files, modules and installed packages.

    spec                         what it loads
    none | pid-ltr | pid-roll | fuzzy   a built-in law (compiled path; rig.control.builtin for its class)
    path/to/file.py:Class        a class in a Python file (imported under a private module name)
    package.module:Class         a class in an importable module
    name                         a class an installed package registers in the entry-point group
                                 `rollover_hil_rig.controllers`, e.g. in its pyproject.toml:
                                     [project.entry-points."rollover_hil_rig.controllers"]
                                     my-lqr = "my_package.lqr:Lqr"

Settings come from `--controller-config FILE.toml` (the whole file is the mapping the class gets; for a
built-in law, the rig's controller file). Bad input, each a one-line InputError (exit 2) found before any
work: an unknown name, a missing file, a module that fails to import (its exception quoted), a class
without callable reset and update, and (when `probe` builds it for the car) settings the class refuses or
a first update that does not return four finite torques >= 0. A class of the compiled form
(rig.control.interface.CompiledController) whose compiled_update is not an @njit function of
(params, state, est, dt_s, torque_out), does not compile for float64 vectors, or returns a value is
refused at load (its first compilation happens there).

Provenance: every LoadedController carries a ControllerSource (name, spec, module or file path relative to
the working directory, SHA-256 of the source file, settings) that run.json, the SIL's metrics and the
Monte Carlo table record. A LoadedController pickles as its spec and settings and is imported again where
it is unpickled (a Dask worker); a file whose SHA-256 changed in between is refused there.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import os
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.control.interface import REST_ESTIMATE, CompiledController, ControllerFault, check_torques
from rig.control.laws import LAW_NAMES
from rollover.errors import InputError

ENTRY_POINT_GROUP = "rollover_hil_rig.controllers"
MAX_SOURCE_BYTES = 16 * 1024 * 1024


class ControllerLoadError(InputError):
    """A controller that cannot be loaded or built: names the spec, what it found and what was expected."""


@dataclass(frozen=True)
class ControllerSource:
    """Where a controller came from: enough to say which code and settings produced a run."""

    name: str                       # what tables and run.json show (the class's `name`, else the spec)
    spec: str                       # as given: pid-ltr, file.py:Class, package.module:Class, entry-point name
    kind: str                       # "builtin", "file", "module" or "entry-point"
    origin: str                     # file path relative to the working directory, or the module's name
    sha256: str | None              # of the source file (None: a built-in law)
    settings: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"name": self.name, "spec": self.spec, "kind": self.kind, "origin": self.origin,
                "sha256": self.sha256, "settings": self.settings}


@dataclass(frozen=True, eq=False)
class LoadedController:
    """A loaded controller class and its settings: `build(params)` makes one for a car."""

    source: ControllerSource
    cls: type | None = field(repr=False)   # None: a built-in law on its compiled path

    @property
    def name(self) -> str:
        return self.source.name

    @property
    def builtin(self) -> str | None:
        """The law's name when this is a built-in law (the compiled path), else None."""
        return self.source.spec if self.source.kind == "builtin" else None

    def build(self, params):
        """One instance for the car (plain-Python path; a built-in law gets its adapter)."""
        cls = self.cls
        if cls is None:
            from rig.control.builtin import BUILTINS
            cls = BUILTINS[self.source.spec]
        settings = self.source.settings if self.source.settings or self.cls is not None else None
        try:
            return cls(params, settings)
        except InputError:
            raise
        except Exception as exc:
            raise ControllerLoadError(f"controller {self.name} ({self.source.spec}): constructing it for car "
                                      f"{params.name} raised {type(exc).__name__}: {_one_line(exc)}; expected "
                                      f"{cls.__name__}(params, settings) to build") from None

    def __reduce__(self):
        return (_reload, (self.source,))


def _reload(source: ControllerSource) -> LoadedController:
    loaded = load_controller(source.spec, source.settings)
    if loaded.source.sha256 != source.sha256:
        raise ControllerLoadError(f"controller {source.spec}: its source {source.origin} has SHA-256 "
                                  f"{loaded.source.sha256} here; expected {source.sha256}, the file it was "
                                  "loaded from")
    if loaded.source.name != source.name:  # a name a campaign plan's [controller.NAME] table gave it
        loaded = LoadedController(dataclasses.replace(loaded.source, name=source.name), loaded.cls)
    return loaded


def _one_line(exc: BaseException) -> str:
    return "; ".join(p.strip() for p in str(exc).splitlines() if p.strip()) or type(exc).__name__


def _expected() -> str:
    installed = sorted(installed_controllers())
    extra = f", an installed controller ({', '.join(installed)})" if installed else ""
    return f"one of {', '.join(LAW_NAMES)}{extra}, FILE.py:Class or package.module:Class"


def installed_controllers() -> dict[str, importlib.metadata.EntryPoint]:
    """The controllers installed packages register in the entry-point group rollover_hil_rig.controllers."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def read_settings(path: str | Path | None) -> dict:
    """A controller settings file (TOML) as a mapping; {} for None."""
    if path is None:
        return {}
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ControllerLoadError(f"--controller-config {path}: no such file; expected a TOML file of the "
                                  "controller's settings") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ControllerLoadError(f"--controller-config {path}: cannot read it ({exc}); expected a UTF-8 "
                                  "TOML file") from None
    except ValueError as exc:  # a name no system call takes, e.g. with a NUL byte
        raise ControllerLoadError(f"--controller-config {str(path)!r}: not a usable file name ({exc}); expected "
                                  "a path to a TOML file of the controller's settings") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ControllerLoadError(f"--controller-config {path}: not TOML ({exc}); expected the controller's "
                                  "settings as TOML") from None


def load_controller(spec: str, settings: Mapping[str, Any] | None = None) -> LoadedController:
    """The controller named by spec (see the module docstring) with its settings; an InputError if it
    cannot be found, imported, or lacks callable reset and update."""
    settings = dict(settings or {})
    spec = str(spec)
    if spec in LAW_NAMES:
        return LoadedController(ControllerSource(spec, spec, "builtin", f"rig.control.laws:{spec}", None,
                                                 settings), None)
    if ":" in spec:
        where, _, attr = spec.rpartition(":")
        if not where or not attr.isidentifier():
            raise ControllerLoadError(f"controller {spec!r}: expected FILE.py:Class or package.module:Class "
                                      "(a class name after the colon)")
        if where.endswith(".py") or os.sep in where or "/" in where:
            module, origin, path, kind = _import_file(spec, Path(where)), _relative(Path(where)), Path(where), "file"
        else:
            module, kind = _import_module(spec, where), "module"
            path = Path(module.__file__) if getattr(module, "__file__", None) else None
            origin = where
        cls = getattr(module, attr, None)
        if cls is None:
            raise ControllerLoadError(f"controller {spec!r}: {origin} has no {attr!r}; expected a class defined "
                                      "there")
    else:
        eps = installed_controllers()
        if spec not in eps:
            raise ControllerLoadError(f"unknown controller {spec!r}; expected {_expected()}")
        ep = eps[spec]
        try:
            cls = ep.load()
        except Exception as exc:
            raise ControllerLoadError(f"controller {spec!r} (entry point {ep.value}): importing it raised "
                                      f"{type(exc).__name__}: {_one_line(exc)}; expected an importable class"
                                      ) from None
        kind, origin = "entry-point", ep.value
        path = _source_path(cls)
    _check_class(spec, cls)
    name = getattr(cls, "name", None)
    name = name if isinstance(name, str) and name else (spec if kind == "entry-point" else cls.__name__)
    return LoadedController(ControllerSource(name, spec, kind, origin, _sha256(path), settings), cls)


def _relative(path: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), Path.cwd())
    except ValueError:  # another drive
        return str(path.resolve())


def _source_path(cls) -> Path | None:
    try:
        return Path(inspect.getsourcefile(cls) or "")
    except TypeError:
        return None


def _sha256(path: Path | None) -> str | None:
    if path is None or not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _import_file(spec: str, path: Path):
    if not path.name.endswith(".py"):
        raise ControllerLoadError(f"controller {spec!r}: {path} is not a .py file; expected FILE.py:Class")
    if not path.is_file():
        what = "a directory" if path.is_dir() else "no such file"
        raise ControllerLoadError(f"controller {spec!r}: {path}: {what}; expected a Python file")
    if path.stat().st_size > MAX_SOURCE_BYTES:
        raise ControllerLoadError(f"controller {spec!r}: {path} is {path.stat().st_size} bytes; expected a "
                                  f"Python source file of at most {MAX_SOURCE_BYTES >> 20} MiB")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    name = f"rig_user_controller_{digest}"
    if name in sys.modules:
        return sys.modules[name]
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        module_spec.loader.exec_module(module)
    except BaseException as exc:
        del sys.modules[name]
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise ControllerLoadError(f"controller {spec!r}: importing {path} raised {type(exc).__name__}: "
                                  f"{_one_line(exc)}; expected a file that imports") from None
    return module


def _import_module(spec: str, where: str):
    try:
        return importlib.import_module(where)
    except ModuleNotFoundError as exc:
        if exc.name and where.startswith(exc.name):
            raise ControllerLoadError(f"controller {spec!r}: no module named {exc.name!r}; expected an "
                                      "importable package.module (or FILE.py:Class)") from None
        raise ControllerLoadError(f"controller {spec!r}: importing {where} raised ModuleNotFoundError: "
                                  f"{_one_line(exc)}; expected a module that imports") from None
    except Exception as exc:
        raise ControllerLoadError(f"controller {spec!r}: importing {where} raised {type(exc).__name__}: "
                                  f"{_one_line(exc)}; expected a module that imports") from None


def _check_class(spec: str, cls) -> None:
    if not inspect.isclass(cls):
        raise ControllerLoadError(f"controller {spec!r} is {type(cls).__name__} {_short(cls)}; expected a class "
                                  "with reset() and update(estimate, dt_s)")
    missing = [m for m in ("reset", "update") if not callable(getattr(cls, m, None))]
    if missing:
        raise ControllerLoadError(f"controller {spec!r}: class {cls.__name__} has no {' or '.join(missing)} "
                                  "method; expected reset() and update(estimate, dt_s) (rig.control.interface)")
    if issubclass(cls, CompiledController):
        _check_compiled(spec, cls)


COMPILED_ARGS = ("params", "state", "est", "dt_s", "torque_out")


def _check_compiled(spec: str, cls) -> None:
    """A CompiledController's compiled_update: an @njit function of (params, state, est, dt_s, torque_out)
    that compiles for float64 vectors and a float and returns None; else a one-line ControllerLoadError."""
    from numba import types
    from numba.core.dispatcher import Dispatcher
    update = cls.__dict__.get("compiled_update", getattr(cls, "compiled_update", None))
    update = update.__func__ if isinstance(update, staticmethod) else update
    where = f"controller {spec!r}: {cls.__name__}.compiled_update"
    expected = ("expected an @njit function update(params, state, est, dt_s, torque_out) -> None "
                "(rig.control.interface.CompiledController)")
    if not isinstance(update, Dispatcher):
        raise ControllerLoadError(f"{where} is {type(update).__name__} {_short(update)}; {expected}")
    try:
        params = inspect.signature(update.py_func).parameters.values()
    except (TypeError, ValueError):  # pragma: no cover - a dispatcher always has a Python function
        params = ()
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if len(positional) != len(COMPILED_ARGS) or len(positional) != len(params):
        got = ", ".join(p.name for p in params)
        raise ControllerLoadError(f"{where} takes ({got}); {expected}")
    vec = types.float64[::1]
    try:
        update.compile((vec, vec, vec, types.float64, vec))
    except Exception as exc:
        first = next((p.strip() for p in str(exc).splitlines() if p.strip()), type(exc).__name__)
        raise ControllerLoadError(f"{where} does not compile for float64 vectors and a float "
                                  f"({type(exc).__name__}: {first[:160]}); {expected}") from None
    returns = update.overloads[(vec, vec, vec, types.float64, vec)].signature.return_type
    if returns != types.none:
        raise ControllerLoadError(f"{where} returns {returns}; {expected}: the torques go into torque_out")


def _short(obj) -> str:
    text = repr(obj)
    return text if len(text) <= 60 else text[:57] + "..."


def probe(loaded: LoadedController, params, dt_s: float):
    """Build the controller for the car, reset it and call update once on a level car at rest: anything
    that goes wrong is a ControllerLoadError (bad input, before any work or any arming). Returns the
    instance (reset again, ready for the run)."""
    ctrl = loaded.build(params)
    out = np.zeros(4)
    try:
        ctrl.reset()
        check_torques(loaded.name, ctrl.update(REST_ESTIMATE, dt_s), out)
        ctrl.reset()
    except InputError:
        raise
    except ControllerFault as exc:
        raise ControllerLoadError(f"{exc} on a level car at rest (the trial call before the run)") from None
    except Exception as exc:
        raise ControllerLoadError(f"controller {loaded.name} ({loaded.source.spec}): its trial call on a level "
                                  f"car at rest raised {type(exc).__name__}: {_one_line(exc)}; expected four "
                                  "brake torques in N·m") from None
    return ctrl


def rollover_controller(params, controller, config, bias=None):
    """The RolloverController for a car: controller is a built-in law's name, any other spec (loaded here),
    a LoadedController, or a controller object (rig.control.interface); config: the rig's settings for
    this car (rate, estimator, allocation; the built-in laws' gains)."""
    from rig.control.controller import RolloverController
    from rig.control.estimation import ImuBias
    bias = bias or ImuBias()
    if isinstance(controller, str):
        if controller in LAW_NAMES:
            return RolloverController(params, controller, config, bias)
        controller = load_controller(controller)
    if isinstance(controller, LoadedController):
        if controller.builtin and not controller.source.settings:
            return RolloverController(params, controller.builtin, config, bias)
        return RolloverController(params, controller.build(params), config, bias, name=controller.name)
    return RolloverController(params, controller, config, bias)
