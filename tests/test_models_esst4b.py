"""ESST4B's algebraic inner loop (VG = KG Efd feeds back into VM) and tracking anti-windup, against hand
solutions; EXAC4 and ST2CUT parameter handling. The stock ANDES case (ieee14_esst4b, KG = 0, KIM = 0,
VR never on its limits) exercises neither the loop nor the tracking: tests/test_andes_crosscheck.py."""

import math

import numpy as np

from wadc.models.exciters import EXAC4, ESST4B, esst4b_deriv, esst4b_output
from wadc.models.pss import ST2CUT


def _run(values, x, vref=1.05, vt=1.0):
    """One ESST4B instance at bus voltage vt (machine at delta = pi/2, no current): outputs and derivatives."""
    v, problems = ESST4B.validate(values, "G1.exc")
    assert problems == []
    P = ESST4B.row(v, {})[None, :]
    n_in = len(ESST4B.inputs)
    w = np.zeros(8 + n_in)
    I = np.array([[0, 0, 0] + list(range(8, 8 + n_in))], dtype=np.int64)
    w[8], w[8 + 6] = vref, math.pi / 2            # vref; delta: vd + j vq = V
    V = np.array([complex(vt, 0.0)])
    esst4b_output(P, I, np.array(x, float), V, w, np.zeros(1, complex))
    dx = np.zeros(4)
    esst4b_deriv(P, I, np.array(x, float), V, w, dx)
    return w, dx


def test_inner_loop_solved_with_its_feedback():
    # VB = KP |V| = 4 (KI = KC = 0); VM = KPM (LA - KG Efd) + xm with Efd = VB VM:
    # Efd = 4 (2 (0.8) + 0.1) / (1 + 4 * 2 * 0.5) = 6.8 / 5 = 1.36
    base = {"KP": 4.0, "KI": 0.0, "KC": 0.0, "XL": 0.0, "KPM": 2.0, "KG": 0.5, "VMMAX": 99.0, "VMMIN": -99.0,
            "TA": 0.1, "TR": 0.0}
    w, _ = _run(base, [1.0, 0.8, 0.8, 0.1])
    assert math.isclose(w[0], 1.36, rel_tol=1e-12)
    assert math.isclose(w[5], 0.5 * 1.36, rel_tol=1e-12)                  # VG = KG Efd
    # VG on its limit (VGMAX = 0.5): VM = 2 (0.8 - 0.5) + 0.1 = 0.7, Efd = 2.8
    w, _ = _run({**base, "VGMAX": 0.5}, [1.0, 0.8, 0.8, 0.1])
    assert math.isclose(w[0], 2.8, rel_tol=1e-12) and w[5] == 0.5
    # VM on its limit (VMMAX = 0.2): Efd = VB VMMAX = 0.8 and VG follows it
    w, _ = _run({**base, "VMMAX": 0.2}, [1.0, 0.8, 0.8, 0.1])
    assert math.isclose(w[0], 0.8, rel_tol=1e-12) and math.isclose(w[5], 0.4, rel_tol=1e-12)


def test_tracking_anti_windup_pulls_the_integrator_back():
    # Vi = 0.05; KPR Vi + x = 10 * 0.05 + 7.9 = 8.4 > VRMAX = 8: dx = KIR (Vi - KSR (8.4 - 8))
    w, dx = _run({"KPR": 10.0, "KIR": 3.0, "VRMAX": 8.0, "TR": 0.0}, [1.0, 7.9, 8.0, 0.5], vref=1.05)
    assert w[1] == 8.0
    assert math.isclose(dx[1], 3.0 * (0.05 - 2.0 * 0.4), rel_tol=1e-9)
    w, dx = _run({"KPR": 10.0, "KIR": 3.0, "VRMAX": 9.0, "TR": 0.0}, [1.0, 7.9, 8.0, 0.5], vref=1.05)
    assert math.isclose(dx[1], 3.0 * 0.05, rel_tol=1e-9)                  # within limits: plain PI


def test_exac4_is_exst1_without_rate_feedback_and_st2cut_checks():
    v, problems = EXAC4.validate({"TA": 0.0, "KC": 0.05}, "G1.exc")
    assert problems == []
    r = EXAC4.row(v, {})
    assert r[EXAC4.col("KF")] == 0.0 and r[EXAC4.col("vt_scale")] == 0.0 and r[EXAC4.col("TA")] == 0.0
    _, problems = ST2CUT.validate({"MODE": 2.0}, "G1.pss")
    assert problems == ["G1.pss, field 'MODE': must be one of (0.0, 1.0, 3.0, 5.0), got 2"]
    _, problems = ST2CUT.validate({"LSMIN": 0.5}, "G1.pss")
    assert problems == ["G1.pss, field 'LSMIN': 0.5 is above LSMAX = 0.3"]
