"""The compiled numerical core of the 8-DOF model: packed layouts and the one set of kernels.

Everything here works on flat float64 arrays so that numba compiles it once and the same
code serves `Model.step`, whole-run `simulate` and parallel batches. The Python-facing
objects live in sim.model, sim.maneuvers, sim.catalog and sim.simulate.
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit, prange

from .params import G_MPS2, VehicleParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# ---- packed vehicle parameters -------------------------------------------------------------
M, MS, MUF, MUR, LF, LR, TF, TR, HCG, H, HRF, HRR, HUF, HUR = range(14)
IXS, IZ, IXZ, KPF, KPR, CPF, CPR, RW, IW, FRR, WEPS = range(14, 25)
MU, CAF, CAR, CXF, CXR, KAPPA, EPSR, VEPS, DRAG, FZ0F, FZ0R = range(25, 36)
MINV = 36                       # 9 entries, row-major inverse of the (v, r, p) mass matrix
TAUB, RATEB, TBMF, TBMR, DELAYB, MAXSTEP, GRAV = range(45, 52)
HSLIP = 52                      # height above the roll axis of the point whose lateral velocity the tires see
NP = 53

# ---- state vector --------------------------------------------------------------------------
U, V, R, PHI, PR, OM = 0, 1, 2, 3, 4, 5         # OM..OM+3: wheel spins fl, fr, rl, rr
XE, YE, PSI = 9, 10, 11                          # path in the earth frame
AXM, AYM = 12, 13                                # frame accelerations of the previous step (spec 1.5)
NX = 14

# ---- per-evaluation outputs ----------------------------------------------------------------
A_FZ, A_FXW, A_FYW, A_SIG, A_TANA = 0, 4, 8, 12, 16      # A_TANA: tan(slip angle)
A_AXCG, A_AYCG, A_LTR, A_LTRF, A_LTRR, A_LIFT, A_AXF, A_AYF = 20, 21, 22, 23, 24, 25, 29, 30
NAUX = 31
NWS = max(NX, NAUX)              # width of the RK4 workspace rows


def pack_params(p: VehicleParams) -> np.ndarray:
    """Flatten a parameter set into the kernel layout."""
    g, m, s, w, t, b = p.geometry, p.mass, p.suspension, p.wheel, p.tire, p.brake
    h = g.sprung_cg_above_roll_axis_m
    out = np.zeros(NP)
    out[[M, MS, MUF, MUR]] = m.total_kg, m.sprung_kg, m.unsprung_front_kg, m.unsprung_rear_kg
    out[[LF, LR, TF, TR, HCG, H]] = g.lf_m, g.lr_m, g.track_front_m, g.track_rear_m, g.cg_height_m, h
    out[[HRF, HRR, HUF, HUR]] = (g.roll_axis_height_front_m, g.roll_axis_height_rear_m,
                                 g.unsprung_cg_height_front_m, g.unsprung_cg_height_rear_m)
    out[[IXS, IZ, IXZ]] = p.inertia.roll_sprung_kgm2, p.inertia.yaw_kgm2, p.inertia.roll_yaw_product_kgm2
    out[[KPF, KPR, CPF, CPR]] = (s.roll_stiffness_front_Nm_per_rad, s.roll_stiffness_rear_Nm_per_rad,
                                 s.roll_damping_front_Nms_per_rad, s.roll_damping_rear_Nms_per_rad)
    out[[RW, IW, FRR, WEPS]] = w.radius_m, w.inertia_kgm2, w.rolling_resistance, w.brake_sign_rate_radps
    out[[MU, CAF, CAR, CXF, CXR]] = (t.mu, t.cornering_stiffness_front_N_per_rad,
                                     t.cornering_stiffness_rear_N_per_rad,
                                     t.longitudinal_stiffness_front_N, t.longitudinal_stiffness_rear_N)
    out[[KAPPA, EPSR, VEPS]] = t.load_sensitivity, t.friction_speed_decay_s_per_m, t.slip_speed_floor_mps
    out[DRAG] = 0.5 * p.aero.air_density_kgpm3 * p.aero.drag_area_m2
    fz = p.static_normal_force_N
    out[[FZ0F, FZ0R]] = fz[0], fz[2]
    mass_matrix = np.array([[m.total_kg, 0.0, -m.sprung_kg * h],
                            [0.0, p.inertia.yaw_kgm2, -p.inertia.roll_yaw_product_kgm2],
                            [-m.sprung_kg * h, -p.inertia.roll_yaw_product_kgm2,
                             p.inertia.roll_sprung_kgm2 + m.sprung_kg * h * h]])
    out[MINV:MINV + 9] = np.linalg.inv(mass_matrix).ravel()
    out[[TAUB, RATEB, TBMF, TBMR, DELAYB]] = (b.time_constant_s, b.rate_limit_Nm_per_s,
                                              b.torque_max_front_Nm, b.torque_max_rear_Nm, b.delay_s)
    out[MAXSTEP] = p.integration.max_step_s
    out[GRAV] = G_MPS2
    out[HSLIP] = g.tire_slip_point_above_roll_axis_m
    return out


# ---- tire (spec 2.1) ----------------------------------------------------------------------------
# Dugoff lives here, not in its own module, because numba inlines it into the cached kernels below and a
# cached function is invalidated only by changes to its own file: an edit to a separate tire module left
# stale machine code in __pycache__. sim.tire re-exports it.
@njit(cache=True, inline="always")
def dugoff(fz_N: float, sigma: float, tan_alpha: float, cx_N: float, calpha_N_per_rad: float, mu0: float,
           kappa: float, fz0_N: float, eps_r_s_per_m: float, vwx_mps: float) -> tuple[float, float]:
    """Wheel-frame (Fx, Fy) of one tire from slip ratio and tan(slip angle); Rajamani signs
    (sigma < 0 braking, alpha > 0 gives Fy > 0)."""
    if fz_N <= 0.0:
        return 0.0, 0.0
    # load sensitivity C(Fz) = C0 (Fz/Fz0)(1 - kappa (Fz/Fz0 - 1)) for every kappa: kappa = 0 is the limit of
    # small kappa (stiffness proportional to load), not a switch back to constant stiffness
    load = fz_N / fz0_N
    scale = load * (1.0 - kappa * (load - 1.0))
    if scale < 0.0:
        scale = 0.0
    cx_N = cx_N * scale
    calpha_N_per_rad = calpha_N_per_rad * scale
    tan_a = tan_alpha
    mu = mu0
    if eps_r_s_per_m != 0.0:
        mu = mu0 * (1.0 - eps_r_s_per_m * abs(vwx_mps) * math.sqrt(sigma * sigma + tan_a * tan_a))
        if mu < 0.0:
            mu = 0.0
    sx = cx_N * sigma
    sy = calpha_N_per_rad * tan_a
    d = math.sqrt(sx * sx + sy * sy)
    if d == 0.0:
        return 0.0, 0.0
    inv_d = 1.0 / d
    lam = 0.5 * mu * fz_N * (1.0 + sigma) * inv_d
    if lam >= 1.0:
        # linear region: 1 + sigma >= 2 d / (mu Fz) > 0 here
        k = 1.0 / (1.0 + sigma)
    else:
        k = mu * fz_N * (1.0 - 0.5 * lam) * inv_d
    return k * sx, k * sy


@njit(cache=True)
def _clip_axle(left: float, right: float) -> tuple[float, float]:
    """Keep both loads >= 0 with the axle total preserved (wheel lift, spec 3)."""
    if left < 0.0:
        return 0.0, max(left + right, 0.0)
    if right < 0.0:
        return max(left + right, 0.0), 0.0
    return left, right


@njit(cache=True)
def steer_trig(delta: float) -> tuple[float, float, float]:
    """(cos, sin, tan) of the front road-wheel angle."""
    return math.cos(delta), math.sin(delta), math.tan(delta)


@njit(cache=True)
def eval_dynamics(x: FloatArray, steer: tuple[float, float, float], tb: FloatArray, td: FloatArray,
                  P: FloatArray, dx: FloatArray, aux: FloatArray) -> None:
    """State derivative dx and outputs aux at state x; steer = steer_trig(road-wheel angle)."""
    u, v, r, phi, p = x[U], x[V], x[R], x[PHI], x[PR]
    m, ms, g = P[M], P[MS], P[GRAV]
    lf, lr, tf, tr, h = P[LF], P[LR], P[TF], P[TR], P[H]
    wb = lf + lr
    ax_prev, ay_prev = x[AXM], x[AYM]

    # normal forces with longitudinal and lateral load transfer (spec 3)
    dfx = m * ax_prev * P[HCG] / (2.0 * wb)
    dff = (P[KPF] * phi + P[CPF] * p + ms * ay_prev * P[HRF] * lr / wb
           + P[MUF] * ay_prev * P[HUF]) / tf
    dfr = (P[KPR] * phi + P[CPR] * p + ms * ay_prev * P[HRR] * lf / wb
           + P[MUR] * ay_prev * P[HUR]) / tr
    fzf, fzr = m * g * lr / (2.0 * wb), m * g * lf / (2.0 * wb)
    aux[A_FZ + 0], aux[A_FZ + 1] = _clip_axle(fzf - dfx - dff, fzf - dfx + dff)
    aux[A_FZ + 2], aux[A_FZ + 3] = _clip_axle(fzr + dfx - dfr, fzr + dfx + dfr)

    sum_fx = 0.0
    sum_fy = 0.0
    sum_mz = 0.0
    rw, veps = P[RW], P[VEPS]
    cd_f, sd_f, td_f = steer[0], steer[1], steer[2]
    moving = u > 0.2 * veps
    inv_iw = 1.0 / P[IW]
    for i in range(4):
        front = i < 2
        xi = lf if front else -lr
        yi = 0.5 * (tf if front else tr) * (1.0 if i % 2 == 0 else -1.0)
        cd, sd, tan_d = (cd_f, sd_f, td_f) if front else (1.0, 0.0, 0.0)
        cx = P[CXF] if front else P[CXR]
        ca = P[CAF] if front else P[CAR]
        fz0 = P[FZ0F] if front else P[FZ0R]
        fz = aux[A_FZ + i]
        vx = u - r * yi
        vy = v + xi * r - P[HSLIP] * p      # HSLIP = 0: the tires see the roll axis's (ground's) velocity
        vwx = vx * cd + vy * sd
        # alpha = delta - atan(vy / vx), via tan(a - b) so the tire needs no atan/tan pair
        tan_b = vy / max(vx, veps) if moving else tan_d
        tan_a = (tan_d - tan_b) / (1.0 + tan_d * tan_b) if front else -tan_b
        om = x[OM + i]
        sigma = (rw * om - vwx) / max(abs(vwx), abs(rw * om), veps)
        fxw, fyw = dugoff(fz, sigma, tan_a, cx, ca, P[MU], P[KAPPA], fz0, P[EPSR], vwx)
        fxb = fxw * cd - fyw * sd
        fyb = fxw * sd + fyw * cd
        sum_fx += fxb
        sum_fy += fyb
        sum_mz += xi * fyb - yi * fxb
        # brake and rolling resistance both oppose the wheel's spin, sgn(omega) ~ tanh(omega/omega_eps): they
        # vanish at rest instead of driving a standing wheel backwards (tanh is exactly 1 above 19 omega_eps)
        sgn = math.tanh(om / P[WEPS])
        brake = tb[i] * sgn if tb[i] != 0.0 else 0.0
        roll_res = rw * P[FRR] * fz * sgn if P[FRR] != 0.0 else 0.0
        dx[OM + i] = (td[i] - brake - rw * fxw - roll_res) * inv_iw
        aux[A_FXW + i] = fxw
        aux[A_FYW + i] = fyw
        aux[A_SIG + i] = sigma
        aux[A_TANA + i] = tan_a            # tan(alpha); sim.simulate converts to the angle
        aux[A_LIFT + i] = 1.0 if fz <= 0.0 else 0.0

    drag = P[DRAG] * u * abs(u)
    b0 = sum_fy - m * u * r
    b1 = sum_mz
    b2 = ms * g * h * math.sin(phi) - (P[KPF] + P[KPR]) * phi - (P[CPF] + P[CPR]) * p + ms * h * u * r
    mi = MINV
    vdot = P[mi] * b0 + P[mi + 1] * b1 + P[mi + 2] * b2
    rdot = P[mi + 3] * b0 + P[mi + 4] * b1 + P[mi + 5] * b2
    pdot = P[mi + 6] * b0 + P[mi + 7] * b1 + P[mi + 8] * b2
    udot = (sum_fx - drag) / m + v * r - 2.0 * ms * h * r * p / m
    dx[U], dx[V], dx[R], dx[PHI], dx[PR] = udot, vdot, rdot, p, pdot
    cpsi, spsi = math.cos(x[PSI]), math.sin(x[PSI])
    dx[XE] = u * cpsi - v * spsi
    dx[YE] = u * spsi + v * cpsi
    dx[PSI] = r
    dx[AXM] = 0.0
    dx[AYM] = 0.0

    fz_fl, fz_fr, fz_rl, fz_rr = aux[A_FZ], aux[A_FZ + 1], aux[A_FZ + 2], aux[A_FZ + 3]
    total = fz_fl + fz_fr + fz_rl + fz_rr
    aux[A_LTR] = (fz_fr + fz_rr - fz_fl - fz_rl) / total
    aux[A_LTRF] = (fz_fr - fz_fl) / max(fz_fr + fz_fl, 1e-12)
    aux[A_LTRR] = (fz_rr - fz_rl) / max(fz_rr + fz_rl, 1e-12)
    aux[A_AXCG] = (sum_fx - drag) / m
    aux[A_AYCG] = sum_fy / m
    aux[A_AXF] = udot - v * r
    aux[A_AYF] = vdot + u * r


@njit(cache=True)
def rk4_step(x: FloatArray, delta: float, tb: FloatArray, td: FloatArray, P: FloatArray, dt: float,
             ws: FloatArray, aux: FloatArray, out: FloatArray) -> None:
    """One RK4 step from x into out; aux holds the outputs at x (the k1 evaluation).

    Normal forces use the frame accelerations stored in the state (one-step lag, spec 1.5);
    they are refreshed from the k1 evaluation at the end of the step.
    """
    k1, k2, k3, k4, xt = ws[0], ws[1], ws[2], ws[3], ws[4]
    scratch = ws[5]                 # NAUX wide: outputs of the inner stages, discarded
    steer = steer_trig(delta)       # the road-wheel angle is held over the step
    eval_dynamics(x, steer, tb, td, P, k1, aux)
    for j in range(NX):
        xt[j] = x[j] + 0.5 * dt * k1[j]
    eval_dynamics(xt, steer, tb, td, P, k2, scratch)
    for j in range(NX):
        xt[j] = x[j] + 0.5 * dt * k2[j]
    eval_dynamics(xt, steer, tb, td, P, k3, scratch)
    for j in range(NX):
        xt[j] = x[j] + dt * k3[j]
    eval_dynamics(xt, steer, tb, td, P, k4, scratch)
    for j in range(NX):
        out[j] = x[j] + dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    out[AXM] = aux[A_AXF]
    out[AYM] = aux[A_AYF]


RK4_STABLE = 1.5    # h * |lambda| kept below this (RK4's real-axis limit is 2.78; margin for load sensitivity)


@njit(cache=True)
def stable_step(x: FloatArray, tb: FloatArray, td: FloatArray, P: FloatArray, dt: float) -> float:
    """The largest RK4 step the stiff wheel-spin modes allow anywhere in the next dt (spec 1.5).

    A wheel's eigenvalue is about -(R_w^2 C_x / max(|v_x|, |R_w omega|, v_eps) + (T_b + R_w f_rr F_z)
    sech^2(omega/omega_eps) / omega_eps) / I_w: it grows as the car slows and as a braked wheel nears lock. Judged at the step's
    start alone it misses a wheel that locks within the step (a brake far above mu F_z R_w takes omega
    through zero in one step; RK4 then settles on a false equilibrium, a half-locked wheel). So omega is
    bounded over the whole step: |d omega/dt| <= (|T_d| + T_b + R_w (mu + f_rr) F_z,axle) / I_w, with the
    axle's total load bounding the wheel's (a_x is held over the step), and the stiffness is taken at the
    smallest |omega| the wheel can reach.
    """
    rw, veps, weps, iw = P[RW], P[VEPS], P[WEPS], P[IW]
    wb = P[LF] + P[LR]
    dfx = P[M] * x[AXM] * P[HCG] / wb                    # twice the per-wheel transfer of eval_dynamics
    axle_f = max(P[M] * P[GRAV] * P[LR] / wb - dfx, 0.0)
    axle_r = max(P[M] * P[GRAV] * P[LF] / wb + dfx, 0.0)
    lam = 0.0
    for i in range(4):
        om = x[OM + i]
        front = i < 2
        cx = P[CXF] if front else P[CXR]
        fz_max = axle_f if front else axle_r
        reach = dt * (abs(td[i]) + tb[i] + rw * (P[MU] + P[FRR]) * fz_max) / iw
        om_min = max(abs(om) - reach, 0.0)
        li = rw * rw * cx / max(abs(x[U]), rw * om_min, veps)
        if tb[i] != 0.0 or P[FRR] != 0.0:
            th = math.tanh(om_min / weps)
            li += (tb[i] + rw * P[FRR] * fz_max) * (1.0 - th * th) / weps
        lam = max(lam, li)
    lam /= iw
    return min(P[MAXSTEP], RK4_STABLE / lam) if lam > 0.0 else P[MAXSTEP]  # type: ignore[no-any-return]  # numpy scalar indexing is Any


@njit(cache=True)
def advance(x: FloatArray, delta: float, tb: FloatArray, td: FloatArray, P: FloatArray, dt: float,
            ws: FloatArray, aux: FloatArray, scratch: FloatArray, out: FloatArray) -> None:
    """Advance x by dt in equal RK4 sub-steps no longer than stable_step; aux gets the outputs at x."""
    n = max(1, int(math.ceil(dt / stable_step(x, tb, td, P, dt) - 1e-9)))
    h = dt / n
    rk4_step(x, delta, tb, td, P, h, ws, aux, out)
    for _ in range(1, n):
        rk4_step(out, delta, tb, td, P, h, ws, scratch, out)   # in place: each out[j] reads only x[j]


@njit(cache=True)
def step_substeps(x: FloatArray, delta: float, tb: FloatArray, td: FloatArray, P: FloatArray, dt: float,
                  out: FloatArray) -> FloatArray:
    """Model.step: advance x by dt into out; returns the outputs at x."""
    ws = np.empty((6, NWS))
    aux = np.empty(NAUX)
    scratch = np.empty(NAUX)
    advance(x, delta, tb, td, P, dt, ws, aux, scratch, out)
    return aux


@njit(cache=True)
def outputs_at(x: FloatArray, delta: float, tb: FloatArray, td: FloatArray,
               P: FloatArray) -> tuple[FloatArray, FloatArray]:
    dx = np.empty(NX)
    aux = np.empty(NAUX)
    eval_dynamics(x, steer_trig(delta), tb, td, P, dx, aux)
    return dx, aux


# ---- brake actuator (spec 7.2): delay, first-order lag, rate limit, saturation ----------------
@njit(cache=True)
def brake_step(torque: FloatArray, ring: FloatArray, ring_pos: IntArray, command: FloatArray,
               tmax: FloatArray, tau: float, rate: float, dt: float) -> None:
    """Advance the actuator torques in place; ring holds delayed commands (len = delay steps)."""
    nd = ring.shape[0]
    if nd > 0:
        pos = ring_pos[0]
        delayed = ring[pos].copy()
        ring[pos, :] = command
        ring_pos[0] = (pos + 1) % nd
    else:
        delayed = command
    a = 1.0 - math.exp(-dt / tau)
    for i in range(4):
        target = min(max(delayed[i], 0.0), tmax[i])
        d = (target - torque[i]) * a
        lim = rate * dt
        d = min(max(d, -lim), lim)
        torque[i] = min(max(torque[i] + d, 0.0), tmax[i])


@njit(cache=True)
def brake_series(commands: FloatArray, torque: FloatArray, ring: FloatArray, ring_pos: IntArray,
                 tmax: FloatArray, tau: float, rate: float, dt: float, out: FloatArray) -> None:
    """brake_step once per row of commands (n, 4), in place on the actuator state; out (n, 4) gets the
    delivered torques. run_one's actuator path, resumable (sim.simulate.InputRun carries the state)."""
    for k in range(commands.shape[0]):
        brake_step(torque, ring, ring_pos, commands[k], tmax, tau, rate, dt)
        for i in range(4):
            out[k, i] = torque[i]


# ---- maneuvers --------------------------------------------------------------------------
K_RAMP_HOLD, K_FISHHOOK, K_PRESCRIBED, K_SINE_DWELL, K_TABLE = 0, 1, 2, 3, 4
(MK_KIND, MK_DIR, MK_T0, MK_AMP, MK_RATE, MK_TRIG, MK_DWELL, MK_HOLD, MK_RET,
 MK_CRUISE, MK_CGAIN, MK_SPEED, MK_NTAB) = range(13)
NM = 13     # the header; a K_TABLE maneuver appends its MK_NTAB times, then its MK_NTAB road-wheel angles
# maneuver state: phase, time the phase began, current road-wheel angle, time of countersteer
MS_PHASE, MS_TPH, MS_DELTA, MS_TCS = range(4)
PH_WAIT, PH_RAMP1, PH_DWELL, PH_RAMP2, PH_HOLD, PH_RETURN, PH_DONE = range(7)


@njit(cache=True)
def _toward(value: float, target: float, max_change: float) -> float:
    if value < target:
        return min(value + max_change, target)
    return max(value - max_change, target)


@njit(cache=True)
def maneuver_update(Mp: FloatArray, mstate: FloatArray, t: float, roll_rate: float,
                    dt: float) -> tuple[float, bool]:
    """Advance the steering state machine by dt; returns (road-wheel angle, throttle held)."""
    if Mp[MK_KIND] == K_SINE_DWELL:
        return _sine_dwell_update(Mp, mstate, t)
    if Mp[MK_KIND] == K_TABLE:
        return _table_update(Mp, mstate, t)
    ph = int(mstate[MS_PHASE])
    d = Mp[MK_DIR]
    amp = Mp[MK_AMP]
    delta = mstate[MS_DELTA]
    if ph == PH_WAIT and t >= Mp[MK_T0]:
        ph = PH_RAMP1
        mstate[MS_TPH] = t
    if ph == PH_RAMP1:
        delta = _toward(delta, d * amp, Mp[MK_RATE] * dt)
        if delta == d * amp:
            ph = PH_DWELL if Mp[MK_KIND] == K_FISHHOOK else PH_HOLD
            mstate[MS_TPH] = t
    elif ph == PH_DWELL:
        triggered = not math.isnan(Mp[MK_TRIG]) and d * roll_rate <= Mp[MK_TRIG]
        if triggered or t - mstate[MS_TPH] >= Mp[MK_DWELL]:
            ph = PH_RAMP2
            mstate[MS_TPH] = t
            mstate[MS_TCS] = t
    elif ph == PH_RAMP2:
        delta = _toward(delta, -d * amp, Mp[MK_RATE] * dt)
        if delta == -d * amp:
            ph = PH_HOLD
            mstate[MS_TPH] = t
    elif ph == PH_HOLD:
        if t - mstate[MS_TPH] >= Mp[MK_HOLD]:
            ph = PH_RETURN
            mstate[MS_TPH] = t
    elif ph == PH_RETURN:
        delta = _toward(delta, 0.0, amp / max(Mp[MK_RET], 1e-9) * dt)
        if delta == 0.0:
            ph = PH_DONE
    mstate[MS_PHASE] = ph
    mstate[MS_DELTA] = delta
    throttle = Mp[MK_CRUISE] != 0.0 or ph == PH_WAIT
    return delta, throttle


@njit(cache=True)
def _sine_dwell_update(Mp: FloatArray, mstate: FloatArray, t: float) -> tuple[float, bool]:
    """FMVSS 126 sine with dwell: d A sin(w tau) up to the second peak (tau = 3/4 period), held there for the
    dwell, then the last quarter period back to zero; tau = t - t0, w = MK_RATE (rad/s)."""
    d, amp, w, dwell = Mp[MK_DIR], Mp[MK_AMP], Mp[MK_RATE], Mp[MK_DWELL]
    tau = t - Mp[MK_T0]
    quarter = 0.5 * math.pi / w
    if tau < 0.0:
        ph, delta = PH_WAIT, 0.0
    elif tau < 3.0 * quarter:
        ph = PH_RAMP1 if tau < 2.0 * quarter else PH_RAMP2
        delta = d * amp * math.sin(w * tau)
        if ph == PH_RAMP2 and math.isnan(mstate[MS_TCS]):
            mstate[MS_TCS] = t
    elif tau < 3.0 * quarter + dwell:
        ph, delta = PH_DWELL, -d * amp
    elif tau < 4.0 * quarter + dwell:
        ph, delta = PH_RETURN, d * amp * math.sin(w * (tau - dwell))
    else:
        ph, delta = PH_DONE, 0.0
    mstate[MS_PHASE] = ph
    mstate[MS_DELTA] = delta
    return delta, Mp[MK_CRUISE] != 0.0 or ph == PH_WAIT


@njit(cache=True)
def _table_update(Mp: FloatArray, mstate: FloatArray, t: float) -> tuple[float, bool]:
    """A steering table: d x the road-wheel angle linearly interpolated in (times, angles), the first angle
    before the first time and the last after the last (phases wait, ramp, done)."""
    n = int(Mp[MK_NTAB])
    ts = Mp[NM:NM + n]
    angles = Mp[NM + n:NM + 2 * n]
    if t < ts[0]:
        ph, delta = PH_WAIT, angles[0]
    elif t >= ts[n - 1]:
        ph, delta = PH_DONE, angles[n - 1]
    else:
        ph = PH_RAMP1
        k = np.searchsorted(ts, t, side="right") - 1
        f = (t - ts[k]) / (ts[k + 1] - ts[k])
        delta = angles[k] + f * (angles[k + 1] - angles[k])
    delta *= Mp[MK_DIR]
    mstate[MS_PHASE] = ph
    mstate[MS_DELTA] = delta
    return delta, Mp[MK_CRUISE] != 0.0 or ph == PH_WAIT


@njit(cache=True)
def cruise_torque(P: FloatArray, Mp: FloatArray, u: float, td: FloatArray) -> None:
    """Equal drive torque on all wheels holding the maneuver's speed (before the first steer)."""
    total = P[M] * Mp[MK_CGAIN] * (Mp[MK_SPEED] - u) * P[RW]
    total += P[DRAG] * u * abs(u) * P[RW] + P[FRR] * P[M] * P[GRAV] * P[RW]
    for i in range(4):
        td[i] = 0.25 * total


# ---- whole runs ------------------------------------------------------------------------------
# recorded columns: t, 12 states, delta, 4 brake torques, 4 drive torques, NAUX outputs
REC_T, REC_X, REC_DELTA, REC_TB, REC_TD, REC_AUX = 0, 1, 13, 14, 18, 22
NREC = 22 + NAUX
# peaks: |phi|, |p|, |ay_cg|, |r|, |ltr|, first wheel lift t, two-wheel lift t, end speed,
#        countersteer t, end time
PK_PHI, PK_P, PK_AY, PK_R, PK_LTR, PK_LIFT1, PK_LIFT2, PK_UEND, PK_TCS, PK_TEND = range(10)
NPK = 10


@njit(cache=True)
def run_one(P: FloatArray, Mp: FloatArray, x0: FloatArray, dt: float, n_steps: int, steer_in: FloatArray,
            brake_in: FloatArray, drive_in: FloatArray, use_actuator: bool, rec: FloatArray, rec_every: int,
            peaks: FloatArray, stop_on_lift: bool) -> tuple[int, FloatArray]:
    """Integrate one run; records every rec_every steps into rec (if it has rows) and fills peaks."""
    x = x0.copy()
    out = np.empty(NX)
    ws = np.empty((6, NWS))
    aux = np.empty(NAUX)
    scratch = np.empty(NAUX)
    tb = np.zeros(4)
    td = np.zeros(4)
    cmd = np.zeros(4)
    tmax = np.array([P[TBMF], P[TBMF], P[TBMR], P[TBMR]])
    ring = np.zeros((int(round(P[DELAYB] / dt)), 4))
    ring_pos = np.zeros(1, np.int64)
    mstate = np.zeros(4)
    mstate[MS_TCS] = np.nan
    prescribed = Mp[MK_KIND] == K_PRESCRIBED
    for j in range(NPK):
        peaks[j] = 0.0
    peaks[PK_LIFT1] = np.nan
    peaks[PK_LIFT2] = np.nan
    n_rec = rec.shape[0]
    k_rec = 0
    t = 0.0
    for k in range(n_steps):
        t = k * dt
        if prescribed:
            delta = steer_in[k]
            throttle = False
        else:
            delta, throttle = maneuver_update(Mp, mstate, t, x[PR], dt)
        for i in range(4):
            cmd[i] = brake_in[k, i] if brake_in.shape[0] > 0 else 0.0
        if use_actuator:
            brake_step(tb, ring, ring_pos, cmd, tmax, P[TAUB], P[RATEB], dt)
        else:
            for i in range(4):
                tb[i] = cmd[i]
        if drive_in.shape[0] > 0:
            for i in range(4):
                td[i] = drive_in[k, i]
        elif throttle:
            cruise_torque(P, Mp, x[U], td)
        else:
            td[:] = 0.0
        advance(x, delta, tb, td, P, dt, ws, aux, scratch, out)
        # aux now holds the outputs at (t, x)
        peaks[PK_PHI] = max(peaks[PK_PHI], abs(x[PHI]))
        peaks[PK_P] = max(peaks[PK_P], abs(x[PR]))
        peaks[PK_AY] = max(peaks[PK_AY], abs(aux[A_AYCG]))
        peaks[PK_R] = max(peaks[PK_R], abs(x[R]))
        peaks[PK_LTR] = max(peaks[PK_LTR], abs(aux[A_LTR]))
        lifted_any = aux[A_LIFT] + aux[A_LIFT + 1] + aux[A_LIFT + 2] + aux[A_LIFT + 3] > 0.0
        two = (aux[A_LIFT] > 0.0 and aux[A_LIFT + 2] > 0.0) or (aux[A_LIFT + 1] > 0.0 and aux[A_LIFT + 3] > 0.0)
        if lifted_any and math.isnan(peaks[PK_LIFT1]):
            peaks[PK_LIFT1] = t
        if two and math.isnan(peaks[PK_LIFT2]):
            peaks[PK_LIFT2] = t
        if k_rec < n_rec and k % rec_every == 0:
            row = rec[k_rec]
            row[REC_T] = t
            for j in range(12):
                row[REC_X + j] = x[j]
            row[REC_DELTA] = delta
            for i in range(4):
                row[REC_TB + i] = tb[i]
                row[REC_TD + i] = td[i]
            for j in range(NAUX):
                row[REC_AUX + j] = aux[j]
            k_rec += 1
        x[:] = out
        if two and stop_on_lift:
            break
    peaks[PK_UEND] = x[U]
    peaks[PK_TCS] = mstate[MS_TCS]
    peaks[PK_TEND] = t
    return k_rec, x


@njit(cache=True, parallel=True)
def run_batch(Pmat: FloatArray, Mp: FloatArray, x0mat: FloatArray, dt: float, n_steps: int,
              peaks_out: FloatArray, stop_on_lift: bool) -> None:
    """Run many parameter variants of one maneuver in parallel; only peaks are kept."""
    n = Pmat.shape[0]
    none2 = np.zeros((0, 4))
    none1 = np.zeros(0)
    for b in prange(n):
        rec = np.zeros((0, NREC))
        run_one(Pmat[b], Mp, x0mat[b], dt, n_steps, none1, none2, none2, True, rec, 1,
                peaks_out[b], stop_on_lift)
