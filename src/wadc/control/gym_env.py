"""A Gymnasium environment of the wide-area damping problem, for Stable-Baselines3-style agents.

    from wadc.control.gym_env import WideAreaDampingEnv
    env = WideAreaDampingEnv(seed=0)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

or ``gymnasium.make("wadc/WideAreaDamping-v0", seed=0)`` after importing this module (:data:`ENV_ID`).

One step is one PMU frame (60 frames/s by default). Observation: the wide-area state the adaptive critic
sees, [x(t), x(t-1)] scaled (12 values: COI speeds of G1..G4, the farm's frequency against the COI and
its Edot/E, two taps), and with ``frame_age`` (default) the newest frame's age / 0.3 s as the 13th, as in the
critic's information state (without it the agent cannot tell a 50 ms from a 300 ms link). Action: six values in [-1, 1], scaled by 0.1 pu onto the exciters' dVt and the
farm's dP, dQ (the supervisor still applies). Reward: minus the utility of eq. 19. Each episode draws a
training disturbance (never the paper's two test scenarios) and, with ``randomize_comms`` (default), the
same randomised communication as the adaptive critic's pre-training (latency 0-550 ms, jitter, frame loss;
`training.sample_comms`) under the same supervisor settings (stale limit above every latency drawn, no harm
detector), so an agent trained here gets the critic's conditions; ``randomize_comms=False`` keeps ``pmu``.
An episode that loses stability terminates with a penalty. Needs the optional dependency ``gymnasium`` (``pip install wadc[rl]``).
"""

from __future__ import annotations

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover
    raise ImportError("the Gymnasium environment needs gymnasium: pip install 'wadc[rl]'") from exc

from wadc.control.acd import AGE_SCALE, GEN_CHANNELS, N_U, N_X, WIND_CHANNELS, ACDConfig, AdaptiveCriticWAC
from wadc.control.loop import Supervisor
from wadc.control.training import TRAIN_STALE_AFTER, SystemCache, sample_comms, sample_disturbances
from wadc.errors import SimulationDiverged
from wadc.measurements.pmu import PMUConfig, wide_area_measurements
from wadc.sim.simulator import Simulator


class WideAreaDampingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, t_end: float = 8.0, pmu: PMUConfig | None = None, config: ACDConfig | None = None,
                 seed: int = 0, step: float = 1 / 240, cache: SystemCache | None = None,
                 randomize_comms: bool = True, frame_age: bool = True):
        self.t_end = t_end
        self.frame_age = frame_age        # the newest frame's age in the observation, as the critic has it
        self.nominal_pmu = pmu or PMUConfig(rate=60.0, latency=0.05)
        self.pmu = self.nominal_pmu
        self.randomize_comms = randomize_comms
        self.config = config or ACDConfig()
        self._scaler = AdaptiveCriticWAC(self.config)     # scaling and utility of the paper's controller
        self.h = step
        self.cache = cache or SystemCache()
        self.channels = GEN_CHANNELS + WIND_CHANNELS
        self.observation_space = spaces.Box(-5.0, 5.0, shape=(2 * N_X + int(frame_age),), dtype=np.float64)
        # float32, as Stable-Baselines3 advises: its policies act in float32
        self.action_space = spaces.Box(-1.0, 1.0, shape=(N_U,), dtype=np.float32)
        self._seed = seed
        self._episode = 0
        self.sim = None

    def _observe(self) -> np.ndarray:
        state = self.meas.state(self.sim.t)
        x = self._scaler.scale_x(state) if state is not None else np.zeros(N_X)
        obs = np.concatenate([x, self._x_prev])
        if self.frame_age:     # before the first frame arrives its age is unknown: the latency it will have
            age = state.age if state is not None else self.pmu.latency
            obs = np.concatenate([obs, [min(age / AGE_SCALE, 5.0)]])
        self._x_prev = x
        self._state = state
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode: a random training disturbance, operating point and communication condition
        (``seed`` makes the draw repeatable); returns (observation, info)."""
        super().reset(seed=seed)
        if seed is not None:
            self._seed, self._episode = seed, 0
        dist = sample_disturbances(1, self._seed * 100003 + self._episode)[0]
        self._episode += 1
        system = self.cache.get(dist.wind, dist.load)
        self.sim = Simulator(system, step=self.h)
        self.sim.add(*dist.events())
        if self.randomize_comms:
            rng = np.random.default_rng([self._seed, self._episode])
            self.pmu = sample_comms(rng)
            self.supervisor = Supervisor(stale_after=TRAIN_STALE_AFTER, harm=None)
        else:
            self.pmu = self.nominal_pmu
            self.supervisor = Supervisor()
        self.meas = wide_area_measurements(system, self.pmu)
        self.base = {c: self.sim.get(c) for c in self.channels}
        self._x_prev = np.zeros(N_X)
        self.meas.measure(0.0, self.sim.get)
        self.k = 0
        return self._observe(), {"disturbance": dist}

    def step(self, action):
        """One PMU frame: ``action`` in [-1, 1] per channel (scaled by u_max, passed through the supervisor);
        returns (observation, reward = minus the critic's utility, terminated, truncated, info)."""
        a = np.clip(np.asarray(action, dtype=float).reshape(N_U), -1.0, 1.0) * self._scaler.mask
        u = self.supervisor.filter(self.sim.t, self.channels, a * self.config.u_max, self._state)
        for c, v in zip(self.channels, u):
            self.sim.set(c, self.base[c] + v)
        xs = self._x_prev
        reward = -self._scaler.utility(xs, u / self.config.u_max)
        self.k += 1
        t_next = self.k * self.pmu.period
        try:
            self.sim.advance(t_next)
        except SimulationDiverged as exc:
            obs = np.concatenate([xs, xs] + ([[min(self._state.age / AGE_SCALE, 5.0) if self._state is not None
                                                else 0.0]] if self.frame_age else []))
            return obs, reward - 100.0, True, False, {"lost_stability": str(exc)}
        self.meas.measure(t_next, self.sim.get)
        obs = self._observe()
        truncated = t_next >= self.t_end - 1e-9
        return obs, float(reward), False, truncated, {"t": t_next}


def make_env(**kwargs) -> WideAreaDampingEnv:
    return WideAreaDampingEnv(**kwargs)



#: ``gymnasium.make(ENV_ID, **kwargs)`` once this module is imported (kwargs as for the class)
ENV_ID = "wadc/WideAreaDamping-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="wadc.control.gym_env:WideAreaDampingEnv")
