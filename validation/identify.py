"""Parameter identification: fit the uncertain parameters of the car to one or more logged runs.

    result = identify(["runs/<run1>", "runs/<run2>"], parameters=("roll_stiffness", "c_alpha_front"))
    result.estimates["roll_stiffness"].value, .ci95      # N*m/rad and its 95 % interval
    Path("car_identified.toml").write_text(sim.params_to_toml(result.params))

scipy.optimize.least_squares minimises the residuals of the key channels (simulation minus
measurement on a decimated grid, each channel divided by its measured standard deviation) over
log-factors of the parameters (so they stay positive and are scaled alike) and one nuisance
parameter, the time offset between the log and the model (sensor latency). A parameter that
scales a front/rear pair scales both; the CG height moves the sprung CG height by the same
amount times m / m_s, keeping the mass-weighted total consistent. Confidence intervals come from
the Jacobian at the solution with a heteroscedasticity- and autocorrelation-consistent (Newey-West)
estimate, cov = (J^T J)^-1 S (J^T J)^-1 with S = sum over lags |l| <= L of Bartlett-weighted
products of the score terms J_t r_t within each channel's series over a window of hac_window_s
(0.5 s by default: the residuals of a model that fits stay correlated that long, through the
input noise the model responds to, the drift of the offline roll estimate and quantisation), so
the plain s^2 (J^T J)^-1 would be far too narrow. Intervals use normal quantiles (1.96).
Noise on the measured steering is an input error the fit cannot remove: it biases the cornering
stiffnesses low by a fraction of a percent per milliradian of noise (errors in variables).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import optimize
from scipy import stats

import sim

from .analysis import RunAnalysis, analyse
from .config import ValidationConfig, load_config
from .resim import resimulate
from .rundir import RunError, load_source


@dataclass(frozen=True)
class Parameter:
    """An identifiable parameter: how to read it and how to set it on a VehicleParams."""

    name: str
    unit: str
    get: Callable[[sim.VehicleParams], float]
    set: Callable[[sim.VehicleParams, float], sim.VehicleParams]


def _scale_pair(section: str, front: str, rear: str):
    def get(p):
        s = getattr(p, section)
        return getattr(s, front) + getattr(s, rear)

    def set_(p, value):
        s = getattr(p, section)
        k = value / (getattr(s, front) + getattr(s, rear))
        return replace(p, **{section: replace(s, **{front: getattr(s, front) * k, rear: getattr(s, rear) * k})})
    return get, set_


def _field(section: str, name: str):
    def get(p):
        return getattr(getattr(p, section), name)

    def set_(p, value):
        return replace(p, **{section: replace(getattr(p, section), **{name: value})})
    return get, set_


def _set_cg_height(p: sim.VehicleParams, value: float) -> sim.VehicleParams:
    g = p.geometry
    dh = value - g.cg_height_m
    return replace(p, geometry=replace(g, cg_height_m=value,
                                       sprung_cg_height_m=g.sprung_cg_height_m + dh * p.mass.total_kg / p.mass.sprung_kg))


PARAMETERS: dict[str, Parameter] = {
    "roll_stiffness": Parameter("roll_stiffness", "N*m/rad", *_scale_pair(
        "suspension", "roll_stiffness_front_Nm_per_rad", "roll_stiffness_rear_Nm_per_rad")),
    "roll_damping": Parameter("roll_damping", "N*m*s/rad", *_scale_pair(
        "suspension", "roll_damping_front_Nms_per_rad", "roll_damping_rear_Nms_per_rad")),
    "c_alpha_front": Parameter("c_alpha_front", "N/rad", *_field("tire", "cornering_stiffness_front_N_per_rad")),
    "c_alpha_rear": Parameter("c_alpha_rear", "N/rad", *_field("tire", "cornering_stiffness_rear_N_per_rad")),
    "cg_height": Parameter("cg_height", "m", lambda p: p.geometry.cg_height_m, _set_cg_height),
}
DEFAULT_PARAMETERS = tuple(PARAMETERS)
FIT_CHANNELS = ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps")


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter with its 95 % confidence interval."""

    name: str
    unit: str
    nominal: float
    value: float
    ci95: tuple[float, float]
    log_std: float  # standard error of ln(value)

    @property
    def factor(self) -> float:
        return self.value / self.nominal


@dataclass(frozen=True)
class IdentifyResult:
    """The fit, its uncertainty and the scores before and after."""

    estimates: Mapping[str, Estimate]
    offset_s: float
    offset_ci95_s: tuple[float, float]
    params: sim.VehicleParams  # the car with the fitted values
    nominal: sim.VehicleParams
    cost_before: float
    cost_after: float
    n_residuals: int
    hac_window_s: float  # the Newey-West window the intervals allow for
    success: bool
    message: str
    n_evaluations: int
    before: list[RunAnalysis]
    after: list[RunAnalysis]

    def score_table(self) -> list[dict]:
        """Per run and channel: overall ISO rating before and after."""
        rows = []
        for b, a in zip(self.before, self.after):
            for name in b.scores:
                rows.append({"run": b.source.label, "channel": name, "R_before": b.scores[name].iso.overall,
                             "R_after": a.scores[name].iso.overall, "grade_before": b.scores[name].iso.grade,
                             "grade_after": a.scores[name].iso.grade,
                             "rmse_before": b.scores[name].rmse, "rmse_after": a.scores[name].rmse})
        return rows

    def as_dict(self) -> dict:
        return {
            "parameters": {k: dataclasses.asdict(e) | {"factor": e.factor} for k, e in self.estimates.items()},
            "offset_s": self.offset_s, "offset_ci95_s": list(self.offset_ci95_s),
            "cost_before": self.cost_before, "cost_after": self.cost_after, "n_residuals": self.n_residuals,
            "hac_window_s": self.hac_window_s, "success": self.success, "message": self.message,
            "n_evaluations": self.n_evaluations, "scores": self.score_table(),
            "passed_before": all(b.passed for b in self.before), "passed_after": all(a.passed for a in self.after),
        }


def with_values(params: sim.VehicleParams, values: Mapping[str, float]) -> sim.VehicleParams:
    """The car with the named parameters set."""
    for name, v in values.items():
        params = PARAMETERS[name].set(params, float(v))
    return params


class _Problem:
    """Residuals of all runs as a function of (log-factors..., offset in ms)."""

    def __init__(self, analyses: Sequence[RunAnalysis], nominal: sim.VehicleParams, names: Sequence[str],
                 channels: Sequence[str], rate_hz: float):
        self.analyses = analyses
        self.nominal = nominal
        self.names = tuple(names)
        self.base = np.array([PARAMETERS[n].get(nominal) for n in names])
        self.targets = []
        for a in analyses:
            per_run = []
            for ch in channels:
                c = a.measured[ch]
                step = max(1, int(round(c.rate_hz / rate_hz)))
                t, y = c.t_s[::step], c.values[::step]
                per_run.append((ch, t, y, max(float(np.std(y)), 1e-12)))
            self.targets.append(per_run)
        self.evaluations = 0

    def params(self, x: np.ndarray) -> sim.VehicleParams:
        return with_values(self.nominal, dict(zip(self.names, self.base * np.exp(x[:-1]))))

    def residuals(self, x: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        p = self.params(x)
        offset = x[-1] * 1e-3
        out = []
        for a, targets in zip(self.analyses, self.targets):
            try:
                s = resimulate(a.source.car, a.measured, params=p)
            except ValueError:
                s = None
            for ch, t, y, scale in targets:
                pred = s.sample(ch, t, offset) if s is not None else np.full_like(y, np.nan)
                r = (pred - y) / scale
                out.append(np.where(np.isfinite(r), r, 1e3))
        return np.concatenate(out)

    def segment_lengths(self) -> list[int]:
        return [t.size for targets in self.targets for _, t, _, _ in targets]


def _segments(lengths: Sequence[int]) -> list[slice]:
    edges = np.concatenate([[0], np.cumsum(lengths)])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def newey_west(jac: np.ndarray, r: np.ndarray, lengths: Sequence[int], lags: int) -> np.ndarray:
    """HAC covariance of least-squares estimates, Bartlett kernel, lags within each segment."""
    bread = np.linalg.pinv(jac.T @ jac)
    g = jac * r[:, None]
    meat = np.zeros((jac.shape[1], jac.shape[1]))
    for seg in _segments(lengths):
        gs = g[seg]
        meat += gs.T @ gs
        for lag in range(1, min(lags, gs.shape[0] - 1) + 1):
            w = 1.0 - lag / (lags + 1.0)
            cross = gs[lag:].T @ gs[:-lag]
            meat += w * (cross + cross.T)
    return bread @ meat @ bread


def identify(run_dirs: Sequence[str | Path], parameters: Sequence[str] = DEFAULT_PARAMETERS,
             config: ValidationConfig | None = None, car: sim.VehicleParams | None = None,
             dbc: str | Path | None = None, channels: Sequence[str] = FIT_CHANNELS, rate_hz: float = 200.0,
             bounds_factor: float = 3.0, hac_window_s: float = 0.5) -> IdentifyResult:
    """Fit `parameters` to the runs (all on one car), starting from the car's own values."""
    unknown = [p for p in parameters if p not in PARAMETERS]
    if unknown or not parameters:
        raise ValueError(f"unknown parameter {unknown[0] if unknown else '(none)'}; expected some of {', '.join(PARAMETERS)}")
    config = config or load_config()
    before = [analyse(load_source(d, car, dbc), config) for d in run_dirs]
    nominal = before[0].source.car
    others = [b.source.label for b in before if sim.params_to_dict(b.source.car) != sim.params_to_dict(nominal)]
    if others:
        raise RunError(f"runs {others} name a different car than {before[0].source.label}; expected runs of one car "
                       f"(identify one car at a time)")
    problem = _Problem(before, nominal, parameters, channels, rate_hz)
    x0 = np.zeros(len(parameters) + 1)
    lim = math.log(bounds_factor)
    lower = np.r_[np.full(len(parameters), -lim), -100.0]
    upper = np.r_[np.full(len(parameters), lim), 100.0]
    r0 = problem.residuals(x0)
    fit = optimize.least_squares(problem.residuals, x0, bounds=(lower, upper), x_scale="jac", diff_step=1e-4,
                                 xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    m = fit.fun.size
    lengths = problem.segment_lengths()
    lags = max(1, int(round(hac_window_s * rate_hz)))
    cov = newey_west(fit.jac, fit.fun, lengths, lags)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    tq = float(stats.norm.ppf(0.975))
    fitted = problem.params(fit.x)
    estimates = {}
    for i, name in enumerate(parameters):
        base = problem.base[i]
        estimates[name] = Estimate(name, PARAMETERS[name].unit, float(base), float(base * math.exp(fit.x[i])),
                                   (float(base * math.exp(fit.x[i] - tq * std[i])),
                                    float(base * math.exp(fit.x[i] + tq * std[i]))), float(std[i]))
    fitted = replace(fitted, description=(f"{nominal.description} | identified from {', '.join(b.source.label for b in before)}: "
                                          + ", ".join(f"{k} x{e.factor:.3f}" for k, e in estimates.items())).strip(" |"))
    after = [analyse(b.source, config, params=fitted, decoded=b.decoded, measured=b.measured) for b in before]
    offset = fit.x[-1] * 1e-3
    half = tq * std[-1] * 1e-3
    return IdentifyResult(estimates, float(offset), (float(offset - half), float(offset + half)), fitted, nominal,
                          float(0.5 * r0 @ r0), float(fit.cost), m, lags / rate_hz, bool(fit.success), str(fit.message),
                          problem.evaluations, before, after)
