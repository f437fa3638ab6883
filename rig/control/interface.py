"""The controller interface: a rollover controller written in plain Python, run by the SIL, Monte Carlo and the rig.

A controller is a class. The rig constructs it once per car with the car's parameters and its settings,
calls `reset()` before every run and `update(estimate, dt_s)` once per controller tick:

    from dataclasses import dataclass
    from rig.control.interface import ControllerEstimate, setting, settings

    @dataclass(frozen=True)
    class Gains:
        k_Nm: float = setting(2.0e4, 0.0, 1.0e7, "N·m per unit LTR")
        threshold: float = setting(0.5, 0.0, 1.0, "", "LTR at which braking starts")

    class LtrBrake:
        name = "ltr-brake"                          # optional: the name tables and run.json show

        def __init__(self, params, config):        # params: sim.VehicleParams; config: a TOML table
            self.gains = settings(Gains, config, "ltr-brake settings")
            self.rear_share = 0.5

        def reset(self) -> None:
            pass

        def update(self, est: ControllerEstimate, dt_s: float):
            e = abs(est.ltr) - self.gains.threshold
            t = self.gains.k_Nm * e if e > 0.0 else 0.0
            right = est.ltr > 0.0                   # ISO: LTR > 0 loads the right wheels, right side outer
            return (0.0, t, 0.0, self.rear_share * t) if right else (t, 0.0, self.rear_share * t, 0.0)

`update` returns four brake torques in N·m (>= 0, finite) in the order of sim.WHEELS: front left, front
right, rear left, rear right; any sequence of four numbers (tuple, list, numpy array). Load it by name:
`rig sil --controller my_brake.py:LtrBrake --controller-config my_brake.toml` (see rig.control.loading).

What the rig does around it, the same in the SIL, Monte Carlo and on the car:
  - the estimate: the project's estimator (rig.control.estimation, one compiled kernel) fuses the car's IMU and
    wheel encoders into a ControllerEstimate, the same numbers the built-in laws see, plus the raw sensor
    frame it came from;
  - the rate: the controller ticks at the rig's controller rate (rate_hz of the controller file, 1 kHz on
    the SUV, 3.16 kHz on the 1/10 car) and dt_s is the time since the previous sample (larger after lost
    frames);
  - the safety parts of allocation still apply to what the controller asks for
    (rig.control.allocation.limit_wheels): each wheel's torque is capped at that wheel's limit
    (params.brake.torque_max_Nm; on the rig a torque asked above it is recorded as an event), derated by
    the slip limiter on the estimated slip ratio (full torque above -slip_soft, none below -slip_hard),
    and turned into a PWM duty through the car's calibration map. What the built-in laws do besides
    (braking the outer side only, the outer-rear share k_r) is the controller's own choice;
  - faults: an exception from update, a result that is not four numbers, NaN, inf or a negative torque
    stop the run. In the SIL that is a one-line RunFailed naming the controller and what it returned; on
    the rig (`rig run`) the brakes are released at once, the car disarmed and the record closed (exit 1).
    On the rig the controller's compute time is measured every tick and belongs to the tick's budget:
    repeated overruns end the run the same way. Before the car is armed, the controller is imported,
    constructed and called once; failing there is bad input (exit 2) and nothing is armed.

The settings: a mapping from a TOML table (`--controller-config FILE.toml`, the whole file), checked by
the controller. `settings(Cls, mapping, source)` checks it as strictly as the project's own settings:
every key must be a field of the frozen dataclass Cls, every value of the field's type and in the range
its `setting(default, lo, hi, unit, why)` declares, else a one-line ConfigError (exit 2) naming the
file, the key, the value and the range.

The compiled form (CompiledController): a class that names one numba @njit function
`update(params, state, est, dt_s, torque_out)` as its compiled_update, with its constants from
packed_params() and its memory from initial_state(), gets reset() and update() from the mixin, which call
that function; the batched SIL (rig.studies.sil_batch) runs it inside its compiled kernel instead, parallel
over the lanes, with the same estimator, limits and fault checks. est is the estimate packed in the CE_*
columns below. rig.control.loading refuses a compiled_update that is not @njit, takes other arguments,
does not compile for float64 vectors or returns a value. examples/controllers/pid_ltr_compiled.py is the
PID-LTR in this form; docs/writing-controllers.md (section 13) has the measured speed.

The built-in laws (none, pid-ltr, pid-roll, fuzzy) implement this interface too
(rig.control.builtin), as adapters around their compiled kernel; run by name, they take the compiled
path, which tests/rig/control/test_user_controller.py ties to the adapter (the same run gives the same peaks).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from rollover.errors import RunFailed
from rollover.settings import ConfigError, bounded, from_mapping

T = TypeVar("T")
WHEEL_ORDER = ("fl", "fr", "rl", "rr")  # sim.WHEELS


@dataclass(frozen=True, slots=True)
class ControllerEstimate:
    """What a controller sees each tick: the estimator's output (ISO signs: roll > 0 right side down, LTR > 0
    right wheels loaded, yaw rate > 0 turning left) and the raw sensor frame it was estimated from."""

    roll_rad: float
    roll_rate_radps: float
    roll_accel_radps2: float
    yaw_rate_radps: float
    ay_mps2: float
    speed_mps: float
    ltr: float
    slip_ratio: tuple[float, float, float, float]       # per wheel, WHEELS order; < 0 braking
    gyro_radps: tuple[float, float, float]               # the IMU's body-frame rates, bias not removed
    accel_mps2: tuple[float, float, float]               # the IMU's body-frame specific force
    wheel_speed_radps: tuple[float, float, float, float]  # the wheel encoders, WHEELS order


def estimate_of(row: np.ndarray, gyro: np.ndarray, accel: np.ndarray, wheel: np.ndarray) -> ControllerEstimate:
    """The ControllerEstimate of one estimator output row X and its frame."""
    from rig.control.estimation import EO_SLIP
    v = row.tolist()
    return ControllerEstimate(v[0], v[1], v[2], v[3], v[4], v[5], v[6], tuple(v[EO_SLIP:EO_SLIP + 4]),
                              tuple(gyro.tolist()), tuple(accel.tolist()), tuple(wheel.tolist()))


@runtime_checkable
class Controller(Protocol):
    """A rollover controller: built with (params: sim.VehicleParams, settings: Mapping[str, Any])."""

    def reset(self) -> None:
        """Forget the previous run (integrators, filters, timers)."""

    def update(self, estimate: ControllerEstimate, dt_s: float) -> Sequence[float]:
        """Four brake torques in N·m (>= 0), WHEELS order (fl, fr, rl, rr), for this tick."""


def setting(default: Any, lo: float, hi: float, unit: str = "", why: str = "", *, lo_open: bool = False,
            hi_open: bool = False) -> Any:
    """A dataclass field for a controller setting: a default and the range a TOML value must lie in."""
    return dataclasses.field(default=default, metadata=bounded(lo, hi, unit, why, lo_open=lo_open, hi_open=hi_open))


def settings(cls: type[T], mapping: Mapping[str, Any] | None, source: str = "controller settings") -> T:
    """mapping (a TOML table) checked into the frozen dataclass cls: unknown keys, wrong types and values
    out of a field's range are a one-line ConfigError naming source, the key, the value and the range."""
    data = {} if mapping is None else mapping
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table of settings, got {type(data).__name__}")
    return from_mapping(cls, _plain(data), source)


def _plain(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _plain(v) if isinstance(v, Mapping) else v for k, v in data.items()}


class ControllerFault(RunFailed):
    """A controller that raised, returned something that is not four finite torques >= 0, or overran."""


def check_torques(name: str, value: Any, out: np.ndarray) -> np.ndarray:
    """The four torques a controller returned, in out (float64, WHEELS order), or a ControllerFault naming
    the controller and what it returned."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ControllerFault(f"controller {name} returned {_shown(value)}; expected four brake torques in N·m "
                              f"({', '.join(WHEEL_ORDER)})") from None
    if arr.shape != (4,):
        raise ControllerFault(f"controller {name} returned {_shown(value)} (shape {arr.shape}); expected four "
                              f"brake torques in N·m ({', '.join(WHEEL_ORDER)})")
    if not (np.isfinite(arr).all() and (arr >= 0.0).all()):
        raise ControllerFault(f"controller {name} returned {_shown(value)}; expected four finite brake torques "
                              f">= 0 N·m ({', '.join(WHEEL_ORDER)})")
    out[:] = arr
    return out


def _shown(value: Any) -> str:
    text = repr(value if not isinstance(value, np.ndarray) else value.tolist())
    return text if len(text) <= 80 else text[:77] + "..."


# ---- the compiled form ------------------------------------------------------------------------------------
# The packed estimate a compiled update reads (`est`, float64, NCE columns): the ControllerEstimate's fields.
CE_ROLL, CE_RATE, CE_RACC, CE_YAW, CE_AY, CE_SPEED, CE_LTR = range(7)
CE_SLIP = 7      # 4 columns, WHEELS order; < 0 braking
CE_GYRO = 11     # 3 columns: the IMU's body-frame rates, bias not removed
CE_ACCEL = 14    # 3 columns: the IMU's body-frame specific force
CE_WHEEL = 17    # 4 columns: the wheel encoders, WHEELS order
NCE = 21


def pack_estimate(estimate: ControllerEstimate, out: np.ndarray) -> np.ndarray:
    """estimate in the packed layout (CE_* columns) in out (float64, NCE)."""
    e = estimate
    out[:CE_SLIP] = (e.roll_rad, e.roll_rate_radps, e.roll_accel_radps2, e.yaw_rate_radps, e.ay_mps2, e.speed_mps,
                     e.ltr)
    out[CE_SLIP:CE_GYRO] = e.slip_ratio
    out[CE_GYRO:CE_ACCEL] = e.gyro_radps
    out[CE_ACCEL:CE_WHEEL] = e.accel_mps2
    out[CE_WHEEL:NCE] = e.wheel_speed_radps
    return out


class CompiledController:
    """A controller whose law is one numba function, run compiled inside the batched SIL's kernel.

    The class names an `@njit` function as its `compiled_update`:

        update(params, state, est, dt_s, torque_out) -> None

    params (float64[:]): the controller's constants, from `packed_params()`, read-only; state (float64[:]): its
    memory, from `initial_state()` at every reset, updated in place; est (float64[:]): the estimate in the
    CE_* column layout; dt_s: the time since the previous sample; torque_out (float64[4]): zeros on entry,
    the four brake torques in N·m (WHEELS order) on return. The class gives `packed_params()` and
    `initial_state()` (1-D float arrays) from what its constructor computed from the car and its settings.
    In a batch whose lanes' vectors differ in length, the shorter ones arrive with trailing zeros.

    This mixin's reset() and update(estimate, dt_s) call the same function, so `rig sil`, `rig run` and a
    batch's Python lanes run the one implementation the batched kernel runs (rig.studies.sil_batch).
    """

    compiled_update: Any = None

    def packed_params(self) -> np.ndarray:
        """The law's constants (1-D float64), passed as `params` on every call."""
        raise NotImplementedError(f"{type(self).__name__} must define packed_params()")

    def initial_state(self) -> np.ndarray:
        """The law's memory at the start of a run (1-D float64), passed as `state` and updated in place."""
        return np.zeros(0)

    def compiled_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(params, initial state) as contiguous float64 vectors."""
        return (np.ascontiguousarray(self.packed_params(), dtype=np.float64).ravel(),
                np.ascontiguousarray(self.initial_state(), dtype=np.float64).ravel().copy())

    def reset(self) -> None:
        self._cc_params, self._cc_state = self.compiled_arrays()
        self._cc_est, self._cc_out = np.zeros(NCE), np.zeros(4)

    def update(self, estimate: ControllerEstimate, dt_s: float) -> np.ndarray:
        if not hasattr(self, "_cc_state"):
            self.reset()
        out = self._cc_out
        out[:] = 0.0
        type(self).compiled_update(self._cc_params, self._cc_state, pack_estimate(estimate, self._cc_est),
                                   float(dt_s), out)
        return out.copy()


# A car standing level: what the trial call before a run (rig.control.loading.probe) passes.
REST_ESTIMATE = ControllerEstimate(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0,) * 4, (0.0,) * 3, (0.0, 0.0, 9.81),
                                   (0.0,) * 4)
