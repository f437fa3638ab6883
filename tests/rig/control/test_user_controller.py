"""Controllers written in plain Python against rig.control.interface: loading by name, bad input, the SIL paths.

The differential tests tie the built-in laws' compiled path to their interface adapters
(rig.control.builtin) run as plain-Python controllers: the same run gives the same peaks, in run_sil and
in the batched SIL's Python lanes.
"""
from __future__ import annotations

import dataclasses
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

import sim
from rig.cli import EXIT_FAILED, EXIT_INPUT, main
from rig.control.config import load_config
from rig.control.interface import ControllerFault, check_torques, setting, settings
from rig.control.loading import (ENTRY_POINT_GROUP, ControllerLoadError, load_controller, probe, read_settings)
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes
from rollover.settings import ConfigError
from repo_paths import REPO
from same_peaks import assert_same_peaks

ROOT = REPO
EXAMPLES = ROOT / "examples" / "controllers"
SUV = sim.load_preset("suv")
SMALL = sim.load_preset("scale10")


def _fishhook(car, kph, duration_s):
    return sim.fishhook(car, sim.car_speed_mps(car, kph / 3.6), handwheel_03g_rad=sim.delta_03g(car),
                        duration_s=duration_s * car.scale.time_ratio)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


GOOD = """
    from dataclasses import dataclass
    from rig.control.interface import setting, settings

    @dataclass(frozen=True)
    class S:
        torque_Nm: float = setting(0.0, 0.0, 1e4, "N·m")

    class Constant:
        name = "constant"
        def __init__(self, params, config):
            self.s = settings(S, config, "constant settings")
        def reset(self):
            pass
        def update(self, est, dt_s):
            return (self.s.torque_Nm,) * 4
"""


# ---- the differential tests: compiled path against the interface adapter --------------------------------

@pytest.mark.parametrize("law,adapter,car,kph", [
    ("pid-ltr", "PidLtr", SUV, 55.0), ("fuzzy", "Fuzzy", SMALL, 50.0), ("pid-roll", "PidRoll", SUV, 50.0)])
def test_a_builtin_law_gives_the_same_peaks_compiled_and_through_its_adapter(law, adapter, car, kph):
    maneuver = _fishhook(car, kph, 2.5)
    compiled = run_sil(car, maneuver, law, seed=5, stop_at_two_wheel_lift=False).metrics()
    through = run_sil(car, maneuver, f"rig.control.builtin:{adapter}", seed=5, stop_at_two_wheel_lift=False)
    assert through.controller == adapter
    got = through.metrics()
    assert compiled["peak_brake_torque_Nm"] > 0.0  # the law brakes in this run: the comparison has teeth
    assert_same_peaks(got, compiled, 1e-12)


@pytest.mark.slow
def test_the_batched_python_lanes_give_run_sil_peaks_and_the_compiled_lanes_numbers():
    maneuver = _fishhook(SUV, 55.0, 2.0)
    adapter = load_controller("rig.control.builtin:PidLtr")
    plain = load_controller(f"{EXAMPLES / 'pid_ltr.py'}:PidLtr")
    lanes = [Lane(SUV, maneuver, "pid-ltr", seed=3), Lane(SUV, maneuver, adapter, seed=3),
             Lane(SUV, maneuver, plain, seed=3), Lane(SUV, maneuver, "none", seed=3)]
    batch = run_lanes(lanes, stop_at_two_wheel_lift=False, block_ticks=97)
    single = run_sil(SUV, maneuver, adapter, seed=3, stop_at_two_wheel_lift=False).metrics()
    compiled = batch.metrics(0)
    for i in (1, 2):
        assert_same_peaks(batch.metrics(i), compiled, 1e-9)
        assert_same_peaks(batch.metrics(i), single, 1e-9)
    assert batch.metrics(3)["peak_abs_ltr"] > compiled["peak_abs_ltr"] + 0.02  # none differs: not a copied lane


def test_the_differential_check_catches_a_law_that_differs():
    """A deliberately broken adapter (5 % more torque) no longer gives the compiled peaks."""
    from rig.control.builtin import PidLtr

    class Stronger(PidLtr):
        def update(self, estimate, dt_s):
            return super().update(estimate, dt_s) * 1.05

    maneuver = _fishhook(SUV, 55.0, 2.5)
    compiled = run_sil(SUV, maneuver, "pid-ltr", seed=5).metrics()
    broken = run_sil(SUV, maneuver, Stronger(SUV, None), seed=5).metrics()
    assert broken["peak_abs_ltr"] != pytest.approx(compiled["peak_abs_ltr"], rel=1e-9)


# ---- the safety half of allocation applies to what a controller asks for ------------------------------------

class _Asks:
    name = "asks"

    def __init__(self, torques):
        self.torques = torques

    def reset(self):
        pass

    def update(self, est, dt_s):
        return self.torques


def test_torques_above_the_cars_limits_are_capped_at_each_wheels_limit():
    from rig.control.controller import RolloverController
    from rig.control.estimation import SensorFrame
    ctrl = RolloverController(SUV, _Asks((1e9, 1e9, 1e9, 1e9)), load_config().for_car(SUV))
    frame = SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.full(4, 40.0))
    tick = ctrl.step(frame, 1e-3)
    np.testing.assert_allclose(tick.command.torque_Nm, SUV.brake.torque_max_Nm)
    assert (tick.command.duty <= 1.0).all() and (tick.command.duty > 0.0).all()
    assert tick.asked_Nm.tolist() == [1e9] * 4


def test_the_slip_limiter_derates_a_locking_wheel_a_controller_asks_to_brake():
    from rig.control.controller import RolloverController
    from rig.control.estimation import SensorFrame
    ctrl = RolloverController(SUV, _Asks((500.0, 500.0, 500.0, 500.0)), load_config().for_car(SUV))
    wheels = np.full(4, 40.0)
    ctrl.step(SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), wheels), 1e-3)
    wheels[0] = 0.0  # front left locked: slip -1
    tick = ctrl.step(SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), wheels), 1e-3)
    assert tick.command.torque_Nm[0] == 0.0 and tick.command.duty[0] == 0.0
    assert tick.command.torque_Nm[1] == pytest.approx(500.0)


@pytest.mark.parametrize("value,says", [
    ((1.0, 2.0, 3.0), "shape (3,)"), ((1.0, math.nan, 0.0, 0.0), "finite"), ((0.0, -1.0, 0.0, 0.0), ">= 0"),
    ((math.inf, 0.0, 0.0, 0.0), "finite"), ("abcd", "expected four"), (None, "expected four"), (5.0, "shape ()")])
def test_a_result_that_is_not_four_finite_torques_is_a_fault_naming_the_controller(value, says):
    with pytest.raises(ControllerFault, match="controller asks") as err:
        check_torques("asks", value, np.zeros(4))
    assert says in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("value", [(0.0, math.nan, 0.0, 0.0), (1.0, 2.0), (0.0, 0.0, -3.0, 0.0)])
def test_the_sil_stops_on_a_bad_result_in_both_paths(value):
    maneuver = _fishhook(SUV, 50.0, 1.0)
    with pytest.raises(ControllerFault, match="controller asks"):
        run_sil(SUV, maneuver, _Asks(value))

    class Loaded:  # a lane's controller: built per lane, like a LoadedController
        name, builtin = "asks", None

        def build(self, params):
            return _Asks(value)
    with pytest.raises(ControllerFault, match="controller asks"):
        run_lanes([Lane(SUV, maneuver, Loaded())])


def test_an_exception_in_update_is_a_fault_naming_the_controller():
    class Raises(_Asks):
        def update(self, est, dt_s):
            raise ZeroDivisionError("division by zero")
    with pytest.raises(ControllerFault, match=r"controller asks raised ZeroDivisionError: division by zero"):
        run_sil(SUV, _fishhook(SUV, 50.0, 1.0), Raises(None))


# ---- loading by name ---------------------------------------------------------------------------------------

def test_a_file_class_loads_with_its_provenance(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, "const.py", GOOD)
    loaded = load_controller("const.py:Constant", {"torque_Nm": 12.0})
    src = loaded.source
    assert (src.name, src.kind, src.origin, src.settings) == ("constant", "file", "const.py", {"torque_Nm": 12.0})
    import hashlib
    assert src.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert probe(loaded, SUV, 1e-3).update(None, 1e-3) == (12.0,) * 4


def test_a_module_class_and_a_builtin_load_by_name():
    assert load_controller("rig.control.builtin:Fuzzy").source.kind == "module"
    builtin = load_controller("fuzzy")
    assert builtin.builtin == "fuzzy" and builtin.source.sha256 is None


def test_an_entry_point_registered_by_an_installed_package_loads(tmp_path, monkeypatch):
    pkg = tmp_path / "mylaws"
    pkg.mkdir()
    _write(pkg, "__init__.py", GOOD)
    dist = tmp_path / "mylaws-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mylaws\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nmy-constant = mylaws:Constant\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    loaded = load_controller("my-constant", {"torque_Nm": 1.0})
    assert (loaded.source.kind, loaded.source.origin, loaded.name) == ("entry-point", "mylaws:Constant", "constant")
    with pytest.raises(ControllerLoadError, match="my-constant"):   # the unknown-name message lists it
        load_controller("my-constnat")


def test_a_loaded_controller_pickles_as_its_spec_and_is_refused_if_its_file_changed(tmp_path, monkeypatch):
    import pickle
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, "const.py", GOOD)
    loaded = load_controller("const.py:Constant", {"torque_Nm": 3.0})
    again = pickle.loads(pickle.dumps(loaded))
    assert again.source == loaded.source and again.cls is loaded.cls
    data = pickle.dumps(loaded)
    path.write_text(path.read_text() + "\n# edited\n")
    with pytest.raises(ControllerLoadError, match="SHA-256"):
        pickle.loads(data)


NOT_A_CLASS = "Constant = 3\n"
NO_UPDATE = "class Constant:\n    def __init__(self, params, config): pass\n    def reset(self): pass\n"
FAILS_IMPORT = "import no_such_module_anywhere\n"
BAD_CTOR = "class Constant:\n    def __init__(self): pass\n    def reset(self): pass\n    def update(self, e, d): pass\n"
RETURNS_NAN = GOOD.replace("return (self.s.torque_Nm,) * 4", "return (float('nan'),) * 4")


@pytest.mark.parametrize("spec,source,settings,says", [
    ("nope", None, None, ("unknown controller 'nope'", "pid-ltr", "FILE.py:Class")),
    ("missing.py:Constant", None, None, ("missing.py", "no such file")),
    ("c.py:Constant", FAILS_IMPORT, None, ("c.py", "ModuleNotFoundError", "no_such_module_anywhere")),
    ("c.py:Nothing", GOOD, None, ("c.py", "'Nothing'")),
    ("c.py:Constant", NOT_A_CLASS, None, ("is int", "expected a class")),
    ("c.py:Constant", NO_UPDATE, None, ("has no update", "reset() and update(estimate, dt_s)")),
    ("no_such_pkg.mod:Constant", None, None, ("no module named 'no_such_pkg'",)),
    ("c.py:Constant", GOOD, {"torque": 1.0}, ("constant settings", "torque")),
    ("c.py:Constant", GOOD, {"torque_Nm": 1e9}, ("torque_Nm", "1000000000.0", "[0, 10000]")),
    ("c.py:Constant", GOOD, {"torque_Nm": "x"}, ("torque_Nm", "a number")),
    ("c.py:Constant", BAD_CTOR, None, ("constructing it", "TypeError")),
    ("c.py:Constant", RETURNS_NAN, None, ("nan", "level car at rest")),
])
def test_bad_controller_input_is_one_line_naming_it(spec, source, settings, says, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if source is not None:
        _write(tmp_path, "c.py", source)
    with pytest.raises((ControllerLoadError, ConfigError)) as err:
        probe(load_controller(spec, settings), SUV, 1e-3)
    text = str(err.value)
    assert "\n" not in text
    for part in says:
        assert part in text, (part, text)


def test_settings_are_as_strict_as_the_projects_own():
    @dataclasses.dataclass(frozen=True)
    class S:
        gain: float = setting(1.0, 0.0, 10.0, "N·m", "the gain")
    assert settings(S, {"gain": 2}, "f.toml").gain == 2.0
    with pytest.raises(ConfigError, match=r"f.toml.*gain.*\[0, 10\] N·m"):
        settings(S, {"gain": 11.0}, "f.toml")
    with pytest.raises(ConfigError, match=r"f.toml.*gian"):
        settings(S, {"gian": 1.0}, "f.toml")
    with pytest.raises(ConfigError, match="expected a table"):
        settings(S, [1, 2], "f.toml")


def test_read_settings_names_the_file(tmp_path):
    with pytest.raises(ControllerLoadError, match="no such file"):
        read_settings(tmp_path / "absent.toml")
    (tmp_path / "bad.toml").write_text("[x\n")
    with pytest.raises(ControllerLoadError, match="bad.toml: not TOML"):
        read_settings(tmp_path / "bad.toml")


# ---- the command line --------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,says", [
    (["--controller", "nope"], "unknown controller 'nope'"),
    (["--controller", "absent.py:X"], "absent.py"),
    (["--controller", "c.py:Constant", "--controller-config", "s.toml"], "torque_Nm"),
    (["--controller", "c.py:Constant", "--controller-config", "absent.toml"], "absent.toml"),
    (["--controller", "pid-ltr", "--controller-config", "s.toml"], "s.toml"),
    (["--controller", "c.py:Constant", "--controller-config", "s.toml", "--sweep"], "torque_Nm"),
    (["--monte-carlo", "2", "--mc-controllers", "none", "nope"], "unknown controller 'nope'"),
])
def test_rig_sil_refuses_a_bad_controller_before_any_work(argv, says, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "c.py", GOOD)
    (tmp_path / "s.toml").write_text("torque_Nm = -1.0\n")
    assert main(["sil", "--out", "out", *argv]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert not (tmp_path / "out").exists() and not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_rig_sil_runs_a_file_controller_and_records_its_source(tmp_path, monkeypatch, capsys):
    import json
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "c.py", GOOD)
    (tmp_path / "s.toml").write_text("torque_Nm = 0.05\n")
    assert main(["sil", "--car", "scale10", "--controller", "c.py:Constant", "--controller-config", "s.toml",
                 "--out", "out"]) == 0
    out = capsys.readouterr().out
    assert "SIL constant on scale10" in out
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert doc["controller"] == "constant"
    assert doc["controller_source"]["origin"] == "c.py" and doc["controller_source"]["settings"] == {"torque_Nm": 0.05}
    assert doc["metrics"]["peak_brake_torque_Nm"] > 0.0


def test_rig_sil_a_controller_that_faults_mid_run_fails_with_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "c.py", GOOD.replace("return (self.s.torque_Nm,) * 4",
                                          "return (0.0,) * 4 if abs(est.roll_rad) < 0.01 else (-1.0,) * 4"))
    assert main(["sil", "--controller", "c.py:Constant"]) == EXIT_FAILED
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "controller constant returned" in err and ">= 0" in err


# ---- the examples ------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("spec", ["lqr.py:LqrRollYaw", "sliding_mode.py:SlidingModeLtr"])
def test_each_example_cuts_the_suv_fishhooks_peak_ltr(spec):
    maneuver = _fishhook(SUV, 55.0, 3.0)
    base = run_sil(SUV, maneuver, "none", stop_at_two_wheel_lift=False).metrics()
    run = run_sil(SUV, maneuver, load_controller(f"{EXAMPLES}/{spec}"), stop_at_two_wheel_lift=False).metrics()
    assert run["peak_abs_ltr"] < 0.95 * base["peak_abs_ltr"]
    assert run["peak_brake_torque_Nm"] <= max(SUV.brake.torque_max_Nm) + 1e-9


def test_a_small_monte_carlo_runs_an_example_beside_a_builtin(tmp_path):
    from rig.studies.monte_carlo import Study, run_study
    from rig.studies.uncertainty import default_uncertainty
    loaded = load_controller(f"{EXAMPLES}/sliding_mode.py:SlidingModeLtr")
    study = Study("scale10", default_uncertainty("scale10"), 2, speeds_kph=(50.0,),
                  controllers=("none", loaded.name), custom=(loaded,), duration_s=2.0)
    table = run_study(study, progress=False)
    rows = table.to_pylist()
    assert [r["controller"] for r in rows] == ["none", loaded.name] * 2
    for none, own in zip(rows[::2], rows[1::2]):
        assert own["peak_abs_ltr"] < none["peak_abs_ltr"] and own["peak_brake_torque_Nm"] > 0.0
    assert loaded.name in table.schema.metadata[b"controller_sources"].decode()
