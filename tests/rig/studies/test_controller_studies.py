"""Plain-Python controllers in the SIL sweep and in `rig tune`: the sweep runs one beside the built-in laws (as
Python lanes of the batched SIL) and records its source; tune writes ZN gains as the settings of a controller that
declares `tunable_loop`, the same gains it gives the built-in law it mirrors, and refuses any other in one line."""
import json
import textwrap
import tomllib

import pytest

from rig.cli import EXIT_INPUT, main
from rig.control.config import load_config
from rig.control.loading import load_controller
from rig.control.tuning import steady_cornering, tune

import sim
from repo_paths import REPO

EXAMPLE = REPO / "examples" / "controllers" / "pid_ltr.py"


@pytest.mark.slow
def test_the_sweep_runs_a_plain_python_pid_beside_the_compiled_one_and_finds_the_same_lift_speed(tmp_path, capsys):
    argv = ["sil", "--sweep", "--car", "suv", "--controller", f"{EXAMPLE}:PidLtr", "--from-kph", "50",
            "--to-kph", "80", "--step-kph", "30", "--resolution-kph", "10", "--processes", "1", "--out", str(tmp_path)]
    assert main(argv) == 0
    study = json.loads((tmp_path / "sweep.json").read_text())
    rows = {(r["maneuver"], r["controller"]): r for r in study["results"]}
    for maneuver in ("fishhook", "jturn"):
        py, compiled = rows[(maneuver, "py-pid-ltr")], rows[(maneuver, "pid-ltr")]
        assert (py["rollover_speed_kph"], py["highest_safe_kph"]) == (compiled["rollover_speed_kph"],
                                                                      compiled["highest_safe_kph"])
    assert study["controller_sources"]["py-pid-ltr"]["sha256"] and "py-pid-ltr" in capsys.readouterr().out


@pytest.mark.slow
def test_tune_writes_a_plain_python_pids_settings_with_the_builtin_laws_gains(tmp_path, capsys):
    out = tmp_path / "py.toml"
    assert main(["tune", "--car", "scale10", "--controller", f"{EXAMPLE}:PidLtr", "--out", str(out)]) == 0
    settings = tomllib.loads(out.read_text())
    car = sim.load_preset("scale10")
    config = load_config().for_car(car)
    want = tune(car, config, "ltr", point=steady_cornering(car, sim.car_speed_mps(car, 50 / 3.6), 0.5 * sim.G_MPS2))
    assert set(settings) == {"kp", "ki", "kd"}
    assert abs(settings["kp"] / want.gains.kp - 1) < 1e-9 and abs(settings["kd"] / want.gains.kd - 1) < 1e-9
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["controller_source"]["name"] == "py-pid-ltr" and doc["loops"]["ltr"]["kp"] == settings["kp"]
    # the file is the controller's settings: the controller takes it back
    assert load_controller(f"{EXAMPLE}:PidLtr", settings).build(car).kp == settings["kp"]


def test_tune_refuses_a_controller_without_a_tunable_loop_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.py").write_text(textwrap.dedent("""
        class Brake:
            def __init__(self, params, config): pass
            def reset(self): pass
            def update(self, est, dt_s): return (0.0, 0.0, 0.0, 0.0)
    """))
    assert main(["tune", "--car", "scale10", "--controller", "c.py:Brake"]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tunable_loop" in err and "kp, ki, kd" in err, err
    assert main(["tune", "--car", "scale10", "--controller", "fuzzy"]) == EXIT_INPUT
    assert "without PID gains" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
