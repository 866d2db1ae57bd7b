"""The conventional wide-area damper (the paper's "Conv. WAC", its ref. [3]): a lead-lag power oscillation
damper designed by the residue method (shared/reference/adaptive_critic.md, last sections).

    K(s) = K_w  sT_w/(1 + sT_w)  [(1 + sT_1)/(1 + sT_2)]^m,     u = K(s) y   (y a wide-area signal)

For the target mode lambda_i = sigma_i + j omega_i with residue R_i of the open-loop transfer function
from u to y, the closed-loop shift is d_lambda = R_i K(lambda_i). The compensation phi = 180 deg -
arg(R_i K_washout(j omega_i)) turns it straight to the left; split over m stages:
alpha = T_2/T_1 = (1 - sin(phi/m))/(1 + sin(phi/m)), T_1 = 1/(omega_i sqrt(alpha)). The gain starts from
the residue estimate |d_sigma| / |R_i H(j omega_i)| and is refined on the closed-loop eigenvalues of the
linearised system until the mode reaches the target damping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import cont2discrete

from wadc.analysis.linear import LinearModel, electromechanical_modes, linearize
from wadc.measurements.pmu import WideAreaState


@dataclass
class PODDesign:
    input_signal: str          # e.g. "G1.omega - G3.omega"
    actuator: str              # e.g. "WF.dp_wac"
    mode: complex              # open-loop target mode
    residue: complex
    phi_deg: float             # total compensation
    stages: int
    alpha: float
    T1: float
    T2: float
    Tw: float
    K: float
    damping_open: float
    damping_target: float
    damping_closed: float
    mode_closed: complex

    def transfer(self, s: complex, K: float | None = None) -> complex:
        K = self.K if K is None else K
        return K * (s * self.Tw / (1 + s * self.Tw)) * ((1 + s * self.T1) / (1 + s * self.T2)) ** self.stages

    def state_space(self, K: float | None = None):
        """(Ac, Bc, Cc, Dc) of K(s): washout then m lead-lags, realised in series."""
        K = self.K if K is None else K
        A = [[-1.0 / self.Tw]]
        B = [[1.0]]
        C = [[-1.0 / self.Tw]]
        D = [[1.0]]           # washout sTw/(1+sTw) = 1 - (1/Tw)/(s + 1/Tw)
        A, B, C, D = (np.array(M, dtype=float) for M in (A, B, C, D))
        for _ in range(self.stages):
            a = np.array([[-1.0 / self.T2]])
            b = np.array([[1.0]])
            c = np.array([[(1.0 - self.T1 / self.T2) / self.T2]])
            d = np.array([[self.T1 / self.T2]])
            # series connection: (A,B,C,D) then (a,b,c,d)
            A = np.block([[A, np.zeros((A.shape[0], 1))], [b @ C, a]])
            B = np.vstack([B, b @ D])
            C = np.hstack([d @ C, c])
            D = d @ D
        return A, B, K * C, K * D

    def describe(self) -> str:
        return "\n".join([
            f"conventional WAC (residue design): {self.input_signal} -> {self.actuator}",
            f"  target mode       {self.mode.real:+.4f} {self.mode.imag:+.4f}j  "
            f"({abs(self.mode.imag) / (2 * math.pi):.3f} Hz, zeta {self.damping_open:.4f})",
            f"  residue           |R| = {abs(self.residue):.4g}, arg R = {math.degrees(np.angle(self.residue)):.1f} deg",
            f"  compensation      phi = {self.phi_deg:.1f} deg over m = {self.stages} stages, alpha = {self.alpha:.4f}",
            f"  time constants    Tw = {self.Tw:g} s, T1 = {self.T1:.4f} s, T2 = {self.T2:.4f} s",
            f"  gain              K = {self.K:.4g}",
            f"  closed loop       {self.mode_closed.real:+.4f} {self.mode_closed.imag:+.4f}j  "
            f"(zeta {self.damping_closed:.4f}, target {self.damping_target:.4f})",
        ])


def _closed_loop_mode(lm: LinearModel, design: PODDesign, K: float, near: complex) -> complex:
    Ac, Bc, Cc, Dc = design.state_space(K)
    A, B, C = lm.A, lm.B[:, :1], lm.C[:1]
    if abs(lm.D[0, 0]) > 1e-9:
        raise ValueError("the signal responds instantly to the actuator (D != 0); choose another signal")
    Acl = np.block([[A + B @ Dc @ C, B @ Cc], [Bc @ C, Ac]])
    lam = np.linalg.eigvals(Acl)
    return complex(lam[np.argmin(np.abs(lam - near))])


def design_pod(system, actuator: str = "WF.dp_wac", signal: str = "G1.omega - G3.omega",
               target_damping: float = 0.15, stages: int = 2, Tw: float = 10.0) -> PODDesign:
    """Residue design of the conventional damper for the inter-area mode of ``system``."""
    lm = linearize(system, inputs=[actuator], outputs=[signal])
    modes = electromechanical_modes(lm.modes(), fmin=0.2, fmax=1.0)
    if not modes:
        raise ValueError("no inter-area mode between 0.2 and 1 Hz to design for")
    mode = min(modes, key=lambda m: m.frequency_hz).eigenvalue
    res = dict(lm.residues())
    lam = min(res, key=lambda k: abs(k - mode))
    R = res[lam]
    w = abs(lam.imag)
    wash = (1j * w * Tw) / (1 + 1j * w * Tw)
    phi = math.pi - np.angle(R * wash)
    phi = (phi + math.pi) % (2 * math.pi) - math.pi        # into (-180, 180]
    per = phi / stages
    if abs(per) > math.radians(70):
        raise ValueError(f"compensation {math.degrees(phi):.0f} deg needs more than {stages} stages")
    alpha = (1 - math.sin(per)) / (1 + math.sin(per))
    T1 = 1.0 / (w * math.sqrt(alpha))
    T2 = alpha * T1
    zeta0 = -lam.real / abs(lam)
    sigma_t = -target_damping * w / math.sqrt(1 - target_damping ** 2)
    d = PODDesign(signal, actuator, lam, R, math.degrees(phi), stages, alpha, T1, T2, Tw, 1.0, zeta0,
                  target_damping, zeta0, lam)
    K0 = abs(sigma_t - lam.real) / abs(R * d.transfer(1j * w, 1.0))

    def zeta(K):
        m = _track(lm, d, K, lam)
        return -m.real / abs(m)

    def _track(lm_, d_, K, start):
        m = start
        for frac in np.linspace(0, 1, 9)[1:]:
            m = _closed_loop_mode(lm_, d_, K * frac, m)
        return m

    lo, hi = 0.0, K0
    while zeta(hi) < target_damping and hi < 1e4 * K0:
        lo, hi = hi, hi * 2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if zeta(mid) < target_damping:
            lo = mid
        else:
            hi = mid
    d.K = hi
    d.mode_closed = _track(lm, d, hi, lam)
    d.damping_closed = -d.mode_closed.real / abs(d.mode_closed)
    return d


class ConventionalWAC:
    """Runs a :class:`PODDesign` at the PMU rate on measured signals (Tustin discretisation)."""

    def __init__(self, design: PODDesign, period: float):
        self.design = design
        self.channels = [design.actuator]
        self.period = period
        Ac, Bc, Cc, Dc = design.state_space()
        self.Ad, self.Bd, self.Cd, self.Dd, _ = cont2discrete((Ac, Bc, Cc, Dc), period, method="bilinear")
        a, b = design.input_signal.split(" - ")
        self._a, self._b = a.strip(), b.strip()
        self.reset()

    def reset(self) -> None:
        self.xc = np.zeros(self.Ad.shape[0])
        self._y0 = None
        self._last = None

    def act(self, state: WideAreaState) -> np.ndarray:
        y = state.raw[self._a] - state.raw[self._b]
        if self._last == state.timestamp:          # no new frame: hold the output
            return self._u
        self._last = state.timestamp
        u = float((self.Cd @ self.xc + self.Dd[:, 0] * y)[0])
        self.xc = self.Ad @ self.xc + self.Bd[:, 0] * y
        self._u = np.array([u])
        return self._u
