"""State estimation from the car's sensors: roll, roll rate, lateral acceleration, speed, slip and LTR.

Works on what an IMU on the sprung mass and four wheel encoders give (noisy, biased, quantised, late),
never on the model's states. Roll fuses the integrated roll-rate gyro (fast) with an accelerometer roll
(slow): the accelerometer's tilt from gravity, less the tilt of the kinematic lateral acceleration u·r. A
PI complementary filter does the fusion and tracks the roll-gyro bias; a level, straight calibration
before the run removes the initial biases. A step over lost samples integrates the roll rate along the line
between the samples either side (40 ms gaps across a 1.5 Hz roll swing: 0.020 deg worst error, as without
gaps, against 0.088 deg for the new rate alone; tests/rig/control/test_estimation.py). LTR is the spec 5.2 estimate from
the car's own parameters plus the roll-inertia term that 5.2 neglects (from the differentiated roll rate),
which the quasi-static form misses by ~0.1 at fishhook peaks.

The accelerometer is moved to the total CG before fusion: the car file's [imu] offset r (sim.ImuParams) is
taken off as a_cg = a_imu - w_dot x r - w x (w x r), with w the body rates and w_dot their difference over
the step. Uncompensated, an IMU 3 cm above the CG reads the roll acceleration's -p_dot z in a_y and one 3 cm
ahead the yaw acceleration's r_dot x: the a_y estimate 0.80 and 1.33 m/s^2 off an IMU at the CG's at the
scale10 fishhook's peaks (7.5 m/s^2); compensated, 0.09 and 0.07 m/s^2 (tests/rig/control/test_estimation.py). The mounting rotation is applied before the estimator, to
every IMU frame (rig.hil.loop_rx), so the frames it sees are in body axes.

The filter is one compiled kernel (`estimator_update`) on packed per-lane arrays: the scalar Estimator and
the rollover controller call it as a batch of one (about 3 us a call from Python, 42 us before as numpy
code; bench/bench_controllers.py), the batched SIL (rig.studies.sil_batch) lane by lane.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

import sim

G_MPS2 = 9.81


@dataclass(frozen=True)
class SensorFrame:
    """One sample of the car's sensors: body-frame gyro (rad/s) and specific force (m/s²), wheel speeds (rad/s)."""

    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    wheel_speed_radps: np.ndarray


@dataclass(frozen=True)
class ImuBias:
    """Constant sensor offsets removed before fusion (body frame)."""

    gyro_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class EstimatorConfig:
    """Filter time constants at the car's own scale (seconds) and the slip denominator floor."""

    roll_fusion_tau_s: float = 10.0
    bias_tau_s: float = 50.0
    accel_filter_tau_s: float = 0.01
    roll_accel_filter_tau_s: float = 0.02
    slip_speed_floor_mps: float = 0.5

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"estimator {name} must be a finite number > 0, got {value!r}")

    def scaled(self, time: float) -> "EstimatorConfig":
        """The same filter at another Froude scale: times × time, speeds × time (both √λ_L)."""
        return EstimatorConfig(**{k: v * time for k, v in self.__dict__.items()})


@dataclass(frozen=True)
class Estimate:
    """What the laws see: ISO signs (roll > 0 right side down, LTR > 0 right wheels loaded)."""

    roll_rad: float
    roll_rate_radps: float
    roll_accel_radps2: float
    yaw_rate_radps: float
    ay_mps2: float
    speed_mps: float
    ltr: float
    slip_ratio: np.ndarray
    gyro_bias_radps: float


def calibrate(frames: list[SensorFrame]) -> ImuBias:
    """IMU offsets from samples taken level and straight (car at rest or rolling straight at constant speed)."""
    if not frames:
        raise ValueError("IMU calibration needs at least one sensor frame")
    gyro, accel = np.zeros(3), np.zeros(3)
    for f in frames:  # summed in order, as the batched SIL does lane by lane
        gyro = gyro + f.gyro_radps
        accel = accel + f.accel_mps2
    return ImuBias(gyro_radps=gyro / len(frames), accel_mps2=accel / len(frames) - np.array([0.0, 0.0, G_MPS2]))


@dataclass(frozen=True)
class StillLimits:
    """How still and how level a car must be for its IMU calibration (the car file's mounting assumed).

    A MEMS gyro at rest reads its bias (under 0.02 rad/s) and noise (about 0.001 rad/s rms); a car pushed or
    held by hand turns at 0.1 rad/s and more. An accelerometer at rest reads g within its bias (about
    0.1 m/s^2); a hand's push adds 0.5-2 m/s^2. A board mounted 5 deg off what the car file says reads
    gravity 5 deg off its z axis."""

    max_gyro_rms_radps: float = 0.05
    max_accel_norm_error_mps2: float = 0.6
    max_mount_error_rad: float = math.radians(5.0)


@dataclass(frozen=True)
class StillCheck:
    """What the calibration samples say: how still the car was and where gravity points."""

    samples: int
    gyro_rms_radps: float
    accel_norm_rms_error_mps2: float
    gravity_error_rad: float  # between the measured gravity and the body's z axis (car file's mounting applied)
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def check_still(frames: list[SensorFrame], limits: StillLimits = StillLimits()) -> StillCheck:
    """Refuse a calibration on a moving car or a mounting that disagrees with the car file.

    The frames are in body axes (the car file's IMU mounting applied): at rest the mean specific force points
    along +z with norm g. Moving: the gyro's rms (bias included) or the rms of |a| - g over the samples is
    over its limit. Mounted otherwise than the car file says: the mean specific force is more than
    max_mount_error_rad from +z (a car on a slope too: calibrate on a level floor)."""
    if not frames:
        return StillCheck(0, math.nan, math.nan, math.nan, ("no IMU samples",))
    gyro = np.array([f.gyro_radps for f in frames], dtype=float)
    accel = np.array([f.accel_mps2 for f in frames], dtype=float)
    gyro_rms = float(np.sqrt(np.mean(np.sum(gyro * gyro, axis=1))))
    norm_err = float(np.sqrt(np.mean((np.linalg.norm(accel, axis=1) - G_MPS2) ** 2)))
    mean = accel.mean(axis=0)
    size = float(np.linalg.norm(mean))
    tilt = float(math.acos(min(max(mean[2] / size, -1.0), 1.0))) if size > 0 else math.pi
    problems = []
    if not gyro_rms <= limits.max_gyro_rms_radps:
        problems.append(f"the car is moving: gyro rms {gyro_rms:.3f} rad/s, expected at most "
                        f"{limits.max_gyro_rms_radps:g} rad/s at rest")
    if not norm_err <= limits.max_accel_norm_error_mps2:
        problems.append(f"the car is moving: accelerometer norm off g by {norm_err:.2f} m/s^2 rms, expected at most "
                        f"{limits.max_accel_norm_error_mps2:g}")
    if not tilt <= limits.max_mount_error_rad:
        problems.append(f"gravity reads {math.degrees(tilt):.1f} deg from the body's z axis (mean specific force "
                        f"{', '.join(f'{v:.2f}' for v in mean)} m/s^2), expected at most "
                        f"{math.degrees(limits.max_mount_error_rad):g} deg: the IMU is not mounted as the car file's "
                        f"[imu] mount_* angles say, or the floor is not level")
    return StillCheck(len(frames), gyro_rms, norm_err, tilt, tuple(problems))


def roll_inertia_ltr_per_radps2(params: sim.VehicleParams) -> float:
    """LTR lost per unit roll acceleration by the quasi-static spec 5.2 estimate fed with CG a_y.

    The exact load transfer is K φ + C p + (m_s h_R + m_u h_u) a_y, and the roll equation turns K φ + C p
    into m_s h (a_y + g φ) - (I_xs + m_s h²) ṗ, with a_y = a_y,cg + (m_s/m) h ṗ: what 5.2 leaves out is
    -(I_xs + m_s h² - (m_s (h + h_R) + m_u h_u) m_s h / m) ṗ, over m g t / 2.
    """
    g, ms, m = params.geometry, params.mass.sprung_kg, params.mass.total_kg
    h, h_r = g.sprung_cg_above_roll_axis_m, g.roll_axis_height_m
    mu_hu = (params.mass.unsprung_front_kg * g.unsprung_cg_height_front_m
             + params.mass.unsprung_rear_kg * g.unsprung_cg_height_rear_m)
    inertia = params.inertia.roll_sprung_kgm2 + ms * h * h - (ms * (h + h_r) + mu_hu) * ms * h / m
    return 2.0 * inertia / (m * G_MPS2 * g.track_mean_m)


# ---- packed layouts of the compiled estimator (one lane: a row of the batch) ---------------------
# parameters: IMU offsets, filter constants, wheel geometry, the spec 5.2 LTR constants
EP_BIAS_G, EP_BIAS_A = 0, 3
EP_FUSION_TAU, EP_BIAS_TAU, EP_ACC_TAU, EP_RACC_TAU, EP_SLIP_FLOOR, EP_RADIUS = range(6, 12)
EP_HALF_TRACK = 12              # 4 entries, WHEELS order
EP_LTR_RACC, EP_LTR_GAIN, EP_MS, EP_HR, EP_H, EP_MU_HU, EP_G = range(16, 23)
EP_LEVER = 23                   # 3 entries: the IMU's offset from the total CG in body axes (x, y, z)
NEP = 26
# filter state (ES_STEP: the sample period, the shortest step seen since the reset; ES_GYRO: the previous
# body rates, 3 entries, for the lever arm's w_dot)
ES_ROLL, ES_GBIAS, ES_AY, ES_RATE, ES_RACC, ES_STEP = range(6)
ES_GYRO = 6
NES = 9
# one estimate: what the laws see
EO_ROLL, EO_RATE, EO_RACC, EO_YAW, EO_AY, EO_SPEED, EO_LTR, EO_GBIAS = range(8)
EO_SLIP = 8                     # 4 entries, WHEELS order
NEO = 12


def pack_estimator(params: sim.VehicleParams, config: EstimatorConfig, bias: ImuBias = ImuBias(),
                   imu_offset_m: npt.ArrayLike | None = None) -> np.ndarray:
    """The estimator's parameters for one car in the compiled layout.

    imu_offset_m: where the IMU whose frames it fuses sits from the total CG (body axes, m); None: the car
    file's [imu] offset_*_m. The SIL's sensor model puts its IMU at the CG and passes zeros."""
    g, m = params.geometry, params.mass
    out = np.zeros(NEP)
    out[EP_LEVER:EP_LEVER + 3] = params.imu.offset_m if imu_offset_m is None else imu_offset_m
    out[EP_BIAS_G:EP_BIAS_G + 3] = bias.gyro_radps
    out[EP_BIAS_A:EP_BIAS_A + 3] = bias.accel_mps2
    out[[EP_FUSION_TAU, EP_BIAS_TAU, EP_ACC_TAU, EP_RACC_TAU, EP_SLIP_FLOOR]] = (
        config.roll_fusion_tau_s, config.bias_tau_s, config.accel_filter_tau_s, config.roll_accel_filter_tau_s,
        config.slip_speed_floor_mps)
    out[EP_RADIUS] = params.wheel.radius_m
    out[EP_HALF_TRACK:EP_HALF_TRACK + 4] = 0.5 * np.array([g.track_front_m, g.track_front_m, g.track_rear_m,
                                                           g.track_rear_m])
    out[EP_LTR_RACC] = roll_inertia_ltr_per_radps2(params)
    # sim.ltr_estimate: 2 / (m t) (m_s ((h_R + h cos phi) a_y / g + h sin phi) + m_u h_u a_y / g)
    out[EP_LTR_GAIN] = 2.0 / (m.total_kg * g.track_mean_m)
    out[[EP_MS, EP_HR, EP_H, EP_G]] = m.sprung_kg, g.roll_axis_height_m, g.sprung_cg_above_roll_axis_m, sim.G_MPS2
    out[EP_MU_HU] = (m.unsprung_front_kg * g.unsprung_cg_height_front_m
                     + m.unsprung_rear_kg * g.unsprung_cg_height_rear_m)
    return out


def initial_state() -> np.ndarray:
    """A filter that has seen no sample yet."""
    s = np.zeros(NES)
    s[ES_AY] = s[ES_RATE] = math.nan
    s[ES_STEP] = math.inf
    s[ES_GYRO:ES_GYRO + 3] = math.nan
    return s


@njit(cache=True)
def estimator_update(P: np.ndarray, S: np.ndarray, gyro_in: np.ndarray, accel_in: np.ndarray, wheel: np.ndarray,
                     dt: float, out: np.ndarray) -> None:
    """Fuse one sensor frame taken dt after the previous one into S; the estimate goes to out (EO_ layout).

    The one implementation of the estimator: the scalar Estimator, the controller step and the batched
    SIL all call it (a batch of one for the first two).
    """
    g0 = gyro_in[0] - P[EP_BIAS_G]
    g1 = gyro_in[1] - P[EP_BIAS_G + 1]
    g2 = gyro_in[2] - P[EP_BIAS_G + 2]
    fy = accel_in[1] - P[EP_BIAS_A + 1]
    fz = accel_in[2] - P[EP_BIAS_A + 2]
    rx, ry, rz = P[EP_LEVER], P[EP_LEVER + 1], P[EP_LEVER + 2]
    if rx != 0.0 or ry != 0.0 or rz != 0.0:  # the IMU off the CG: a_cg = a - w_dot x r - w x (w x r)
        wd0 = wd1 = wd2 = 0.0
        if S[ES_GYRO] == S[ES_GYRO] and dt > 0.0:
            wd0 = (g0 - S[ES_GYRO]) / dt
            wd1 = (g1 - S[ES_GYRO + 1]) / dt
            wd2 = (g2 - S[ES_GYRO + 2]) / dt
        S[ES_GYRO] = g0
        S[ES_GYRO + 1] = g1
        S[ES_GYRO + 2] = g2
        w_r = g0 * rx + g1 * ry + g2 * rz
        w_w = g0 * g0 + g1 * g1 + g2 * g2
        fy -= wd2 * rx - wd0 * rz + g1 * w_r - ry * w_w
        fz -= wd0 * ry - wd1 * rx + g2 * w_r - rz * w_w
    roll = S[ES_ROLL]
    sin_r, cos_r = math.sin(roll), math.cos(roll)
    yaw_rate = sin_r * g1 + cos_r * g2
    # speed: the two fastest wheel centre speeds (the laws brake at most two wheels); slip per wheel
    rw = P[EP_RADIUS]
    c0 = rw * wheel[0] + yaw_rate * P[EP_HALF_TRACK]
    c1 = rw * wheel[1] - yaw_rate * P[EP_HALF_TRACK + 1]
    c2 = rw * wheel[2] + yaw_rate * P[EP_HALF_TRACK + 2]
    c3 = rw * wheel[3] - yaw_rate * P[EP_HALF_TRACK + 3]
    hi_a, lo_a = max(c0, c1), min(c0, c1)
    hi_b, lo_b = max(c2, c3), min(c2, c3)
    speed = (max(hi_a, hi_b) + max(min(hi_a, hi_b), max(lo_a, lo_b))) / 2.0
    floor = P[EP_SLIP_FLOOR]
    for i in range(4):
        side = 1.0 if i % 2 == 0 else -1.0
        v_wheel = speed - side * yaw_rate * P[EP_HALF_TRACK + i]
        v_tread = rw * wheel[i]
        out[EO_SLIP + i] = (v_tread - v_wheel) / max(max(abs(v_wheel), abs(v_tread)), floor)
    G = P[EP_G]
    roll_acc = math.atan2(fy, fz) - math.atan2(speed * yaw_rate, G)
    innovation = roll_acc - roll
    roll_rate = g0 - S[ES_GBIAS]
    tau = P[EP_FUSION_TAU]
    S[ES_ROLL] = roll + dt * (roll_rate + innovation / tau)
    # A step of n sample periods h (frames lost, a stalled sender): the n - 1 missing roll-rate samples are
    # taken on the straight line from the previous sample to this one, each integrated as above, which is
    # dt * rate less (dt - h) / 2 * (rate - previous rate). Without it the new rate alone stands for the
    # whole gap: a 46 ms gap at the fishhook's first roll peak left the roll estimate 0.015 rad (22 % of
    # the peak) off for the rest of the run (tests/rig/control/test_estimation.py). One sample period: no change.
    h = min(S[ES_STEP], dt)
    S[ES_STEP] = h
    if dt > h and S[ES_RATE] == S[ES_RATE]:
        S[ES_ROLL] -= 0.5 * (dt - h) * (roll_rate - S[ES_RATE])
    S[ES_GBIAS] -= dt * innovation / (tau * P[EP_BIAS_TAU])
    ay = cos_r * fy - sin_r * fz
    if S[ES_AY] != S[ES_AY]:  # first sample: start the filters on it
        S[ES_AY] = ay
        S[ES_RATE] = roll_rate
    S[ES_AY] += (ay - S[ES_AY]) * dt / (P[EP_ACC_TAU] + dt)
    raw_accel = (roll_rate - S[ES_RATE]) / dt
    S[ES_RATE] = roll_rate
    S[ES_RACC] += (raw_accel - S[ES_RACC]) * dt / (P[EP_RACC_TAU] + dt)
    phi, a = S[ES_ROLL], S[ES_AY]
    ltr = P[EP_LTR_GAIN] * (P[EP_MS] * ((P[EP_HR] + P[EP_H] * math.cos(phi)) * a / G + P[EP_H] * math.sin(phi))
                            + P[EP_MU_HU] * a / G) - P[EP_LTR_RACC] * S[ES_RACC]
    out[EO_ROLL] = phi
    out[EO_RATE] = roll_rate
    out[EO_RACC] = S[ES_RACC]
    out[EO_YAW] = yaw_rate
    out[EO_AY] = a
    out[EO_SPEED] = speed
    out[EO_LTR] = ltr
    out[EO_GBIAS] = S[ES_GBIAS]


def estimate_from(out: np.ndarray) -> Estimate:
    """The Estimate object of one EO_-layout row."""
    v = out.tolist()
    return Estimate(roll_rad=v[EO_ROLL], roll_rate_radps=v[EO_RATE], roll_accel_radps2=v[EO_RACC],
                    yaw_rate_radps=v[EO_YAW], ay_mps2=v[EO_AY], speed_mps=v[EO_SPEED], ltr=v[EO_LTR],
                    slip_ratio=out[EO_SLIP:EO_SLIP + 4].copy(), gyro_bias_radps=v[EO_GBIAS])


class Estimator:
    """Stateful estimator for one car: `update(frame, dt_s) -> Estimate` (the compiled kernel, a lane of one)."""

    def __init__(self, params: sim.VehicleParams, config: EstimatorConfig = EstimatorConfig(),
                 bias: ImuBias = ImuBias(), imu_offset_m: npt.ArrayLike | None = None) -> None:
        self.params = params
        self.config = config
        self.packed = pack_estimator(params, config, bias, imu_offset_m)
        self.bias = bias
        self.state = initial_state()
        self._out = np.zeros(NEO)

    def reset(self, bias: ImuBias | None = None) -> None:
        """Start again (optionally with a new calibration)."""
        if bias is not None:
            self.bias = bias
            self.packed[EP_BIAS_G:EP_BIAS_G + 3] = bias.gyro_radps
            self.packed[EP_BIAS_A:EP_BIAS_A + 3] = bias.accel_mps2
        self.state[:] = initial_state()

    def step(self, frame: SensorFrame, dt_s: float) -> np.ndarray:
        """Fuse one frame; returns the estimate row (EO_ layout, reused between calls)."""
        estimator_update(self.packed, self.state, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps,
                         dt_s, self._out)
        return self._out

    def update(self, frame: SensorFrame, dt_s: float) -> Estimate:
        """Fuse one sensor frame taken dt_s after the previous one."""
        return estimate_from(self.step(frame, dt_s))
