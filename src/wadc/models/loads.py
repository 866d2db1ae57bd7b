"""ZIP loads (pu on the system base).

At the solved voltage V0 the load draws P0 + jQ0. In dynamics

    P = P0 [z (V/V0)^2 + i (V/V0) + p]        (likewise Q)

The constant-impedance share is stamped into the network admittance matrix; the kernel injects the
constant-current and constant-power shares. Below ``v_threshold`` those two shares turn into constant
impedance (as PSS/E's PQBRAK does), which keeps faulted networks solvable; the change is blended over
+-0.05 pu around the threshold (smoothstep) so that the equations stay continuously differentiable.
"""

from __future__ import annotations

import math

from wadc._jit import njit

from wadc.models.base import COL_BUS, COL_OUT, ModelType, Param


class ZIPLOAD(ModelType):
    name = "ZIPLOAD"
    role = "load"
    table = "ZIPLOAD"
    params = {
        "P0": Param(None, "active power at V0", "pu system base"),
        "Q0": Param(None, "reactive power at V0", "pu system base"),
        "V0": Param(None, "voltage at which P0, Q0 hold", "pu", positive=True),
        "pz": Param(0.0, "constant-impedance share of P", nonnegative=True),
        "pi": Param(0.0, "constant-current share of P", nonnegative=True),
        "pp": Param(1.0, "constant-power share of P", nonnegative=True),
        "qz": Param(0.0, "constant-impedance share of Q", nonnegative=True),
        "qi": Param(0.0, "constant-current share of Q", nonnegative=True),
        "qp": Param(1.0, "constant-power share of Q", nonnegative=True),
        "vthr": Param(0.7, "voltage below which P and I shares become impedance", "pu", positive=True),
    }
    outputs = ("P", "Q")

    @classmethod
    def impedance_admittance(cls, row) -> complex:
        """Admittance of the constant-impedance share, pu system base."""
        c = dict(zip(cls.columns(), row))
        return complex(c["P0"] * c["pz"], -c["Q0"] * c["qz"]) / c["V0"] ** 2

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        w[inst.output("P")] = row[cls.col("P0")]
        w[inst.output("Q")] = row[cls.col("Q0")]
        return set()


L_P0, L_Q0, L_V0, L_PZ, L_PI, L_PP, L_QZ, L_QI, L_QP, L_VTHR = range(len(ZIPLOAD.params))


@njit(cache=True)
def zipload_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        b, o = I[k, COL_BUS], I[k, COL_OUT]
        Vb = V[b]
        v2 = Vb.real * Vb.real + Vb.imag * Vb.imag
        v = math.sqrt(v2)           # not abs(): hypot's overflow guard, on every load of every evaluation
        r = v / P[k, L_V0]
        # blend to constant impedance over vthr +- 0.05 with a smoothstep (C1: Newton-friendly)
        vthr = P[k, L_VTHR]
        q = v / vthr
        a = min(max((v - (vthr - 0.05)) / 0.1, 0.0), 1.0)
        sm = a * a * (3.0 - 2.0 * a)
        fi = r * (sm + (1.0 - sm) * q)
        fp = sm + (1.0 - sm) * q * q
        p = P[k, L_P0] * (P[k, L_PI] * fi + P[k, L_PP] * fp)
        qv = P[k, L_Q0] * (P[k, L_QI] * fi + P[k, L_QP] * fp)
        if v > 0.0:
            Iinj[b] -= complex(p, -qv) * Vb * (1.0 / v2)    # S* / V*, without a complex division
        w[o] = p + P[k, L_P0] * P[k, L_PZ] * r * r
        w[o + 1] = qv + P[k, L_Q0] * P[k, L_QZ] * r * r


@njit(cache=True)
def zipload_deriv(P, I, x, V, w, dx):
    pass


ZIPLOAD.output_kernel = zipload_output
ZIPLOAD.deriv_kernel = zipload_deriv
