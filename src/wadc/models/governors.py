"""Turbine-governors: TGOV1 (PSS/E), IEEEG1 and a reheat steam governor (Power System Toolbox ``tg``).

Per unit on the machine base; ``pref`` is a power reference (set at initialisation to the dispatch) and
``paux`` an auxiliary input for supplementary control.

TGOV1:     Pd = pref + paux - (omega - 1)/R;  T1 dx1/dt = Pd - x1 within [VMIN, VMAX] (non-windup);
           Tm = (1 + s T2)/(1 + s T3) x1 - Dt (omega - 1)
TGREHEAT:  Pin = pref + paux - (omega - 1)/R; servo Ts dx1/dt = Pin - x1 within [PMIN, PMAX];
           Tm = (1 + s T3)/(1 + s Tc) (1 + s T4)/(1 + s T5) x1   (steam chest / reheater)
IEEEG1 (IEEE type 1 speed governor, ANDES ieeeg1.py), a high-pressure machine and an optional
low-pressure one (ANDES's syn and syn2; the governor's ``syn2`` field names the second generator):
           LL  = K (1 + s T2)/(1 + s T1) (1 - omega)               (omega of the first machine)
           vs  = (LL + pref + paux - P)/T3 clipped to [UC, UO]      (valve rate limits)
           dP/dt = vs, P within [PMIN, PMAX] (non-windup)
           L4..L7: cascaded lags 1/(1 + s T4) ... 1/(1 + s T7) from P (a zero T passes through)
           Tm  = K1 L4 + K3 L5 + K5 L6 + K7 L7                      (first machine)
           Tm2 = (K2 L4 + K4 L5 + K6 L6 + K8 L7) Sn1/Sn2            (second machine, on its own base)
           the eight K's normalised to sum 1 (as ANDES). P and K, PMAX, PMIN are on the first machine's
           base; at rest P = Tm0 + Tm20 Sn2/Sn1 and the dispatch must split as the fractions do,
           Tm0 : Tm20 Sn2/Sn1 = (K1 + K3 + K5 + K7) : (K2 + K4 + K6 + K8) (ANDES checks the same), so
           without a second machine the low-pressure fractions must be 0.
IEESGO (IEEE standard governor, ANDES ieesgo.py):
           F1 = K1/(1 + s T1) (omega - 1);  F2 = (1 + s T2)/(1 + s T3) F1
           P  = clip(pref + paux - F2, PMIN, PMAX)
           F3 = P/(1 + s T4);  F4 = K2 F3/(1 + s T5);  F5 = K3 F4/(1 + s T6)   (a zero T passes through)
           Tm = (1 - K2) F3 + (1 - K3) F4 + F5
"""

from __future__ import annotations

from wadc._jit import njit

from wadc.errors import InitializationError
from wadc.models.base import COL_IN, COL_OUT, COL_STATE, ModelType, Param, antiwindup_rhs, clip, leadlag_out


class _Governor(ModelType):
    role = "governor"
    outputs = ("tm",)
    inputs = ("omega", "pref", "paux")
    wiring = {"omega": ("machine", "omega"), "pref": None, "paux": None}
    limit_names = ("VMIN", "VMAX")

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, cls.limit_names)

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        tm0 = w[inst.output("tm")]
        lo, hi = (c[n] for n in cls.limit_names)
        if not lo <= tm0 <= hi:
            raise InitializationError(f"{inst.name}: {cls.name} mechanical power {tm0:.4f} pu is outside its "
                                      f"limits [{lo:g}, {hi:g}]")
        x[inst.state0:inst.state0 + len(cls.states)] = tm0
        w[inst.inputs["pref"]] = tm0 - w[inst.inputs["paux"]]
        return set()


class TGOV1(_Governor):
    name = "TGOV1"
    table = "TGOV1"
    params = {
        "R": Param(0.05, "speed droop", "pu", positive=True),
        "T1": Param(0.5, "valve time constant", "s", positive=True),
        "VMAX": Param(1.2, "maximum valve position", "pu"),
        "VMIN": Param(0.0, "minimum valve position", "pu"),
        "T2": Param(1.0, "lead time constant", "s", nonnegative=True),
        "T3": Param(1.0, "lag time constant", "s", positive=True),
        "Dt": Param(0.0, "turbine damping", "pu", nonnegative=True),
    }
    states = ("x1", "x2")
    limited_states = {"x1": ("VMIN", "VMAX")}


T_R, T_T1, T_VMAX, T_VMIN, T_T2, T_T3, T_DT = range(len(TGOV1.params))


@njit(cache=True)
def tgov1_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        w[o] = leadlag_out(x[s], x[s + 1], P[k, T_T2], P[k, T_T3]) - P[k, T_DT] * (w[I[k, COL_IN]] - 1.0)


@njit(cache=True)
def tgov1_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s = I[k, COL_STATE]
        omega, pref, paux = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]]
        pd = pref + paux - (omega - 1.0) / P[k, T_R]
        dx[s] = antiwindup_rhs((pd - x[s]) / P[k, T_T1], x[s], P[k, T_VMIN], P[k, T_VMAX])
        dx[s + 1] = (x[s] - x[s + 1]) / P[k, T_T3]


TGOV1.output_kernel = tgov1_output
TGOV1.deriv_kernel = tgov1_deriv


class TGREHEAT(_Governor):
    name = "TGREHEAT"
    table = "TGREHEAT"
    limit_names = ("PMIN", "PMAX")
    params = {
        "R": Param(0.04, "speed droop (1/R = 25)", "pu", positive=True),
        "Ts": Param(0.1, "servo time constant", "s", positive=True),
        "Tc": Param(0.5, "steam chest time constant", "s", positive=True),
        "T3": Param(0.0, "transient gain reduction lead", "s", nonnegative=True),
        "T4": Param(1.25, "reheat lead time constant", "s", nonnegative=True),
        "T5": Param(5.0, "reheat time constant", "s", positive=True),
        "PMAX": Param(1.0, "maximum power", "pu"),
        "PMIN": Param(0.0, "minimum power", "pu"),
    }
    states = ("x1", "x2", "x3")
    limited_states = {"x1": ("PMIN", "PMAX")}


G_R, G_TS, G_TC, G_T3, G_T4, G_T5, G_PMAX, G_PMIN = range(len(TGREHEAT.params))


@njit(cache=True)
def tgreheat_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        y2 = leadlag_out(x[s], x[s + 1], P[k, G_T3], P[k, G_TC])
        w[o] = leadlag_out(y2, x[s + 2], P[k, G_T4], P[k, G_T5])


@njit(cache=True)
def tgreheat_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s = I[k, COL_STATE]
        omega, pref, paux = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]]
        pin = pref + paux - (omega - 1.0) / P[k, G_R]
        dx[s] = antiwindup_rhs((pin - x[s]) / P[k, G_TS], x[s], P[k, G_PMIN], P[k, G_PMAX])
        dx[s + 1] = (x[s] - x[s + 1]) / P[k, G_TC]
        y2 = leadlag_out(x[s], x[s + 1], P[k, G_T3], P[k, G_TC])
        dx[s + 2] = (y2 - x[s + 2]) / P[k, G_T5]


TGREHEAT.output_kernel = tgreheat_output
TGREHEAT.deriv_kernel = tgreheat_deriv



class IEEEG1(_Governor):
    name = "IEEEG1"
    table = "IEEEG1"
    limit_names = ("PMIN", "PMAX")
    outputs = ("tm", "tm2")
    #: the generator whose machine the low-pressure output drives (its ``tm`` input); see wadc.sim.system
    links = ("syn2",)
    params = {
        "K": Param(20.0, "speed gain (1/droop)", "pu", positive=True),
        "T1": Param(1.0, "governor lag time constant", "s", nonnegative=True),
        "T2": Param(1.0, "governor lead time constant", "s", nonnegative=True),
        "T3": Param(0.1, "valve positioner time constant", "s", positive=True),
        "UO": Param(0.1, "maximum valve opening rate", "pu/s"),
        "UC": Param(-0.1, "maximum valve closing rate", "pu/s"),
        "PMAX": Param(5.0, "maximum valve opening", "pu"),
        "PMIN": Param(0.0, "minimum valve opening", "pu"),
        "T4": Param(0.4, "inlet piping / steam bowl time constant", "s", nonnegative=True),
        "K1": Param(0.5, "high-pressure fraction after T4", "pu", nonnegative=True),
        "K2": Param(0.0, "low-pressure fraction after T4 (second machine)", "pu", nonnegative=True),
        "T5": Param(8.0, "reheater time constant", "s", nonnegative=True),
        "K3": Param(0.5, "high-pressure fraction after T5", "pu", nonnegative=True),
        "K4": Param(0.0, "low-pressure fraction after T5 (second machine)", "pu", nonnegative=True),
        "T6": Param(0.5, "crossover time constant", "s", nonnegative=True),
        "K5": Param(0.0, "high-pressure fraction after T6", "pu", nonnegative=True),
        "K6": Param(0.0, "low-pressure fraction after T6 (second machine)", "pu", nonnegative=True),
        "T7": Param(0.05, "double reheat time constant", "s", nonnegative=True),
        "K7": Param(0.0, "high-pressure fraction after T7", "pu", nonnegative=True),
        "K8": Param(0.0, "low-pressure fraction after T7 (second machine)", "pu", nonnegative=True),
    }
    derived = ("K1n", "K3n", "K5n", "K7n", "K2n", "K4n", "K6n", "K8n", "S12")
    states = ("xll", "p", "l4", "l5", "l6", "l7")
    limited_states = {"p": ("PMIN", "PMAX")}

    @classmethod
    def check(cls, v, where):
        p = cls.limits_ordered(v, where, ("PMIN", "PMAX"), ("UC", "UO"))
        if v["K1"] + v["K3"] + v["K5"] + v["K7"] <= 0:
            p.append(f"{where}, fields 'K1', 'K3', 'K5', 'K7': at least one high-pressure fraction must be > 0")
        return p

    @classmethod
    def derive(cls, v, ctx):
        tot = sum(v[f"K{j}"] for j in range(1, 9))
        # S12 = Sn1/Sn2 puts the low-pressure power on the second machine's base; 0: no second machine
        return {**{f"K{j}n": v[f"K{j}"] / tot for j in range(1, 9)}, "S12": ctx.get("Sn1Sn2", 0.0)}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        hp = c["K1n"] + c["K3n"] + c["K5n"] + c["K7n"]
        tm0 = w[inst.output("tm")]
        # the second machine initialised first and wrote its dispatch into the slot it reads
        tm20 = w[inst.output("tm2")] / c["S12"] if c["S12"] > 0 else 0.0
        p0 = tm0 + tm20
        if c["S12"] == 0 and 1.0 - hp > 1e-9:
            raise InitializationError(
                f"{inst.name}: IEEEG1 low-pressure fractions K2 + K4 + K6 + K8 = {1 - hp:.4g} of the total "
                f"with no second machine (syn2): its output would start at {hp:.4f} of the machine's power; "
                f"give 'syn2' or set them to 0")
        if abs(hp * p0 - tm0) > 1e-6 * max(1.0, abs(p0)):
            raise InitializationError(
                f"{inst.name}: IEEEG1 splits its power {hp:.4f} : {1 - hp:.4f} between its two machines "
                f"(K1 + K3 + K5 + K7 : K2 + K4 + K6 + K8), but their dispatch is {tm0:.4f} : {tm20:.4f} pu "
                f"(on the first machine's base); the turbine cannot hold both at rest")
        lo, hi = c["PMIN"], c["PMAX"]
        if not lo <= p0 <= hi:
            raise InitializationError(f"{inst.name}: IEEEG1 valve position {p0:.4f} pu is outside its "
                                      f"limits [{lo:g}, {hi:g}]")
        x[inst.state0:inst.state0 + len(cls.states)] = p0
        x[inst.state("xll")] = 0.0          # speed deviation is zero in steady state
        w[inst.inputs["pref"]] = p0 - w[inst.inputs["paux"]]
        inactive = set()
        for name, tc in (("xll", "T1"), ("l4", "T4"), ("l5", "T5"), ("l6", "T6"), ("l7", "T7")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


(E_K, E_T1, E_T2, E_T3, E_UO, E_UC, E_PMAX, E_PMIN, E_T4, E_K1, E_K2, E_T5, E_K3, E_K4, E_T6, E_K5, E_K6,
 E_T7, E_K7, E_K8, E_K1N, E_K3N, E_K5N, E_K7N, E_K2N, E_K4N, E_K6N, E_K8N, E_S12) = range(len(IEEEG1.columns()))


@njit(cache=True, inline="always")
def _ieeeg1_lags(P, k, x, s):
    y4 = x[s + 2] if P[k, E_T4] > 0.0 else x[s + 1]
    y5 = x[s + 3] if P[k, E_T5] > 0.0 else y4
    y6 = x[s + 4] if P[k, E_T6] > 0.0 else y5
    y7 = x[s + 5] if P[k, E_T7] > 0.0 else y6
    return y4, y5, y6, y7


@njit(cache=True)
def ieeeg1_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        y4, y5, y6, y7 = _ieeeg1_lags(P, k, x, s)
        w[o] = P[k, E_K1N] * y4 + P[k, E_K3N] * y5 + P[k, E_K5N] * y6 + P[k, E_K7N] * y7
        w[o + 1] = P[k, E_S12] * (P[k, E_K2N] * y4 + P[k, E_K4N] * y5 + P[k, E_K6N] * y6 + P[k, E_K8N] * y7)


@njit(cache=True)
def ieeeg1_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s = I[k, COL_STATE]
        omega, pref, paux = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]]
        wd = 1.0 - omega
        ll = P[k, E_K] * leadlag_out(wd, x[s], P[k, E_T2], P[k, E_T1])
        if P[k, E_T1] > 0.0:
            dx[s] = (wd - x[s]) / P[k, E_T1]
        vs = clip((ll + pref + paux - x[s + 1]) / P[k, E_T3], P[k, E_UC], P[k, E_UO])
        dx[s + 1] = antiwindup_rhs(vs, x[s + 1], P[k, E_PMIN], P[k, E_PMAX])
        y4, y5, y6, _ = _ieeeg1_lags(P, k, x, s)
        if P[k, E_T4] > 0.0:
            dx[s + 2] = (x[s + 1] - x[s + 2]) / P[k, E_T4]
        if P[k, E_T5] > 0.0:
            dx[s + 3] = (y4 - x[s + 3]) / P[k, E_T5]
        if P[k, E_T6] > 0.0:
            dx[s + 4] = (y5 - x[s + 4]) / P[k, E_T6]
        if P[k, E_T7] > 0.0:
            dx[s + 5] = (y6 - x[s + 5]) / P[k, E_T7]


IEEEG1.output_kernel = ieeeg1_output
IEEEG1.deriv_kernel = ieeeg1_deriv


class IEESGO(_Governor):
    name = "IEESGO"
    table = "IEESGO"
    limit_names = ("PMIN", "PMAX")
    params = {
        "T1": Param(0.02, "controller lag", "s", nonnegative=True),
        "T2": Param(1.0, "lead compensation", "s", nonnegative=True),
        "T3": Param(1.0, "governor lag", "s", nonnegative=True),
        "T4": Param(0.5, "steam inlet delay", "s", nonnegative=True),
        "T5": Param(10.0, "reheater delay", "s", nonnegative=True),
        "T6": Param(0.5, "crossover delay", "s", nonnegative=True),
        "K1": Param(0.02, "speed gain (1/droop)", "pu", nonnegative=True),
        "K2": Param(1.0, "fraction after the reheater", "pu", nonnegative=True),
        "K3": Param(1.0, "fraction after the crossover", "pu", nonnegative=True),
        "PMAX": Param(5.0, "maximum power", "pu"),
        "PMIN": Param(0.0, "minimum power", "pu"),
    }
    states = ("f1", "f2", "f3", "f4", "f5")

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        inactive = super().initialize(inst, row, x, w, V, S)
        c = dict(zip(cls.columns(), row))
        tm0 = w[inst.output("tm")]
        x[inst.state0:inst.state0 + 5] = (0.0, 0.0, tm0, c["K2"] * tm0, c["K3"] * c["K2"] * tm0)
        for name, tc in (("f1", "T1"), ("f2", "T3"), ("f3", "T4"), ("f4", "T5"), ("f5", "T6")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


SG_T1, SG_T2, SG_T3, SG_T4, SG_T5, SG_T6, SG_K1, SG_K2, SG_K3, SG_PMAX, SG_PMIN = range(len(IEESGO.params))


@njit(cache=True, inline="always")
def _ieesgo_chain(P, I, k, x, w, s):
    omega, pref, paux = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]]
    u1 = P[k, SG_K1] * (omega - 1.0)
    f1 = x[s] if P[k, SG_T1] > 0.0 else u1
    f2 = leadlag_out(f1, x[s + 1], P[k, SG_T2], P[k, SG_T3])
    p = clip(pref + paux - f2, P[k, SG_PMIN], P[k, SG_PMAX])
    f3 = x[s + 2] if P[k, SG_T4] > 0.0 else p
    f4 = x[s + 3] if P[k, SG_T5] > 0.0 else P[k, SG_K2] * f3
    f5 = x[s + 4] if P[k, SG_T6] > 0.0 else P[k, SG_K3] * f4
    return u1, f1, p, f3, f4, f5


@njit(cache=True)
def ieesgo_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        _, _, _, f3, f4, f5 = _ieesgo_chain(P, I, k, x, w, s)
        w[o] = (1.0 - P[k, SG_K2]) * f3 + (1.0 - P[k, SG_K3]) * f4 + f5


@njit(cache=True)
def ieesgo_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s = I[k, COL_STATE]
        u1, f1, p, f3, f4, _ = _ieesgo_chain(P, I, k, x, w, s)
        if P[k, SG_T1] > 0.0:
            dx[s] = (u1 - x[s]) / P[k, SG_T1]
        if P[k, SG_T3] > 0.0:
            dx[s + 1] = (f1 - x[s + 1]) / P[k, SG_T3]
        if P[k, SG_T4] > 0.0:
            dx[s + 2] = (p - x[s + 2]) / P[k, SG_T4]
        if P[k, SG_T5] > 0.0:
            dx[s + 3] = (P[k, SG_K2] * f3 - x[s + 3]) / P[k, SG_T5]
        if P[k, SG_T6] > 0.0:
            dx[s + 4] = (P[k, SG_K3] * f4 - x[s + 4]) / P[k, SG_T6]


IEESGO.output_kernel = ieesgo_output
IEESGO.deriv_kernel = ieesgo_deriv
