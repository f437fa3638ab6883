"""The 8-DOF model against CommonRoad's multi-body model (vehicle 3) on one steer profile, and why the roll mode differs.

CommonRoad's `vehicle_dynamics_mb` (the `bench` extra, commonroad-vehicle-models 3.0.2; RK4 at 1 ms) drives a
fishhook-like road-wheel profile at 50 km/h (its own steering-rate limit, 0.4 rad/s, shapes the ramps); the
8-DOF model is fed the same road-wheel angle (sim.simulate_inputs) and rated against it with ISO/TS 18571
(validation.iso18571) on roll, yaw rate and lateral acceleration, plus peak errors. ISO signs throughout
(CommonRoad's y, yaw rate and steer are flipped). Variants of the 8-DOF mapping of vehicle 3:

- preset: the `suv` preset as shipped (suspension roll stiffness only);
- series tire: the tire vertical stiffness K_zt t^2/2 in series with each axle's roll stiffness, and the roll
  damper seen through that series spring, c (k_t / (k_s + k_t))^2 (its low-frequency limit);
- series tire + slip at CG: as above, and the tires see the lateral velocity of the sprung CG
  (geometry.tire_slip_point_above_roll_axis_m = h), as CommonRoad's slip angles do;
- ... + MF's mu_y, K_y ~ F_z: as above, with the two tire terms read off CommonRoad's Magic Formula instead of
  the preset's: peak lateral friction mu = p_dy1 = 1.049 and cornering stiffness proportional to load
  (K_y = p_ky1 F_z, i.e. load_sensitivity kappa = 0).

It also prints the roll mode (frequency, damping ratio) of each model linearised about straight running at
0.5 m/s and at 50 km/h, with CommonRoad's slip angles switched to the wheel centres' lateral velocity, its
tires made rigid, and its roll-axis joint made rigid, which is how sim/README.md ("The roll mode") finds the
cause. Run: .venv/bin/python bench/bench_commonroad.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import copy
import inspect
import math
from dataclasses import replace

import numpy as np

import sim
from sim import kernel as K
from validation.iso18571 import rate

KPH = 1 / 3.6
SIGNALS = ("roll_rad", "yaw_rate_radps", "ay_mps2")


def vehicle3():
    from vehiclemodels.parameters_vehicle3 import parameters_vehicle3
    return parameters_vehicle3()


def mb_dynamics(slip_at_wheel_centres: bool = False):
    """CommonRoad's MB right-hand side; optionally with slip angles from the axles' own lateral velocity."""
    from vehiclemodels import vehicle_dynamics_mb as mb
    if not slip_at_wheel_centres:
        return mb.vehicle_dynamics_mb
    src = inspect.getsource(mb)
    for wheel, axle, v_unsprung in (("LF", "p.a*x[5]", "x[15]"), ("RF", "p.a*x[5]", "x[15]"),
                                    ("LR", "p.b*x[5]", "x[20]"), ("RR", "p.b*x[5]", "x[20]")):
        sign = "+" if wheel.endswith("F") else "-"
        old = f"alpha_{wheel} = math.atan((x[10] {sign} {axle}"
        if old not in src:
            raise RuntimeError(f"CommonRoad's slip angle {wheel} is not where this bench expects it")
        src = src.replace(old, f"alpha_{wheel} = math.atan(({v_unsprung}")
    namespace: dict = {}
    exec(compile(src, "vehicle_dynamics_mb (slip at wheel centres)", "exec"), namespace)
    return namespace["vehicle_dynamics_mb"]


def mb_lateral_accel(p, x, f):
    """Sum of the tire lateral forces over the total mass, from the three bodies' lateral equations."""
    ur = x[5] * x[3]
    return (p.m_s * (f[10] + ur) + p.m_uf * (f[15] + ur) + p.m_ur * (f[20] + ur)) / p.m


def commonroad_run(p, speed_mps, amplitude_rad, seconds, dt=1e-3, dynamics=None):
    """CommonRoad MB with RK4: +A at 0.5 s, -A at 1.0 s, back to 0 at 4.0 s (ISO signs, rate-limited by CR)."""
    from vehiclemodels.init_mb import init_mb
    dynamics = dynamics or mb_dynamics()
    x = np.array(init_mb([0, 0, 0, speed_mps, 0, 0, 0], p), float)
    n = int(round(seconds / dt)) + 1
    out = {k: np.zeros(n) for k in ("t_s", "steer_rad", "speed_mps") + SIGNALS}

    def f(xv, u):
        return np.asarray(dynamics(xv.copy(), u, p), float)

    for k in range(n):
        t = k * dt
        target = amplitude_rad if 0.5 <= t < 1.0 else (-amplitude_rad if 1.0 <= t < 4.0 else 0.0)
        u = [float(np.clip((-target - x[2]) / dt, p.steering.v_min, p.steering.v_max)), 0.0]   # SAE steer
        k1 = f(x, u)
        out["t_s"][k], out["steer_rad"][k], out["speed_mps"][k] = t, -x[2], x[3]
        out["roll_rad"][k], out["yaw_rate_radps"][k] = x[6], -x[5]
        out["ay_mps2"][k] = -mb_lateral_accel(p, x, k1)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


def mapped_cars(p) -> dict[str, sim.VehicleParams]:
    """The suv preset (vehicle 3 in 8-DOF terms) and the two mappings that add what the 8-DOF lacks."""
    suv = sim.load_preset("suv")
    s = suv.suspension
    series = {}
    for axle, track in (("front", p.T_f), ("rear", p.T_r)):
        k_s = getattr(s, f"roll_stiffness_{axle}_Nm_per_rad")
        k_t = p.K_zt * track ** 2 / 2
        series[f"roll_stiffness_{axle}_Nm_per_rad"] = k_s * k_t / (k_s + k_t)
        series[f"roll_damping_{axle}_Nms_per_rad"] = (getattr(s, f"roll_damping_{axle}_Nms_per_rad")
                                                      * (k_t / (k_s + k_t)) ** 2)
    tire_series = replace(suv, suspension=replace(s, **series))
    g = suv.geometry
    at_cg = replace(tire_series, geometry=replace(g, tire_slip_point_above_roll_axis_m=g.sprung_cg_above_roll_axis_m))
    mf = replace(at_cg, tire=replace(at_cg.tire, mu=p.tire.p_dy1, load_sensitivity=0.0))
    return {"preset": suv, "series tire": tire_series, "series tire + slip at CG": at_cg,
            "... + MF's mu_y, K_y ~ F_z": mf}


def eight_dof_run(car, cr):
    res = sim.simulate_inputs(car, cr["t_s"], cr["steer_rad"], float(cr["speed_mps"][0]), dt_s=1e-3)
    return {name: res[name] for name in SIGNALS}


def compare(cr, run, dt=1e-3):
    """Per signal: ISO/TS 18571 R, peak |value| error (signed, relative), the rating's time shift (s, > 0: late)."""
    rows = {}
    for name in SIGNALS:
        ref, sim_ = cr[name], run[name]
        rating = rate(ref, sim_, dt)
        rows[name] = (rating.overall, np.abs(sim_).max() / np.abs(ref).max() - 1.0, rating.shift_s)
    return rows


# ---- roll modes of the linearised models --------------------------------------------------------------
def _roll_mode(jac, roll_index):
    """(frequency Hz, damping ratio) of the oscillatory mode with the largest roll share of its eigenvector."""
    w, v = np.linalg.eig(jac)
    best, share = None, -1.0
    for k in np.flatnonzero(w.imag > 0):
        vec = np.abs(v[:, k]) / np.linalg.norm(v[:, k])
        if vec[roll_index] > share:
            best, share = w[k], vec[roll_index]
    return abs(best) / (2 * math.pi), -best.real / abs(best)


def _jacobian(f, x, keep):
    jac = np.zeros((len(keep), len(keep)))
    for j, i in enumerate(keep):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        jac[:, j] = (f(xp)[keep] - f(xm)[keep]) / (2 * h)
    return jac


def mb_roll_mode(p, speed_mps, dynamics=None, settle_s=3.0, dt=1e-3):
    from vehiclemodels.init_mb import init_mb
    dynamics = dynamics or mb_dynamics()

    def f(xv):
        return np.asarray(dynamics(xv.copy(), [0.0, 0.0], p), float)

    x = np.array(init_mb([0, 0, 0, speed_mps, 0, 0, 0], p), float)
    for _ in range(int(settle_s / dt)):          # settle the vertical states
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + dt * k3))
    keep = [i for i in range(29) if i not in (0, 1, 2, 4, 6)]   # no path or steer; roll angle kept below
    keep = [6] + keep
    # roll rate (7) carries the mode as well; the angle leads the vector
    return _roll_mode(_jacobian(f, x, keep), 0)


def eight_dof_roll_mode(car, speed_mps):
    P = K.pack_params(car)
    x = sim.Model(car).initial_state(speed_mps)
    zero = np.zeros(4)
    keep = [K.PHI, K.U, K.V, K.R, K.PR] + [K.OM + i for i in range(4)]
    return _roll_mode(_jacobian(lambda xv: K.outputs_at(xv, 0.0, zero, zero, P)[0], x, keep), 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--speed-kph", type=float, default=50.0)
    args = ap.parse_args()
    p = vehicle3()
    cars = mapped_cars(p)
    suv = cars["preset"]
    amplitude = 6.5 * sim.delta_03g(suv) / suv.steering.ratio
    speed = args.speed_kph * KPH
    cr = commonroad_run(p, speed, amplitude, args.seconds)
    print(f"fishhook-like road-wheel profile +-{math.degrees(amplitude):.2f} deg at {args.speed_kph:g} km/h, "
          f"{args.seconds:g} s; CommonRoad MB (vehicle 3) is the reference")
    print(f"{'8-DOF mapping':28} " + " ".join(f"{n + ' R':>18} {'peak':>7} {'shift s':>8}" for n in SIGNALS))
    for label, car in cars.items():
        rows = compare(cr, eight_dof_run(car, cr))
        print(f"{label:28} " + " ".join(f"{r:18.3f} {pk * 100:+6.1f}% {sh:+8.3f}" for r, pk, sh in rows.values()))
    print(f"CommonRoad peaks: roll {math.degrees(np.abs(cr['roll_rad']).max()):.2f} deg, yaw rate "
          f"{math.degrees(np.abs(cr['yaw_rate_radps']).max()):.1f} deg/s, a_y {np.abs(cr['ay_mps2']).max() / 9.81:.3f} g")
    print()
    print("roll mode, linearised about straight running (frequency Hz, damping ratio)")
    variants = [("CommonRoad MB as is", lambda s: mb_roll_mode(p, s))]
    rigid_joint, rigid_tire = copy.deepcopy(p), copy.deepcopy(p)
    rigid_joint.K_ras *= 1000
    rigid_tire.K_zt *= 1000
    wheel_slip = mb_dynamics(slip_at_wheel_centres=True)
    variants += [("CommonRoad, roll-axis joint x1000", lambda s: mb_roll_mode(rigid_joint, s)),
                 ("CommonRoad, tire K_zt x1000", lambda s: mb_roll_mode(rigid_tire, s)),
                 ("CommonRoad, slip at wheel centres", lambda s: mb_roll_mode(p, s, wheel_slip)),
                 ("CommonRoad, slip at wheels, joint x1000", lambda s: mb_roll_mode(rigid_joint, s, wheel_slip))]
    variants += [(f"8-DOF {label}", lambda s, c=car: eight_dof_roll_mode(c, s)) for label, car in cars.items()]
    print(f"{'model':40} {'0.5 m/s':>16} {args.speed_kph:>10g} km/h")
    for label, fn in variants:
        lo, hi = fn(0.5), fn(speed)
        print(f"{label:40} {lo[0]:8.2f} {lo[1]:7.2f} {hi[0]:10.2f} {hi[1]:7.2f}")


if __name__ == "__main__":
    main()
