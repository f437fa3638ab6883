"""Batched closed-loop SIL: many variants in lockstep through the compiled plant, sensors and controller.

Each lane is one `run_sil` (rig.studies.sil): its own car, maneuver, law, sensors and noise seed. All lanes advance
together, a block of controller ticks at a time, in one compiled kernel parallel over the lanes. Per tick
and lane it does what run_sil does in Python: plant outputs, the sensor error model of
firmware_proto.sensors (latency, bias, seeded noise, quantisation: a compiled twin, tied to the original by
tests/rig/studies/test_sil_batch.py), the controller's one compiled step (rig.control.controller.controller_step:
estimator, law, allocation), the car's PWM map and brake actuator, the maneuver's driver and the plant's
RK4 steps. Noise comes from each lane's own numpy Generator, drawn block by block in the order the
scalar sensors draw it, so a lane gives the single run's numbers (peaks within 1e-9 relative, the same
two-wheel-lift flags). Only the peaks are kept. Measured with bench/bench_sil_batch.py.

A controller of the compiled form (rig.control.interface.CompiledController) runs in a twin kernel with its
@njit update in the law's place (the same sensing, estimator, limit_wheels and car), at the built-in law's
speed (bench/bench_user_controller.py); tests/rig/control/test_compiled_controller.py ties its lanes to
run_sil's plain path. Plain-Python controllers run as Python lanes (the controller called every tick).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit, prange

import sim
from firmware_proto.sensors import SensorConfig
from rig.control.allocation import (AP_DUTY, AP_FRAC, AP_NPWM, AP_TMAX, MAX_PWM_POINTS, limit_wheels,
                                    pack_allocation)
from rig.control.config import ControllerConfig, load_config
from rig.control.controller import controller_step
from rig.control.fuzzy import surface_table
from rig.control.interface import CE_GYRO, CE_SLIP, NCE
from rig.control.laws import LAW_NAMES, NLS, initial_law_state, make_law
from rig.control.estimation import (EP_BIAS_A, EP_BIAS_G, EO_ROLL, EO_SLIP, G_MPS2, NEO, NES, estimator_update,
                            initial_state, pack_estimator)
from rig.control.sensors import reference_sensors
from rig.studies.sil import CALIBRATION_FULL_SCALE_S
from sim import kernel as K

# ---- per-lane timing and sensor layout ------------------------------------------------------------
T_PERIOD, T_DTP, T_SUB, T_NCAL, T_NTICK, T_NRING = range(6)
NT = 6
# per channel (gyro, accel, wheel_speed): latency, noise std, resolution, then its biases
CH_LAT, CH_STD, CH_RES, CH_BIAS = range(4)
SP_GYRO, SP_ACCEL, SP_WHEEL = 0, 7, 14      # gyro: 3 biases, accel: 3, wheel_speed: 4
SP_GRAV = 22
NSP = 23
# truth / noise columns: gyro 0-2, accel 3-5, wheel speeds 6-9 (the order the SIL's sensors are read in)
COL_GYRO, COL_ACCEL, COL_WHEEL = 0, 3, 6
NCOL = 10
# a compiled update's packed estimate (rig.control.interface CE_*): the estimator's first columns, its slips, the frame
assert (CE_SLIP, CE_GYRO - CE_SLIP, NCE - CE_GYRO) == (EO_SLIP - 1, 4, NCOL)
_CHANNELS = (("gyro", SP_GYRO, COL_GYRO, 3), ("accel", SP_ACCEL, COL_ACCEL, 3),
             ("wheel_speed", SP_WHEEL, COL_WHEEL, 4))
_TOLERANCE_S = 1e-9                         # firmware_proto.sensors: a sample this close after the cutoff counts

# ---- per-lane results ------------------------------------------------------------------------------
METRICS = ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr", "peak_ay_mps2", "speed_end_mps",
           "peak_brake_torque_Nm", "min_slip_ratio", "two_wheel_lift_time_s", "peak_roll_est_error_rad",
           "ticks")
(M_ROLL, M_RATE, M_LTR, M_AY, M_SPEED, M_BRAKE, M_SLIP, M_LIFT, M_EST, M_TICKS) = range(len(METRICS))
NM = len(METRICS)


@dataclass(frozen=True)
class Lane:
    """One closed-loop run: what run_sil takes (config: reference settings, moved to the car here)."""

    params: sim.VehicleParams
    maneuver: sim.Maneuver
    controller: str
    config: ControllerConfig | None = None
    sensors: SensorConfig | None = None
    seed: int = 0
    rate_hz: float | None = None


@dataclass(frozen=True)
class BatchResult:
    """Peaks of every lane (rows in lane order, columns METRICS) and the lanes' entry speeds."""

    values: np.ndarray
    entry_speed_mps: np.ndarray

    def __len__(self) -> int:
        return self.values.shape[0]

    def column(self, name: str) -> np.ndarray:
        return self.values[:, METRICS.index(name)]

    @property
    def two_wheel_lift(self) -> np.ndarray:
        return ~np.isnan(self.values[:, M_LIFT])

    def metrics(self, i: int) -> dict[str, float | bool | None]:
        """Lane i's figures under the names of SilRun.metrics (no path deviation: no series are kept)."""
        v = self.values[i]
        lift = None if math.isnan(v[M_LIFT]) else float(v[M_LIFT])
        return {"peak_roll_rad": float(v[M_ROLL]), "peak_roll_rate_radps": float(v[M_RATE]),
                "peak_abs_ltr": float(v[M_LTR]), "peak_ay_mps2": float(v[M_AY]),
                "speed_lost_mps": float(self.entry_speed_mps[i] - v[M_SPEED]),
                "peak_brake_torque_Nm": float(v[M_BRAKE]), "min_slip_ratio": float(v[M_SLIP]),
                "two_wheel_lift": lift is not None, "two_wheel_lift_time_s": lift,
                "peak_roll_est_error_rad": float(v[M_EST])}


def _pack_sensors(cfg: SensorConfig) -> np.ndarray:
    out = np.zeros(NSP)
    for name, base, _, size in _CHANNELS:
        ch = getattr(cfg, name)
        out[base + CH_LAT], out[base + CH_STD], out[base + CH_RES] = ch.latency_s, ch.noise_std, ch.resolution
        out[base + CH_BIAS:base + CH_BIAS + size] = ch.bias_vector(size)
    out[SP_GRAV] = sim.G_MPS2
    return out


class _Packed:
    """All lanes' parameters and state in the kernel's layouts."""

    def __init__(self, lanes: Sequence[Lane]) -> None:
        n = len(lanes)
        for lane in lanes:  # the compiled lanes have no brake program: run_sil plays one
            if lane.maneuver.brake_program:
                raise sim.ManeuverError(f"maneuver {lane.maneuver.name!r} has a brake program, which the batched "
                                        "SIL does not play; expected a steering maneuver (run_sil plays it)")
        packed_maneuvers = [lane.maneuver.pack() for lane in lanes]   # a steering table makes a row longer
        width = max(len(m) for m in packed_maneuvers)
        self.P, self.Mp, self.x = np.zeros((n, K.NP)), np.zeros((n, width)), np.zeros((n, K.NX))
        self.timing, self.sp = np.zeros((n, NT)), np.zeros((n, NSP))
        self.seeds, self.draw_cols, self.speed = [], [], np.zeros(n)
        est_rows, law_rows, alloc_rows = [], [], []
        configs: dict[int, ControllerConfig] = {}
        points = set()
        default = None
        for b, lane in enumerate(lanes):
            p = lane.params
            reference = lane.config
            if reference is None:
                default = default or load_config()
                reference = default
            key = (id(reference), p.name, p.scale)
            config = configs.get(key)
            if config is None:
                config = configs[key] = reference.for_car(p)
            rate = float(lane.rate_hz if lane.rate_hz is not None else config.rate_hz)
            if not (math.isfinite(rate) and rate > 0.0):
                raise ValueError(f"lane {b}: controller rate_hz must be > 0, got {rate!r}")
            period = 1.0 / rate
            substeps = max(1, math.ceil(period / p.integration.max_step_s - 1e-9))
            dt_plant = period / substeps
            n_cal = max(1, int(round(CALIBRATION_FULL_SCALE_S * p.scale.time_ratio * rate)))
            n_ticks = int(math.floor(lane.maneuver.duration_s * rate + 1e-9)) + 1
            self.timing[b] = (period, dt_plant, substeps, n_cal, n_ticks, int(round(p.brake.delay_s / dt_plant)))
            model = sim.Model(p)
            self.P[b] = model.packed
            self.Mp[b, :len(packed_maneuvers[b])] = packed_maneuvers[b]
            self.x[b] = model.initial_state(lane.maneuver.speed_mps)
            self.speed[b] = lane.maneuver.speed_mps
            est_rows.append(pack_estimator(p, config.estimator, imu_offset_m=(0.0, 0.0, 0.0)))  # IMU at the CG
            law = make_law(lane.controller if isinstance(lane.controller, str) and lane.controller in LAW_NAMES
                           else getattr(lane.controller, "builtin", None) or "none", config, p)
            law_rows.append(law.packed)
            if lane.controller == "fuzzy":
                points.add(config.fuzzy.surface_points)
            alloc_rows.append(pack_allocation(p.brake, config.allocation))
            sensors = lane.sensors or reference_sensors(p)
            self.sp[b] = _pack_sensors(sensors)
            self.seeds.append(int(lane.seed))
            self.draw_cols.append(np.concatenate([np.arange(col, col + size) for name, _, col, size in _CHANNELS
                                                  if getattr(sensors, name).noise_std > 0]
                                                 or [np.zeros(0, dtype=int)]).astype(int))
        if len(points) > 1:
            raise ValueError(f"fuzzy lanes with different surface_points {sorted(points)}; batch them apart")
        self.table = surface_table(points.pop()) if points else surface_table(11)
        self.E, self.L, self.A = np.array(est_rows), np.array(law_rows), np.array(alloc_rows)
        # the sensor delay lines: long enough for the largest latency in ticks, plus the sample itself
        lat = self.sp[:, [SP_GYRO + CH_LAT, SP_ACCEL + CH_LAT, SP_WHEEL + CH_LAT]].max(axis=1)
        self.history = int(np.max(np.ceil(lat / self.timing[:, T_PERIOD]))) + 3
        self.ring_rows = max(1, int(self.timing[:, T_NRING].max()))


@njit(cache=True)
def _read(hist, hist_t, n_hist, base, col, size, sp, cutoff, z, out):
    """One sensor group at a read: the latest truth at or before cutoff (else the oldest), then
    bias, noise and quantisation (firmware_proto.sensors._Channel.read)."""
    rows = hist.shape[0]
    newest = n_hist - 1
    oldest = max(0, n_hist - rows)
    pick = oldest
    for i in range(newest, oldest - 1, -1):
        if hist_t[i % rows] <= cutoff:
            pick = i
            break
    r = pick % rows
    std, res = sp[base + CH_STD], sp[base + CH_RES]
    for a in range(size):
        v = hist[r, col + a] + sp[base + CH_BIAS + a]
        if std > 0.0:
            v = v + (0.0 + std * z[col + a])
        if res > 0.0:
            v = np.rint(v / res) * res
        out[col + a] = v


@njit(cache=True)
def _record_truth(hist, hist_t, j, t, x, aux, g):
    """Store sample j: the IMU's and encoders' truth at t (firmware_proto.sensors.imu_truth at the sprung CG)."""
    r = j % hist.shape[0]
    hist_t[r] = t
    s, c = math.sin(x[K.PHI]), math.cos(x[K.PHI])
    zero = 0.0 * s
    ay, yaw = aux[K.A_AYCG], x[K.R]
    hist[r, COL_GYRO] = x[K.PR] + zero
    hist[r, COL_GYRO + 1] = yaw * s
    hist[r, COL_GYRO + 2] = yaw * c
    hist[r, COL_ACCEL] = aux[K.A_AXCG] + zero
    hist[r, COL_ACCEL + 1] = ay * c + g * s
    hist[r, COL_ACCEL + 2] = -ay * s + g * c
    for i in range(4):
        hist[r, COL_WHEEL + i] = x[K.OM + i]


@njit(cache=True)
def _lane_sense(b, j, z, timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal, aux, dx, frame):
    """Lane b's tick j up to the controller: plant outputs (aux), the sensors' truth and reads (frame), the IMU
    calibration in the warm-up. Returns 0: the lane is done, 1: a warm-up tick, 2: the controller steps."""
    period = timing[b, T_PERIOD]
    n_cal, n_ticks = int(timing[b, T_NCAL]), int(timing[b, T_NTICK])
    if j >= n_cal + n_ticks:
        return 0
    Pb, sb, xb = P[b], sp[b], x[b]
    g = sb[SP_GRAV]
    k = j - n_cal
    t = k * period
    if k < 0:
        K.eval_dynamics(xb, K.steer_trig(0.0), np.zeros(4), np.zeros(4), Pb, dx, aux)   # level, straight warm-up
    else:
        K.eval_dynamics(xb, K.steer_trig(steer[b]), tb[b], td[b], Pb, dx, aux)
    _record_truth(hist[b], hist_t[b], j, t, xb, aux, g)
    hb, htb = hist[b], hist_t[b]
    _read(hb, htb, j + 1, SP_GYRO, COL_GYRO, 3, sb, t - sb[SP_GYRO + CH_LAT] + _TOLERANCE_S, z, frame)
    _read(hb, htb, j + 1, SP_ACCEL, COL_ACCEL, 3, sb, t - sb[SP_ACCEL + CH_LAT] + _TOLERANCE_S, z, frame)
    _read(hb, htb, j + 1, SP_WHEEL, COL_WHEEL, 4, sb, t - sb[SP_WHEEL + CH_LAT] + _TOLERANCE_S, z, frame)
    if k < 0:                                  # IMU calibration: offsets summed in order
        for a in range(6):
            calib[b, a] += frame[a]
        if k == -1:
            for a in range(3):
                E[b, EP_BIAS_G + a] = calib[b, a] / n_cal
                E[b, EP_BIAS_A + a] = calib[b, 3 + a] / n_cal - (g_cal if a == 2 else 0.0)
        return 1
    return 2


@njit(cache=True)
def _lane_act(b, j, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux, est, duty, metrics,
              stop_on_lift, ws, scratch, out, command):
    """Lane b's tick j after the controller: peaks, the lift check, the car (PWM map, actuator), the driver
    and the plant's substeps. Returns False when the lane stops at a two-wheel lift."""
    period, dt_plant = timing[b, T_PERIOD], timing[b, T_DTP]
    substeps, n_cal = int(timing[b, T_SUB]), int(timing[b, T_NCAL])
    n_ring = int(timing[b, T_NRING])
    Pb, xb = P[b], x[b]
    tmax = A[b, AP_TMAX:AP_TMAX + 4]
    k = j - n_cal
    t = k * period
    m = metrics[b]
    m[M_ROLL] = max(m[M_ROLL], abs(xb[K.PHI]))
    m[M_RATE] = max(m[M_RATE], abs(xb[K.PR]))
    m[M_LTR] = max(m[M_LTR], abs(aux[K.A_LTR]))
    m[M_AY] = max(m[M_AY], abs(aux[K.A_AYCG]))
    m[M_SPEED] = xb[K.U]
    m[M_EST] = max(m[M_EST], abs(est[EO_ROLL] - xb[K.PHI]))
    for i in range(4):
        m[M_BRAKE] = max(m[M_BRAKE], act[b, i])
        m[M_SLIP] = min(m[M_SLIP], aux[K.A_SIG + i])
    m[M_TICKS] = k + 1
    lift = aux[K.A_LIFT:K.A_LIFT + 4]
    if (lift[0] > 0.0 and lift[2] > 0.0) or (lift[1] > 0.0 and lift[3] > 0.0):
        if m[M_LIFT] != m[M_LIFT]:
            m[M_LIFT] = t
        if stop_on_lift:
            return False
    # the car: PWM duty -> torque command (its calibration map), actuator, maneuver, plant
    n_pwm = int(A[b, AP_NPWM])
    duty_pts = A[b, AP_DUTY:AP_DUTY + n_pwm]
    for i in range(4):  # each wheel's own map (the common one unless the car file gives its own)
        frac_pts = A[b, AP_FRAC + i * MAX_PWM_POINTS:AP_FRAC + i * MAX_PWM_POINTS + n_pwm]
        command[i] = np.interp(min(max(duty[i], 0.0), 1.0), duty_pts, frac_pts) * tmax[i]
    for _ in range(substeps):
        delta, throttle = K.maneuver_update(Mp[b], mstate[b], t, xb[K.PR], dt_plant)
        if throttle:
            K.cruise_torque(Pb, Mp[b], xb[K.U], td[b])
        else:
            td[b, :] = 0.0
        K.brake_step(act[b], ring[b, :n_ring], ring_pos[b], command, tmax, Pb[K.TAUB], Pb[K.RATEB], dt_plant)
        tb[b, :] = act[b]
        steer[b] = delta
        K.advance(xb, delta, tb[b], td[b], Pb, dt_plant, ws, scratch, scratch, out)
        xb[:] = out
        t += dt_plant
    return True


@njit(cache=True, parallel=True)
def _sil_block(j0, n_block, noise, timing, P, Mp, sp, E, L, A, table, x, mstate, steer, tb, td, act, ring,
               ring_pos, hist, hist_t, ES, LS, calib, metrics, done, stop_on_lift, g_cal):
    """Advance every lane not done by n_block ticks of its own controller, from lane tick j0."""
    n = x.shape[0]
    for b in prange(n):
        if done[b]:
            continue
        aux = np.empty(K.NAUX)
        dx = np.empty(K.NX)
        ws = np.empty((6, K.NWS))
        scratch = np.empty(K.NAUX)
        out = np.empty(K.NX)
        frame = np.empty(NCOL)
        est = np.empty(NEO)
        torque = np.empty(4)
        duty = np.empty(4)
        command = np.empty(4)
        period = timing[b, T_PERIOD]
        for r in range(n_block):
            j = j0 + r
            phase = _lane_sense(b, j, noise[b, r], timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal,
                                aux, dx, frame)
            if phase == 0:
                done[b] = True
                break
            if phase == 1:
                continue
            controller_step(E[b], ES[b], L[b], LS[b], A[b], table, frame[COL_GYRO:COL_GYRO + 3],
                            frame[COL_ACCEL:COL_ACCEL + 3], frame[COL_WHEEL:COL_WHEEL + 4], period, est, torque,
                            duty)
            if not _lane_act(b, j, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux, est, duty,
                             metrics, stop_on_lift, ws, scratch, out, command):
                done[b] = True
                break


@njit(cache=True)
def _valid_torques(asked):
    """Whether all four asked torques are finite and >= 0 (what limit_wheels may be given)."""
    for w in range(4):
        if not (asked[w] >= 0.0 and asked[w] < np.inf):
            return False
    return True


@njit
def _guarded(update, params, state, est, dt, asked):
    """update(...) in a try: False if it raised (numba cannot carry an exception out of a parallel loop; a try
    in the loop itself would stop numba parallelising it)."""
    try:
        update(params, state, est, dt, asked)
    except Exception:  # noqa: BLE001 - nopython mode catches any exception or none
        return False
    return True


@njit(parallel=True)  # not cache=True: numba keys a dispatcher argument by its identity, so each process compiles
def _compiled_block(update, j0, n_block, noise, timing, P, Mp, sp, E, A, x, mstate, steer, tb, td, act, ring,
                    ring_pos, hist, hist_t, ES, CP, CS, calib, metrics, done, fault, fault_Nm, raised, stop_on_lift,
                    g_cal):
    """_sil_block with a controller's compiled update (rig.control.interface.CompiledController) in the law's
    place: the estimator, update(CP[b], CS[b], est, dt, asked), the safety half of allocation
    (rig.control.allocation.limit_wheels), the car and the plant. A lane whose update asks for torques that are
    not all finite and >= 0 stops there: fault[b] = the tick, fault_Nm[b] = what it asked; one whose update
    raised the same, with raised[b] set.

    numba specialises the kernel for each update (a dispatcher argument) once per process: measured 10 s of
    compilation at load 4 on 2 cores (15 s at load 6) (the on-disk cache writes an entry for a dispatcher argument but never
    finds it again in another process, so it is not used)."""
    n = x.shape[0]
    for b in prange(n):
        if done[b]:
            continue
        aux = np.empty(K.NAUX)
        dx = np.empty(K.NX)
        ws = np.empty((6, K.NWS))
        scratch = np.empty(K.NAUX)
        out = np.empty(K.NX)
        frame = np.empty(NCOL)
        est = np.empty(NEO)
        packed = np.empty(NCE)
        asked = np.empty(4)
        torque = np.empty(4)
        duty = np.empty(4)
        command = np.empty(4)
        period = timing[b, T_PERIOD]
        for r in range(n_block):
            j = j0 + r
            phase = _lane_sense(b, j, noise[b, r], timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal,
                                aux, dx, frame)
            if phase == 0:
                done[b] = True
                break
            if phase == 1:
                continue
            estimator_update(E[b], ES[b], frame[COL_GYRO:COL_GYRO + 3], frame[COL_ACCEL:COL_ACCEL + 3],
                             frame[COL_WHEEL:COL_WHEEL + 4], period, est)
            for c in range(CE_SLIP):
                packed[c] = est[c]
            for c in range(4):
                packed[CE_SLIP + c] = est[EO_SLIP + c]
            for c in range(NCOL):
                packed[CE_GYRO + c] = frame[c]
            for w in range(4):
                asked[w] = 0.0
            ok = _guarded(update, CP[b], CS[b], packed, period, asked)
            raised[b] = not ok
            if not (ok and _valid_torques(asked)):
                fault[b] = j
                for w in range(4):
                    fault_Nm[b, w] = asked[w]
                done[b] = True
                break
            limit_wheels(A[b], asked, est[EO_SLIP:EO_SLIP + 4], torque, duty)
            if not _lane_act(b, j, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux, est, duty,
                             metrics, stop_on_lift, ws, scratch, out, command):
                done[b] = True
                break


@njit(cache=True)
def _sense_tick(j, r, noise, timing, P, sp, E, x, steer, tb, td, hist, hist_t, ES, calib, g_cal, aux, dx, frame, est,
                steps, done):
    """Tick j (row r of the noise block) of every lane up to its controller: a stepping lane's estimate in est,
    the stepping lanes in steps[:count]; returns count."""
    count = 0
    for b in range(x.shape[0]):
        if done[b]:
            continue
        ph = _lane_sense(b, j, noise[b, r], timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal, aux[b],
                         dx[b], frame[b])
        if ph == 0:
            done[b] = True
        elif ph == 2:
            f = frame[b]
            estimator_update(E[b], ES[b], f[COL_GYRO:COL_GYRO + 3], f[COL_ACCEL:COL_ACCEL + 3],
                             f[COL_WHEEL:COL_WHEEL + 4], timing[b, T_PERIOD], est[b])
            steps[count] = b
            count += 1
    return count


@njit(cache=True)
def _act_tick(j, steps, asked, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux, est, metrics,
              done, stop_on_lift, ws, scratch, out, command, torque, duty):
    """Tick j of the stepping lanes steps[i] after their controllers asked for asked[i] (N·m, WHEELS order): the
    safety half of allocation (rig.control.allocation.limit_wheels), then the car and the plant. Returns -1, or
    (nothing done) the first i whose torques are not all finite and >= 0."""
    for i in range(asked.shape[0]):
        if not _valid_torques(asked[i]):
            return i
    for i in range(asked.shape[0]):
        b = steps[i]
        limit_wheels(A[b], asked[i], est[b, EO_SLIP:EO_SLIP + 4], torque, duty)
        if not _lane_act(b, j, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux[b], est[b], duty,
                         metrics, stop_on_lift, ws, scratch, out, command):
            done[b] = True
    return -1


def _is_builtin(controller) -> bool:
    return isinstance(controller, str) and controller in LAW_NAMES or getattr(controller, "builtin", None) is not None


def compiled_update(controller):
    """The @njit update of a loaded controller that provides the compiled form
    (rig.control.interface.CompiledController), else None."""
    from rig.control.interface import CompiledController
    cls = getattr(controller, "cls", None)
    if isinstance(cls, type) and issubclass(cls, CompiledController):
        return cls.compiled_update
    return None


def run_lanes(lanes: Sequence[Lane], stop_at_two_wheel_lift: bool = True, block_ticks: int = 1024,
              progress: Callable[[int], None] | None = None) -> BatchResult:
    """Every lane's closed-loop run, in lockstep; progress(ticks) is called after each block.

    Lanes of the built-in laws run in the compiled block kernel; lanes of a controller that provides a
    compiled update (rig.control.interface.CompiledController) in a compiled block kernel with that update in
    the law's place, one kernel per controller; lanes of plain-Python controllers (a spec or
    rig.control.loading.LoadedController as Lane.controller) in lockstep too, the plant, sensors and
    estimator compiled and each lane's controller called from Python every tick. A lane's numbers are those
    of its run_sil either way."""
    if not lanes:
        return BatchResult(np.zeros((0, NM)), np.zeros(0))
    if block_ticks < 1:
        raise ValueError(f"block_ticks must be >= 1, got {block_ticks}")
    from rig.control.loading import load_controller
    lanes = [lane if _is_builtin(lane.controller) or not isinstance(lane.controller, str)
             else dataclasses.replace(lane, controller=load_controller(lane.controller)) for lane in lanes]
    groups: dict[object, list[int]] = {}
    for i, lane in enumerate(lanes):
        update = None if _is_builtin(lane.controller) else compiled_update(lane.controller)
        key = "builtin" if _is_builtin(lane.controller) else "python" if update is None else update
        groups.setdefault(key, []).append(i)
    if list(groups) == ["builtin"]:
        return _run_lanes(lanes, stop_at_two_wheel_lift, block_ticks, progress, None)
    values, speed = np.zeros((len(lanes), NM)), np.zeros(len(lanes))
    for key, idx in groups.items():
        mode = None if key == "builtin" else key
        part = _run_lanes([lanes[i] for i in idx], stop_at_two_wheel_lift, block_ticks, progress, mode, idx)
        values[idx], speed[idx] = part.values, part.entry_speed_mps
    return BatchResult(values, speed)


def _run_lanes(lanes, stop_at_two_wheel_lift, block_ticks, progress, mode, index=None) -> BatchResult:
    """mode: None (built-in laws), "python" (plain-Python controllers) or a compiled update; index: the
    lanes' numbers in the caller's batch (for a fault's message)."""
    pk = _Packed(lanes)
    n = len(lanes)
    mstate = np.zeros((n, 4))
    mstate[:, K.MS_TCS] = np.nan
    steer, tb, td, act = np.zeros(n), np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
    ring, ring_pos = np.zeros((n, pk.ring_rows, 4)), np.zeros((n, 1), dtype=np.int64)
    hist, hist_t = np.zeros((n, pk.history, NCOL)), np.zeros((n, pk.history))
    ES = np.tile(initial_state(), (n, 1))
    LS = np.tile(initial_law_state(), (n, 1))
    assert ES.shape[1] == NES and LS.shape[1] == NLS
    calib = np.zeros((n, 6))
    metrics = np.zeros((n, NM))
    metrics[:, M_SLIP] = np.inf
    metrics[:, M_LIFT] = np.nan
    done = np.zeros(n, dtype=np.bool_)
    rngs = [np.random.default_rng(s) for s in pk.seeds]
    total = int(np.max(pk.timing[:, T_NCAL] + pk.timing[:, T_NTICK]))
    noise = np.zeros((n, block_ticks, NCOL))
    if mode == "python":
        _python_blocks(lanes, pk, block_ticks, total, noise, rngs, done, mstate, steer, tb, td, act, ring, ring_pos,
                       hist, hist_t, ES, calib, metrics, stop_at_two_wheel_lift, progress)
        return BatchResult(metrics, pk.speed)
    if mode is not None:
        _compiled_blocks(mode, lanes, pk, block_ticks, total, noise, rngs, done, mstate, steer, tb, td, act, ring,
                         ring_pos, hist, hist_t, ES, calib, metrics, stop_at_two_wheel_lift, progress,
                         index or list(range(n)))
        return BatchResult(metrics, pk.speed)
    for j0 in range(0, total, block_ticks):
        _draw(pk, rngs, noise, done)
        _sil_block(j0, block_ticks, noise, pk.timing, pk.P, pk.Mp, pk.sp, pk.E, pk.L, pk.A, pk.table, pk.x,
                   mstate, steer, tb, td, act, ring, ring_pos, hist, hist_t, ES, LS, calib, metrics, done,
                   stop_at_two_wheel_lift, G_MPS2)
        if progress is not None:
            progress(min(block_ticks, total - j0))
        if done.all():
            break
    return BatchResult(metrics, pk.speed)


def _compiled_blocks(update, lanes, pk, block_ticks, total, noise, rngs, done, mstate, steer, tb, td, act, ring,
                     ring_pos, hist, hist_t, ES, calib, metrics, stop, progress, index) -> None:
    """The lanes of one compiled controller: every lane's instance gives its params and initial state, then
    the compiled block kernel runs them all with that update; a fault code becomes a ControllerFault."""
    from rig.control.interface import ControllerFault, check_torques
    n = len(lanes)
    rows, names = [], []
    for lane in lanes:
        ctrl = lane.controller.build(lane.params)
        rows.append(ctrl.compiled_arrays())
        names.append(lane.controller.name)
    width_p, width_s = max(1, max(r[0].size for r in rows)), max(1, max(r[1].size for r in rows))
    CP, CS = np.zeros((n, width_p)), np.zeros((n, width_s))   # short rows padded with trailing zeros
    for b, (params, state) in enumerate(rows):
        CP[b, :params.size], CS[b, :state.size] = params, state
    fault, fault_Nm, raised = np.full(n, -1, dtype=np.int64), np.zeros((n, 4)), np.zeros(n, dtype=np.bool_)
    for j0 in range(0, total, block_ticks):
        _draw(pk, rngs, noise, done)
        try:
            _compiled_block(update, j0, block_ticks, noise, pk.timing, pk.P, pk.Mp, pk.sp, pk.E, pk.A, pk.x, mstate,
                            steer, tb, td, act, ring, ring_pos, hist, hist_t, ES, CP, CS, calib, metrics, done, fault,
                            fault_Nm, raised, stop, G_MPS2)
        except Exception as exc:
            text = "; ".join(p.strip() for p in str(exc).splitlines() if p.strip()) or "(no message)"
            text = text if len(text) <= 240 else text[:237] + "..."
            raise ControllerFault(f"controller {names[0]} raised {type(exc).__name__}: {text} in its compiled update "
                                  f"(one of its {n} lanes, ticks {j0}-{j0 + block_ticks - 1})") from exc
        bad = np.flatnonzero(fault >= 0)
        if bad.size:
            b = int(bad[np.argmin(fault[bad])])
            where = f"in its compiled update (lane {index[b]}, tick {int(fault[b])})"
            if raised[b]:
                raise ControllerFault(f"controller {names[b]} raised an exception {where}; numba does not carry it "
                                      "out of the batch's kernel: run_sil (rig sil) of this lane calls the same "
                                      "update through Python and names it")
            try:
                check_torques(names[b], fault_Nm[b], np.empty(4))
            except ControllerFault as exc:
                raise ControllerFault(f"{exc} {where}") from None
            raise AssertionError("a fault code for torques that pass the check")  # pragma: no cover
        if progress is not None:
            progress(min(block_ticks, total - j0))
        if done.all():
            break


def _draw(pk, rngs, noise, done) -> None:
    """The next block of sensor noise of every lane not done, in the order the scalar sensors draw it."""
    for b in np.flatnonzero(~done):
        cols = pk.draw_cols[b]
        if cols.size == NCOL:
            rngs[b].standard_normal(out=noise[b])                # every channel noisy: in place
        elif cols.size:
            noise[b][:, cols] = rngs[b].standard_normal((noise.shape[1], cols.size))


def _python_blocks(lanes, pk, block_ticks, total, noise, rngs, done, mstate, steer, tb, td, act, ring, ring_pos,
                   hist, hist_t, ES, calib, metrics, stop, progress) -> None:
    """The lanes of plain-Python controllers: per tick the compiled sensing and estimator for every lane,
    each lane's controller in Python, then the compiled limits, car and plant."""
    from rig.control.interface import ControllerEstimate, ControllerFault, check_torques
    from rig.control.loading import load_controller
    n = len(lanes)
    ctrls, names = [], []
    for lane in lanes:
        loaded = lane.controller if not isinstance(lane.controller, str) else load_controller(lane.controller)
        ctrl = loaded.build(lane.params)
        ctrl.reset()
        ctrls.append(ctrl)
        names.append(loaded.name)
    periods = pk.timing[:, T_PERIOD].tolist()
    aux, dx, frame, est = np.zeros((n, K.NAUX)), np.zeros((n, K.NX)), np.zeros((n, NCOL)), np.zeros((n, NEO))
    steps = np.zeros(n, dtype=np.int64)
    ws, scratch, out = np.empty((6, K.NWS)), np.empty(K.NAUX), np.empty(K.NX)
    command, torque, duty = np.empty(4), np.empty(4), np.empty(4)
    new = ControllerEstimate
    for j0 in range(0, total, block_ticks):
        _draw(pk, rngs, noise, done)
        for r in range(block_ticks):
            j = j0 + r
            count = _sense_tick(j, r, noise, pk.timing, pk.P, pk.sp, pk.E, pk.x, steer, tb, td, hist, hist_t, ES,
                                calib, G_MPS2, aux, dx, frame, est, steps, done)
            if count:
                lanes_now = steps[:count]
                rows, frames = est.tolist(), frame.tolist()
                asked = []
                for b in lanes_now.tolist():
                    e, f = rows[b], frames[b]
                    ce = new(e[0], e[1], e[2], e[3], e[4], e[5], e[6], (e[8], e[9], e[10], e[11]),
                             (f[0], f[1], f[2]), (f[3], f[4], f[5]), (f[6], f[7], f[8], f[9]))
                    try:
                        asked.append(ctrls[b].update(ce, periods[b]))
                    except Exception as exc:
                        text = "; ".join(p.strip() for p in str(exc).splitlines() if p.strip())
                        raise ControllerFault(f"controller {names[b]} raised {type(exc).__name__}: "
                                              f"{text or '(no message)'} in update (lane {b}, tick {j})") from exc
                try:
                    torques = np.array(asked, dtype=float)
                except (TypeError, ValueError):
                    torques = None
                if torques is None or torques.shape != (count, 4):
                    for b, value in zip(lanes_now.tolist(), asked):
                        check_torques(names[b], value, np.empty(4))
                    raise ControllerFault(f"controllers {sorted(set(names))} returned {len(asked)} results that do "
                                          "not stack to four torques each")
            else:
                lanes_now, torques, asked = steps[:0], np.zeros((0, 4)), []
            bad = _act_tick(j, lanes_now, torques, pk.timing, pk.P, pk.Mp, pk.A, pk.x, mstate, steer, tb, td, act,
                            ring, ring_pos, aux, est, metrics, done, stop, ws, scratch, out, command, torque, duty)
            if bad >= 0:
                b = int(lanes_now[bad])
                check_torques(names[b], asked[bad], np.empty(4))
            if done.all():
                break
        if progress is not None:
            progress(min(block_ticks, total - j0))
        if done.all():
            break
