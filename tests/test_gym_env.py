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
    """Reward = minus the cost of eq. 19: never positive without control, and higher for the energy-based
    damping law than for the same law with its sign flipped (which feeds the oscillation)."""
    from wadc.control.acd import TeacherLaw
    env = WideAreaDampingEnv(t_end=3.0, seed=2)
    law = TeacherLaw()

    def teacher(sign):
        def policy(obs):
            x = obs[:6] / env._scaler.x_scale
            return sign * law.law(x[:4], x[4:6]) / law.u_max
        return policy
    totals = []
    for policy in (lambda obs: np.zeros(6), teacher(1.0), teacher(-1.0)):
        obs, info = env.reset(seed=2)
        assert obs.shape == (12,) and "disturbance" in info
        total, done, rewards = 0.0, False, []
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs))
            rewards.append(r)
            done = term or trunc
        totals.append(sum(rewards))
        assert np.all(np.isfinite(rewards))
        if len(totals) == 1:
            assert max(rewards) <= 0.0 and totals[0] < 0.0     # a cost, and the disturbance costs something
    assert totals[1] > totals[2]          # damping is rewarded over anti-damping
