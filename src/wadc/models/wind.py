"""Doubly fed induction generator wind farm (aggregated, RMS), with its converter and turbine controls.

Per unit on the farm base (``mva_base`` = units x unit MVA); machine data of one unit apply to the
aggregate (shared/reference/dfig_wind.md, section 1: Anaya-Lara et al. 2009; Ekanayake et al. 2003).
Speeds in pu of synchronous speed on the generator side, pitch angle in degrees, wind in m/s.

Induction machine (motor convention, synchronous frame, stator transients neglected):

    v_s = Rs i_s + j psi_s,          psi_s = Xss i_s + Xm i_r
    (1/wb) dpsi_r/dt = v_r - Rr i_r - j s psi_r,   psi_r = Xm i_s + Xrr i_r,   s = 1 - omega_r
    => a Norton source behind X' = Xss - Xm^2/Xrr:  E' = j (Xm/Xrr) psi_r,  injection (E' - V)/(Rs + j X')
    Te (generator) = -Im(conj(psi_s) i_s)

Rotor-side converter in stator-flux orientation, the frame taken from a PLL on the terminal voltage
(d axis 90 deg behind V, i.e. on psi_s up to the Rs drop):

    Cid, Ciq (inner PI with decoupling, closed-loop time constant tau_i):
        v_r = Kp e + x + j s ((Xm/Xss)|psi_s| + sigma Xrr i_r),  Kp = sigma Xrr/(wb tau_i), Ki = Rr/tau_i
    Cp (outer, integral):  d i_qr*/dt = Kip (P_ref - P),  Kip = 1/(tau_p G),  G = dP/di_qr at t = 0
    Cq (outer, integral):  d i_dr*/dt = Kiq (Q_ref - Q),  Kiq = 1/(tau_q G)
    so P and Q follow their references as first-order lags of tau_p and tau_q (inner loop much faster).
    Converter current limit |i_r*| <= Imax with P priority (priority = 0) or Q priority (1); rotor voltage
    limit |v_r| <= Vrmax (the converter saturates during close faults, as a real one does).

The paper's reference terms (its Fig. 3), each an input of the farm:

    P_ref = P_loc + P_ss + dP_wac,   P_loc = MPPT  k_opt clip(omega_r, omega_min, omega_max)^3  - Kf (f - 1)
    Q_ref = Q_loc + Q_ss + dQ_wac,   Q_loc = Kv (V_ref - V)

Grid-side converter reduced as usual for RMS studies: it passes the rotor power to the grid at unity
power factor (P_gsc = -Re(v_r conj(i_r))); below 0.3 pu voltage its current scales with the voltage
(the DC-link chopper absorbs what it cannot deliver), which keeps faults at the plant solvable.
Measured P is the farm's total, Q the stator's.

Drive train (two-mass, generator side) and aerodynamics:

    2 Ht domega_t/dt = Tm - Ks theta - Ds (omega_t - omega_r)
    2 Hg domega_r/dt = Ks theta + Ds (omega_t - omega_r) - Te
    dtheta/dt        = wb (omega_t - omega_r)
    Pm = p_max (Cp(lambda, beta)/Cp_max) (v/v_nom)^3,  lambda = lambda_opt (omega_t/omega_rated)(v_nom/v)
    Cp = 0.22 (116/lambda_i - 0.4 beta - 5) exp(-12.5/lambda_i),
    1/lambda_i = 1/(lambda + 0.08 beta) - 0.035/(beta^3 + 1)

so at the nominal wind speed the turbine gives p_max at omega_rated on the MPPT curve.

Pitch: PI on omega_r - omega_max (engages on over-speed), command within [0, beta_max], servo lag
T_beta with rate limit. PLL (first order, time constant Tf): dtheta_m/dt = sin(angle V - theta_m)/Tf,
frequency f = 1 + (dtheta_m/dt)/wb, for the droop and the control frame.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from wadc._jit import njit

from wadc.errors import InitializationError
from wadc.models.base import COL_BUS, COL_IN, COL_OUT, COL_STATE, ModelType, Param, antiwindup_rhs, clip


def cp_curve(lam: float, beta: float) -> float:
    """Power coefficient (shared/reference/dfig_wind.md, section 1)."""
    inv = 1.0 / (lam + 0.08 * beta) - 0.035 / (beta ** 3 + 1.0)
    li = 1.0 / inv
    return 0.22 * (116.0 / li - 0.4 * beta - 5.0) * math.exp(-12.5 / li)


@functools.lru_cache(maxsize=None)
def cp_optimum() -> tuple[float, float]:
    """(lambda_opt, Cp_max) of the curve at beta = 0 (computed on first use)."""
    lam = golden_max(lambda lam: cp_curve(lam, 0.0), 2.0, 15.0)
    return lam, cp_curve(lam, 0.0)


# The two scalar searches of the initialisation, here rather than scipy.optimize: importing that costs
# about half a second of every wind case's start-up (docs/benchmarks.md), for a few dozen evaluations.
def bisect(f, lo: float, hi: float, xtol: float) -> float:
    """A root of f in [lo, hi], where f(lo) and f(hi) differ in sign, to within xtol."""
    flo = f(lo)
    while hi - lo > xtol:
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        if fm == 0.0:
            return mid
        if (fm > 0.0) == (flo > 0.0):
            lo, flo = mid, fm
        else:
            hi = mid
    return 0.5 * (lo + hi)


def golden_max(f, lo: float, hi: float) -> float:
    """The maximiser of a smooth unimodal f on [lo, hi]: golden-section search down to 1e-6 (at a flat top,
    differences of f below that are rounding noise), then Newton's method on central differences of
    step 1e-4 (the maximiser to about 1e-9, as scipy's bounded Brent search with xatol 1e-10)."""
    r = 0.5 * (math.sqrt(5.0) - 1.0)
    a, b = lo + (1.0 - r) * (hi - lo), lo + r * (hi - lo)
    fa, fb = f(a), f(b)
    while hi - lo > 1e-6:
        if fa >= fb:
            hi, b, fb = b, a, fa
            a = lo + (1.0 - r) * (hi - lo)
            fa = f(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + r * (hi - lo)
            fb = f(b)
    x, h = 0.5 * (lo + hi), 1e-4
    for _ in range(3):
        fm, f0, fp = f(x - h), f(x), f(x + h)
        curvature = fp - 2.0 * f0 + fm
        if not curvature < 0.0:
            break
        x = min(max(x - 0.5 * h * (fp - fm) / curvature, lo), hi)
    return x


class DFIG(ModelType):
    name = "DFIG"
    role = "wind"
    table = "DFIG"
    params = {
        # machine (2 MW, 690 V set of Anaya-Lara et al.; pu on the unit base)
        "Rs": Param(0.00488, "stator resistance", nonnegative=True),
        "Xls": Param(0.09241, "stator leakage reactance", positive=True),
        "Xm": Param(3.95279, "magnetising reactance", positive=True),
        "Rr": Param(0.00549, "rotor resistance", positive=True),
        "Xlr": Param(0.09951, "rotor leakage reactance", positive=True),
        # drive train
        "Ht": Param(4.5, "turbine inertia", "s", positive=True),
        "Hg": Param(0.5, "generator inertia", "s", positive=True),
        "Ks": Param(0.305, "shaft stiffness (1.8 Hz torsional mode)", "pu torque/elec. rad", positive=True),
        "Ds": Param(0.5, "shaft damping", "pu torque/pu speed", nonnegative=True),
        # converter controls
        "tau_i": Param(0.01, "rotor current loop closed-loop time constant", "s", positive=True),
        "tau_p": Param(0.05, "active power loop time constant", "s", positive=True),
        "tau_q": Param(0.05, "reactive power loop time constant", "s", positive=True),
        "Imax": Param(1.3, "rotor-side converter current limit", "pu", positive=True),
        "Vrmax": Param(0.4, "rotor-side converter voltage limit (rotor voltage magnitude)", "pu", positive=True),
        "priority": Param(0.0, "current-limit priority: 0 active power, 1 reactive power", choices=(0.0, 1.0)),
        "Kv": Param(0.0, "voltage support gain Q_loc = Kv (Vref - V)", "pu Q/pu V", nonnegative=True),
        "Kf": Param(0.0, "frequency droop gain 1/R (0 = off)", "pu P/pu f", nonnegative=True),
        "Tf": Param(0.02, "PLL time constant (control frame and frequency)", "s", positive=True),
        "mppt": Param(1.0, "1: MPPT sets P_loc; 0: P_loc frozen at its initial value", choices=(0.0, 1.0)),
        # turbine
        "omega_min": Param(0.7, "minimum rotor speed of the MPPT range", "pu", positive=True),
        "omega_max": Param(1.2, "maximum rotor speed; pitch engages above it", "pu", positive=True),
        "omega_rated": Param(1.2, "speed of rated power on the MPPT curve", "pu", positive=True),
        "p_max": Param(1.0, "rated active power", "pu", positive=True),
        "v_nom": Param(12.0, "wind speed of rated power", "m/s", positive=True),
        "v_cut_in": Param(4.0, "cut-in wind speed", "m/s", positive=True),
        "v_cut_out": Param(25.0, "cut-out wind speed", "m/s", positive=True),
        "Kp_beta": Param(100.0, "pitch PI proportional gain", "deg/pu speed", nonnegative=True),
        "Ki_beta": Param(25.0, "pitch PI integral gain", "deg/(pu speed s)", nonnegative=True),
        "T_beta": Param(0.25, "pitch servo time constant", "s", positive=True),
        "beta_max": Param(27.0, "maximum pitch angle", "deg", positive=True),
        "beta_rate": Param(10.0, "pitch rate limit", "deg/s", positive=True),
    }
    derived = ("Xss", "Xrr", "Xp", "sXrr", "Kp_i", "Ki_i", "Ki_p", "Ki_q", "k_opt", "lam_opt", "cp_max",
               "p_loc0", "SnSb", "wb", "zero", "neg_imax")
    states = ("psi_rd", "psi_rq", "x_id", "x_iq", "irq_ref", "ird_ref", "omega_t", "omega_r", "theta_tw",
              "x_beta", "beta", "theta_m")
    outputs = ("P", "Q", "Ps", "Pgsc", "Te", "Tm", "Pm", "omega_r", "omega_t", "beta", "ird", "irq",
               "ird_cmd", "irq_cmd", "pref", "qref", "vr_re", "vr_im", "ir_re", "ir_im", "ed", "eq", "f",
               "lam", "cp", "vt", "beta_cmd", "ploc", "qloc")
    inputs = ("wind", "pss", "qss", "dp_wac", "dq_wac", "vref")
    wiring = {k: None for k in inputs}
    limited_states = {"x_beta": ("zero", "beta_max"), "beta": ("zero", "beta_max"),
                      "irq_ref": ("neg_imax", "Imax"), "ird_ref": ("neg_imax", "Imax")}

    @classmethod
    def check(cls, v, where):
        p = cls.limits_ordered(v, where, ("omega_min", "omega_max"), ("v_cut_in", "v_cut_out"))
        if v["omega_rated"] > v["omega_max"]:
            p.append(f"{where}, field 'omega_rated': {v['omega_rated']:g} is above omega_max {v['omega_max']:g}")
        if v["Imax"] <= v["p_max"] * 0.5:
            p.append(f"{where}, field 'Imax': {v['Imax']:g} pu cannot carry the rated power p_max = {v['p_max']:g}")
        return p

    @classmethod
    def derive(cls, v, ctx):
        Xss = v["Xls"] + v["Xm"]
        Xrr = v["Xlr"] + v["Xm"]
        wb = 2 * math.pi * ctx["fn"]
        sXrr = Xrr - v["Xm"] ** 2 / Xss
        return {"Xss": Xss, "Xrr": Xrr, "Xp": Xss - v["Xm"] ** 2 / Xrr, "sXrr": sXrr,
                "Kp_i": sXrr / (wb * v["tau_i"]), "Ki_i": v["Rr"] / v["tau_i"],
                "Ki_p": 0.0, "Ki_q": 0.0,            # set at initialisation from the operating point
                "k_opt": v["p_max"] / v["omega_rated"] ** 3, "lam_opt": cp_optimum()[0], "cp_max": cp_optimum()[1],
                "p_loc0": 0.0, "SnSb": ctx["SnSb"], "wb": wb, "zero": 0.0, "neg_imax": -v["Imax"]}

    @classmethod
    def norton_admittance(cls, row) -> complex:
        c = dict(zip(cls.columns(), row))
        return c["SnSb"] / complex(c["Rs"], c["Xp"])

    # -- steady state ---------------------------------------------------------------------------------
    @staticmethod
    def aero_power(c: dict, omega_t: float, beta: float, v: float) -> float:
        lam = c["lam_opt"] * (omega_t / c["omega_rated"]) * (c["v_nom"] / v)
        return c["p_max"] * max(cp_curve(lam, beta), 0.0) / c["cp_max"] * (v / c["v_nom"]) ** 3

    @staticmethod
    def electrical_state(c: dict, V: complex, P: float, Q: float, omega_r: float) -> dict:
        """Machine and converter quantities delivering P (total) and Q (stator) at terminal V."""
        s = 1.0 - omega_r
        Ps = P
        for _ in range(100):
            i_s = -np.conj(complex(Ps, Q) / V)            # motor convention
            psi_s = -1j * (V - c["Rs"] * i_s)
            i_r = (psi_s - c["Xss"] * i_s) / c["Xm"]
            psi_r = c["Xm"] * i_s + c["Xrr"] * i_r
            v_r = c["Rr"] * i_r + 1j * s * psi_r
            p_rin = (v_r * np.conj(i_r)).real
            new = P + p_rin                                 # P = Ps + Pgsc, Pgsc = -p_rin
            if abs(new - Ps) < 1e-14:
                break
            Ps = new
        te = -(np.conj(psi_s) * i_s).imag
        return {"i_s": i_s, "psi_s": psi_s, "i_r": i_r, "psi_r": psi_r, "v_r": v_r, "Ps": Ps, "Te": te, "s": s}

    @classmethod
    def operating_point(cls, values: dict, ctx: dict, V: complex, wind: float, Q: float) -> dict:
        """Rotor speed, pitch and power of the steady state at a wind speed (MPPT, or pitch above rated)."""
        c = {**values, **cls.derive(values, ctx)}
        if not c["v_cut_in"] <= wind <= c["v_cut_out"]:
            raise InitializationError(f"wind speed {wind:g} m/s is outside the operating range "
                                      f"[{c['v_cut_in']:g}, {c['v_cut_out']:g}] m/s")

        def mismatch(omega, beta, P):
            el = cls.electrical_state(c, V, P, Q, omega)
            return cls.aero_power(c, omega, beta, wind) - el["Te"] * omega

        f = lambda om: mismatch(om, 0.0, c["k_opt"] * om ** 3)  # noqa: E731
        lo, hi = c["omega_min"], c["omega_max"]
        if f(hi) < 0:
            if f(lo) > 0:
                omega = bisect(f, lo, hi, 1e-13)
            else:
                raise InitializationError(f"wind speed {wind:g} m/s is too low to hold the minimum rotor speed "
                                          f"{lo:g} pu on the MPPT curve")
            return {"omega": omega, "beta": 0.0, "P": c["k_opt"] * omega ** 3}
        # above rated: speed held at omega_max by pitch, power at the MPPT ceiling
        P = c["k_opt"] * hi ** 3
        g = lambda b: mismatch(hi, b, P)  # noqa: E731
        if g(c["beta_max"]) > 0:
            raise InitializationError(f"wind speed {wind:g} m/s needs more pitch than beta_max {c['beta_max']:g} deg")
        beta = bisect(g, 0.0, c["beta_max"], 1e-12)
        return {"omega": hi, "beta": beta, "P": P}

    @classmethod
    def initialize(cls, inst, row, x, w, V, S):
        """S is (P total, Q stator) in pu farm base from the power flow; wind speed from the input slot."""
        cols = cls.columns()
        c = dict(zip(cols, row))
        wind = w[inst.inputs["wind"]]
        op = cls.operating_point({k: c[k] for k in cls.params}, {"SnSb": c["SnSb"], "fn": c["wb"] / (2 * math.pi)},
                                 V, wind, S.imag)
        omega, beta, P = op["omega"], op["beta"], S.real
        el = cls.electrical_state(c, V, P, S.imag, omega)
        psi_s = el["psi_s"]
        rot = 1j * np.exp(-1j * np.angle(V))     # the kernel's PLL frame at steady state
        i_rf = el["i_r"] * rot
        v_rf = el["v_r"] * rot
        s = el["s"]
        dec_d = -s * c["sXrr"] * i_rf.imag
        dec_q = s * ((c["Xm"] / c["Xss"]) * abs(psi_s) + c["sXrr"] * i_rf.real)
        # loop gains from the local sensitivities dP/di_qr and dQ/di_dr (numerically, at this point)
        gp, gq = cls._gains(c, V, el, rot)
        row[cls.col("Ki_p")] = 1.0 / (c["tau_p"] * gp)
        row[cls.col("Ki_q")] = 1.0 / (c["tau_q"] * gq)
        te = el["Te"]
        p_loc = c["k_opt"] * min(max(omega, c["omega_min"]), c["omega_max"]) ** 3
        row[cls.col("p_loc0")] = p_loc
        if abs(i_rf) > c["Imax"]:
            raise InitializationError(f"{inst.name}: rotor current {abs(i_rf):.3f} pu exceeds Imax {c['Imax']:g} "
                                      f"at the operating point")
        s0 = inst.state0
        x[s0:s0 + 12] = (el["psi_r"].real, el["psi_r"].imag, v_rf.real - dec_d, v_rf.imag - dec_q,
                         i_rf.imag, i_rf.real, omega, omega, te / c["Ks"], beta, beta, np.angle(V))
        w[inst.inputs["pss"]] = P - p_loc       # the steady-state set point absorbs any difference
        w[inst.inputs["qss"]] = S.imag
        w[inst.inputs["vref"]] = abs(V)
        w[inst.out0:inst.out0 + len(cls.outputs)] = 0.0
        w[inst.output("P")] = P
        w[inst.output("Q")] = S.imag
        w[inst.output("omega_r")] = omega
        return set()

    @classmethod
    def _gains(cls, c, V, el, rot):
        """dP/di_qr and dQ/di_dr of the machine at the operating point (flux-frame rotor currents)."""
        def pq(i_rf):
            i_r = i_rf / rot
            # stator current from the rotor current with psi_s fixed by the grid (V - Rs i_s = j psi_s)
            psi_s = el["psi_s"]
            i_s = (psi_s - c["Xm"] * i_r) / c["Xss"]
            Ss = -V * np.conj(i_s)
            psi_r = c["Xm"] * i_s + c["Xrr"] * i_r
            v_r = c["Rr"] * i_r + 1j * el["s"] * psi_r
            return Ss.real - (v_r * np.conj(i_r)).real, Ss.imag
        i0 = el["i_r"] * rot
        d = 1e-6
        gp = (pq(i0 + 1j * d)[0] - pq(i0 - 1j * d)[0]) / (2 * d)
        gq = (pq(i0 + d)[1] - pq(i0 - d)[1]) / (2 * d)
        return gp, gq


_c = DFIG.col
(W_RS, W_XM, W_RR, W_HT, W_HG, W_KS, W_DS, W_IMAX, W_VRMAX, W_PRIO, W_KV, W_KF, W_TF, W_MPPT, W_OMIN, W_OMAX, W_ORAT,
 W_PMAX, W_VNOM, W_KPB, W_KIB, W_TB, W_BMAX, W_BRATE, W_XSS, W_XRR, W_XP, W_SXRR, W_KPI, W_KII, W_KIP,
 W_KIQ, W_KOPT, W_LOPT, W_CPMAX, W_PLOC0, W_SNSB, W_WB) = (
    _c(k) for k in ("Rs", "Xm", "Rr", "Ht", "Hg", "Ks", "Ds", "Imax", "Vrmax", "priority", "Kv", "Kf", "Tf", "mppt",
                    "omega_min", "omega_max", "omega_rated", "p_max", "v_nom", "Kp_beta", "Ki_beta", "T_beta",
                    "beta_max", "beta_rate", "Xss", "Xrr", "Xp", "sXrr", "Kp_i", "Ki_i", "Ki_p", "Ki_q", "k_opt",
                    "lam_opt", "cp_max", "p_loc0", "SnSb", "wb"))
NOUT = len(DFIG.outputs)
(O_P, O_Q, O_PS, O_PGSC, O_TE, O_TM, O_PM, O_OMR, O_OMT, O_BETA, O_IRD, O_IRQ, O_IRDC, O_IRQC, O_PREF, O_QREF,
 O_VRRE, O_VRIM, O_IRRE, O_IRIM, O_ED, O_EQ, O_F, O_LAM, O_CP, O_VT, O_BCMD, O_PLOC, O_QLOC) = range(NOUT)


@njit(cache=True, inline="always")
def _cp(lam, beta):
    inv = 1.0 / (lam + 0.08 * beta) - 0.035 / (beta ** 3 + 1.0)
    return 0.22 * (116.0 * inv - 0.4 * beta - 5.0) * math.exp(-12.5 * inv)


@njit(cache=True, inline="always")
def _pll_error(Vb, th):
    """sin(angle(V) - th), smooth through zero voltage (no angle wrapping)."""
    return (Vb.imag * math.cos(th) - Vb.real * math.sin(th)) / max(abs(Vb), 0.1)


@njit(cache=True)
def dfig_output(P, I, x, V, w, Iinj):
    for k in range(P.shape[0]):
        s0, o, b = I[k, COL_STATE], I[k, COL_OUT], I[k, COL_BUS]
        wind, pss, qss = w[I[k, COL_IN]], w[I[k, COL_IN + 1]], w[I[k, COL_IN + 2]]
        dp, dq, vref = w[I[k, COL_IN + 3]], w[I[k, COL_IN + 4]], w[I[k, COL_IN + 5]]
        Rs, Xm, Xss, Xrr, Xp, sXrr = P[k, W_RS], P[k, W_XM], P[k, W_XSS], P[k, W_XRR], P[k, W_XP], P[k, W_SXRR]
        psi_r = complex(x[s0], x[s0 + 1])
        omega_t, omega_r, beta = x[s0 + 6], x[s0 + 7], x[s0 + 10]
        Vb = V[b]
        vt = abs(Vb)
        Ep = 1j * (Xm / Xrr) * psi_r
        zs = complex(Rs, Xp)
        i_s = (Vb - Ep) / zs                            # motor convention
        psi_s = Xp * i_s + (Xm / Xrr) * psi_r
        i_r = (psi_r - Xm * i_s) / Xrr
        mag = abs(psi_s)
        # control frame from the PLL angle: stator flux lags the voltage by 90 deg (stator-flux
        # orientation up to the small Rs drop); smooth through faults, where the flux angle is not
        th = x[s0 + 11]
        rot = complex(math.sin(th), math.cos(th))      # j exp(-j th)
        i_rf = i_r * rot
        s = 1.0 - omega_r
        # outer loops (integral) and the converter current limit
        irq_c, ird_c = x[s0 + 4], x[s0 + 5]
        imax = P[k, W_IMAX]
        if P[k, W_PRIO] == 0.0:
            irq_c = clip(irq_c, -imax, imax)
            # the secondary axis keeps 10 % of Imax: sqrt has an infinite slope at zero headroom
            lim = math.sqrt(max(imax * imax - irq_c * irq_c, 0.01 * imax * imax))
            ird_c = clip(ird_c, -lim, lim)
        else:
            ird_c = clip(ird_c, -imax, imax)
            lim = math.sqrt(max(imax * imax - ird_c * ird_c, 0.01 * imax * imax))
            irq_c = clip(irq_c, -lim, lim)
        ed = ird_c - i_rf.real
        eq = irq_c - i_rf.imag
        vd = P[k, W_KPI] * ed + x[s0 + 2] - s * sXrr * i_rf.imag
        vq = P[k, W_KPI] * eq + x[s0 + 3] + s * ((Xm / Xss) * mag + sXrr * i_rf.real)
        vmag = math.hypot(vd, vq)
        if vmag > P[k, W_VRMAX]:            # the converter cannot make more rotor voltage than it is rated for
            vd *= P[k, W_VRMAX] / vmag
            vq *= P[k, W_VRMAX] / vmag
        v_r = complex(vd, vq) / rot
        p_rin = (v_r * i_r.conjugate()).real
        Ss = -Vb * i_s.conjugate()
        pgsc = -p_rin
        # GSC at unity power factor; below 0.3 pu its current turns impedance-like (the DC chopper takes
        # the rest) instead of growing as 1/V, blended over 0.25-0.35 pu so the equations stay C1
        a = min(max((vt - 0.25) / 0.1, 0.0), 1.0)
        sm = a * a * (3.0 - 2.0 * a)
        pdel = pgsc * (sm + (1.0 - sm) * vt * vt / 0.09)
        igsc = pdel * Vb / max(vt * vt, 1e-12)
        SnSb = P[k, W_SNSB]
        Iinj[b] += (Ep / zs + igsc) * SnSb
        te = -(psi_s.conjugate() * i_s).imag
        # aerodynamics
        vw = max(wind, 0.1)
        lam = P[k, W_LOPT] * (omega_t / P[k, W_ORAT]) * (P[k, W_VNOM] / vw)
        cp = max(_cp(lam, beta), 0.0)
        pm = P[k, W_PMAX] * cp / P[k, W_CPMAX] * (vw / P[k, W_VNOM]) ** 3
        # grid frequency and local references
        f = 1.0 + _pll_error(Vb, th) / (P[k, W_TF] * P[k, W_WB])
        if P[k, W_MPPT] > 0.0:
            om = clip(omega_r, P[k, W_OMIN], P[k, W_OMAX])
            ploc = min(P[k, W_KOPT] * om * om * om, P[k, W_PMAX])
        else:
            ploc = P[k, W_PLOC0]
        ploc -= P[k, W_KF] * (f - 1.0)
        qloc = P[k, W_KV] * (vref - vt)
        bcmd = clip(P[k, W_KPB] * (omega_r - P[k, W_OMAX]) + x[s0 + 9], 0.0, P[k, W_BMAX])
        w[o + O_P] = Ss.real + pdel
        w[o + O_Q] = Ss.imag
        w[o + O_PS] = Ss.real
        w[o + O_PGSC] = pdel
        w[o + O_TE] = te
        w[o + O_TM] = pm / max(omega_t, 0.05)
        w[o + O_PM] = pm
        w[o + O_OMR] = omega_r
        w[o + O_OMT] = omega_t
        w[o + O_BETA] = beta
        w[o + O_IRD] = i_rf.real
        w[o + O_IRQ] = i_rf.imag
        w[o + O_IRDC] = ird_c
        w[o + O_IRQC] = irq_c
        w[o + O_PREF] = ploc + pss + dp
        w[o + O_QREF] = qloc + qss + dq
        w[o + O_VRRE] = v_r.real
        w[o + O_VRIM] = v_r.imag
        w[o + O_IRRE] = i_r.real
        w[o + O_IRIM] = i_r.imag
        w[o + O_ED] = ed
        w[o + O_EQ] = eq
        w[o + O_F] = f
        w[o + O_LAM] = lam
        w[o + O_CP] = cp
        w[o + O_VT] = vt
        w[o + O_BCMD] = bcmd
        w[o + O_PLOC] = ploc
        w[o + O_QLOC] = qloc


@njit(cache=True)
def dfig_deriv(P, I, x, V, w, dx):
    for k in range(P.shape[0]):
        s0, o, b = I[k, COL_STATE], I[k, COL_OUT], I[k, COL_BUS]
        wb = P[k, W_WB]
        psi_r = complex(x[s0], x[s0 + 1])
        omega_t, omega_r, theta = x[s0 + 6], x[s0 + 7], x[s0 + 8]
        s = 1.0 - omega_r
        v_r = complex(w[o + O_VRRE], w[o + O_VRIM])
        i_r = complex(w[o + O_IRRE], w[o + O_IRIM])
        d = wb * (v_r - P[k, W_RR] * i_r - 1j * s * psi_r)
        dx[s0] = d.real
        dx[s0 + 1] = d.imag
        dx[s0 + 2] = P[k, W_KII] * w[o + O_ED]
        dx[s0 + 3] = P[k, W_KII] * w[o + O_EQ]
        imax = P[k, W_IMAX]
        dx[s0 + 4] = antiwindup_rhs(P[k, W_KIP] * (w[o + O_PREF] - w[o + O_P]), x[s0 + 4], -imax, imax)
        dx[s0 + 5] = antiwindup_rhs(P[k, W_KIQ] * (w[o + O_QREF] - w[o + O_Q]), x[s0 + 5], -imax, imax)
        tsh = P[k, W_KS] * theta + P[k, W_DS] * (omega_t - omega_r)
        dx[s0 + 6] = (w[o + O_TM] - tsh) / (2.0 * P[k, W_HT])
        dx[s0 + 7] = (tsh - w[o + O_TE]) / (2.0 * P[k, W_HG])
        dx[s0 + 8] = wb * (omega_t - omega_r)
        bmax = P[k, W_BMAX]
        dx[s0 + 9] = antiwindup_rhs(P[k, W_KIB] * (omega_r - P[k, W_OMAX]), x[s0 + 9], 0.0, bmax)
        rate = P[k, W_BRATE]
        dx[s0 + 10] = antiwindup_rhs(clip((w[o + O_BCMD] - x[s0 + 10]) / P[k, W_TB], -rate, rate),
                                     x[s0 + 10], 0.0, bmax)
        dx[s0 + 11] = _pll_error(V[b], x[s0 + 11]) / P[k, W_TF]


DFIG.output_kernel = dfig_output
DFIG.deriv_kernel = dfig_deriv
