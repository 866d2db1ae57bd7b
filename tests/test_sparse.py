"""The sparse path: LU refactorised on a fixed pivot sequence, structural Jacobian pattern, and dense and
sparse simulations agreeing to solver tolerance (Kundur, and the bundled 39-bus system)."""

import numpy as np
import pytest
import scipy.sparse as sp

from wadc.analysis.linear import dae_jacobian
from wadc.case.loader import load_case
from wadc.errors import SimulationDiverged
from wadc.sim.events import BusFault
from wadc.sim.simulator import Simulator
from wadc.sim.sparse import Pattern, SparseLU, refactor, solve
from wadc.sim.system import build_system


def _matrix(n, seed):
    """A sparse, unsymmetric, well-conditioned test matrix with a zero-free but weak diagonal."""
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=4.0 / n, random_state=seed, format="coo")
    A = (A + sp.diags(rng.uniform(0.5, 1.0, n) * rng.choice([-1, 1], n))).tocsc()
    A.sum_duplicates()
    return A


def _lu_on(A, values_from=None):
    coo = A.tocoo()
    pat = Pattern(A.shape[0], coo.row.astype(np.int64), coo.col.astype(np.int64))
    M = sp.csc_matrix((np.ones(pat.nnz), pat.ji, pat.jp), shape=A.shape)

    def vals(B):
        Bd = B.tocsc()
        return np.asarray(Bd[pat.ji, np.repeat(np.arange(B.shape[0]), np.diff(pat.jp))]).ravel()
    assert M.nnz == pat.nnz
    lu = SparseLU(pat, vals(A if values_from is None else values_from))
    return pat, lu, vals


def test_refactor_and_solve_match_a_direct_solve():
    A = _matrix(400, 3)
    pat, lu, vals = _lu_on(A)
    # a different matrix with the same pattern, factorised on the first one's pivot sequence
    B = A.copy()
    B.data = B.data * np.random.default_rng(4).uniform(0.8, 1.2, B.data.size)
    lu.lval[:] = 0.0
    np.add.at(lu.lval, lu.dest, vals(B))
    assert refactor(lu.lp, lu.lj, lu.ldiag, lu.lval, lu.wv)
    x_true = np.random.default_rng(5).standard_normal(400)
    b = B @ x_true
    solve(lu.lp, lu.lj, lu.ldiag, lu.lval, lu.perm_r, lu.perm_c, lu.wv, b)
    assert np.abs(b - x_true).max() < 1e-9


def test_refactor_refuses_a_pivot_sequence_that_no_longer_fits():
    A = sp.csc_matrix(np.array([[1.0, 2.0], [3.0, 4.0]]))
    pat, lu, vals = _lu_on(A)
    # zero where the sequence pivots first: the sequence must be chosen again
    B = sp.csc_matrix(np.array([[1.0, 2.0], [3.0, 4.0]]))
    first = lu.perm_c.tolist().index(0)
    B[lu.perm_r.tolist().index(0), first] = 0.0
    lu.lval[:] = 0.0
    np.add.at(lu.lval, lu.dest, vals(B))
    assert not refactor(lu.lp, lu.lj, lu.ldiag, lu.lval, lu.wv)


@pytest.mark.parametrize("name,variant", [("kundur-textbook", "st1a-pss+governors"), ("kundur-wind", None)])
def test_structural_pattern_covers_every_jacobian_entry(name, variant):
    s = build_system(load_case(name, variant=variant))
    pat = s.jacobian_pattern()
    P = sp.csc_matrix((np.ones(pat.nnz), pat.ji, pat.jp), shape=(s.n, s.n)).toarray()
    # column by column, independently of the pattern (wadc's own Jacobian uses it)
    z0, n = s.z0(), s.n
    J = np.empty((n, n))
    for j in range(n):
        d = 1e-6 * max(1.0, abs(z0[j]))
        zp, zm = z0.copy(), z0.copy()
        zp[j] += d
        zm[j] -= d
        J[:, j] = (s.rhs(zp) - s.rhs(zm)) / (2 * d)
    assert np.count_nonzero(J) > 0.5 * s.n
    assert np.count_nonzero((np.abs(J) > 0) & (P == 0)) == 0
    assert np.allclose(dae_jacobian(s), J, rtol=0, atol=1e-9)
    assert pat.nnz < 0.25 * s.n ** 2 and pat.ncolours < s.n / 3


@pytest.mark.parametrize("name,variant,bus,t_end", [("kundur-textbook", "st1a-pss+governors", 8, 5.0),
                                                    ("ieee39", None, 16, 3.0)])
def test_dense_and_sparse_paths_agree(name, variant, bus, t_end):
    s = build_system(load_case(name, variant=variant))
    runs = []
    for sparse in (False, True):
        sim = Simulator(s, sparse=sparse)
        sim.add(BusFault(bus, 1.0, 1.1, 0.0, 1e-4))
        runs.append(sim.run(t_end))
    a, b = runs
    assert np.array_equal(a.t, b.t)
    # same equations, same Newton decisions: they differ only in rounding, far below the 1e-6 tolerance
    assert np.abs(a.Z - b.Z).max() < 1e-8


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("rebuild", [False, True])
def test_nan_in_a_kernel_is_divergence_not_convergence(sparse, rebuild):
    """A NaN parameter makes one derivative NaN. Seen first by the Newton residual (iteration matrix kept)
    or by a Jacobian rebuild, it must stop the run naming its device, not hide behind finite residuals."""
    s = build_system(load_case("kundur-textbook", variant="st1a-pss+governors"))
    sim = Simulator(s, sparse=sparse)
    sim.advance(0.5)
    P, r, c = sim.parameter_cell("G1.gov", "Ts")
    P[r, c] = float("nan")
    if rebuild:
        sim._invalidate()
    with pytest.raises(SimulationDiverged, match="G1.gov"):
        sim.advance(1.0)
