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
