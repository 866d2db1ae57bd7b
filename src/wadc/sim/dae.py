"""The compiled core: DAE residual, trapezoidal integration with Newton, dense or sparse LU.

The unknowns are ``z = [x, Re V, Im V]``: device states, then bus voltages (pu, system base). The DAE is

    dx/dt = f(x, V, w)          (device kernels)
    0     = Y V - I(x, V, w)    (network: admittance matrix with machine Nortons and impedance loads)

``Y`` is a CSR triple (indptr, indices, data) whose pattern never changes in a run.

Each step solves the trapezoidal rule

    x1 - x0 - h/2 (f(z1) + f(z0)) = 0,   g(z1) = 0

by Newton's method with a Jacobian (finite differences, rebuilt only after events, on a change of step
size, or when convergence slows), so a step usually costs one or two residual evaluations and LU solves.
Newton stops on an increment below the tolerance, or when the convergence-rate test (the error left,
estimated from the contraction rate of successive increments, below a factor of it) accepts; the residual
is then evaluated once more at the accepted point, without a solve.
The trapezoidal rule is A-stable and has no numerical damping, so the damping of electromechanical modes
in a simulation is the model's own.

The linear algebra is one of two, chosen by the ``lin`` tuple (see :func:`dense_lin`, :func:`sparse_lin`):
dense (forward differences column by column, LU with partial pivoting: fastest for small systems), or
sparse (forward differences over coloured column groups, LU refactorised on a fixed pivot sequence,
wadc.sim.sparse). Both solve the same equations; they differ only in rounding.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from wadc import _jit
from wadc._jit import njit

from wadc.models.exciters import (dcexc_deriv, dcexc_output, esst3a_deriv, esst3a_output, esst4b_deriv, esst4b_output,
                                  exac1_deriv, exac1_output, st1a_deriv, st1a_output)
from wadc.models.governors import (ieeeg1_deriv, ieeeg1_output, ieesgo_deriv, ieesgo_output, tgov1_deriv, tgov1_output,
                                   tgreheat_deriv, tgreheat_output)
from wadc.models.loads import zipload_deriv, zipload_output
from wadc.models.machines import gencls_deriv, gencls_output, genrou_deriv, genrou_output
from wadc.models.pss import ieeest_deriv, ieeest_output, st2cut_deriv, st2cut_output
from wadc.models.wind import dfig_deriv, dfig_output
from wadc.sim import kernel_cache as _kernel_cache
from wadc.sim import sparse as _sp

# Order of the device tables in ``tabs``; must match wadc.models.registry.TABLES.
TABLE_ORDER = ("GENROU", "GENCLS", "IEEEST", "DCEXC", "ST1A", "TGOV1", "TGREHEAT", "ZIPLOAD", "DFIG", "IEEEG1",
               "EXAC1", "ESST3A", "IEESGO", "ESST4B", "ST2CUT")

# info vector layout returned by `integrate`
INFO_STATUS, INFO_T, INFO_WORST, INFO_RES, INFO_STEPS, INFO_JAC, INFO_ITER, INFO_RELAXED, INFO_REJECTED, \
    INFO_NONFINITE = range(10)
INFO_SIZE = 10
# (INFO_REJECTED: adaptive steps taken again at half the step; INFO_NONFINITE: the first record row the call
# wrote with a value that is not finite, left as the caller set it, -1, if none)
OK, DIVERGED, BUFFER_FULL, NEED_ANALYSIS = 0, 1, 2, 3
#: a step that needed more than two Newton iterations rebuilds the iteration matrix only if Newton contracted
#: slower than this: at 5 ms the rule rarely fires either way (ieee39: 52 rebuilds instead of 64, same
#: trajectory); at ANDES's 1/30 s, EI_33 needs 19-25 rebuilds instead of 50 (8 ms each: 118 colours) for
#: 1,119 iterations instead of 873, 0.24 s instead of 0.34 s for 10 s (docs/benchmarks.md)
THETA_KEEP = 0.3
#: adaptive step (opt-in): quiet steps in a row before the step doubles, and the error (in tolerances) above
#: which a step is taken again at half the step
ADAPT_QUIET = 4
ADAPT_REJECT = 4.0

# The linear algebra the kernels are compiled for: both here (chosen at run time by the ``lin`` tuple);
# a generated set for one case sets one flag, and numba's dead-branch pruning leaves the other path's
# kernels out of its compile (wadc.sim.dae.kernels)
DENSE_ONLY = False
SPARSE_ONLY = False


@njit(cache=True, inline="always")
def _copy(dst, src):
    """dst[:] = src (same length). Not a slice assignment: numba's shape check of one compiles the string
    formatting of its error message, about 2 s of every first compile."""
    for i in range(src.shape[0]):
        dst[i] = src[i]


#: the exponent bits of a float64: all set in an inf or a NaN and in no finite value
_EXPONENT = 0x7FF0000000000000


@njit(cache=True, inline="always")
def _copy_finite(dst, src):
    """dst[:] = src (same length); whether every value is finite. The exponent bits are compared as integers:
    a reduction that vectorises (a float sum's does not without reassociation) and that no large finite value
    trips (a sum of values near 1e308 overflows). The record's check of each row as it is written, in place of
    a second pass over the record (docs/benchmarks.md)."""
    bits = src.view(np.int64)
    top = 0
    for i in range(src.shape[0]):
        dst[i] = src[i]
        top = max(top, bits[i] & _EXPONENT)
    return top != _EXPONENT


@njit(cache=True, inline="always")     # into dae_rhs, its one caller: a layer less to compile (docs/benchmarks.md)
def evaluate(x, V, w, tabs, Y, dx, Iinj, mis):
    """Device outputs (into w), derivatives (dx) and the network mismatch Y V - I (mis)."""
    dx[:] = 0.0
    Iinj[:] = 0.0
    genrou_output(tabs[0][0], tabs[0][1], x, V, w, Iinj)
    gencls_output(tabs[1][0], tabs[1][1], x, V, w, Iinj)
    ieeest_output(tabs[2][0], tabs[2][1], x, V, w, Iinj)
    st2cut_output(tabs[14][0], tabs[14][1], x, V, w, Iinj)   # stabilisers before the exciters
    dcexc_output(tabs[3][0], tabs[3][1], x, V, w, Iinj)
    st1a_output(tabs[4][0], tabs[4][1], x, V, w, Iinj)
    tgov1_output(tabs[5][0], tabs[5][1], x, V, w, Iinj)
    tgreheat_output(tabs[6][0], tabs[6][1], x, V, w, Iinj)
    zipload_output(tabs[7][0], tabs[7][1], x, V, w, Iinj)
    dfig_output(tabs[8][0], tabs[8][1], x, V, w, Iinj)
    ieeeg1_output(tabs[9][0], tabs[9][1], x, V, w, Iinj)     # read only by machine derivatives, below
    exac1_output(tabs[10][0], tabs[10][1], x, V, w, Iinj)    # likewise
    esst3a_output(tabs[11][0], tabs[11][1], x, V, w, Iinj)
    ieesgo_output(tabs[12][0], tabs[12][1], x, V, w, Iinj)
    esst4b_output(tabs[13][0], tabs[13][1], x, V, w, Iinj)
    genrou_deriv(tabs[0][0], tabs[0][1], x, V, w, dx)
    gencls_deriv(tabs[1][0], tabs[1][1], x, V, w, dx)
    ieeest_deriv(tabs[2][0], tabs[2][1], x, V, w, dx)
    dcexc_deriv(tabs[3][0], tabs[3][1], x, V, w, dx)
    st1a_deriv(tabs[4][0], tabs[4][1], x, V, w, dx)
    tgov1_deriv(tabs[5][0], tabs[5][1], x, V, w, dx)
    tgreheat_deriv(tabs[6][0], tabs[6][1], x, V, w, dx)
    zipload_deriv(tabs[7][0], tabs[7][1], x, V, w, dx)
    dfig_deriv(tabs[8][0], tabs[8][1], x, V, w, dx)
    ieeeg1_deriv(tabs[9][0], tabs[9][1], x, V, w, dx)
    exac1_deriv(tabs[10][0], tabs[10][1], x, V, w, dx)
    esst3a_deriv(tabs[11][0], tabs[11][1], x, V, w, dx)
    ieesgo_deriv(tabs[12][0], tabs[12][1], x, V, w, dx)
    esst4b_deriv(tabs[13][0], tabs[13][1], x, V, w, dx)
    st2cut_deriv(tabs[14][0], tabs[14][1], x, V, w, dx)
    yp, yj, yx = Y
    for i in range(V.shape[0]):
        acc = 0j
        for p in range(yp[i], yp[i + 1]):
            acc += yx[p] * V[yj[p]]
        mis[i] = acc - Iinj[i]


@njit(cache=True)
def dae_rhs(z, nx, w, tabs, Y, out, Vc, dx, Iinj, mis):
    """out = [f(z); Re g(z); Im g(z)]."""
    nb = Y[0].shape[0] - 1
    for i in range(nb):
        Vc[i] = complex(z[nx + i], z[nx + nb + i])
    evaluate(z[:nx], Vc, w, tabs, Y, dx, Iinj, mis)
    _copy(out, dx)
    for i in range(nb):
        out[nx + i] = mis[i].real
        out[nx + nb + i] = mis[i].imag


@njit(cache=True, fastmath=True)
def lu_factor(A, piv):
    """In-place LU with partial pivoting; returns False if singular."""
    n = A.shape[0]
    for k in range(n):
        p = k
        amax = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > amax:
                amax = abs(A[i, k])
                p = i
        piv[k] = p
        if amax == 0.0:
            return False
        if p != k:
            for j in range(n):
                tmp = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = tmp
        inv = 1.0 / A[k, k]
        for i in range(k + 1, n):
            A[i, k] *= inv
            lik = A[i, k]
            if lik != 0.0:
                for j in range(k + 1, n):
                    A[i, j] -= lik * A[k, j]
    return True


@njit(cache=True, fastmath=True)
def lu_solve(LU, piv, b):
    """Solve in place: b <- A^-1 b."""
    n = LU.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            tmp = b[k]
            b[k] = b[p]
            b[p] = tmp
    for i in range(n):
        acc = b[i]
        for j in range(i):
            acc -= LU[i, j] * b[j]
        b[i] = acc
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc -= LU[i, j] * b[j]
        b[i] = acc / LU[i, i]


@njit(cache=True)
def rhs_jacobian(z, nx, w, tabs, Y, J, work):
    """Forward-difference Jacobian of [f; g] with respect to z (J is n x n)."""
    n = z.shape[0]
    nb = Y[0].shape[0] - 1
    Vc = np.empty(nb, dtype=np.complex128)
    dx = np.empty(nx)
    Iinj = np.empty(nb, dtype=np.complex128)
    mis = np.empty(nb, dtype=np.complex128)
    f0 = np.empty(n)
    dae_rhs(z, nx, w, tabs, Y, f0, Vc, dx, Iinj, mis)
    for j in range(n):
        zj = z[j]
        d = 1e-7 * max(1.0, abs(zj))
        z[j] = zj + d
        dae_rhs(z, nx, w, tabs, Y, work, Vc, dx, Iinj, mis)
        z[j] = zj
        for i in range(n):
            J[i, j] = (work[i] - f0[i]) / d
    dae_rhs(z, nx, w, tabs, Y, work, Vc, dx, Iinj, mis)  # leave w consistent with z


@njit(cache=True)
def rhs_jacobian_sparse(z, nx, w, tabs, Y, jp, ji, cptr, corder, jval, work):
    """Forward-difference Jacobian on a structural pattern (CSC jp, ji): one residual evaluation per
    colour group of columns, ``jval`` in the pattern's order."""
    n = z.shape[0]
    nb = Y[0].shape[0] - 1
    Vc = np.empty(nb, dtype=np.complex128)
    dx = np.empty(nx)
    Iinj = np.empty(nb, dtype=np.complex128)
    mis = np.empty(nb, dtype=np.complex128)
    f0 = np.empty(n)
    zsave = z.copy()
    dae_rhs(z, nx, w, tabs, Y, f0, Vc, dx, Iinj, mis)
    for c in range(cptr.shape[0] - 1):
        for q in range(cptr[c], cptr[c + 1]):
            j = corder[q]
            z[j] = zsave[j] + 1e-7 * max(1.0, abs(zsave[j]))
        dae_rhs(z, nx, w, tabs, Y, work, Vc, dx, Iinj, mis)
        for q in range(cptr[c], cptr[c + 1]):
            j = corder[q]
            d = z[j] - zsave[j]
            z[j] = zsave[j]
            for p in range(jp[j], jp[j + 1]):
                i = ji[p]
                jval[p] = (work[i] - f0[i]) / d
    dae_rhs(z, nx, w, tabs, Y, work, Vc, dx, Iinj, mis)  # leave w consistent with z


def dense_lin(n: int) -> tuple:
    """Linear-algebra workspace of the dense path: n x n matrix and pivots (sparse arrays empty)."""
    ei, ef = np.zeros(1, dtype=np.int64), np.zeros(0)
    return (np.empty((n, n)), np.zeros(n, dtype=np.int64), ei, ei, ei, ei, ef, ei, ei, ei, ef, ei, ei, ei, ei, ef)


def sparse_lin(pattern: "_sp.Pattern", lu: "_sp.SparseLU") -> tuple:
    """Linear-algebra workspace of the sparse path (the dense matrix is empty)."""
    return (np.empty((0, 0)), np.zeros(0, dtype=np.int64), pattern.jp, pattern.ji, pattern.cptr, pattern.corder,
            np.zeros(pattern.nnz), lu.lp, lu.lj, lu.ldiag, lu.lval, lu.perm_r, lu.perm_c, lu.dest, lu.ddest, lu.wv)


@njit(cache=True)
def iteration_values(nx, h, jval, ji, jp, out):
    """Entries of [[I - h/2 fx, -h/2 fy], [gx, gy]] in the pattern's CSC order from the Jacobian ``jval``
    (h = 0: rows of x become identity rows)."""
    n = jp.shape[0] - 1
    for j in range(n):
        for p in range(jp[j], jp[j + 1]):
            i = ji[p]
            if i < nx:
                v = (1.0 if i == j else 0.0) if h == 0.0 else -0.5 * h * jval[p] + (1.0 if i == j else 0.0)
            else:
                v = jval[p]
            out[p] = v


MATRIX_OK, MATRIX_FAILED = -2, -1


@njit(cache=True)
def _iteration_matrix(z, nx, h, w, tabs, Y, lin, work):
    """Factorise [[I - h/2 fx, -h/2 fy], [gx, gy]] into ``lin``; h = 0 gives the algebraic-only matrix.

    Returns MATRIX_OK; MATRIX_FAILED if the matrix is singular (dense) or the pivot sequence no longer
    suits it (sparse); or the row (equation) of a derivative that is not finite."""
    J, piv, jp, ji, cptr, corder, jval, lp, lj, ldiag, lval, perm_r, perm_c, dest, ddest, wv = lin
    if not DENSE_ONLY and (SPARSE_ONLY or jp.shape[0] > 1):
        rhs_jacobian_sparse(z, nx, w, tabs, Y, jp, ji, cptr, corder, jval, work)
        for p in range(jval.shape[0]):
            if not np.isfinite(jval[p]):
                return ji[p]
        iteration_values(nx, h, jval, ji, jp, jval)
        lval[:] = 0.0
        for p in range(dest.shape[0]):
            lval[dest[p]] += jval[p]
        return MATRIX_OK if _sp.refactor(lp, lj, ldiag, lval, wv) else MATRIX_FAILED
    rhs_jacobian(z, nx, w, tabs, Y, J, work)
    n = z.shape[0]
    for i in range(n):
        for j in range(n):
            if not np.isfinite(J[i, j]):
                return i
    for i in range(nx):
        for j in range(n):
            J[i, j] *= -0.5 * h
        J[i, i] += 1.0
    if h == 0.0:
        # algebraic re-solve with states frozen: rows of x become identity
        for i in range(nx):
            for j in range(n):
                J[i, j] = 0.0
            J[i, i] = 1.0
    return MATRIX_OK if lu_factor(J, piv) else MATRIX_FAILED


@njit(cache=True)
def _solve(lin, b):
    J, piv, jp, ji, cptr, corder, jval, lp, lj, ldiag, lval, perm_r, perm_c, dest, ddest, wv = lin
    if not DENSE_ONLY and (SPARSE_ONLY or jp.shape[0] > 1):
        _sp.solve(lp, lj, ldiag, lval, perm_r, perm_c, wv, b)
    else:
        lu_solve(J, piv, b)


@njit(cache=True)
def max_abs(v, lo, hi):
    """Largest |v[i]| for lo <= i < hi and where; a non-finite entry counts as infinite (divergence)."""
    err = 0.0
    worst = lo
    for i in range(lo, hi):
        a = abs(v[i])
        if not a < np.inf:          # NaN or inf: nothing finite may hide it
            return np.inf, i
        if a > err:
            err = a
            worst = i
    return err, worst


@njit(cache=True)
def solve_algebraic(z, nx, w, tabs, Y, lin, f_out, tol, max_iter):
    """Re-solve the network with states frozen (after an event); returns the final max mismatch.

    Full Newton with a backtracking line search: an event can move the voltages far (a bolted fault),
    across the kinks of converter and load models. ``f_out`` receives [f; g] at the solution, i.e. the
    derivative the next step starts from.
    """
    n = z.shape[0]
    nb = Y[0].shape[0] - 1
    work = np.empty(n)
    trial = np.empty(n)
    Vc = np.empty(nb, dtype=np.complex128)
    dx = np.empty(nx)
    Iinj = np.empty(nb, dtype=np.complex128)
    mis = np.empty(nb, dtype=np.complex128)
    dae_rhs(z, nx, w, tabs, Y, f_out, Vc, dx, Iinj, mis)
    err = max_abs(f_out, nx, n)[0]
    for it in range(max_iter):
        if err < tol:
            return err
        r = _iteration_matrix(z, nx, 0.0, w, tabs, Y, lin, work)
        if r != MATRIX_OK:
            return -1.0 if r == MATRIX_FAILED and lin[2].shape[0] > 1 else np.inf
        for i in range(nx):
            work[i] = 0.0
        for i in range(nx, n):
            work[i] = -f_out[i]
        _solve(lin, work)
        lam = 1.0
        accepted = False
        for ls in range(12):
            for i in range(n):
                trial[i] = z[i] + lam * work[i]
            dae_rhs(trial, nx, w, tabs, Y, f_out, Vc, dx, Iinj, mis)
            e2 = max_abs(f_out, nx, n)[0]
            if e2 < err or ls == 11:
                accepted = e2 < err
                break
            lam *= 0.5
        _copy(z, trial)
        if not accepted and e2 >= err:
            err = e2
            break
        err = e2
    dae_rhs(z, nx, w, tabs, Y, f_out, Vc, dx, Iinj, mis)
    return max_abs(f_out, nx, n)[0]


@njit(cache=True, inline="always")
def _on_grid(t, h):
    """``t`` as the grid point k h it is within rounding of (summing h drifts: 1000 steps of 5 ms reach
    5 - 8e-14 s), else as it is (steps anchored at an event off the grid). For h = 1/n the point is k / n,
    the double nearest the decimal time (k * 0.005 misses it for a tenth of k)."""
    k = np.floor(t / h + 0.5)
    if abs(t / h - k) > 1e-6:
        return t
    n = np.floor(1.0 / h + 0.5)
    if abs(1.0 / h - n) < 1e-9 * n:
        return k / n
    return k * h


@njit(cache=True)
def integrate(t, t_end, h, z, f0, dz_prev, nx, w, tabs, Y, lin, jac_state, clamp_idx, clamp_lo, clamp_hi,
              tol, max_iter, rec_t, rec_z, rec_w, rec_pos, info):
    """Advance z from t to t_end with steps of at most h; record every step.

    ``f0`` holds [f; g] at the current point and is updated; ``dz_prev`` the last step's increment, for
    the predictor. ``clamp_idx`` rows are (state, scale slot): the state's limits are clamp_lo/hi times
    w[scale slot] at the step start (limits that move with a signal, e.g. IEEEX1's VRMAX Vt), or constant
    if the slot is -1. ``jac_state`` = [matrix valid (0/1), h it was built for, predictor valid (0/1), contraction
    rate of Newton with that matrix (-1: unknown), rate-test factor (0: off), largest step (adaptive
    step size when above h, else fixed h), local-error tolerance, current step, quiet steps so far]: the
    factorised iteration matrix, its rate, the predictor and the step carry over between calls (events
    reset matrix and predictor, and the caller resets the step to h).

    Adaptive step (opt-in, wadc.sim.simulator): the trapezoidal rule's local error is estimated from the
    difference between the quadratic predictor and the corrector (Milne's device: the predictor's error
    is h^3 x3 and the rule's h^3 x3 / 12, x3 the third derivative, so the local error is about
    |corrector - predictor| / 13, largest over the states). The step is only ever doubled or halved, so
    the iteration matrix (which depends on it) changes rarely: doubled after ADAPT_QUIET steps in a row
    with an error below a sixteenth of the tolerance (doubling multiplies it by about eight), at a time
    on the doubled step's grid, up to the largest step; halved after a step whose error exceeds the
    tolerance, and a step whose error exceeds ADAPT_REJECT times it is taken again at half the step. It
    never goes below h.
    Returns the time reached; ``info`` reports status, failure time, worst equation and its residual,
    counts of steps, Jacobian builds and Newton iterations, and the first record row written with a value
    that is not finite (INFO_NONFINITE, where the caller's -1 stays if there is none).
    """
    n = z.shape[0]
    nb = Y[0].shape[0] - 1
    F = np.empty(n)
    g = np.empty(n)
    work = np.empty(n)
    z0 = np.empty(n)
    zbest = np.empty(n)
    Vc = np.empty(nb, dtype=np.complex128)
    dx = np.empty(nx)
    Iinj = np.empty(nb, dtype=np.complex128)
    mis = np.empty(nb, dtype=np.complex128)
    lo_eff = clamp_lo.copy()
    hi_eff = clamp_hi.copy()
    # whether each clamped state was held at its limit at the end of the last step: a matrix built while
    # a state is held has a finite-difference column taken across the limit (a derivative jump over eps),
    # which freezes the state long after its input has turned back inside; it is rebuilt on a change
    held = np.zeros(clamp_idx.shape[0], dtype=np.bool_)
    hold = np.zeros(clamp_idx.shape[0], dtype=np.int64)   # in this iteration: 1 at its maximum, -1 minimum
    for k in range(clamp_idx.shape[0]):
        i = clamp_idx[k, 0]
        held[k] = f0[i] == 0.0 and (z[i] >= clamp_hi[k] or z[i] <= clamp_lo[k])
    info[INFO_STATUS] = OK
    adaptive = jac_state[5] > h
    hcur = min(max(jac_state[7], h), jac_state[5]) if adaptive else h
    zpred = np.empty(n if adaptive else 0)
    shrink = 0          # the step is hcur / 2**shrink; it shrinks when Newton fails (limiters switching)
    good = 0
    while t < t_end - 1e-12:
        if rec_t.shape[0] > 0 and rec_pos[0] >= rec_t.shape[0]:
            info[INFO_STATUS] = BUFFER_FULL      # the caller grows the record and calls again
            return t
        hs = hcur / (1 << shrink)
        clipped = t + hs > t_end - 1e-9 * h
        if clipped:
            hs = t_end - t
        if jac_state[0] == 0.0 or abs(hs - jac_state[1]) > 0.25 * jac_state[1]:
            r = _iteration_matrix(z, nx, hs, w, tabs, Y, lin, work)
            if r != MATRIX_OK:
                if r == MATRIX_FAILED and lin[2].shape[0] > 1:
                    info[INFO_STATUS] = NEED_ANALYSIS
                    info[INFO_T] = t
                    info[INFO_RES] = hs
                    return t
                info[INFO_STATUS] = DIVERGED
                info[INFO_T] = t
                info[INFO_WORST] = r          # the non-finite equation, or -1: singular
                info[INFO_RES] = np.inf
                return t
            jac_state[0] = 1.0
            jac_state[1] = hs
            jac_state[3] = -1.0
            info[INFO_JAC] += 1
        _copy(z0, z)
        # limits of this step; a limit that moves with a signal (scale slot) is taken at the step start, so
        # within a step every limit is fixed and the clamp is exact (the limit lags its signal by one step)
        for k in range(clamp_idx.shape[0]):
            sc = 1.0 if clamp_idx[k, 1] < 0 else w[clamp_idx[k, 1]]
            lo_eff[k] = clamp_lo[k] * sc
            hi_eff[k] = clamp_hi[k] * sc
        full = abs(hs - hcur) <= 1e-9 * h
        quadratic = full and jac_state[2] >= 2.0
        if quadratic:
            # quadratic extrapolation through the last three points: first residual O(h^3)
            for i in range(n):
                z[i] += 2.0 * dz_prev[i] - dz_prev[n + i]
        elif full and jac_state[2] >= 1.0:
            # linear extrapolation: first residual O(h^2) instead of O(h)
            for i in range(n):
                z[i] += dz_prev[i]
        for k in range(clamp_idx.shape[0]):
            # a state held at its limit is predicted to stay there (extrapolating its last move off the
            # limit would start Newton on the wrong side of it)
            i = clamp_idx[k, 0]
            if held[k] or z[i] > hi_eff[k] or z[i] < lo_eff[k]:
                z[i] = min(max(z0[i], lo_eff[k]), hi_eff[k]) if held[k] else min(max(z[i], lo_eff[k]), hi_eff[k])
        if adaptive:
            _copy(zpred, z)
        converged = False
        consistent = True       # g (hence w and f0) evaluated at the accepted z, to within tol
        best = np.inf
        for attempt in range(2):
            last = np.inf
            prev_step = -1.0
            for it in range(max_iter):
                dae_rhs(z, nx, w, tabs, Y, g, Vc, dx, Iinj, mis)
                for i in range(n):
                    if i < nx:
                        F[i] = z[i] - z0[i] - 0.5 * hs * (g[i] + f0[i])
                    else:
                        F[i] = g[i]
                # a state at its limit whose kernel holds it there (derivative not pointing back
                # inside) obeys x = limit instead of the trapezoidal rule: it reached the limit in this step
                for k in range(clamp_idx.shape[0]):
                    i = clamp_idx[k, 0]
                    hold[k] = 1 if z[i] >= hi_eff[k] and g[i] >= 0.0 else (-1 if z[i] <= lo_eff[k] and g[i] <= 0.0
                                                                           else 0)
                    if hold[k] != 0:
                        F[i] = 0.0
                err, worst = max_abs(F, 0, n)
                info[INFO_ITER] += 1
                if err < tol:
                    converged = True
                    break
                if err < best:
                    best = err
                    _copy(zbest, z)
                if not np.isfinite(err) or (it > 3 and err > 0.5 * last):
                    break
                last = err
                for i in range(n):
                    work[i] = -F[i]
                _solve(lin, work)
                for k in range(clamp_idx.shape[0]):
                    if hold[k] != 0:
                        # a held state stays on its limit whatever the (chord) matrix row says
                        work[clamp_idx[k, 0]] = 0.0
                step = 0.0
                for i in range(n):
                    z[i] += work[i]
                    step = max(step, abs(work[i]))
                for k in range(clamp_idx.shape[0]):
                    i = clamp_idx[k, 0]
                    if z[i] > hi_eff[k]:
                        z[i] = hi_eff[k]
                    elif z[i] < lo_eff[k]:
                        z[i] = lo_eff[k]
                if step < tol:
                    # converged on the increment; g (hence w and f0) lags z by less than tol. A rate still
                    # unknown is learnt here (steps of two iterations that end on this test would never
                    # learn it, and the rate test below would never accept: EI_33 at 5 ms took 3,116
                    # iterations for 2,000 steps, 2,012 with it); a known one is left to the others
                    if prev_step > 0.0 and jac_state[3] < 0.0:
                        jac_state[3] = step / prev_step
                    converged = True
                    break
                # convergence-rate test (simplified Newton as in Hairer & Wanner's RADAU5): with a
                # contraction rate theta the error left after this update is about theta / (1 - theta)
                # times its size. theta is measured from successive increments; on the first iteration
                # that of the last steps with the same matrix stands in (unknown, -1, after a rebuild)
                theta = step / prev_step if prev_step > 0.0 else jac_state[3]
                if prev_step > 0.0:
                    jac_state[3] = theta
                prev_step = step
                if 0.0 <= theta < 0.5 and theta / (1.0 - theta) * step < jac_state[4] * tol:
                    converged = True
                    consistent = False
                    break
            if converged:
                break
            # slow or failed: rebuild the iteration matrix at the step start and try once more
            _copy(z, z0)
            if attempt == 0:
                r = _iteration_matrix(z, nx, hs, w, tabs, Y, lin, work)
                if r != MATRIX_OK:
                    if r == MATRIX_FAILED and lin[2].shape[0] > 1:
                        info[INFO_STATUS] = NEED_ANALYSIS
                        info[INFO_T] = t
                        info[INFO_RES] = hs
                        return t
                    break
                jac_state[0] = 1.0
                jac_state[1] = hs
                jac_state[3] = -1.0
                info[INFO_JAC] += 1
        if not converged and shrink < 6:
            shrink += 1
            good = 0
            jac_state[0] = 0.0
            jac_state[2] = 0.0
            continue
        if not converged and best < 100.0 * tol:
            # a limiter chattering at the smallest step: the residual is tiny but will not go below tol;
            # accept the best iterate (counted) rather than stop the run
            _copy(z, zbest)
            dae_rhs(z, nx, w, tabs, Y, g, Vc, dx, Iinj, mis)
            info[INFO_RELAXED] += 1
            converged = True
        if not converged:
            info[INFO_STATUS] = DIVERGED
            info[INFO_T] = t + hs
            info[INFO_WORST] = worst
            info[INFO_RES] = err
            _copy(z, z0)         # back to the last accepted point, from which the caller may retry
            dae_rhs(z, nx, w, tabs, Y, f0, Vc, dx, Iinj, mis)
            return t
        hcur_next = hcur
        if adaptive and quadratic and shrink == 0:
            lte = 0.0
            for i in range(nx):
                lte = max(lte, abs(z[i] - zpred[i]))
            lte /= 13.0
            if lte > ADAPT_REJECT * jac_state[6] and hcur > h:
                # too large a step for what happened in it: back to its start, at half the step
                _copy(z, z0)
                dae_rhs(z, nx, w, tabs, Y, f0, Vc, dx, Iinj, mis)
                hcur = max(0.5 * hcur, h)
                jac_state[7] = hcur
                jac_state[2] = 0.0
                jac_state[8] = 0.0
                info[INFO_REJECTED] += 1
                continue
            if lte > jac_state[6]:
                hcur_next = max(0.5 * hcur, h)
                jac_state[8] = 0.0
            else:
                jac_state[8] = jac_state[8] + 1.0 if lte < jac_state[6] / 16.0 else 0.0
                if jac_state[8] >= ADAPT_QUIET and 2.0 * hcur <= jac_state[5] * (1.0 + 1e-9):
                    on_grid = (t + hs) / (2.0 * hcur)
                    if abs(on_grid - np.rint(on_grid)) < 1e-6:     # on the doubled step's grid
                        hcur_next = 2.0 * hcur
                        jac_state[8] = 0.0
        if not consistent:
            # accepted on the rate test: the last update is larger than tol, so g, the signals w and the
            # derivative f0 the next step starts from are evaluated at the accepted point (no solve)
            dae_rhs(z, nx, w, tabs, Y, g, Vc, dx, Iinj, mis)
        _copy(f0, g)
        for k in range(clamp_idx.shape[0]):
            i = clamp_idx[k, 0]
            now = (z[i] >= hi_eff[k] and g[i] >= 0.0) or (z[i] <= lo_eff[k] and g[i] <= 0.0)
            if now != held[k]:
                held[k] = now
                jac_state[0] = 0.0
        for i in range(n):
            dz_prev[n + i] = dz_prev[i]
            dz_prev[i] = z[i] - z0[i]
        jac_state[2] = min(jac_state[2] + 1.0, 2.0) if full else 0.0
        if hcur_next != hcur:
            hcur = hcur_next
            jac_state[7] = hcur
            jac_state[2] = 0.0      # the last increments are of another step: the predictor starts again
        if shrink > 0:
            good += 1
            if good >= 4:
                shrink -= 1
                good = 0
        if it > 2 and not 0.0 <= jac_state[3] < THETA_KEEP:
            jac_state[0] = 0.0   # slow convergence: refresh the iteration matrix for the next step
        if clipped:                 # the step was cut to end on t_end: it ends there, on the grid or not
            t = t_end
        else:
            t = _on_grid(t + hs, h)
            if t_end - t < 1e-9 * h:
                t = t_end
        p = rec_pos[0]
        if p < rec_t.shape[0]:
            rec_t[p] = t
            finite_z = _copy_finite(rec_z[p], z)
            finite_w = _copy_finite(rec_w[p], w)
            if not (finite_z and finite_w) and info[INFO_NONFINITE] < 0.0:
                info[INFO_NONFINITE] = p
            rec_pos[0] = p + 1
        info[INFO_STEPS] += 1
    return t


def analyse(z, nx, h, w, tabs, Y, pattern: "_sp.Pattern") -> "_sp.SparseLU":
    """Choose the sparse pivot sequence on the iteration matrix at (z, w) for step h (0: algebraic).

    Raises FloatingPointError(row) if an entry is not finite (row: its equation), RuntimeError if the
    matrix is singular."""
    jval = np.empty(pattern.nnz)
    rhs_jacobian_sparse(z.copy(), nx, w.copy(), tabs, Y, pattern.jp, pattern.ji, pattern.cptr, pattern.corder,
                        jval, np.empty(z.shape[0]))
    iteration_values(nx, h, jval, pattern.ji, pattern.jp, jval)
    bad = np.flatnonzero(~np.isfinite(jval))
    if bad.size:
        raise FloatingPointError(int(pattern.ji[bad[0]]))
    return _sp.SparseLU(pattern, jval)


# --- which compiled kernels a case runs on -------------------------------------------------------------
# numba links a callee's whole module into each caller and optimises it again there, so every model kernel
# that ``evaluate`` calls is optimised once per layer above it (evaluate, dae_rhs, the two Jacobians,
# _iteration_matrix, solve_algebraic, integrate): on a first run most of the compile time is model code
# the case does not use (docs/benchmarks.md). A case therefore runs on kernels compiled from this file's own
# source with the calls of its absent device tables left out of ``evaluate`` (those calls loop over zero
# rows: the numerics are the same), written beside numba's cache so that cache=True holds, named by the
# digest of every kernel source (an edit gives a new module, never a stale one) and the set of tables.
# The kernels of this module itself are the complete set (every model), compiled by ``wadc warmup``.

#: the entry points called from Python; a set of kernels is ready when all are in numba's cache
ENTRIES = ("integrate", "solve_algebraic", "rhs_jacobian_sparse", "dae_rhs", "iteration_values")
#: WADC_KERNELS=case (default): a case's own set of kernels, the complete set when only that one is cached;
#: WADC_KERNELS=complete: always the complete set (one compile for every case: the test suite, warm-up)
KERNELS_ENV = "WADC_KERNELS"
SUBSET_PREFIX = "wadc_dae_"
_CALL = re.compile(r"^\s+\w+_(?:output|deriv)\(tabs\[(\d+)\]\[0\], tabs\[\1\]\[1\], ")
_chosen: dict = {}
_force_complete = [False]


def present_tables(tabs) -> tuple[bool, ...]:
    """Which device tables of ``tabs`` (in TABLE_ORDER) have rows."""
    return tuple(t[0].shape[0] > 0 for t in tabs)


def kernel_mode() -> str:
    mode = os.environ.get(KERNELS_ENV, "case")
    if mode not in ("case", "complete"):
        raise ValueError(f"environment variable {KERNELS_ENV}={mode!r}: expected 'case' (kernels compiled for "
                         f"each case's device models, the default) or 'complete' (every model, one compile)")
    return mode


def subset_source(present: tuple[bool, ...], sparse: bool) -> str:
    """This file's source with ``evaluate`` calling only the kernels of the present tables, and its kernels
    compiled for one linear-algebra path."""
    src = Path(__file__).read_text()
    flags = "DENSE_ONLY = False\nSPARSE_ONLY = False\n"
    if src.count(flags) != 1:
        raise RuntimeError("wadc.sim.dae must define DENSE_ONLY and SPARSE_ONLY (in that order, once): the "
                           "generated kernels depend on it")
    src = src.replace(flags, f"DENSE_ONLY = {not sparse}\nSPARSE_ONLY = {sparse}\n")
    start = src.index("\ndef evaluate(")
    end = src.index("\n    yp, yj, yx = Y", start)
    lines = src[start:end].splitlines(keepends=True)
    calls = [int(m.group(1)) for ln in lines if (m := _CALL.match(ln))]
    if sorted(calls) != sorted(2 * list(range(len(TABLE_ORDER)))):
        raise RuntimeError("wadc.sim.dae.evaluate must call each table's output and deriv kernel once, one call "
                           "per line as 'kernel(tabs[k][0], tabs[k][1], ...)': the generated kernels depend on it")
    kept = [ln for ln in lines if not ((m := _CALL.match(ln)) and not present[int(m.group(1))])]
    used = ", ".join(tables_of(present)) or "none"
    header = (f"# Generated by wadc.sim.dae.kernels from wadc/sim/dae.py for the device tables {used}, "
              f"{'sparse' if sparse else 'dense'} linear algebra.\n"
              f"# Do not edit: named by the digest of the kernel sources, replaced when they change.\n")
    return header + src[:start] + "".join(kept) + src[end:]


def _subset(present: tuple[bool, ...], sparse: bool):
    """The generated module of kernels for ``present`` and the path (written once, imported), or None if it
    cannot be written (a read-only cache: then numba could not cache it either, and the complete set serves)."""
    mask = sum(1 << i for i, p in enumerate(present) if p)
    name = f"{SUBSET_PREFIX}{_kernel_cache.source_digest()[:16]}_{mask:04x}{'s' if sparse else 'd'}"
    if name in sys.modules:
        return sys.modules[name]
    _jit.load_numba()            # a generated set is numba's (CACHE_DIR is set once numba is loaded)
    folder = Path(CACHE_DIR) / "generated"
    path = folder / f"{name}.py"
    try:
        if not path.exists():
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{name}.{os.getpid()}.tmp"
            tmp.write_text(subset_source(present, sparse))
            try:
                # created once, never replaced: numba's cache index is keyed on the file's time stamp, and
                # parallel workers generating the same module must not invalidate each other's caches
                os.link(tmp, path)
            except FileExistsError:
                pass
            except OSError:             # no hard links on this file system: a rename, if still absent
                if not path.exists():
                    os.replace(tmp, path)
            finally:
                tmp.unlink(missing_ok=True)
    except OSError:
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    _prune_generated(folder, Path(mod.integrate._cache._cache_path), name[:len(SUBSET_PREFIX) + 16])
    return mod


def _prune_generated(folder: Path, cache: Path, current: str) -> None:
    """Generated kernels of older sources (another digest), and numba's caches of them, are never loaded
    again: removed when a current one is first used."""
    for where in {folder, cache}:
        for f in where.glob(f"{SUBSET_PREFIX}*"):
            if not f.name.startswith(current):
                f.unlink(missing_ok=True)


def kernels(tabs, sparse: bool):
    """The compiled entry points (``integrate``, ``solve_algebraic``, ``analyse``, ``rhs_jacobian_sparse``,
    ``dae_rhs``, ...) to run device tables ``tabs`` on with the sparse (or dense) linear algebra: a module
    with this module's functions."""
    key = (present_tables(tabs), sparse)
    mod = _chosen.get(key)
    if mod is None:
        mod = _chosen[key] = _choose(*key)
    return mod


def _choose(present: tuple[bool, ...], sparse: bool):
    me = sys.modules[__name__]
    if not _force_complete[0]:
        from wadc.sim import aot          # the complete set compiled ahead of time, if built: no numba
        ahead = aot.kernel_set()
        if ahead is not None:
            return ahead
    if all(present) or _force_complete[0] or kernel_mode() == "complete":
        return me
    sub = _subset(present, sparse)
    if sub is None:
        return me
    if _kernel_cache.is_cached(*(getattr(sub, k) for k in ENTRIES)) is False and \
            _kernel_cache.is_cached(*(getattr(me, k) for k in ENTRIES)):
        return me            # the complete set is compiled (wadc warmup) and this case's is not: load it
    if _jit.quick_allowed() and _kernel_cache.is_cached(*(getattr(sub, k) for k in ENTRIES)) is False:
        # a one-off run (wadc simulate): compiled cheaply, in a cache of its own (wadc._jit), checked too
        if _jit.use_quick():
            _check_cache()
            cache = Path(sub.integrate._cache._cache_path)
            _prune_generated(cache, cache, sub.__name__[:len(SUBSET_PREFIX) + 16])
    return sub


@contextmanager
def complete_kernels():
    """Within this context every case runs on the complete set of kernels (what ``wadc warmup`` compiles)."""
    saved = dict(_chosen)
    _chosen.clear()
    _force_complete[0] = True
    try:
        yield
    finally:
        _force_complete[0] = False
        _chosen.clear()
        _chosen.update(saved)


def tables_of(present: tuple[bool, ...]) -> list[str]:
    return [name for name, p in zip(TABLE_ORDER, present) if p]


if __name__ == "wadc.sim.dae":      # not in the generated copies
    def _check_cache() -> None:
        # numba loads a kernel from its cache on the first call, not at definition: checked once numba is
        # loaded (wadc._jit), before any call, against the sources of every kernel linked in (kernel_cache)
        global CACHE_DIR, CACHE_REBUILT
        CACHE_DIR, CACHE_REBUILT = _kernel_cache.drop_stale(integrate)   # reported by ``wadc warmup``

    _jit.on_numba(_check_cache)

    def __getattr__(name: str):
        # CACHE_DIR and CACHE_REBUILT are numba's: asking for them loads numba (a run on ahead-of-time
        # kernels never does)
        if name in ("CACHE_DIR", "CACHE_REBUILT"):
            _jit.load_numba()
            return globals()[name]
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
