"""Modal estimation from a ringdown: the matrix pencil method.

Hua & Sarkar, "Matrix pencil method for estimating parameters of exponentially damped/undamped
sinusoids in noise", IEEE Trans. ASSP 38(5), 1990 — the method used for PMU ringdown analysis.

The signal, uniformly resampled, is modelled as sum_k R_k z_k^n; the z_k are the eigenvalues of the
pencil formed from a Hankel matrix, truncated to the model order by SVD; s_k = ln(z_k)/dt.

Offsets and slow trends are part of the model: only the window mean is removed (for conditioning), and
whatever offset or drift remains is carried by real poles. No single sample is taken as the settled
value: the last sample of a growing or unsettled swing is mid-swing, and subtracting it injects a step
that the pencil then explains with spurious modes. Each mode carries the energy of its reconstructed
contribution over the whole window, and modes are ranked by it, not by their amplitude at the window
start (a fast-decaying local mode can start larger yet matter far less).

The robust damping estimate built on this, with a log-decrement cross-check, is
:func:`wadc.analysis.damping.estimate_damping`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RingdownMode:
    eigenvalue: complex
    amplitude: float        # peak of the mode's contribution at the window start (2|R| for a complex pair)
    energy: float = 0.0     # sum of squares of the mode's reconstructed contribution over the window

    @property
    def frequency_hz(self) -> float:
        return abs(self.eigenvalue.imag) / (2 * math.pi)

    @property
    def damping_ratio(self) -> float:
        return -self.eigenvalue.real / abs(self.eigenvalue) if abs(self.eigenvalue) > 0 else 1.0

    @property
    def oscillatory(self) -> bool:
        return self.eigenvalue.imag > 0


@dataclass
class PencilFit:
    """A fitted exponential model y_n = offset + sum_k R_k z_k^n on the uniform grid t0 + n dt."""

    t0: float
    dt: float
    y: np.ndarray           # the (decimated) uniform samples that were fitted
    offset: float           # the removed window mean
    z: np.ndarray           # poles, conjugate pairs kept together
    R: np.ndarray           # complex amplitudes

    @property
    def n(self) -> int:
        return self.y.size

    def contribution(self, idx) -> np.ndarray:
        """Real contribution of the poles ``idx`` (pass both members of a pair) over the window."""
        k = np.arange(self.n)[:, None]
        idx = np.atleast_1d(idx)
        return (self.z[idx][None, :] ** k @ self.R[idx]).real

    def modes(self) -> list[tuple[RingdownMode, np.ndarray]]:
        """(mode, pole indices) per real pole or conjugate pair, by window energy, largest first."""
        out = []
        s = np.log(self.z.astype(complex)) / self.dt
        for i, si in enumerate(s):
            if si.imag < 0:
                continue
            idx = np.array([i])
            if si.imag > 0:     # the partner is the exact conjugate (eigenvalues of a real matrix)
                j = int(np.argmin(np.abs(self.z - np.conj(self.z[i]))))
                idx = np.array([i, j])
            c = self.contribution(idx)
            out.append((RingdownMode(complex(si), float(abs(c[0]) if si.imag == 0 else 2 * abs(self.R[i])),
                                     float(c @ c)), idx))
        out.sort(key=lambda mi: -mi[0].energy)
        return out


def uniform(t: np.ndarray, y: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Resample (t, y) on a uniform grid; duplicated event times are dropped first."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError(f"ringdown: t and y must be 1-D arrays of equal length (got {t.shape} and {y.shape})")
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, y = t[keep], y[keep]
    if t.size < 2:
        raise ValueError(f"ringdown: {t.size} distinct time sample(s), at least 2 are needed")
    if not np.all(np.isfinite(y)):
        raise ValueError("ringdown: the signal holds non-finite values")
    if dt is None:
        dt = float(np.median(np.diff(t)))
    tu = np.arange(t[0], t[-1] + 1e-9 * dt, dt)
    return tu, np.interp(tu, t, y), dt


def pencil_fit(t: np.ndarray, y: np.ndarray, order: int | None = None, dt: float | None = None,
               pencil: float = 0.4, energy_tol: float = 1e-6, max_order: int = 24, max_samples: int = 600,
               detrend: bool = True) -> PencilFit:
    """Fit the exponential model; see :func:`matrix_pencil` for the arguments."""
    tu, yu, dt = uniform(t, y, dt)
    if yu.size > max_samples:
        step = int(math.ceil(yu.size / max_samples))
        tu, yu = tu[::step], yu[::step]
        dt *= step
    offset = float(yu.mean()) if detrend else 0.0
    x = yu - offset
    N = x.size
    L = int(pencil * N)
    if N < 8 or L < 2:
        raise ValueError(f"ringdown too short for the matrix pencil method ({N} samples, at least 8 are needed)")
    Yh = np.array([x[i:i + L + 1] for i in range(N - L)])
    U, S, Vh = np.linalg.svd(Yh, full_matrices=False)
    if S[0] == 0.0:
        raise ValueError("ringdown: the signal is constant over the window")
    if order is None:
        # the smallest order holding all but energy_tol of the Hankel matrix's energy
        resid = 1.0 - np.cumsum(S ** 2) / np.sum(S ** 2)
        order = int(np.argmax(resid <= energy_tol)) + 1
        order = min(order, max_order)
    M = max(1, min(order, L))
    V = Vh[:M].conj().T
    z = np.linalg.eigvals(np.linalg.pinv(V[:-1]) @ V[1:])
    Z = z[None, :] ** np.arange(N)[:, None]
    R, *_ = np.linalg.lstsq(Z, x.astype(complex), rcond=None)
    return PencilFit(float(tu[0]), dt, yu, offset, z, R)


def matrix_pencil(t: np.ndarray, y: np.ndarray, order: int | None = None, dt: float | None = None,
                  pencil: float = 0.4, energy_tol: float = 1e-6, max_order: int = 24, max_samples: int = 600,
                  detrend: bool = True) -> list[RingdownMode]:
    """Modes of a ringdown y(t), by energy over the window, largest first (one entry per complex pair).

    ``order``: model order (number of exponentials, real poles of the trend included) or None for the
    smallest order whose singular values hold all but ``energy_tol`` of the Hankel matrix's energy, at
    most ``max_order``. ``detrend`` removes the window mean before fitting. The signal is decimated to
    at most ``max_samples``.
    """
    fit = pencil_fit(t, y, order, dt, pencil, energy_tol, max_order, max_samples, detrend)
    return [m for m, _ in fit.modes()]


def dominant_mode(t: np.ndarray, y: np.ndarray, fmin: float = 0.1, fmax: float = 2.0, **kw) -> RingdownMode:
    """The oscillatory mode of y within [fmin, fmax] Hz with the most energy over the window."""
    for m in matrix_pencil(t, y, **kw):
        if m.oscillatory and fmin <= m.frequency_hz <= fmax:
            return m
    raise ValueError(f"no oscillatory mode between {fmin} and {fmax} Hz in the signal")
