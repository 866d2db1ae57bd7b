"""Power system stabilisers IEEEST (PSS/E), which carries Kundur's Example 12.6 stabiliser, and the
dual-input ST2CUT (equations in its class docstring).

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

from wadc._jit import njit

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


# ST2CUT input signals (ANDES st2cut.py MODE / MODE2): 0 none, 1 rotor speed deviation, 3 electrical power
# (machine base), 5 bus voltage magnitude. 2 (bus frequency through ANDES's BusFreq filter), 4 (accelerating
# power) and 6 (voltage derivative) are not modelled.
ST2CUT_MODES = (0.0, 1.0, 3.0, 5.0)


class ST2CUT(ModelType):
    """Dual-input stabiliser (PSS/E ST2CUT, ANDES st2cut.py):

        IN  = K1/(1 + s T1) sig1 + K2/(1 + s T2) sig2          (a zero T passes through)
        WO  = T3 s/(1 + s T4) IN   (T3 = 0: 1/(1 + s T4) IN, ANDES's WashoutOrLag)
        Vss = clip((1 + s T5)/(1 + s T6) (1 + s T7)/(1 + s T8) (1 + s T9)/(1 + s T10) WO, LSMIN, LSMAX)

    cut to zero while the bus voltage is outside [v0 + VCL, v0 + VCU] (v0 the initial voltage; VCU = 0 reads
    as 999 and VCL = 0 as -999, as ANDES)."""

    name = "ST2CUT"
    role = "pss"
    table = "ST2CUT"
    params = {
        "MODE": Param(1.0, "first input: 0 none, 1 speed deviation, 3 electrical power, 5 bus voltage",
                      choices=ST2CUT_MODES),
        "MODE2": Param(0.0, "second input (as MODE)", choices=ST2CUT_MODES),
        "K1": Param(1.0, "first input gain", "pu"),
        "K2": Param(1.0, "second input gain", "pu"),
        "T1": Param(1.0, "first input lag", "s", nonnegative=True),
        "T2": Param(1.0, "second input lag", "s", nonnegative=True),
        "T3": Param(1.0, "washout gain (0: lag)", "s", nonnegative=True),
        "T4": Param(0.2, "washout time constant", "s", positive=True),
        "T5": Param(1.0, "first lead-lag lead", "s", nonnegative=True),
        "T6": Param(0.5, "first lead-lag lag", "s", nonnegative=True),
        "T7": Param(1.0, "second lead-lag lead", "s", nonnegative=True),
        "T8": Param(1.0, "second lead-lag lag", "s", nonnegative=True),
        "T9": Param(1.0, "third lead-lag lead", "s", nonnegative=True),
        "T10": Param(0.2, "third lead-lag lag", "s", nonnegative=True),
        "LSMAX": Param(0.3, "maximum output", "pu"),
        "LSMIN": Param(-0.3, "minimum output", "pu"),
        "VCU": Param(0.0, "upper voltage cut-off above the initial voltage (0: none)", "pu"),
        "VCL": Param(0.0, "lower voltage cut-off below the initial voltage (0: none)", "pu"),
    }
    derived = ("vcu", "vcl")        # absolute cut-off voltages, set at initialisation from v0
    states = ("l1", "l2", "wo", "ll1", "ll2", "ll3")
    outputs = ("vss", "sig1", "sig2")
    inputs = ("signal1", "signal2")

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("LSMIN", "LSMAX"))

    @classmethod
    def derive(cls, v, ctx):
        return {"vcu": 0.0, "vcl": 0.0}

    @classmethod
    def sources(cls, v):
        src = {1.0: ("machine", "omega"), 3.0: ("machine", "Te")}
        return {"signal1": src.get(v["MODE"]), "signal2": src.get(v["MODE2"])}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        # the table row is the model's own: the cut-off band is fixed around the initial voltage
        row[cls.col("vcu")] = abs(V) + (c["VCU"] if c["VCU"] != 0 else 999.0)
        row[cls.col("vcl")] = abs(V) + (c["VCL"] if c["VCL"] != 0 else -999.0)
        s1 = _st2cut_signal(c["MODE"], w[inst.inputs["signal1"]], abs(V))
        s2 = _st2cut_signal(c["MODE2"], w[inst.inputs["signal2"]], abs(V))
        l1, l2 = c["K1"] * s1, c["K2"] * s2
        u = l1 + l2
        y = 0.0 if c["T3"] > 0 else u
        x[inst.state0:inst.state0 + 6] = (l1, l2, u, y, y, y)
        w[inst.output("vss")] = min(max(y, c["LSMIN"]), c["LSMAX"])
        inactive = set()
        for name, tc in (("l1", "T1"), ("l2", "T2"), ("ll1", "T6"), ("ll2", "T8"), ("ll3", "T10")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


(C_MODE, C_MODE2, C_K1, C_K2, C_T1, C_T2, C_T3, C_T4, C_T5, C_T6, C_T7, C_T8, C_T9, C_T10, C_LSMAX, C_LSMIN, C_VCU,
 C_VCL, C_VCUA, C_VCLA) = range(len(ST2CUT.columns()))


@njit(cache=True, inline="always")
def _st2cut_signal(mode, u, vt):
    if mode == 1.0:
        return u - 1.0
    if mode == 3.0:
        return u
    if mode == 5.0:
        return vt
    return 0.0


@njit(cache=True, inline="always")
def _st2cut_chain(P, k, x, s, sig1, sig2):
    l1 = x[s] if P[k, C_T1] > 0.0 else P[k, C_K1] * sig1
    l2 = x[s + 1] if P[k, C_T2] > 0.0 else P[k, C_K2] * sig2
    u = l1 + l2
    wo = P[k, C_T3] / P[k, C_T4] * (u - x[s + 2]) if P[k, C_T3] > 0.0 else x[s + 2]
    y1 = leadlag_out(wo, x[s + 3], P[k, C_T5], P[k, C_T6])
    y2 = leadlag_out(y1, x[s + 4], P[k, C_T7], P[k, C_T8])
    y3 = leadlag_out(y2, x[s + 5], P[k, C_T9], P[k, C_T10])
    return u, wo, y1, y2, y3


@njit(cache=True)
def st2cut_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vt = abs(V[I[k, COL_BUS]])
        sig1 = _st2cut_signal(P[k, C_MODE], w[I[k, COL_IN]], vt)
        sig2 = _st2cut_signal(P[k, C_MODE2], w[I[k, COL_IN + 1]], vt)
        _, _, _, _, y3 = _st2cut_chain(P, k, x, s, sig1, sig2)
        vss = clip(y3, P[k, C_LSMIN], P[k, C_LSMAX])
        w[o] = vss if P[k, C_VCLA] <= vt <= P[k, C_VCUA] else 0.0
        w[o + 1] = sig1
        w[o + 2] = sig2


@njit(cache=True)
def st2cut_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        sig1, sig2 = w[o + 1], w[o + 2]
        u, wo, y1, y2, _ = _st2cut_chain(P, k, x, s, sig1, sig2)
        if P[k, C_T1] > 0.0:
            dx[s] = (P[k, C_K1] * sig1 - x[s]) / P[k, C_T1]
        if P[k, C_T2] > 0.0:
            dx[s + 1] = (P[k, C_K2] * sig2 - x[s + 1]) / P[k, C_T2]
        dx[s + 2] = (u - x[s + 2]) / P[k, C_T4]
        if P[k, C_T6] > 0.0:
            dx[s + 3] = (wo - x[s + 3]) / P[k, C_T6]
        if P[k, C_T8] > 0.0:
            dx[s + 4] = (y1 - x[s + 4]) / P[k, C_T8]
        if P[k, C_T10] > 0.0:
            dx[s + 5] = (y2 - x[s + 5]) / P[k, C_T10]


ST2CUT.output_kernel = st2cut_output
ST2CUT.deriv_kernel = st2cut_deriv
