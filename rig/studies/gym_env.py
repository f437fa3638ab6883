"""Gymnasium environments on the SIL: learn a rollover controller where the rig's controllers run.

    pip install ".[gym]"
    from rig.studies.gym_env import RolloverEnv, RolloverVecEnv
    env = RolloverVecEnv("suv", "fishhook", speed_kph=50.0, num_envs=64)   # 64 lanes of the batched SIL
    obs, info = env.reset(seed=1)

What a step is: one tick of the controller (1 kHz on the SUV, 3.16 kHz on the 1/10 car) of a closed-loop
SIL run exactly as rig.studies.sil_batch runs it (the plant, the sensor error model, the IMU calibration on a
level, straight warm-up before each episode, the estimator: compiled). The observation is what a controller
sees, the ControllerEstimate as rig.studies.policy.OBS_FIELDS (21 float64). The action is four brake torques in
N·m, WHEELS order (fl, fr, rl, rr): clipped to [0, each wheel's torque limit] (the action space) and then
limited as every controller's request is (rig.control.allocation.limit_wheels: the cap, the slip limiter on
the estimated slip, the car's PWM map), then the brake actuator and the plant. A policy trained here is a
controller of the interface through rig.studies.policy.policy_controller, which clips and observes the same way.

The episode: the maneuver from its entry speed; it terminates at the first two-wheel lift (true normal forces,
stop_at_two_wheel_lift) and is truncated at the maneuver's end. The reward of a step is
-ltr_true**2 - torque_cost * (applied torque / the four limits' sum) after it, and -lift_penalty on a lift: the
true LTR, not the estimate (a training signal; the policy still sees only the estimate).

RolloverVecEnv is vectorised on the batched plant itself: its lanes are rig.studies.sil_batch lanes, every lane
advanced by one compiled call per step, each with its own noise stream and its own tick (a lane that ends is
reset on the next step, gymnasium's NEXT_STEP autoreset); the lanes of a step run one after the other on one core.
Measured at load 11.5 on 2 cores with zero actions on the 6 s SUV fishhook: 64 lanes step at 569 steps/s (36,000
lane-ticks/s, 6.1 episodes/s), one lane at 1,714 steps/s. RolloverEnv is one lane as a gymnasium.Env (for
gymnasium's env checker and single-env libraries). A lane of the environment driven by a controller's
actions gives the numbers of rig.studies.sil_batch.run_lanes for that controller and seed
(tests/rig/studies/test_gym_env.py ties them).
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from numba import njit

import sim
from rig.control.allocation import limit_wheels
from rig.control.estimation import EO_SLIP, G_MPS2, NEO, estimator_update, initial_state
from rig.control.config import ControllerConfig
from rig.studies import sil_batch as B
from rig.studies.policy import N_OBS, OBS_FIELDS, torque_limits_Nm
from sim import kernel as K

__all__ = ["ENV_ID", "RolloverEnv", "RolloverVecEnv", "OBS_FIELDS", "episode_ticks"]


@njit(cache=True)
def _sense(js, active, noise, timing, P, sp, E, x, steer, tb, td, hist, hist_t, ES, calib, g_cal, aux, dx, frame,
           est, phase):
    """Each active lane b's tick js[b] up to its controller (sil_batch._lane_sense), the estimate in est[b]."""
    for b in range(x.shape[0]):
        if not active[b]:
            continue
        ph = B._lane_sense(b, js[b], noise[b], timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal,
                           aux[b], dx[b], frame[b])
        if ph == 2:
            f = frame[b]
            estimator_update(E[b], ES[b], f[0:3], f[3:6], f[6:10], timing[b, B.T_PERIOD], est[b])
        phase[b] = ph


@njit(cache=True)
def _warm(b, noise, timing, P, sp, E, x, steer, tb, td, hist, hist_t, ES, calib, g_cal, aux, dx, frame, est):
    """Lane b from its first warm-up tick to its first controller tick (noise: one row per tick)."""
    n_cal = int(timing[b, B.T_NCAL])
    for j in range(n_cal + 1):
        ph = B._lane_sense(b, j, noise[j], timing, P, sp, E, x, steer, tb, td, hist, hist_t, calib, g_cal, aux[b],
                           dx[b], frame[b])
        if ph == 2:
            f = frame[b]
            estimator_update(E[b], ES[b], f[0:3], f[3:6], f[6:10], timing[b, B.T_PERIOD], est[b])
            return True
    return False


@njit(cache=True)
def _act(js, active, asked, timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux, est, metrics, ws,
         scratch, out, command, torque, duty, applied):
    """Each active lane's action: the safety half of allocation, then the car and the plant (sil_batch._lane_act)."""
    for b in range(x.shape[0]):
        if not active[b]:
            continue
        limit_wheels(A[b], asked[b], est[b, EO_SLIP:EO_SLIP + 4], torque, duty)
        applied[b, :] = torque
        B._lane_act(b, js[b], timing, P, Mp, A, x, mstate, steer, tb, td, act, ring, ring_pos, aux[b], est[b], duty,
                    metrics, False, ws, scratch, out, command)


class _Lanes:
    """n lanes of one car and maneuver, each with its own tick and noise stream, stepped together."""

    def __init__(self, params: sim.VehicleParams, maneuver: sim.Maneuver, n: int, config: ControllerConfig | None,
                 sensors, rate_hz: float | None) -> None:
        lanes = [B.Lane(params, maneuver, "none", config=config, sensors=sensors, rate_hz=rate_hz) for _ in range(n)]
        self.pk = pk = B._Packed(lanes)
        self.n = n
        self.x0, self.E0 = pk.x.copy(), pk.E.copy()
        self.t_max = torque_limits_Nm(params)
        self.mstate = np.zeros((n, 4))
        self.steer, self.tb, self.td, self.act = np.zeros(n), np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
        self.ring, self.ring_pos = np.zeros((n, pk.ring_rows, 4)), np.zeros((n, 1), dtype=np.int64)
        self.hist, self.hist_t = np.zeros((n, pk.history, B.NCOL)), np.zeros((n, pk.history))
        self.ES = np.tile(initial_state(), (n, 1))
        self.calib, self.metrics = np.zeros((n, 6)), np.zeros((n, B.NM))
        self.aux, self.dx = np.zeros((n, K.NAUX)), np.zeros((n, K.NX))
        self.frame, self.est = np.zeros((n, B.NCOL)), np.zeros((n, NEO))
        self.noise, self.phase = np.zeros((n, B.NCOL)), np.zeros(n, dtype=np.int64)
        self.js = np.zeros(n, dtype=np.int64)
        self.applied = np.zeros((n, 4))
        self.ws, self.scratch, self.out = np.empty((6, K.NWS)), np.empty(K.NAUX), np.empty(K.NX)
        self.command, self.torque, self.duty = np.empty(4), np.empty(4), np.empty(4)
        self.rngs = [np.random.default_rng(0) for _ in range(n)]
        self.peak_ltr = np.zeros(n)

    def reset(self, b: int, seed: int) -> None:
        """Lane b anew with noise seed `seed`, warmed up to its first controller tick."""
        pk = self.pk
        pk.x[b], pk.E[b] = self.x0[b], self.E0[b]
        self.mstate[b] = 0.0
        self.mstate[b, K.MS_TCS] = np.nan
        for a in (self.tb, self.td, self.act, self.ring, self.hist, self.hist_t, self.calib, self.aux):
            a[b] = 0.0
        self.steer[b], self.ring_pos[b] = 0.0, 0
        self.ES[b] = initial_state()
        self.metrics[b] = 0.0
        self.metrics[b, B.M_SLIP], self.metrics[b, B.M_LIFT] = np.inf, np.nan
        self.rngs[b] = rng = np.random.default_rng(int(seed))
        n_cal = int(pk.timing[b, B.T_NCAL])
        noise = np.zeros((n_cal + 1, B.NCOL))
        self._draw(b, rng, noise)
        _warm(b, noise, pk.timing, pk.P, pk.sp, pk.E, pk.x, self.steer, self.tb, self.td, self.hist, self.hist_t,
              self.ES, self.calib, G_MPS2, self.aux, self.dx, self.frame, self.est)
        self.js[b] = n_cal
        self.peak_ltr[b] = abs(self.aux[b, K.A_LTR])

    def _draw(self, b: int, rng, rows: np.ndarray) -> None:
        """rows of noise in the order sil_batch._draw draws a lane's (one row per tick)."""
        cols = self.pk.draw_cols[b]
        if cols.size == B.NCOL:
            rng.standard_normal(out=rows)
        elif cols.size:
            rows[:, cols] = rng.standard_normal((rows.shape[0], cols.size))

    def step(self, actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The active lanes' actions (N·m, clipped to [0, limit]) applied; their next tick sensed. Returns the
        phase per lane (0: the maneuver ended, 2: a controller tick)."""
        pk = self.pk
        asked = np.minimum(np.maximum(np.nan_to_num(np.asarray(actions, dtype=float), nan=0.0), 0.0), self.t_max)
        _act(self.js, active, asked, pk.timing, pk.P, pk.Mp, pk.A, pk.x, self.mstate, self.steer, self.tb, self.td,
             self.act, self.ring, self.ring_pos, self.aux, self.est, self.metrics, self.ws, self.scratch, self.out,
             self.command, self.torque, self.duty, self.applied)
        self.js[active] += 1
        for b in np.flatnonzero(active):
            self._draw(int(b), self.rngs[b], self.noise[b:b + 1])
        _sense(self.js, active, self.noise, pk.timing, pk.P, pk.sp, pk.E, pk.x, self.steer, self.tb, self.td,
               self.hist, self.hist_t, self.ES, self.calib, G_MPS2, self.aux, self.dx, self.frame, self.est,
               self.phase)
        live = active & (self.phase == 2)
        self.peak_ltr[live] = np.maximum(self.peak_ltr[live], np.abs(self.aux[live, K.A_LTR]))
        return self.phase

    def observations(self) -> np.ndarray:
        return np.concatenate([self.est[:, :7], self.est[:, EO_SLIP:EO_SLIP + 4], self.frame[:, :10]], axis=1)

    def lifted(self) -> np.ndarray:
        lift = self.aux[:, K.A_LIFT:K.A_LIFT + 4] > 0.0
        return (lift[:, 0] & lift[:, 2]) | (lift[:, 1] & lift[:, 3])

    def ltr(self) -> np.ndarray:
        return self.aux[:, K.A_LTR].copy()


def _setup(car, maneuver, speed_kph, speed_basis, duration_s, direction):
    params = car if isinstance(car, sim.VehicleParams) else sim.load_car(car)
    if isinstance(maneuver, sim.Maneuver):
        return params, maneuver
    scaled = params.scale.length_ratio != 1.0
    speed = sim.car_speed_mps(params, speed_kph / 3.6) if speed_basis == "full-scale" and scaled else speed_kph / 3.6
    kwargs: dict[str, Any] = {"direction": direction, "handwheel_03g_rad": sim.delta_03g(params)}
    if duration_s is not None:
        kwargs["duration_s"] = duration_s
    return params, sim.build_maneuver(maneuver, params, speed, **kwargs)


class RolloverVecEnv(VectorEnv):
    """num_envs lanes of the batched SIL (see the module docstring). car: a preset, car TOML or VehicleParams;
    maneuver: a sim.catalog name (built at speed_kph, full-scale equivalent on a scaled car by default) or a
    sim.Maneuver."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, car="suv", maneuver="fishhook", speed_kph: float = 50.0, num_envs: int = 8, *,
                 speed_basis: str = "full-scale", duration_s: float | None = None, direction: int = 1,
                 config: ControllerConfig | None = None, sensors=None, rate_hz: float | None = None,
                 stop_at_two_wheel_lift: bool = True, torque_cost: float = 0.01, lift_penalty: float = 10.0) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.params, self.maneuver = _setup(car, maneuver, speed_kph, speed_basis, duration_s, direction)
        self.num_envs = num_envs
        self.lanes = _Lanes(self.params, self.maneuver, num_envs, config, sensors, rate_hz)
        self.stop_at_two_wheel_lift = stop_at_two_wheel_lift
        self.torque_cost, self.lift_penalty = float(torque_cost), float(lift_penalty)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (N_OBS,), np.float64)
        self.single_action_space = spaces.Box(np.zeros(4), self.lanes.t_max.copy(), (4,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (num_envs, N_OBS), np.float64)
        self.action_space = spaces.Box(np.zeros((num_envs, 4)), np.tile(self.lanes.t_max, (num_envs, 1)),
                                       (num_envs, 4), np.float64)
        self.dt_s = float(self.lanes.pk.timing[0, B.T_PERIOD])
        self._ended = np.zeros(num_envs, dtype=bool)
        self._seeds = np.random.default_rng()

    def _new_seed(self) -> int:
        return int(self._seeds.integers(0, 2**63 - 1))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Every lane anew; with a seed, lane b's noise seed is seed + b (the run_lanes lane of that seed), and
        later episodes' seeds come from a generator seeded with it."""
        super().reset(seed=seed)
        self._seeds = np.random.default_rng(seed)
        for b in range(self.num_envs):
            self.lanes.reset(b, seed + b if seed is not None else self._new_seed())
        self._ended[:] = False
        return self.lanes.observations(), {}

    def step(self, actions):
        lanes = self.lanes
        again = self._ended.copy()
        for b in np.flatnonzero(again):                     # NEXT_STEP autoreset: this step's action is ignored
            lanes.reset(int(b), self._new_seed())
        active = ~again
        phase = lanes.step(np.asarray(actions, dtype=float).reshape(self.num_envs, 4), active)
        lifted = active & lanes.lifted() & (phase == 2)
        terminated = lifted if self.stop_at_two_wheel_lift else np.zeros(self.num_envs, dtype=bool)
        truncated = active & (phase == 0)
        ltr = lanes.ltr()
        reward = -(ltr ** 2) - self.torque_cost * lanes.applied.sum(axis=1) / float(lanes.t_max.sum())
        reward = np.where(lifted, reward - self.lift_penalty, reward)
        reward[again] = 0.0
        self._ended = terminated | truncated
        info = {"ltr": ltr, "two_wheel_lift": lifted, "peak_abs_ltr": lanes.peak_ltr.copy(),
                "applied_torque_Nm": lanes.applied.copy()}
        return lanes.observations(), reward, terminated, truncated, info


class RolloverEnv(gym.Env):
    """One lane of RolloverVecEnv as a gymnasium.Env (same arguments but num_envs)."""

    metadata = {"render_modes": []}

    def __init__(self, car="suv", maneuver="fishhook", speed_kph: float = 50.0, **kwargs) -> None:
        self.vec = RolloverVecEnv(car, maneuver, speed_kph, num_envs=1, **kwargs)
        self.observation_space = self.vec.single_observation_space
        self.action_space = self.vec.single_action_space
        self.dt_s = self.vec.dt_s

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.vec.reset(seed=seed if seed is not None else int(self.np_random.integers(0, 2**63 - 1)))
        return obs[0], info

    def step(self, action):
        if self.vec._ended[0]:
            raise RuntimeError("step after the episode ended; call reset() first")
        obs, reward, terminated, truncated, info = self.vec.step(np.asarray(action, dtype=float).reshape(1, 4))
        return (obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                {k: v[0] for k, v in info.items()})


def episode_ticks(env: RolloverVecEnv | RolloverEnv) -> int:
    """How many steps a full episode has (the maneuver's controller ticks)."""
    vec = env.vec if isinstance(env, RolloverEnv) else env
    return int(vec.lanes.pk.timing[0, B.T_NTICK])



ENV_ID = "rollover-hil-rig/Rollover-v0"
if ENV_ID not in gym.registry:  # gymnasium.make(ENV_ID, car=..., maneuver=..., speed_kph=...)
    gym.register(ENV_ID, entry_point="rig.studies.gym_env:RolloverEnv")
