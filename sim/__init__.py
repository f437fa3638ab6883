"""The 8-DOF vehicle model for rollover studies (ISO 8855 axes; the model: docs/model.md).

States u, v, r, roll angle and rate, four wheel spins (plus the path); Dugoff combined-slip
tires; load transfer with wheel lift; brake actuator; NHTSA, FMVSS 126 and ISO maneuvers; Froude similitude.
"""
from .brake import BrakeActuator
from rollover.settings import ConfigError
from rollover.errors import InputError, ProjectError, RunFailed
from .maneuvers import (Maneuver, ManeuverDriver, ManeuverError, double_lane_change, slowly_increasing_steer,
                        steady_turn, steering_from_csv)
from .catalog import build_maneuver, delta_03g, fishhook, jturn, sine_with_dwell, steady_circle, step_steer
from .metrics import ltr_estimate, ltr_from_normal_forces, static_stability_factor
from .model import DYNAMIC_STATES, STATE_INDEX, Inputs, Model, Outputs
from .params import (G_MPS2, WHEELS, VehicleParams, load_car, load_params, load_preset,
                     params_from_dict, params_to_dict, params_to_toml, preset_names)
from .simulate import SIGNALS, InputRun, Result, simulate, simulate_batch, simulate_inputs
from .similitude import (car_speed_mps, compare_pi_groups, full_scale_speed_mps, mismatched_groups,
                         pi_groups, scale_maneuver, scale_params)

__all__ = [
    "BrakeActuator", "ConfigError", "InputError", "ProjectError", "RunFailed", "Maneuver", "ManeuverDriver", "build_maneuver", "delta_03g", "fishhook", "jturn",
    "ManeuverError", "double_lane_change", "sine_with_dwell", "steady_circle", "step_steer", "steering_from_csv",
    "slowly_increasing_steer", "steady_turn", "ltr_estimate", "ltr_from_normal_forces",
    "static_stability_factor", "DYNAMIC_STATES", "STATE_INDEX", "Inputs", "Model", "Outputs", "G_MPS2", "WHEELS",
    "VehicleParams", "load_car", "load_params", "load_preset", "params_from_dict", "params_to_dict",
    "params_to_toml", "preset_names", "SIGNALS", "Result", "simulate", "simulate_batch",
    "simulate_inputs", "InputRun", "car_speed_mps", "compare_pi_groups", "full_scale_speed_mps",
    "mismatched_groups", "pi_groups", "scale_maneuver", "scale_params",
]
