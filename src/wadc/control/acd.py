"""The paper's intelligent wide-area controller: an adaptive critic design (Section IV, Table I, eqs. 15-19).

Three feed-forward networks (one tanh hidden layer, linear output, eqs. 15-17), inputs through tapped
delay lines of two taps (shared/reference/adaptive_critic.md, "Dimensions in Table I"):

    identifier (WANNID)  [x(t), x(t-1), u(t), u(t-1)] (24) -> 35 -> x(t+1) (6)   (predicts the increment)
    action               [x(t), x(t-1)] (12)               -> 25 -> u(t) (6)     u = u_max tanh(.)
    critic               [x(t), x(t-1)] (12)               -> 25 -> J (6)        HDP: J = sum; DHP: dJ/dx

x = [x_G (4 COI speeds), x_w (farm frequency against the COI, Edot/E)], u = [dVt of G1..G4, dP, dQ of the
farm]; both scaled to about [-1, 1] before entering the networks. Utility (eq. 19, sign flipped to a
cost c = -U >= 0 for the quadratic part):

    c(t) = x_G' Q x_G + u_G' R u_G + kappa x_w' u_w,   J(t) = sum_k gamma^k c(t + k)   (eq. 18)

HDP (default): critic e_c = J(t) - c(t) - gamma J(t+1); action gradient
dJ/du = dc/du + gamma (dx^/du)' dJ/dx(t+1) through the identifier. DHP: the critic outputs the costate
lambda = dJ/dx with target dc/dx + (du/dx)' dc/du + gamma [dx^/dx + dx^/du du/dx]' lambda(t+1).
Learning is online (every PMU frame) and in pre-training (:mod:`wadc.control.training`). Weights are
saved in the identity-carrying container of :mod:`wadc.io.weights` (plain arrays, ``allow_pickle=False``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from wadc.errors import WeightsError
from wadc.measurements.pmu import WideAreaState

GEN_CHANNELS = ["G1.exc.vaux", "G2.exc.vaux", "G3.exc.vaux", "G4.exc.vaux"]
WIND_CHANNELS = ["WF.dp_wac", "WF.dq_wac"]


class MLP:
    """y = W2 tanh(W1 x + b1) + b2, with the gradients the adaptive critic needs."""

    def __init__(self, n_in: int, n_hidden: int, n_out: int, rng: np.random.Generator, out_scale: float = 0.1):
        self.W1 = rng.normal(0.0, 1.0 / math.sqrt(n_in), (n_hidden, n_in))
        self.b1 = np.zeros(n_hidden)
        self.W2 = rng.normal(0.0, out_scale / math.sqrt(n_hidden), (n_out, n_hidden))
        self.b2 = np.zeros(n_out)

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: getattr(self, k).shape for k in ("W1", "b1", "W2", "b2")}

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.tanh(self.W1 @ x + self.b1)
        return self.W2 @ h + self.b2, h

    def param_grads(self, x: np.ndarray, h: np.ndarray, dy: np.ndarray) -> dict[str, np.ndarray]:
        """Gradients of dy . y with respect to the weights."""
        da = (self.W2.T @ dy) * (1.0 - h * h)
        return {"W2": np.outer(dy, h), "b2": dy.copy(), "W1": np.outer(da, x), "b1": da}

    def input_grad(self, h: np.ndarray, dy: np.ndarray) -> np.ndarray:
        """Gradient of dy . y with respect to the input."""
        return self.W1.T @ ((self.W2.T @ dy) * (1.0 - h * h))

    def input_jacobian(self, h: np.ndarray) -> np.ndarray:
        """dy/dx (n_out x n_in)."""
        return (self.W2 * (1.0 - h * h)) @ self.W1

    def step(self, grads: dict[str, np.ndarray], lr: float, clip: float = 1.0) -> None:
        """Gradient step with the gradient norm clipped (online learning must not blow up on a fault)."""
        sq = 0.0
        for g in grads.values():
            v = g.ravel()
            sq += float(v @ v)
        norm = math.sqrt(sq)
        scale = lr * (clip / norm if norm > clip else 1.0)
        for k, g in grads.items():
            arr = getattr(self, k)
            arr -= scale * g

    def copy_from(self, other: "MLP") -> None:
        for k in ("W1", "b1", "W2", "b2"):
            getattr(self, k)[...] = getattr(other, k)


@dataclass
class ACDConfig:
    wind: bool = True                 # False: generator channels only ("Prop. WAC (no wind)")
    mode: str = "hdp"                 # "hdp" or "dhp"
    gamma: float = 0.9
    Q: float = 1.0                    # weight on scaled COI speeds
    R: float = 0.05                   # weight on scaled generator inputs
    kappa: float = 0.2                # weight of the wind coupling term x_w' u_w
    u_max: float = 0.1                # pu, the paper's Fig. 9 range
    speed_scale: float = 0.004        # pu speed that maps to 1 in the networks
    edot_scale: float = 0.5           # 1/s of Edot/E that maps to 1
    hidden: tuple[int, int, int] = (35, 25, 25)
    lr_identifier: float = 0.001
    lr_critic: float = 0.003
    lr_action: float = 0.0005
    learn_online: bool = True
    seed: int = 0

    def validate(self) -> None:
        if self.mode not in ("hdp", "dhp"):
            raise ValueError(f"ACD mode must be 'hdp' or 'dhp', got {self.mode!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.Q <= 0 or self.R <= 0:
            raise ValueError("Q and R must be positive (Lyapunov condition of eq. 19)")


N_X, N_U = 6, 6


class AdaptiveCriticWAC:
    """The wide-area controller of the paper. ``act`` is called once per PMU frame."""

    def __init__(self, config: ACDConfig | None = None):
        self.config = config or ACDConfig()
        self.config.validate()
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        hi, ha, hc = cfg.hidden
        self.identifier = MLP(2 * N_X + 2 * N_U, hi, N_X, rng, out_scale=0.01)
        self.action = MLP(2 * N_X, ha, N_U, rng, out_scale=0.01)
        self.critic = MLP(2 * N_X, hc, N_X if cfg.mode == "dhp" else N_U, rng, out_scale=0.01)
        self.channels = GEN_CHANNELS + WIND_CHANNELS
        self.mask = np.ones(N_U) if cfg.wind else np.array([1, 1, 1, 1, 0, 0], dtype=float)
        self.x_scale = np.array([1 / cfg.speed_scale] * 5 + [1 / cfg.edot_scale])
        self._zero_s = np.zeros(2 * N_X)
        self.exploration = 0.0
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.learning = cfg.learn_online
        self.reset()

    # -- bookkeeping ----------------------------------------------------------------------------------
    def reset(self) -> None:
        self.x_hist = [np.zeros(N_X), np.zeros(N_X)]     # scaled x(t-1), x(t-2)
        self.u_hist = [np.zeros(N_U), np.zeros(N_U)]     # scaled u(t-1), u(t-2)
        self.frames = 0
        self.last_stamp = None
        self.last_u = np.zeros(N_U)
        self.J_trace: list[tuple[float, float]] = []
        self.cost_sum = 0.0

    def scale_x(self, state: WideAreaState) -> np.ndarray:
        x = np.zeros(N_X)
        x[:4] = state.x_G[:4]
        if state.x_w.size >= 2:
            x[4:6] = state.x_w[:2]
        return np.clip(x * self.x_scale, -5.0, 5.0)

    # -- the pieces of eq. 19 ---------------------------------------------------------------------------
    def utility(self, xs: np.ndarray, us: np.ndarray) -> float:
        cfg = self.config
        return float(cfg.Q * xs[:4] @ xs[:4] + cfg.R * us[:4] @ us[:4] + cfg.kappa * xs[4:6] @ us[4:6])

    def utility_grads(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        dx = np.zeros(N_X)
        du = np.zeros(N_U)
        dx[:4] = 2 * cfg.Q * xs[:4]
        dx[4:6] = cfg.kappa * us[4:6]
        du[:4] = 2 * cfg.R * us[:4]
        du[4:6] = cfg.kappa * xs[4:6]
        return dx, du

    def policy(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scaled action us = (tanh(y(s)) - tanh(y(0))) * mask, with the hidden layer and y.

        Centred so that the controller is silent at the equilibrium (x = 0): a wide-area damper must not
        move the operating point."""
        y, h = self.action.forward(s)
        y0, _ = self.action.forward(self._zero_s)
        return np.clip(np.tanh(y) - np.tanh(y0), -1.0, 1.0) * self.mask, h, y

    def J(self, s: np.ndarray) -> tuple[float | np.ndarray, np.ndarray]:
        out, h = self.critic.forward(s)
        return (float(out.sum()) if self.config.mode == "hdp" else out), h

    # -- online control --------------------------------------------------------------------------------
    def act(self, state: WideAreaState) -> np.ndarray:
        if self.last_stamp is not None and state.timestamp == self.last_stamp:
            return self.last_u * self.config.u_max            # no new frame: hold
        self.last_stamp = state.timestamp
        x = self.scale_x(state)
        s = np.concatenate([x, self.x_hist[0]])
        if self.learning and self.frames >= 2:
            self.learn(self.x_hist[0], self.x_hist[1], self.u_hist[0], self.u_hist[1], x)
        us, _, _ = self.policy(s)
        if self.exploration > 0:
            us = np.clip(us + self.rng.normal(0.0, self.exploration, N_U) * self.mask, -1, 1)
        if self.config.mode == "hdp":
            self.J_trace.append((state.t, self.J(s)[0]))
        self.cost_sum += self.utility(x, us)
        self.x_hist = [x, self.x_hist[0]]
        self.u_hist = [us, self.u_hist[0]]
        self.frames += 1
        self.last_u = us
        return us * self.config.u_max

    # -- learning --------------------------------------------------------------------------------------
    def identifier_input(self, x, xp, u, up) -> np.ndarray:
        return np.concatenate([x, xp, u, up])

    def predict(self, x, xp, u, up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = self.identifier_input(x, xp, u, up)
        d, h = self.identifier.forward(z)
        return x + d, h, z

    def learn(self, x0, xm1, u0, um1, x1) -> dict[str, float]:
        """One update from the transition (x0, u0) -> x1 (scaled; xm1, um1 the previous taps)."""
        cfg = self.config
        # identifier: one-step prediction error
        xhat, hm, z = self.predict(x0, xm1, u0, um1)
        e_m = xhat - x1
        self.identifier.step(self.identifier.param_grads(z, hm, e_m), cfg.lr_identifier)
        xhat, hm, z = self.predict(x0, xm1, u0, um1)
        dxdz = self.identifier.input_jacobian(hm)           # d xhat / d z (6 x 24); xhat = x + d
        dxhat_dx = dxdz[:, :N_X] + np.eye(N_X)
        dxhat_du = dxdz[:, 2 * N_X:2 * N_X + N_U]
        s0 = np.concatenate([x0, xm1])
        s1 = np.concatenate([x1, x0])
        us0, ha, ya = self.policy(s0)
        c0 = self.utility(x0, us0)
        dc_dx, dc_du = self.utility_grads(x0, us0)
        if cfg.mode == "hdp":
            J0, hc0 = self.J(s0)
            J1, hc1 = self.J(s1)
            e_c = J0 - (c0 + cfg.gamma * J1)
            self.critic.step(self.critic.param_grads(s0, hc0, np.full(N_U, e_c)), cfg.lr_critic)
            s1hat = np.concatenate([xhat, x0])
            _, hc1h = self.J(s1hat)
            dJ_dx1 = self.critic.input_grad(hc1h, np.ones(N_U))[:N_X]
            dJ_du = dc_du + cfg.gamma * dxhat_du.T @ dJ_dx1
        else:
            lam0, hc0 = self.J(s0)
            lam1, _ = self.J(s1)
            du_dx = ((1 - np.tanh(ya) ** 2) * self.mask)[:, None] * self.action.input_jacobian(ha)[:, :N_X]
            target = dc_dx + du_dx.T @ dc_du + cfg.gamma * (dxhat_dx + dxhat_du @ du_dx).T @ lam1
            e_c = lam0 - target
            self.critic.step(self.critic.param_grads(s0, hc0, e_c), cfg.lr_critic)
            dJ_du = dc_du + cfg.gamma * dxhat_du.T @ lam1
            e_c = float(np.linalg.norm(e_c))
        g = dJ_du * self.mask
        grads = self.action.param_grads(s0, ha, g * (1 - np.tanh(ya) ** 2))
        y0, h0 = self.action.forward(self._zero_s)
        g0 = self.action.param_grads(self._zero_s, h0, g * (1 - np.tanh(y0) ** 2))
        self.action.step({k: grads[k] - g0[k] for k in grads}, cfg.lr_action)
        return {"identifier": float(e_m @ e_m), "critic": float(e_c), "cost": c0}

    # -- weights ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        for net in ("identifier", "action", "critic"):
            for k in ("W1", "b1", "W2", "b2"):
                out[f"{net}.{k}"] = getattr(getattr(self, net), k)
        return out

    @property
    def active_channels(self) -> list[str]:
        """The channels this controller can move (the wind channels are silent without ``wind``)."""
        return [c for c, m in zip(self.channels, self.mask) if m]

    def save(self, path: str | Path, meta: dict | None = None, label: str | None = None,
             fingerprint: str | None = None) -> Path:
        """Weights with their identity (:mod:`wadc.io.weights`): kind "acd", the active channels, the
        configuration, ``label`` (e.g. "wac-no-wind") and the training system's ``fingerprint``."""
        from wadc.io.weights import Weights, save_weights
        cfg = asdict(self.config)
        cfg["hidden"] = list(cfg["hidden"])
        return save_weights(path, Weights("acd", self.state_dict(), cfg, self.active_channels, label, fingerprint,
                                          dict(meta or {})))

    @classmethod
    def load(cls, path: str | Path, label: str | None = None, channels: list[str] | None = None,
             fingerprint: str | None = None) -> "AdaptiveCriticWAC":
        """Load weights saved by :meth:`save`; never executes code from the file. ``label``, ``channels``
        and ``fingerprint``, when given, must match the file's identity (else WeightsError)."""
        from wadc.io.weights import check_config_types, check_identity, load_weights
        path = Path(path)
        w = load_weights(path, kind="acd")
        problems = check_config_types(w.config, asdict(ACDConfig()))
        if problems:
            raise WeightsError(f"{path}: invalid controller configuration: {'; '.join(problems)}")
        try:
            cfg = dict(w.config)
            if "hidden" in cfg:
                cfg["hidden"] = tuple(cfg["hidden"])
            config = ACDConfig(**cfg)
            config.validate()
        except (TypeError, ValueError) as exc:
            raise WeightsError(f"{path}: invalid controller configuration ({exc})") from None
        ctrl = cls(config)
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


@dataclass
class TeacherLaw:
    """Energy-based proportional damping law, used to warm-start the action network.

    Makes the energy derivative of eqs. 11 and 13 more negative: dVt_i = +K_G omega~_i (the PSS sign),
    dP = -K_P omega~_j (farm against the COI), dQ = -K_Q Edot/E.
    """

    K_G: float = 10.0
    K_P: float = 10.0
    K_Q: float = 0.02
    u_max: float = 0.1
    wind: bool = True
    channels: list[str] = field(default_factory=lambda: GEN_CHANNELS + WIND_CHANNELS)

    def reset(self) -> None:
        pass

    def law(self, x_G: np.ndarray, x_w: np.ndarray) -> np.ndarray:
        u = np.concatenate([self.K_G * x_G[:4], [-self.K_P * x_w[0], -self.K_Q * x_w[1]]])
        if not self.wind:
            u[4:] = 0.0
        return np.clip(u, -self.u_max, self.u_max)

    def act(self, state: WideAreaState) -> np.ndarray:
        return self.law(state.x_G, state.x_w)
