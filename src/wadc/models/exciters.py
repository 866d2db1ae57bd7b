"""Excitation systems: IEEE DC1A, EXDC2, IEEEX1, IEEET1 and ESDC2A (as ANDES defines them) and IEEE ST1A.

Per unit on the machine base. Every exciter's summing junction is

    Verr = Vref - Vm + Vs + Vaux

where Vm is the measured terminal voltage (transducer lag TR), Vs the local stabiliser (PSS) output and
Vaux the wide-area input (the paper's dVt_wac, eq. 14); Vref is set at initialisation so that the
machine's field voltage is in steady state. A zero time constant (TR, TB, TA) removes that block.

DC1A and EXDC2 share one kernel (IEEE 421.5 DC1A structure):

    TR dVm/dt  = Vt - Vm
    Vi         = Verr - VF,     VF = KF s/(1 + s TF) Efd      (rate feedback)
    (1 + s TC)/(1 + s TB) lead-lag on Vi, then TA dVR/dt = KA VLL - VR with a non-windup limit
    TE dEfd/dt = VR - (KE Efd + SE(Efd))
    DC1A:  SE(Efd) = AEX exp(BEX Efd) Efd                  (Kundur's Example 12.6 form)
    EXDC2: SE(Efd) = B (Efd - A)^2 for Efd > A, A and B through (E1, SE1), (E2, SE2); output omega*Efd
    IEEEX1: EXDC2's parameters and saturation, regulator limits scaled by the terminal voltage,
            VR in [VRMIN Vt, VRMAX Vt] (ANDES IEEEX1: LA limits VRMAX*v, VRMIN*v), output Efd (no omega);
            VT_LIMITS = 0 keeps them constant, [VRMIN, VRMAX]: ANDES 2.0 means to scale them, but its
            LagAntiWindup's limiter is built with VRMAX, VRMIN before the scaled bounds are assigned and
            keeps them, so it integrates constant limits; the importer reproduces what ANDES integrates

The IEEEX1 limits move with Vt: the kernel publishes Vt (output ``vt``) and the integrator's non-windup
clamp multiplies VRMIN/VRMAX by it at the start of each step (``limit_scale``), so within a step the
state obeys x = limit exactly as with fixed limits; the limit lags Vt by one step (5 ms).

IEEET1 (ANDES ieeet1.py) is the DC kernel without lead-lag (TB = TC = 0): fixed limits [VRMIN, VRMAX],
rate feedback KF s/(1 + s TF) on Efd, EXDC2's quadratic saturation, output Efd (no omega).
ESDC2A (ANDES esdc2a.py, PSS/E ESDC2A without its HV gate, as ANDES) is IEEEX1 with the rate feedback
named KF/TF1: limits VRMIN Vt, VRMAX Vt, output Efd. Both read VRMAX = 0 as 999 (no limit), as ANDES.
ANDES 2.0's ESDC2A computes its TR lag but feeds the bus voltage itself to the error signal; the
importer reproduces that with TR = 0 (and says so in the case description).

ST1A (static exciter, Kundur's thyristor exciter; rate feedback taken from VA, so KF > 0 needs TA > 0):

    Verr clipped to [VIMIN, VIMAX]; lead-lag (TC, TB); VA = KA/(1 + s TA) within [VAMIN, VAMAX]
    Efd = clip(VA, Vt VRMIN, Vt VRMAX - KC XadIfd)

EXST1 (IEEE ST1 / PSS/E EXST1 as ANDES writes it) shares ST1A's kernel: no VA limits, and output limits
not scaled by Vt, Efd = clip(VA, VRMIN - KC XadIfd, VRMAX - KC XadIfd) (ANDES's vfmin/vfmax). ANDES
decides that limiter on the rate-feedback signal WF_y while passing VA; wadc limits VA itself, as the
block diagram does. The two agree while the limiter is not reached.

EXAC4 (IEEE AC4, ANDES exac4.py) is EXST1 without rate feedback (KF = 0) and with TA = 0 allowed:
VA = KA/(1 + s TA) of the lead-lag output, unlimited; Efd = clip(VA, VRMIN - KC XadIfd, VRMAX - KC XadIfd).

EXAC1 (IEEE AC1, ANDES exac1.py): the DC1A front end (TR, Verr - VF, lead-lag TC/TB, TA regulator VR
within [VRMIN, VRMAX], non-windup) driving an alternator-rectifier exciter:

    TE dVE/dt = VR - VFE,   VFE = KE VE + SE(VE) + KD XadIfd,  SE = B (VE - A)^2 for VE > A (E1, SE1, E2, SE2)
    VF = KF s/(1 + s TF) VFE                                   (rate feedback from VFE, as ANDES)
    IN = KC XadIfd / VE;  FEX = 1 (IN <= 0), 1 - 0.577 IN (<= 0.433), sqrt(0.75 - IN^2) (<= 0.75),
         1.732 (1 - IN) (<= 1), 0 beyond;            Efd = VE FEX
VE0 is solved from VE FEX(KC XadIfd / VE) = Efd0 (the rectifier regulation curve is monotonic there).

ESST3A (IEEE ST3A, ANDES esst3a.py; no under-excitation input, as ANDES):

    Vi = clip(Verr, VIMIN, VIMAX); VA = (1 + s TC)/(1 + s TB) Vi; TA dVR/dt = KA VA - VR in [VRMIN, VRMAX]
         (TA = 0, as in ANDES's ieee14 cases: VR = clip(KA VA, VRMIN, VRMAX))
    VE = |KP e^{j THETAP} (vd + j vq) + j (KI + KP e^{j THETAP} XL)(Id + j Iq)|   (machine dq frame)
    VB = min(VE FEX(KC XadIfd / VE), VBMAX)        (FEX as EXAC1)
    VG = min(KG Efd, VGMAX);  TM dVM/dt = KM (VR - VG) - VM in [VMMIN, VMMAX];  Efd = VB VM
ANDES forms VE with the stator current on the system base; the importer scales KI and XL by Sn/Sb so
that wadc's machine-base current gives the same VE.

ESST4B (IEEE ST4B, ANDES esst4b.py; no OEL/UEL gates, as ANDES): two PI controllers with tracking
anti-windup (ANDES PITrackAW: ys = KP u + x, y = clip(ys), dx/dt = KI (u - KS (ys - y)), KS = 2):

    Vi = Vref - Vm + Vs + Vaux;  VR = PI(KPR, KIR) of Vi within [VRMIN, VRMAX];  TA dLA/dt = VR - LA
    VB as ESST3A;  VG = min(KG Efd, VGMAX);  VM = PI(KPM, KIM) of (LA - VG) within [VMMIN, VMMAX]
    Efd = VB VM          (the loop through VG is algebraic; the kernel solves it in closed form)
"""

from __future__ import annotations

import math

from wadc._jit import njit

from wadc.errors import InitializationError
from wadc.models.base import COL_BUS, COL_IN, COL_OUT, COL_STATE, ModelType, Param, antiwindup_rhs, clip, leadlag_out
from wadc.models.machines import quad_saturation

_DC_LAYOUT = ("TR", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KE", "TE", "KF", "TF",
              "sat_kind", "sat1", "sat2", "omega_mult", "vt_limits")
SAT_NONE, SAT_EXP, SAT_QUAD = 0.0, 1.0, 2.0


class _DCExciter(ModelType):
    role = "exciter"
    table = "DCEXC"
    layout = _DC_LAYOUT
    states = ("vm", "xll", "vr", "efd", "xf")
    outputs = ("efd", "vr", "vi", "vll", "vm", "vt")
    inputs = ("vref", "vs", "vaux", "omega")
    wiring = {"vref": None, "vs": ("pss", "vss"), "vaux": None, "omega": ("machine", "omega")}
    limited_states = {"vr": ("VRMIN", "VRMAX")}

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("VRMIN", "VRMAX"))

    @staticmethod
    def saturation(c: dict[str, float], efd: float) -> float:
        kind, s1, s2 = c["sat_kind"], c["sat1"], c["sat2"]
        if kind == SAT_EXP:
            return s1 * math.exp(s2 * efd) * efd
        if kind == SAT_QUAD and s2 > 0 and efd > s1:
            return s2 * (efd - s1) ** 2
        return 0.0

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        efd0 = w[inst.output("efd")]
        sefd = cls.saturation(c, efd0)
        vr0 = c["KE"] * efd0 + sefd
        lo, hi = (c["VRMIN"] * abs(V), c["VRMAX"] * abs(V)) if c["vt_limits"] else (c["VRMIN"], c["VRMAX"])
        if not lo <= vr0 <= hi:
            raise InitializationError(f"{inst.name}: {inst.model.name} regulator output VR = {vr0:.4f} needed "
                                      f"for Efd = {efd0:.4f} is outside its limits [{lo:g}, {hi:g}]")
        if c["KA"] <= 0:
            raise InitializationError(f"{inst.name}: KA must be > 0 to hold Efd = {efd0:.4f}")
        vll0 = vr0 / c["KA"]
        vm0 = abs(V)
        s = inst.state0
        x[s:s + 5] = (vm0, vll0, vr0, efd0, efd0)
        w[inst.inputs["vref"]] = vll0 + vm0 - w[inst.inputs["vs"]] - w[inst.inputs["vaux"]]
        inactive = set()
        for name, tc in (("vm", "TR"), ("xll", "TB"), ("vr", "TA"), ("xf", "KF")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


class DC1A(_DCExciter):
    name = "DC1A"
    params = {
        "TR": Param(0.0, "voltage transducer time constant", "s", nonnegative=True),
        "KA": Param(None, "regulator gain", "pu", positive=True),
        "TA": Param(0.0, "regulator time constant", "s", nonnegative=True),
        "TB": Param(0.0, "lead-lag lag time constant", "s", nonnegative=True),
        "TC": Param(0.0, "lead-lag lead time constant", "s", nonnegative=True),
        "VRMAX": Param(None, "regulator maximum output", "pu"),
        "VRMIN": Param(None, "regulator minimum output", "pu"),
        "KE": Param(1.0, "exciter field constant", "pu"),
        "TE": Param(None, "exciter time constant", "s", positive=True),
        "KF": Param(0.0, "rate feedback gain", "pu", nonnegative=True),
        "TF": Param(1.0, "rate feedback time constant", "s", positive=True),
        "AEX": Param(0.0, "saturation: SE = AEX exp(BEX Efd)", "pu", nonnegative=True),
        "BEX": Param(0.0, "saturation exponent", "1/pu", nonnegative=True),
    }

    @classmethod
    def canonical(cls, v, ctx):
        return {**v, "sat_kind": SAT_EXP if v["AEX"] > 0 else SAT_NONE, "sat1": v["AEX"], "sat2": v["BEX"],
                "omega_mult": 0.0, "vt_limits": 0.0}


class EXDC2(_DCExciter):
    name = "EXDC2"
    params = {
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "TA": Param(0.04, "regulator time constant", "s", nonnegative=True),
        "TC": Param(1.0, "lead-lag lead time constant", "s", nonnegative=True),
        "TB": Param(1.0, "lead-lag lag time constant", "s", nonnegative=True),
        "TE": Param(0.8, "exciter time constant", "s", positive=True),
        "TF1": Param(1.0, "rate feedback time constant", "s", positive=True),
        "KF1": Param(0.03, "rate feedback gain", "pu", nonnegative=True),
        "KA": Param(40.0, "regulator gain", "pu", positive=True),
        "KE": Param(1.0, "exciter field constant", "pu"),
        "VRMAX": Param(7.3, "regulator maximum output", "pu"),
        "VRMIN": Param(-7.3, "regulator minimum output", "pu"),
        "E1": Param(0.0, "first saturation point", "pu", nonnegative=True),
        "SE1": Param(0.0, "saturation at E1", "pu", nonnegative=True),
        "E2": Param(1.0, "second saturation point", "pu", nonnegative=True),
        "SE2": Param(1.0, "saturation at E2", "pu", nonnegative=True),
    }

    @classmethod
    def canonical(cls, v, ctx):
        A, B = quad_saturation(v["E1"], v["SE1"], v["E2"], v["SE2"])
        return {**v, "TF": v["TF1"], "KF": v["KF1"], "sat_kind": SAT_QUAD if B > 0 else SAT_NONE,
                "sat1": A, "sat2": B, "omega_mult": 1.0, "vt_limits": 0.0}


class IEEEX1(EXDC2):
    name = "IEEEX1"
    limit_scale = {"vr": "vt"}
    params = {**EXDC2.params,
              "VT_LIMITS": Param(1.0, "1: regulator limits VRMIN Vt, VRMAX Vt (the standard); 0: constant "
                                      "VRMIN, VRMAX (what ANDES 2.0 integrates)", "-", choices=(0.0, 1.0))}

    @classmethod
    def limit_scales(cls, v):
        return cls.limit_scale if v.get("VT_LIMITS", 1.0) else {}

    @classmethod
    def canonical(cls, v, ctx):
        return {**super().canonical(v, ctx), "omega_mult": 0.0, "vt_limits": v.get("VT_LIMITS", 1.0)}


def _vrmax(v):
    """ANDES (and PSS/E) read VRMAX = 0 as 'no upper limit' and use 999."""
    return v["VRMAX"] if v["VRMAX"] != 0 else 999.0


_DC_SAT_PARAMS = {
    "E1": Param(0.0, "first saturation point", "pu", nonnegative=True),
    "SE1": Param(0.0, "saturation at E1", "pu", nonnegative=True),
    "E2": Param(1.0, "second saturation point", "pu", nonnegative=True),
    "SE2": Param(1.0, "saturation at E2", "pu", nonnegative=True),
}


class IEEET1(_DCExciter):
    name = "IEEET1"
    params = {
        "TR": Param(0.02, "voltage transducer time constant", "s", nonnegative=True),
        "KA": Param(5.0, "regulator gain", "pu", positive=True),
        "TA": Param(0.04, "regulator time constant", "s", nonnegative=True),
        "VRMAX": Param(7.3, "regulator maximum output (0: none, 999)", "pu"),
        "VRMIN": Param(-7.3, "regulator minimum output", "pu"),
        "KE": Param(1.0, "exciter field constant", "pu"),
        "TE": Param(0.8, "exciter time constant", "s", positive=True),
        "KF": Param(0.1, "rate feedback gain", "pu", nonnegative=True),
        "TF": Param(1.0, "rate feedback time constant", "s", positive=True),
        **_DC_SAT_PARAMS,
    }

    @classmethod
    def check(cls, v, where):
        return [] if v["VRMIN"] <= _vrmax(v) else \
            [f"{where}, field 'VRMIN': {v['VRMIN']:g} is above VRMAX = {v['VRMAX']:g}"]

    @classmethod
    def canonical(cls, v, ctx):
        A, B = quad_saturation(v["E1"], v["SE1"], v["E2"], v["SE2"])
        return {**v, "TC": 0.0, "TB": 0.0, "VRMAX": _vrmax(v), "sat_kind": SAT_QUAD if B > 0 else SAT_NONE,
                "sat1": A, "sat2": B, "omega_mult": 0.0, "vt_limits": 0.0}


class ESDC2A(IEEEX1):
    name = "ESDC2A"
    params = {
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "KA": Param(80.0, "regulator gain", "pu", positive=True),
        "TA": Param(0.04, "regulator time constant", "s", nonnegative=True),
        "TB": Param(1.0, "lead-lag lag time constant", "s", nonnegative=True),
        "TC": Param(1.0, "lead-lag lead time constant", "s", nonnegative=True),
        "VRMAX": Param(7.3, "regulator maximum output per unit Vt (0: none, 999)", "pu"),
        "VRMIN": Param(-7.3, "regulator minimum output per unit Vt", "pu"),
        "KE": Param(1.0, "exciter field constant", "pu"),
        "TE": Param(0.8, "exciter time constant", "s", positive=True),
        "KF": Param(0.1, "rate feedback gain", "pu", nonnegative=True),
        "TF1": Param(1.0, "rate feedback time constant", "s", positive=True),
        **_DC_SAT_PARAMS,
    }
    check = IEEET1.check

    @classmethod
    def canonical(cls, v, ctx):
        return {**super().canonical({**v, "KF1": v["KF"]}, ctx), "VRMAX": _vrmax(v)}


(D_TR, D_TC, D_TB, D_KA, D_TA, D_VRMAX, D_VRMIN, D_KE, D_TE, D_KF, D_TF, D_SATK, D_SAT1, D_SAT2,
 D_OMEGA, D_VTLIM) = range(len(_DC_LAYOUT))


@njit(cache=True, inline="always")
def _vr_limits(P, k, vt):
    if P[k, D_VTLIM] > 0.0:
        return P[k, D_VRMIN] * vt, P[k, D_VRMAX] * vt
    return P[k, D_VRMIN], P[k, D_VRMAX]


@njit(cache=True)
def dcexc_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vref, vs, vaux, omega = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]], w[I[k, COL_IN + 3]]
        vm = x[s] if P[k, D_TR] > 0.0 else abs(V[I[k, COL_BUS]])
        efd = x[s + 3]
        vf = P[k, D_KF] / P[k, D_TF] * (efd - x[s + 4]) if P[k, D_KF] > 0.0 else 0.0
        vi = vref - vm + vs + vaux - vf
        vll = leadlag_out(vi, x[s + 1], P[k, D_TC], P[k, D_TB])
        lo, hi = _vr_limits(P, k, abs(V[I[k, COL_BUS]]))
        if P[k, D_TA] > 0.0:
            vr = x[s + 2]
        else:
            vr = clip(P[k, D_KA] * vll, lo, hi)
        w[o] = efd * omega if P[k, D_OMEGA] > 0.0 else efd
        w[o + 1] = vr
        w[o + 2] = vi
        w[o + 3] = vll
        w[o + 4] = vm
        w[o + 5] = abs(V[I[k, COL_BUS]])


@njit(cache=True)
def dcexc_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vr, vi, vll = w[o + 1], w[o + 2], w[o + 3]
        efd = x[s + 3]
        if P[k, D_TR] > 0.0:
            dx[s] = (abs(V[I[k, COL_BUS]]) - x[s]) / P[k, D_TR]
        if P[k, D_TB] > 0.0:
            dx[s + 1] = (vi - x[s + 1]) / P[k, D_TB]
        if P[k, D_TA] > 0.0:
            lo, hi = _vr_limits(P, k, abs(V[I[k, COL_BUS]]))
            dx[s + 2] = antiwindup_rhs((P[k, D_KA] * vll - x[s + 2]) / P[k, D_TA], x[s + 2], lo, hi)
        kind = P[k, D_SATK]
        if kind == 1.0:
            se = P[k, D_SAT1] * math.exp(P[k, D_SAT2] * efd) * efd
        elif kind == 2.0 and efd > P[k, D_SAT1]:
            se = P[k, D_SAT2] * (efd - P[k, D_SAT1]) ** 2
        else:
            se = 0.0
        dx[s + 3] = (vr - P[k, D_KE] * efd - se) / P[k, D_TE]
        if P[k, D_KF] > 0.0:
            dx[s + 4] = (efd - x[s + 4]) / P[k, D_TF]


_DCExciter.output_kernel = dcexc_output
_DCExciter.deriv_kernel = dcexc_deriv


class ST1A(ModelType):
    name = "ST1A"
    role = "exciter"
    table = "ST1A"
    params = {
        "TR": Param(0.0, "voltage transducer time constant", "s", nonnegative=True),
        "VIMAX": Param(99.0, "maximum error signal", "pu"),
        "VIMIN": Param(-99.0, "minimum error signal", "pu"),
        "TC": Param(0.0, "lead-lag lead time constant (transient gain reduction)", "s", nonnegative=True),
        "TB": Param(0.0, "lead-lag lag time constant (transient gain reduction)", "s", nonnegative=True),
        "KA": Param(None, "regulator gain", "pu", positive=True),
        "TA": Param(0.0, "regulator time constant", "s", nonnegative=True),
        "VAMAX": Param(99.0, "regulator maximum output", "pu"),
        "VAMIN": Param(-99.0, "regulator minimum output", "pu"),
        "VRMAX": Param(None, "maximum field voltage per unit terminal voltage", "pu"),
        "VRMIN": Param(None, "minimum field voltage per unit terminal voltage", "pu"),
        "KC": Param(0.0, "rectifier loading factor", "pu", nonnegative=True),
        "KF": Param(0.0, "rate feedback gain", "pu", nonnegative=True),
        "TF": Param(1.0, "rate feedback time constant", "s", positive=True),
    }
    states = ("vm", "xll", "va", "xf")
    outputs = ("efd", "va", "verr", "vll", "vm")
    inputs = ("vref", "vs", "vaux", "ifd")
    wiring = {"vref": None, "vs": ("pss", "vss"), "vaux": None, "ifd": ("machine", "XadIfd")}
    limited_states = {"va": ("VAMIN", "VAMAX")}
    derived = ("vt_scale",)         # 1: output limits times Vt (ST1A); 0: not (EXST1)

    @classmethod
    def derive(cls, v, ctx):
        return {"vt_scale": 1.0}

    @classmethod
    def check(cls, v, where):
        p = cls.limits_ordered(v, where, ("VIMIN", "VIMAX"), ("VAMIN", "VAMAX"), ("VRMIN", "VRMAX"))
        if v["KF"] > 0 and v["TA"] <= 0:
            p.append(f"{where}, field 'TA': rate feedback (KF > 0) is taken from VA and needs TA > 0")
        return p

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        efd0 = w[inst.output("efd")]
        vt = abs(V)
        sc = vt if c["vt_scale"] else 1.0
        hi = sc * c["VRMAX"] - c["KC"] * w[inst.inputs["ifd"]]
        lo = sc * c["VRMIN"] - (0.0 if c["vt_scale"] else c["KC"] * w[inst.inputs["ifd"]])
        lim_lo, lim_hi = (lo, hi) if c["TA"] <= 0 else (max(lo, c["VAMIN"]), min(hi, c["VAMAX"]))
        if not (lim_lo <= efd0 <= lim_hi and c["VAMIN"] <= efd0 <= c["VAMAX"]):
            raise InitializationError(f"{inst.name}: {cls.name} cannot hold Efd = {efd0:.4f} within its limits "
                                      f"[{max(lo, c['VAMIN']):.4f}, {min(hi, c['VAMAX']):.4f}]")
        vll0 = efd0 / c["KA"]
        if not c["VIMIN"] <= vll0 <= c["VIMAX"]:
            raise InitializationError(f"{inst.name}: {cls.name} error signal {vll0:.4f} is outside [VIMIN, VIMAX]")
        s = inst.state0
        x[s:s + 4] = (vt, vll0, efd0, efd0)
        w[inst.inputs["vref"]] = vll0 + vt - w[inst.inputs["vs"]] - w[inst.inputs["vaux"]]
        inactive = set()
        for name, tc in (("vm", "TR"), ("xll", "TB"), ("va", "TA"), ("xf", "KF")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


class EXST1(ST1A):
    name = "EXST1"
    layout = tuple(ST1A.params) + ST1A.derived
    params = {k: v for k, v in ST1A.params.items() if k not in ("VAMAX", "VAMIN")}
    params.update({
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "VIMAX": Param(0.2, "maximum error signal", "pu"),
        "VIMIN": Param(0.0, "minimum error signal", "pu"),
        "TC": Param(1.0, "lead-lag lead time constant", "s", nonnegative=True),
        "TB": Param(1.0, "lead-lag lag time constant", "s", nonnegative=True),
        "KA": Param(80.0, "regulator gain", "pu", positive=True),
        "TA": Param(0.05, "regulator time constant", "s", positive=True),
        "VRMAX": Param(8.0, "maximum field voltage", "pu"),
        "VRMIN": Param(-3.0, "minimum field voltage", "pu"),
        "KC": Param(0.2, "rectifier loading factor", "pu", nonnegative=True),
        "KF": Param(0.1, "rate feedback gain", "pu", nonnegative=True),
        "TF": Param(1.0, "rate feedback time constant", "s", positive=True),
    })

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("VIMIN", "VIMAX"), ("VRMIN", "VRMAX"))

    @classmethod
    def canonical(cls, v, ctx):
        return {**v, "VAMAX": 1e30, "VAMIN": -1e30, "vt_scale": 0.0}


class EXAC4(EXST1):
    name = "EXAC4"
    params = {k: v for k, v in EXST1.params.items() if k not in ("KF", "TF")}
    params.update({
        "VIMAX": Param(5.0, "maximum error signal", "pu"),
        "VIMIN": Param(-0.1, "minimum error signal", "pu"),
        "TA": Param(0.04, "regulator time constant (0: pass-through)", "s", nonnegative=True),
        "VRMIN": Param(0.0, "minimum field voltage", "pu"),
        "KC": Param(0.0, "rectifier loading factor", "pu", nonnegative=True),
    })

    @classmethod
    def canonical(cls, v, ctx):
        return {**super().canonical(v, ctx), "KF": 0.0, "TF": 1.0}


(S_TR, S_VIMAX, S_VIMIN, S_TC, S_TB, S_KA, S_TA, S_VAMAX, S_VAMIN, S_VRMAX, S_VRMIN, S_KC, S_KF,
 S_TF, S_VTSCALE) = range(len(ST1A.columns()))


@njit(cache=True)
def st1a_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vref, vs, vaux, ifd = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]], w[I[k, COL_IN + 3]]
        vt = abs(V[I[k, COL_BUS]])
        vm = x[s] if P[k, S_TR] > 0.0 else vt
        vf = P[k, S_KF] / P[k, S_TF] * (x[s + 2] - x[s + 3]) if P[k, S_KF] > 0.0 else 0.0
        verr = clip(vref - vm + vs + vaux - vf, P[k, S_VIMIN], P[k, S_VIMAX])
        vll = leadlag_out(verr, x[s + 1], P[k, S_TC], P[k, S_TB])
        if P[k, S_TA] > 0.0:
            va = x[s + 2]
        else:
            va = clip(P[k, S_KA] * vll, P[k, S_VAMIN], P[k, S_VAMAX])
        sc = vt if P[k, S_VTSCALE] > 0.0 else 1.0
        lo = sc * P[k, S_VRMIN] - (0.0 if P[k, S_VTSCALE] > 0.0 else P[k, S_KC] * ifd)
        w[o] = clip(va, lo, sc * P[k, S_VRMAX] - P[k, S_KC] * ifd)
        w[o + 1] = va
        w[o + 2] = verr
        w[o + 3] = vll
        w[o + 4] = vm


@njit(cache=True)
def st1a_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        va, verr, vll = w[o + 1], w[o + 2], w[o + 3]
        if P[k, S_TR] > 0.0:
            dx[s] = (abs(V[I[k, COL_BUS]]) - x[s]) / P[k, S_TR]
        if P[k, S_TB] > 0.0:
            dx[s + 1] = (verr - x[s + 1]) / P[k, S_TB]
        if P[k, S_TA] > 0.0:
            dx[s + 2] = antiwindup_rhs((P[k, S_KA] * vll - va) / P[k, S_TA], va, P[k, S_VAMIN], P[k, S_VAMAX])
        if P[k, S_KF] > 0.0:
            dx[s + 3] = (va - x[s + 3]) / P[k, S_TF]


ST1A.output_kernel = st1a_output
ST1A.deriv_kernel = st1a_deriv


class EXAC1(ModelType):
    name = "EXAC1"
    role = "exciter"
    table = "EXAC1"
    params = {
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "TB": Param(1.0, "lead-lag lag time constant", "s", nonnegative=True),
        "TC": Param(1.0, "lead-lag lead time constant", "s", nonnegative=True),
        "KA": Param(80.0, "regulator gain", "pu", positive=True),
        "TA": Param(0.04, "regulator time constant", "s", nonnegative=True),
        "VRMAX": Param(8.0, "regulator maximum output", "pu"),
        "VRMIN": Param(0.0, "regulator minimum output", "pu"),
        "TE": Param(0.8, "exciter time constant", "s", positive=True),
        "KF": Param(0.1, "rate feedback gain", "pu", nonnegative=True),
        "TF": Param(1.0, "rate feedback time constant", "s", positive=True),
        "KC": Param(0.1, "rectifier loading factor", "pu", nonnegative=True),
        "KD": Param(0.0, "demagnetising factor", "pu", nonnegative=True),
        "KE": Param(1.0, "exciter field constant", "pu"),
        **_DC_SAT_PARAMS,
    }
    derived = ("satA", "satB")
    states = ("vm", "xll", "vr", "ve", "xf")
    outputs = ("efd", "vr", "vi", "vll", "vm", "vfe")
    inputs = ("vref", "vs", "vaux", "ifd")
    wiring = {"vref": None, "vs": ("pss", "vss"), "vaux": None, "ifd": ("machine", "XadIfd")}
    limited_states = {"vr": ("VRMIN", "VRMAX")}

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("VRMIN", "VRMAX"))

    @classmethod
    def derive(cls, v, ctx):
        A, B = quad_saturation(v["E1"], v["SE1"], v["E2"], v["SE2"])
        return {"satA": A, "satB": B}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        efd0, ifd = w[inst.output("efd")], w[inst.inputs["ifd"]]
        if efd0 <= 0:
            raise InitializationError(f"{inst.name}: EXAC1 cannot hold Efd = {efd0:.4f} <= 0 (rectifier output)")
        # VE FEX(KC ifd / VE) rises with VE: bisection between Efd0 (FEX <= 1) and a bracket found upwards
        lo, hi = efd0, 2.0 * efd0 + 2.0 * c["KC"] * max(ifd, 0.0)
        while _exac1_efd(hi, c["KC"] * ifd) < efd0:
            hi *= 2.0
            if hi > 1e6:
                raise InitializationError(f"{inst.name}: EXAC1 finds no VE giving Efd = {efd0:.4f}")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _exac1_efd(mid, c["KC"] * ifd) < efd0 else (lo, mid)
        ve0 = 0.5 * (lo + hi)
        se = c["satB"] * (ve0 - c["satA"]) ** 2 if c["satB"] > 0 and ve0 > c["satA"] else 0.0
        vfe0 = c["KE"] * ve0 + se + c["KD"] * ifd
        if not c["VRMIN"] <= vfe0 <= c["VRMAX"]:
            raise InitializationError(f"{inst.name}: EXAC1 regulator output VR = {vfe0:.4f} needed for "
                                      f"Efd = {efd0:.4f} is outside its limits [{c['VRMIN']:g}, {c['VRMAX']:g}]")
        vll0, vm0 = vfe0 / c["KA"], abs(V)
        s = inst.state0
        x[s:s + 5] = (vm0, vll0, vfe0, ve0, vfe0)
        w[inst.inputs["vref"]] = vll0 + vm0 - w[inst.inputs["vs"]] - w[inst.inputs["vaux"]]
        inactive = set()
        for name, tc in (("vm", "TR"), ("xll", "TB"), ("vr", "TA"), ("xf", "KF")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


@njit(cache=True, inline="always")
def _fex(i_n):
    if i_n <= 0.0:
        return 1.0
    if i_n <= 0.433:
        return 1.0 - 0.577 * i_n
    if i_n <= 0.75:
        return math.sqrt(0.75 - i_n * i_n)
    if i_n <= 1.0:
        return 1.732 * (1.0 - i_n)
    return 0.0


@njit(cache=True)
def _exac1_efd(ve, kc_ifd):
    return ve * _fex(kc_ifd / ve) if ve > 0.0 else 0.0


(A_TR, A_TB, A_TC, A_KA, A_TA, A_VRMAX, A_VRMIN, A_TE, A_KF, A_TF, A_KC, A_KD, A_KE, A_E1, A_SE1, A_E2, A_SE2,
 A_SATA, A_SATB) = range(len(EXAC1.columns()))


@njit(cache=True)
def exac1_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vref, vs, vaux, ifd = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]], w[I[k, COL_IN + 3]]
        vm = x[s] if P[k, A_TR] > 0.0 else abs(V[I[k, COL_BUS]])
        ve = x[s + 3]
        se = P[k, A_SATB] * (ve - P[k, A_SATA]) ** 2 if P[k, A_SATB] > 0.0 and ve > P[k, A_SATA] else 0.0
        vfe = P[k, A_KE] * ve + se + P[k, A_KD] * ifd
        vf = P[k, A_KF] / P[k, A_TF] * (vfe - x[s + 4]) if P[k, A_KF] > 0.0 else 0.0
        vi = vref - vm + vs + vaux - vf
        vll = leadlag_out(vi, x[s + 1], P[k, A_TC], P[k, A_TB])
        vr = x[s + 2] if P[k, A_TA] > 0.0 else clip(P[k, A_KA] * vll, P[k, A_VRMIN], P[k, A_VRMAX])
        w[o] = _exac1_efd(ve, P[k, A_KC] * ifd)
        w[o + 1] = vr
        w[o + 2] = vi
        w[o + 3] = vll
        w[o + 4] = vm
        w[o + 5] = vfe


@njit(cache=True)
def exac1_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vr, vi, vll, vfe = w[o + 1], w[o + 2], w[o + 3], w[o + 5]
        if P[k, A_TR] > 0.0:
            dx[s] = (abs(V[I[k, COL_BUS]]) - x[s]) / P[k, A_TR]
        if P[k, A_TB] > 0.0:
            dx[s + 1] = (vi - x[s + 1]) / P[k, A_TB]
        if P[k, A_TA] > 0.0:
            dx[s + 2] = antiwindup_rhs((P[k, A_KA] * vll - x[s + 2]) / P[k, A_TA], x[s + 2],
                                       P[k, A_VRMIN], P[k, A_VRMAX])
        dx[s + 3] = (vr - vfe) / P[k, A_TE]
        if P[k, A_KF] > 0.0:
            dx[s + 4] = (vfe - x[s + 4]) / P[k, A_TF]


EXAC1.output_kernel = exac1_output
EXAC1.deriv_kernel = exac1_deriv


class ESST3A(ModelType):
    name = "ESST3A"
    role = "exciter"
    table = "ESST3A"
    params = {
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "VIMAX": Param(0.8, "maximum error signal", "pu"),
        "VIMIN": Param(-0.1, "minimum error signal", "pu"),
        "KM": Param(500.0, "forward gain of the inner loop", "pu", positive=True),
        "TC": Param(3.0, "lead-lag lead time constant", "s", nonnegative=True),
        "TB": Param(15.0, "lead-lag lag time constant", "s", nonnegative=True),
        "KA": Param(50.0, "regulator gain", "pu", positive=True),
        "TA": Param(0.1, "regulator time constant (0: VR = clip(KA VA), as ANDES's lag with T = 0)", "s",
                    nonnegative=True),
        "VRMAX": Param(8.0, "regulator maximum output", "pu"),
        "VRMIN": Param(0.0, "regulator minimum output", "pu"),
        "KG": Param(1.0, "inner field regulator feedback gain", "pu", nonnegative=True),
        "KP": Param(4.0, "potential circuit gain", "pu", positive=True),
        "KI": Param(0.1, "potential circuit current gain", "pu", nonnegative=True),
        "VBMAX": Param(18.0, "maximum available exciter voltage", "pu"),
        "KC": Param(0.1, "rectifier loading factor", "pu", nonnegative=True),
        "XL": Param(0.01, "potential source reactance", "pu", nonnegative=True),
        "VGMAX": Param(4.0, "maximum inner loop feedback", "pu"),
        "THETAP": Param(0.0, "potential circuit phase angle", "deg"),
        "TM": Param(0.1, "inner loop time constant", "s", positive=True),
        "VMMAX": Param(1.0, "maximum inner loop output", "pu"),
        "VMMIN": Param(0.1, "minimum inner loop output", "pu"),
    }
    states = ("vm", "xll", "vr", "vmi")
    outputs = ("efd", "vr", "vi", "va", "vm", "vb")
    inputs = ("vref", "vs", "vaux", "ifd", "id", "iq", "delta")
    wiring = {"vref": None, "vs": ("pss", "vss"), "vaux": None, "ifd": ("machine", "XadIfd"),
              "id": ("machine", "Id"), "iq": ("machine", "Iq"), "delta": ("machine", "delta")}
    limited_states = {"vr": ("VRMIN", "VRMAX"), "vmi": ("VMMIN", "VMMAX")}

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("VIMIN", "VIMAX"), ("VRMIN", "VRMAX"), ("VMMIN", "VMMAX"))

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        efd0 = w[inst.output("efd")]
        vb0 = _esst3a_vb(c["KP"], math.radians(c["THETAP"]), c["KI"], c["XL"], c["KC"], c["VBMAX"], V,
                         w[inst.inputs["id"]], w[inst.inputs["iq"]], w[inst.inputs["delta"]], w[inst.inputs["ifd"]])
        if vb0 <= 0:
            raise InitializationError(f"{inst.name}: ESST3A rectifier output VB = {vb0:.4f} cannot hold Efd")
        vmi0 = efd0 / vb0
        vr0 = vmi0 / c["KM"] + min(c["KG"] * efd0, c["VGMAX"])
        va0 = vr0 / c["KA"]
        for what, val, lo, hi in (("inner loop output VM", vmi0, "VMMIN", "VMMAX"),
                                  ("regulator output VR", vr0, "VRMIN", "VRMAX"),
                                  ("error signal", va0, "VIMIN", "VIMAX")):
            if not c[lo] <= val <= c[hi]:
                raise InitializationError(f"{inst.name}: ESST3A {what} = {val:.4f} needed for Efd = {efd0:.4f} "
                                          f"is outside [{lo} = {c[lo]:g}, {hi} = {c[hi]:g}]")
        vm0 = abs(V)
        s = inst.state0
        x[s:s + 4] = (vm0, va0, vr0, vmi0)
        w[inst.inputs["vref"]] = va0 + vm0 - w[inst.inputs["vs"]] - w[inst.inputs["vaux"]]
        inactive = set()
        for name, tc in (("vm", "TR"), ("xll", "TB"), ("vr", "TA")):
            if c[tc] <= 0:
                inactive.add(inst.state(name))
        return inactive


@njit(cache=True)
def _esst3a_vb(KP, thp, KI, XL, KC, VBMAX, Vb, Id, Iq, delta, ifd):
    rot = complex(math.sin(delta), math.cos(delta))      # the machine's rotor frame, as GENROU
    kpc = KP * complex(math.cos(thp), math.sin(thp))
    ve = abs(kpc * (Vb * rot) + 1j * (KI + kpc * XL) * complex(Id, Iq))
    return min(_exac1_efd(ve, KC * ifd), VBMAX)


(T3_TR, T3_VIMAX, T3_VIMIN, T3_KM, T3_TC, T3_TB, T3_KA, T3_TA, T3_VRMAX, T3_VRMIN, T3_KG, T3_KP, T3_KI, T3_VBMAX,
 T3_KC, T3_XL, T3_VGMAX, T3_THETAP, T3_TM, T3_VMMAX, T3_VMMIN) = range(len(ESST3A.columns()))


@njit(cache=True)
def esst3a_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o, ci = I[k, COL_STATE], I[k, COL_OUT], COL_IN
        vref, vs, vaux, ifd = w[I[k, ci]], w[I[k, ci + 1]], w[I[k, ci + 2]], w[I[k, ci + 3]]
        Vb = V[I[k, COL_BUS]]
        vm = x[s] if P[k, T3_TR] > 0.0 else abs(Vb)
        vi = clip(vref - vm + vs + vaux, P[k, T3_VIMIN], P[k, T3_VIMAX])
        va = leadlag_out(vi, x[s + 1], P[k, T3_TC], P[k, T3_TB])
        vb = _esst3a_vb(P[k, T3_KP], math.radians(P[k, T3_THETAP]), P[k, T3_KI], P[k, T3_XL], P[k, T3_KC],
                        P[k, T3_VBMAX], Vb, w[I[k, ci + 4]], w[I[k, ci + 5]], w[I[k, ci + 6]], ifd)
        w[o] = vb * x[s + 3]
        w[o + 1] = x[s + 2] if P[k, T3_TA] > 0.0 else clip(P[k, T3_KA] * va, P[k, T3_VRMIN], P[k, T3_VRMAX])
        w[o + 2] = vi
        w[o + 3] = va
        w[o + 4] = vm
        w[o + 5] = vb


@njit(cache=True)
def esst3a_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        efd, vr, vi, va = w[o], w[o + 1], w[o + 2], w[o + 3]
        if P[k, T3_TR] > 0.0:
            dx[s] = (abs(V[I[k, COL_BUS]]) - x[s]) / P[k, T3_TR]
        if P[k, T3_TB] > 0.0:
            dx[s + 1] = (vi - x[s + 1]) / P[k, T3_TB]
        if P[k, T3_TA] > 0.0:
            dx[s + 2] = antiwindup_rhs((P[k, T3_KA] * va - vr) / P[k, T3_TA], vr, P[k, T3_VRMIN], P[k, T3_VRMAX])
        vg = min(P[k, T3_KG] * efd, P[k, T3_VGMAX])
        dx[s + 3] = antiwindup_rhs((P[k, T3_KM] * (vr - vg) - x[s + 3]) / P[k, T3_TM], x[s + 3],
                                   P[k, T3_VMMIN], P[k, T3_VMMAX])


ESST3A.output_kernel = esst3a_output
ESST3A.deriv_kernel = esst3a_deriv


class ESST4B(ModelType):
    name = "ESST4B"
    role = "exciter"
    table = "ESST4B"
    params = {
        "TR": Param(0.01, "voltage transducer time constant", "s", nonnegative=True),
        "KPR": Param(1.0, "voltage regulator proportional gain", "pu", nonnegative=True),
        "KIR": Param(0.0, "voltage regulator integral gain", "1/s", nonnegative=True),
        "VRMAX": Param(8.0, "regulator maximum output", "pu"),
        "VRMIN": Param(0.0, "regulator minimum output", "pu"),
        "TA": Param(0.1, "regulator lag time constant (0: pass-through)", "s", nonnegative=True),
        "KPM": Param(1.0, "inner loop proportional gain", "pu", nonnegative=True),
        "KIM": Param(0.0, "inner loop integral gain", "1/s", nonnegative=True),
        "VMMAX": Param(8.0, "maximum inner loop output", "pu"),
        "VMMIN": Param(0.0, "minimum inner loop output", "pu"),
        "KG": Param(1.0, "inner field regulator feedback gain", "pu", nonnegative=True),
        "KP": Param(4.0, "potential circuit gain", "pu", positive=True),
        "KI": Param(0.1, "potential circuit current gain", "pu", nonnegative=True),
        "VBMAX": Param(18.0, "maximum available exciter voltage", "pu"),
        "KC": Param(0.1, "rectifier loading factor", "pu", nonnegative=True),
        "XL": Param(0.01, "potential source reactance", "pu", nonnegative=True),
        "THETAP": Param(0.0, "potential circuit phase angle", "deg"),
        "VGMAX": Param(20.0, "maximum inner loop feedback", "pu"),
        "KSR": Param(2.0, "anti-windup tracking gain of the regulator PI (ANDES config ksr)", "pu", nonnegative=True),
        "KSM": Param(2.0, "anti-windup tracking gain of the inner PI (ANDES config ksm)", "pu", nonnegative=True),
    }
    states = ("vm", "xr", "la", "xm")
    outputs = ("efd", "vr", "vi", "vmi", "vb", "vg", "ysr", "ysm")
    inputs = ("vref", "vs", "vaux", "ifd", "id", "iq", "delta")
    wiring = ESST3A.wiring

    @classmethod
    def check(cls, v, where):
        return cls.limits_ordered(v, where, ("VRMIN", "VRMAX"), ("VMMIN", "VMMAX"))

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        c = dict(zip(cls.columns(), row))
        efd0 = w[inst.output("efd")]
        vb0 = _esst3a_vb(c["KP"], math.radians(c["THETAP"]), c["KI"], c["XL"], c["KC"], c["VBMAX"], V,
                         w[inst.inputs["id"]], w[inst.inputs["iq"]], w[inst.inputs["delta"]], w[inst.inputs["ifd"]])
        if vb0 <= 0:
            raise InitializationError(f"{inst.name}: ESST4B rectifier output VB = {vb0:.4f} cannot hold Efd")
        vm0 = efd0 / vb0
        vr0 = min(c["KG"] * efd0, c["VGMAX"])     # the inner loop's input LA - VG is zero in steady state
        for what, val, lo, hi in (("inner loop output VM", vm0, "VMMIN", "VMMAX"),
                                  ("regulator output VR", vr0, "VRMIN", "VRMAX")):
            if not c[lo] <= val <= c[hi]:
                raise InitializationError(f"{inst.name}: ESST4B {what} = {val:.4f} needed for Efd = {efd0:.4f} "
                                          f"is outside [{lo} = {c[lo]:g}, {hi} = {c[hi]:g}]")
        if c["KIM"] <= 0 and c["KPM"] <= 0:
            raise InitializationError(f"{inst.name}: ESST4B needs KPM > 0 or KIM > 0 to drive its inner loop")
        s = inst.state0
        x[s:s + 4] = (abs(V), vr0, vr0, vm0)
        w[inst.inputs["vref"]] = abs(V) - w[inst.inputs["vs"]] - w[inst.inputs["vaux"]]
        inactive = set()
        for name, off in (("vm", c["TR"] <= 0), ("la", c["TA"] <= 0), ("xr", c["KIR"] <= 0),
                          ("xm", c["KIM"] <= 0)):
            if off:
                inactive.add(inst.state(name))
        return inactive


(F4_TR, F4_KPR, F4_KIR, F4_VRMAX, F4_VRMIN, F4_TA, F4_KPM, F4_KIM, F4_VMMAX, F4_VMMIN, F4_KG, F4_KP, F4_KI, F4_VBMAX,
 F4_KC, F4_XL, F4_THETAP, F4_VGMAX, F4_KSR, F4_KSM) = range(len(ESST4B.columns()))


@njit(cache=True)
def esst4b_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s, o, ci = I[k, COL_STATE], I[k, COL_OUT], COL_IN
        vref, vs, vaux, ifd = w[I[k, ci]], w[I[k, ci + 1]], w[I[k, ci + 2]], w[I[k, ci + 3]]
        Vb = V[I[k, COL_BUS]]
        vm = x[s] if P[k, F4_TR] > 0.0 else abs(Vb)
        vi = vref - vm + vs + vaux
        ysr = P[k, F4_KPR] * vi + x[s + 1]
        vr = clip(ysr, P[k, F4_VRMIN], P[k, F4_VRMAX])
        la = x[s + 2] if P[k, F4_TA] > 0.0 else vr
        vb = _esst3a_vb(P[k, F4_KP], math.radians(P[k, F4_THETAP]), P[k, F4_KI], P[k, F4_XL], P[k, F4_KC],
                        P[k, F4_VBMAX], Vb, w[I[k, ci + 4]], w[I[k, ci + 5]], w[I[k, ci + 6]], ifd)
        # Efd = VB VM with VM = clip(KPM (LA - VG) + xm) and VG = min(KG Efd, VGMAX): solved in closed form,
        # VG off its limit first, then on it; the output limit last
        kpm, kg, xm = P[k, F4_KPM], P[k, F4_KG], x[s + 3]
        efd = vb * (kpm * la + xm) / (1.0 + vb * kpm * kg)
        vg = kg * efd
        if vg > P[k, F4_VGMAX]:
            vg = P[k, F4_VGMAX]
        ysm = kpm * (la - vg) + xm
        vmi = clip(ysm, P[k, F4_VMMIN], P[k, F4_VMMAX])
        if vmi != ysm:
            vg = min(kg * vb * vmi, P[k, F4_VGMAX])
            ysm = kpm * (la - vg) + xm
        w[o] = vb * vmi
        w[o + 1] = vr
        w[o + 2] = vi
        w[o + 3] = vmi
        w[o + 4] = vb
        w[o + 5] = vg
        w[o + 6] = ysr
        w[o + 7] = ysm


@njit(cache=True)
def esst4b_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s, o = I[k, COL_STATE], I[k, COL_OUT]
        vr, vi, vmi, vg, ysr, ysm = w[o + 1], w[o + 2], w[o + 3], w[o + 5], w[o + 6], w[o + 7]
        if P[k, F4_TR] > 0.0:
            dx[s] = (abs(V[I[k, COL_BUS]]) - x[s]) / P[k, F4_TR]
        # PI with tracking anti-windup (ANDES PITrackAW): the integrator is pulled back by KS (ys - y)
        dx[s + 1] = P[k, F4_KIR] * (vi - P[k, F4_KSR] * (ysr - vr))
        la = x[s + 2] if P[k, F4_TA] > 0.0 else vr
        if P[k, F4_TA] > 0.0:
            dx[s + 2] = (vr - x[s + 2]) / P[k, F4_TA]
        dx[s + 3] = P[k, F4_KIM] * (la - vg - P[k, F4_KSM] * (ysm - vmi))


ESST4B.output_kernel = esst4b_output
ESST4B.deriv_kernel = esst4b_deriv
