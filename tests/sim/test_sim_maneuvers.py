"""The maneuver registry: FMVSS 126 sine with dwell, ISO 3888-2 lane change, ISO 7401 step steer, ISO 4138
steady circle, CSV steering profiles, and the one resolver the CLI and the configs go through."""
import dataclasses
import math

import numpy as np
import pytest

import sim
from runformat.run import ManeuverRecord
from sim import catalog as C
from sim import maneuvers as M

SUV = sim.load_preset("suv")
SMALL = sim.load_preset("scale10")
HW03 = {"suv": None, "scale10": None}


def _hw03(car):
    if HW03[car.name] is None:
        HW03[car.name] = sim.delta_03g(car)
    return HW03[car.name]


def _profile(maneuver, dt_s=1e-4):
    """(t, road-wheel angle, throttle) of a maneuver stepped by its driver."""
    driver = maneuver.driver()
    t = np.arange(0.0, maneuver.duration_s, dt_s)
    out = np.array([driver.update(tk, 0.0, dt_s) for tk in t])
    return t, out[:, 0], out[:, 1].astype(bool)


@pytest.mark.parametrize("car", [SUV, SMALL], ids=lambda c: c.name)
def test_sine_with_dwell_is_the_fmvss_126_profile(car):
    m = C.resolve("sine-with-dwell", car, sim.car_speed_mps(car, 80 / 3.6), handwheel_03g_rad=_hw03(car))
    ts = car.scale.time_ratio
    amp = 6.5 * _hw03(car) / car.steering.ratio
    t, d, throttle = _profile(m)
    t0, period, dwell = 0.5 * ts, ts / 0.7, 0.5 * ts

    def at(s):
        return float(np.interp(t0 + s, t, d))
    assert at(period / 4) == pytest.approx(amp, rel=1e-6)                     # first peak, to the left
    assert at(period / 2) == pytest.approx(0.0, abs=1e-3 * amp)
    held = (t >= t0 + 0.75 * period + 1e-3 * ts) & (t < t0 + 0.75 * period + dwell - 1e-3 * ts)
    assert np.all(d[held] == -amp)                                            # the 500 ms dwell at the second peak
    assert held.sum() * 1e-4 == pytest.approx(dwell, abs=3e-3 * ts)
    assert at(period + dwell + 1e-3) == 0.0 and d[-1] == 0.0                  # back to zero after 1/0.7 s + dwell
    assert d.min() == -amp and d.max() == pytest.approx(amp, rel=1e-6)
    assert throttle[t < t0].all() and not throttle[t >= t0].any()             # coasting from the first steer
    right = _profile(m.mirrored())[1]
    np.testing.assert_array_equal(right, -d)


def test_step_steer_settles_at_4_mps2_and_rises_within_0_15_s():
    u = 80 / 3.6
    res = sim.simulate(SUV, C.resolve("step-steer", SUV, u), stop_at_two_wheel_lift=False)
    ay = res["ay_mps2"]
    assert np.mean(ay[-200:]) == pytest.approx(4.0, rel=0.01)
    steer = res["steer_rad"]
    t = res["t_s"]
    amp = steer.max()
    rise = t[np.argmax(steer >= 0.9 * amp)] - t[np.argmax(steer >= 0.1 * amp)]
    assert rise <= 0.15
    assert res["speed_mps"][-1] == pytest.approx(u, rel=0.01)                 # the speed held


@pytest.mark.parametrize("car", [SUV, SMALL], ids=lambda c: c.name)
def test_steady_circle_holds_the_radius(car):
    u = sim.car_speed_mps(car, 80 / 3.6)                                    # a_y 4.9 m/s^2
    m = C.resolve("steady-circle", car, u)
    res = sim.simulate(car, m, stop_at_two_wheel_lift=False)
    radius = res["speed_mps"][-1] / res["yaw_rate_radps"][-1]
    assert radius == pytest.approx(100.0 * car.scale.length_ratio, rel=0.01)
    # the linear single-track guess alone is off by more than the tolerance: the search is needed
    guess = (car.geometry.lf_m + car.geometry.lr_m + M.understeer_gradient_rad_per_mps2(car) * u * u) / radius
    assert abs(guess / m.amplitude_rad - 1) > 0.01


def test_a_steady_target_the_car_cannot_hold_is_one_line():
    with pytest.raises(sim.ManeuverError, match=r"suv at 30 m/s: no steady state with a path of radius 20 m"):
        C.steady_steer_rad(SUV, 30.0, radius_m=20.0)


@pytest.mark.parametrize("car", [SUV, SMALL], ids=lambda c: c.name)
def test_double_lane_change_follows_the_iso_3888_2_course_open_loop(car):
    lam = car.scale.length_ratio
    x, y = M.double_lane_change_path(car)
    assert x[-1] == pytest.approx(61.0 * lam)
    w = 1.2 * max(car.geometry.track_front_m, car.geometry.track_rear_m)
    y3 = 0.5 * (1.1 * w + 0.25 * lam) + 1.0 * lam + 0.5 * (w + 1.0 * lam)
    ends = np.cumsum(M.DLC_SECTIONS_M) * lam
    mid3 = 0.5 * (ends[1] + ends[2])
    assert np.interp(mid3, x, y) == pytest.approx(y3)
    u = sim.car_speed_mps(car, 50 / 3.6)
    m = C.resolve("double-lane-change", car, u, handwheel_03g_rad=1.0)   # delta_0.3g is not used
    res = sim.simulate(car, m, stop_at_two_wheel_lift=False)
    x_car = res["x_m"] - u * m.start_s
    # open loop: within 10 % of the lane offset at the offset lane's middle, and back near the exit lane
    assert np.interp(mid3, x_car, res["y_m"]) == pytest.approx(y3, rel=0.10)
    assert abs(np.interp(ends[-1], x_car, res["y_m"]) - y[-1]) < 0.1 * y3
    assert res["speed_mps"][-1] < u                                           # throttle released on entry


def _write(tmp_path, text, name="steer.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_csv_profile_is_interpolated_linearly(tmp_path):
    path = _write(tmp_path, "t_s,steer_rad\n0.0,0.0\n0.5,0.0\n1.0,0.1\n2.0,-0.05\n\n")
    m = C.resolve(str(path), SUV, 20.0, handwheel_03g_rad=0.3, direction=-1)
    assert m.name == "steer" and m.duration_s == 2.0 and m.kind == "table"
    t, d, throttle = _profile(m, 1e-3)
    for tk, want in ((0.25, 0.0), (0.75, 0.05), (1.0, 0.1), (1.5, 0.025), (1.999, -0.05 + 0.15e-3)):
        assert np.interp(tk, t, d) == pytest.approx(-want, abs=1e-9)          # direction -1 mirrors
    assert not throttle.any()                                                # the profile starts at 0


BAD = [
    ("time,angle\n0,0\n1,0.1\n", r"steer\.csv: line 1: header 'time,angle'; expected t_s,steer_rad"),
    ("", r"steer\.csv: empty; expected a steering profile: a CSV file t_s,steer_rad"),
    ("t_s,steer_rad\n0,0\n1,0.1\n1,0.2\n", r"steer\.csv: line 4, column 't_s': 1; expected more than the previous "
                                         r"row's 1"),
    ("t_s,steer_rad\n0,0\n2,0.1\n1,0.2\n", r"steer\.csv: line 4, column 't_s': 1; expected more than the previous "
                                         r"row's 2"),
    ("t_s,steer_rad\n0,0\n1,nan\n", r"steer\.csv: line 3, column 'steer_rad': expected a finite number, got 'nan'"),
    ("t_s,steer_rad\n0,0\ninf,0.1\n", r"steer\.csv: line 3, column 't_s': expected a finite number, got 'inf'"),
    ("t_s,steer_rad\n0,0\n1,0.1x\n", r"steer\.csv: line 3, column 'steer_rad': expected a number, got '0.1x'"),
    ("t_s,steer_rad\n0,0\n1,0.1,3\n", r"steer\.csv: line 3: '1,0.1,3' has 3 fields; expected 2"),
    ("t_s,steer_rad\n-1,0\n1,0.1\n", r"steer\.csv: line 2, column 't_s': -1; expected >= 0"),
    ("t_s,steer_rad\n0,0\n1,2.0\n", r"steer\.csv: line 3, column 'steer_rad': 2; expected a road-wheel angle within"),
    ("t_s,steer_rad\n0,0\n", r"steer\.csv: 1 data rows; expected at least 2"),
    ("t_s,steer_rad\n\n0,0\n\n1,x\n", r"steer\.csv: line 5, column 'steer_rad': expected a number, got 'x'"),
]


@pytest.mark.parametrize("text,message", BAD)
def test_a_bad_csv_line_is_one_line_naming_file_line_and_value(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(sim.ManeuverError, match=message) as err:
        C.resolve(str(path), SUV, 20.0)
    assert "\n" not in str(err.value) and isinstance(err.value, sim.InputError)


def test_a_missing_csv_and_an_unknown_name_are_named(tmp_path):
    with pytest.raises(sim.ManeuverError, match=r"nope\.csv: no such file; expected a steering profile"):
        C.resolve(str(tmp_path / "nope.csv"), SUV, 20.0)
    with pytest.raises(sim.ManeuverError, match=r"unknown maneuver 'moose'; expected one of coast-down, "
                                                 r"double-lane-change, fishhook, jturn, sine-with-dwell, "
                                                 r"steady-circle, step-steer, straight-braking or a FILE\.csv"):
        C.check("moose")
    assert sim.build_maneuver("jturn", SUV, 20.0, handwheel_03g_rad=0.3) == C.jturn(SUV, 20.0, handwheel_03g_rad=0.3)


def test_a_table_maneuver_is_recorded_and_read_back(tmp_path):
    """A run directory's maneuver record carries the steering table, so a replay drives the same profile."""
    m = C.resolve("double-lane-change", SMALL, 4.0)
    back = ManeuverRecord.from_dict(json_roundtrip(ManeuverRecord.of(m).to_dict()), "maneuver")
    assert sim.Maneuver(**back.kwargs()) == m
    with pytest.raises(Exception, match=r"maneuver\.steer_table: expected a list of \[t_s, steer_rad\] pairs"):
        ManeuverRecord.from_dict({**ManeuverRecord.of(m).to_dict(), "steer_table": [[0.0, "x"]]}, "maneuver")


def json_roundtrip(doc):
    import json
    return json.loads(json.dumps(doc))


def test_froude_scaling_keeps_the_table_in_time():
    m = C.resolve("double-lane-change", SUV, 50 / 3.6)
    small = sim.scale_maneuver(m, 0.1)
    np.testing.assert_allclose(np.array(small.steer_table)[:, 0], np.array(m.steer_table)[:, 0] * math.sqrt(0.1))
    np.testing.assert_array_equal(np.array(small.steer_table)[:, 1], np.array(m.steer_table)[:, 1])


def test_a_table_with_bad_rows_is_refused():
    base = {"name": "t", "kind": "table", "speed_mps": 1.0, "duration_s": 1.0}
    with pytest.raises(ValueError, match="at least two"):
        sim.Maneuver(**base, steer_table=((0.0, 0.0),))
    with pytest.raises(ValueError, match="times must increase"):
        sim.Maneuver(**base, steer_table=((0.0, 0.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match="steer_table is for kind 'table'"):
        dataclasses.replace(C.jturn(SUV, 20.0, handwheel_03g_rad=0.3), steer_table=((0.0, 0.0), (1.0, 0.0)))


def test_straight_braking_carries_its_brake_program_into_the_record_the_scaling_and_simulate():
    """The brake program travels on the Maneuver: run.json round-trips it, Froude scaling stretches its times,
    and sim.simulate commands it through the car's map exactly as an explicit schedule of the same duties."""
    m = C.resolve("straight-braking", SMALL, 4.2)
    assert C.resolve("coast-down", SMALL, 4.2).brake_program == ()
    assert [d for _, _, d in m.brake_program] == [0.15, 0.25, 0.32]
    t = np.arange(0.0, m.duration_s, 1e-3)
    np.testing.assert_array_equal(C.straight_braking_duty(SMALL, t), np.repeat(m.brake_duty(t)[:, None], 4, axis=1))
    back = ManeuverRecord.from_dict(json_roundtrip(ManeuverRecord.of(m).to_dict()), "maneuver")
    assert sim.Maneuver(**back.kwargs()) == m
    with pytest.raises(Exception, match=r"maneuver\.brake_program: expected a list of \[on_s, off_s, duty\]"):
        ManeuverRecord.from_dict({**ManeuverRecord.of(m).to_dict(), "brake_program": [[0.0, 1.0]]}, "maneuver")
    with pytest.raises(ValueError, match="brake_program pulse"):
        dataclasses.replace(m, brake_program=((1.0, 0.5, 0.2),))
    big = sim.scale_maneuver(m, 10.0)
    np.testing.assert_allclose(np.array(big.brake_program)[:, :2], np.array(m.brake_program)[:, :2] * math.sqrt(10))
    dt = SMALL.integration.max_step_s
    n = int(round(m.duration_s / dt)) + 1
    held = SMALL.brake.duty_to_torque_Nm(C.straight_braking_duty(SMALL, np.arange(n) * dt))
    played = sim.simulate(SMALL, m, stop_at_two_wheel_lift=False)
    explicit = sim.simulate(SMALL, m, stop_at_two_wheel_lift=False, brake_command_Nm=held[:len(played["t_s"])])
    np.testing.assert_array_equal(played["speed_mps"], explicit["speed_mps"])
    coasting = sim.simulate(SMALL, dataclasses.replace(m, brake_program=()), stop_at_two_wheel_lift=False)
    assert played["speed_mps"][-1] < coasting["speed_mps"][-1] - 0.3
