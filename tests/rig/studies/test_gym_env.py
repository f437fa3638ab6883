"""The Gymnasium environment on the SIL (rig.studies.gym_env) and the policy adapter (rig.studies.policy): gymnasium's
own checker passes; a lane driven by a policy's actions gives the batched SIL's numbers for that policy as a
controller loaded by name (the same seed), so a policy trained there meets the same car in `rig sil`/`rig run`;
actions are clipped to the wheels' limits; a lane that ends is reset on the next step. Skipped without gymnasium."""
import textwrap

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import sim  # noqa: E402
from rig.control.interface import ControllerFault  # noqa: E402
from rig.control.loading import load_controller  # noqa: E402
from rig.studies.gym_env import ENV_ID, RolloverEnv, RolloverVecEnv, episode_ticks  # noqa: E402
from rig.studies.policy import OBS_FIELDS, estimate_of_observation, observation, policy_controller  # noqa: E402
from rig.studies.sil import run_sil  # noqa: E402
from rig.studies.sil_batch import Lane, run_lanes  # noqa: E402

SUV = sim.load_preset("suv")
POLICY = textwrap.dedent("""
    from rig.studies.policy import OBS_FIELDS, policy_controller
    LTR = OBS_FIELDS.index("ltr")

    def act(obs):
        e = abs(obs[LTR]) - 0.4
        t = 3.0e4 * e if e > 0.0 else 0.0
        return (0.0, t, 0.0, 0.5 * t) if obs[LTR] > 0.0 else (t, 0.0, 0.5 * t, 0.0)

    LtrPolicy = policy_controller(act, name="ltr-policy")
""")


def _fishhook(duration_s=1.5):
    return sim.fishhook(SUV, 55 / 3.6, handwheel_03g_rad=sim.delta_03g(SUV), duration_s=duration_s)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::UserWarning")  # the checker's notes: an unbounded Box, no spec for render modes
def test_gymnasiums_checker_passes_and_make_finds_the_env():
    from gymnasium.utils.env_checker import check_env
    env = RolloverEnv("scale10", "jturn", 50.0, duration_s=0.2)
    check_env(env.unwrapped, skip_render_check=True)
    made = gym.make(ENV_ID, car="scale10", maneuver="jturn", speed_kph=50.0, duration_s=0.2)
    obs, _ = made.reset(seed=1)
    assert obs.shape == (len(OBS_FIELDS),) and made.action_space.shape == (4,)


def test_a_policy_in_the_env_gives_the_batched_sils_numbers_as_a_controller(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "policy.py").write_text(POLICY)
    loaded = load_controller("policy.py:LtrPolicy")
    man = _fishhook()
    env = RolloverVecEnv(SUV, man, num_envs=2, stop_at_two_wheel_lift=False)
    obs, _ = env.reset(seed=11)
    act = loaded.cls.policy
    for _ in range(episode_ticks(env)):
        obs, reward, terminated, truncated, info = env.step(np.array([act(o) for o in obs]))
    assert truncated.all() and not terminated.any()
    assert info["applied_torque_Nm"].shape == (2, 4)
    sil = run_lanes([Lane(SUV, man, loaded, seed=11), Lane(SUV, man, loaded, seed=12)], stop_at_two_wheel_lift=False)
    got, want = env.lanes.metrics, sil.values
    assert sil.column("peak_brake_torque_Nm").min() > 0.0          # the policy braked
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
    # the comparison would see a lane of another noise seed
    other = run_lanes([Lane(SUV, man, loaded, seed=13)], stop_at_two_wheel_lift=False).values[0]
    assert not np.allclose(got[0], other, rtol=1e-9, atol=0.0)


def test_actions_are_clipped_to_each_wheels_limit_and_an_ended_lane_restarts_next_step():
    env = RolloverVecEnv("scale10", "jturn", 50.0, num_envs=2, duration_s=0.05)
    env.reset(seed=3)
    t_max = env.single_action_space.high
    _, _, _, _, info = env.step(np.array([[1e9, -5.0, np.nan, 1e9], [0.0, 0.0, 0.0, 0.0]]))
    applied = info["applied_torque_Nm"]
    assert np.all(applied[0] <= t_max + 1e-12) and applied[0, 1] == 0.0 and applied[0, 2] == 0.0
    ticks = episode_ticks(env)
    for _ in range(ticks - 1):
        obs, reward, terminated, truncated, _ = env.step(np.zeros((2, 4)))
    assert truncated.all()
    obs, reward, terminated, truncated, _ = env.step(np.zeros((2, 4)))  # NEXT_STEP autoreset
    assert (reward == 0.0).all() and not (terminated | truncated).any()
    assert env.lanes.js.tolist() == [int(env.lanes.pk.timing[0, 3])] * 2   # back at the first controller tick


def test_the_adapter_clips_as_the_env_and_a_nan_policy_is_a_fault():
    est = run_sil(SUV, _fishhook(0.2), "none", seed=1)   # any run: the adapter needs none of it
    assert est.controller == "none"
    obs = np.arange(len(OBS_FIELDS), dtype=float)
    assert np.array_equal(observation(estimate_of_observation(obs)), obs)
    greedy = policy_controller(lambda o: np.full(4, 1e12), name="greedy")(SUV, {})
    e = estimate_of_observation(obs)
    assert np.array_equal(greedy.update(e, 1e-3), SUV.brake.torque_max_Nm)
    bad = policy_controller(lambda o: (np.nan, 0.0, 0.0, 0.0), name="nan-policy")
    with pytest.raises(ControllerFault, match="nan-policy"):
        run_sil(SUV, _fishhook(0.2), bad(SUV, {}), seed=1)
