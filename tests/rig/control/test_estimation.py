"""Estimator on synthetic sensor data: noise, bias, quantisation, latency; no model states inside."""
import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

import sim
from rig.control.estimation import ES_STEP, EstimatorConfig, Estimator, calibrate, roll_inertia_ltr_per_radps2
from firmware_proto.sensors import SensorConfig, Sensors
from rig.control.sensors import REFERENCE_SENSORS
from rig.studies.sil import sense

DT = 1e-3
SUV = sim.load_preset("suv")
HALF_TRACK = 0.5 * np.array([SUV.geometry.track_front_m] * 2 + [SUV.geometry.track_rear_m] * 2)
SIDE = np.array([1.0, -1.0, 1.0, -1.0])


def truth(t, speed=13.9, slip=(0.0, 0.0, 0.0, 0.0), wobble=0.3):
    """A synthetic turn: yaw rate and roll build up smoothly, consistent kinematics (a_y = u r)."""
    ramp = 0.5 * (1.0 - math.cos(math.pi * min(max(t - 1.0, 0.0), 1.0)))
    swing = wobble * math.sin(2 * math.pi * 1.5 * t) * (t > 1.0)
    r = 0.5 * ramp
    roll = math.radians(3.5) * (ramp + swing)
    p = math.radians(3.5) * (0.5 * math.pi * math.sin(math.pi * min(max(t - 1.0, 0.0), 1.0)) * (1 < t < 2)
                             + wobble * 2 * math.pi * 1.5 * math.cos(2 * math.pi * 1.5 * t) * (t > 1.0))
    v_wheel = speed - SIDE * r * HALF_TRACK
    omega = v_wheel * (1.0 + np.asarray(slip)) / SUV.wheel.radius_m
    return SimpleNamespace(roll_rad=roll, roll_rate_radps=p, yaw_rate_radps=r, ax_mps2=0.0, ay_mps2=speed * r,
                           wheel_speed_radps=omega)


def run(sensors: SensorConfig, duration_s=4.0, config=EstimatorConfig(), **kw):
    model = Sensors(dataclasses.replace(sensors, seed=3))
    bias_frames = [sense(model, (k - 1000) * DT, truth(0.0, **kw)) for k in range(1000)]
    est = Estimator(SUV, config, calibrate(bias_frames))
    rows = []
    for k in range(int(duration_s / DT)):
        y = truth(k * DT, **kw)
        rows.append((y, est.update(sense(model, k * DT, y), DT)))
    return rows


def test_roll_and_rate_from_noisy_biased_quantised_late_imu():
    rows = run(REFERENCE_SENSORS)
    roll_err = max(abs(e.roll_rad - y.roll_rad) for y, e in rows)
    # latency 2 ms at up to ~30 deg/s gives ~0.06 deg by itself
    assert math.degrees(roll_err) < 0.15
    rate_err = np.array([e.roll_rate_radps - y.roll_rate_radps for y, e in rows])
    assert math.degrees(np.sqrt(np.mean(rate_err ** 2))) < 0.3


def roll_error_with_gaps(gaps, forget_sample_period=False):
    """The largest roll error when the frames inside each (start, end) gap never arrive: the next frame
    comes with dt = the whole gap, as the loop's counter-based step gives it. `forget_sample_period` is the
    broken variant: the filter cannot tell a gap from a long sample period (the rule before the fix)."""
    model = Sensors(dataclasses.replace(REFERENCE_SENSORS, seed=3))
    est = Estimator(SUV, EstimatorConfig(), calibrate([sense(model, (k - 1000) * DT, truth(0.0)) for k in range(1000)]))
    worst, pending = 0.0, 0
    for k in range(4000):
        t = k * DT
        y = truth(t)
        frame = sense(model, t, y)
        pending += 1
        if any(a <= t < b for a, b in gaps):
            continue
        if forget_sample_period:
            est.state[ES_STEP] = math.inf
        worst = max(worst, abs(est.update(frame, pending * DT).roll_rad - y.roll_rad))
        pending = 0
    return worst


def test_lost_frames_do_not_bias_the_roll_estimate():
    """Ten 40 ms gaps across the turn and its 1.5 Hz roll swing (a stalled sender, frames lost): the roll
    estimate is as good as without them (0.020 deg against 0.020), where integrating the new roll rate
    alone over each gap leaves it 0.088 deg off (the broken variant), an error the slow accelerometer
    fusion (tau 10 s) carries to the end of the run."""
    gaps = [(s, s + 0.04) for s in np.arange(1.1, 3.6, 0.25)]
    bound = 1.5 * roll_error_with_gaps([]) + math.radians(0.005)
    assert roll_error_with_gaps(gaps) < bound
    assert roll_error_with_gaps(gaps, forget_sample_period=True) > 2 * bound


def test_gyro_bias_is_tracked_without_calibration():
    ref = REFERENCE_SENSORS
    model = Sensors(dataclasses.replace(ref, gyro=dataclasses.replace(ref.gyro, bias=(math.radians(0.5), 0.0, 0.0)),
                                        accel=dataclasses.replace(ref.accel, bias=()), seed=1))
    est = Estimator(SUV, EstimatorConfig(roll_fusion_tau_s=0.5, bias_tau_s=2.0))
    still = truth(0.0)
    for k in range(20000):
        e = est.update(sense(model, k * DT, still), DT)
    assert e.gyro_bias_radps == pytest.approx(math.radians(0.5), rel=0.05)
    assert abs(math.degrees(e.roll_rad)) < 0.05


def test_speed_ignores_braked_wheels_and_slip_is_estimated():
    slip = (0.0, -0.12, 0.0, -0.06)  # outer (right) wheels braked in the left turn
    rows = run(REFERENCE_SENSORS, slip=slip)
    y, e = rows[-1]
    assert e.speed_mps == pytest.approx(13.9, rel=0.005)
    assert e.slip_ratio[[1, 3]] == pytest.approx([-0.12, -0.06], abs=0.01)
    assert e.slip_ratio[[0, 2]] == pytest.approx([0.0, 0.0], abs=0.01)


def test_ltr_estimate_is_spec_52_in_steady_state():
    rows = run(REFERENCE_SENSORS, duration_s=3.0, wobble=0.0)
    y, e = rows[-1]
    assert abs(e.roll_accel_radps2) < 0.2
    assert e.ltr == pytest.approx(float(sim.ltr_estimate(SUV, y.ay_mps2, y.roll_rad)), abs=0.02)
    assert e.ltr > 0.5  # left turn loads the right wheels


def test_roll_inertia_term_matches_model_parameters():
    # 2 I_eff / (m g t) with I_eff from spec 9.1 values: ~533 kg m^2 for the SUV
    assert roll_inertia_ltr_per_radps2(SUV) == pytest.approx(2 * 533.4 / (1478.9 * 9.81 * SUV.geometry.track_mean_m),
                                                             rel=1e-3)


def test_calibration_needs_frames():
    with pytest.raises(ValueError, match="calibration"):
        calibrate([])


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="roll_fusion_tau_s"):
        EstimatorConfig(roll_fusion_tau_s=0.0)


@pytest.fixture(scope="module")
def fishhook_truth():
    """The scale10 fishhook at 50 km/h full-scale equivalent, the plant at 4 kHz (its stable step)."""
    car = sim.load_preset("scale10")
    result = sim.simulate(car, sim.fishhook(car, 50 / 3.6 * math.sqrt(car.scale.length_ratio)), dt_s=DT / 4)
    wheels = result.wheel("wheel_speed_{w}_radps")
    rows = [SimpleNamespace(roll_rad=result["roll_rad"][k], roll_rate_radps=result["roll_rate_radps"][k],
                            yaw_rate_radps=result["yaw_rate_radps"][k], ax_mps2=result["ax_mps2"][k],
                            ay_mps2=result["ay_mps2"][k], wheel_speed_radps=wheels[k]) for k in range(len(result.t_s))]
    return car, rows


def fishhook_ay(car, rows, imu_offset_m, told_offset_m):
    """The estimate's a_y through the emulated car's sensor model (firmware_proto.sensors: its IMU at
    imu_offset_m, the lever arm's w_dot x r + w x (w x r) from the 4 kHz truth) read at 1 kHz, the estimator
    told the IMU is at told_offset_m."""
    from firmware_proto.sensors import CarFaults
    from rig.control.sensors import reference_sensors
    faults = CarFaults(imu_offset_m=imu_offset_m) if imu_offset_m else None
    model = Sensors(dataclasses.replace(reference_sensors(car), seed=3), faults=faults)
    bias = calibrate([sense(model, (k - 500) * DT, rows[0]) for k in range(500)])
    est = Estimator(car, EstimatorConfig().scaled(car.scale.time_ratio), bias, imu_offset_m=told_offset_m)
    out = []
    for k in range(len(rows) // 4):
        for j in range(1, 4) if k else ():
            model.record((k - 1) * DT + j * DT / 4, rows[4 * k - 4 + j], 0.0)
        out.append(est.update(sense(model, k * DT, rows[4 * k]), DT).ay_mps2)
    return np.array(out)


@pytest.mark.slow  # a fishhook and an estimator run per row; test_imu_lever_hil.py keeps a lever arm test fast
@pytest.mark.parametrize("offset, uncompensated", [((0.0, 0.0, 0.03), 0.5), ((0.03, 0.0, 0.0), 1.0)],
                         ids=["3cm-above", "3cm-ahead"])
def test_the_imu_lever_arm_is_compensated_in_a_fishhook(fishhook_truth, offset, uncompensated):
    """An IMU 3 cm above the CG reads the roll acceleration's -p_dot z in a_y, one 3 cm ahead the yaw
    acceleration's r_dot x: against the estimate from an IMU at the CG (same noise), the a_y estimate is
    0.80 and 1.33 m/s^2 off at the fishhook's peaks (7.5 m/s^2) when the estimator is told the IMU is at the CG
    (the broken variant), 0.09 and 0.07 m/s^2 when told the car file's offset."""
    car, rows = fishhook_truth
    at_cg = fishhook_ay(car, rows, (), None)
    told_wrong = np.max(np.abs(fishhook_ay(car, rows, offset, (0.0, 0.0, 0.0)) - at_cg))
    told_right = np.max(np.abs(fishhook_ay(car, rows, offset, offset) - at_cg))
    assert told_wrong > uncompensated
    assert told_right < 0.15 < told_wrong / 4


def test_the_imu_offset_comes_from_the_car_file():
    """Estimator(params) takes the lever arm from params.imu; the car at the CG gives a zero one."""
    car = sim.load_preset("scale10")
    above = dataclasses.replace(car, imu=dataclasses.replace(car.imu, offset_z_m=0.03))
    from rig.control.estimation import EP_LEVER
    assert list(Estimator(above).packed[EP_LEVER:EP_LEVER + 3]) == [0.0, 0.0, 0.03]
    assert list(Estimator(car).packed[EP_LEVER:EP_LEVER + 3]) == [0.0, 0.0, 0.0]


def test_the_sil_simulates_its_imu_at_the_cg_whatever_the_car_file_offset():
    """The SIL's sensor model reads the IMU at the CG, so its estimator is given no lever arm: a car file with
    the IMU 3 cm up gives the same closed-loop run as the one at the CG (a compensated lever the simulated IMU
    does not have would bias a_y by as much as an uncompensated one; without it the runs differ)."""
    from rig.studies.sil import run_sil
    car = sim.load_preset("scale10")
    above = dataclasses.replace(car, imu=dataclasses.replace(car.imu, offset_z_m=0.03))
    maneuver = sim.fishhook(car, 50 / 3.6 * math.sqrt(car.scale.length_ratio), duration_s=0.6)
    a, b = run_sil(car, maneuver, "pid-ltr"), run_sil(above, maneuver, "pid-ltr")
    assert np.abs(a["ltr_est"]).max() > 0.3  # the estimate a_y enters
    assert np.array_equal(a["ltr_est"], b["ltr_est"]) and np.array_equal(a["brake_duty"], b["brake_duty"])
