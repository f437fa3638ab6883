"""Car-file parameters from bench measurements on the real car, where a formula gives them (docs/car-file.md
says how to take each measurement).

    cg = cg_from_axle_lift(wheelbase_m=0.247, wheel_radius_m=0.034, level=AxleLoads(0.62, 0.62, 0.63, 0.63),
                           lifted_front_kg=1.38, lift_m=0.08)           # scales under each wheel
    inertia = bifilar_inertia_kgm2(mass_kg=2.5, wire_spacing_m=0.2, wire_length_m=1.0, period_s=1.9)
    decay = roll_decay(t_s, roll_rad)                                   # free decay after a push
    roll = roll_stiffness_damping(decay, sprung_kg, roll_arm_m, roll_inertia_kgm2)

Every function is a closed form in SI units; tests/sim/test_sim_measure.py holds each to the physics it inverts
(a synthetic pendulum, a synthetic decay). Bad input (a non-positive length, a lift higher than the
wheelbase, a trace without two peaks) is a ConfigError naming the value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rollover.settings import ConfigError

G_MPS2 = 9.81


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class AxleLoads:
    """Scale readings under each wheel (kg; any unit of mass or force, used only in ratios and sums)."""

    fl: float
    fr: float
    rl: float
    rr: float

    @property
    def total(self) -> float:
        return self.fl + self.fr + self.rl + self.rr

    @property
    def front(self) -> float:
        return self.fl + self.fr


@dataclass(frozen=True)
class CgPosition:
    """The total CG from four scales and an axle lift."""

    total_kg: float
    cg_to_front_axle_m: float
    cg_to_rear_axle_m: float
    cg_left_of_centre_m: float | None  # from the left/right split, with the track (None: no track given)
    cg_height_m: float | None  # None: no lift measured


def cg_from_axle_lift(wheelbase_m: float, level: AxleLoads, wheel_radius_m: float | None = None,
                      lifted_front_kg: float | None = None, lift_m: float | None = None,
                      track_m: float | None = None) -> CgPosition:
    """CG position and height: the level loads give l_f = L W_r / W; lifting the rear axle by `lift_m` (its wheel
    centres raised, the front wheels on their scales) moves load to the front axle, and

        h_cg = r_w + L (W_f,lifted - W_f,level) / (W tan(theta)),  sin(theta) = lift / L.

    The suspension must be locked (spacers in place of the dampers) and the tyres unchanged, or the CG moves
    with the body as it tilts; lift the car 15-25 deg for a front-load change well over the scale's resolution."""
    L = _positive("wheelbase_m", wheelbase_m)
    total = _positive("total of the wheel loads", level.total)
    for name in ("fl", "fr", "rl", "rr"):
        if not getattr(level, name) >= 0:
            raise ConfigError(f"wheel load {name}: expected >= 0, got {getattr(level, name)!r}")
    lf = L * (level.rl + level.rr) / total
    lateral = None
    if track_m is not None:
        lateral = _positive("track_m", track_m) * ((level.fl + level.rl) / total - 0.5)
    height = None
    if lift_m is not None or lifted_front_kg is not None:
        if lift_m is None or lifted_front_kg is None or wheel_radius_m is None:
            raise ConfigError("CG height: expected the lift, the front axle's load when lifted and the wheel radius "
                              "together")
        lift = _positive("lift_m", lift_m)
        if not lift < L:
            raise ConfigError(f"lift_m: expected less than the wheelbase {L:g} m, got {lift:g}")
        theta = math.asin(lift / L)
        gain = lifted_front_kg - level.front
        if not gain > 0:
            raise ConfigError(f"lifted front load {lifted_front_kg:g}: expected more than the level front load "
                              f"{level.front:g} (the rear axle lifted moves load to the front)")
        height = _positive("wheel_radius_m", wheel_radius_m) + L * gain / (total * math.tan(theta))
    return CgPosition(total, lf, L - lf, lateral, height)


def cg_height_from_tip_angle(track_m: float, tip_angle_rad: float) -> float:
    """CG height from the side-tilt angle at which the car just tips over (a tilt table, a rail at the low
    wheels): at the tip point the CG is over the low wheels' contact line, tan(theta) = (t / 2) / h."""
    t = _positive("track_m", track_m)
    theta = _positive("tip_angle_rad", tip_angle_rad)
    if not theta < math.pi / 2:
        raise ConfigError(f"tip_angle_rad: expected below pi/2 (90 deg), got {theta!r}")
    return t / (2.0 * math.tan(theta))


def bifilar_inertia_kgm2(mass_kg: float, wire_spacing_m: float, wire_length_m: float, period_s: float) -> float:
    """Inertia about the vertical axis midway between two parallel wires of length L, d apart, the CG on that
    axis: small twists swing with I = m g d^2 T^2 / (16 pi^2 L)."""
    m, d = _positive("mass_kg", mass_kg), _positive("wire_spacing_m", wire_spacing_m)
    L, T = _positive("wire_length_m", wire_length_m), _positive("period_s", period_s)
    return m * G_MPS2 * d * d * T * T / (16.0 * math.pi ** 2 * L)


def trifilar_inertia_kgm2(mass_kg: float, radius_m: float, wire_length_m: float, period_s: float,
                          platform_kg: float = 0.0, platform_period_s: float | None = None) -> float:
    """Inertia about the vertical axis of a trifilar pendulum (three wires of length L on a circle of radius R)
    of the car on its platform, less the platform's own: I = (m + m_p) g R^2 T^2 / (4 pi^2 L) - I_p, with I_p
    from the empty platform's period."""
    m, R = _positive("mass_kg", mass_kg), _positive("radius_m", radius_m)
    L, T = _positive("wire_length_m", wire_length_m), _positive("period_s", period_s)
    if not (math.isfinite(platform_kg) and platform_kg >= 0):
        raise ConfigError(f"platform_kg: expected a finite number >= 0, got {platform_kg!r}")
    k = G_MPS2 * R * R / (4.0 * math.pi ** 2 * L)
    platform = 0.0
    if platform_kg > 0:
        if platform_period_s is None:
            raise ConfigError("platform_period_s: expected the empty platform's period with its mass")
        platform = platform_kg * k * _positive("platform_period_s", platform_period_s) ** 2
    inertia = (m + platform_kg) * k * T * T - platform
    if not inertia > 0:
        raise ConfigError(f"trifilar: the car's inertia {inertia:.4g} kg m^2 is not positive (the loaded period "
                          f"{T:g} s is too short against the platform's)")
    return inertia


def sprung_roll_inertia_kgm2(total_roll_kgm2: float, total_kg: float, cg_height_m: float, sprung_kg: float,
                             sprung_cg_height_m: float, unsprung_kg: float, unsprung_cg_height_m: float,
                             track_m: float, wheel_spin_kgm2: float = 0.0) -> float:
    """I_xs, the sprung mass's roll inertia about its own CG, from the whole car's about the total CG (a
    pendulum with the car nose up): less each axle's unsprung mass as two points at the wheel centres
    (m_u/2 at +-t/2, height h_u) and the sprung mass's offset from the total CG (parallel axes)."""
    for name, v in (("total_roll_kgm2", total_roll_kgm2), ("total_kg", total_kg), ("sprung_kg", sprung_kg),
                    ("track_m", track_m)):
        _positive(name, v)
    unsprung = unsprung_kg * ((track_m / 2) ** 2 + (unsprung_cg_height_m - cg_height_m) ** 2) + wheel_spin_kgm2
    inertia = total_roll_kgm2 - unsprung - sprung_kg * (sprung_cg_height_m - cg_height_m) ** 2
    if not inertia > 0:
        raise ConfigError(f"sprung roll inertia {inertia:.4g} kg m^2 is not positive: the unsprung masses' share "
                          f"({unsprung:.4g}) exceeds the measured {total_roll_kgm2:g}")
    return inertia


@dataclass(frozen=True)
class Decay:
    """A free decay's damped oscillation: frequency, damping ratio, and what they rest on."""

    peaks: int
    damped_frequency_hz: float
    damping_ratio: float
    log_decrement: float  # per period, ln(x_k / x_k+1)

    @property
    def natural_frequency_hz(self) -> float:
        return self.damped_frequency_hz / math.sqrt(1.0 - self.damping_ratio ** 2)


def roll_decay(t_s: npt.ArrayLike, signal: npt.ArrayLike, min_peaks: int = 2) -> Decay:
    """Damping ratio and frequency of a free decay (roll angle or roll rate after the body is pushed down on
    one side and let go, the wheels on the ground): the positive peaks of the signal about its final value
    (each positive lobe's largest sample; the release itself is not one, its slope is not zero),
    their spacing the damped period, ln(peak) against time a straight line whose slope is -zeta omega_n (a
    least-squares log decrement over every peak, not just two).

    zeta = delta / sqrt(4 pi^2 + delta^2) with delta the decrement per period."""
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(signal, dtype=float)
    if t.ndim != 1 or t.shape != x.shape or t.size < 8:
        raise ConfigError(f"roll decay: expected equal-length time and signal series of 8 samples or more, got "
                          f"{t.shape} and {x.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x)) and np.all(np.diff(t) > 0)):
        raise ConfigError("roll decay: expected finite values and increasing times")
    tail = max(1, x.size // 10)
    y = x - np.median(x[-tail:])  # about where it settles
    # one peak per positive lobe (between zero crossings about the settled value): noise ripples on a lobe
    # are not peaks of their own; lobes under 5 % of the largest are the settled signal's noise
    positive = y > 0
    edges = np.flatnonzero(np.diff(positive.astype(np.int8))) + 1
    bounds = np.concatenate(([0], edges, [y.size]))
    idx = np.array([a + int(np.argmax(y[a:b])) for a, b in zip(bounds[:-1], bounds[1:]) if positive[a]], dtype=int)
    idx = idx[(idx > 0) & (idx < y.size - 1)]  # the trace's ends are not turning points
    if idx.size:
        idx = idx[y[idx] > 0.05 * y[idx].max()]
    if idx.size < min_peaks:
        raise ConfigError(f"roll decay: found {idx.size} positive peaks above the settled value, expected at "
                          f"least {min_peaks} (a longer trace, or a lighter damper)")
    tp, yp = t[idx], y[idx]
    period = float(np.mean(np.diff(tp)))
    slope = float(np.polyfit(tp, np.log(yp), 1)[0])
    delta = -slope * period
    if not delta > 0:
        raise ConfigError(f"roll decay: the peaks do not decay (log decrement {delta:.3g} per period)")
    zeta = delta / math.sqrt(4.0 * math.pi ** 2 + delta ** 2)
    return Decay(int(idx.size), 1.0 / period, zeta, delta)


@dataclass(frozen=True)
class RollSuspension:
    """Roll stiffness and damping from a free decay, split front/rear by `front_share`."""

    stiffness_Nm_per_rad: float
    damping_Nms_per_rad: float
    front_share: float

    @property
    def front_stiffness(self) -> float:
        return self.stiffness_Nm_per_rad * self.front_share

    @property
    def rear_stiffness(self) -> float:
        return self.stiffness_Nm_per_rad * (1.0 - self.front_share)

    @property
    def front_damping(self) -> float:
        return self.damping_Nms_per_rad * self.front_share

    @property
    def rear_damping(self) -> float:
        return self.damping_Nms_per_rad * (1.0 - self.front_share)


def roll_stiffness_damping(decay: Decay, sprung_kg: float, roll_arm_m: float, sprung_roll_kgm2: float,
                           front_share: float = 0.5) -> RollSuspension:
    """K_phi and C_phi of the model's roll mode (sim.VehicleParams.roll_natural_frequency_hz, roll_damping_ratio)
    from a free decay: about the roll axis the body's inertia is I = I_xs + m_s h^2 and its spring
    k = K_phi - m_s g h (gravity's moment on the arm h softens it), so

        K_phi = I omega_n^2 + m_s g h,   C_phi = 2 zeta sqrt(k I).

    `front_share`: the front axle's share of both (a decay of the whole body cannot split them; an
    anti-roll-bar-free car splits by its spring rates times the track squared)."""
    ms, h = _positive("sprung_kg", sprung_kg), _positive("roll_arm_m", roll_arm_m)
    ixs = _positive("sprung_roll_kgm2", sprung_roll_kgm2)
    if not 0.0 <= front_share <= 1.0:
        raise ConfigError(f"front_share: expected 0..1, got {front_share!r}")
    inertia = ixs + ms * h * h
    wn = 2.0 * math.pi * decay.natural_frequency_hz
    k = inertia * wn * wn
    return RollSuspension(k + ms * G_MPS2 * h, 2.0 * decay.damping_ratio * math.sqrt(k * inertia), front_share)
