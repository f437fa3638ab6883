"""`--controller SPEC` and `--controller-config FILE.toml`, shared by `rig sil` and `rig run`.

SPEC is a built-in law (none, pid-ltr, pid-roll, fuzzy), FILE.py:Class, package.module:Class or the name
an installed package registers (rig.control.loading). --controller-config holds the controller's
settings: for a plain-Python controller the table its class gets, for a built-in law a rig controller
file (the layout of rig/control/defaults.toml). Everything is checked before any work: the class is
imported, built for each car the command will run and called once on a level car at rest.
"""
from __future__ import annotations

from collections.abc import Iterable

from rig.cli import CliError
from rig.control.config import ConfigError, config_from_dict
from rig.control.laws import LAW_NAMES
from rig.control.loading import LoadedController, load_controller, probe, read_settings

SPEC_HELP = (f"{', '.join(LAW_NAMES)}, FILE.py:Class, package.module:Class or an installed controller's name "
             "(a class with reset() and update(estimate, dt_s); see docs/controllers.md)")


def controller_spec(text: str) -> str:
    """An argparse type: any non-empty text (the loader says what is wrong with it, before any work)."""
    if not text.strip():
        import argparse
        raise argparse.ArgumentTypeError(f"expected {SPEC_HELP}, got {text!r}")
    return text


def load(spec: str, settings_path=None) -> LoadedController:
    """The controller and its settings file, or a CliError (exit 2) naming what is wrong."""
    settings = read_settings(settings_path)
    loaded = load_controller(spec, settings)
    if loaded.builtin is None and loaded.name in LAW_NAMES:
        raise CliError(f"controller {spec!r} calls itself {loaded.name!r}, the name of a built-in law; "
                       "expected another name")
    return loaded


def builtin_config(loaded: LoadedController, settings_path, config):
    """The rig controller settings a built-in law runs with: its --controller-config file, else config."""
    if loaded.builtin is None or not loaded.source.settings:
        return config
    try:
        return config_from_dict(dict(loaded.source.settings), str(settings_path))
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def check_for_cars(loaded: Iterable[LoadedController], cars, config) -> None:
    """Each plain-Python controller built and called once for each car (the settings scaled to it)."""
    for item in loaded:
        if item.builtin is not None:
            continue
        for car in cars:
            probe(item, car, 1.0 / config.for_car(car).rate_hz)
