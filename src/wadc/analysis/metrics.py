"""Integral yardsticks of a run's inter-area speed difference, shared by the paper's cases and the evaluation.

:func:`iae` is the integral of |x| (the evaluation's headline figure for omega_31). :func:`net_transit` is
|integral of x|, for omega_31 the net angle change delta_31(end) - delta_31(0) over omega_b: a lower bound of
the IAE. The two are equal exactly when x never changes sign; :func:`one_signed` says so within a margin.
A one-signed omega_31 may still carry a large damped swing riding on a slow drift (a governor step: PSS
alone's swing at zeta 0.13 grazes zero without crossing it), but then its IAE is the net transit and cannot
see the swing's damping at all; read the damping ratio for those runs.
"""
from __future__ import annotations

import math

import numpy as np


def iae(t: np.ndarray, x: np.ndarray) -> float:
    """Integral of |x| over t (trapezoidal; a repeated switching instant spans no time and adds nothing)."""
    return float(np.trapezoid(np.abs(np.asarray(x, dtype=float)), np.asarray(t, dtype=float)))


def net_transit(t: np.ndarray, x: np.ndarray) -> float:
    """|integral of x| over t: for a speed difference, the net angle change over the window."""
    return abs(float(np.trapezoid(np.asarray(x, dtype=float), np.asarray(t, dtype=float))))


def one_signed(iae_value: float, net_value: float, margin: float) -> bool:
    """True when the IAE is within ``margin`` (relative) of the net transit: the signal (nearly) never
    changed sign, so its IAE is the net transit and is blind to the damping of any swing on top of it."""
    return bool(math.isfinite(net_value) and math.isfinite(iae_value) and iae_value <= (1 + margin) * net_value)
