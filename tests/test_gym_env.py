"""The Gymnasium environment follows the API (env checker) and wraps the same plant and utility."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from wadc.control.gym_env import WideAreaDampingEnv  # noqa: E402


def test_env_passes_the_gymnasium_checker():
    env = WideAreaDampingEnv(t_end=0.5, seed=1)
    check_env(env, skip_render_check=True)


def test_episode_runs_and_rewards_damping():
    env = WideAreaDampingEnv(t_end=3.0, seed=2)
    totals = []
    for policy in (lambda obs: np.zeros(6), lambda obs: np.ones(6)):
        obs, info = env.reset(seed=2)
        assert obs.shape == (12,) and "disturbance" in info
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs))
            total += r
            done = term or trunc
        totals.append(total)
        assert np.isfinite(total)
    assert totals[0] != totals[1]          # the action reaches the plant


def test_env_and_closed_loop_present_the_same_problem():
    """A policy stepped through the environment and the same policy as a controller in run_closed_loop
    (what studies use) see the same observations and put the same signals on the same six channels."""
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.control.sb3_baseline import FORMAT, VERSION, SB3Controller
    from wadc.control.training import run_episode
    from wadc.studies.paper import Study

    rng = np.random.default_rng(5)
    layers = [(rng.normal(0, 0.5, (16, 12)), rng.normal(0, 0.1, 16))]
    head = (rng.normal(0, 0.5, (6, 16)), rng.normal(0, 0.05, 6))
    cfg = {"format": FORMAT, "version": VERSION, "hidden": [16], "activation": "tanh", "u_max": 0.1,
           "channels": AdaptiveCriticWAC().channels, "speed_scale": 0.004, "edot_scale": 0.5}
    policy = SB3Controller(layers, head, cfg)
    env = WideAreaDampingEnv(t_end=3.0, seed=4)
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
