"""Turbine-governors: TGOV1 (PSS/E) and a reheat steam governor (Power System Toolbox ``tg``).

Per unit on the machine base; ``pref`` is a power reference (set at initialisation to the dispatch) and
``paux`` an auxiliary input for supplementary control.

TGOV1:     Pd = pref + paux - (omega - 1)/R;  T1 dx1/dt = Pd - x1 within [VMIN, VMAX] (non-windup);
           Tm = (1 + s T2)/(1 + s T3) x1 - Dt (omega - 1)
TGREHEAT:  Pin = pref + paux - (omega - 1)/R; servo Ts dx1/dt = Pin - x1 within [PMIN, PMAX];
           Tm = (1 + s T3)/(1 + s Tc) (1 + s T4)/(1 + s T5) x1   (steam chest / reheater)
"""

from __future__ import annotations

from numba import njit

from wadc.errors import InitializationError
from wadc.models.base import COL_IN, COL_OUT, COL_STATE, ModelType, Param, antiwindup_rhs, leadlag_out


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

