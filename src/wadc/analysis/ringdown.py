"""Modal estimation from a ringdown: the matrix pencil method.

Hua & Sarkar, "Matrix pencil method for estimating parameters of exponentially damped/undamped
sinusoids in noise", IEEE Trans. ASSP 38(5), 1990 — the method used for PMU ringdown analysis.

The signal, uniformly resampled, is modelled as sum_k R_k z_k^n; the z_k are the eigenvalues of the
pencil formed from a Hankel matrix, truncated to the model order by SVD; s_k = ln(z_k)/dt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RingdownMode:
    eigenvalue: complex
    amplitude: float

    @property
    def frequency_hz(self) -> float:
        return abs(self.eigenvalue.imag) / (2 * math.pi)

    @property
    def damping_ratio(self) -> float:
        return -self.eigenvalue.real / abs(self.eigenvalue) if abs(self.eigenvalue) > 0 else 1.0


def _uniform(t: np.ndarray, y: np.ndarray, dt: float | None) -> tuple[np.ndarray, float]:
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    keep = np.concatenate([[True], np.diff(t) > 0])   # drop duplicated event times
    t, y = t[keep], y[keep]
    if dt is None:
        dt = float(np.median(np.diff(t)))
    tu = np.arange(t[0], t[-1] + 1e-12, dt)
    return np.interp(tu, t, y), dt


def matrix_pencil(t: np.ndarray, y: np.ndarray, order: int | None = None, dt: float | None = None,
                  pencil: float = 0.4, sv_tol: float = 1e-3, max_samples: int = 600,
                  detrend: bool = True) -> list[RingdownMode]:
    """Modes of a ringdown y(t), strongest first (one entry per complex pair).

    ``order``: model order (number of exponentials) or None to choose it from the singular values
    (those above ``sv_tol`` times the largest). The signal is decimated to at most ``max_samples``.
    """
    yu, dt = _uniform(t, y, dt)
    if yu.size > max_samples:
        step = int(math.ceil(yu.size / max_samples))
        yu = yu[::step]
        dt *= step
    if detrend:
        yu = yu - yu[-1]     # a ringdown settles to its final value
    N = yu.size
    L = int(pencil * N)
    if N < 8 or L < 2:
        raise ValueError("ringdown too short for the matrix pencil method")
    Yh = np.array([yu[i:i + L + 1] for i in range(N - L)])
    U, S, Vh = np.linalg.svd(Yh, full_matrices=False)
    M = order if order is not None else int(np.sum(S > sv_tol * S[0]))
    M = max(1, min(M, L))
    V = Vh[:M].conj().T
    V1, V2 = V[:-1], V[1:]
    z = np.linalg.eigvals(np.linalg.pinv(V1) @ V2)
    s = np.log(z.astype(complex)) / dt
    # amplitudes by least squares on the Vandermonde system
    n = np.arange(N)[:, None]
    Z = z[None, :] ** n
    R, *_ = np.linalg.lstsq(Z, yu.astype(complex), rcond=None)
    modes = [RingdownMode(complex(sk), float(abs(rk))) for sk, rk in zip(s, R) if sk.imag >= 0]
    modes.sort(key=lambda m: -m.amplitude)
    return modes


def dominant_mode(t: np.ndarray, y: np.ndarray, fmin: float = 0.1, fmax: float = 2.0, **kw) -> RingdownMode:
    """The strongest oscillatory mode of y within [fmin, fmax] Hz."""
    for m in matrix_pencil(t, y, **kw):
        if fmin <= m.frequency_hz <= fmax:
            return m
    raise ValueError(f"no oscillatory mode between {fmin} and {fmax} Hz in the signal")
