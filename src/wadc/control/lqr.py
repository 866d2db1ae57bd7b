"""The model-based optimal wide-area controller (key ``lqr``): LQG on the linearised plant.

Design, all at the PMU rate T (60 frames/s in the studies):

1. Linearise the system with the six wide-area actuators as inputs and the PMU speeds as outputs
   (:func:`wadc.control.pod.linearize_wide_area`).
2. **Modal truncation** to the observable inter-area dynamics: keep the electromechanical modes of
   0.2-2 Hz whose participation is mostly rotor angle and speed (the inter-area mode and, by default, the
   two local modes: 6 states), in real coordinates z = W x with A V = V A_r on the kept invariant
   subspace. Modal truncation rather than balanced truncation because the plant has a marginal mode (the
   angle reference) that a Gramian cannot be built on, and because the kept modes are then exactly the
   plant's. The truncated modes are left to the local controllers; the closed loop is checked on the full
   model (below).
3. Zero-order-hold discretisation at T; discrete LQR with the adaptive critic's own weights (eq. 19 with
   ACDConfig's defaults): Q = 1 on the COI speeds scaled by 0.004 pu, R = 0.05 on the inputs scaled by
   0.1 pu (the farm's channels get the same R: eq. 19's x_w' u_w cross term is indefinite and has no
   LQR counterpart).
4. Steady-state Kalman filter on what the adaptive critic sees: the COI-referenced machine speeds x_G and
   the farm's frequency against the COI (x_w[0]); process noise through the inputs and on every modal
   state, measurement noise ``meas_noise`` pu.
5. Latency compensation: the filter runs on the measurement timeline (frame timestamps) and the estimate
   is predicted forward to the control instant with the inputs the plant got (``observe_applied``: what
   the supervisor let through, scaled by the latency schedule and clipped at its limit, so its memory
   matches the plant). A lost frame is a predict-only step.

:func:`closed_loop_check` closes this controller around the *full* linear plant (ZOH at T, the
latency as a delay of whole frames) and reports the damping of the inter-area mode; the design refuses
a controller that is unstable there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from wadc.analysis.linear import electromechanical_modes, modes_of
from wadc.control.pod import WAC_CHANNELS, WideAreaLinearModel, linearize_wide_area
from wadc.measurements.pmu import PMUConfig, WideAreaState


def _zoh(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * T)
    return E[:n, :n], E[:n, n:]


def modal_truncation(A: np.ndarray, B: np.ndarray, C: np.ndarray, states: list[str],
                     fmin: float = 0.2, fmax: float = 2.0):
    """(Ar, Br, Cr, V, W, kept eigenvalues): real modal coordinates of the electromechanical modes."""
    lam, R = np.linalg.eig(A)
    L = np.linalg.inv(R)
    kept = [m.eigenvalue for m in electromechanical_modes(modes_of(A, states), fmin=fmin, fmax=fmax)]
    if not kept:
        raise ValueError(f"no electromechanical mode between {fmin} and {fmax} Hz to keep")
    idx = []
    for s in kept:
        i = int(np.argmin(np.abs(lam - s)))
        j = int(np.argmin(np.abs(lam - np.conj(s))))
        idx += [i, j]
    P = np.real(R[:, idx] @ L[idx, :])          # projector on the kept subspace (real for conjugate pairs)
    V = np.hstack([np.column_stack([R[:, i].real, R[:, i].imag]) for i in idx[::2]])
    W = np.linalg.solve(V.T @ V, V.T @ P)        # z = W x, V W = P
    return W @ A @ V, W @ B, C @ V, V, W, kept


@dataclass
class LQGDesign:
    T: float                      # PMU period, s
    delay: int                    # latency in frames (what the design was checked with)
    Ad: np.ndarray                # reduced discrete model
    Bd: np.ndarray
    Cy: np.ndarray                # measured outputs on the reduced states
    K: np.ndarray                 # u = -K z
    M: np.ndarray                 # Kalman gain, filtered form: z(m|m) = z(m|m-1) + M (y_m - Cy z(m|m-1))
    outputs: list[str]            # measured signals, in the rows of Cy
    channels: list[str]
    u_max: float
    kept_modes: list[complex]
    design_damping: float         # inter-area damping of the reduced model under state feedback (no delay)
    checked_damping: float        # inter-area damping on the full linear model, observer, latency
    checked_mode: complex
    worst_radius: float           # largest |z| of the full discrete closed loop (angle-reference mode excluded)
    notes: list[str] = field(default_factory=list)

    def describe(self) -> str:
        m = self.checked_mode
        return "\n".join([
            f"LQG wide-area controller: {len(self.channels)} channels, {self.Ad.shape[0]} modal states "
            f"(modes {', '.join(f'{abs(s.imag) / (2 * math.pi):.2f} Hz' for s in self.kept_modes)}), "
            f"T = {self.T * 1e3:.2f} ms, latency {self.delay} frames predicted",
            f"  reduced model + LQR: inter-area zeta {self.design_damping:.4f}",
            f"  full model + observer + latency: {m.real:+.4f} {m.imag:+.4f}j (zeta {self.checked_damping:.4f}), "
            f"largest |z| {self.worst_radius:.5f}",
        ])


def _delay_frames(pmu: PMUConfig) -> int:
    # a frame taken at k T arrives at k T + latency; the controller acts on the grid, so it is used
    # ceil(latency / T) frames later (with the PMU layer's arrival tolerance)
    return max(0, int(math.ceil(pmu.latency / pmu.period - 1e-6)))


def design_lqg(system=None, pmu: PMUConfig | None = None, model: WideAreaLinearModel | None = None,
               q_speed: float = 1.0, r_input: float = 0.05, speed_scale: float = 0.004, u_max: float = 0.1,
               meas_noise: float = 1e-4, process_noise: float = 1.0, fmax: float = 2.0) -> LQGDesign:
    """LQG design for ``system`` (or a precomputed ``model``) at the rate and latency of ``pmu``."""
    pmu = pmu or PMUConfig(rate=60.0, latency=0.05)
    wa = model or linearize_wide_area(system)
    lm = wa.lm
    T = pmu.period
    channels = list(WAC_CHANNELS)
    B = lm.B[:, [wa.input_index(c) for c in channels]]
    speeds = [f"{m}.omega - COI" for m in wa.machines]
    farms = [o[:-2] for o in lm.outputs if o.endswith(".f")]
    outputs = speeds + [f"{f}.f - COI" for f in farms]
    Cy_full = np.array([wa.signal_row(s) for s in outputs])
    Cz_full = np.array([wa.signal_row(s) for s in speeds])
    Ar, Br, Cy, V, W, kept = modal_truncation(lm.A, B, Cy_full, lm.states, fmax=fmax)
    Cz = Cz_full @ V
    Ad, Bd = _zoh(Ar, Br, T)
    Q = q_speed * Cz.T @ Cz / speed_scale ** 2
    R = r_input * np.eye(len(channels)) / u_max ** 2
    P = solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    # Kalman filter: disturbances enter where the inputs do (scaled to the input range) and on every mode
    Wn = process_noise * (u_max ** 2 * Bd @ Bd.T + (meas_noise ** 2) * np.eye(Ad.shape[0]))
    Vn = meas_noise ** 2 * np.eye(Cy.shape[0])
    S = solve_discrete_are(Ad.T, Cy.T, Wn, Vn)
    Mk = S @ Cy.T @ np.linalg.inv(Cy @ S @ Cy.T + Vn)
    zd = _least_damped(np.log(np.linalg.eigvals(Ad - Bd @ K).astype(complex)) / T)
    d = LQGDesign(T, _delay_frames(pmu), Ad, Bd, Cy, K, Mk, outputs, channels, u_max, kept,
                  float(-zd.real / abs(zd)), math.nan, complex("nan"), math.nan)
    mode, radius = closed_loop_check(d, wa, d.delay)
    d.checked_mode, d.checked_damping, d.worst_radius = mode, float(-mode.real / abs(mode)), radius
    if radius >= 1.0:
        raise ValueError(f"LQG design is unstable on the full linear model (|z| = {radius:.5f}) with "
                         f"{d.delay} frames of latency; lower the weights or keep more modes")
    return d


def _least_damped(s: np.ndarray, fmin: float = 0.2, fmax: float = 1.0) -> complex:
    """The least damped closed-loop eigenvalue in the inter-area band (a real -1 if none oscillates there:
    the feedback has turned the mode into real poles)."""
    band = s[(s.imag > 2 * math.pi * fmin) & (s.imag < 2 * math.pi * fmax)]
    return complex(min(band, key=lambda c: -c.real / abs(c))) if band.size else complex(-1.0, 0.0)


def _predict(d: LQGDesign, z: np.ndarray, inputs) -> np.ndarray:
    for u in inputs:
        z = d.Ad @ z + d.Bd @ u
    return z


def closed_loop_matrix(d: LQGDesign, wa: WideAreaLinearModel, delay: int) -> np.ndarray:
    """The LQG around the full linear plant (ZOH at T) with ``delay`` frames of latency, as one linear map
    of [x_k, y_{k-1..k-delay}, z(k-delay-1 | k-delay-1), u_{k-1..k-delay-1}]: the same steps as
    :meth:`LQGController.act`, the matrix built column by column (clipping left out)."""
    lm = wa.lm
    B = lm.B[:, [wa.input_index(c) for c in d.channels]]
    Cy = np.array([wa.signal_row(s) for s in d.outputs])
    Adf, Bdf = _zoh(lm.A, B, d.T)
    n, r, ny, nu = lm.A.shape[0], d.Ad.shape[0], Cy.shape[0], B.shape[1]
    N = n + ny * delay + r + nu * (delay + 1)

    def step(s):
        x = s[:n]
        ybuf = s[n:n + ny * delay].reshape(delay, ny)
        zf = s[n + ny * delay:n + ny * delay + r]
        ubuf = s[n + ny * delay + r:].reshape(delay + 1, nu)
        y = ybuf[-1] if delay else Cy @ x                  # the newest frame: y_{k-delay}
        z = _predict(d, zf, [ubuf[delay]])
        zf = z + d.M @ (y - d.Cy @ z)
        u = -d.K @ _predict(d, zf, ubuf[:delay][::-1])     # u_{k-delay} .. u_{k-1}
        y1 = np.vstack([Cy @ x, ybuf[:-1]]) if delay else ybuf
        u1 = np.vstack([u, ubuf[:-1]])
        return np.concatenate([Adf @ x + Bdf @ u, y1.ravel(), zf, u1.ravel()])

    return np.column_stack([step(e) for e in np.eye(N)])


def closed_loop_check(d: LQGDesign, wa: WideAreaLinearModel, delay: int) -> tuple[complex, float]:
    """(least damped mode in the inter-area band, largest |z|) of :func:`closed_loop_matrix`."""
    z = np.linalg.eigvals(closed_loop_matrix(d, wa, delay))
    z = z[np.abs(z) > 1e-12]                     # pure delays (z = 0) have no continuous counterpart
    s = np.log(z.astype(complex)) / d.T
    keep = np.abs(s) > 1e-4                      # the angle-reference mode (z = 1) is no oscillation
    radius = float(np.max(np.abs(z[keep])))
    return _least_damped(s[keep]), radius


class LQGController:
    """Runs an :class:`LQGDesign` on WideAreaState objects (filter on frame timestamps, predicted to now)."""

    def __init__(self, design: LQGDesign):
        self.design = design
        self.channels = list(design.channels)
        self.reset()

    def reset(self) -> None:
        self.zf = np.zeros(self.design.Ad.shape[0])   # filtered estimate at frame index self.idx
        self.idx: int | None = None
        self.u_hist: dict[int, np.ndarray] = {}
        self.k: int | None = None                     # the frame index of the last call

    #: the prediction over the latency uses what the plant got (the supervisor's scaled, ramped or zeroed
    #: signal), not what this controller asked for; the latency certification models it so (certify._lqg)
    remembers_applied = True

    def applied(self, u: np.ndarray) -> None:
        """The input the plant is asked for at the last call, when it is not this controller's own output
        (the LQG as the prior of a residual policy): the prediction over the latency uses it."""
        if self.k is None:
            raise RuntimeError("LQGController.applied() before its first act(): there is no decision to replace")
        self.u_hist[self.k] = np.asarray(u, dtype=float).copy()

    def observe_applied(self, applied: np.ndarray, commanded: np.ndarray | None) -> None:
        """What the supervisor let through this frame (the closed loop calls it after every decision)."""
        if commanded is not None and self.k is not None:
            self.applied(applied)

    def _u(self, j: int) -> np.ndarray:
        return self.u_hist.get(j, np.zeros(len(self.channels)))

    def measurement(self, state: WideAreaState) -> np.ndarray:
        return np.concatenate([state.x_G, state.x_w[:1]])[:self.design.Cy.shape[0]]

    def act(self, state: WideAreaState) -> np.ndarray:
        d = self.design
        k = int(round(state.t / d.T))
        m = int(round(state.timestamp / d.T))
        if self.idx is None:                    # before the first frame: at rest
            self.idx = m - 1
        if m > self.idx:                        # a new frame: predict up to it (lost frames too), correct
            z = _predict(d, self.zf, [self._u(j) for j in range(self.idx, m)])
            self.zf = z + d.M @ (self.measurement(state) - d.Cy @ z)
            self.idx = m
        u = np.clip(-d.K @ _predict(d, self.zf, [self._u(j) for j in range(self.idx, k)]), -d.u_max, d.u_max)
        self.u_hist[k] = u
        self.k = k
        for j in [j for j in self.u_hist if j < self.idx]:
            del self.u_hist[j]
        return u
