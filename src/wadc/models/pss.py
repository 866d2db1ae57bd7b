"""Power system stabiliser IEEEST (PSS/E), which carries Kundur's Example 12.6 stabiliser.

    Vss = KS (1 + s T1)/(1 + s T2) (1 + s T3)/(1 + s T4) s T5/(1 + s T6) * input

limited to [LSMIN, LSMAX]; the output is cut to zero when VCU > 0 and Vt > VCU, or VCL > 0 and Vt < VCL.
Kundur's PSS (KSTAB 20, Tw 10, T1 0.05, T2 0.02, T3 3.0, T4 5.4) is KS = 20, T5 = T6 = 10.
Input (MODE): 1 rotor speed deviation (pu), 3 electrical power (pu machine base).
The IEEEST torsional filter (A1-A6) is not modelled; non-zero values are rejected.
"""

from __future__ import annotations

from numba import njit

from wadc.models.base import COL_BUS, COL_IN, COL_OUT, COL_STATE, ModelType, Param, clip, leadlag_out


class IEEEST(ModelType):
    name = "IEEEST"
    role = "pss"
    table = "IEEEST"
    params = {
        "MODE": Param(1.0, "input signal: 1 speed deviation, 3 electrical power", choices=(1.0, 3.0)),
        "A1": Param(0.0, "filter coefficient (must be 0)"), "A2": Param(0.0, "filter coefficient (must be 0)"),
        "A3": Param(0.0, "filter coefficient (must be 0)"), "A4": Param(0.0, "filter coefficient (must be 0)"),
        "A5": Param(0.0, "filter coefficient (must be 0)"), "A6": Param(0.0, "filter coefficient (must be 0)"),
        "T1": Param(0.0, "first lead-lag lead time constant", "s", nonnegative=True),
        "T2": Param(0.0, "first lead-lag lag time constant", "s", nonnegative=True),
        "T3": Param(0.0, "second lead-lag lead time constant", "s", nonnegative=True),
        "T4": Param(0.0, "second lead-lag lag time constant", "s", nonnegative=True),
        "T5": Param(None, "washout numerator time constant", "s", positive=True),
        "T6": Param(None, "washout time constant", "s", positive=True),
        "KS": Param(None, "stabiliser gain", "pu"),
        "LSMAX": Param(0.1, "maximum output", "pu"),
        "LSMIN": Param(-0.1, "minimum output", "pu"),
        "VCU": Param(0.0, "upper terminal-voltage cut-off (0 = off)", "pu", nonnegative=True),
        "VCL": Param(0.0, "lower terminal-voltage cut-off (0 = off)", "pu", nonnegative=True),
    }
    states = ("ll1", "ll2", "wo")
    outputs = ("vss", "sig")
    inputs = ("signal",)

    @classmethod
    def check(cls, v, where):
        p = cls.limits_ordered(v, where, ("LSMIN", "LSMAX"))
        for a in ("A1", "A2", "A3", "A4", "A5", "A6"):
            if v[a] != 0.0:
                p.append(f"{where}, field '{a}': the IEEEST torsional filter is not modelled; set A1-A6 to 0")
        return p

    @classmethod
    def sources(cls, v):
        return {"signal": ("machine", "omega" if v["MODE"] == 1.0 else "Pe")}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        sig0 = w[inst.inputs["signal"]] - (1.0 if c["MODE"] == 1.0 else 0.0)
        x[inst.state0:inst.state0 + 3] = sig0
        w[inst.output("vss")] = 0.0
        inactive = set()
        for name, tc in (("ll1", "T2"), ("ll2", "T4")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


(P_MODE, _A1, _A2, _A3, _A4, _A5, _A6, P_T1, P_T2, P_T3, P_T4, P_T5, P_T6, P_KS, P_LSMAX, P_LSMIN, P_VCU,
 P_VCL) = range(len(IEEEST.params))


@njit(cache=True)
def ieeest_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        sig = w[I[k, COL_IN]] - (1.0 if P[k, P_MODE] == 1.0 else 0.0)
        y1 = leadlag_out(sig, x[s], P[k, P_T1], P[k, P_T2])
        y2 = leadlag_out(y1, x[s + 1], P[k, P_T3], P[k, P_T4])
        y3 = P[k, P_KS] * P[k, P_T5] / P[k, P_T6] * (y2 - x[s + 2])
        vss = clip(y3, P[k, P_LSMIN], P[k, P_LSMAX])
        vt = abs(V[I[k, COL_BUS]])
        if (P[k, P_VCU] > 0.0 and vt > P[k, P_VCU]) or (P[k, P_VCL] > 0.0 and vt < P[k, P_VCL]):
            vss = 0.0
        w[o] = vss
        w[o + 1] = sig


@njit(cache=True)
def ieeest_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        sig = w[o + 1]
        if P[k, P_T2] > 0.0:
            dx[s] = (sig - x[s]) / P[k, P_T2]
        y1 = leadlag_out(sig, x[s], P[k, P_T1], P[k, P_T2])
        if P[k, P_T4] > 0.0:
            dx[s + 1] = (y1 - x[s + 1]) / P[k, P_T4]
        y2 = leadlag_out(y1, x[s + 1], P[k, P_T3], P[k, P_T4])
        dx[s + 2] = (y2 - x[s + 2]) / P[k, P_T6]


IEEEST.output_kernel = ieeest_output
IEEEST.deriv_kernel = ieeest_deriv
