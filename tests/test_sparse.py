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
    runs = {}
    for rate_test in (False, True):
        for sparse in (False, True):
            sim = Simulator(s, sparse=sparse, rate_test=rate_test)
            sim.add(BusFault(bus, 1.0, 1.1, 0.0, 1e-4))
            runs[rate_test, sparse] = sim.run(t_end)
    a, b = runs[False, False], runs[False, True]
    assert np.array_equal(a.t, b.t)
    # same equations, same Newton decisions: they differ only in rounding, far below the 1e-6 tolerance
    assert np.abs(a.Z - b.Z).max() < 1e-8
    # the convergence-rate test decides on a ratio of increments, so rounding can move a decision by one
    # iteration: the two paths then differ by about the Newton tolerance. Against the run without it, a
    # limiter may switch a step apart (ieee39: an IEEEX1 regulator on VRMAX Vt, 0.15 % of its swing)
    a, b = runs[True, False], runs[True, True]
    assert np.array_equal(a.t, b.t)
    assert np.abs(a.Z - b.Z).max() < 1e-5
    ref = runs[False, True].Z
    assert (np.abs(b.Z - ref).max(axis=0) <= 0.005 * np.ptp(ref, axis=0) + 1e-5).all()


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


def _dense_fd_jacobian(s, z, w, Y):
    """Column-by-column central differences of [f; g], independent of any pattern."""
    J = np.empty((s.n, s.n))
    for j in range(s.n):
        d = 1e-6 * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += d
        zm[j] -= d
        J[:, j] = (s.rhs(zp, w.copy(), Y) - s.rhs(zm, w.copy(), Y)) / (2 * d)
    return J


@pytest.mark.parametrize("name,bus,times", [("ieee39", 16, (1.05, 1.5, 2.0)), ("npcc", 105, (1.05, 1.5, 3.0))])
def test_probed_pattern_covers_the_jacobian_along_a_faulted_run(name, bus, times):
    """The probed pattern holds every entry of the Jacobian at points of a faulted run: in the fault,
    after it (ieee39: GENROU_10's PSS on its output limit from 1.39 to 1.99 s; npcc: machines entering
    saturation, whose d-q couplings random points alone miss), and is much sparser than the structural one."""
    s = build_system(load_case(name))
    probed, full = s.probed_pattern(), s.jacobian_pattern()
    assert probed.nnz < 0.75 * full.nnz
    P = sp.csc_matrix((np.ones(probed.nnz), probed.ji, probed.jp), shape=(s.n, s.n)).toarray()
    sim = Simulator(s)
    sim.add(BusFault(bus, 1.0, 1.1, 0.0, 1e-4))
    for t in times:
        sim.advance(t)
        J = _dense_fd_jacobian(s, sim.z.copy(), sim.w.copy(), sim.Y)
        assert np.count_nonzero((np.abs(J) > 0) & (P == 0)) == 0, t
    assert sim.stats.get("pattern_fallbacks", 0) == 0


def test_a_pattern_missing_entries_falls_back_to_the_structural_one():
    """A probed pattern without the network's dependence on the states (machine currents) makes Newton
    fail after the fault; the simulator must then move to the structural pattern and give the run it
    would have given (Kundur, bus-8 fault)."""
    s = build_system(load_case("kundur-textbook", variant="st1a-pss+governors"))
    ref_sim = Simulator(s, sparse=False)
    ref_sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
    ref = ref_sim.run(3.0)
    full = s.jacobian_pattern()
    col = np.repeat(np.arange(s.n), np.diff(full.jp))
    keep = ~((full.ji >= s.nx) & (col < s.nx))
    s._probed = Pattern(s.n, full.ji[keep], col[keep])
    sim = Simulator(s)
    sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
    res = sim.run(3.0)
    assert sim.stats["pattern_fallbacks"] == 1
    assert np.array_equal(res.t, ref.t)
    assert np.abs(res.Z - ref.Z).max() < 1e-4


def test_a_parameter_change_moves_to_the_structural_pattern():
    s = build_system(load_case("kundur-textbook", variant="st1a-pss+governors"))
    sim = Simulator(s)
    sim.advance(0.2)
    assert sim._pattern_kind == "probed"
    sim.set_parameter("G1.pss", "KS", 30.0)
    sim.advance(0.4)
    assert sim._pattern_kind == "structural" and sim.stats["pattern_fallbacks"] == 1


def test_rate_test_records_signals_of_the_accepted_state():
    """An iterate accepted on Newton's convergence-rate test is followed by one residual evaluation at it,
    so that the recorded signals (and the derivative the next step starts from) belong to the recorded
    state. Measured on ieee39 (bus-16 fault, 3 s): signals recomputed from the recorded states differ by
    3.6e-4 at most with the test, 3.2e-4 without it (an IEEEX1 regulator's gain on a 1e-6 lag), 2.6e-2 if
    the evaluation is skipped."""
    s = build_system(load_case("ieee39"))
    Y = s.ybus_csr()
    worst = {}
    for rate_test in (False, True):
        sim = Simulator(s, rate_test=rate_test)
        sim.add(BusFault(16, 1.0, 1.1, 0.0, 1e-4))
        res = sim.run(3.0)
        err = 0.0
        for k in np.flatnonzero((res.t < 1.0) | (res.t > 1.1)):
            w = res.W[k].copy()
            s.rhs(res.Z[k], w, Y)
            err = max(err, float(np.abs(w - res.W[k]).max()))
        worst[rate_test] = err
    assert worst[False] < 1e-3
    assert worst[True] < 2 * worst[False]
