"""Damping of the dominant oscillation in a ringdown, by two independent methods that must agree.

:func:`estimate_damping` answers "how damped is the swing in this window" for signals a linear-system
estimator gets wrong: growing (negative damping), nonlinear (large swings, harmonics), with a drifting
frequency, several modes (a fast local mode on top of the inter-area one) and a slow trend or offset.

1. **Matrix pencil** (:mod:`wadc.analysis.ringdown`, Hua & Sarkar 1990). The model carries the trend as
   real poles (only the window mean is removed). Modes are ranked by the energy of their reconstructed
   contribution over the window, restricted to a band (inter-area 0.2-0.9 Hz by default). A swing whose
   frequency drifts is split by the pencil into several poles closer together than the window's
   resolution 1/T (typically one decaying, one growing); such a cluster is one physical swing. The
   positive-frequency terms of the cluster with the most energy sum to the swing's analytic signal
   a(t); its growth rate is the slope of ln|a(t)| and its frequency that of the unwrapped phase
   (least squares weighted by |a|, i.e. by energy). For a single pole this is the pole itself. The
   selected swing must hold at least ``min_energy`` of the window's energy, else it is noise, and the
   window must span at least ``min_cycles`` of its periods.
2. **Log decrement** of successive extrema (peaks and troughs, parabolically refined) of the signal
   low-passed at the band's upper edge, or at 1.6 times the pencil's frequency when that is lower
   (zero-phase Butterworth: removes local modes, harmonics and noise; an exponential e^{st} passes a
   linear filter as H(s) e^{st}, so filtering changes amplitudes, not the decay rate). Each extremum's
   amplitude is half its distance from the midline through its two neighbours, in which an offset and
   a linear trend cancel, while for an exponential swing it stays a constant multiple of the envelope.
   No high-pass is used: one with a 0.2 Hz corner rings for seconds, as long as a typical window.
   Extrema below ``floor`` times the largest end the run used.
   sigma is the least-squares slope of ln A_k against time, the frequency comes from the extremum
   spacing (which must be regular: coefficient of variation below 0.3), and
   zeta = -sigma / sqrt(sigma^2 + omega^2). Per cycle this is the textbook
   zeta = -ln(A_{k+1}/A_k) / sqrt(4 pi^2 + ln^2(A_{k+1}/A_k)); the per-cycle values are kept in
   ``zeta_cycles``.

Agreement: |zeta - zeta_peaks| <= atol + rtol * max(|zeta|, |zeta_peaks|) (defaults 0.01 and 0.25), and
the same sign unless both are within atol/2 of zero. When they disagree both are returned with
``agree = False``; neither is silently preferred. ``zeta`` is the matrix pencil's value whenever the
pencil finds an in-band mode (``method = "matrix-pencil"``), otherwise the log decrement's
(``method = "log-decrement"``); when neither works the estimate is NaN with the reason in ``notes``.

:func:`settling_time` is the companion yardstick for the same runs: it reports inf for a swing that has
not settled by the end of the window instead of a time measured to a mid-swing "final" sample.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from wadc.analysis.ringdown import PencilFit, pencil_fit, uniform

INTER_AREA_BAND = (0.2, 0.9)
ATOL, RTOL = 0.01, 0.25


@dataclass(frozen=True)
class PeakDecrement:
    zeta: float
    frequency_hz: float
    sigma: float                       # 1/s, from the slope of ln|A_k|
    n_peaks: int                       # extrema used (peaks and troughs)
    zeta_cycles: tuple[float, ...]     # per cycle: half swings one period apart, in time order
    note: str = ""


@dataclass(frozen=True)
class DampingEstimate:
    zeta: float
    frequency_hz: float
    method: str                        # "matrix-pencil", "log-decrement" or "none"
    zeta_pencil: float
    frequency_pencil_hz: float
    zeta_peaks: float
    frequency_peaks_hz: float
    agree: bool | None                 # None when one of the two could not be computed
    tolerance: str
    n_peaks: int
    window: tuple[float, float]
    band: tuple[float, float]
    energy_fraction: float             # share of the (mean-removed) window energy in the selected mode
    zeta_cycles: tuple[float, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _zeta(sigma: float, omega: float) -> float:
    mag = math.hypot(sigma, omega)
    return -sigma / mag if mag > 0 else math.nan


def _check_band(band: tuple[float, float]) -> tuple[float, float]:
    fmin, fmax = (float(b) for b in band)
    if not (0 < fmin < fmax):
        raise ValueError(f"damping band must satisfy 0 < fmin < fmax (got {band})")
    return fmin, fmax


def _extrema(x: np.ndarray) -> np.ndarray:
    """Indices of the interior extrema of x, alternating (of two maxima in a row the larger is kept)."""
    d = np.diff(x)
    idx = np.flatnonzero(((d[:-1] > 0) & (d[1:] <= 0)) | ((d[:-1] < 0) & (d[1:] >= 0))) + 1
    out: list[int] = []
    for i in idx:
        is_max = x[i] > x[i - 1]
        if out and is_max == (x[out[-1]] > x[out[-1] - 1]):
            if (x[i] > x[out[-1]]) == is_max:
                out[-1] = int(i)
        else:
            out.append(int(i))
    return np.array(out, dtype=int)


def log_decrement(t: np.ndarray, y: np.ndarray, band: tuple[float, float] = INTER_AREA_BAND,
                  floor: float = 0.02, lowpass_hz: float | None = None, filter_order: int = 4) -> PeakDecrement:
    """Damping from successive extrema of y, low-passed at ``lowpass_hz`` (default: the band's upper edge)."""
    fmin, fmax = _check_band(band)
    tu, yu, dt = uniform(t, y)
    nyq = 0.5 / dt
    if fmax >= nyq:
        raise ValueError(f"log decrement: band up to {fmax} Hz needs samples faster than {2 * fmax} /s "
                         f"(got {1 / dt:.3g} /s)")
    if tu[-1] - tu[0] < 1.0 / fmax:
        return PeakDecrement(math.nan, math.nan, math.nan, 0, (),
                             f"window {tu[-1] - tu[0]:.3g} s is shorter than one period of {fmax} Hz")
    fc = min(lowpass_hz or fmax, fmax)
    from scipy.signal import butter, sosfiltfilt    # here: scipy.signal pulls in stats and optimize (seconds)
    sos = butter(filter_order, fc / nyq, output="sos")
    # odd extension over two periods of the corner: the filter's edge transient stays outside the window
    x = sosfiltfilt(sos, yu - yu.mean(), padlen=min(yu.size - 1, int(round(2.0 / (fc * dt)))))
    idx = _extrema(x)
    # parabolic refinement of each extremum's time and value
    a, b, c = x[idx - 1], x[idx], x[idx + 1]
    den = a - 2 * b + c
    off = np.clip(np.where(den != 0, 0.5 * (a - c) / np.where(den == 0, 1, den), 0.0), -0.5, 0.5)
    tk = tu[idx] + off * dt
    xk = b - 0.25 * (a - c) * off
    # each extremum against the midline through its two neighbours: an offset and a linear trend cancel,
    # and for a pure exponential swing the result is a constant multiple of its envelope at t_k
    if idx.size < 3:
        return PeakDecrement(math.nan, math.nan, math.nan, int(idx.size), (),
                             f"fewer than 3 turning points of the signal below {fmax} Hz in the window")
    mid = xk[:-2] + (xk[2:] - xk[:-2]) * (tk[1:-1] - tk[:-2]) / (tk[2:] - tk[:-2])
    Ak = 0.5 * np.abs(xk[1:-1] - mid)
    tm = tk[1:-1]
    # the unbroken run of half cycles above the floor around the largest one; beyond it the swing has
    # settled into the noise or not yet risen out of it
    big = Ak >= floor * Ak.max()
    k0 = int(np.argmax(Ak))
    lo, hi = k0, k0
    while lo > 0 and big[lo - 1]:
        lo -= 1
    while hi < Ak.size - 1 and big[hi + 1]:
        hi += 1
    tm, Ak, half = tm[lo:hi + 1], Ak[lo:hi + 1], np.diff(tk)[lo:hi + 2]
    n = int(Ak.size)
    if Ak.size < 3:
        return PeakDecrement(math.nan, math.nan, math.nan, n, (),
                             f"{Ak.size} successive extrema above {floor:g} of the largest: at least 3 are needed")
    if np.std(half) > 0.3 * np.mean(half):
        return PeakDecrement(math.nan, math.nan, math.nan, n, (), "the extrema are irregularly spaced "
                             f"(half periods {np.min(half):.3g}-{np.max(half):.3g} s): no single swing")
    sigma = float(np.polyfit(tm, np.log(Ak), 1)[0])
    omega = math.pi / float(np.mean(half))
    cycles = []
    for k in range(Ak.size - 2):
        lnr = math.log(Ak[k + 2] / Ak[k])
        cycles.append(-lnr / math.sqrt(4 * math.pi ** 2 + lnr ** 2))
    f = omega / (2 * math.pi)
    if not (fmin <= f <= fmax):
        return PeakDecrement(math.nan, f, sigma, n, tuple(cycles),
                             f"extremum spacing gives {f:.3g} Hz, outside the {fmin}-{fmax} Hz band")
    return PeakDecrement(_zeta(sigma, omega), f, sigma, n, tuple(cycles))


def _cluster_pole(fit: PencilFit, idx: np.ndarray) -> complex:
    """The one eigenvalue sigma + j omega that best describes the summed contribution of the poles idx.

    Their positive-frequency terms sum to the analytic signal a(t) of the swing they describe together;
    sigma is the least-squares slope of ln|a(t)| and omega that of its unwrapped phase. For a single pole
    this returns the pole itself; for a frequency-drifting swing split into several it returns the
    envelope's mean growth and the mean frequency.
    """
    pos = np.array([i for i in idx if fit.z[i].imag > 0], dtype=int)
    k = np.arange(fit.n)[:, None]
    a = (fit.z[pos][None, :] ** k) @ fit.R[pos]
    tn = np.arange(fit.n) * fit.dt
    mag = np.abs(a)
    w = mag / (mag.max() or 1.0)
    sigma = float(np.polyfit(tn, np.log(np.maximum(mag, 1e-300)), 1, w=w)[0])
    omega = float(np.polyfit(tn, np.unwrap(np.angle(a)), 1, w=w)[0])
    return complex(sigma, abs(omega))


def _pencil_mode(fit: PencilFit, band: tuple[float, float]) -> tuple[complex, float, list[str]]:
    """(eigenvalue, energy fraction, notes) of the in-band swing with the most energy."""
    fmin, fmax = band
    modes = fit.modes()
    total = float(np.sum((fit.y - fit.offset) ** 2)) or 1.0
    inband = [(m, idx) for m, idx in modes if m.oscillatory and fmin <= m.frequency_hz <= fmax]
    if not inband:
        raise ValueError(f"no oscillatory mode between {fmin} and {fmax} Hz in the window")
    top = inband[0][0].energy
    strong = sorted([mi for mi in inband if mi[0].energy >= 0.05 * top], key=lambda mi: mi[0].frequency_hz)
    # clusters of poles closer than the window's resolution are one swing
    res = 1.0 / (fit.n * fit.dt)
    clusters, cur = [], [strong[0]]
    for mi in strong[1:]:
        if mi[0].frequency_hz - cur[-1][0].frequency_hz < res:
            cur.append(mi)
        else:
            clusters.append(cur)
            cur = [mi]
    clusters.append(cur)

    def cluster_energy(cl):
        c = fit.contribution(np.concatenate([idx for _, idx in cl]))
        return float(c @ c)

    best = max(clusters, key=cluster_energy)
    notes = []
    lead = max(best, key=lambda mi: mi[0].energy)[0]
    s = lead.eigenvalue
    if len(best) > 1:
        s = _cluster_pole(fit, np.concatenate([idx for _, idx in best]))
        notes.append(f"{len(best)} poles within the resolution {res:.3g} Hz "
                     f"({', '.join(f'{m.frequency_hz:.3f} Hz/zeta {m.damping_ratio:+.3f}' for m, _ in best)}) "
                     "taken as one swing (envelope and phase of their sum)")
    f = abs(s.imag) / (2 * math.pi)
    if not (fmin <= f <= fmax):
        raise ValueError(f"the dominant in-band swing re-fits to {f:.3g} Hz, outside {fmin}-{fmax} Hz")
    return s, cluster_energy(best) / total, notes


def estimate_damping(t: np.ndarray, y: np.ndarray, band: tuple[float, float] = INTER_AREA_BAND,
                     t_start: float | None = None, t_end: float | None = None, atol: float = ATOL,
                     rtol: float = RTOL, floor: float = 0.02, min_energy: float = 0.05, min_cycles: float = 1.5,
                     **pencil_kw) -> DampingEstimate:
    """Damping ratio and frequency of the dominant in-band oscillation of y over [t_start, t_end].

    Never raises for a signal that merely has no usable oscillation (too short, flat, out of band): the
    estimate is NaN and ``notes`` says why. Malformed input (mismatched arrays, non-finite samples, a bad
    band) raises ``ValueError`` naming the problem.
    """
    fmin, fmax = _check_band(band)
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError(f"estimate_damping: t and y must be 1-D arrays of equal length (got {t.shape} and {y.shape})")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("estimate_damping: the signal holds non-finite values (a diverged run?)")
    sel = np.ones(t.size, dtype=bool)
    if t_start is not None:
        sel &= t >= t_start
    if t_end is not None:
        sel &= t <= t_end
    t, y = t[sel], y[sel]
    window = (float(t[0]), float(t[-1])) if t.size else (math.nan, math.nan)
    tol = f"|dzeta| <= {atol:g} + {rtol:g} max|zeta|, same sign unless both within {atol / 2:g} of 0"
    notes: list[str] = []
    nan = math.nan
    if t.size < 2 or window[1] - window[0] <= 0:
        return DampingEstimate(nan, nan, "none", nan, nan, nan, nan, None, tol, 0, window, (fmin, fmax), nan,
                               (), (f"window holds {t.size} sample(s)",))
    if np.ptp(y) == 0.0:
        return DampingEstimate(nan, nan, "none", nan, nan, nan, nan, None, tol, 0, window, (fmin, fmax), nan,
                               (), ("the signal is constant over the window",))

    zp = fp = efrac = nan
    try:
        fit = pencil_fit(t, y, **pencil_kw)
        s, efrac, more = _pencil_mode(fit, (fmin, fmax))
        notes += more
        f_s = abs(s.imag) / (2 * math.pi)
        cycles = (window[1] - window[0]) * f_s
        if cycles < min_cycles:
            notes.append(f"matrix pencil: the window holds {cycles:.2g} cycles of the {f_s:.3g} Hz swing, "
                         f"at least {min_cycles:g} are needed")
        elif efrac >= min_energy:
            zp, fp = _zeta(s.real, abs(s.imag)), f_s
        else:
            notes.append(f"matrix pencil: the strongest {fmin}-{fmax} Hz swing holds {efrac:.1%} of the window's "
                         f"energy (< {min_energy:.0%}): no significant oscillation in band")
    except (ValueError, np.linalg.LinAlgError) as exc:
        notes.append(f"matrix pencil: {exc}")

    try:
        pk = log_decrement(t, y, (fmin, fmax), floor=floor,
                           lowpass_hz=1.6 * fp if math.isfinite(fp) else None)
    except ValueError as exc:
        pk = PeakDecrement(nan, nan, nan, 0, (), str(exc))
    if pk.note:
        notes.append(f"log decrement: {pk.note}")

    if math.isfinite(zp) and math.isfinite(pk.zeta):
        close = abs(zp - pk.zeta) <= atol + rtol * max(abs(zp), abs(pk.zeta))
        same_sign = (np.sign(zp) == np.sign(pk.zeta)) or max(abs(zp), abs(pk.zeta)) <= atol / 2
        agree: bool | None = bool(close and same_sign)
        if not agree:
            notes.append(f"matrix pencil {zp:+.4f} and log decrement {pk.zeta:+.4f} disagree ({tol})")
    else:
        agree = None
    if math.isfinite(zp):
        zeta, f, method = zp, fp, "matrix-pencil"
    elif math.isfinite(pk.zeta):
        zeta, f, method = pk.zeta, pk.frequency_hz, "log-decrement"
    else:
        zeta, f, method = nan, nan, "none"
    return DampingEstimate(float(zeta), float(f), method, float(zp), float(fp), float(pk.zeta),
                           float(pk.frequency_hz), agree, tol, pk.n_peaks, window, (fmin, fmax), float(efrac),
                           pk.zeta_cycles, tuple(notes))


def settling_time(t: np.ndarray, y: np.ndarray, t_from: float, band: float = 0.02,
                  dwell: float = 1.0) -> float:
    """Time after ``t_from`` from which y stays within ``band`` x its peak deviation of its final value.

    The final value is the mean over the last ``dwell`` seconds, not the last sample (mid-swing when the
    swing persists). A signal still outside the band within ``dwell`` of the end has not settled: inf.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(f"settling_time: t and y must be non-empty 1-D arrays of equal length "
                         f"(got {t.shape} and {y.shape})")
    tail = t >= t[-1] - dwell
    final = float(np.mean(y[tail]))
    tol = band * max(float(np.abs(y - y[0]).max()), 1e-12)
    outside = np.flatnonzero(np.abs(y - final) > tol)
    if not outside.size:
        return 0.0
    if t[outside[-1]] > t[-1] - dwell:
        return math.inf
    return max(0.0, float(t[outside[-1]] - t_from))
