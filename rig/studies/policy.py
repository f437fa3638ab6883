"""A policy as a controller: the observation vector of the Gymnasium environment and the adapter class.

    import numpy as np
    from rig.studies.policy import policy_controller

    W = np.load("weights.npy")                              # whatever the policy is: a callable obs -> action
    LinearPolicy = policy_controller(lambda obs: W @ obs, name="linear-policy")

    rig sil --controller my_policy.py:LinearPolicy          # and rig run, rig campaign, Monte Carlo

The environment (rig.studies.gym_env, `pip install .[gym]`) observes what a controller sees, the
ControllerEstimate (rig.control.interface) as OBS_FIELDS, and takes four brake torques in N·m (fl, fr, rl, rr),
clipped to [0, each wheel's torque limit] and then limited as every controller's request is
(rig.control.allocation.limit_wheels: the cap, the slip limiter, the PWM map). `policy_controller` wraps a
callable trained there into a class of the controller interface that does the same: the estimate turned into
the same vector (`observation`), the policy's action clipped the same way, so a policy meets the same numbers
in the SIL, Monte Carlo and on the rig as in training. This module needs no gymnasium.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rig.control.interface import ControllerEstimate

OBS_FIELDS = ("roll_rad", "roll_rate_radps", "roll_accel_radps2", "yaw_rate_radps", "ay_mps2", "speed_mps", "ltr",
              "slip_fl", "slip_fr", "slip_rl", "slip_rr", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps",
              "accel_x_mps2", "accel_y_mps2", "accel_z_mps2", "wheel_fl_radps", "wheel_fr_radps", "wheel_rl_radps",
              "wheel_rr_radps")
N_OBS = len(OBS_FIELDS)


def observation(est: ControllerEstimate) -> np.ndarray:
    """The estimate as the environment's observation vector (OBS_FIELDS order, float64)."""
    return np.array((est.roll_rad, est.roll_rate_radps, est.roll_accel_radps2, est.yaw_rate_radps, est.ay_mps2,
                     est.speed_mps, est.ltr, *est.slip_ratio, *est.gyro_radps, *est.accel_mps2,
                     *est.wheel_speed_radps), dtype=float)


def estimate_of_observation(obs) -> ControllerEstimate:
    """The ControllerEstimate an observation vector was made from (observation's inverse)."""
    v = [float(x) for x in obs]
    if len(v) != N_OBS:
        raise ValueError(f"an observation has {N_OBS} values ({', '.join(OBS_FIELDS)}), got {len(v)}")
    return ControllerEstimate(*v[:7], tuple(v[7:11]), tuple(v[11:14]), tuple(v[14:17]), tuple(v[17:21]))


def torque_limits_Nm(params) -> np.ndarray:
    """Each wheel's brake torque limit (WHEELS order): the top of the action space."""
    return np.array(params.brake.torque_max_Nm, dtype=float)


def policy_controller(policy: Callable[[np.ndarray], object], name: str = "policy") -> type:
    """A controller class (rig.control.interface) around policy(observation) -> four torques in N·m, clipped to
    [0, each wheel's limit] as the environment clips an action. A NaN or a result that is not four numbers
    stays a ControllerFault (the run stops), as for any controller."""
    if not callable(policy):
        raise TypeError(f"policy must be callable (observation -> four torques), got {type(policy).__name__}")

    class PolicyController:
        def __init__(self, params, config) -> None:
            self.t_max = torque_limits_Nm(params)

        def reset(self) -> None:
            pass

        def update(self, est: ControllerEstimate, dt_s: float):
            action = np.asarray(policy(observation(est)), dtype=float)
            return np.minimum(np.maximum(action, 0.0), self.t_max) if action.shape == (4,) else action

    PolicyController.name = name
    PolicyController.policy = staticmethod(policy)
    # the class is the policy's: its module (and so its source file's SHA-256 for an installed controller)
    PolicyController.__module__ = getattr(policy, "__module__", None) or __name__
    PolicyController.__qualname__ = PolicyController.__name__ = f"PolicyController[{name}]"
    return PolicyController
