"""The paper's intelligent wide-area controller: an adaptive critic design (Section IV, Table I, eqs. 15-19).

Three feed-forward networks (one tanh hidden layer, linear output, eqs. 15-17; hidden sizes 35/25/25 of
Table I), on the controller's *information state* at decision k

    s_k = [x_k, x_{k-1}, u_{k-1}, ..., u_{k-L}, age_k / 0.3 s]

    identifier (WANNID)  [s_k, u_k]  -> 35 -> x_{k+1} - x_k     (predicts the next received frame)
    action               P(s_k)      -> 25 -> u_k                u = u_max (tanh y(P(s)) - tanh y(P(s0)))
    critic               s_k         -> 25 -> J (HDP, scalar) or lambda = dJ/ds (DHP)

x = the wide-area state of the PMU layer (COI speeds of the machines, per farm its frequency against the
COI and Edot/E), u = one value per actuator channel; both scaled to about [-1, 1]. Sizes follow from the
system's channels (:class:`ACDSpec`): on kundur-wind x and u have 6 entries each, as in Table I.

Departures from the paper, and why (docs/control.md, "Adaptive critic"):

* **Delay taps.** Table I's two-tap lines see x(t), x(t-1), u(t), u(t-1). The frames a controller receives
  are ``latency`` old (3 frames at 50 ms, 18 at 300 ms), so the action decided now shows up in the received
  frames only after the latency: a one-step identifier sees no effect of u(t) on x(t+1) and the action
  gradient through it is zero. The information state therefore carries the actions still "in flight"
  (L = ``u_taps`` past decisions, 11 x 50 ms = 550 ms by default; 6 until session 14) and the age of the newest
  frame; with it the
  plant is Markov again and the critic learns what an action in flight costs.
* **Prediction to the present** (``predict``, the paper's WANNID used as a predictor, like the LQG's
  prediction over the delay but with the learned model): the action network acts on P(s_k), the information
  state predicted toward frame age 0 by rolling the identifier forward over the frame's age (age / 50 ms
  steps, interpolated between whole steps) with the actions in flight from the taps. The identifier and the
  critic keep the received state s_k. The taps cover 0.55 s: from 0.55 to 0.6 s the prediction is capped at
  11 steps (the state handed on is up to 50 ms stale though its age is set to 0). Without it the critic was
  certified only up to 0.23 s of frame age (the inter-area mode's damping fell with the phase lag of the
  delay). With it the range ends at the reach gate (:attr:`AdaptiveCriticWAC.reach`: beyond, it is silent;
  0.6 s, 0.35 s with the six taps of sessions 5-14), not at a finding of the certification: without the gate
  the unchanged certification passed six-tap policies far beyond the prediction's reach that were worse than
  PSS alone (docs/control.md).
* **Decision rate and discount.** The paper decides every frame with an unstated discount; gamma = 0.9 per
  1/60 s frame is a 0.17 s horizon against a 1.5-1.9 s inter-area period. Here the controller decides every
  ``decide_every`` frames (3: 20 Hz at 60 frames/s) with gamma = 0.97 per decision: a horizon of
  0.05 s / (1 - 0.97) = 1.7 s, about one inter-area period (the ablation is in docs/control.md).
* **Stage cost (eq. 19).** As printed, U = -x_G' Q x_G - u_G' R u_G - x_w' u_w is linear in u_w: the cost has no
  lower bound and the wind channels can "earn" cost by pushing. Here

      c_k = sum_i (M_i / mean M) (omega~_i / s_w)^2 + q_w sum_farms (omega~_j / s_w)^2 + R sum_channels u_s^2
            [+ q_p k_E max(PE + FE + V_w, 0)   in pre-training, from the simulator's true state]

  the kinetic energy about the centre of inertia (the kinetic part of the energy function of eqs. 9-11:
  exactly k_E KE with k_E = 2 S_b / (mean M s_w^2), :func:`wadc.control.training.energy_scale`), the farm's
  frequency deviation (the kinetic-like term of the farm seen as a negative load, eqs. 12-13) and a quadratic
  cost on *every* channel, wind P and Q included. c >= 0, c = 0 only at rest with u = 0. The critic learns
  on R_train (R / 4 by default: trained on R itself it stopped at a higher cost on R), judged on R. The rest of the
  energy function (potential, field and farm terms of :mod:`wadc.analysis.energy`) is not a function of what
  the controller measures; ``q_potential`` adds it, from the true state, to the pre-training costs (the
  critic's targets and the held-out yardstick). Default 0: in the ablation of docs/control.md it did not
  lower the held-out energy (not even the full-energy yardstick) and made pre-training 2.5x slower; most of
  that part is the slow recovery of the voltages and the farm after the disturbance, which a damper neither
  can nor should remove, so the kinetic part is what measures the oscillation.

HDP: critic e_c = J(s_k) - c_k - gamma J(s_{k+1}); the action network descends
Q_H(s) = sum_{j<H} gamma^j c(x^_j, u_j) + gamma^H J(s^_H) along an H-decision rollout of the identifier with the
policy acting at every step (:meth:`AdaptiveCriticWAC.rollout_gradient`; the actions in flight reach the
predicted frames only after the latency, so H must span it). DHP: the critic outputs lambda = dJ/ds with target dc/ds + (du/ds)' dc/du + gamma (ds'/ds + ds'/du du/ds)'
lambda(s'). Learning is online (every decision, ``learn_online``: one clipped step of the identifier on its
prediction error, of the critic on its TD error, and of the action network down the ``online_horizon``-step
rollout objective at the new state with the proximal term ``online_rho`` |u - u_anchor|^2 towards the policy
the run started with, for DHP by default: HDP's online action steps made the evaluation worse, so its
``lr_action`` defaults to 0; compiled, :func:`_online_update`) and in pre-training (:mod:`wadc.control.training`,
batched). Weights are saved in the identity-carrying container of :mod:`wadc.io.weights` (plain arrays,
``allow_pickle=False``), with the channel spec in the header.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from wadc._jit import njit

from wadc.errors import WeightsError
from wadc.measurements.pmu import WideAreaState

# kundur-wind's channels (the paper's six): kept for code that addresses them by name
GEN_CHANNELS = ["G1.exc.vaux", "G2.exc.vaux", "G3.exc.vaux", "G4.exc.vaux"]
WIND_CHANNELS = ["WF.dp_wac", "WF.dq_wac"]
N_X, N_U = 6, 6
AGE_SCALE = 0.3          # s of frame age that maps to 1 in the networks


class MLP:
    """y = W2 tanh(W1 x + b1) + b2, with the gradients the adaptive critic needs (one row or a batch)."""

    PARAMS = ("W1", "b1", "W2", "b2")

    def __init__(self, n_in: int, n_hidden: int, n_out: int, rng: np.random.Generator, out_scale: float = 0.1):
        self.W1 = rng.normal(0.0, 1.0 / math.sqrt(n_in), (n_hidden, n_in))
        self.b1 = np.zeros(n_hidden)
        self.W2 = rng.normal(0.0, out_scale / math.sqrt(n_hidden), (n_out, n_hidden))
        self.b2 = np.zeros(n_out)

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: getattr(self, k).shape for k in self.PARAMS}

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.tanh(x @ self.W1.T + self.b1)
        return h @ self.W2.T + self.b2, h

    def param_grads(self, x: np.ndarray, h: np.ndarray, dy: np.ndarray) -> dict[str, np.ndarray]:
        """Gradients of sum(dy * y) with respect to the weights (rows of a batch summed)."""
        da = (dy @ self.W2) * (1.0 - h * h)
        if x.ndim == 1:
            return {"W2": np.outer(dy, h), "b2": dy.copy(), "W1": np.outer(da, x), "b1": da}
        return {"W2": dy.T @ h, "b2": dy.sum(0), "W1": da.T @ x, "b1": da.sum(0)}

    def input_grad(self, h: np.ndarray, dy: np.ndarray) -> np.ndarray:
        """Gradient of dy . y with respect to the input (per row)."""
        return ((dy @ self.W2) * (1.0 - h * h)) @ self.W1

    def input_jacobian(self, h: np.ndarray) -> np.ndarray:
        """dy/dx: (n_out x n_in), or (batch x n_out x n_in)."""
        if h.ndim == 1:
            return (self.W2 * (1.0 - h * h)) @ self.W1
        return (self.W2[None, :, :] * (1.0 - h * h)[:, None, :]) @ self.W1

    def step(self, grads: dict[str, np.ndarray], lr: float, clip: float = 1.0) -> None:
        """Gradient step with the gradient norm clipped (online learning must not blow up on a fault)."""
        norm = 0.0
        for g in grads.values():
            norm += float(np.vdot(g, g))
        norm = math.sqrt(norm)
        scale = lr * (clip / norm if norm > clip else 1.0)
        for k, g in grads.items():
            getattr(self, k)[...] -= scale * g

    def copy(self) -> "MLP":
        new = MLP.__new__(MLP)
        for k in self.PARAMS:
            setattr(new, k, getattr(self, k).copy())
        return new

    def copy_from(self, other: "MLP") -> None:
        for k in self.PARAMS:
            getattr(self, k)[...] = getattr(other, k)


class Adam:
    """Adam on an MLP's weights (batched pre-training)."""

    def __init__(self, net: MLP, lr: float):
        self.net, self.lr, self.t = net, lr, 0
        self.m = {k: np.zeros_like(getattr(net, k)) for k in net.PARAMS}
        self.v = {k: np.zeros_like(getattr(net, k)) for k in net.PARAMS}

    def step(self, grads: dict[str, np.ndarray]) -> None:
        self.t += 1
        for k, g in grads.items():
            self.m[k] = 0.9 * self.m[k] + 0.1 * g
            self.v[k] = 0.999 * self.v[k] + 0.001 * g * g
            mh = self.m[k] / (1 - 0.9 ** self.t)
            vh = self.v[k] / (1 - 0.999 ** self.t)
            getattr(self.net, k)[...] -= self.lr * mh / (np.sqrt(vh) + 1e-8)


class AlignedIdentifier:
    """The identifier on age-aligned inputs (``ACDConfig.id_align`` = P > 0):

        d = Lam [F; 1] + W2 tanh(W1 [x, x_prev] + b1) + b2,   F = [x, x_prev, a_0 .. a_{P-1}]

    The frames are ``age`` old, so the decision the plant got while it went from x_k to x_{k+1} is not u_k but the
    one made ``age`` earlier. a_j, the decision applied over the j-th frame interval before that one, is
    (1 - f) U[d + j] + f U[d + j + 1], with age / step = d + f and U = [u_k, the taps]; 0 past the taps. The
    actions enter through the linear part only, which least squares finds from the identification rows
    (:meth:`fit_linear`; docs/critic-experiments.md, session 18: on the plain identifier's inputs it does not).
    The same interface as :class:`MLP` on z = [s, u]. The derivative through the alignment's dependence on the
    age is left out: the age is held along every rollout. The compiled kernels take the linear part, at one frame
    age, as a single matrix on z (:func:`_skip`) and the network part as an MLP whose first layer sees the first
    2 nx inputs."""

    PARAMS = ("W1", "b1", "W2", "b2", "Lam")

    def __init__(self, nx: int, nu: int, L: int, P: int, n_hidden: int, spa: float, rng: np.random.Generator):
        self.nx, self.nu, self.L, self.P, self.spa = nx, nu, L, P, spa
        self.ns = 2 * nx + L * nu + 1
        self.nf = 2 * nx + P * nu
        self.W1 = rng.normal(0.0, 1.0 / math.sqrt(2 * nx), (n_hidden, 2 * nx))
        self.b1 = np.zeros(n_hidden)
        self.W2 = rng.normal(0.0, 0.01 / math.sqrt(n_hidden), (nx, n_hidden))
        self.b2 = np.zeros(nx)
        self.Lam = np.zeros((nx, self.nf + 1))

    def _index(self, z):
        a = z[:, self.ns - 1] * self.spa
        d = np.floor(a + 1e-9).astype(int)
        return d, a - d

    def _col(self, i):
        """Column slice of U[i] in z (i = 0: u_k; i >= 1: tap i - 1); None past the taps."""
        nx, nu, ns = self.nx, self.nu, self.ns
        if i == 0:
            return slice(ns, ns + nu)
        if i <= self.L:
            return slice(2 * nx + (i - 1) * nu, 2 * nx + i * nu)
        return None

    def _alignment(self, d, f):
        """The terms of the alignment: (F's columns of lag j, rows, z's columns of the decision, weights)."""
        nx, nu = self.nx, self.nu
        for j in range(self.P):
            lag = slice(2 * nx + j * nu, 2 * nx + (j + 1) * nu)
            for shift, w in ((0, 1 - f), (1, f)):
                idx = d + j + shift
                for i in np.unique(idx):
                    col = self._col(int(i))
                    if col is not None:
                        rows = idx == i
                        yield lag, rows, col, w[rows, None]

    def features(self, z):
        d, f = self._index(z)
        F = np.zeros((len(z), self.nf))
        F[:, :2 * self.nx] = z[:, :2 * self.nx]
        for lag, rows, col, w in self._alignment(d, f):
            F[rows, lag] += w * z[rows, col]
        return F, d, f

    def _network(self, z):
        """The MLP part on [x, x_prev]: (hidden layer, output)."""
        h = np.tanh(z[:, :2 * self.nx] @ self.W1.T + self.b1)
        return h, h @ self.W2.T + self.b2

    def forward(self, z):
        z2 = np.atleast_2d(z)
        F, d, f = self.features(z2)
        h, y = self._network(z2)
        y = y + F @ self.Lam[:, :-1].T + self.Lam[:, -1]
        return (y if z.ndim > 1 else y[0]), (h, F, d, f, z.ndim)

    def input_grad(self, hh, dy):
        h, F, d, f, nd = hh
        dy2 = np.atleast_2d(dy)
        nx, nu = self.nx, self.nu
        g = np.zeros((len(dy2), self.ns + nu))
        g[:, :2 * nx] = ((dy2 @ self.W2) * (1.0 - h * h)) @ self.W1
        gF = dy2 @ self.Lam[:, :-1]
        g[:, :2 * nx] += gF[:, :2 * nx]
        for lag, rows, col, w in self._alignment(d, f):
            g[rows, col] += w * gF[rows, lag]
        return g if nd > 1 else g[0]

    def param_grads(self, z, hh, dy):
        h, F, d, f, nd = hh
        z2, dy2 = np.atleast_2d(z), np.atleast_2d(dy)
        x2 = z2[:, :2 * self.nx]
        da = (dy2 @ self.W2) * (1.0 - h * h)
        Fe = np.concatenate([F, np.ones((len(F), 1))], axis=1)
        return {"W2": dy2.T @ h, "b2": dy2.sum(0), "W1": da.T @ x2, "b1": da.sum(0), "Lam": dy2.T @ Fe}

    def input_jacobian(self, hh):
        B = len(hh[0])
        return np.stack([self.input_grad(hh, np.tile(np.eye(self.nx)[i], (B, 1))) for i in range(self.nx)], axis=1)

    step = MLP.step

    def fit_linear(self, z, target):
        """Least squares of the linear part on (z, target) rows, with the MLP's output taken off the target."""
        F = self.features(z)[0]
        Fe = np.concatenate([F, np.ones((len(F), 1))], axis=1)
        r = target - self._network(z)[1]
        self.Lam[...] = np.linalg.lstsq(Fe, r, rcond=None)[0].T


@dataclass(frozen=True)
class ACDSpec:
    """What the controller's sizes follow from: the system's machines, farms and actuator channels.

    ``inertia`` are M_i = 2 H_i S_i (MW s), static data a WAMS operator has. ``channels`` are the actuators'
    auxiliary inputs: every machine's ``exc.vaux`` (those with an exciter), then each farm's ``dp_wac`` and
    ``dq_wac`` when ``wind``. ``areas``: each machine's control area (of its bus; empty when the case has
    none), the coherent groups the teacher law's area signals are formed over."""

    machines: tuple[str, ...]
    inertia: tuple[float, ...]
    farms: tuple[str, ...]
    channels: tuple[str, ...]
    areas: tuple = ()

    @property
    def n_x(self) -> int:
        return len(self.machines) + 2 * len(self.farms)

    @property
    def n_u(self) -> int:
        return len(self.channels)

    @classmethod
    def from_case(cls, case, wind: bool = True) -> "ACDSpec":
        gens = list(case.generator)
        machines = tuple(g.id for g in gens)
        bus_area = {b.id: b.area for b in case.bus}
        areas = tuple(bus_area.get(g.bus) for g in gens)
        areas = areas if all(a is not None for a in areas) else ()
        inertia = tuple(2.0 * float(g.machine["H"]) * g.mva_base for g in gens)
        farms = tuple(f.id for f in getattr(case, "wind_farm", []) or [])
        channels = [f"{g.id}.exc.vaux" for g in gens if g.exciter is not None]
        if wind:
            channels += [f"{f}.{c}" for f in farms for c in ("dp_wac", "dq_wac")]
        if not channels:
            raise ValueError(f"case '{case.system.name}' has no wide-area actuator (no exciter"
                             f"{' or farm' if wind else ''})")
        return cls(machines, inertia, farms, tuple(channels), areas)

    def as_dict(self) -> dict:
        return {k: list(v) for k, v in asdict(self).items()}


@functools.lru_cache(maxsize=4)
def default_spec(wind: bool = True) -> ACDSpec:
    """kundur-wind's channels (the paper's system)."""
    from wadc.case.loader import load_case
    return ACDSpec.from_case(load_case("kundur-wind"), wind)


#: the longest multi-step identifier fit (decisions): the windows it builds grow with it, and past the
#: rollout's and the prediction's reach (8 and 6 decisions) it fits what the critic never uses
ID_HORIZON_MAX = 50


def _whole(v) -> bool:
    """An int (numpy's included), not a bool or a float that happens to be whole."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


@dataclass
class ACDConfig:
    wind: bool = True                 # False: generator channels only ("Prop. WAC (no wind)")
    mode: str = "hdp"                 # "hdp" or "dhp"
    decide_every: int = 3             # PMU frames per decision (20 Hz at 60 frames/s)
    gamma: float = 0.97               # per decision: horizon decide_every/rate/(1 - gamma) = 1.7 s
    q_wind: float = 0.5               # weight of the farms' frequency deviation in the stage cost
    q_potential: float = 0.0          # weight of the true potential energy in the pre-training stage cost
    R: float = 0.05                   # weight of every scaled channel (wind P and Q included): the objective
    # the channels' weight in what the critic learns from (critic targets, action gradients, the validation that
    # accepts a step; None: R). Lower than R: trained on R itself the critic stopped at a fraction of the LQG's
    # effort and a higher cost *on R*; trained on R / 4 it is lower on R too (docs/critic-experiments.md, session 6). The
    # held-out yardstick, the LQG's weights and the Gymnasium reward stay on R. An absolute weight (R / 4 at the
    # default R), never above R: a config that lowers R must set it too
    R_train: float | None = 0.0125
    u_max: float = 0.1                # pu, the paper's Fig. 9 range
    speed_scale: float = 0.004        # pu speed that maps to 1 in the networks
    edot_scale: float = 0.5           # 1/s of Edot/E that maps to 1
    hidden: tuple[int, int, int] = (35, 25, 25)
    # past decisions in the information state (actions in flight): 11 x 50 ms, so that the prediction to the
    # present reaches 550 ms and the reach gate 0.6 s (6 until session 14: reach 0.35 s, the critic fell back at
    # 500 ms while the LQG acted; docs/critic-experiments.md, session 15)
    u_taps: int = 11
    # the action network acts on the information state predicted to the present by the identifier rolled over
    # the frame's age with the actions in flight (:meth:`AdaptiveCriticWAC.predict_present`); False: on the
    # received frame (weights saved before the field existed)
    predict: bool = True
    frame_rate: float = 60.0          # PMU frames/s: an identifier step is decide_every / frame_rate s
    teacher_areas: bool = True        # the warm start imitates the teacher law on area signals (TeacherLaw.areas)
    teacher_local_age: float = 0.0    # s: and on each machine's own speed for frames this fresh (TeacherLaw.local_age)
    # the teacher law's gains on the exciters and on the farm's P (TeacherLaw.K_G, K_P), chosen on training's
    # yardstick over a selection set of fresh training-distribution disturbances; warm-started on them the trained
    # critic's held-out cost is lower on three seeds (docs/critic-experiments.md, session 11). Sessions 1-10 used
    # 10 / 10, and weights saved before these fields existed load with 10 / 10
    teacher_K_G: float = 20.0
    teacher_K_P: float = 20.0
    # decisions the identifier is fitted over in pre-training: the mean of its k-step errors, k = 1..id_horizon,
    # rolled with the recorded actions (:meth:`AdaptiveCriticWAC.identifier_rollout`); 1: the one-step fit.
    # It is used over up to u_taps decisions (the prediction to the present) and the rollout's horizon. H = 8
    # predicts better and improves the warm start at long latency; with 6 taps and training latency to 0.3 s the
    # trained critic was worse at 50 ms (session 7), with 11 taps and latency to 0.55 s it is within 1 % there and
    # better at 300 and 500 ms on three seeds (session 15; docs/critic-experiments.md)
    id_horizon: int = 8
    # > 0: the identifier is an AlignedIdentifier with this many age-aligned decision lags, a linear map that knows
    # which decision the plant got over each frame interval (session 18: the shipped identifier's response to an
    # action is uncorrelated with the plant's, training.json identifier_check; aligned it scores 0.67-0.79). The
    # compiled decision and online update take it as a linear skip on [s, u] per frame age (_skip)
    id_align: int = 0
    lr_identifier: float = 0.002
    lr_critic: float = 0.002
    # online action step (gradient norm clipped to 1: at most this per step); None: the mode's default, DHP 0.002,
    # HDP 0 (online HDP action steps made the evaluation suite worse, DHP's better: docs/control.md)
    lr_action: float | None = None
    online_horizon: int = 8           # decisions of the identifier rollout in the online action step (400 ms)
    online_rho: float = 1.0           # proximal weight: |u - u_anchor|^2, the policy at the start of the run
    learn_online: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.lr_action is None:
            self.lr_action = 0.002 if self.mode == "dhp" else 0.0

    def validate(self) -> None:
        if self.mode not in ("hdp", "dhp"):
            raise ValueError(f"ACD mode must be 'hdp' or 'dhp', got {self.mode!r}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if self.R_train is not None and not self.R_train > 0:
            raise ValueError(f"R_train must be positive or None (= R), got {self.R_train}")
        if self.R_train is not None and self.R_train > self.R:
            raise ValueError(f"R_train = {self.R_train:g} is above R = {self.R:g}: the critic would learn on a higher "
                             f"effort weight than its objective's; set R_train (e.g. R / 4) or None (= R) with R")
        if not (self.teacher_K_G >= 0 and self.teacher_K_P >= 0):
            raise ValueError(f"teacher gains must be >= 0 (the damping sign is the law's), got K_G = "
                             f"{self.teacher_K_G!r}, K_P = {self.teacher_K_P!r}")
        if not self.teacher_local_age >= 0:
            raise ValueError(f"teacher_local_age must be >= 0 s (0: area signals at every age), got "
                             f"{self.teacher_local_age!r}")
        if not _whole(self.id_align) or self.id_align < 0:
            raise ValueError(f"id_align must be a whole number >= 0 (decision lags; 0: the plain identifier), got "
                             f"{self.id_align!r}")
        if self.R <= 0 or self.q_wind < 0 or self.q_potential < 0:
            raise ValueError("R must be positive, q_wind and q_potential >= 0 (the stage cost is bounded below by 0)")
        if not _whole(self.decide_every) or self.decide_every < 1:
            raise ValueError(f"decide_every must be a positive whole number of frames, got {self.decide_every}")
        if not _whole(self.u_taps) or self.u_taps < 1:
            raise ValueError(f"u_taps must be a positive whole number, got {self.u_taps}")
        if not _whole(self.id_horizon) or not 1 <= self.id_horizon <= ID_HORIZON_MAX:
            raise ValueError(f"id_horizon must be a whole number of decisions from 1 to {ID_HORIZON_MAX} (an int), "
                             f"got {self.id_horizon!r}")
        if int(self.online_horizon) != self.online_horizon or self.online_horizon < 1:
            raise ValueError(f"online_horizon must be a positive whole number of decisions, got {self.online_horizon}")
        if min(self.lr_identifier, self.lr_critic, self.lr_action, self.online_rho) < 0:
            raise ValueError("learning rates and online_rho must be >= 0")
        if not self.frame_rate > 0:
            raise ValueError(f"frame_rate must be positive (PMU frames per second), got {self.frame_rate}")
        if len(self.hidden) != 3 or min(self.hidden) < 1:
            raise ValueError(f"hidden must be three positive sizes (identifier, action, critic), got {self.hidden}")


def centred_policy(net: MLP, s: np.ndarray, present=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """us = tanh(y(P(s))) - tanh(y(P(s0))) clipped to [-1, 1], with h and y at P(s) (see
    AdaptiveCriticWAC.policy); P = ``present`` (the prediction to the present, or none)."""
    s0 = np.zeros_like(s)
    s0[..., -1] = s[..., -1]
    if present is not None:
        s, s0 = present(s), present(s0)
    y, h = net.forward(s)
    y0 = net.forward(s0)[0]
    return np.clip(np.tanh(y) - np.tanh(y0), -1.0, 1.0), h, y


class AdaptiveCriticWAC:
    """The wide-area controller of the paper. ``act`` is called once per PMU frame; it decides every
    ``decide_every`` frames and holds its output in between."""

    def __init__(self, config: ACDConfig | None = None, spec: ACDSpec | None = None, prior=None,
                 observe_prior: bool = False):
        self.config = config or ACDConfig()
        self.config.validate()
        cfg = self.config
        self.spec = spec or default_spec(cfg.wind)
        if observe_prior and prior is None:
            raise ValueError("observe_prior: the critic observes a prior's output, give the prior (prior=...)")
        if observe_prior and cfg.learn_online:
            raise ValueError("observe_prior: online learning of a critic that observes its prior is not built (the "
                             "compiled update's stage cost has no term for the prior); use ACDConfig(learn_online=False)")
        if prior is not None and list(prior.channels) != list(self.spec.channels):
            raise ValueError(f"the prior drives {list(prior.channels)}, this critic {list(self.spec.channels)}: a "
                             "residual policy needs the same channels in the same order")
        # observe_prior: the prior's output at each decision (scaled by u_max) is part of x, after the spec's
        # entries; the identifier predicts it with the plant's (the prior's reaction to the critic's correction
        # is then in the model), and the stage cost charges R on the sum the plant is asked for. The prediction
        # to the present rolls those entries forward over the frame's age with the plant's, although the prior's
        # output is the present one: the action network sees the identifier's guess of the prior's output that
        # much ahead (with no further correction), a feature of its input, not the value it adds to
        self.n_prior = self.spec.n_u if observe_prior else 0
        self.n_measured = self.spec.n_x                  # x's entries from the PMU frame (the rest: the prior's)
        self.prior_x = slice(self.n_measured, self.n_measured + self.n_prior)
        nx, nu = self.n_measured + self.n_prior, self.spec.n_u
        self.n_x, self.n_u = nx, nu
        self.n_s = 2 * nx + cfg.u_taps * nu + 1
        rng = np.random.default_rng(cfg.seed)
        hi, ha, hc = cfg.hidden
        self.identifier = MLP(self.n_s + nu, hi, nx, rng, out_scale=0.01)
        if cfg.id_align:
            self.identifier = AlignedIdentifier(nx, nu, cfg.u_taps, cfg.id_align, hi, AGE_SCALE / self.step_s, rng)
        self.action = MLP(self.n_s, ha, nu, rng, out_scale=0.01)
        self.critic = MLP(self.n_s, hc, self.n_s if cfg.mode == "dhp" else 1, rng, out_scale=0.01)
        self.channels = list(self.spec.channels)
        self.mask = np.ones(nu)
        nm, nf = len(self.spec.machines), len(self.spec.farms)
        self.x_scale = np.array([1 / cfg.speed_scale] * nm + [1 / cfg.speed_scale, 1 / cfg.edot_scale] * nf
                                + [1 / cfg.u_max] * self.n_prior)
        M = np.asarray(self.spec.inertia, dtype=float)
        # stage-cost weights on xs^2 (the observed prior's output is charged through R on the sum, utility)
        self.q = np.concatenate([M / M.mean(), np.tile([cfg.q_wind, 0.0], nf), np.zeros(self.n_prior)])
        self.exploration = 0.0
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.learning = cfg.learn_online
        self.record: list | None = None      # pre-training: (s_k, u_k) of every decision
        self.behaviour = None                # pre-training: a controller that acts instead of the policy
        self.behaviour_labels = False        # pre-training (DAgger): the policy acts, the record gets the behaviour's
        # a controller whose output the critic's decision is added to (a residual policy on it); the critic's
        # taps see only its own correction, the prior is part of the plant it learns. Unobserved (the default),
        # the stage cost charges the correction alone; observed (observe_prior), the sum
        self.prior = prior
        self.reset()

    # -- bookkeeping ----------------------------------------------------------------------------------
    def reset(self) -> None:
        self.s = np.zeros(self.n_s)          # information state of the last decision
        self.calls = 0
        self.decisions = 0
        self.last_u = np.zeros(self.n_u)
        self.applied_as_decided = True       # the plant got the last decision unchanged (see observe_applied)
        self.skipped_updates = 0
        self.J_trace: list[tuple[float, float]] = []
        self.cost_sum = 0.0
        # online learning stays proximal to the policy the run started with
        self.anchor = self.action.copy()
        if self.record is not None:
            self.record.append(None)         # episode boundary
        if getattr(self, "prior", None) is not None:
            self.prior.reset()

    def scale_x(self, state: WideAreaState, prior_u: np.ndarray | None = None) -> np.ndarray:
        """The scaled x of a frame; with :attr:`n_prior` the prior's output ``prior_u`` (pu) after it."""
        x = np.concatenate([state.x_G, state.x_w])
        if x.size != self.n_measured:
            raise ValueError(f"wide-area state has {x.size} entries, this controller expects {self.n_measured} "
                             f"(machines {list(self.spec.machines)}, farms {list(self.spec.farms)})")
        if self.n_prior:
            if prior_u is None:
                raise ValueError("this critic observes its prior: scale_x needs the prior's output (prior_u)")
            x = np.concatenate([x, prior_u])
        return np.clip(x * self.x_scale, -5.0, 5.0)

    def info_state(self, x: np.ndarray, s_prev: np.ndarray, u_prev: np.ndarray, age: float) -> np.ndarray:
        """s_k from the new frame, the previous information state and the last decision."""
        nx, nu = self.n_x, self.n_u
        taps = np.concatenate([u_prev, s_prev[2 * nx:2 * nx + (self.config.u_taps - 1) * nu]])
        return np.concatenate([x, s_prev[:nx], taps, [min(age / AGE_SCALE, 5.0)]])

    def shift(self, s: np.ndarray, xnext: np.ndarray, u: np.ndarray) -> np.ndarray:
        """s_{k+1} predicted from s_k, the predicted frame and u_k (the age assumed unchanged); batched."""
        nx, nu, L = self.n_x, self.n_u, self.config.u_taps
        return np.concatenate([xnext, s[..., :nx], u, s[..., 2 * nx:2 * nx + (L - 1) * nu], s[..., -1:]], axis=-1)

    # -- prediction over the frame's age ---------------------------------------------------------------
    @property
    def step_s(self) -> float:
        """Seconds between decisions: what one identifier step predicts ahead."""
        return self.config.decide_every / self.config.frame_rate

    def predict_present(self, s: np.ndarray, tape: bool = False):
        """The information state predicted toward the present: the identifier rolled forward
        n = min(age / step_s, u_taps) decisions from s (the actions in flight are in the taps; the decisions
        not made yet are 0: with the frames n steps old they have not reached the frames predicted), the two
        newest predicted frames interpolated linearly between whole steps (so that the policy is continuous
        in the age), the taps kept and the age set to 0. Up to an age of ``u_taps`` decisions (the actions in
        flight known) that is the present; older frames are predicted ``u_taps`` decisions only, so the state
        handed on is still that much stale although its age reads 0.
        With ``tape`` also what :meth:`present_vjp` needs. Without ``config.predict``: s itself."""
        if not self.config.predict:
            return (s, None) if tape else s
        nx, nu, L = self.n_x, self.n_u, self.config.u_taps
        s2 = np.atleast_2d(s)
        B = len(s2)
        n_raw = s2[:, -1] * (AGE_SCALE / self.step_s)
        n = np.clip(n_raw, 0.0, float(L))
        k = np.floor(n + 1e-9).astype(int)
        Kr = np.ceil(n - 1e-9).astype(int)          # steps this row needs
        w = np.where(k >= Kr, 0.0, np.clip(n - k, 0.0, 1.0))
        K = int(Kr.max()) if B else 0
        zero = np.zeros((B, nu))
        states, hidden, r = [s2], [], s2
        for _ in range(K):
            d, hm = self.identifier.forward(np.concatenate([r, zero], axis=1))
            hidden.append(hm)
            r = self.shift(r, r[:, :nx] + d, zero)
            states.append(r)
        St = np.stack(states)
        rows = np.arange(B)
        lo, hi = St[k, rows], St[np.minimum(k + 1, Kr), rows]
        out = s2.copy()
        out[:, :2 * nx] = (1 - w)[:, None] * lo[:, :2 * nx] + w[:, None] * hi[:, :2 * nx]
        out[:, -1] = 0.0
        out = out.reshape(s.shape)
        if not tape:
            return out
        inside = (n_raw > 0) & (n_raw < L)
        return out, (St, hidden, k, w, K, Kr, inside, hi - lo)

    def present_vjp(self, tape, g: np.ndarray) -> np.ndarray:
        """g' dP/ds for the rows of g (the gradient with respect to :meth:`predict_present`'s output)."""
        if tape is None:
            return g
        nx, nu, L, ns = self.n_x, self.n_u, self.config.u_taps, self.n_s
        St, hidden, k, w, K, Kr, inside, diff = tape
        g2 = np.atleast_2d(g)
        B, rows = len(g2), np.arange(len(g2))
        acc = np.zeros((K + 1, B, ns))
        acc[k, rows, :2 * nx] += (1 - w)[:, None] * g2[:, :2 * nx]
        acc[np.minimum(k + 1, Kr), rows, :2 * nx] += w[:, None] * g2[:, :2 * nx]
        a = acc[K]
        for j in range(K - 1, -1, -1):          # back through x' = x + f(s, 0) and the shift of the taps
            a_z = self.identifier.input_grad(hidden[j], a[:, :nx])
            a_s = a_z[:, :ns].copy()
            a_s[:, :nx] += a[:, :nx] + a[:, nx:2 * nx]
            a_s[:, 2 * nx:2 * nx + (L - 1) * nu] += a[:, 2 * nx + nu:2 * nx + L * nu]
            a_s[:, -1] += a[:, -1]
            a = a_s + acc[j]
        a = a.copy()
        a[:, 2 * nx:ns - 1] += g2[:, 2 * nx:ns - 1]
        a[:, -1] += inside * (AGE_SCALE / self.step_s) * np.sum(diff[:, :2 * nx] * g2[:, :2 * nx], axis=1)
        return a.reshape(np.shape(g))

    def _present_fn(self):
        return self.predict_present if self.config.predict else None

    @property
    def reach(self) -> float:
        """Largest frame age (in units of the scaled age s[-1]) at which the critic acts: with ``predict``,
        one decision beyond the actions in flight its taps hold ((u_taps + 1) decisions, 0.6 s by default, 0.35 s
        with the six taps of sessions 5-14;
        the last decision is slack for jitter and lost frames, acting on a capped prediction; chosen with the
        evaluation suite in view). Older frames cannot be predicted to the present (the actions that shaped
        them are not in the state). This gate, not the certification, ends the certified range: without it
        the linear check at rest passed `wac-no-wind` at x0.75 at 500 ms, 1.19-1.20x PSS alone's IAE on the
        bus-9 fault (docs/control.md). Without ``predict``: no limit (the latency schedule decides)."""
        if not self.config.predict:
            return math.inf
        return (self.config.u_taps + 1) * self.step_s / AGE_SCALE + 1e-9

    def acting(self, s: np.ndarray) -> np.ndarray:
        """1.0 where the frame age of s is within :attr:`reach`, else 0.0 (per row)."""
        return (np.asarray(s)[..., -1] <= self.reach).astype(float)

    # -- stage cost (eq. 19, made well posed; see the module docstring) -------------------------------
    @property
    def R_learn(self) -> float:
        """The channels' weight the critic learns from (``R_train``, or ``R``)."""
        return self.config.R if self.config.R_train is None else self.config.R_train

    def utility(self, xs: np.ndarray, us: np.ndarray, learn: bool = False) -> float | np.ndarray:
        """The stage cost on the objective's R, or with ``learn`` on the weight learning uses (R_learn).
        ``xs`` is the controller's x (with an observed prior's output: R on the sum us + that output) or the
        spec's entries alone (the yardstick's true state, ``us`` then what the plant got)."""
        R = self.R_learn if learn else self.config.R
        n = xs.shape[-1]
        if n not in (self.n_x, self.n_measured):
            raise ValueError(f"the stage cost takes x of {self.n_x} (this controller's) or {self.n_measured} (the "
                             f"measured state's) entries, got {n}")
        if self.n_prior and n == self.n_x:
            us = us + xs[..., self.prior_x]
        return (xs * xs) @ self.q[:n] + R * np.sum(us * us, axis=-1)

    def utility_grads(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradients of the learning stage cost (R_learn) with respect to the controller's x and u."""
        dx = 2.0 * self.q * xs
        if self.n_prior:
            us = us + xs[..., self.prior_x]
            dx[..., self.prior_x] += 2.0 * self.R_learn * us
        return dx, 2.0 * self.R_learn * us

    def policy(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scaled action us = tanh(y(P(s))) - tanh(y(P(s0))), with the hidden layer and y at P(s) (one row or
        a batch); s0 = the rest state at s's frame age (no deviation, no action in flight), P the prediction
        to the present (:meth:`predict_present`; the identity without ``config.predict``).

        Centred so that the controller is silent at the equilibrium *at every frame age*: a wide-area damper
        must not move the operating point. (Centred at s = 0 instead, a frame age of 50 ms alone gave a
        constant 0.0005-0.0015 pu on the exciters and 0.0013 pu on the farm's Q, which the taps fed back to a
        steady 0.0023 pu; on slow disturbances that bias, not the damping, decided the IAE.)"""
        us, h, y = centred_policy(self.action, s, self._present_fn())
        return us * self.acting(s)[..., None], h, y

    def J(self, s: np.ndarray) -> tuple[float | np.ndarray, np.ndarray]:
        out, h = self.critic.forward(s)
        return (out[..., 0] if self.config.mode == "hdp" else out), h

    # -- online control --------------------------------------------------------------------------------
    def act(self, state: WideAreaState) -> np.ndarray:
        if self.prior is None:
            return self.correction(state)
        u_max = self.config.u_max
        u_prior = np.asarray(self.prior.act(state), dtype=float)
        wanted = self.correction(state, u_prior) + u_prior
        total = np.clip(wanted, -u_max, u_max)
        if np.any(total != wanted):
            # the plant did not get this correction on top of the prior: not a transition under it (online
            # learning skips it, as it does for the supervisor's clipping); pre-training's rows keep the
            # decided correction, the limit is then part of the plant the identifier learns
            self.applied_as_decided = False
        applied = getattr(self.prior, "applied", None)
        if applied is not None:             # a prior with a memory of its inputs (the LQG's prediction) gets the sum
            applied(total)
        return total

    def correction(self, state: WideAreaState, prior_u: np.ndarray | None = None) -> np.ndarray:
        """The critic's own decision (the whole output without a :attr:`prior`); ``prior_u``: the prior's
        output this frame (pu), which an observing critic's x carries."""
        k = self.calls
        self.calls += 1
        if k % self.config.decide_every:
            return self.last_u * self.config.u_max            # between decisions: hold
        if self.learning and self.n_prior:
            raise ValueError("online learning of a critic that observes its prior is not built (the compiled "
                             "update's stage cost has no term for the prior); run it with learning off")
        x = self.scale_x(state, prior_u)
        s = self.info_state(x, self.s, self.last_u, state.age)
        us = np.empty(self.n_u)
        hdp = self.config.mode == "hdp"
        a, c = self.action, self.critic
        if self.learning and self.decisions >= 1 and self.applied_as_decided:
            J = self._learn_compiled(self.s, self.last_u, s, us)
        else:
            self.skipped_updates += self.learning and self.decisions >= 1
            J = _decide(self.config.predict, AGE_SCALE / self.step_s, self.reach, self.n_x, self.n_u,
                        self.config.u_taps, *self._identifier_weights(), a.W1, a.b1, a.W2, a.b2, c.W1, c.b1, c.W2,
                        c.b2, s, us, hdp)
        label = None
        if self.behaviour is not None:     # pre-training: another law drives the plant, the taps record it
            ub = np.clip(np.asarray(self.behaviour.act(state), dtype=float) / self.config.u_max, -1.0, 1.0)
            if self.behaviour_labels:      # or only labels the states the policy visits (DAgger)
                label = ub
            else:
                us = ub
        if self.exploration > 0:
            us = np.clip(us + self.rng.normal(0.0, self.exploration, self.n_u), -1, 1)
        if label is not None:              # the labelling law's memory gets what the plant gets
            self.behaviour.applied(us * self.config.u_max)
        if hdp:
            self.J_trace.append((state.t, J))
        self.cost_sum += float(self.utility(x, us))
        if self.record is not None:
            self.record.append((s, (us if label is None else label).copy(), state.t))
        self.s = s
        self.decisions += 1
        self.last_u = us
        self.applied_as_decided = True
        return us * self.config.u_max

    def observe_applied(self, applied: np.ndarray, commanded: np.ndarray | None) -> None:
        """What the supervisor let through to the plant this frame. Online learning treats the step from one
        decision to the next as a transition under the decided action; when the supervisor scaled it
        (latency schedule, harm detector's ramp), clipped it or switched the WAC off, that transition is not
        one, and the update at the next decision is skipped (counted in ``skipped_updates``)."""
        if commanded is None or not np.allclose(applied, commanded, rtol=1e-9, atol=1e-12):
            self.applied_as_decided = False

    # -- learning --------------------------------------------------------------------------------------
    def predict(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.concatenate([s, u], axis=-1)
        d, h = self.identifier.forward(z)
        return s[..., :self.n_x] + d, h, z

    def identifier_rollout(self, S0: np.ndarray, U: np.ndarray, X: np.ndarray, M: np.ndarray,
                           grads: bool = True) -> tuple[float, dict[str, np.ndarray] | None]:
        """Multi-step prediction loss of the identifier over windows of consecutive decisions, and its gradient
        with respect to the identifier's weights (backpropagation through the rollout).

        S0 (W x n_s): the information state at each window's start; U (W x H x n_u): the actions applied at its
        H decisions (teacher-forced); X (W x H x n_x): the frames received at the H decisions that follow;
        M (W x H): 1 where that frame exists (a window running past its episode's end is masked there). The
        state is rolled as :meth:`predict_present` and :meth:`rollout_gradient` roll it: the identifier's
        frame on top, the taps shifted with the applied action, the age held. Loss: the mean of the squared
        k-step errors over the valid (window, step) pairs and the n_x entries; H = 1 is the one-step MSE."""
        nx, nu, ns, L = self.n_x, self.n_u, self.n_s, self.config.u_taps
        W, H = U.shape[:2]
        n = max(float(M.sum()) * nx, 1.0)
        tape, r, loss = [], S0, 0.0
        for j in range(H):
            z = np.concatenate([r, U[:, j]], axis=1)
            d, h = self.identifier.forward(z)
            xhat = r[:, :nx] + d
            e = (xhat - X[:, j]) * M[:, j, None]
            loss += float(np.vdot(e, e))
            tape.append((z, h, e))
            r = self.shift(r, xhat, U[:, j])
        if not grads:
            return loss / n, None
        g = {k: np.zeros_like(getattr(self.identifier, k)) for k in self.identifier.PARAMS}
        a = np.zeros((W, ns))                       # d loss / d r_{j+1}
        for j in range(H - 1, -1, -1):
            z, h, e = tape[j]
            a_xhat = a[:, :nx] + 2.0 * e / n
            for k, v in self.identifier.param_grads(z, h, a_xhat).items():
                g[k] += v
            a_z = self.identifier.input_grad(h, a_xhat)
            a_s = a_z[:, :ns].copy()
            a_s[:, :nx] += a_xhat + a[:, nx:2 * nx]                        # x^ = x + f; x moves one tap
            a_s[:, 2 * nx:2 * nx + (L - 1) * nu] += a[:, 2 * nx + nu:2 * nx + L * nu]
            a_s[:, -1] += a[:, -1]
            a = a_s
        return loss / n, g

    def rollout_gradient(self, S: np.ndarray, horizon: int, anchor: np.ndarray | None = None,
                         rho: float = 0.0, weights: np.ndarray | None = None,
                         tail_critics: list[MLP] | None = None) -> tuple[dict[str, np.ndarray], float]:
        """Gradient of the mean of Q_H(s) = sum_{j<H} gamma^j c(x^_j, u_j) + gamma^H J(s^_H) over rows of S
        with respect to the action network's weights, the policy acting at every step of the identifier's
        rollout (backpropagation through time, the action-network training of Prokhorov & Wunsch's
        model-based ACDs). H = 1 is the one-step HDP gradient. With the actions in flight in the taps, an
        action shows up in the predicted frames only after the latency: H must span it. ``weights``: one per
        row, the mean of w_b Q_H(s_b) instead (None: all 1). ``tail_critics`` (HDP): more critics of the same
        cost-to-go; the tail is then the largest of J and theirs at each row (a pessimistic tail: the actor can
        lower it only where the critics agree, as clipped double-Q learning does for the same reason)."""
        cfg, nx, nu, ns, L = self.config, self.n_x, self.n_u, self.n_s, self.config.u_taps
        g, B = cfg.gamma, len(S)
        w = np.ones(B) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (B,):
            raise ValueError(f"weights: one per row of S ({B}), got shape {w.shape}")
        wc = w[:, None]
        S0 = np.zeros_like(S)                        # the rest state; the age is constant along the rollout
        S0[:, -1] = S[:, -1]
        S0 = self.predict_present(S0)
        y0, h0 = self.action.forward(S0)
        t0 = np.tanh(y0)
        gate = self.acting(S)[:, None]               # the age is constant along the rollout
        tape, s, total = [], S, 0.0
        for j in range(horizon):
            sp, ptape = self.predict_present(s, tape=True)
            y, ha = self.action.forward(sp)
            u = gate * np.clip(np.tanh(y) - t0, -1.0, 1.0)
            z = np.concatenate([s, u], axis=1)
            d, hm = self.identifier.forward(z)
            tape.append((s, y, ha, u, z, hm, sp, ptape))
            total += g ** j * float(w @ self.utility(s[:, :nx], u, learn=True))
            s = self.shift(s, s[:, :nx] + d, u)
        if cfg.mode == "hdp":       # the tail: J, or the largest of the critics' estimates at each row
            critics = [self.critic, *(tail_critics or [])]
            outs = [c.forward(s) for c in critics]
            Js = np.stack([y[:, 0] for y, _ in outs])
            top = np.argmax(Js, axis=0)
            total += g ** horizon * float(w @ Js[top, np.arange(B)])
            a = sum(g ** horizon * c.input_grad(h, wc * (top == i)[:, None]) for i, (c, (_, h)) in enumerate(zip(critics, outs)))
        else:
            if tail_critics:
                raise ValueError("tail_critics: a pessimistic tail is defined for HDP's scalar J, not DHP's costate")
            lam, _ = self.J(s)
            a = g ** horizon * wc * lam
        grads = {k: np.zeros_like(getattr(self.action, k)) for k in MLP.PARAMS}
        gy0 = np.zeros((B, nu))
        for j in range(horizon - 1, -1, -1):
            s, y, ha, u, z, hm, sp, ptape = tape[j]
            a_xhat = a[:, :nx]
            a_z = self.identifier.input_grad(hm, a_xhat)
            a_s = a_z[:, :ns].copy()
            a_s[:, :nx] += a_xhat + a[:, nx:2 * nx]                         # x^ = x + f; x moves one tap
            a_s[:, 2 * nx:2 * nx + (L - 1) * nu] += a[:, 2 * nx + nu:2 * nx + L * nu]
            a_s[:, -1] += a[:, -1]
            dc_dx, dc_du = self.utility_grads(s[:, :nx], u)
            a_s[:, :nx] += g ** j * wc * dc_dx
            a_u = a_z[:, ns:] + a[:, 2 * nx:2 * nx + nu] + g ** j * wc * dc_du
            if j == 0 and anchor is not None:
                a_u = a_u + 2.0 * rho * wc * (u - anchor)
            a_y = gate * a_u * (1 - np.tanh(y) ** 2)
            for k, v in self.action.param_grads(sp, ha, a_y).items():
                grads[k] += v
            gy0 += gate * a_u
            a = a_s + self.present_vjp(ptape, self.action.input_grad(ha, a_y))
        for k, v in self.action.param_grads(S0, h0, gy0 * (1 - t0 ** 2)).items():
            grads[k] -= v
        return {k: v / B for k, v in grads.items()}, total / B

    def critic_targets(self, S: np.ndarray, U: np.ndarray, S1: np.ndarray) -> np.ndarray:
        """Bootstrapped targets: HDP c + gamma J(s'); DHP the costate recursion (module docstring)."""
        cfg, nx, nu = self.config, self.n_x, self.n_u
        X = S[:, :nx]
        c = self.utility(X, U, learn=True)
        if cfg.mode == "hdp":
            return (c + cfg.gamma * self.J(S1)[0])[:, None]
        dc_dx, dc_du = self.utility_grads(X, U)
        lam1, _ = self.J(S1)
        Up, Ha, Ya = self.policy(S)
        du_ds = (1 - np.tanh(Ya) ** 2)[:, :, None] * self.action.input_jacobian(Ha)          # B x nu x ns
        S0 = np.zeros_like(S)                       # the centre moves with the frame age
        S0[:, -1] = S[:, -1]
        P0, tape0 = self.predict_present(S0, tape=True)
        y0, h0 = self.action.forward(P0)
        dc0 = (1 - np.tanh(y0) ** 2)[:, :, None] * self.action.input_jacobian(h0)
        if cfg.predict:                             # through the prediction to the present: rows of du/ds^ dP/ds
            _, tape = self.predict_present(S, tape=True)
            du_ds = np.stack([self.present_vjp(tape, du_ds[:, i]) for i in range(nu)], axis=1)
            dc0 = np.stack([self.present_vjp(tape0, dc0[:, i]) for i in range(nu)], axis=1)
        du_ds[:, :, -1] -= dc0[:, :, -1]
        du_ds *= self.acting(S)[:, None, None]
        _, hm, _ = self.predict(S, U)
        dm = self.identifier.input_jacobian(hm)                                              # B x nx x (ns+nu)
        # ds'/ds and ds'/du: the predicted frame on top, the rest a shift of the taps
        ns, L = self.n_s, cfg.u_taps
        B = len(S)
        ds_ds = np.zeros((B, ns, ns))
        ds_ds[:, :nx, :] = dm[:, :, :ns]
        ds_ds[:, :nx, :nx] += np.eye(nx)
        ds_ds[:, nx:2 * nx, :nx] = np.eye(nx)
        ds_ds[:, 2 * nx + nu:2 * nx + L * nu, 2 * nx:2 * nx + (L - 1) * nu] = np.eye((L - 1) * nu)
        ds_ds[:, -1, -1] = 1.0
        ds_du = np.zeros((B, ns, nu))
        ds_du[:, :nx, :] = dm[:, :, ns:]
        ds_du[:, 2 * nx:2 * nx + nu, :] = np.eye(nu)
        dc_ds = np.zeros((B, ns))
        dc_ds[:, :nx] = dc_dx
        total = ds_ds + ds_du @ du_ds
        return (dc_ds + (dc_du[:, None, :] @ du_ds)[:, 0]
                + cfg.gamma * (lam1[:, None, :] @ total)[:, 0])

    def learn(self, S: np.ndarray, U: np.ndarray, S1: np.ndarray) -> dict[str, float]:
        """One online update from transitions (s_k, u_k) -> s_{k+1} (rows; the numpy reference of the compiled
        per-decision update): a clipped step of the identifier on its prediction error, of the critic on its
        TD error (HDP) or costate error (DHP), and of the action network down the ``online_horizon``-step
        rollout objective at s_{k+1} (the state of the decision about to be made), with the proximal term
        ``online_rho`` |u - u_anchor(s_{k+1})|^2 towards the policy the run started with."""
        cfg, nx = self.config, self.n_x
        xhat, hm, z = self.predict(S, U)
        e_m = xhat - S1[:, :nx]
        self.identifier.step(self.identifier.param_grads(z, hm, e_m / len(S)), cfg.lr_identifier)
        target = self.critic_targets(S, U, S1)
        out, hc = self.critic.forward(S)
        e_c = out - target
        self.critic.step(self.critic.param_grads(S, hc, e_c / len(S)), cfg.lr_critic)
        anchor = centred_policy(self.anchor, S1, self._present_fn())[0]
        grads, _ = self.rollout_gradient(S1, cfg.online_horizon, anchor, cfg.online_rho)
        self.action.step(grads, cfg.lr_action)
        return {"identifier": float(np.vdot(e_m, e_m)) / e_m.size, "critic": float(np.vdot(e_c, e_c)) / e_c.size}

    def _identifier_weights(self) -> tuple:
        """The identifier as the compiled kernels take it: W1, b1, W2, b2, the aligned identifier's linear part
        Lam and its lags P (_NO_SKIP and 0 for the plain identifier)."""
        i = self.identifier
        if isinstance(i, AlignedIdentifier):
            return i.W1, i.b1, i.W2, i.b2, i.Lam, i.P
        return i.W1, i.b1, i.W2, i.b2, _NO_SKIP, 0

    def _learn_compiled(self, s: np.ndarray, u: np.ndarray, s1: np.ndarray, u_out: np.ndarray) -> float:
        """:meth:`learn` for one transition in compiled code; u_out = the updated policy at s1; returns J(s1)
        (HDP) after the update."""
        cfg, a, c, p = self.config, self.action, self.critic, self.anchor
        return _online_update(cfg.mode == "dhp", s, u, s1, self.n_x, self.n_u, cfg.u_taps, cfg.gamma, self.q,
                              self.R_learn, cfg.lr_identifier, cfg.lr_critic, cfg.lr_action, cfg.online_horizon,
                              cfg.online_rho, cfg.predict, AGE_SCALE / self.step_s, self.reach,
                              *self._identifier_weights(), a.W1, a.b1, a.W2, a.b2, c.W1, c.b1, c.W2, c.b2,
                              p.W1, p.b1, p.W2, p.b2, u_out)

    # -- weights ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        return {f"{net}.{k}": getattr(getattr(self, net), k)
                for net in ("identifier", "action", "critic") for k in getattr(self, net).PARAMS}

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        for name, arr in arrays.items():
            self.state_dict()[name][...] = arr

    @property
    def active_channels(self) -> list[str]:
        """The channels this controller can move (the wind channels are silent without ``wind``)."""
        return [c for c, m in zip(self.channels, self.mask) if m]

    def save(self, path: str | Path, meta: dict | None = None, label: str | None = None,
             fingerprint: str | None = None) -> Path:
        """Weights with their identity (:mod:`wadc.io.weights`): kind "acd", the active channels, the
        configuration, ``label`` (e.g. "wac-no-wind") and the training system's ``fingerprint``."""
        from wadc.io.weights import Weights, save_weights
        if self.prior is not None:
            # the file format has no place for the prior, and the weights alone would load as a whole policy
            raise ValueError(f"{path}: this critic is a correction on a prior ({type(self.prior).__name__}); its "
                             "weights mean nothing without it and saving residual critics is not supported")
        cfg = asdict(self.config)
        cfg["hidden"] = list(cfg["hidden"])
        meta = {**(meta or {}), "spec": self.spec.as_dict()}
        return save_weights(path, Weights("acd", self.state_dict(), cfg, self.active_channels, label, fingerprint,
                                          meta))

    @classmethod
    def load(cls, path: str | Path, label: str | None = None, channels: list[str] | None = None,
             fingerprint: str | None = None) -> "AdaptiveCriticWAC":
        """Load weights saved by :meth:`save`; never executes code from the file. ``label``, ``channels``
        and ``fingerprint``, when given, must match the file's identity (else WeightsError)."""
        from wadc.io.weights import check_config_types, check_identity, load_weights
        path = Path(path)
        w = load_weights(path, kind="acd")
        problems = check_config_types({k: v for k, v in w.config.items() if not (k == "R_train" and v is None)},
                                      asdict(ACDConfig()))
        if problems:
            raise WeightsError(f"{path}: invalid controller configuration: {'; '.join(problems)}")
        try:
            cfg = dict(w.config)
            # weights saved before the field existed were warm-started on the own-speed teacher law
            cfg.setdefault("teacher_areas", False)
            # and acted on the received frame (their action network never saw a predicted state)
            cfg.setdefault("predict", False)
            # and learnt on the objective's R
            cfg.setdefault("R_train", None)
            # and whose identifier was fitted one step ahead
            cfg.setdefault("id_horizon", 1)
            # and whose teacher had gains of 10 on the exciters and the farm's P
            cfg.setdefault("teacher_K_G", 10.0)
            cfg.setdefault("teacher_K_P", 10.0)
            if "hidden" in cfg:
                cfg["hidden"] = tuple(cfg["hidden"])
            config = ACDConfig(**cfg)
            config.validate()
            spec = None
            if "spec" in w.meta:
                raw = w.meta["spec"]
                spec = ACDSpec(**{k: tuple(raw[k]) for k in ("machines", "inertia", "farms", "channels", "areas")
                                  if k in raw})
        except (TypeError, ValueError, KeyError) as exc:
            raise WeightsError(f"{path}: invalid controller configuration ({exc})") from None
        ctrl = cls(config, spec)
        if w.channels != ctrl.active_channels:
            raise WeightsError(f"{path}: header channels {w.channels} disagree with its configuration "
                               f"(wind={config.wind}: {ctrl.active_channels})")
        check_identity(w, path, label=label, channels=channels, fingerprint=fingerprint,
                       what=f"--controller {label}" if label else "this run")
        for name, expected in ctrl.state_dict().items():
            if name not in w.arrays:
                raise WeightsError(f"{path}: missing array '{name}'")
            arr = w.arrays[name]
            if arr.shape != expected.shape:
                raise WeightsError(f"{path}: array '{name}' has shape {arr.shape}, expected {expected.shape}")
            expected[...] = arr
        extra = sorted(set(w.arrays) - set(ctrl.state_dict()))
        if extra:
            raise WeightsError(f"{path}: unexpected arrays {extra} for an adaptive critic")
        ctrl.meta = dict(w.meta)
        ctrl.label = w.label
        return ctrl


# -- compiled online update (one decision, batch of one) ---------------------------------------------------
# The numpy methods above are the reference (batched, used in pre-training and in the tests); these kernels
# do the same arithmetic for a single row without allocating numpy temporaries per operation, so that a
# decision with learning fits the 0.2 ms budget (benchmarks/controller.py). tests/test_acd.py checks them
# against the numpy reference.

@njit(cache=True)
def _tanh(x):
    """math.tanh, bit for bit: the C library's algorithm (fdlibm's s_tanh.c, which glibc uses) on its expm1,
    written out so that the compiled loops call expm1 directly instead of going through tanh's own entry
    (tanh is most of the identifier's cost: 35 per prediction step, thousands per update)."""
    ax = abs(x)
    if ax < 22.0:
        if ax < 2.7755575615628914e-17:      # 2**-55: tanh(x) = x to double precision (and +-0 kept)
            return x * (1.0 + x)
        if ax >= 1.0:
            z = 1.0 - 2.0 / (math.expm1(2.0 * ax) + 2.0)
        else:
            t = math.expm1(-2.0 * ax)
            z = -t / (t + 2.0)
    elif ax != ax:
        return x + x
    else:
        z = 1.0 - 1e-300
    return z if x >= 0.0 else -z


@njit(cache=True)
def _affine(W, x, b, out):
    """out = b + W x, each row summed over the columns in order (as one loop per row would), four rows side by
    side: their sums are independent, so the additions overlap instead of waiting on one another (the same
    numbers as the plain loop, bit for bit, at several times its speed). x may be shorter than W's rows: the
    inputs beyond it are zeros (adding W[i, j] * 0 leaves a sum as it is)."""
    n, m = W.shape[0], min(W.shape[1], x.size)
    i = 0
    while i + 4 <= n:
        a0, a1, a2, a3 = b[i], b[i + 1], b[i + 2], b[i + 3]
        for j in range(m):
            xj = x[j]
            a0 += W[i, j] * xj
            a1 += W[i + 1, j] * xj
            a2 += W[i + 2, j] * xj
            a3 += W[i + 3, j] * xj
        out[i], out[i + 1], out[i + 2], out[i + 3] = a0, a1, a2, a3
        i += 4
    while i < n:
        a = b[i]
        for j in range(m):
            a += W[i, j] * x[j]
        out[i] = a
        i += 1


@njit(cache=True)
def _fwd(W1, b1, W2, b2, x, h, y):
    """y = W2 tanh(W1 x + b1) + b2, h the hidden layer; x may be a prefix of the inputs (the rest zero)."""
    _affine(W1, x, b1, h)
    for i in range(h.size):
        h[i] = _tanh(h[i])
    _affine(W2, h, b2, y)


@njit(cache=True)
def _transposed(W):
    WT = np.empty((W.shape[1], W.shape[0]))
    for i in range(W.shape[0]):
        for j in range(W.shape[1]):
            WT[j, i] = W[i, j]
    return WT


@njit(cache=True)
def _fwd_t(W1T, b1, W2, b2, x, h, y):
    """:func:`_fwd` from the first layer's transpose W1T (contiguous in the hidden units: the sum of every
    hidden unit advances one input at a time, vectorised across the units, in the order of the plain loop,
    bit for bit). For the identifier, whose weights stay put over the many predictions of one update."""
    nh = W1T.shape[1]
    for i in range(nh):
        h[i] = b1[i]
    for j in range(min(W1T.shape[0], x.size)):
        xj = x[j]
        for i in range(nh):
            h[i] += W1T[j, i] * xj
    for i in range(nh):
        h[i] = _tanh(h[i])
    _affine(W2, h, b2, y)


@njit(cache=True)
def _back(W1, W2, h, dy, da, dx):
    """da = (W2' dy) (1 - h^2) and dx = W1' da (the gradient of dy . y at the hidden layer and the input;
    dx may be shorter than the input: its first entries). Accumulated row by row of W (contiguous, vectorised)
    in the order a sum per element would take."""
    nh, ni = W1.shape[0], min(W1.shape[1], dx.size)
    for i in range(nh):
        da[i] = 0.0
    for k in range(W2.shape[0]):
        dk = dy[k]
        for i in range(nh):
            da[i] += W2[k, i] * dk
    for i in range(nh):
        da[i] = da[i] * (1.0 - h[i] * h[i])
    for j in range(dx.size):          # inputs beyond W1's columns (a narrower first layer) have no gradient here
        dx[j] = 0.0
    for i in range(nh):
        di = da[i]
        for j in range(ni):
            dx[j] += W1[i, j] * di


@njit(cache=True)
def _accumulate(gW1, gb1, gW2, gb2, x, h, da, dy, sign):
    for i in range(gW2.shape[0]):
        gb2[i] += sign * dy[i]
        for j in range(gW2.shape[1]):
            gW2[i, j] += sign * dy[i] * h[j]
    for i in range(gW1.shape[0]):
        gb1[i] += sign * da[i]
        for j in range(gW1.shape[1]):
            gW1[i, j] += sign * da[i] * x[j]


@njit(cache=True)
def _sgd(W1, b1, W2, b2, gW1, gb1, gW2, gb2, lr, clip, Lam, gLam):
    """MLP.step: a gradient step with the norm of the whole gradient clipped (loops in the order of
    numba's np.sum and of the array expressions they replace, without their temporaries). Lam, gLam: a further
    weight in the same clipped step (the aligned identifier's linear part; _NO_SKIP for none)."""
    n = _sumsq(gW1) + _sumsq(gb1.reshape(1, -1)) + _sumsq(gW2) + _sumsq(gb2.reshape(1, -1)) + _sumsq(gLam)
    n = math.sqrt(n)
    scale = lr * (clip / n if n > clip else 1.0)
    _descend(W1, gW1, scale)
    _descend(b1.reshape(1, -1), gb1.reshape(1, -1), scale)
    _descend(W2, gW2, scale)
    _descend(b2.reshape(1, -1), gb2.reshape(1, -1), scale)
    _descend(Lam, gLam, scale)


@njit(cache=True)
def _sumsq(g):
    acc = 0.0
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            acc += g[i, j] * g[i, j]
    return acc


@njit(cache=True)
def _descend(w, g, scale):
    """w -= scale g in place (2-D; a vector as one row)."""
    for i in range(w.shape[0]):
        for j in range(w.shape[1]):
            w[i, j] -= scale * g[i, j]


@njit(cache=True)
def _param_step(W1, b1, W2, b2, x, h, dy, lr, clip, Lam, gLam):
    """One clipped step on dy . y(x) (a single row: dy is the output error); Lam, gLam: a further weight and its
    gradient in the same clipped step (:func:`_sgd`)."""
    da = np.empty(W1.shape[0])
    _back(W1, W2, h, dy, da, np.empty(0))              # the input's gradient is not needed
    gW1, gb1 = np.zeros_like(W1), np.zeros_like(b1)
    gW2, gb2 = np.zeros_like(W2), np.zeros_like(b2)
    _accumulate(gW1, gb1, gW2, gb2, x, h, da, dy, 1.0)
    _sgd(W1, b1, W2, b2, gW1, gb1, gW2, gb2, lr, clip, Lam, gLam)


_NO_SKIP = np.zeros((0, 1))      # the plain identifier's (absent) linear part, for the kernels' Lam argument


@njit(cache=True)
def _alignment(age, spa, P, L, nx, nu, ns):
    """AlignedIdentifier._alignment for one scaled frame age: for lag j the two terms 2j (weight 1 - f) and
    2j + 1 (weight f), each the first column in z of the decision it reads (-1: past the taps) and its weight."""
    a = age * spa
    d = int(math.floor(a + 1e-9))
    f = a - d
    cols, wts = np.empty(2 * P, np.int64), np.empty(2 * P)
    for j in range(P):
        for shift in range(2):
            i = d + j + shift
            m = 2 * j + shift
            wts[m] = f if shift else 1.0 - f
            cols[m] = ns if i == 0 else (2 * nx + (i - 1) * nu if i <= L else -1)
    return cols, wts


@njit(cache=True)
def _skip(Lam, P, age, spa, nx, nu, L, ns):
    """The aligned identifier's linear part as one matrix on z = [s, u] at a frame age (held along a rollout):
    Le z = Lam[:, :-1] F(z) (nx x (ns + nu)); empty for the plain identifier (P = 0), whose kernels skip it."""
    if P == 0:
        return np.empty((0, 0))
    Le = np.zeros((nx, ns + nu))
    for i in range(nx):
        for j in range(2 * nx):
            Le[i, j] = Lam[i, j]
    cols, wts = _alignment(age, spa, P, L, nx, nu, ns)
    for m in range(2 * P):
        if cols[m] >= 0:
            lag = 2 * nx + (m // 2) * nu
            for i in range(nx):
                for c in range(nu):
                    Le[i, cols[m] + c] += wts[m] * Lam[i, lag + c]
    return Le


@njit(cache=True)
def _skip_fwd(Le, Lam, z, y):
    """y += Le z + the linear part's constant (z may be a prefix of [s, u]: the rest zero)."""
    m = min(Le.shape[1], z.size)
    last = Lam.shape[1] - 1
    for i in range(y.size):
        acc = 0.0
        for j in range(m):
            acc += Le[i, j] * z[j]
        y[i] = (y[i] + acc) + Lam[i, last]


@njit(cache=True)
def _skip_back(Le, a, dx):
    """dx += Le' a (the linear part's input gradient; dx may be a prefix of z's)."""
    m = min(Le.shape[1], dx.size)
    for i in range(a.size):
        ai = a[i]
        for j in range(m):
            dx[j] += Le[i, j] * ai


@njit(cache=True)
def _identifier_step(iW1, ib1, iW2, ib2, Lam, P, spa, nx, nu, L, z, h, e, lr, clip):
    """One clipped step of the identifier on e . d(z) (:func:`_param_step` with the aligned identifier's linear
    part, gradient e [F(z); 1]', in the same clipped step)."""
    if P == 0:
        _param_step(iW1, ib1, iW2, ib2, z, h, e, lr, clip, np.zeros((0, 1)), np.zeros((0, 1)))
        return
    ns = z.size - nu
    nf = Lam.shape[1] - 1
    F = np.zeros(nf + 1)
    F[:2 * nx] = z[:2 * nx]
    cols, wts = _alignment(z[ns - 1], spa, P, L, nx, nu, ns)
    for m in range(2 * P):
        if cols[m] >= 0:
            lag = 2 * nx + (m // 2) * nu
            for c in range(nu):
                F[lag + c] += wts[m] * z[cols[m] + c]
    F[nf] = 1.0
    gLam = np.empty_like(Lam)
    for i in range(nx):
        for j in range(nf + 1):
            gLam[i, j] = e[i] * F[j]
    _param_step(iW1, ib1, iW2, ib2, z, h, e, lr, clip, Lam, gLam)


@njit(cache=True)
def _policy(aW1, ab1, aW2, ab2, s, ha, ya, t0, u):
    _fwd(aW1, ab1, aW2, ab2, s, ha, ya)
    for i in range(u.size):
        u[i] = min(1.0, max(-1.0, _tanh(ya[i]) - t0[i]))


@njit(cache=True)
def _present(predict, iW1T, ib1, iW2, ib2, Lam, P, s, nx, nu, L, spa, St, Hm, out):
    """AdaptiveCriticWAC.predict_present for one row (spa: identifier steps per unit of the scaled age; iW1T
    the identifier's first layer transposed, :func:`_fwd_t`; Lam, P: the aligned identifier's linear part and
    lags, _NO_SKIP and 0 for the plain one); out = P(s), St[0..K] and Hm[0..K-1] its tape.
    Returns (k, w, K, inside) for :func:`_present_vjp`."""
    ns = s.size
    out[:] = s
    if not predict:
        return 0, 0.0, 0, False
    n_raw = s[ns - 1] * spa
    n = min(max(n_raw, 0.0), float(L))
    k = int(math.floor(n + 1e-9))
    K = int(math.ceil(n - 1e-9))
    w = 0.0 if k >= K else min(max(n - k, 0.0), 1.0)
    St[0] = s
    Le = _skip(Lam, P, s[ns - 1], spa, nx, nu, L, ns)
    for j in range(K):
        r, nxt = St[j], St[j + 1]
        # the identifier at [r, 0] (the decisions not made yet are zero inputs: only r's columns), its
        # increment written where x' goes
        _fwd_t(iW1T, ib1, iW2, ib2, r, Hm[j], nxt[:nx])
        if P:
            _skip_fwd(Le, Lam, r, nxt[:nx])
        for i in range(nx):
            nxt[i] = r[i] + nxt[i]
        nxt[nx:2 * nx] = r[:nx]
        nxt[2 * nx:2 * nx + nu] = 0.0
        nxt[2 * nx + nu:2 * nx + L * nu] = r[2 * nx:2 * nx + (L - 1) * nu]
        nxt[ns - 1] = r[ns - 1]
    hi = min(k + 1, K)
    for i in range(2 * nx):
        out[i] = (1.0 - w) * St[k, i] + w * St[hi, i]
    out[ns - 1] = 0.0
    return k, w, K, (n_raw > 0.0) and (n_raw < L)


@njit(cache=True)
def _present_vjp(predict, iW1, iW2, Lam, P, St, Hm, k, w, K, inside, spa, g, nx, nu, L, out):
    """AdaptiveCriticWAC.present_vjp for one row: out = g' dP/ds."""
    ns = g.size
    if not predict:
        out[:] = g
        return
    hi = min(k + 1, K)
    Le = _skip(Lam, P, St[0, ns - 1], spa, nx, nu, L, ns)
    a, b = np.zeros(ns), np.empty(ns)
    da = np.empty(iW1.shape[0])
    for j in range(K, -1, -1):
        if j < K:                   # back through x' = x + f(s, 0) and the shift of the taps
            _back(iW1, iW2, Hm[j], a[:nx], da, b)       # s's columns only: the zero actions need no gradient
            if P:
                _skip_back(Le, a[:nx], b)
            for i in range(nx):
                b[i] += a[i] + a[nx + i]
            for i in range((L - 1) * nu):
                b[2 * nx + i] += a[2 * nx + nu + i]
            b[ns - 1] += a[ns - 1]
            a, b = b, a
        if j == k:
            for i in range(2 * nx):
                a[i] += (1.0 - w) * g[i]
        if j == hi:
            for i in range(2 * nx):
                a[i] += w * g[i]
    for i in range(2 * nx, ns - 1):
        a[i] += g[i]
    if inside:
        acc = 0.0
        for i in range(2 * nx):
            acc += (St[hi, i] - St[k, i]) * g[i]
        a[ns - 1] += spa * acc
    out[:] = a


@njit(cache=True)
def _centre(predict, iW1T, ib1, iW2, ib2, Lam, P, aW1, ab1, aW2, ab2, age, nx, nu, L, spa, St, Hm, p0):
    """The policy's centre: (h0, y0) of the action network at p0 = P(s0), s0 the rest state at the scaled
    frame age ``age``; St, Hm: the prediction's tape. Returns (h0, y0, k, w, K, inside)."""
    s0 = np.zeros(p0.size)
    s0[p0.size - 1] = age
    k, w, K, inside = _present(predict, iW1T, ib1, iW2, ib2, Lam, P, s0, nx, nu, L, spa, St, Hm, p0)
    h0, y0 = np.empty(aW1.shape[0]), np.empty(aW2.shape[0])
    _fwd(aW1, ab1, aW2, ab2, p0, h0, y0)
    return h0, y0, k, w, K, inside


@njit(cache=True)
def _online_update(dhp, s, u, s1, nx, nu, L, gamma, q, R, lr_i, lr_c, lr_a, H, rho, predict, spa, reach,
                   iW1, ib1, iW2, ib2, iLam, P, aW1, ab1, aW2, ab2, cW1, cb1, cW2, cb2, pW1, pb1, pW2, pb2, u_out):
    """AdaptiveCriticWAC.learn for one transition (s, u) -> s1, in place; u_out = the updated policy at s1.
    Returns J(s1) after the update (HDP; 0 for DHP).

    Predictions are reused where they are the same numbers: after the identifier's step (the first thing
    done) the identifier is fixed, so P(s0) at a frame age, predicted once, serves every later centre at that
    age (the DHP target's, the action step's, the decision's; ages compared exactly, a lost frame or jitter
    changes the age and the centre is predicted again), and the action step's first rollout state is s1, whose
    prediction the decision after it uses (the action step changes only the action network)."""
    ns = s.size
    hi, ha_n, hc = iW1.shape[0], aW1.shape[0], cW1.shape[0]
    nc = cW2.shape[0]
    St, Hm = np.empty((L + 1, ns)), np.empty((max(L, 1), hi))
    St0, Hm0 = np.empty((L + 1, ns)), np.empty((max(L, 1), hi))
    ps, p0 = np.empty(ns), np.empty(ns)
    have_p0 = False                  # p0 holds P(s0) at s1's frame age
    have_ps = False                  # ps holds P(s1)
    # 1. identifier: one step on the newest transition
    z = np.empty(ns + nu)
    z[:ns] = s
    z[ns:] = u
    hm = np.empty(hi)
    d = np.empty(nx)
    _fwd(iW1, ib1, iW2, ib2, z, hm, d)
    if P:
        _skip_fwd(_skip(iLam, P, s[ns - 1], spa, nx, nu, L, ns), iLam, z, d)
    e = s[:nx] + d - s1[:nx]
    _identifier_step(iW1, ib1, iW2, ib2, iLam, P, spa, nx, nu, L, z, hm, e, lr_i, 1.0)
    iW1T = _transposed(iW1)          # the identifier is fixed from here on
    # 2. critic: TD(0) (HDP) or the costate recursion (DHP)
    x = s[:nx]
    hcv = np.empty(hc)
    out1 = np.empty(nc)
    _fwd(cW1, cb1, cW2, cb2, s1, hcv, out1)
    target = np.empty(nc)
    if not dhp:
        c = np.sum(q * x * x) + R * np.sum(u * u)
        target[0] = c + gamma * out1[0]
    else:
        lam1 = out1
        h0, y0, k0, w0, K0, in0 = _centre(predict, iW1T, ib1, iW2, ib2, iLam, P, aW1, ab1, aW2, ab2, s[ns - 1], nx, nu, L,
                                          spa, St0, Hm0, p0)
        have_p0 = s1[ns - 1] == s[ns - 1]
        t0 = np.tanh(y0)
        k1, w1, K1, in1 = _present(predict, iW1T, ib1, iW2, ib2, iLam, P, s, nx, nu, L, spa, St, Hm, ps)
        hav, yav, up = np.empty(ha_n), np.empty(nu), np.empty(nu)
        _policy(aW1, ab1, aW2, ab2, ps, hav, yav, t0, up)
        # du/ds = diag(1 - tanh(y)^2) W2 diag(1 - h^2) W1 dP/ds, less the centre's dependence on the age
        dup = ((aW2 * (1.0 - hav * hav)) @ aW1) * (1.0 - np.tanh(yav) ** 2).reshape(nu, 1)
        dc0 = ((aW2 * (1.0 - h0 * h0)) @ aW1) * (1.0 - t0 * t0).reshape(nu, 1)
        _fwd_t(iW1T, ib1, iW2, ib2, z, hm, d)                    # the identifier after its step
        dm = np.zeros((nx, ns + nu))                             # the identifier's Jacobian at z
        dm[:, :iW1.shape[1]] = (iW2 * (1.0 - hm * hm)) @ iW1
        if P:
            dm += _skip(iLam, P, s[ns - 1], spa, nx, nu, L, ns)
        lx = lam1[:nx]
        ld = lx @ dm
        r = ld[:ns].copy()                                       # lam1' ds'/ds
        r[:nx] += lx + lam1[nx:2 * nx]
        r[2 * nx:2 * nx + (L - 1) * nu] += lam1[2 * nx + nu:2 * nx + L * nu]
        r[ns - 1] += lam1[ns - 1]
        w = ld[ns:] + lam1[2 * nx:2 * nx + nu]                  # lam1' ds'/du
        v = 2.0 * R * u + gamma * w
        # v' du/ds: the vjp is linear in its cotangent, so one pass through the prediction with v' du/dP
        # (and one through the centre's) instead of one per channel
        vds = np.empty(ns)
        row = np.empty(ns)
        _present_vjp(predict, iW1, iW2, iLam, P, St, Hm, k1, w1, K1, in1, spa, v @ dup, nx, nu, L, vds)
        _present_vjp(predict, iW1, iW2, iLam, P, St0, Hm0, k0, w0, K0, in0, spa, v @ dc0, nx, nu, L, row)
        vds[ns - 1] -= row[ns - 1]
        if s[ns - 1] > reach:                                   # beyond the reach: silent
            vds[:] = 0.0
        target[:] = vds + gamma * r
        target[:nx] += 2.0 * q * x
    out = np.empty(nc)
    _fwd(cW1, cb1, cW2, cb2, s, hcv, out)
    _param_step(cW1, cb1, cW2, cb2, s, hcv, out - target, lr_c, 1.0, np.zeros((0, 1)), np.zeros((0, 1)))
    # 3. action: the H-step rollout gradient at s1, proximal to the anchor policy (pW) at s1
    if lr_a > 0.0 and s1[ns - 1] <= reach:                     # beyond the reach the gradient is 0
        _action_step(dhp, s1, nx, nu, L, gamma, q, R, lr_a, H, rho, predict, spa, iW1, ib1, iW2, ib2, iLam, P, iW1T,
                     aW1, ab1, aW2, ab2, cW1, cb1, cW2, cb2, pW1, pb1, pW2, pb2, p0, have_p0, ps)
        have_p0 = have_ps = True
    # the decision at s1 with the updated weights, and J(s1) for the trace
    if s1[ns - 1] > reach:
        u_out[:] = 0.0
    else:
        if not have_p0:
            s0 = np.zeros(ns)
            s0[ns - 1] = s1[ns - 1]
            _present(predict, iW1T, ib1, iW2, ib2, iLam, P, s0, nx, nu, L, spa, St0, Hm0, p0)
        if not have_ps:
            _present(predict, iW1T, ib1, iW2, ib2, iLam, P, s1, nx, nu, L, spa, St, Hm, ps)
        h0, y0 = np.empty(ha_n), np.empty(nu)
        _fwd(aW1, ab1, aW2, ab2, p0, h0, y0)
        _policy(aW1, ab1, aW2, ab2, ps, np.empty(ha_n), np.empty(nu), np.tanh(y0), u_out)
    if dhp:
        return 0.0
    _fwd(cW1, cb1, cW2, cb2, s1, hcv, out)
    return out[0]


@njit(cache=True)
def _action_step(dhp, s1, nx, nu, L, gamma, q, R, lr_a, H, rho, predict, spa, iW1, ib1, iW2, ib2, iLam, P, iW1T,
                 aW1, ab1, aW2, ab2, cW1, cb1, cW2, cb2, pW1, pb1, pW2, pb2, p0, have_p0, ps1):
    """One clipped step of the action network down the H-step rollout objective at s1 (rollout_gradient for
    one row), with the proximal term towards the anchor policy (pW); iW1T = iW1 transposed. p0 = P(s0) at
    s1's frame age: given (``have_p0``) or predicted into it; on return ps1 = P(s1) (the identifier is not
    changed here, so the decision after the step reuses both)."""
    ns = s1.size
    hi, ha_n, hc = iW1.shape[0], aW1.shape[0], cW1.shape[0]
    d = np.empty(nx)
    hcv, out = np.empty(hc), np.empty(cW2.shape[0])
    if not have_p0:
        s0 = np.zeros(ns)
        s0[ns - 1] = s1[ns - 1]
        _present(predict, iW1T, ib1, iW2, ib2, iLam, P, s0, nx, nu, L, spa, np.empty((L + 1, ns)),
                 np.empty((max(L, 1), hi)), p0)
    # the age is constant along the rollout: one centre for the anchor and one for the policy, both at p0
    ph0, py0 = np.empty(ha_n), np.empty(nu)
    _fwd(pW1, pb1, pW2, pb2, p0, ph0, py0)
    pt0 = np.tanh(py0)
    h0, y0 = np.empty(ha_n), np.empty(nu)
    _fwd(aW1, ab1, aW2, ab2, p0, h0, y0)
    t0 = np.tanh(y0)
    Ss, Ps = np.empty((H + 1, ns)), np.empty((H, ns))
    PSt, PHm = np.empty((H, L + 1, ns)), np.empty((H, max(L, 1), hi))
    Pk, Pw, PK, Pin = np.empty(H, np.int64), np.empty(H), np.empty(H, np.int64), np.empty(H, np.bool_)
    Ys, Hs, Us = np.empty((H, nu)), np.empty((H, ha_n)), np.empty((H, nu))
    Zs, Ms = np.empty((H, ns + nu)), np.empty((H, hi))
    Ss[0] = s1
    Le = _skip(iLam, P, s1[ns - 1], spa, nx, nu, L, ns)        # the age is held along the rollout
    for j in range(H):
        sj = Ss[j]
        Pk[j], Pw[j], PK[j], Pin[j] = _present(predict, iW1T, ib1, iW2, ib2, iLam, P, sj, nx, nu, L, spa, PSt[j], PHm[j],
                                               Ps[j])
        _policy(aW1, ab1, aW2, ab2, Ps[j], Hs[j], Ys[j], t0, Us[j])
        Zs[j, :ns] = sj
        Zs[j, ns:] = Us[j]
        _fwd_t(iW1T, ib1, iW2, ib2, Zs[j], Ms[j], d)
        if P:
            _skip_fwd(Le, iLam, Zs[j], d)
        nxt = Ss[j + 1]
        for i in range(nx):
            nxt[i] = sj[i] + d[i]
        nxt[nx:2 * nx] = sj[:nx]
        nxt[2 * nx:2 * nx + nu] = Us[j]
        nxt[2 * nx + nu:2 * nx + L * nu] = sj[2 * nx:2 * nx + (L - 1) * nu]
        nxt[ns - 1] = sj[ns - 1]
    ps1[:] = Ps[0]
    anchor = np.empty(nu)
    _policy(pW1, pb1, pW2, pb2, Ps[0], np.empty(ha_n), np.empty(nu), pt0, anchor)
    gH = gamma ** H
    a = np.empty(ns)
    _fwd(cW1, cb1, cW2, cb2, Ss[H], hcv, out)
    if not dhp:
        dac = np.empty(hc)
        _back(cW1, cW2, hcv, np.ones(1), dac, a)
        a *= gH
    else:
        a[:] = gH * out
    gW1, gb1 = np.zeros_like(aW1), np.zeros_like(ab1)
    gW2, gb2 = np.zeros_like(aW2), np.zeros_like(ab2)
    gy0 = np.zeros(nu)
    a_z, dam, a_s, a_u = np.empty(ns + nu), np.empty(hi), np.empty(ns), np.empty(nu)
    a_y, daa, a_sa, a_sp = np.empty(nu), np.empty(ha_n), np.empty(ns), np.empty(ns)
    for j in range(H - 1, -1, -1):
        sj, uj = Ss[j], Us[j]
        cj = gamma ** j * 2.0
        _back(iW1, iW2, Ms[j], a[:nx], dam, a_z)
        if P:
            _skip_back(Le, a[:nx], a_z)
        # a_s: the gradient at s_j (x^ = x + f; x moves one tap; the stage cost's dc/dx)
        for i in range(ns):
            a_s[i] = a_z[i]
        for i in range(nx):
            a_s[i] += (a[i] + a[nx + i]) + cj * q[i] * sj[i]
        for i in range((L - 1) * nu):
            a_s[2 * nx + i] += a[2 * nx + nu + i]
        a_s[ns - 1] += a[ns - 1]
        # a_u: at u_j (through the identifier, into the taps, the stage cost's dc/du, the proximal term)
        cR = cj * R
        for i in range(nu):
            a_u[i] = (a_z[ns + i] + a[2 * nx + i]) + cR * uj[i]
        if j == 0:
            for i in range(nu):
                a_u[i] += 2.0 * rho * (uj[i] - anchor[i])
        for i in range(nu):
            th = _tanh(Ys[j, i])
            a_y[i] = a_u[i] * (1.0 - th * th)
        _back(aW1, aW2, Hs[j], a_y, daa, a_sa)
        _accumulate(gW1, gb1, gW2, gb2, Ps[j], Hs[j], daa, a_y, 1.0)
        _present_vjp(predict, iW1, iW2, iLam, P, PSt[j], PHm[j], Pk[j], Pw[j], PK[j], Pin[j], spa, a_sa, nx, nu, L, a_sp)
        for i in range(nu):
            gy0[i] += a_u[i]
        for i in range(ns):
            a[i] = a_s[i] + a_sp[i]
    dy0 = gy0 * (1.0 - t0 * t0)
    da0 = np.empty(ha_n)
    _back(aW1, aW2, h0, dy0, da0, a_sa)
    _accumulate(gW1, gb1, gW2, gb2, p0, h0, da0, dy0, -1.0)
    _sgd(aW1, ab1, aW2, ab2, gW1, gb1, gW2, gb2, lr_a, 1.0, np.zeros((0, 1)), np.zeros((0, 1)))


@njit(cache=True)
def _decide(predict, spa, reach, nx, nu, L, iW1, ib1, iW2, ib2, iLam, P, aW1, ab1, aW2, ab2, cW1, cb1, cW2, cb2, s, u_out,
            want_J):
    """The policy at s (and J(s) when want_J): a decision without learning."""
    ns, hi = s.size, iW1.shape[0]
    if s[ns - 1] > reach:                                       # beyond the reach: silent, nothing to predict
        u_out[:] = 0.0
    else:
        St, Hm, p = np.empty((L + 1, ns)), np.empty((max(L, 1), hi)), np.empty(ns)
        iW1T = _transposed(iW1)
        h0, y0, _, _, _, _ = _centre(predict, iW1T, ib1, iW2, ib2, iLam, P, aW1, ab1, aW2, ab2, s[ns - 1], nx, nu, L, spa,
                                     St, Hm, p)
        _present(predict, iW1T, ib1, iW2, ib2, iLam, P, s, nx, nu, L, spa, St, Hm, p)
        _policy(aW1, ab1, aW2, ab2, p, np.empty(aW1.shape[0]), np.empty(u_out.size), np.tanh(y0), u_out)
    if not want_J:
        return 0.0
    out = np.empty(cW2.shape[0])
    _fwd(cW1, cb1, cW2, cb2, s, np.empty(cW1.shape[0]), out)
    return out[0]


@dataclass
class TeacherLaw:
    """Energy-based proportional damping law, the warm start's teacher (and the `teacher` baseline).

    Makes the energy derivative of eqs. 11 and 13 more negative: dVt_i = +K_G omega~_i (the PSS sign),
    dP = -K_P omega~_j (farm against the COI), dQ = -K_Q Edot/E; channels as in the controller's spec.

    ``areas``: omega~_i on exciter i is then its area's inertia-weighted speed against the COI (the
    coherent group's, ``spec.areas``), not the machine's own. The wide-area signal then carries the
    inter-area swing only: the local modes (machines of one area against each other) cancel in it and are
    left to the local PSSs. Fed a machine's own speed through 100-200 ms of latency, the law lowers the
    local modes' damping (on kundur-wind at 150 ms below PSS alone's inter-area 0.133 above x0.55 of its
    gain), which is what limited the latency schedule there; on area signals it is certified at full gain
    up to 200 ms (docs/control.md). Needs at least two areas (with one, the signal is zero by definition).
    ``local_age`` > 0 feeds each machine's own speed back for fresh frames (below that age; area signals from
    twice it), where the latency does not spoil the local modes: an option (docs/critic-experiments.md, session 9).
    """

    K_G: float = 10.0
    K_P: float = 10.0
    K_Q: float = 0.02
    u_max: float = 0.1
    wind: bool = True
    spec: ACDSpec | None = None
    channels: list[str] = field(default_factory=list)
    areas: bool = False
    # s (with ``areas``): frames up to this age drive each exciter with its own speed (the local modes fed back
    # too), frames of twice this age or older with its area's; linear in the age in between
    local_age: float = 0.0

    def __post_init__(self):
        self.spec = self.spec or default_spec(self.wind)
        self.channels = list(self.spec.channels)
        self._gen = [i for i, c in enumerate(self.channels) if c.endswith(".exc.vaux")]
        self._machine = [list(self.spec.machines).index(self.channels[i].split(".")[0]) for i in self._gen]
        n = len(self.spec.machines)
        self._S = np.eye(n)
        if self.areas:
            if len(set(self.spec.areas)) < 2:
                raise ValueError(f"teacher law on area signals: the machines {list(self.spec.machines)} need at "
                                 f"least two control areas (their buses' 'area'), got {list(self.spec.areas)}")
            M = np.asarray(self.spec.inertia, dtype=float)
            a = np.asarray(self.spec.areas)
            self._S = np.array([np.where(a == a[i], M, 0.0) / M[a == a[i]].sum() for i in range(n)])

    @classmethod
    def from_config(cls, config: ACDConfig, spec: ACDSpec | None = None) -> "TeacherLaw":
        """The law a critic of this configuration is warm-started on: its ``teacher_areas`` (area signals need
        two areas in ``spec``, else own speeds), ``teacher_local_age``, gains and ``u_max``. Pre-training and
        the `teacher` row of a study both build it here, so that row is the critics' initialisation."""
        spec = spec or default_spec(config.wind)
        areas = bool(config.teacher_areas and len(set(spec.areas)) >= 2)
        return cls(wind=config.wind, spec=spec, u_max=config.u_max, areas=areas,
                   local_age=config.teacher_local_age if areas else 0.0, K_G=config.teacher_K_G,
                   K_P=config.teacher_K_P)

    def reset(self) -> None:
        pass

    def own_weight(self, age: float) -> float:
        """The weight of the machine's own speed against its area's in exciter i's signal."""
        if not self.areas:
            return 1.0
        if self.local_age <= 0:
            return 0.0
        return float(np.clip(2.0 - age / self.local_age, 0.0, 1.0))

    def law(self, x_G: np.ndarray, x_w: np.ndarray, age: float = math.inf) -> np.ndarray:
        u = np.zeros(len(self.channels))
        x_G = np.asarray(x_G)
        b = self.own_weight(age)
        signal = self._S @ x_G if b == 0 else b * x_G + (1 - b) * (self._S @ x_G)
        u[self._gen] = self.K_G * signal[self._machine]
        if self.wind:
            for j, f in enumerate(self.spec.farms):
                u[self.channels.index(f"{f}.dp_wac")] = -self.K_P * x_w[2 * j]
                u[self.channels.index(f"{f}.dq_wac")] = -self.K_Q * x_w[2 * j + 1]
        return np.clip(u, -self.u_max, self.u_max)

    def act(self, state: WideAreaState) -> np.ndarray:
        return self.law(state.x_G, state.x_w, state.age)
