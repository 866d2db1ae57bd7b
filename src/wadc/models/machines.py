"""Synchronous machines: GENROU (round rotor, quadratic saturation) and GENCLS (classical).

Per unit on the machine base (``mva_base`` of the generator); the network interface converts currents to
the system base with ``Sn/Sb``. Speed ``omega`` in pu of synchronous speed; ``delta`` in rad against the
synchronous frame: d(delta)/dt = 2 pi fn (omega - 1); torque equals air-gap power (speed not divided out),
as in PSS/E and ANDES.

GENROU follows the PSS/E model as written in ANDES (``andes/models/synchronous/genrou.py``), so the two
engines can be compared equation by equation:

    psi''_d = gd1 e'q + gd2 (x'd - xl) e''d          psi''_q = gq1 e'd + (1 - gq1) e''q
    Se      = B (|psi''| - A)^2 / |psi''|   (|psi''| > A; A, B from S(1.0), S(1.2))
    XadIfd  = e'q + (xd - x'd)(gd1 Id - gd2 e''d + gd2 e'q) + Se psi''_d
    XaqI1q  = e'd + (xq - x'q)(gq2 e'd - gq2 e''q - gq1 Iq) + Se gqd psi''_q
    T'd0  de'q/dt  = Efd - XadIfd                   T'q0  de'd/dt  = -XaqI1q
    T''d0 de''d/dt = -e''d + e'q - (x'd - xl) Id    T''q0 de''q/dt = -e''q + e'd + (x'q - xl) Iq
    2H domega/dt   = Tm - Te - D (omega - 1)

with gd1 = (x''d - xl)/(x'd - xl), gq1 = (x''q - xl)/(x'q - xl), gd2 = (x'd - x''d)/(x'd - xl)^2,
gq2 = (x'q - x''q)/(x'q - xl)^2, gqd = (xq - xl)/(xd - xl). The stator is algebraic and, since
x''d = x''q, a Norton source: I = (E'' - V)/(ra + j x''), E'' = (psi''_d - j psi''_q) e^{j delta}.
"""

from __future__ import annotations

import math

import numpy as np
from wadc._jit import njit

from wadc.errors import InitializationError
from wadc.models.base import COL_BUS, COL_IN, COL_OUT, COL_STATE, ModelType, Param


def quad_saturation(e1: float, s1: float, e2: float, s2: float) -> tuple[float, float]:
    """A, B of S(E) = B (E - A)^2 / E through (e1, S(e1)) and (e2, S(e2)); (0, 0) disables it."""
    if s1 <= 0.0 or s2 <= 0.0 or e1 <= 0.0 or e2 <= 0.0:
        return 0.0, 0.0
    a = math.sqrt(s1 * e1 / (s2 * e2))
    if abs(a - 1.0) < 1e-12:
        return 0.0, 0.0
    A = e2 - (e1 - e2) / (a - 1.0)
    B = s2 * e2 * (a - 1.0) ** 2 / (e1 - e2) ** 2
    return A, B


class GENROU(ModelType):
    name = "GENROU"
    role = "machine"
    params = {
        "H": Param(None, "inertia constant", "MW s/MVA", positive=True),
        "D": Param(0.0, "damping coefficient", "pu torque/pu speed", nonnegative=True),
        "ra": Param(0.0, "armature resistance", nonnegative=True),
        "xl": Param(0.0, "leakage reactance", nonnegative=True),
        "xd": Param(None, "d-axis synchronous reactance", positive=True),
        "xq": Param(None, "q-axis synchronous reactance", positive=True),
        "xd1": Param(None, "d-axis transient reactance", positive=True),
        "xq1": Param(None, "q-axis transient reactance", positive=True),
        "xd2": Param(None, "d-axis subtransient reactance", positive=True),
        "xq2": Param(None, "q-axis subtransient reactance (must equal xd2)", positive=True),
        "Td10": Param(None, "d-axis transient open-circuit time constant", "s", positive=True),
        "Tq10": Param(None, "q-axis transient open-circuit time constant", "s", positive=True),
        "Td20": Param(None, "d-axis subtransient open-circuit time constant", "s", positive=True),
        "Tq20": Param(None, "q-axis subtransient open-circuit time constant", "s", positive=True),
        "S10": Param(0.0, "saturation factor at 1.0 pu flux", nonnegative=True),
        "S12": Param(0.0, "saturation factor at 1.2 pu flux", nonnegative=True),
    }
    derived = ("gd1", "gq1", "gd2", "gq2", "gqd", "satA", "satB", "SnSb", "wb")
    states = ("delta", "omega", "e1q", "e1d", "e2d", "e2q")
    outputs = ("omega", "Pe", "Qe", "Te", "Vt", "Id", "Iq", "XadIfd", "Se", "psi2d", "psi2q", "delta")
    inputs = ("efd", "tm")
    wiring = {"efd": ("exciter", "efd"), "tm": ("governor", "tm")}

    @classmethod
    def check(cls, v, where):
        p = []
        if abs(v["xd2"] - v["xq2"]) > 1e-9:
            p.append(f"{where}, field 'xq2': GENROU needs xq2 = xd2 (got {v['xq2']:g} and {v['xd2']:g})")
        # the flux equations divide by x'd - xl, x'q - xl and xd - xl only: any xl below x'd and x'q works,
        # also xl >= x''d (negative gd1, as PSS/E and ANDES accept; ANDES's ieee39 has such machines)
        if not (0.0 < v["xd2"] <= v["xd1"] < v["xd"] and v["xl"] < v["xd1"]):
            p.append(f"{where}: GENROU needs 0 < xd2 <= xd1 < xd and xl < xd1 (got xl={v['xl']:g}, "
                     f"xd2={v['xd2']:g}, xd1={v['xd1']:g}, xd={v['xd']:g})")
        # x''q above x'q (EI_33's GENROU_80: 0.0545 > 0.0538) only makes the q-axis share exceed 1, as ANDES runs it
        if not (0.0 < v["xq2"] and v["xq1"] <= v["xq"] and v["xl"] < v["xq1"]):
            p.append(f"{where}: GENROU needs 0 < xq2, xq1 <= xq and xl < xq1 (got xl={v['xl']:g}, "
                     f"xq2={v['xq2']:g}, xq1={v['xq1']:g}, xq={v['xq']:g})")
        if v["S12"] and v["S10"] and v["S12"] <= v["S10"]:
            p.append(f"{where}, field 'S12': must exceed S10 for a saturation curve (got {v['S12']:g})")
        return p

    @classmethod
    def derive(cls, v, ctx):
        xl, xd, xq, xd1, xq1, xd2, xq2 = (v[k] for k in ("xl", "xd", "xq", "xd1", "xq1", "xd2", "xq2"))
        A, B = quad_saturation(1.0, v["S10"], 1.2, v["S12"])
        return {
            "gd1": (xd2 - xl) / (xd1 - xl), "gq1": (xq2 - xl) / (xq1 - xl),
            "gd2": (xd1 - xd2) / (xd1 - xl) ** 2, "gq2": (xq1 - xq2) / (xq1 - xl) ** 2,
            "gqd": (xq - xl) / (xd - xl), "satA": A, "satB": B,
            "SnSb": ctx["SnSb"], "wb": 2.0 * math.pi * ctx["fn"],
        }

    @classmethod
    def norton_admittance(cls, row: np.ndarray) -> complex:
        """Admittance of the Norton equivalent, pu on the system base."""
        return row[cls.col("SnSb")] / complex(row[cls.col("ra")], row[cls.col("xd2")])

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        """States from terminal voltage V and injected power S (pu machine base); after OpenIPSL/ANDES."""
        c = {k: row[cls.col(k)] for k in list(cls.params) + list(cls.derived)}
        ra, xd2, xq = c["ra"], c["xd2"], c["xq"]
        It = np.conj(S / V)
        Zs = complex(ra, xd2)
        psi20 = V + Zs * It
        p_abs = abs(psi20)
        A, B = c["satA"], c["satB"]
        Se0 = B * (p_abs - A) ** 2 / p_abs if p_abs > A and B > 0 else 0.0
        a_ = p_abs * (1.0 + Se0 * c["gqd"])
        b_ = abs(It) * (xd2 - xq)
        rel = np.angle(psi20) - np.angle(It)
        den = b_ * math.sin(rel) - a_
        delta0 = math.atan(b_ * math.cos(rel) / den) + np.angle(psi20) if den != 0 else np.angle(psi20)
        T = complex(math.cos(delta0), -math.sin(delta0))
        psi_dq = psi20 * T
        I_dq = np.conj(It * T)
        psi2d0, psi2q0 = psi_dq.real, -psi_dq.imag
        Id0, Iq0 = I_dq.imag, I_dq.real
        vf0 = (Se0 + 1.0) * psi2d0 + (c["xd"] - xd2) * Id0
        e1q0 = Id0 * (c["xd1"] - c["xd"]) - Se0 * psi2d0 + vf0
        e1d0 = Iq0 * (xq - c["xq1"]) - Se0 * c["gqd"] * psi2q0
        e2d0 = Id0 * (c["xl"] - c["xd"]) - Se0 * psi2d0 + vf0
        e2q0 = Iq0 * (xq - c["xl"]) - Se0 * c["gqd"] * psi2q0
        s = inst.state0
        x[s:s + 6] = (delta0, 1.0, e1q0, e1d0, e2d0, e2q0)
        tm0 = S.real + ra * abs(It) ** 2
        if vf0 <= 0:
            raise InitializationError(f"{inst.name}: GENROU needs field voltage {vf0:.4f} <= 0 at the "
                                      f"operating point (check its dispatch and reactive power)")
        w[inst.inputs["efd"]] = vf0
        w[inst.inputs["tm"]] = tm0
        o = inst.out0
        w[o:o + 12] = (1.0, S.real, S.imag, tm0, abs(V), Id0, Iq0, vf0, Se0, psi2d0, psi2q0, delta0)
        return set()


_c = GENROU.col
(R_H, R_D, R_RA, R_XL, R_XD, R_XQ, R_XD1, R_XQ1, R_XD2, R_TD10, R_TQ10, R_TD20, R_TQ20, R_GD1, R_GQ1, R_GD2,
 R_GQ2, R_GQD, R_SATA, R_SATB, R_SNSB, R_WB) = (
    _c(k) for k in ("H", "D", "ra", "xl", "xd", "xq", "xd1", "xq1", "xd2", "Td10", "Tq10", "Td20", "Tq20",
                    "gd1", "gq1", "gd2", "gq2", "gqd", "satA", "satB", "SnSb", "wb"))


@njit(cache=True)
def genrou_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o, b = I[k, COL_STATE], I[k, COL_OUT], I[k, COL_BUS]
        delta, omega, e1q, e1d, e2d, e2q = x[s], x[s + 1], x[s + 2], x[s + 3], x[s + 4], x[s + 5]
        ra, xl, xd, xd1, xd2 = P[k, R_RA], P[k, R_XL], P[k, R_XD], P[k, R_XD1], P[k, R_XD2]
        gd1, gq1, gd2 = P[k, R_GD1], P[k, R_GQ1], P[k, R_GD2]
        satA, satB, SnSb = P[k, R_SATA], P[k, R_SATB], P[k, R_SNSB]
        psi2d = gd1 * e1q + gd2 * (xd1 - xl) * e2d
        psi2q = gq1 * e1d + (1.0 - gq1) * e2q
        cd, sd = math.cos(delta), math.sin(delta)
        E = complex(psi2d * cd + psi2q * sd, psi2d * sd - psi2q * cd)   # (psi2d - j psi2q) e^{j delta}
        zs = complex(ra, xd2)
        Vb = V[b]
        It = (E - Vb) / zs
        Iinj[b] += E / zs * SnSb
        # rotor frame: X_dq = X e^{-j(delta - pi/2)} = X (sin d + j cos d)
        rot = complex(sd, cd)
        Idq = It * rot
        Vdq = Vb * rot
        Id, Iq = Idq.real, Idq.imag
        vd, vq = Vdq.real, Vdq.imag
        psi = math.sqrt(psi2d * psi2d + psi2q * psi2q)
        Se = satB * (psi - satA) ** 2 / psi if (psi > satA and satB > 0.0) else 0.0
        Pe = vd * Id + vq * Iq
        w[o] = omega
        w[o + 1] = Pe
        w[o + 2] = vq * Id - vd * Iq
        w[o + 3] = Pe + ra * (Id * Id + Iq * Iq)
        w[o + 4] = abs(Vb)
        w[o + 5] = Id
        w[o + 6] = Iq
        w[o + 7] = e1q + (xd - xd1) * (gd1 * Id - gd2 * e2d + gd2 * e1q) + Se * psi2d
        w[o + 8] = Se
        w[o + 9] = psi2d
        w[o + 10] = psi2q
        w[o + 11] = delta


@njit(cache=True)
def genrou_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        efd, tm = w[I[k, COL_IN]], w[I[k, COL_IN + 1]]
        omega, e1q, e1d, e2d, e2q = x[s + 1], x[s + 2], x[s + 3], x[s + 4], x[s + 5]
        H, D, xl, xq, xd1, xq1 = P[k, R_H], P[k, R_D], P[k, R_XL], P[k, R_XQ], P[k, R_XD1], P[k, R_XQ1]
        Td10, Tq10, Td20, Tq20 = P[k, R_TD10], P[k, R_TQ10], P[k, R_TD20], P[k, R_TQ20]
        gq1, gq2, gqd, wb = P[k, R_GQ1], P[k, R_GQ2], P[k, R_GQD], P[k, R_WB]
        Te, Id, Iq, XadIfd, Se, psi2q = w[o + 3], w[o + 5], w[o + 6], w[o + 7], w[o + 8], w[o + 10]
        XaqI1q = e1d + (xq - xq1) * (gq2 * e1d - gq2 * e2q - gq1 * Iq) + Se * psi2q * gqd
        dx[s] = wb * (omega - 1.0)
        dx[s + 1] = (tm - Te - D * (omega - 1.0)) / (2.0 * H)
        dx[s + 2] = (efd - XadIfd) / Td10
        dx[s + 3] = -XaqI1q / Tq10
        dx[s + 4] = (-e2d + e1q - (xd1 - xl) * Id) / Td20
        dx[s + 5] = (-e2q + e1d + (xq1 - xl) * Iq) / Tq20


GENROU.output_kernel = genrou_output
GENROU.deriv_kernel = genrou_deriv


class GENCLS(ModelType):
    """Classical machine: constant EMF behind transient reactance; delta and omega only."""

    name = "GENCLS"
    role = "machine"
    params = {
        "H": Param(None, "inertia constant", "MW s/MVA", positive=True),
        "D": Param(0.0, "damping coefficient", "pu torque/pu speed", nonnegative=True),
        "ra": Param(0.0, "armature resistance", nonnegative=True),
        "xd1": Param(None, "d-axis transient reactance", positive=True),
    }
    derived = ("E", "SnSb", "wb")
    states = ("delta", "omega")
    outputs = ("omega", "Pe", "Qe", "Te", "Vt", "delta")
    inputs = ("tm",)
    wiring = {"tm": ("governor", "tm")}

    @classmethod
    def derive(cls, v, ctx):
        return {"E": 1.0, "SnSb": ctx["SnSb"], "wb": 2.0 * math.pi * ctx["fn"]}

    @classmethod
    def norton_admittance(cls, row):
        return row[cls.col("SnSb")] / complex(row[cls.col("ra")], row[cls.col("xd1")])

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        It = np.conj(S / V)
        E = V + complex(row[cls.col("ra")], row[cls.col("xd1")]) * It
        row[cls.col("E")] = abs(E)
        x[inst.state0:inst.state0 + 2] = (np.angle(E), 1.0)
        tm0 = S.real + row[cls.col("ra")] * abs(It) ** 2
        w[inst.inputs["tm"]] = tm0
        w[inst.out0:inst.out0 + 6] = (1.0, S.real, S.imag, tm0, abs(V), np.angle(E))
        return set()


C_H, C_D, C_RA, C_XD1, C_E, C_SNSB, C_WB = (GENCLS.col(k) for k in ("H", "D", "ra", "xd1", "E", "SnSb", "wb"))


@njit(cache=True)
def gencls_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o, b = I[k, COL_STATE], I[k, COL_OUT], I[k, COL_BUS]
        delta = x[s]
        ra, xd1, Emag, SnSb = P[k, C_RA], P[k, C_XD1], P[k, C_E], P[k, C_SNSB]
        E = complex(Emag * math.cos(delta), Emag * math.sin(delta))
        zs = complex(ra, xd1)
        Vb = V[b]
        It = (E - Vb) / zs
        Iinj[b] += E / zs * SnSb
        S = Vb * It.conjugate()
        w[o] = x[s + 1]
        w[o + 1] = S.real
        w[o + 2] = S.imag
        w[o + 3] = S.real + ra * (It.real ** 2 + It.imag ** 2)
        w[o + 4] = abs(Vb)
        w[o + 5] = delta


@njit(cache=True)
def gencls_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        tm = w[I[k, COL_IN]]
        omega = x[s + 1]
        H, D, wb = P[k, C_H], P[k, C_D], P[k, C_WB]
        dx[s] = wb * (omega - 1.0)
        dx[s + 1] = (tm - w[o + 3] - D * (omega - 1.0)) / (2.0 * H)


GENCLS.output_kernel = gencls_output
GENCLS.deriv_kernel = gencls_deriv
