"""8-DOF model behaviour: the unit tests of spec 11.3 and the magnitudes of spec 10."""
import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

import sim

KPH = 1 / 3.6


@pytest.fixture(scope="module")
def suv():
    return sim.load_preset("suv")


@pytest.fixture(scope="module")
def hw03(suv):
    return sim.delta_03g(suv)


def settle(params, speed_mps, steer_rad, duration_s=8.0):
    """The last sample of a steady turn with the speed held."""
    res = sim.simulate(params, sim.steady_turn(params, speed_mps, steer_rad, duration_s),
                       stop_at_two_wheel_lift=False)
    return res, -1


def test_zero_input_straight_coast_keeps_speed(suv):
    model = sim.Model(suv)
    x = model.initial_state(13.0)
    for _ in range(2000):
        x = model.step(x, sim.Inputs(), 0.001)
    y = model.outputs(x)
    assert y.speed_mps == pytest.approx(13.0, abs=1e-9)
    assert abs(y.roll_rad) < 1e-12 and abs(y.yaw_rate_radps) < 1e-12
    np.testing.assert_allclose(y.normal_force_N, suv.static_normal_force_N, rtol=1e-9)


def test_step_substeps_match_fine_steps(suv):
    model = sim.Model(suv)
    u = sim.Inputs(steer_rad=0.05)
    x_coarse = model.step(model.initial_state(12.0), u, 0.004)
    x_fine = model.initial_state(12.0)
    for _ in range(4):
        x_fine = model.step(x_fine, u, 0.001)
    np.testing.assert_allclose(x_coarse, x_fine, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("maneuver", ["jturn", "fishhook"])
def test_mirror_symmetry(suv, hw03, maneuver):
    left = sim.simulate(suv, sim.build_maneuver(maneuver, suv, 50 * KPH, handwheel_03g_rad=hw03))
    right = sim.simulate(suv, sim.build_maneuver(maneuver, suv, 50 * KPH, handwheel_03g_rad=hw03,
                                                 direction=-1))
    for name in ("lateral_velocity_mps", "yaw_rate_radps", "roll_rad", "roll_rate_radps", "ltr", "ay_mps2"):
        np.testing.assert_allclose(right[name], -left[name], atol=1e-9 * np.abs(left[name]).max())
    np.testing.assert_allclose(right["speed_mps"], left["speed_mps"], rtol=1e-10)
    np.testing.assert_allclose(right["normal_force_fl_N"], left["normal_force_fr_N"], rtol=1e-9)


def test_steady_roll_equals_the_roll_gradient(suv):
    res, k = settle(suv, 50 * KPH, 0.05)
    ay = res["ay_mps2"][k]
    assert 0.3 * sim.G_MPS2 < ay < 0.7 * sim.G_MPS2
    assert res["roll_rad"][k] == pytest.approx(suv.roll_gradient_rad_per_mps2 * ay, rel=0.01)


@pytest.mark.parametrize("roll_axis_m", [0.0, 0.25])
def test_steady_ltr_equals_the_ay_roll_estimate(suv, roll_axis_m):
    g = suv.geometry
    car = replace(suv, geometry=replace(g, track_rear_m=g.track_front_m,
                                        roll_axis_height_front_m=roll_axis_m,
                                        roll_axis_height_rear_m=roll_axis_m))
    res, k = settle(car, 50 * KPH, 0.05)
    estimate = sim.ltr_estimate(car, res["ay_mps2"][k], res["roll_rad"][k])
    assert res["ltr"][k] > 0.3
    assert res["ltr"][k] == pytest.approx(estimate, rel=0.01)


def test_yaw_rate_gain_matches_the_linear_bicycle_at_0p1g(suv):
    u = 50 * KPH
    g, m = suv.geometry, suv.mass.total_kg
    wb = g.wheelbase_m
    k_us = (m * sim.G_MPS2 * g.lr_m / wb / (2 * suv.tire.cornering_stiffness_front_N_per_rad)
            - m * sim.G_MPS2 * g.lf_m / wb / (2 * suv.tire.cornering_stiffness_rear_N_per_rad))
    delta = (wb + k_us * u * u / sim.G_MPS2) * 0.1 * sim.G_MPS2 / u ** 2
    res, k = settle(suv, u, delta)
    assert res["ay_mps2"][k] / sim.G_MPS2 == pytest.approx(0.1, rel=0.05)
    bicycle_gain = u / (wb + k_us * u * u / sim.G_MPS2)
    assert res["yaw_rate_radps"][k] / delta == pytest.approx(bicycle_gain, rel=0.05)


def test_locked_wheels_stay_finite_and_slide_at_mu_g(suv):
    man = sim.Maneuver(name="brake", kind="ramp_hold", speed_mps=15.0, duration_s=1.0,
                       amplitude_rad=0.0, hold_s=1e9)
    n = int(round(man.duration_s / 0.001)) + 1
    res = sim.simulate(suv, man, brake_command_Nm=np.full((n, 4), 1e5))
    assert np.all(np.isfinite(res.data))
    slip = res.wheel("slip_ratio_{w}")[-1]
    assert np.all(slip < -0.9)                              # locked
    assert -res["ax_mps2"][-1] == pytest.approx(suv.tire.mu * sim.G_MPS2, rel=0.1)
    assert np.all(res.wheel("wheel_speed_{w}_radps") > -1.0)


def test_wheel_lift_is_clipped_flagged_and_stops_the_run(suv):
    man = replace(sim.fishhook(suv, 80 * KPH, handwheel_03g_rad=0.0), amplitude_rad=math.radians(15))
    res = sim.simulate(suv, man)
    pk = res.peaks()
    assert pk["two_wheel_lift"] and pk["wheel_lift"]
    assert pk["wheel_lift_time_s"] <= pk["two_wheel_lift_time_s"]
    assert res.t_s[-1] == pytest.approx(pk["two_wheel_lift_time_s"])
    assert np.all(res.wheel("normal_force_{w}_N") >= 0.0)
    assert np.all(np.abs(res["ltr"]) <= 1.0 + 1e-12)
    lifted = res.wheel("wheel_lifted_{w}")[-1] > 0
    assert np.all(res.wheel("tire_fy_{w}_N")[-1][lifted] == 0.0)


def test_delta_03g_and_fishhook_timing_match_the_check_model(suv, hw03):
    assert math.degrees(hw03) == pytest.approx(16.6, abs=0.4)
    res = sim.simulate(suv, sim.fishhook(suv, 50 * KPH, handwheel_03g_rad=hw03))
    after_start = res.peaks()["countersteer_time_s"] - 0.5
    assert 0.30 <= after_start <= 0.40
    assert np.abs(res["drive_torque_fl_Nm"][res.t_s > 0.5]).max() == 0.0   # throttle off


@pytest.mark.parametrize("maneuver, kph, roll_deg, ltr", [
    ("jturn", 40, 3.61, 0.76), ("jturn", 50, 4.22, 0.88),
    ("fishhook", 40, 3.41, 0.73), ("fishhook", 50, 3.93, 0.83),
])
def test_open_loop_peaks_land_in_spec_magnitudes(suv, hw03, maneuver, kph, roll_deg, ltr):
    pk = sim.simulate(suv, sim.build_maneuver(maneuver, suv, kph * KPH, handwheel_03g_rad=hw03)).peaks()
    roll = math.degrees(pk["peak_roll_rad"])
    assert 3.0 <= roll <= 6.0
    if kph == 50:
        assert 0.7 <= pk["peak_abs_ltr"] <= 1.0
    # the independent check model of spec 10.2, within 5 %
    assert roll == pytest.approx(roll_deg, rel=0.05)
    assert pk["peak_abs_ltr"] == pytest.approx(ltr, rel=0.05)
    assert not pk["wheel_lift"]


def test_brake_actuator_lag_rate_saturation_delay():
    b = replace(sim.load_preset("suv").brake, delay_s=0.02)
    act = sim.BrakeActuator(b, 0.001)
    out = [act.step(np.array([5000.0, 0.0, -10.0, 500.0])) for _ in range(1000)]
    out = np.array(out)
    assert np.all(out[:20] == 0.0)                                # transport delay
    assert out[-1, 0] == pytest.approx(b.torque_max_front_Nm, rel=1e-4)   # saturation
    assert np.all(out[:, 0] <= b.torque_max_front_Nm)
    assert out[-1, 1] == 0.0 and out[-1, 2] == 0.0                # never negative
    assert np.max(np.diff(out[:, 0])) <= b.rate_limit_Nm_per_s * 0.001 + 1e-9
    k63 = np.argmax(out[:, 3] >= 500 * (1 - math.exp(-1)))        # first-order lag
    assert (k63 - 20) * 0.001 == pytest.approx(b.time_constant_s, abs=0.002)
    act.reset()
    assert np.all(act.torque_Nm == 0.0)


def test_braking_to_rest_then_releasing_leaves_the_car_at_rest():
    """Near standstill the wheel-spin mode is far stiffer than at speed (spec 1.5); the step adapts."""
    car = sim.load_preset("scale10")
    model, act = sim.Model(car), sim.BrakeActuator(car.brake, 0.001)
    x = model.initial_state(1.0)
    for k in range(3000):
        tb = act.step(0.3 * car.brake.torque_max_Nm if k < 500 else np.zeros(4))
        x = model.step(x, sim.Inputs(brake_torque_Nm=tb), 0.001)
    y = model.outputs(x)
    assert abs(y.speed_mps) < 1e-3
    assert abs(y.ax_mps2) < 1e-3
    assert np.all(np.abs(y.wheel_speed_radps) < 0.05)


def _straight_brake(car, torque_Nm, dt_s, seconds=0.5, speed_mps=15.0):
    """Delivered torque (no actuator) on all four wheels from speed_mps; the state at `seconds`."""
    t = np.array([0.0, seconds])
    res = sim.simulate_inputs(car, t, np.zeros(2), speed_mps, brake_torque_Nm=np.tile(torque_Nm, (2, 1)),
                              dt_s=dt_s)
    return res.wheel("wheel_speed_{w}_radps")[-1], res.wheel("slip_ratio_{w}")[-1], res["speed_mps"][-1]


BRAKE_SCALES = np.linspace(1.0, 10.0, 37)


@pytest.mark.slow  # 16 braking runs at a 50x finer step per preset
@pytest.mark.parametrize("preset", ["suv", "scale10"])
def test_locked_wheel_state_does_not_depend_on_the_step(preset):
    """Brake torque up to 10x the preset maximum: the locked wheel at the car's max step equals a 50x finer step."""
    car = sim.load_preset(preset)
    coarse_dt = car.integration.max_step_s
    for scale, wheels in itertools.product(BRAKE_SCALES, ([1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 0.0, 0.0])):
        torque = scale * car.brake.torque_max_Nm * np.array(wheels)
        om_c, sig_c, u_c = _straight_brake(car, torque, coarse_dt)
        om_f, sig_f, u_f = _straight_brake(car, torque, coarse_dt / 50)
        assert np.all(sig_f[torque > 0] < -0.95), scale          # really locked
        np.testing.assert_allclose(om_c, om_f, rtol=0.01, err_msg=f"{scale}x {wheels}")
        np.testing.assert_allclose(sig_c, sig_f, rtol=0.01, err_msg=f"{scale}x {wheels}")
        assert u_c == pytest.approx(u_f, rel=1e-3)


def test_step_choice_judged_only_at_the_step_start_makes_a_half_locked_wheel():
    """The broken variant the test above guards against: stiffness judged at the step's start (dt = 0 reach)."""
    from sim import kernel as K
    car = sim.load_preset("suv")
    P = K.pack_params(car)
    ws, aux, out = np.empty((6, K.NWS)), np.empty(K.NAUX), np.empty(K.NX)
    dt = 0.001
    wrong = 0
    for scale in (4.33, 5.0, 6.67):                     # the front-right wheel alone
        tb = np.array([0.0, scale * car.brake.torque_max_front_Nm, 0.0, 0.0])
        x = sim.Model(car).initial_state(15.0)
        for _ in range(500):
            n = max(1, int(math.ceil(dt / K.stable_step(x, tb, np.zeros(4), P, 0.0) - 1e-9)))
            for _ in range(n):
                K.rk4_step(x, 0.0, tb, np.zeros(4), P, dt / n, ws, aux, out)
                x = out.copy()
        om_ok = _straight_brake(car, tb, dt / 50)[0]
        wrong += not np.allclose(x[K.OM:K.OM + 4], om_ok, rtol=0.01)
    assert wrong >= 2


def test_roll_peak_is_continuous_in_load_sensitivity_at_zero(suv, hw03):
    """SUV 50 km/h fishhook: kappa = 0 and 1e-6 give the same roll peak within 0.1 % (was 3.70 vs 4.13 deg)."""
    man = sim.fishhook(suv, 50 * KPH, handwheel_03g_rad=hw03)
    roll = [sim.simulate(replace(suv, tire=replace(suv.tire, load_sensitivity=k)), man).peaks()["peak_roll_rad"]
            for k in (0.0, 1e-6)]
    assert roll[0] == pytest.approx(roll[1], rel=1e-3)


def _fishhook_inputs(car, seconds=2.0):
    """A steer and brake-command schedule on the car's grid: a steer reversal, a pulse on the outer wheels."""
    dt = car.integration.max_step_s
    t = np.arange(int(seconds / dt)) * dt
    steer = 0.3 * np.sin(2 * np.pi * 0.8 * t)
    brake = np.zeros((t.size, 4))
    brake[(t > 0.6) & (t < 1.2)] = [0.0, 0.6, 0.0, 0.6] * car.brake.torque_max_Nm
    return t, dt, steer, brake


@pytest.mark.parametrize("preset", ["suv", "scale10"])
def test_input_run_in_pieces_equals_one_run(preset):
    """sim.InputRun (the rig's live twin) advanced in uneven pieces equals the kernel's whole run with its own
    actuator (run_one, use_actuator=True: simulate_inputs' path before InputRun), bit for bit; an InputRun
    whose actuator restarts each piece (the fault the carried state guards against) does not."""
    from sim import kernel as K
    car = sim.load_preset(preset)
    t, dt, steer, brake = _fishhook_inputs(car)
    speed = 8.0 if preset == "scale10" else 20.0
    n = t.size
    rec = np.zeros((n, K.NREC))
    man = sim.Maneuver(name="prescribed", kind="prescribed", speed_mps=speed, duration_s=t[-1])
    x0 = sim.Model(car).initial_state(speed)
    K.run_one(K.pack_params(car), man.pack(), x0, dt, n, steer, brake, np.zeros((0, 4)), True, rec, 1,
              np.zeros(K.NPK), False)
    whole = sim.simulate.__globals__["_angles"](rec)

    cuts = [0, 1, 7, *(int(s / dt) for s in (0.3, 0.301, 0.65, 0.9, 1.25)), n]  # cuts inside the brake pulse
    run = sim.InputRun(car, speed, dt)
    pieces = np.concatenate([run.advance(steer[a:b], brake[a:b])[0] for a, b in zip(cuts, cuts[1:])])
    assert pieces.shape == whole.shape
    np.testing.assert_array_equal(pieces[:, 1:], whole[:, 1:])
    np.testing.assert_allclose(pieces[:, 0], t, rtol=0, atol=1e-12)
    one = sim.simulate_inputs(car, t, steer, speed, brake_torque_Nm=brake, through_actuator=True, dt_s=dt)
    np.testing.assert_array_equal(one.data[:, 1:], whole[:, 1:])

    broken, state = [], None
    for a, b in zip(cuts, cuts[1:]):
        r = sim.InputRun(car, speed, dt)  # a fresh actuator each piece
        if state is not None:
            r.x = state  # the vehicle state carried, as it should be
        broken.append(r.advance(steer[a:b], brake[a:b])[0])
        state = r.x
    broken = np.concatenate(broken)
    np.testing.assert_array_equal(broken[:cuts[2], 1:], whole[:cuts[2], 1:])  # the same until the first cut
    assert not np.array_equal(broken[:, 1:], whole[:, 1:])
