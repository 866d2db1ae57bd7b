"""Sparse linear algebra of the DAE: column colouring, and an LU refactorised with a fixed pivot sequence.

The iteration matrix of a large network is more than 99 % zeros, and its pattern never changes during a
run (branches out of service keep their entries, as zeros). So, as KLU does for ANDES:

- the pivot sequence is chosen once, by SuperLU (scipy; minimum-degree order on M + M', threshold
  pivoting preferring the diagonal) on a numeric matrix: ``B = Pr M Pc`` with ``B[perm_r[i], perm_c[j]] = M[i, j]``
  (kept on disk per matrix, :func:`pivot_sequence`, so that a repeated run needs no scipy);
- the pattern of L + U for that sequence is computed once (symbolic elimination of B, no pivoting);
- every rebuild refactorises numerically in compiled code on that pattern (row-by-row, IKJ order) and a
  solve is two compiled triangular sweeps. A pivot that became tiny (an event changed the matrix a lot)
  reports failure, and the caller chooses a new sequence at the current matrix.

Finite differences of the residual need only as many evaluations as there are colours: columns that
share no row can be perturbed together (greedy distance-2 colouring of the structural pattern).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import os
from importlib.metadata import version

import numpy as np

from wadc._jit import njit
from wadc.sim import kernel_cache

#: a pivot smaller than this times the largest entry of its row of B is refused (new analysis)
PIVOT_REL_TOL = 1e-10


@njit(cache=True)
def colour_columns(n, jp, ji, rp, rj):
    """Greedy colouring: columns sharing a row get different colours. (jp, ji) CSC, (rp, rj) CSR."""
    colour = np.full(n, -1, dtype=np.int64)
    mark = np.full(n + 1, -1, dtype=np.int64)   # mark[c] == j: colour c is taken by a neighbour of j
    ncol = 0
    for j in range(n):
        for p in range(jp[j], jp[j + 1]):
            i = ji[p]
            for q in range(rp[i], rp[i + 1]):
                c = colour[rj[q]]
                if c >= 0:
                    mark[c] = j
        c = 0
        while mark[c] == j:
            c += 1
        colour[j] = c
        if c + 1 > ncol:
            ncol = c + 1
    return colour, ncol


@njit(cache=True)
def symbolic_lu(n, bp, bj):
    """Pattern of L + U of B (CSR pattern bp, bj; diagonal included) eliminated without pivoting.

    Returns (lp, lj, ldiag): CSR with sorted columns and the position of each diagonal entry.
    """
    mark = np.full(n, -1, dtype=np.int64)
    rows_p = np.zeros(n + 1, dtype=np.int64)
    cap = max(4 * bj.shape[0], 16)
    lj = np.empty(cap, dtype=np.int64)
    nnz = 0
    # U part of each finished row, for merging: stored in lj itself (row k's entries > k)
    ldiag = np.empty(n, dtype=np.int64)
    for i in range(n):
        lo = i
        for p in range(bp[i], bp[i + 1]):
            j = bj[p]
            mark[j] = i
            if j < lo:
                lo = j
        mark[i] = i
        # process lower entries in increasing order; fill from U rows may add more, all > current k
        k = lo
        while k < i:
            if mark[k] == i:
                for q in range(ldiag[k] + 1, rows_p[k + 1]):
                    mark[lj[q]] = i
            k += 1
        # gather row i in increasing column order
        count = 0
        for j in range(lo, n):
            if mark[j] == i:
                count += 1
        if nnz + count > lj.shape[0]:
            grown = np.empty(max(2 * lj.shape[0], nnz + count), dtype=np.int64)
            for q in range(nnz):        # not a slice assignment: its shape check costs ~2 s of compile
                grown[q] = lj[q]
            lj = grown
        for j in range(lo, n):
            if mark[j] == i:
                if j == i:
                    ldiag[i] = nnz
                lj[nnz] = j
                nnz += 1
        rows_p[i + 1] = nnz
    return rows_p, lj[:nnz].copy(), ldiag


@njit(cache=True)
def refactor(lp, lj, ldiag, lval, wv):
    """In-place numeric LU of the values in ``lval`` (B scattered onto the L + U pattern, fill zero).

    Unit-diagonal L below, U on and above the diagonal. Returns False on a pivot that is zero, not
    finite, or tiny against its row (the pivot sequence no longer suits the matrix).
    """
    n = lp.shape[0] - 1
    for i in range(n):
        rowmax = 0.0
        for p in range(lp[i], lp[i + 1]):
            v = lval[p]
            wv[lj[p]] = v
            if abs(v) > rowmax:
                rowmax = abs(v)
        for p in range(lp[i], ldiag[i]):
            k = lj[p]
            lik = wv[k] / lval[ldiag[k]]
            wv[k] = lik
            if lik != 0.0:
                for q in range(ldiag[k] + 1, lp[k + 1]):
                    wv[lj[q]] -= lik * lval[q]
        for p in range(lp[i], lp[i + 1]):
            lval[p] = wv[lj[p]]
        piv = lval[ldiag[i]]
        if not abs(piv) > PIVOT_REL_TOL * rowmax:
            return False
    return True


@njit(cache=True)
def solve(lp, lj, ldiag, lval, perm_r, perm_c, wv, b):
    """b <- M^-1 b, with B = Pr M Pc factorised in (lp, lj, ldiag, lval)."""
    n = lp.shape[0] - 1
    for i in range(n):
        wv[perm_r[i]] = b[i]
    for i in range(n):
        acc = wv[i]
        for p in range(lp[i], ldiag[i]):
            acc -= lval[p] * wv[lj[p]]
        wv[i] = acc
    for i in range(n - 1, -1, -1):
        acc = wv[i]
        for p in range(ldiag[i] + 1, lp[i + 1]):
            acc -= lval[p] * wv[lj[p]]
        wv[i] = acc / lval[ldiag[i]]
    for k in range(n):
        b[k] = wv[perm_c[k]]


@njit(cache=True)
def _destinations(n, jp, ji, perm_r, perm_c, lp, lj):
    """Position in the L + U value array of every entry of M's pattern (CSC) and of M's diagonal."""
    dest = np.empty(ji.shape[0], dtype=np.int64)
    ddest = np.full(n, -1, dtype=np.int64)
    for j in range(n):
        cj = perm_c[j]
        for p in range(jp[j], jp[j + 1]):
            r = perm_r[ji[p]]
            lo, hi = lp[r], lp[r + 1]
            while lo < hi:                     # binary search of column cj in sorted row r
                mid = (lo + hi) // 2
                if lj[mid] < cj:
                    lo = mid + 1
                else:
                    hi = mid
            dest[p] = lo
            if ji[p] == j:
                ddest[j] = lo
    return dest, ddest


def compressed_pattern(n: int, major: np.ndarray, minor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pointers, indices) of the n x n pattern with entries at (major, minor): CSR for (rows, cols), CSC for
    (cols, rows); duplicates merged, indices sorted (scipy's canonical format; no scipy import)."""
    key = np.sort(major.astype(np.int64) * n + minor.astype(np.int64))
    key = key[np.concatenate(([True], key[1:] != key[:-1]))]     # not np.unique: it imports numpy.ma (20 ms)
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(key // n, minlength=n), out=ptr[1:])
    return ptr, key % n


class Pattern:
    """Structural pattern of the Jacobian (CSC, diagonal included) with its column colouring."""

    def __init__(self, n: int, rows: np.ndarray, cols: np.ndarray):
        diag = np.arange(n)
        rows, cols = np.concatenate([rows, diag]), np.concatenate([cols, diag])
        self.n = n
        self.jp, self.ji = compressed_pattern(n, cols, rows)
        rp, rj = compressed_pattern(n, rows, cols)
        colour, ncol = colour_columns(n, self.jp, self.ji, rp, rj)
        order = np.argsort(colour, kind="stable").astype(np.int64)
        self.corder = order
        self.cptr = np.searchsorted(colour[order], np.arange(ncol + 1)).astype(np.int64)
        self.ncolours = int(ncol)

    @property
    def nnz(self) -> int:
        return int(self.ji.size)


#: SuperLU's options for the pivot sequence, part of the key of a cached choice
_SUPERLU = {"permc_spec": "MMD_AT_PLUS_A", "diag_pivot_thresh": 0.01}
#: cached choices kept at most: a training run analyses at many one-off points, so when the folder is full the
#: least recently written tenth goes (a full cache that stopped writing would lose the initial points of cases
#: run after a training, the choices that repeat)
PIVOT_CACHE_MAX = 4096


@functools.cache
def _scipy_version() -> str | None:
    """scipy's version from its metadata (5 ms a look-up, importing scipy 0.2-0.3 s); None if scipy is not
    installed as a distribution (then nothing is cached)."""
    try:
        return version("scipy")
    except Exception:
        return None


def pivot_sequence(pattern: Pattern, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SuperLU's row and column permutations (perm_r, perm_c) for the matrix ``values`` on ``pattern``.

    SuperLU's choice is a function of the matrix and its options only, so it is kept in wadc's cache
    folder, keyed by a digest of the pattern, the values, the options and scipy's version: a run that
    analyses the same matrix again (every run of a case starts from the same point) reads it back instead of
    importing scipy (most of a short run's start-up). Read with ``allow_pickle=False`` and checked to be two
    permutations of range(n); anything else is chosen again."""
    n = pattern.n
    scipy_version = _scipy_version()
    h = hashlib.sha1(repr((n, sorted(_SUPERLU.items()), scipy_version)).encode())
    for a in (pattern.jp, pattern.ji, np.ascontiguousarray(values, dtype=np.float64)):
        h.update(a.tobytes())
    path = kernel_cache.user_cache() / "pivots" / f"{h.hexdigest()}.npy"
    if scipy_version is not None and path.exists():
        try:
            perm = np.load(path, allow_pickle=False)
            if perm.shape == (2, n) and perm.dtype == np.int64 and \
                    all(np.array_equal(np.sort(p), np.arange(n)) for p in perm):
                return perm[0].copy(), perm[1].copy()
        except (OSError, ValueError):
            pass                      # unreadable: chosen again below and rewritten
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu
    M = sp.csc_matrix((values, pattern.ji, pattern.jp), shape=(n, n))
    # minimum degree on A + A' (the pattern is structurally symmetric) and a diagonal preferred unless
    # 100x smaller than the column's largest entry: half the fill of COLAMD with partial pivoting on
    # npcc (10.0k against 19.3k entries in L + U); the refactorisation refuses pivots that grew tiny
    lu = splu(M, **_SUPERLU)
    perm_r, perm_c = lu.perm_r.astype(np.int64), lu.perm_c.astype(np.int64)
    if scipy_version is not None:
        try:
            folder = path.parent
            folder.mkdir(parents=True, exist_ok=True)
            kept = list(folder.glob("*.npy"))
            if len(kept) >= PIVOT_CACHE_MAX:
                kept.sort(key=lambda f: f.stat().st_mtime)
                for f in kept[:len(kept) - PIVOT_CACHE_MAX + 1 + PIVOT_CACHE_MAX // 10]:
                    f.unlink(missing_ok=True)
            tmp = folder / f".{path.stem}.{os.getpid()}.npy"
            np.save(tmp, np.stack([perm_r, perm_c]))
            os.replace(tmp, path)
        except OSError:               # a read-only cache: chosen again next time
            pass
    return perm_r, perm_c


class SparseLU:
    """A pivot sequence and the L + U pattern for matrices with ``pattern``; arrays for the compiled code.

    ``values``: M's entries in the pattern's CSC order, the matrix the pivot sequence is chosen on.
    """

    def __init__(self, pattern: Pattern, values: np.ndarray):
        n = pattern.n
        self.perm_r, self.perm_c = pivot_sequence(pattern, values)
        bp, bj = compressed_pattern(n, self.perm_r[pattern.ji], self.perm_c[np.repeat(np.arange(n), np.diff(pattern.jp))])
        self.lp, self.lj, self.ldiag = symbolic_lu(n, bp, bj)
        self.dest, self.ddest = _destinations(n, pattern.jp, pattern.ji, self.perm_r, self.perm_c, self.lp, self.lj)
        self.lval = np.zeros(self.lj.size)
        self.wv = np.zeros(n)

    @property
    def nnz(self) -> int:
        return int(self.lj.size)

    def fresh(self) -> "SparseLU":
        """The same pivot sequence and pattern with value and work arrays of its own (another simulator)."""
        other = copy.copy(self)
        other.lval = np.zeros_like(self.lval)
        other.wv = np.zeros_like(self.wv)
        return other
