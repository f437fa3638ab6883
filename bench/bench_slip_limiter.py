"""What the slip limiter buys, with and without Dugoff's friction fall-off (SIL, SUV).

Two SIL set-ups through the rig's own pieces (rig.studies.sil, rig.control, rig.control.estimation; read only):
- straight-line braking from 50 km/h, a full brake request on the right wheels for 1.5 s: the speed
  lost (how hard the braked wheels brake), the lowest true slip ratio and the heading change;
- the 50 and 70 km/h fishhooks under PID-LTR: peak roll, peak |LTR|, speed lost, lowest slip.
Each runs on the `suv` preset (friction fall-off off: a locked wheel brakes at full mu F_z) and on
`suv_falloff` (epsilon_r = 0.015 s/m: it slides at about 0.79 mu F_z at 50 km/h), with the slip
limiter as shipped (derating from slip 0.10 to 0.20) and disabled (0.97 to 0.99). The baseline of each
row is the same car without the limiter, in the same run.
Run: .venv/bin/python bench/bench_slip_limiter.py
"""
from __future__ import annotations

import dataclasses

import numpy as np

import sim
from firmware_proto.sensors import Sensors
from rig.control.allocation import BrakeAllocator, BrakeRequest
from rig.control.config import load_config
from rig.control.estimation import Estimator, calibrate
from rig.control.sensors import REFERENCE_SENSORS
from rig.studies.sil import run_sil, sense

KPH = 1 / 3.6


def limiter_off(config):
    return dataclasses.replace(config, allocation=dataclasses.replace(config.allocation, slip_soft=0.97,
                                                                        slip_hard=0.99))


def brake_straight(car, config, speed_mps=50 * KPH, seconds=1.5, dt=1e-3):
    """Full request on the right wheels through estimator, allocator and actuator.

    Returns (speed lost, lowest true slip ratio, heading change in degrees: the yaw the one-sided braking causes).
    """
    model, act = sim.Model(car), sim.BrakeActuator(car.brake, dt)
    sensors = Sensors(dataclasses.replace(REFERENCE_SENSORS, seed=2))
    alloc = BrakeAllocator(car.brake, config.allocation)
    x = model.initial_state(speed_mps)
    y = model.outputs(x)
    est = Estimator(car, config.estimator, calibrate([sense(sensors, (k - 200) * dt, y) for k in range(200)]))
    lowest, inputs = 0.0, sim.Inputs()
    for k in range(int(round(seconds / dt))):
        y = model.outputs(x, inputs)
        lowest = min(lowest, float(np.min(y.slip_ratio)))
        e = est.update(sense(sensors, k * dt, y), dt)
        inputs = sim.Inputs(brake_torque_Nm=act.step(alloc.torques(BrakeRequest(1e5, +1), e.slip_ratio)))
        x = model.step(x, inputs, dt)
    return speed_mps - model.speed_mps(x), lowest, float(np.degrees(x[sim.STATE_INDEX["yaw_rad"]]))


def main() -> None:
    config = load_config()
    cars = [sim.load_preset("suv"), sim.load_preset("suv_falloff")]
    hw = sim.delta_03g(cars[0])
    print("straight-line braking from 50 km/h, full request on the right wheels, 1.5 s")
    print(f"{'car':12} {'limiter':8} {'speed lost m/s':>15} {'vs no limiter':>14} {'lowest slip':>12} "
          f"{'heading deg':>12}")
    for car in cars:
        off = brake_straight(car, limiter_off(config))
        for label, cfg in (("off", limiter_off(config)), ("on", config)):
            lost, slip, heading = off if label == "off" else brake_straight(car, cfg)
            print(f"{car.name:12} {label:8} {lost:15.3f} {lost / off[0]:14.3f} {slip:12.3f} {heading:12.2f}")
    print()
    print("fishhook, PID-LTR (peaks of the true states)")
    print(f"{'car':12} {'km/h':>5} {'limiter':8} {'roll deg':>9} {'|LTR|':>7} {'speed lost':>11} "
          f"{'lowest slip':>12} {'roll vs off':>12}")
    for car in cars:
        for kph in (50, 70):
            man = sim.fishhook(car, kph * KPH, handwheel_03g_rad=hw)
            runs = {label: run_sil(car, man, "pid-ltr", config=cfg, stop_at_two_wheel_lift=False).metrics()
                    for label, cfg in (("off", limiter_off(config)), ("on", config))}
            for label, m in runs.items():
                print(f"{car.name:12} {kph:5d} {label:8} {np.degrees(m['peak_roll_rad']):9.3f} "
                      f"{m['peak_abs_ltr']:7.3f} {m['speed_lost_mps']:11.3f} {m['min_slip_ratio']:12.3f} "
                      f"{m['peak_roll_rad'] / runs['off']['peak_roll_rad']:12.3f}")


if __name__ == "__main__":
    main()
