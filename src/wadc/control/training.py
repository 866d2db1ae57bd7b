"""Pre-training the adaptive critic over randomised disturbances and communication (docs/control.md).

Disturbances are drawn from a seeded generator and never include the paper's two test scenarios:
faults at buses other than 13 (and not a Vref pulse on G2), with random duration and impedance;
exciter reference pulses on G1, G3 or G4; wind speed and load level varied per episode. Every episode
also draws its communication: latency 0-550 ms (``train(max_latency=...)``; 0-300 ms until session 14),
jitter 0-20 ms, frame loss 0-20 % (:func:`sample_comms`).

Schedule (:func:`train`):

1. identify: episodes under persistently exciting random inputs (PRBS on every channel); the identifier
   is fitted offline (Adam, mini-batches) on the controller's information states and checked on held-out
   episodes against persistence;
2. initialise the action network: ``"scratch"`` (random weights, no imitation), ``"teacher"`` (imitation
   of the energy-based proportional law :class:`~wadc.control.acd.TeacherLaw`) or ``"lqg"`` (imitation of
   the LQG baseline designed at the decision rate, :class:`HeldLQG`, along ``n_imitate`` episodes it drives,
   then ``dagger`` rounds in which the imitation acts and the LQG labels; an option: it did not help,
   docs/critic-experiments.md "Session 6") or ``"zero"`` (the output layer at zero: with a ``prior`` controller in the loop,
   :attr:`~wadc.control.acd.AdaptiveCriticWAC.prior`, the critic starts as the prior and learns a correction
   on it; an option: on the LQG it learnt nothing that counts, docs/critic-experiments.md "Session 9");
3. critic iterations (approximate policy iteration, batched): run episodes with the current action network
   in the loop (exploration noise, random communication); refit the identifier on everything seen; fit the
   critic to the current policy's cost-to-go (HDP: TD(lambda) returns, the temporal-difference critic with
   eligibility traces of the paper's ref. [7]; DHP: the costate recursion); step the action network
   down the rollout objective through the identifier and the critic. A step (of the action network and,
   when the policy acts on the state predicted to the present, of the identifier's refit) is accepted only
   if it lowers the cost on a separate validation set (a line search on it: the step is tried at the multiples
   ``step_scales`` and the cheapest one is the candidate; a rejected step is undone and the step size halved,
   ``reject_lr_factor``; a validation episode that diverges rejects the candidate, also with
   ``validation="relative"``); after every iteration the
   held-out cost of the current policy is recorded (the training curve);
4. report the held-out cost of the initial and the kept weights (learning off, same disturbances). If no
   step was accepted the kept action network is the initial one and the report says so (kept_iteration 0).

The critic learns on the stage cost with the channels' weight ``R_train`` (critic targets, action gradients,
the validation that accepts a step); the held-out yardstick stays on the objective's ``R``.
The yardstick (:func:`episode_cost`, :func:`heldout_cost` for any controller) is the controller's stage cost evaluated on the *simulator's* state
(true COI speeds and farm frequency; with ``q_potential`` > 0 also the potential part of the true energy
function, :func:`potential_cost`), not on the delayed frames, summed over the decisions. HDP's critic
targets carry the potential part too; DHP's costate targets cannot (it is not a function of s).

The episodes of a stage are independent: each is a self-contained :class:`EpisodeTask` (controller copy,
communication, exploration seed), run through ``mapper`` (serial here, or ``studies.runner.Runner.map`` on
Dask, passed in by the caller: this layer does not import the studies), so the weights do not depend on
where the episodes ran.
"""

from __future__ import annotations

import copy
import math
import numbers
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from wadc.case.loader import case_from_dict, load_case
from wadc.control.acd import AGE_SCALE, ACDConfig, ACDSpec, Adam, AdaptiveCriticWAC, AlignedIdentifier, MLP, TeacherLaw
from wadc.control.loop import EpisodeLog, NoWideArea, Supervisor, run_closed_loop
from wadc.errors import SimulationDiverged
from wadc.measurements.pmu import PMUConfig, WideAreaState
from wadc.sim.events import BusFault, InputPulse
from wadc.sim.results import Results
from wadc.sim.simulator import Simulator
from wadc.sim.system import System, build_system

TRAIN_FAULT_BUSES = (5, 6, 7, 8, 10, 11, 12)      # bus 13 is the test scenario's
TRAIN_PULSE_GENS = ("G1", "G3", "G4")             # G2's pulse is the test scenario's
TRAIN_STALE_AFTER = 1.0                           # s: the supervisor lets the controller act at every latency drawn
TRAIN_MAX_LATENCY = 0.55                          # s: training episodes' latency is drawn from 0 to this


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


def sample_disturbances(n: int, seed: int, buses: tuple[int, ...] = TRAIN_FAULT_BUSES,
                        gens: tuple[str, ...] = TRAIN_PULSE_GENS) -> list[Disturbance]:
    rng = np.random.default_rng(seed)
    winds = (10.5, 12.0)
    loads = (0.97, 1.0, 1.03)
    out = []
    for _ in range(n):
        wind = float(rng.choice(winds))
        load = float(rng.choice(loads))
        if rng.random() < 0.6:
            out.append(Disturbance("fault", str(int(rng.choice(buses))), 1.0,
                                   float(rng.uniform(0.05, 0.15)), float(10 ** rng.uniform(-3, -1.3)), wind, load))
        else:
            out.append(Disturbance("pulse", str(rng.choice(gens)), 1.0, float(rng.uniform(0.1, 0.3)),
                                   float(rng.choice([-1, 1]) * rng.uniform(0.1, 0.3)), wind, load))
    return out


def sample_comms(rng: np.random.Generator, max_latency: float = TRAIN_MAX_LATENCY) -> PMUConfig:
    """Randomised communication for one training episode (60 frames/s)."""
    return PMUConfig(rate=60.0, latency=float(rng.uniform(0.0, max_latency)), jitter=float(rng.uniform(0.0, 0.02)),
                     loss=float(rng.choice([0.0, 0.0, 0.05, 0.1, 0.2])), seed=int(rng.integers(1 << 31)))


class SystemCache:
    """A case built once per (wind speed, load level, variant); ``variant`` pins the default one. Pickles as
    its description only (a Dask worker rebuilds the systems it needs)."""

    def __init__(self, case_name: str = "kundur-wind", variant: str | None = None):
        self.case_name = case_name
        self.variant = variant
        self._raw = {}
        self._systems: dict[tuple, System] = {}

    def __getstate__(self) -> dict:
        return {"case_name": self.case_name, "variant": self.variant}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["case_name"], state["variant"])
        self.unpickled = True

    def get(self, wind: float, load: float, variant: str | None = None) -> System:
        variant = variant or self.variant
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
            for f in raw.get("wind_farm") or []:
                f["wind_speed"] = wind
            self._systems[key] = build_system(case_from_dict(raw, f"{self.case_name} (wind {wind}, load {load})"))
        return self._systems[key]


_PROCESS_CACHES: dict[tuple, SystemCache] = {}


def _process_cache(cache: SystemCache) -> SystemCache:
    """A cache that arrived pickled (on a worker, empty) is replaced by this process's one of the same case,
    so that systems are built once per worker, not once per stage."""
    if not getattr(cache, "unpickled", False):
        return cache
    return _PROCESS_CACHES.setdefault((cache.case_name, cache.variant), cache)


def run_episode(system: System, disturbance: Disturbance, controller, t_end: float = 8.0,
                pmu: PMUConfig | None = None, step: float = 1 / 240,
                supervisor: Supervisor | None = None) -> tuple[Simulator, EpisodeLog]:
    sim = Simulator(system, step=step)
    sim.add(*disturbance.events())
    log = run_closed_loop(sim, controller, t_end, pmu=pmu or PMUConfig(latency=0.05),
                          supervisor=supervisor or Supervisor())
    return sim, log


def energy_scale(ctrl: AdaptiveCriticWAC, base_mva: float) -> float:
    """Cost units per unit of energy (pu on the system base x s): the stage cost's kinetic term
    sum_i (M_i / mean M) (omega~_i / s_w)^2 is this factor times KE = 1/2 sum_i M_i omega~_i^2."""
    return 2.0 * base_mva / (float(np.mean(ctrl.spec.inertia)) * ctrl.config.speed_scale ** 2)


def _results(run: Simulator | Results) -> Results:
    return run.results() if isinstance(run, Simulator) else run


def potential_cost(sim: Simulator | Results, ctrl: AdaptiveCriticWAC, t: np.ndarray) -> np.ndarray:
    """q_potential x the true energy function minus its kinetic part (potential, field and farm terms of
    :mod:`wadc.analysis.energy`) at the instants t, in cost units and clipped at 0 (the stage cost stays
    >= 0 where the lossy path terms dip below the equilibrium's value). Zeros when q_potential = 0."""
    q = ctrl.config.q_potential
    if q == 0:
        return np.zeros(len(t))
    from wadc.analysis.energy import energy_from_results
    res = _results(sim)
    tr = energy_from_results(res)
    keep = np.concatenate([[True], np.diff(tr.t) > 0])
    pot = (tr.potential + tr.field + tr.wind)[keep]
    return q * energy_scale(ctrl, res.system.base_mva) * np.maximum(np.interp(t, tr.t[keep], pot), 0.0)


def episode_cost(sim: Simulator | Results, log: EpisodeLog, ctrl: AdaptiveCriticWAC, learn: bool = False) -> float:
    """The stage cost on the simulator's true state (COI speeds, farm frequency; the potential part of the
    true energy function when ``q_potential`` > 0) and the applied signals, integrated over the episode
    (summed over the decision instants times the decision interval). ``sim``: the simulator or its results."""
    res = _results(sim)
    spec, cfg = ctrl.spec, ctrl.config
    td = log.t[::cfg.decide_every]
    keep = np.concatenate([[True], np.diff(res.t) > 0])
    t = res.t[keep]
    w = np.array([np.interp(td, t, res[f"{m}.omega"][keep]) for m in spec.machines])
    M = np.asarray(spec.inertia)
    coi = M @ w / M.sum()
    x = [w - coi]
    for f in spec.farms:
        x.append(np.interp(td, t, res[f"{f}.f"][keep]) - coi)
        x.append(np.zeros_like(td))                      # Edot/E carries no energy weight
    X = np.vstack(x).T * ctrl.x_scale[:ctrl.n_measured]
    U = np.zeros((len(td), ctrl.n_u))
    for j, c in enumerate(log.channels):
        U[:, ctrl.channels.index(c)] = log.u_applied[::cfg.decide_every, j] / cfg.u_max
    # per second of the episode (sum x decision interval), so that decision rates compare
    period = float(log.t[1] - log.t[0]) if len(log.t) > 1 else 1.0
    c = ctrl.utility(X, U, learn=learn) + potential_cost(sim, ctrl, td)
    return float(np.sum(c) * period * cfg.decide_every)


class PRBSController:
    """Persistently exciting random steps on every channel (for identification)."""

    def __init__(self, channels: list[str], amplitude: float = 0.05, hold: float = 0.25, seed: int = 0):
        self.channels = list(channels)
        self.amplitude, self.hold = amplitude, hold
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.next_change = -1.0
        self.u = np.zeros(len(self.channels))

    def act(self, state: WideAreaState) -> np.ndarray:
        if state.t >= self.next_change:
            self.u = self.amplitude * self.rng.choice([-1.0, 0.0, 1.0], len(self.channels))
            self.next_change = state.t + self.hold
        return self.u


class HeldLQG:
    """The LQG baseline (:mod:`wadc.control.lqr`) deciding only at the critic's decision instants, its
    output held in between as the critic's is: the behaviour law of the LQG warm start. Its memory of the
    inputs applied gets the held values of the frames it was not called on (the LQG predicts over the
    latency with them)."""

    def __init__(self, design):
        from wadc.control.lqr import LQGController
        self.inner = LQGController(design)
        self.channels = list(self.inner.channels)
        self.reset()

    def reset(self) -> None:
        self.inner.reset()
        self.k: int | None = None
        self.u = np.zeros(len(self.inner.channels))

    def act(self, state: WideAreaState) -> np.ndarray:
        k = int(round(state.t / self.inner.design.T))
        if self.k is not None:
            for j in range(self.k + 1, k):
                self.inner.u_hist[j] = self.u
        self.u = self.inner.act(state)
        self.k = k
        return self.u

    def applied(self, u: np.ndarray) -> None:
        """What the plant got at the last decision when this law only labels (DAgger): its memory holds that."""
        self.u = np.asarray(u, dtype=float).copy()
        self.inner.u_hist[self.k] = self.u


def episodes_to_rows(record: list) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per episode: (S, U, S1, t) of consecutive decisions from a controller's record (t: decision times)."""
    out, cur = [], []
    for item in record + [None]:
        if item is None:
            if len(cur) > 2:
                S = np.array([s for s, _, _ in cur])
                U = np.array([u for _, u, _ in cur])
                t = np.array([tk for _, _, tk in cur])
                out.append((S[:-1], U[:-1], S[1:], t[:-1]))
            cur = []
        else:
            cur.append(item)
    return out


def identifier_windows(rows: list, H: int, nx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Windows of H consecutive decisions from every decision of every episode (rows as
    :func:`episodes_to_rows` gives them, one tuple per episode: a window never crosses an episode's boundary):
    (S0, U, X, M) as :meth:`AdaptiveCriticWAC.identifier_rollout` takes them; the steps of a window that run
    past its episode's last frame are masked (M = 0), so every decision starts one and H = 1 gives the
    one-step rows."""
    out = []
    j = np.arange(H)
    for S, U, S1, *_ in rows:
        n = len(S)
        X = np.concatenate([S[:, :nx], S1[-1:, :nx], np.zeros((H, nx))])       # X[m]: the frame at decision m
        Up = np.concatenate([U, np.zeros((H, U.shape[1]))])
        idx = np.arange(n)[:, None] + j[None, :]
        out.append((S, Up[idx], X[idx + 1], (idx + 1 <= n).astype(float)))
    return tuple(np.concatenate(c) for c in zip(*out))


def kstep_rmse(ctrl: AdaptiveCriticWAC, rows: list, H: int = 8) -> tuple[list[float], list[float]]:
    """RMSE (scaled x) of the identifier's k-step prediction, k = 1..H, rolled with the recorded actions
    (as :meth:`AdaptiveCriticWAC.predict_present` rolls it, with ``shift``), against persistence (x held at
    the window's start), over every window of ``rows`` that reaches step k."""
    nx = ctrl.n_x
    S0, U, X, M = identifier_windows(rows, H, nx)
    model, persist, r = [], [], S0
    for k in range(H):
        xhat = ctrl.predict(r, U[:, k])[0]
        ok = M[:, k] > 0
        model.append(float(np.sqrt(np.mean((xhat[ok] - X[ok, k]) ** 2))))
        persist.append(float(np.sqrt(np.mean((S0[ok, :nx] - X[ok, k]) ** 2))))
        r = ctrl.shift(r, xhat, U[:, k])
    return model, persist


def fit_identifier_rollout(ctrl: AdaptiveCriticWAC, windows: tuple, epochs: int, seed: int, opt: Adam,
                           batch: int = 256) -> float:
    """Adam on the identifier's multi-step loss (:meth:`AdaptiveCriticWAC.identifier_rollout`) over
    mini-batches of windows; returns the final loss on all of them."""
    rng = np.random.default_rng(seed)
    S0, U, X, M = windows
    n = len(S0)
    for _ in range(epochs):
        order = rng.permutation(n)
        for start in range(0, n, batch):
            idx = order[start:start + batch]
            opt.step(ctrl.identifier_rollout(S0[idx], U[idx], X[idx], M[idx])[1])
    return ctrl.identifier_rollout(S0, U, X, M, grads=False)[0]


def fit(net: MLP, inputs: np.ndarray, targets: np.ndarray, epochs: int, lr: float, seed: int,
        out_fn: str = "linear", batch: int = 256, opt: Adam | None = None,
        weights: np.ndarray | None = None) -> float:
    """Mean-squared fit of a network on a data set (mini-batches, Adam); returns the final training MSE.
    ``weights``: one per row, each mini-batch's squared error weighted by them (normalised to their sum in the
    batch); None: every row alike."""
    rng = np.random.default_rng(seed)
    opt = opt or Adam(net, lr)
    n = inputs.shape[0]
    for _ in range(epochs):
        order = rng.permutation(n)
        for start in range(0, n, batch):
            idx = order[start:start + batch]
            Y, H = net.forward(inputs[idx])
            out = np.tanh(Y) if out_fn == "tanh" else Y
            if weights is None:
                dY = 2 * (out - targets[idx]) / len(idx)
            else:
                w = weights[idx, None]
                dY = 2 * w * (out - targets[idx]) / max(float(w.sum()), 1e-300)
            if out_fn == "tanh":
                dY = dY * (1 - out ** 2)
            opt.step(net.param_grads(inputs[idx], H, dY))
    Y, _ = net.forward(inputs)
    out = np.tanh(Y) if out_fn == "tanh" else Y
    return float(np.mean((out - targets) ** 2))


def lambda_returns(ctrl: AdaptiveCriticWAC, S, U, S1, extra, lam: float) -> np.ndarray:
    """TD(lambda) targets along one episode: G_k = c_k + gamma [(1 - lam) J(s_{k+1}) + lam G_{k+1}];
    c_k = the stage cost of (x_k, u_k) plus ``extra`` (the potential part from the true state)."""
    g = ctrl.config.gamma
    c = ctrl.utility(S[:, :ctrl.n_x], U, learn=True) + extra
    J1 = ctrl.J(S1)[0]
    G = np.empty(len(c))
    nxt = J1[-1]
    for k in range(len(c) - 1, -1, -1):
        nxt = c[k] + g * ((1 - lam) * J1[k] + lam * nxt)
        G[k] = nxt
    return G


@dataclass
class EpisodeTask:
    """One pre-training episode, self-contained (picklable: it may run on another process)."""

    disturbance: Disturbance
    controller: object                   # the controller that acts (a copy)
    pmu: PMUConfig
    t_end: float
    yardstick: AdaptiveCriticWAC | None = None   # set: the episode's cost under this controller's stage cost
    record: bool = False                 # return the decisions' rows (the controller must be the critic)
    exploration: float = 0.0
    explore_seed: int = 0
    behaviour: object = None             # a law that drives the plant while the critic records
    labels: bool = False                 # the behaviour only labels the states the critic's policy visits
    learn_cost: bool = False             # the cost with the yardstick's learning weight R_learn (validation)
    schedule: object = None              # a LatencySchedule the supervisor applies (control/certify.py); None: none


@dataclass
class EpisodeResult:
    rows: list = field(default_factory=list)
    cost: float = math.nan
    skipped: str | None = None           # why the episode did not complete (diverged)


def run_episode_task(task: EpisodeTask, cache: SystemCache) -> EpisodeResult:
    """Run one :class:`EpisodeTask` (module level, so that a Dask worker can); learning off. The controller
    acts at every latency drawn and is judged (and recorded) without the harm detector."""
    ctrl, d = task.controller, task.disturbance
    cache = _process_cache(cache)
    if isinstance(ctrl, AdaptiveCriticWAC):
        ctrl.learning, ctrl.exploration = False, task.exploration
        ctrl.rng = np.random.default_rng(task.explore_seed)
        ctrl.behaviour = task.behaviour
        ctrl.behaviour_labels = task.labels
        ctrl.record = [] if task.record else None
    sup = Supervisor(stale_after=TRAIN_STALE_AFTER, harm=None, schedule=task.schedule)
    try:
        sim, log = run_episode(cache.get(d.wind, d.load), d, ctrl, task.t_end, task.pmu, supervisor=sup)
    except SimulationDiverged as exc:
        return EpisodeResult(skipped=f"{d}: {exc}")
    out = EpisodeResult()
    if task.record:
        out.rows = [(S, U, S1, potential_cost(sim, ctrl, t)) for S, U, S1, t in episodes_to_rows(ctrl.record)]
    if task.yardstick is not None:
        out.cost = episode_cost(sim, log, task.yardstick, task.learn_cost)
    return out


def serial_map(fn: Callable, tasks, progress: Callable | None = None, context=None) -> list:
    """``[fn(task, context) for task in tasks]`` in this process (the signature of ``Runner.map``), each task
    with one BLAS thread as ``Runner.map`` runs them, so that a training gives the same numbers here and on
    workers."""
    from threadpoolctl import threadpool_limits
    out = []
    for k, task in enumerate(tasks):
        with threadpool_limits(limits=1):
            out.append(fn(task, context))
        if progress is not None:
            progress(k + 1, len(tasks), out[-1])
    return out


@dataclass
class TrainingReport:
    init: str = "teacher"
    mode: str = "hdp"
    identifier_mse_train: float = math.nan
    identifier_rmse_heldout: float = math.nan
    persistence_rmse_heldout: float = math.nan   # predicting x(t+1) = x(t), for scale
    # the kept identifier's k-step RMSE, k = 1..KSTEP_REPORT, on the held-out identification episodes
    # (:func:`kstep_rmse`), and persistence's
    identifier_rmse_kstep: list[float] = field(default_factory=list)
    persistence_rmse_kstep: list[float] = field(default_factory=list)
    heldout_cost_init: float = math.nan          # the initial weights (scratch or teacher imitation)
    heldout_cost_trained: float = math.nan       # the kept, critic-trained weights
    heldout_cost_teacher: float = math.nan       # the teacher law itself
    heldout_cost_none: float = math.nan          # no wide-area signal
    # the mean over the held-out episodes of the cost over local control alone's on the same episode: every
    # disturbance counts alike (the mean cost above is mostly its largest faults' on some seeds)
    heldout_ratio_init: float = math.nan
    heldout_ratio_trained: float = math.nan
    max_latency: float = TRAIN_MAX_LATENCY       # s: the training episodes' latency was drawn from 0 to this
    validation: str = "absolute"                 # what validation_cost is: a mean cost, or a mean ratio to local control
    validation_latencies: list[float] = field(default_factory=lambda: [0.05])   # s: its mean is over these
    actor_weighting: str = "uniform"             # the actor's batch: each decision alike, or each episode alike
    critic_ensemble: int = 1                     # critics whose largest estimate ends the actor's rollout
    critic_fit: str = "squared"                  # the critic's loss: squared error, or relative (critic_fit_weights)
    validation_schedule: bool = False            # the validation episodes ran under the step's latency schedule
    step_scales: list[float] = field(default_factory=lambda: [1.0])   # the line search's multiples of the actor step
    teacher_law: str = ""                        # the teacher's exciter signals: "area signals" or "own speeds"
    kept_iteration: int = 0                      # 1-based iteration whose weights were kept (0: none accepted)
    rejected: list[int] = field(default_factory=list)   # iterations whose action step was undone
    # per iteration: episodes, heldout_cost, validation_cost, accepted, actor_lr, step_scale (0: rejected),
    # step_validation (the validation cost at each multiple tried) and model_objective (the actor's objective,
    # the mean H-step rollout cost plus the critic's tail on the iteration's rows, before and after its step)
    curve: list[dict] = field(default_factory=list)
    episodes: int = 0
    skipped: list[str] = field(default_factory=list)
    # report only: the kept critic against the plant's realised returns on the held-out episodes at 50 ms
    # (critic_return_check; HDP only)
    critic_check: dict = field(default_factory=dict)
    # report only: the kept identifier's response to one-decision control pulses against the plant's
    # (identifier_response_check)
    identifier_check: dict = field(default_factory=dict)
    # report only (never used for selection): the held-out cost at longer latencies, on the first
    # LATENCY_EPISODES held-out disturbances, {"0.15": cost, "0.3": cost}; the costs above are at 50 ms
    heldout_cost_init_latency: dict[str, float] = field(default_factory=dict)
    heldout_cost_trained_latency: dict[str, float] = field(default_factory=dict)
    # the initial weights (after the warm start, before the critic iterations), for `wac-init`; not JSON
    initial: object = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "initial"}


KSTEP_REPORT = 8                   # decisions: the rollout's horizon (400 ms)
REPORT_LATENCIES = (0.15, 0.3)     # s: the held-out cost reported at these latencies besides 50 ms
LATENCY_EPISODES = 3               # held-out disturbances per latency (a few: report only)


# the pre-training budgets of `wadc train` / `wadc reproduce` (simulated seconds: pretraining_simulated_seconds)
BUDGETS = {"full": dict(n_identify=30, n_iter=10, episodes_per_iter=6, n_eval=10, n_val=6),
           "quick": dict(n_identify=4, n_iter=2, episodes_per_iter=3, n_eval=2, n_val=2, actor_steps=5)}


INITS = ("scratch", "teacher", "lqg", "zero")   # the action network's initialisation (TrainingReport.init)
LQG_OPERATING_POINT = (12.0, 1.0)       # (wind m/s, load scale) the LQG warm start's design is made at
HELDOUT_SEED_OFFSET = 104729     # the held-out disturbances of :func:`train` are sample(n_eval, seed + this)


def heldout_pmu(latency: float, seed: int) -> PMUConfig:
    """The held-out yardstick's communication: training's nominal PMU at 50 ms, otherwise a fixed latency
    with a seed of its own (``heldout_cost_*_latency``)."""
    return PMUConfig(latency=0.05, seed=seed) if latency == 0.05 else PMUConfig(latency=latency, seed=seed + 2_000_003)


def heldout_cost(controller, yardstick: AdaptiveCriticWAC, seed: int = 0, n_eval: int | None = None,
                 latency: float = 0.05,
                 t_end: float = 8.0, cache: SystemCache | None = None, mapper: Callable | None = None,
                 buses: tuple[int, ...] = TRAIN_FAULT_BUSES, gens: tuple[str, ...] = TRAIN_PULSE_GENS) -> float:
    """Mean episode cost of any controller (a critic, the teacher law, the LQG, ...) on :func:`train`'s
    held-out disturbances of ``seed`` (the first ``n_eval``), under ``yardstick``'s stage cost on the true
    state, learning off: at 50 ms this is training.json's ``heldout_cost_*``; other latencies use a
    fixed-latency PMU (as ``heldout_cost_*_latency``, on its LATENCY_EPISODES disturbances: ``n_eval`` None is
    10 at 50 ms, LATENCY_EPISODES otherwise, as the report). Lets a baseline be scored on the critic's own
    objective; an episode that diverges makes the cost infinite (dropping it would reward the controller that
    lost the hardest disturbance)."""
    cache = cache or SystemCache()
    if n_eval is None:
        n_eval = 10 if latency == 0.05 else LATENCY_EPISODES
    d_eval = sample_disturbances(n_eval, seed + HELDOUT_SEED_OFFSET, buses, gens)
    pmu = heldout_pmu(latency, seed)
    tasks = [EpisodeTask(d, copy.deepcopy(controller), pmu, t_end, yardstick=yardstick) for d in d_eval]
    results = list((mapper or serial_map)(run_episode_task, tasks, context=cache))
    if not results or any(r.skipped is not None for r in results):
        return math.inf
    return float(np.mean([r.cost for r in results]))


def _mean_completed(costs: np.ndarray) -> float:
    """The mean over the episodes that completed (finite cost); inf if none did."""
    done = costs[np.isfinite(costs)]
    return float(np.mean(done)) if done.size else math.inf


def _mean_ratio(costs: np.ndarray, local: np.ndarray) -> float:
    """The mean of costs / local over the episodes where both completed and local control's cost is positive
    (nan if there is none)."""
    ok = np.isfinite(costs) & np.isfinite(local) & (local > 0)
    return float(np.mean(costs[ok] / local[ok])) if ok.any() else math.nan


def row_weights(ctrl: AdaptiveCriticWAC, rows: list, floor: float = 1e-3) -> np.ndarray:
    """Per decision of ``rows`` (one tuple per episode, :func:`episodes_to_rows`): 1 / the mean learning stage
    cost of its episode (that cost floored at ``floor`` x the episodes' median, so a near-silent episode does not
    take the batch), normalised to a mean of 1 over all decisions."""
    nx = ctrl.n_x
    scale = np.array([float(np.mean(ctrl.utility(S[:, :nx], U, learn=True) + pot)) for S, U, _, pot in rows])
    scale = np.maximum(scale, floor * float(np.median(scale)))
    w = np.concatenate([np.full(len(r[0]), 1.0 / c) for r, c in zip(rows, scale)])
    return w / w.mean()


CRITIC_CHECK_TAIL = 60    # decisions at an episode's end left out of the critic check: gamma^60 = 0.16 of the return is cut off there
CRITIC_CHECK_AFTER = 40   # decisions (2 s) after which training's disturbances (at 1 s, at most 0.3 s long) and their first swing are over


def discounted_returns(c: np.ndarray, gamma: float) -> np.ndarray:
    """G_k = sum_{j >= 0} gamma^j c_{k+j} up to the end of the episode (no bootstrap)."""
    G = np.empty(len(c))
    acc = 0.0
    for k in range(len(c) - 1, -1, -1):
        acc = c[k] + gamma * acc
        G[k] = acc
    return G


def critic_return_check(ctrl: AdaptiveCriticWAC, rows: list) -> dict:
    """The HDP critic's J(s_k) against the return the plant realised from s_k (the learning stage cost,
    discounted, :func:`discounted_returns`) along episodes of the critic's own policy (``rows`` as
    :func:`run_episode_task` records them): R^2 over every decision and over those after CRITIC_CHECK_AFTER,
    and the means there. A critic the actor can trust has R^2 near 1; below 0 it is worse than a constant."""
    nx, g = ctrl.n_x, ctrl.config.gamma
    J, G, late = [], [], []
    for S, U, _, pot in rows:
        n = len(S) - CRITIC_CHECK_TAIL
        if n < 1:
            continue
        G.append(discounted_returns(ctrl.utility(S[:, :nx], U, learn=True) + pot, g)[:n])
        J.append(np.asarray(ctrl.J(S[:n])[0], dtype=float))
        late.append(np.arange(n) >= CRITIC_CHECK_AFTER)
    if not G:
        return {}
    J, G, late = np.concatenate(J), np.concatenate(G), np.concatenate(late)

    def r2(j, y):
        v = float(np.sum((y - y.mean()) ** 2))
        return float(1.0 - np.sum((j - y) ** 2) / v) if len(y) > 1 and v > 0 else math.nan
    return {"decisions": int(len(G)), "r2": r2(J, G), "r2_after": r2(J[late], G[late]) if late.any() else math.nan,
            "mean_return_after": float(G[late].mean()) if late.any() else math.nan,
            "mean_critic_after": float(J[late].mean()) if late.any() else math.nan}


# the identifier's response to a control pulse against the plant's (identifier_response_check): one decision on
# one channel, inside the exciters' linear range (at 0.05 pu their ceiling cuts the response to about a quarter of
# the linearised plant's), and the frames of 2 s after it
RESPONSE_CHECK_AMPLITUDE = 0.01   # pu
RESPONSE_CHECK_DECISIONS = 40
RESPONSE_CHECK_FAULT_BUS = 8     # the mid-transient case's fault, when training faults this bus (else its first)


def response_check_cases(fault_bus: int = RESPONSE_CHECK_FAULT_BUS) -> tuple:
    """(name, disturbance or None for the operating point at rest, time of the pulse in s, PMU latency in s) of
    :func:`identifier_response_check`: at rest at 50 and 250 ms, and 0.4 s after an 80 ms fault at ``fault_bus``."""
    return (("rest", None, 4.0, 0.05), ("rest, 250 ms", None, 4.0, 0.25),
            (f"0.4 s after a bus-{fault_bus} fault", Disturbance("fault", str(fault_bus), 1.0, 0.08, 0.01, 10.5, 1.0),
             1.5, 0.05))


class OneDecisionPulse:
    """A behaviour law: ``amplitude`` pu on channel ``channel`` at the first decision at or after ``t_pulse``, 0
    otherwise (channel None: 0 throughout, the reference run)."""

    def __init__(self, n_u: int, channel: int | None, amplitude: float, t_pulse: float):
        self.n_u, self.channel, self.amplitude, self.t_pulse = n_u, channel, amplitude, t_pulse
        self.done = False

    def reset(self) -> None:
        self.done = False

    def act(self, state: WideAreaState) -> np.ndarray:
        u = np.zeros(self.n_u)
        if self.channel is not None and not self.done and state.t >= self.t_pulse - 1e-9:
            u[self.channel], self.done = self.amplitude, True
        return u


def response_match(measured: np.ndarray, predicted: np.ndarray) -> tuple[float, float]:
    """(correlation, gain) of a predicted response against a measured one, over all their entries: the cosine
    of the two (1: the same shape, 0: unrelated, -1: the opposite) and the least-squares gain of the predicted on
    the measured (1: the same size)."""
    p, q = np.ravel(measured), np.ravel(predicted)
    pp, qq = float(p @ p), float(q @ q)
    if pp == 0.0:
        return math.nan, math.nan
    return (float(p @ q) / math.sqrt(pp * qq) if qq > 0 else 0.0), float(p @ q) / pp


def pulse_tasks(ctrl: AdaptiveCriticWAC, fault_bus: int = RESPONSE_CHECK_FAULT_BUS) -> list[EpisodeTask]:
    """The episodes :func:`identifier_response_check` compares: per case, the reference run and one run per
    channel with the pulse (the same disturbance and communication: the difference is the pulse's effect)."""
    tasks = []
    for _, d, t_pulse, latency in response_check_cases(fault_bus):
        d = d or Disturbance("pulse", ctrl.spec.machines[0], 1.0, 0.05, 0.0, 12.0, 1.0)    # a pulse of height 0
        pmu = PMUConfig(rate=ctrl.config.frame_rate, latency=latency, seed=1)
        t_end = t_pulse + (RESPONSE_CHECK_DECISIONS + 2) * ctrl.step_s
        for c in [None, *range(ctrl.n_u)]:
            tasks.append(EpisodeTask(d, copy.deepcopy(ctrl), pmu, t_end, record=True,
                                     behaviour=OneDecisionPulse(ctrl.n_u, c, RESPONSE_CHECK_AMPLITUDE, t_pulse)))
    return tasks


def identifier_response_check(ctrl: AdaptiveCriticWAC, results: list,
                              fault_bus: int = RESPONSE_CHECK_FAULT_BUS) -> dict:
    """The identifier's response to a one-decision pulse on each channel against the plant's: the plant's as the
    difference of the frames of two runs that differ only by the pulse (``results`` of :func:`pulse_tasks`' episodes
    in their order), the identifier's as the difference of two of its rollouts from the state at the pulse's
    decision, the pulse in one (the rollout the actor's gradient goes through). Per case and channel
    :func:`response_match` over the RESPONSE_CHECK_DECISIONS frames after it and every entry of x; an identifier
    that has not learnt what the actions do scores near 0 whatever its prediction error."""
    nx, nu, H = ctrl.n_x, ctrl.n_u, RESPONSE_CHECK_DECISIONS
    out, corrs, it = {}, [], iter(results)
    for name, *_ in response_check_cases(fault_bus):
        ref = next(it)
        case = {}
        for c in range(nu):
            res = next(it)
            if ref.skipped or res.skipped or not ref.rows or not res.rows:
                case[ctrl.channels[c]] = {"corr": math.nan, "gain": math.nan}
                continue
            (S0, _, _, _), (S1, U1, _, _) = ref.rows[0], res.rows[0]
            k = int(np.argmax(np.abs(U1[:, c])))
            m = min(H, len(S1) - k - 1, len(S0) - k - 1)
            measured = S1[k + 1:k + 1 + m, :nx] - S0[k + 1:k + 1 + m, :nx]
            r = np.stack([S0[k], S0[k]])
            u = np.zeros((2, nu))
            u[0, c] = U1[k, c]
            predicted = []
            for _ in range(m):
                xn = ctrl.predict(r, u)[0]
                predicted.append(xn[0] - xn[1])
                r, u = ctrl.shift(r, xn, u), np.zeros((2, nu))
            corr, gain = response_match(measured, np.array(predicted))
            case[ctrl.channels[c]] = {"corr": corr, "gain": gain}
            corrs.append(corr)
        out[name] = case
    finite = [c for c in corrs if math.isfinite(c)]
    return {"amplitude": RESPONSE_CHECK_AMPLITUDE, "decisions": H, "cases": out,
            "mean_corr": float(np.mean(finite)) if finite else math.nan}


CRITIC_FITS = ("squared", "relative")
CRITIC_FIT_FLOOR = 1.0      # the relative fit's weights 1 / (target + this)^2: about relative above it, squared below


def critic_fit_weights(target: np.ndarray) -> np.ndarray:
    """Per-row weights of the relative critic fit (``train(critic_fit="relative")``): 1 / (max(target, 0) +
    CRITIC_FIT_FLOOR)^2, so that a row's weighted squared error is about its relative error where the target is
    large and its squared error where it is small."""
    return 1.0 / (np.maximum(np.asarray(target, dtype=float), 0.0) + CRITIC_FIT_FLOOR) ** 2


def pretraining_simulated_seconds(n_identify: int = 16, n_iter: int = 10, episodes_per_iter: int = 6,
                                  n_val: int = 6, t_end: float = 8.0, n_imitate: int = 0, dagger: int = 0,
                                  step_scales: tuple = (1.0,), validation: str = "absolute",
                                  validation_latencies: tuple = (0.05,), **_ignored) -> float:
    """Simulated seconds :func:`train` uses to learn (identification, training episodes and the validation
    runs that accept or reject each step), not counting the held-out evaluations it reports; the budget a
    fair comparison (e.g. the SB3 baseline) should get. Other keyword arguments of :func:`train` are
    accepted and ignored, so ``pretraining_simulated_seconds(**budget)`` works on a training budget."""
    n_lat = len(tuple(validation_latencies))
    local = n_val if validation == "relative" else 0          # local control alone on the validation set, once
    return t_end * (n_identify + n_imitate * (1 + dagger) + (n_val + local) * n_lat
                    + n_iter * (episodes_per_iter + n_val * n_lat * len(tuple(step_scales))))


def _distinct_reals(values, positive: bool) -> tuple[float, ...] | None:
    """A non-empty tuple or list of distinct finite reals (> 0, or >= 0), as floats; None if it is not one."""
    vals = tuple(values) if isinstance(values, (tuple, list)) else ()
    ok = vals and all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                      and (v > 0 if positive else v >= 0) for v in vals)
    if not ok or len({f"{float(v):g}" for v in vals}) < len(vals):
        return None
    return tuple(float(v) for v in vals)


def train(config: ACDConfig | None = None, init: str = "teacher", n_identify: int = 16, n_iter: int = 10,
          episodes_per_iter: int = 6, n_eval: int = 8, n_val: int = 6, seed: int = 0, t_end: float = 8.0,
          progress: Callable[[str, int, int], None] | None = None, cache: SystemCache | None = None,
          spec: ACDSpec | None = None, buses: tuple[int, ...] = TRAIN_FAULT_BUSES,
          gens: tuple[str, ...] = TRAIN_PULSE_GENS, lam: float = 0.9, actor_steps: int = 30, rho: float = 1.0, actor_lr: float = 3e-4, horizon: int = 8,
          exploration: float = 0.15, mapper: Callable | None = None,
          n_imitate: int = 0, dagger: int = 0,
          reject_lr_factor: float = 0.5, prior=None, observe_prior: bool = False,
          step_scales: tuple[float, ...] = (1.0,),
          validation: str = "absolute", max_latency: float = TRAIN_MAX_LATENCY,
          validation_latencies: tuple[float, ...] = (0.05,),
          actor_weighting: str = "uniform", critic_ensemble: int = 1,
          critic_fit: str = "squared",
          validation_schedule: bool = False) -> tuple[AdaptiveCriticWAC, TrainingReport]:
    """Pre-train an adaptive critic; reproducible from ``seed``. ``init``: one of :data:`INITS` (module
    docstring). ``prior``: a controller in the loop whose output the critic's is added to (a residual critic,
    :attr:`AdaptiveCriticWAC.prior`; with ``init="zero"`` or ``"scratch"``); the critic's stage cost charges
    only its own correction, the yardstick the sum the plant got. ``observe_prior``: the prior's output is in
    the critic's x (predicted by its identifier) and its stage cost charges the sum, as the yardstick does.
    ``reject_lr_factor``: the actor's learning rate is multiplied by it when a step is rejected (1: kept).
    ``step_scales``: the multiples of each iteration's action step the validation compares (a line search
    along the step; the lowest validation cost is the candidate; (1,): the step as taken).
    ``validation``: what the validation set's cost is, ``"absolute"`` (the mean episode cost) or
    ``"relative"`` (the mean over its episodes of the cost relative to local control alone on the same
    episode, so that each disturbance counts alike, as runs do in ``wadc evaluate``, and a large fault does
    not decide every step).

    ``actor_weighting``: how the actor's rollout objective weighs the rows of its batch, ``"uniform"`` (each
    decision alike) or ``"episode"`` (each row by 1 / the mean stage cost of its episode, normalised to a mean
    of 1, so that every disturbance counts alike, as the relative validation and the suite count them: with
    uniform weights the quadratic cost lets the few largest faults decide the step).

    ``critic_ensemble`` (HDP): critics fitted on the same targets from their own initialisations; the actor's
    rollout ends on the largest of their estimates (``rollout_gradient(tail_critics=...)``), so that it cannot
    lower its objective by moving where one critic alone is wrong. Only the first is kept (the controller's).

    ``critic_fit`` (HDP): the critic's loss on its targets, ``"squared"`` (the squared error) or ``"relative"``
    (each row's squared error weighted by :func:`critic_fit_weights`, about the squared relative error). The
    cost-to-go spans orders of magnitude, and the squared error is decided by the fault-on decisions; after the
    disturbance it left the critic 12-43x too high (session 17, ``critic_check``).

    ``validation_latencies`` (s): the fixed latencies the validation set is run at (:func:`heldout_pmu`); the
    validation cost is the mean over them, and a diverged episode at any makes it infinite. The default, 50 ms
    alone, judges a step only where the held-out yardstick does, although training draws 0-``max_latency``.

    ``validation_schedule``: the validation episodes run under the latency schedule certified for the policy
    being judged (control/certify.py, at the validation latencies, on the linear plant at
    :data:`LQG_OPERATING_POINT`), as `wadc evaluate` runs every wide-area controller; otherwise ungoverned. The
    certification keeps the gain that damps the linearised inter-area mode most (the episodes, as all of
    training's, run without the harm detector), which for session 18's aligned
    critics was below 1 at short latency (0.55 on seed 2), and the suite then ranked them as training had not
    (docs/critic-experiments.md, "Session 19"). The held-out yardstick stays ungoverned.

    ``max_latency`` (s): the training episodes' latency is drawn from 0 to it (:func:`sample_comms`); the
    default 0.55 s covers the reach of the default 11 action taps (up to session 14: 0.3 s with 6 taps).

    ``mapper(fn, tasks, progress=..., context=...)`` runs the independent episodes of each stage (default
    :func:`serial_map`; ``studies.runner.Runner.map`` runs them on Dask). Every task carries its controller,
    communication and exploration seed, so the weights do not depend on where or in which order the
    episodes run."""
    if not 0.0 < reject_lr_factor <= 1.0:
        raise ValueError(f"reject_lr_factor must be in (0, 1] (the actor's step kept or shrunk after a rejected "
                         f"step), got {reject_lr_factor!r}")
    if isinstance(critic_ensemble, bool) or not isinstance(critic_ensemble, numbers.Integral) or critic_ensemble < 1:
        raise ValueError(f"critic_ensemble must be a number of critics >= 1, got {critic_ensemble!r}")
    if critic_ensemble > 1 and (config or ACDConfig()).mode != "hdp":
        raise ValueError("critic_ensemble > 1 is for HDP (a pessimistic tail on the scalar cost-to-go)")
    if critic_fit not in CRITIC_FITS:
        raise ValueError(f"critic_fit must be one of {', '.join(map(repr, CRITIC_FITS))}, got {critic_fit!r}")
    if critic_fit != "squared" and (config or ACDConfig()).mode != "hdp":
        raise ValueError("critic_fit 'relative' is for HDP (it weighs a scalar cost-to-go by its size)")
    if actor_weighting not in ("uniform", "episode"):
        raise ValueError(f"actor_weighting must be 'uniform' or 'episode', got {actor_weighting!r}")
    if validation not in ("absolute", "relative"):
        raise ValueError(f"validation must be 'absolute' or 'relative', got {validation!r}")
    scales = _distinct_reals(step_scales, positive=True)
    if scales is None:
        raise ValueError(f"step_scales must be distinct positive multiples of the action step (e.g. (1, 2, 4)), got "
                         f"{step_scales!r}")
    if not (isinstance(max_latency, numbers.Real) and math.isfinite(max_latency) and max_latency >= 0):
        raise ValueError(f"max_latency must be a latency in s, >= 0, got {max_latency!r}")
    val_lats = _distinct_reals(validation_latencies, positive=False)
    if val_lats is None:
        raise ValueError(f"validation_latencies must be distinct latencies in s, >= 0 (e.g. (0.05, 0.3)), got "
                         f"{validation_latencies!r}")
    if validation_schedule and prior is not None:
        raise ValueError("validation_schedule: a correction on a prior has no linear realisation to certify "
                         "(control/certify.py); validate it ungoverned")
    if init not in INITS:
        raise ValueError(f"init must be one of {', '.join(map(repr, INITS))}, got {init!r}")
    if prior is not None and init in ("teacher", "lqg"):
        raise ValueError(f"init {init!r} imitates a whole policy, not a correction on the prior: use 'zero' (the "
                         "prior alone) or 'scratch' with a prior")
    if prior is None and init == "zero":
        raise ValueError("init 'zero' starts as the prior alone and needs one (prior=...); without, use 'scratch'")
    if init == "lqg" and n_imitate < 1:
        raise ValueError("init 'lqg' imitates the LQG along n_imitate episodes it drives: give n_imitate >= 1")
    config = config or ACDConfig(seed=seed)
    cache = cache or SystemCache()
    if spec is None:
        spec = ACDSpec.from_case(cache.get(10.5, 1.0).case, config.wind)
    ctrl = AdaptiveCriticWAC(config, spec, prior=prior, observe_prior=observe_prior)
    report = TrainingReport(init=init, mode=config.mode, validation=validation, step_scales=list(scales),
                            max_latency=float(max_latency), validation_latencies=list(val_lats),
                            actor_weighting=actor_weighting, critic_ensemble=int(critic_ensemble),
                            critic_fit=critic_fit, validation_schedule=bool(validation_schedule))
    note = progress or (lambda stage, k, n: None)
    rng = np.random.default_rng(seed + 12345)
    nominal = heldout_pmu(0.05, seed)
    nx = ctrl.n_x

    def sample(n, s):
        return sample_disturbances(n, s, buses, gens)
    d_all = sample(n_identify + n_iter * episodes_per_iter, seed)
    d_id, d_iter = d_all[:n_identify], d_all[n_identify:]
    d_val = sample(n_val, seed + 7919)
    d_eval = sample(n_eval, seed + HELDOUT_SEED_OFFSET)

    mapper = mapper or serial_map

    def run_tasks(tasks: list[EpisodeTask], stage: str) -> list[EpisodeResult]:
        results = mapper(run_episode_task, tasks, progress=lambda done, total, _r: note(stage, done, total),
                         context=cache)
        report.skipped.extend(r.skipped for r in results if r.skipped)
        return results

    def collect(disturbances, behaviour, stage, labels=False):
        """Rows (S, U, S1, potential cost) of the episodes; a diverged episode's are dropped. ``labels``: U is
        the behaviour's decision at the states the critic's policy visited (not a transition under U)."""
        ctrl.learning = False
        tasks = [EpisodeTask(d, copy.deepcopy(ctrl), sample_comms(rng, max_latency), t_end, record=True,
                             exploration=ctrl.exploration, explore_seed=int(rng.integers(1 << 31)),
                             behaviour=behaviour(k), labels=labels)
                 for k, d in enumerate(disturbances)]
        return [row for r in run_tasks(tasks, stage) for row in r.rows]

    def episode_costs(controller, disturbances, pmu=nominal, learn=False, schedule=None) -> np.ndarray:
        """Held-out: on the objective (R); the validation that accepts steps: on what is learnt (R_learn).
        A diverged episode costs inf."""
        tasks = [EpisodeTask(d, copy.deepcopy(controller), pmu, t_end, yardstick=ctrl, learn_cost=learn,
                             schedule=schedule) for d in disturbances]
        return np.array([math.inf if r.skipped else r.cost for r in run_tasks(tasks, "evaluate")])

    def mean_cost(controller, disturbances, pmu=nominal) -> float:
        """The reported held-out mean: over the episodes that completed (the others are in report.skipped)."""
        return _mean_completed(episode_costs(controller, disturbances, pmu))

    val_pmus = [heldout_pmu(lat, seed) for lat in val_lats]
    local_val = None
    if validation == "relative":
        local_val = [episode_costs(NoWideArea(), d_val, pmu, learn=True) for pmu in val_pmus]
        if not any(np.any(np.isfinite(c) & (c > 0)) for c in local_val):
            raise ValueError("validation='relative': local control alone has no finite positive cost on any "
                             "validation episode to be relative to; use validation='absolute'")

    linear_plant = []        # the wide-area linear model the schedules are certified on (made once, when needed)

    def schedule_for(controller):
        """The latency schedule of ``controller`` at the validation latencies (None without validation_schedule)."""
        if not validation_schedule:
            return None
        from wadc.control.certify import latency_schedule
        from wadc.control.pod import linearize_wide_area
        if not linear_plant:
            linear_plant.append(linearize_wide_area(cache.get(*LQG_OPERATING_POINT)))
        period = 1.0 / val_pmus[0].rate
        # the validation PMUs have fixed latencies and no jitter or loss: the supervisor's median frame age is the
        # latency itself (measured at 50, 300 and 500 ms), whose delays `wadc evaluate` certifies too, so these
        # are the gains the suite gives at those latencies
        delays = sorted({int(math.ceil(lat / period - 1e-6)) for lat in val_lats})
        sched = latency_schedule(copy.deepcopy(controller), linear_plant[0], period, label="validation",
                                 delays=delays)
        sched.controller = None          # its certificates only, as `wadc evaluate` ships them to its workers
        return sched

    def validation_cost(controller) -> float:
        """What accepts a step: a diverged validation episode makes the policy unacceptable (inf), it does not
        lower its mean."""
        scores = []
        schedule = schedule_for(controller)
        for k, pmu in enumerate(val_pmus):
            costs = episode_costs(controller, d_val, pmu, learn=True, schedule=schedule)
            if not costs.size or not np.all(np.isfinite(costs)):
                return math.inf
            scores.append(float(np.mean(costs)) if local_val is None else _mean_ratio(costs, local_val[k]))
        return float(np.mean(scores))

    # 1. identification under PRBS excitation (half the episodes held out for the check)
    rows = collect(d_id, lambda k: PRBSController(ctrl.channels, seed=seed + k), "identify")
    n_fit = max(1, len(rows) * 3 // 4)
    fit_rows, check_rows = rows[:n_fit], rows[n_fit:] or rows[:1]
    data = list(fit_rows)

    def stack(rs):
        return [np.concatenate(c) for c in zip(*rs)]
    id_opt = Adam(ctrl.identifier, 3e-3)

    fits = [0]

    def fit_identifier(epochs):
        # with id_horizon > 1 the first fit is the one-step fit followed by the multi-step one (a warm start:
        # the rollout's gradient is poor from random weights), the refits are multi-step only
        fits[0] += 1
        if config.id_horizon == 1 or fits[0] == 1:
            S, U, S1, _ = stack(data)
            if isinstance(ctrl.identifier, AlignedIdentifier):     # its linear part: least squares first
                ctrl.identifier.fit_linear(np.hstack([S, U]), S1[:, :nx] - S[:, :nx])
            mse = fit(ctrl.identifier, np.hstack([S, U]), S1[:, :nx] - S[:, :nx], epochs, 3e-3, seed, opt=id_opt)
            if config.id_horizon == 1:
                return mse
        return fit_identifier_rollout(ctrl, identifier_windows(data, config.id_horizon, nx), epochs,
                                      seed + fits[0], id_opt)
    report.identifier_mse_train = fit_identifier(40)
    S, U, S1, _ = stack(check_rows)
    pred = ctrl.predict(S, U)[0]
    report.identifier_rmse_heldout = float(np.sqrt(np.mean((pred - S1[:, :nx]) ** 2)))
    report.persistence_rmse_heldout = float(np.sqrt(np.mean((S[:, :nx] - S1[:, :nx]) ** 2)))

    # 2. initial action network
    teacher = TeacherLaw.from_config(config, spec)
    report.teacher_law = "area signals" if teacher.areas else "own speeds"
    if init == "lqg":
        # behaviour cloning of the LQG baseline along episodes it drives; those episodes also go to the
        # identifier. Designed at the case's operating point, 50 ms, and at the critic's decision rate: the
        # baseline's own design (at the frame rate) held over 3 frames chatters (successive decisions
        # correlated -0.8) and costs 2.4x as much on held-out disturbances
        from wadc.control.lqr import design_lqg
        design = design_lqg(cache.get(*LQG_OPERATING_POINT),
                            PMUConfig(rate=config.frame_rate / config.decide_every, latency=0.05))
        if list(design.channels) != ctrl.channels:
            raise ValueError(f"init 'lqg': the LQG drives {design.channels}, this critic {ctrl.channels}; "
                             "the LQG warm start needs the same channels in the same order")
        teacher = HeldLQG(design)
        report.teacher_law = "lqg"
        imitation = collect(d_id[:n_imitate], lambda k: HeldLQG(design), "imitate")
        data.extend(imitation)
        fit_identifier(10)
        for r in range(dagger + 1):
            if r:   # DAgger: the imitating policy acts, the LQG labels the states it visits
                ctrl.exploration = 0.0
                imitation += collect(d_all[(r * n_imitate) % len(d_all):][:n_imitate], lambda k: HeldLQG(design),
                                     f"imitate (DAgger {r}/{dagger})", labels=True)
            S, U = stack(imitation)[:2]
            fit(ctrl.action, ctrl.predict_present(S), np.clip(U, -0.99, 0.99), 60, 3e-3, seed + 1 + r,
                out_fn="tanh")
    elif init == "zero":
        # the policy starts as the prior alone: the action network's output layer at zero
        ctrl.action.W2[...] = 0.0
        ctrl.action.b2[...] = 0.0
    elif init == "teacher":
        # the action network acts on the state predicted to the present (ACDConfig.predict): it imitates the
        # teacher on that state, i.e. the teacher with the identifier's compensation of the delay
        raw = stack(data)[0]
        S = ctrl.predict_present(raw)
        Xp = S[:, :nx] / ctrl.x_scale
        ages = raw[:, -1] * AGE_SCALE          # the received frame's age (TeacherLaw.local_age)
        nm = len(spec.machines)
        T = np.array([teacher.law(r[:nm], r[nm:], a) for r, a in zip(Xp, ages)]) / config.u_max
        fit(ctrl.action, S, np.clip(T, -0.99, 0.99), 60, 3e-3, seed + 1, out_fn="tanh")
    initial = copy.deepcopy(ctrl)
    init_costs = episode_costs(initial, d_eval)
    report.heldout_cost_init = _mean_completed(init_costs)
    report.heldout_cost_teacher = mean_cost(teacher, d_eval)
    local_costs = episode_costs(NoWideArea(), d_eval)
    report.heldout_cost_none = _mean_completed(local_costs)
    report.heldout_ratio_init = _mean_ratio(init_costs, local_costs)
    report.curve.append({"episodes": 0, "heldout_cost": report.heldout_cost_init,
                         "validation_cost": validation_cost(initial)})

    # 3. critic iterations
    critic_opt = Adam(ctrl.critic, 2e-3)
    crng = np.random.default_rng(seed + 424242)
    tail_critics = [MLP(ctrl.n_s, ctrl.critic.W1.shape[0], 1, crng, out_scale=0.01) for _ in range(critic_ensemble - 1)]
    tail_opts = [Adam(c, 2e-3) for c in tail_critics]
    actor_opt = Adam(ctrl.action, actor_lr)
    best = (math.inf, None, 0)
    current = (report.curve[0]["validation_cost"], report.heldout_cost_init)   # validation, held-out of the policy
    episodes = 0
    recent: list = []
    for it in range(n_iter):
        batch = d_iter[it * episodes_per_iter:(it + 1) * episodes_per_iter]
        sigma = exploration * (1 - it / max(1, n_iter))

        ctrl.exploration = sigma
        new = collect(batch, lambda k: None, f"iteration {it + 1}/{n_iter}")
        ctrl.exploration = 0.0
        episodes += len(batch)
        data.extend(new)
        recent = (recent + new)[-3 * episodes_per_iter:]
        # with the prediction to the present the identifier is part of the policy: its refit is part of the
        # step that the validation accepts or undoes
        id_before = {k: getattr(ctrl.identifier, k).copy() for k in ctrl.identifier.PARAMS} if config.predict else {}
        fit_identifier(5)
        S, U, S1, _ = stack(recent)
        for sweep in range(4):
            if config.mode == "hdp":
                target = np.concatenate([lambda_returns(ctrl, *r, lam=lam) for r in recent])[:, None]
            else:
                target = ctrl.critic_targets(S, U, S1)
            cw = critic_fit_weights(target[:, 0]) if critic_fit == "relative" else None
            fit(ctrl.critic, S, target, 3, 2e-3, seed + 100 * it + sweep, opt=critic_opt, weights=cw)
            for i, (c, o) in enumerate(zip(tail_critics, tail_opts)):
                fit(c, S, target, 3, 2e-3, seed + 100 * it + sweep + 50 * (i + 1), opt=o, weights=cw)
        W = row_weights(ctrl, recent) if actor_weighting == "episode" else None
        rng_a = np.random.default_rng(seed + it)
        anchor = ctrl.policy(S)[0]
        before = {k: getattr(ctrl.action, k).copy() for k in MLP.PARAMS}
        # what the step is expected to do on the model it is taken on (the identifier's rollout and the critic,
        # over this iteration's rows): beside the validation, where the plant says what it did
        model_before = ctrl.rollout_gradient(S, horizon, weights=W, tail_critics=tail_critics)[1]
        for _ in range(actor_steps):
            idx = rng_a.integers(0, len(S), min(256, len(S)))
            grads, _ = ctrl.rollout_gradient(S[idx], horizon, anchor[idx], rho, None if W is None else W[idx],
                                             tail_critics)
            actor_opt.step(grads)
        after = {k: getattr(ctrl.action, k).copy() for k in MLP.PARAMS}
        model_after = ctrl.rollout_gradient(S, horizon, weights=W, tail_critics=tail_critics)[1]

        def along(m):        # the action network m steps along this iteration's (1: exactly as taken)
            for k in MLP.PARAMS:
                getattr(ctrl.action, k)[...] = after[k] if m == 1 else before[k] + m * (after[k] - before[k])
        tried = {}
        for m in scales:
            along(m)
            tried[m] = validation_cost(ctrl)
        scale = min(tried, key=lambda m: math.inf if math.isnan(tried[m]) else tried[m])
        val = tried[scale]
        along(scale)
        if val < current[0]:
            current = (val, mean_cost(ctrl, d_eval))
            best = (val, copy.deepcopy(ctrl.state_dict()), it + 1)
        else:       # the step made the validation cost worse: undo it and shrink the step size
            for k, v in before.items():
                getattr(ctrl.action, k)[...] = v
            for k, v in id_before.items():
                getattr(ctrl.identifier, k)[...] = v
            actor_opt.lr *= reject_lr_factor
            report.rejected.append(it + 1)
        report.curve.append({"episodes": episodes, "heldout_cost": current[1], "validation_cost": current[0],
                             "accepted": it + 1 not in report.rejected, "actor_lr": actor_opt.lr,
                             "step_scale": scale if it + 1 not in report.rejected else 0.0,
                             "step_validation": {f"{m:g}": v for m, v in tried.items()},
                             "model_objective": [model_before, model_after]})
    if best[1] is not None:
        ctrl.load_state(best[1])
    report.kept_iteration = best[2]
    report.episodes = episodes
    trained_costs = episode_costs(ctrl, d_eval)
    report.heldout_cost_trained = _mean_completed(trained_costs)
    report.heldout_ratio_trained = _mean_ratio(trained_costs, local_costs)
    report.identifier_rmse_kstep, report.persistence_rmse_kstep = kstep_rmse(ctrl, check_rows, KSTEP_REPORT)
    if config.mode == "hdp":      # DHP's critic is a costate, not a cost-to-go to compare with a return
        tasks = [EpisodeTask(d, copy.deepcopy(ctrl), nominal, t_end, record=True) for d in d_eval]
        report.critic_check = critic_return_check(ctrl, [row for r in run_tasks(tasks, "evaluate") for row in r.rows])
    bus = RESPONSE_CHECK_FAULT_BUS if RESPONSE_CHECK_FAULT_BUS in buses else buses[0]
    report.identifier_check = identifier_response_check(ctrl, run_tasks(pulse_tasks(ctrl, bus), "evaluate"), bus)
    # after the training, so that it cannot change the trajectory: no draw from rng, fixed-latency PMUs
    # with their own seed; the delay compensation's effect on the training distribution's disturbances
    for lat in REPORT_LATENCIES:
        pmu = heldout_pmu(lat, seed)
        for policy, costs in ((initial, report.heldout_cost_init_latency), (ctrl, report.heldout_cost_trained_latency)):
            costs[f"{lat:g}"] = mean_cost(policy, d_eval[:LATENCY_EPISODES], pmu)
    note("evaluate", 1, 1)
    ctrl.learning = config.learn_online
    ctrl.exploration = 0.0
    initial.learning = config.learn_online
    initial.exploration = 0.0
    report.initial = initial
    return ctrl, report
