"""Pre-training the adaptive critic over randomised disturbances (shared/reference/adaptive_critic.md,
"Training schedule used in this literature").

Disturbances are drawn from a seeded generator and never include the paper's two test scenarios:
faults at buses other than 13 (and not a Vref pulse on G2), with random duration and impedance;
exciter reference pulses on G1, G3 or G4; wind speed and load level varied per episode.

Schedule:
1. identify: episodes under persistently exciting random inputs (PRBS on every channel); the identifier
   is fitted offline (Adam, mini-batches) and checked on held-out episodes;
2. warm-start: the action network imitates the energy-based law (:class:`~wadc.control.acd.TeacherLaw`)
   and the critic is fitted to its cost-to-go (fitted value iteration on the recorded transitions);
3. adapt: episodes with the controller in the loop, learning online every frame (HDP or DHP), with
   decaying exploration; the weights kept are those that do best on a separate validation set (the warm
   start is a candidate too), so adaptation can only help on it;
4. evaluate: mean episode cost (the utility of eq. 19 summed over frames) on held-out disturbances.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from wadc.case.loader import case_from_dict, load_case
from wadc.control.acd import GEN_CHANNELS, MLP, N_U, N_X, WIND_CHANNELS, ACDConfig, AdaptiveCriticWAC, TeacherLaw
from wadc.control.loop import EpisodeLog, run_closed_loop
from wadc.measurements.pmu import PMUConfig, WideAreaState
from wadc.sim.events import BusFault, InputPulse
from wadc.errors import SimulationDiverged
from wadc.sim.simulator import Simulator
from wadc.sim.system import System, build_system

TRAIN_FAULT_BUSES = (5, 6, 7, 8, 10, 11, 12)      # bus 13 is the test scenario's
TRAIN_PULSE_GENS = ("G1", "G3", "G4")             # G2's pulse is the test scenario's


@dataclass(frozen=True)
class Disturbance:
    kind: str                 # "fault" or "pulse"
    target: str               # bus id or generator id
    t0: float
    duration: float
    size: float               # fault reactance (pu) or pulse height (pu)
    wind: float               # m/s
    load: float               # load scale

    def events(self):
        if self.kind == "fault":
            return [BusFault(int(self.target), self.t0, self.t0 + self.duration, 0.0, self.size)]
        return [InputPulse(f"{self.target}.exc.vref", self.size, self.t0, self.duration)]


def sample_disturbances(n: int, seed: int) -> list[Disturbance]:
    rng = np.random.default_rng(seed)
    winds = (10.5, 12.0)
    loads = (0.97, 1.0, 1.03)
    out = []
    for _ in range(n):
        wind = float(rng.choice(winds))
        load = float(rng.choice(loads))
        if rng.random() < 0.6:
            out.append(Disturbance("fault", str(int(rng.choice(TRAIN_FAULT_BUSES))), 1.0,
                                   float(rng.uniform(0.05, 0.15)), float(10 ** rng.uniform(-3, -1.3)), wind, load))
        else:
            out.append(Disturbance("pulse", str(rng.choice(TRAIN_PULSE_GENS)), 1.0, float(rng.uniform(0.1, 0.3)),
                                   float(rng.choice([-1, 1]) * rng.uniform(0.1, 0.3)), wind, load))
    return out


class SystemCache:
    """kundur-wind built once per (wind speed, load level, variant)."""

    def __init__(self, case_name: str = "kundur-wind"):
        self.case_name = case_name
        self._raw = {}
        self._systems: dict[tuple, System] = {}

    def get(self, wind: float, load: float, variant: str | None = None) -> System:
        key = (wind, load, variant)
        if key not in self._systems:
            if variant not in self._raw:
                self._raw[variant] = load_case(self.case_name, variant=variant).model_dump(
                    by_alias=True, exclude={"source", "variant"})
            raw = copy.deepcopy(self._raw[variant])
            for ld in raw["load"]:          # load level, with the dispatch following it
                ld["p_mw"] *= load
                ld["q_mvar"] *= load
            for g in raw["generator"]:
                g["p_mw"] *= load
            for f in raw["wind_farm"]:
                f["wind_speed"] = wind
            self._systems[key] = build_system(case_from_dict(raw, f"{self.case_name} (wind {wind}, load {load})"))
        return self._systems[key]


def run_episode(system: System, disturbance: Disturbance, controller, t_end: float = 8.0,
                pmu: PMUConfig | None = None, step: float = 1 / 240) -> tuple[Simulator, EpisodeLog]:
    sim = Simulator(system, step=step)
    sim.add(*disturbance.events())
    log = run_closed_loop(sim, controller, t_end, pmu=pmu or PMUConfig(latency=0.05))
    return sim, log


def _episodes(cache, disturbances, make_controller, t_end, pmu, skipped: list):
    """Run episodes, leaving out (and noting) those that lose stability: they teach nothing to a damper."""
    for k, d in enumerate(disturbances):
        try:
            yield k, d, run_episode(cache.get(d.wind, d.load), d, make_controller(k), t_end, pmu)[1]
        except SimulationDiverged as exc:
            skipped.append(f"{d}: {exc}")


def episode_cost(log: EpisodeLog, config: ACDConfig) -> float:
    """The utility of eq. 19 summed over the frames of an episode (scaled units, as the controller sees them)."""
    ref = AdaptiveCriticWAC(config)
    X = np.nan_to_num(log.x[:, :N_X])
    U = np.zeros((len(log.t), N_U))
    for j, c in enumerate(log.channels):
        k = (GEN_CHANNELS + WIND_CHANNELS).index(c)
        U[:, k] = log.u_applied[:, j]
    total = 0.0
    for x, u in zip(X, U):
        xs = np.clip(x * ref.x_scale, -5, 5)
        total += ref.utility(xs, u / config.u_max)
    return total


class PRBSController:
    """Persistently exciting random steps on every channel (for identification)."""

    def __init__(self, amplitude: float = 0.05, hold: float = 0.25, seed: int = 0, wind: bool = True):
        self.channels = GEN_CHANNELS + WIND_CHANNELS
        self.amplitude, self.hold = amplitude, hold
        self.rng = np.random.default_rng(seed)
        self.wind = wind
        self.reset()

    def reset(self) -> None:
        self.next_change = -1.0
        self.u = np.zeros(N_U)

    def act(self, state: WideAreaState) -> np.ndarray:
        if state.t >= self.next_change:
            self.u = self.amplitude * self.rng.choice([-1.0, 0.0, 1.0], N_U)
            if not self.wind:
                self.u[4:] = 0.0
            self.next_change = state.t + self.hold
        return self.u


def transitions(log: EpisodeLog, ctrl: AdaptiveCriticWAC):
    """Scaled (x_t, x_{t-1}, u_t, u_{t-1}, x_{t+1}) rows of an episode, frames with data only."""
    X = np.clip(log.x[:, :N_X] * ctrl.x_scale, -5, 5)
    U = np.zeros((len(log.t), N_U))
    for j, c in enumerate(log.channels):
        U[:, (GEN_CHANNELS + WIND_CHANNELS).index(c)] = log.u_applied[:, j] / ctrl.config.u_max
    ok = np.all(np.isfinite(X), axis=1)
    rows = [k for k in range(1, len(X) - 1) if ok[k - 1] and ok[k] and ok[k + 1]]
    k = np.array(rows, dtype=int)
    return X[k], X[k - 1], U[k], U[k - 1], X[k + 1]


def _adam_fit(net: MLP, inputs: np.ndarray, targets: np.ndarray, epochs: int, lr: float, seed: int,
              out_fn: str = "linear", batch: int = 256) -> float:
    """Mean-squared fit of a network on a data set (batched), Adam; returns the final training MSE."""
    rng = np.random.default_rng(seed)
    params = ("W1", "b1", "W2", "b2")
    m = {k: np.zeros_like(getattr(net, k)) for k in params}
    v = {k: np.zeros_like(getattr(net, k)) for k in params}
    t = 0
    n = inputs.shape[0]
    for _ in range(epochs):
        order = rng.permutation(n)
        for start in range(0, n, batch):
            idx = order[start:start + batch]
            Xb, Tb = inputs[idx], targets[idx]
            H = np.tanh(Xb @ net.W1.T + net.b1)
            Y = H @ net.W2.T + net.b2
            out = np.tanh(Y) if out_fn == "tanh" else Y
            dY = 2 * (out - Tb) / len(idx)
            if out_fn == "tanh":
                dY = dY * (1 - out ** 2)
            dA = (dY @ net.W2) * (1 - H ** 2)
            grads = {"W2": dY.T @ H, "b2": dY.sum(0), "W1": dA.T @ Xb, "b1": dA.sum(0)}
            t += 1
            for k in params:
                m[k] = 0.9 * m[k] + 0.1 * grads[k]
                v[k] = 0.999 * v[k] + 0.001 * grads[k] ** 2
                mh = m[k] / (1 - 0.9 ** t)
                vh = v[k] / (1 - 0.999 ** t)
                getattr(net, k)[...] -= lr * mh / (np.sqrt(vh) + 1e-8)
    H = np.tanh(inputs @ net.W1.T + net.b1)
    Y = H @ net.W2.T + net.b2
    out = np.tanh(Y) if out_fn == "tanh" else Y
    return float(np.mean((out - targets) ** 2))


@dataclass
class TrainingReport:
    identifier_mse_train: float = math.nan
    identifier_rmse_heldout: float = math.nan
    persistence_rmse_heldout: float = math.nan   # predicting x(t+1) = x(t), for scale
    cost_untrained: float = math.nan
    cost_teacher: float = math.nan
    cost_trained: float = math.nan
    episodes: int = 0
    kept_after_episode: int = 0                   # 0: the warm start beat every adapted snapshot
    validation: list[float] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    history: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _explore(ctrl: AdaptiveCriticWAC, k: int, n: int) -> AdaptiveCriticWAC:
    ctrl.exploration = 0.1 * (1 - k / max(1, n))
    return ctrl


def train(config: ACDConfig | None = None, n_identify: int = 16, n_adapt: int = 24, n_eval: int = 8,
          seed: int = 0, t_end: float = 8.0, progress: Callable[[str, int, int], None] | None = None,
          cache: SystemCache | None = None, n_val: int = 3,
          validate_every: int = 10) -> tuple[AdaptiveCriticWAC, TrainingReport]:
    """Pre-train an adaptive critic; reproducible from ``seed``."""
    config = config or ACDConfig(seed=seed)
    cache = cache or SystemCache()
    report = TrainingReport()
    ctrl = AdaptiveCriticWAC(config)
    untrained = copy.deepcopy(ctrl)
    pmu = PMUConfig(latency=0.05, seed=seed)
    note = progress or (lambda stage, k, n: None)

    # 1. identification under PRBS excitation
    data = []
    dist = sample_disturbances(n_identify + n_eval + n_adapt + n_eval, seed)
    d_id, d_id_eval = dist[:n_identify], dist[n_identify:n_identify + n_eval]
    d_adapt, d_eval = dist[n_identify + n_eval:n_identify + n_eval + n_adapt], dist[-n_eval:]
    d_val = sample_disturbances(n_val, seed + 7919)
    for k, d, log in _episodes(cache, d_id + d_id_eval, lambda k: PRBSController(seed=seed + k, wind=config.wind),
                               t_end, pmu, report.skipped):
        data.append((k < n_identify, transitions(log, ctrl)))
        note("identify", k + 1, len(d_id) + len(d_id_eval))
    train_sets = [rows for is_train, rows in data if is_train]
    eval_sets = [rows for is_train, rows in data if not is_train]
    train_rows = [np.concatenate(c) for c in zip(*train_sets)]
    eval_rows = [np.concatenate(c) for c in zip(*eval_sets)]
    x, xp, u, up, x1 = train_rows
    Z = np.hstack([x, xp, u, up])
    report.identifier_mse_train = _adam_fit(ctrl.identifier, Z, x1 - x, epochs=60, lr=3e-3, seed=seed)
    ex, exp_, eu, eup, ex1 = eval_rows
    pred = ex + (np.tanh(np.hstack([ex, exp_, eu, eup]) @ ctrl.identifier.W1.T + ctrl.identifier.b1)
                 @ ctrl.identifier.W2.T + ctrl.identifier.b2)
    report.identifier_rmse_heldout = float(np.sqrt(np.mean((pred - ex1) ** 2)))
    report.persistence_rmse_heldout = float(np.sqrt(np.mean((ex - ex1) ** 2)))

    # 2. warm start: imitate the energy-based law, fit the critic to its cost-to-go
    teacher = TeacherLaw(wind=config.wind)
    S = np.hstack([x, xp])
    state_like = x / ctrl.x_scale
    U_t = np.array([teacher.law(r[:4], r[4:6]) for r in state_like]) / config.u_max
    _adam_fit(ctrl.action, S, np.clip(U_t, -0.99, 0.99) * ctrl.mask, epochs=80, lr=3e-3, seed=seed + 1, out_fn="tanh")
    if config.mode == "hdp":
        S1 = np.hstack([x1, x])
        us = np.array([ctrl.policy(row)[0] for row in S])
        c = np.array([ctrl.utility(a, b) for a, b in zip(x, us)])
        for sweep in range(8):     # fitted value iteration: J <- c + gamma J(next)
            J1 = (np.tanh(S1 @ ctrl.critic.W1.T + ctrl.critic.b1) @ ctrl.critic.W2.T + ctrl.critic.b2).sum(1)
            target = np.repeat(((c + config.gamma * J1) / N_U)[:, None], N_U, axis=1)
            _adam_fit(ctrl.critic, S, target, epochs=5, lr=3e-3, seed=seed + 2 + sweep)

    # 3. adapt online with the controller in the loop; keep the weights that do best on a validation
    #    set (the warm start included), checked every `validate_every` episodes
    def validation_cost():
        ctrl.learning, ctrl.exploration = False, 0.0
        costs = [episode_cost(log, config) for _, _, log in _episodes(cache, d_val, lambda k: ctrl, t_end, pmu, [])]
        ctrl.learning = True
        return float(np.mean(costs)) if costs else math.inf
    best = (validation_cost(), copy.deepcopy(ctrl.state_dict()), 0)
    report.validation.append(best[0])
    ctrl.learning = True
    for k, d, log in _episodes(cache, d_adapt, lambda k: _explore(ctrl, k, len(d_adapt)), t_end, pmu,
                               report.skipped):
        report.history.append(episode_cost(log, config))
        note("adapt", k + 1, len(d_adapt))
        if (k + 1) % validate_every == 0 or k + 1 == len(d_adapt):
            v = validation_cost()
            report.validation.append(v)
            if v < best[0]:
                best = (v, copy.deepcopy(ctrl.state_dict()), k + 1)
    for name, arr in best[1].items():
        ctrl.state_dict()[name][...] = arr
    report.kept_after_episode = best[2]
    ctrl.exploration = 0.0
    report.episodes = len(report.history)

    # 4. held-out evaluation (learning off, so every controller is judged on the same footing)
    def mean_cost(c):
        saved = getattr(c, "learning", None)
        if saved is not None:
            c.learning = False
        costs = [episode_cost(log, config) for _, _, log in _episodes(cache, d_eval, lambda k: c, t_end, pmu, [])]
        if saved is not None:
            c.learning = saved
        return float(np.mean(costs)) if costs else math.nan
    untrained.learning = False
    report.cost_untrained = mean_cost(untrained)
    report.cost_teacher = mean_cost(teacher)
    report.cost_trained = mean_cost(ctrl)
    note("evaluate", 1, 1)
    ctrl.learning = config.learn_online
    return ctrl, report
