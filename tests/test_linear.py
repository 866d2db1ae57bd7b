"""Input/output matrices: the linear model's step response matches a small-step nonlinear simulation."""

import numpy as np
from scipy.signal import lsim

from wadc.analysis.linear import linearize
from wadc.sim.events import InputStep
from wadc.sim.simulator import Simulator


def test_linear_step_response_matches_simulation(textbook):
    s = textbook("st1a-pss")
    outs = ["G1.omega - G3.omega", "bus8.v", "branch:L7-8a.p", "G1.Pe"]
    lm = linearize(s, inputs=["G1.exc.vaux"], outputs=outs)
    du = 1e-3
    sim = Simulator(s, step=0.005)
    sim.add(InputStep("G1.exc.vaux", du, 0.0))
    res = sim.run(5.0)
    t = res.t[1:]          # from just after the step at t = 0
    _, y_lin, _ = lsim((lm.A, lm.B, lm.C, lm.D), np.full(t.size, du), t)
    df = res.to_pandas().iloc[1:]
    y_sim = np.column_stack([
        (df["G1.omega"] - df["G3.omega"]).to_numpy(),
        df["bus8.v"].to_numpy() - df["bus8.v"].iloc[0],
        (df["L7-8a.p_mw"].to_numpy() - res.to_pandas()["L7-8a.p_mw"].iloc[0]) / 100.0,
        df["G1.Pe"].to_numpy() - res["G1.Pe"][0],
    ])
    y_sim[:, 1] = df["bus8.v"].to_numpy() - res["bus8.v"][0]
    for j in range(len(outs)):
        peak = np.abs(y_sim[:, j]).max()
        assert peak > 0
        assert np.abs(y_lin[:, j] - y_sim[:, j]).max() < 0.03 * peak, outs[j]


def test_residues_reconstruct_transfer_function(textbook):
    s = textbook("st1a-pss")
    lm = linearize(s, inputs=["G1.exc.vaux"], outputs=["G1.omega - G3.omega"])
    sk = 0.3 + 2j
    direct = lm.transfer(sk)
    from_res = sum(r / (sk - lam) for lam, r in lm.residues()) + lm.D[0, 0]
    assert abs(direct - from_res) < 1e-8 * max(1.0, abs(direct))


def test_sparse_mode_search_finds_the_dense_modes_on_ieee39():
    """Shift-and-invert Arnoldi on the DAE pencil against the full dense eigen-analysis of A, on the
    bundled 39-bus system: every lightly damped electromechanical-band mode, its participation factors
    and its mode shape."""
    from wadc.analysis.linear import search_modes
    from wadc.case.loader import load_case
    from wadc.sim.system import build_system
    s = build_system(load_case("ieee39"))
    dense = [m for m in linearize(s).modes() if 0.1 <= m.frequency_hz <= 2.5 and m.damping_ratio < 0.3]
    found = search_modes(s, fmin=0.1, fmax=2.5, zeta_max=0.3)
    assert len(dense) >= 9 and len(found) == len(dense)
    for m in dense:
        q = min(found, key=lambda q: abs(q.eigenvalue - m.eigenvalue))
        assert abs(q.eigenvalue - m.eigenvalue) < 1e-6 * abs(m.eigenvalue)
        for state, p in m.dominant(3):
            assert abs(q.participation[state] - p) < 1e-6
        top = m.dominant(1)[0][0]
        # shapes are normalised to their largest entry: equal up to that (shared) reference
        assert abs(q.shape[top] - m.shape[top]) < 1e-6


def test_mode_search_covers_crowded_modes_from_too_few_shifts():
    """npcc's 42 lightly damped modes of 0.1-2.5 Hz against the dense analysis, searched from two shifts of
    six eigenvalues each (12 disks' worth of eigenvalues could not hold them): the shifts added where the
    disks leave the band's region uncovered must find every one, whatever the start."""
    from wadc.analysis.linear import search_modes
    from wadc.case.loader import load_case
    from wadc.sim.system import build_system
    s = build_system(load_case("npcc"))
    dense = [m for m in linearize(s).modes() if 0.1 <= m.frequency_hz <= 2.5 and m.damping_ratio < 0.3]
    found = search_modes(s, fmin=0.1, fmax=2.5, zeta_max=0.3, shifts=2, per_shift=6)
    assert len(dense) >= 40 and len(found) == len(dense)
    for m in dense:
        q = min(found, key=lambda q: abs(q.eigenvalue - m.eigenvalue))
        assert abs(q.eigenvalue - m.eigenvalue) < 1e-6 * abs(m.eigenvalue)
