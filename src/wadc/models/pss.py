"""Power system stabiliser IEEEST (PSS/E), which carries Kundur's Example 12.6 stabiliser.

    Vss = KS F(s) (1 + s T1)/(1 + s T2) (1 + s T3)/(1 + s T4) s T5/(1 + s T6) * input
    F(s) = (1 + A5 s + A6 s^2) / ((1 + A1 s + A2 s^2)(1 + A3 s + A4 s^2))     (torsional filter)

limited to [LSMIN, LSMAX]; the output is cut to zero when VCU > 0 and Vt > VCU, or VCL > 0 and Vt < VCL.
Kundur's PSS (KSTAB 20, Tw 10, T1 0.05, T2 0.02, T3 3.0, T4 5.4) is KS = 20, T5 = T6 = 10, A1-A6 = 0.
Input (MODE): 1 rotor speed deviation (pu), 3 air-gap power (pu machine base), as ANDES reads them.
Filter realisation as ANDES's Lag2ndOrd and LeadLag2ndOrd blocks: A2 x'' + A1 x' + x = u, and
A4 w'' + A3 w' + w = u with output w + A5 w' + A6 w''. Zero coefficients drop the order; a filter
whose numerator is of higher order than its denominator is rejected.
"""

from __future__ import annotations

from numba import njit

from wadc.models.base import COL_BUS, COL_IN, COL_OUT, COL_STATE, ModelType, Param, clip, leadlag_out


class IEEEST(ModelType):
    name = "IEEEST"
    role = "pss"
    table = "IEEEST"
    params = {
        "MODE": Param(1.0, "input signal: 1 speed deviation, 3 air-gap power", choices=(1.0, 3.0)),
        "A1": Param(0.0, "filter denominator 1, s", "s", nonnegative=True),
        "A2": Param(0.0, "filter denominator 1, s^2", "s^2", nonnegative=True),
        "A3": Param(0.0, "filter denominator 2, s", "s", nonnegative=True),
        "A4": Param(0.0, "filter denominator 2, s^2", "s^2", nonnegative=True),
        "A5": Param(0.0, "filter numerator, s", "s", nonnegative=True),
        "A6": Param(0.0, "filter numerator, s^2", "s^2", nonnegative=True),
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
    states = ("f1y", "f1x", "f2x1", "f2x2", "ll1", "ll2", "wo")
    outputs = ("vss", "sig")
    inputs = ("signal",)

    @classmethod
    def check(cls, v, where):
        p = cls.limits_ordered(v, where, ("LSMIN", "LSMAX"))
        if v["A4"] == 0 and v["A6"] != 0:
            p.append(f"{where}, field 'A6': the filter's numerator is of higher order than its denominator (A4 = 0)")
        if v["A4"] == 0 and v["A3"] == 0 and v["A5"] != 0:
            p.append(f"{where}, field 'A5': the filter's numerator is of higher order than its denominator "
                     f"(A3 = A4 = 0)")
        return p

    @classmethod
    def sources(cls, v):
        return {"signal": ("machine", "omega" if v["MODE"] == 1.0 else "Te")}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        sig0 = w[inst.inputs["signal"]] - (1.0 if c["MODE"] == 1.0 else 0.0)
        x[inst.state0:inst.state0 + 7] = (sig0, 0.0, 0.0, sig0, sig0, sig0, sig0)
        w[inst.output("vss")] = 0.0
        inactive = set()
        for name, tc in (("ll1", "T2"), ("ll2", "T4")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        if c["A2"] <= 0:
            inactive.add(inst.state("f1x"))
            if c["A1"] <= 0:
                inactive.add(inst.state("f1y"))
        if c["A4"] <= 0:
            inactive.add(inst.state("f2x1"))
            if c["A3"] <= 0:
                inactive.add(inst.state("f2x2"))
        return inactive


(P_MODE, P_A1, P_A2, P_A3, P_A4, P_A5, P_A6, P_T1, P_T2, P_T3, P_T4, P_T5, P_T6, P_KS, P_LSMAX, P_LSMIN, P_VCU,
 P_VCL) = range(len(IEEEST.params))


@njit(cache=True, inline="always")
def _filter_out(P, k, x, s, u):
    """Output of the torsional filter F(s) for input u (states s .. s+3)."""
    if P[k, P_A2] > 0.0 or P[k, P_A1] > 0.0:
        f1 = x[s]
    else:
        f1 = u
    a3, a4 = P[k, P_A3], P[k, P_A4]
    if a4 > 0.0:
        x1, x2 = x[s + 2], x[s + 3]
        return x2 + P[k, P_A5] * x1 + P[k, P_A6] / a4 * (f1 - x2 - a3 * x1)
    if a3 > 0.0:
        return P[k, P_A5] / a3 * f1 + (1.0 - P[k, P_A5] / a3) * x[s + 3]
    return f1


@njit(cache=True)
def ieeest_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        sig = w[I[k, COL_IN]] - (1.0 if P[k, P_MODE] == 1.0 else 0.0)
        f = _filter_out(P, k, x, s, sig)
        y1 = leadlag_out(f, x[s + 4], P[k, P_T1], P[k, P_T2])
        y2 = leadlag_out(y1, x[s + 5], P[k, P_T3], P[k, P_T4])
        y3 = P[k, P_KS] * P[k, P_T5] / P[k, P_T6] * (y2 - x[s + 6])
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
        a1, a2, a3, a4 = P[k, P_A1], P[k, P_A2], P[k, P_A3], P[k, P_A4]
        if a2 > 0.0:                      # A2 y'' + A1 y' + y = u
            dx[s] = x[s + 1]
            dx[s + 1] = (sig - x[s] - a1 * x[s + 1]) / a2
        elif a1 > 0.0:
            dx[s] = (sig - x[s]) / a1
        f1 = x[s] if (a2 > 0.0 or a1 > 0.0) else sig
        if a4 > 0.0:                      # A4 w'' + A3 w' + w = f1
            dx[s + 2] = (f1 - x[s + 3] - a3 * x[s + 2]) / a4
            dx[s + 3] = x[s + 2]
        elif a3 > 0.0:
            dx[s + 3] = (f1 - x[s + 3]) / a3
        f = _filter_out(P, k, x, s, sig)
        if P[k, P_T2] > 0.0:
            dx[s + 4] = (f - x[s + 4]) / P[k, P_T2]
        y1 = leadlag_out(f, x[s + 4], P[k, P_T1], P[k, P_T2])
        if P[k, P_T4] > 0.0:
            dx[s + 5] = (y1 - x[s + 5]) / P[k, P_T4]
        y2 = leadlag_out(y1, x[s + 5], P[k, P_T3], P[k, P_T4])
        dx[s + 6] = (y2 - x[s + 6]) / P[k, P_T6]


IEEEST.output_kernel = ieeest_output
IEEEST.deriv_kernel = ieeest_deriv
