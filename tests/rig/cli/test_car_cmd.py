"""`rig car`: the template loads as the preset it is valued from; the tools print the car-file lines their
formula gives (sim.measure) and refuse bad input in one line."""
import dataclasses
import math
import tomllib

import numpy as np
import pytest

import sim
from rig.cli import main


def test_the_template_is_a_commented_car_file_that_loads_as_its_preset(tmp_path, capsys):
    out = tmp_path / "my_car.toml"
    assert main(["car", "template", "--out", str(out)]) == 0
    text = out.read_text()
    car = sim.load_car(str(out))
    ref = sim.load_preset("scale10")
    assert dataclasses.replace(car, name=ref.name, description=ref.description) == ref
    # every parameter has a comment line above it, with its unit where it has one
    lines = text.splitlines()
    keys = [i for i, ln in enumerate(lines) if "=" in ln and not ln.startswith("#") and not ln.startswith("[")]
    assert all(lines[i - 1].startswith("#") for i in keys[2:])  # after name and description
    assert "# total mass m; [kg]; > 0; required -- measure: four scales" in text
    assert "[imu]" in text and "[esc]" in text and "servo_command_points = []" in text
    assert main(["car", "template", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_cg_height_prints_the_lines_to_paste(capsys):
    L, lf, h, r, m = 0.25, 0.11, 0.075, 0.034, 2.5
    front, rear = m * (L - lf) / L, m * lf / L
    theta = math.radians(20)
    lf_lift = lf * math.cos(theta) - (h - r) * math.sin(theta)
    lifted = m * (L * math.cos(theta) - lf_lift) / (L * math.cos(theta))
    assert main(["car", "cg-height", "--wheelbase-m", str(L), "--loads-kg", *(str(v) for v in
                 (front / 2, front / 2, rear / 2, rear / 2)), "--lift-m", str(L * math.sin(theta)),
                 "--lifted-front-kg", repr(lifted), "--wheel-radius-m", str(r)]) == 0
    doc = tomllib.loads(capsys.readouterr().out)
    assert doc["geometry"]["cg_height_m"] == pytest.approx(h, rel=1e-5)
    assert doc["geometry"]["cg_to_front_axle_m"] == pytest.approx(lf, rel=1e-5)


def test_roll_decay_from_a_csv(tmp_path, capsys):
    car = sim.load_preset("scale10")
    wn, zeta = 2 * math.pi * car.roll_natural_frequency_hz, car.roll_damping_ratio
    t = np.arange(0, 1.0, 1e-3)
    roll = 0.05 * np.exp(-zeta * wn * t) * np.cos(wn * math.sqrt(1 - zeta ** 2) * t)
    path = tmp_path / "decay.csv"
    path.write_text("t_s,roll_rad\n" + "".join(f"{a:.6f},{b:.9g}\n" for a, b in zip(t, roll)))
    assert main(["car", "roll-decay", str(path), "--car", "scale10"]) == 0
    doc = tomllib.loads(capsys.readouterr().out)
    s = car.suspension
    assert doc["suspension"]["roll_stiffness_front_Nm_per_rad"] == pytest.approx(s.roll_stiffness_front_Nm_per_rad,
                                                                                 rel=0.02)
    damping = doc["suspension"]["roll_damping_front_Nms_per_rad"] + doc["suspension"]["roll_damping_rear_Nms_per_rad"]
    assert damping == pytest.approx(s.roll_damping_Nms_per_rad, rel=0.05)  # the split is --front-share's
    path.write_text("t_s,roll\n0,1\n")
    assert main(["car", "roll-decay", str(path), "--car", "scale10"]) == 2
    assert "no column 'roll_rad'" in capsys.readouterr().err
    path.write_text("t_s,roll_rad\n0,x\n")
    assert main(["car", "roll-decay", str(path), "--car", "scale10"]) == 2
    assert "line 2, column 'roll_rad': expected a number, got 'x'" in capsys.readouterr().err


def test_inertia_roll_reduced_to_the_sprung_mass(capsys):
    assert main(["car", "inertia", "bifilar", "--mass-kg", "2.5", "--wire-length-m", "1", "--period-s", "1.2",
                 "--wire-spacing-m", "0.1", "--axis", "roll", "--car", "scale10"]) == 0
    out = capsys.readouterr().out
    whole = 2.5 * 9.81 * 0.01 * 1.44 / (16 * math.pi ** 2)
    assert f"{whole:.6g}" in out and tomllib.loads(out.split("\n", 1)[1])["inertia"]["roll_sprung_kgm2"] < whole
    assert main(["car", "inertia", "trifilar", "--mass-kg", "2.5", "--wire-length-m", "1", "--period-s", "1"]) == 2
    assert "needs --radius-m" in capsys.readouterr().err
