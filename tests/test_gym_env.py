"""The Gymnasium environment follows the API (env checker) and wraps the same plant and utility."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from wadc.control.gym_env import WideAreaDampingEnv  # noqa: E402


def test_env_passes_the_gymnasium_checker():
    env = WideAreaDampingEnv(t_end=0.5, seed=1)
    check_env(env, skip_render_check=True)


def test_env_passes_the_stable_baselines3_checker_without_advice():
    """SB3's checker warns of what its algorithms handle badly (a float64 action space, among others)."""
    import warnings
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(WideAreaDampingEnv(t_end=0.5, seed=1))
    advice = [str(w.message) for w in caught if "stable_baselines3" in (w.filename or "")]
    assert advice == [], advice


def test_episode_runs_and_rewards_damping():
    """Reward = minus the cost of eq. 19: never positive without control, and higher for the energy-based
    damping law than for the same law with its sign flipped (which feeds the oscillation)."""
    from wadc.control.acd import TeacherLaw
    env = WideAreaDampingEnv(t_end=3.0, seed=2, randomize_comms=False)   # the damping law assumes ~50 ms
    law = TeacherLaw()

    def teacher(sign):
        def policy(obs):
            x = obs[:6] / env._scaler.x_scale
            return sign * law.law(x[:4], x[4:6]) / law.u_max
        return policy
    totals = []
    for policy in (lambda obs: np.zeros(6), teacher(1.0), teacher(-1.0)):
        obs, info = env.reset(seed=2)
        assert obs.shape == (13,) and obs[12] == pytest.approx(env.pmu.latency / 0.3) and "disturbance" in info
        done, rewards = False, []
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs))
            rewards.append(r)
            done = term or trunc
        totals.append(sum(rewards))
        assert np.all(np.isfinite(rewards))
        if len(totals) == 1:
            assert max(rewards) <= 0.0 and totals[0] < 0.0     # a cost, and the disturbance costs something
    assert totals[1] > totals[2]          # damping is rewarded over anti-damping


def test_env_and_closed_loop_present_the_same_problem():
    """A policy stepped through the environment and the same policy as a controller in run_closed_loop
    (what studies use) see the same observations and put the same signals on the same six channels."""
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.control.sb3_baseline import FORMAT, VERSION, SB3Controller
    from wadc.control.training import run_episode
    from wadc.studies.paper import Study

    rng = np.random.default_rng(5)
    layers = [(rng.normal(0, 0.5, (16, 13)), rng.normal(0, 0.1, 16))]     # 13: the frame age observed
    head = (rng.normal(0, 0.5, (6, 16)), rng.normal(0, 0.05, 6))
    cfg = {"format": FORMAT, "version": VERSION, "hidden": [16], "activation": "tanh", "u_max": 0.1,
           "channels": AdaptiveCriticWAC().channels, "speed_scale": 0.004, "edot_scale": 0.5, "frame_age": True}
    policy = SB3Controller(layers, head, cfg)
    env = WideAreaDampingEnv(t_end=3.0, seed=4, randomize_comms=False)
    assert env.channels == AdaptiveCriticWAC().channels
    studies = Study().pmu
    assert (env.pmu.rate, env.pmu.latency, env.config.u_max) == (studies.rate, studies.latency, 0.1)
    obs, info = env.reset(seed=4)
    applied, done = [], False
    while not done:
        a = policy.policy(obs)
        applied.append(env.supervisor.filter(env.sim.t, env.channels, a * 0.1, env._state))
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    ctrl = policy.fresh()
    _, log = run_episode(env.cache.get(info["disturbance"].wind, info["disturbance"].load), info["disturbance"],
                         ctrl, t_end=3.0, pmu=env.pmu)
    assert log.channels == env.channels
    U = np.array(applied)
    assert np.abs(U).max() > 0.01                      # the policy acts
    assert np.allclose(log.u_applied[:len(U)], U, atol=1e-12)


def test_env_randomises_communication_as_the_critics_pretraining():
    """Each episode draws latency, jitter and loss like training.sample_comms, with the pre-training
    supervisor (stale limit above every latency drawn, no harm detector); off, the nominal PMU stays."""
    from wadc.control.training import TRAIN_MAX_LATENCY, TRAIN_STALE_AFTER
    env = WideAreaDampingEnv(t_end=0.2, seed=3)
    latencies = set()
    for _ in range(4):
        env.reset()
        latencies.add(env.pmu.latency)
        assert 0.0 <= env.pmu.latency <= TRAIN_MAX_LATENCY and env.supervisor.stale_after == TRAIN_STALE_AFTER
        assert env.supervisor.harm is None
    assert len(latencies) == 4
    fixed = WideAreaDampingEnv(t_end=0.2, seed=3, randomize_comms=False)
    fixed.reset()
    assert fixed.pmu.latency == 0.05 and fixed.supervisor.stale_after != TRAIN_STALE_AFTER


def test_the_environment_is_registered_with_gymnasium():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from wadc.control.gym_env import ENV_ID
    env = gym.make(ENV_ID, t_end=0.2, seed=1, randomize_comms=False)
    assert env.spec.id == ENV_ID
    obs, _ = env.reset(seed=1)
    assert obs.shape == (13,)
    check_env(env.unwrapped)
