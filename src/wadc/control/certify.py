"""Latency certification of wide-area controllers: a gain schedule alpha(delay) derived on the linear plant.

Every wide-area controller (the proposed adaptive critic and every baseline, by the same rule) is brought
to a discrete linear realisation at the PMU period T on the wide-area state x it receives
(``WideAreaState.x``: COI speeds, per farm its frequency against the COI and Edot/E):

    x_c[k+1] = A_p x_c[k] + B_p x_seen[k],    u[k] = C_p x_c[k] + D_p x_seen[k],    p = k mod P

(P > 1 for a controller that decides every P frames and holds its output in between, the adaptive
critic). Linear controllers give their own matrices (lead-lag dampers, the teacher law, the LQG with its
prediction over the delay); a controller that is a static map of an information state (the adaptive
critic's action network, the SB3 policy) is linearised at rest by central finite differences of its own
policy function. The loop is then closed around the full linear plant (``pod.linearize_wide_area``, ZOH at
T) with the latency as a delay of ``d`` whole frames on the measurements and the supervisor's gain
``alpha`` on the applied signal (a controller remembers what it does at run time: the LQG, which is told
what was applied (``remembers_applied``), the scaled signal; the others their own unscaled output), and
the product over one period of P frames gives the eigenvalues.

Certified at (d, alpha) when the closed loop is stable and, compared with local control alone (the plant
with alpha = 0, i.e. PSS alone):

* the least damped mode of the electromechanical band (0.2-2 Hz) is at least as damped as PSS alone's;
* the inter-area mode (least damped of 0.2-1 Hz) has zeta >= max(0.10, PSS alone's).

Among the gains of :data:`ALPHAS` that are certified together with every smaller one (the supervisor ramps
through them), alpha(d) is the one that damps the inter-area mode most; it is admitted only if that adds at
least :data:`ZETA_GAIN` (0.01, the damping yardstick's resolution) to PSS alone's inter-area damping, so a
controller whose phase the delay has spoilt is not kept on for a gain no measurement could confirm. Else
alpha = 0: local control only. The thresholds are those of the target (issue 8) and the model is the
plant's own nominal linearisation: that is model knowledge given to every controller alike, the model-free
critics included, and the choice of the most-damping gain retunes a controller's gain on it, not only gates it. What the linear
check cannot see (saturation, operating points far from the linearised one, frame loss) is left to the harm
detector (``loop.HarmDetector``), which uses :attr:`LatencySchedule.local_decay` as its yardstick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from wadc.analysis.linear import _one_blas_thread
from wadc.control.pod import ConventionalWAC, MultiChannelWAC, WideAreaLinearModel

ALPHAS = tuple(round(0.05 * k, 2) for k in range(1, 21))   # 0.05 ... 1: the ramp's steps and the gains tried
ZETA_MIN = 0.10          # issue 8: inter-area damping where the WAC acts
ZETA_OTHER = 0.05        # other modes of the band (the farm's drive train, controller states): the usual 5 % floor
GRID = tuple(0.05 * k for k in range(13))   # s: frame ages certified when a schedule is built, and below
FINE_UNTIL = 0.3         # s (the pre-training's latency range) every frame: jitter and loss age the median
                         # frame by a fraction of 50 ms, and between grid points the smaller gain is used
ZETA_GAIN = 0.01         # a certified gain must add at least this to PSS alone's inter-area damping: the
                         # resolution of the damping yardstick (analysis/damping.py agrees within 0.01)
TOL = 1e-4               # numerical tolerance on damping ratios
BAND = (0.2, 2.0)        # Hz, electromechanical modes
INTER_AREA = (0.2, 1.0)  # Hz


# ---- linear realisations of the controllers -------------------------------------------------------------
@dataclass
class LinearController:
    """Periodic discrete realisation (lists over the P phases) on the wide-area state vector."""

    A: list[np.ndarray]
    B: list[np.ndarray]
    C: list[np.ndarray]
    D: list[np.ndarray]
    how: str                 # how it was obtained (for the log and docs)

    @property
    def period(self) -> int:
        return len(self.A)


def _from_step(step: Callable[[np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]], n_c: int, n_x: int,
               phases: int, how: str) -> LinearController:
    """Matrices of a linear step (x_c, x_seen, phase) -> (x_c', u), built column by column."""
    A, B, C, D = [], [], [], []
    for p in range(phases):
        cols_c = [step(e, np.zeros(n_x), p) for e in np.eye(n_c)] if n_c else []
        cols_x = [step(np.zeros(n_c), e, p) for e in np.eye(n_x)]
        n_u = cols_x[0][1].size
        A.append(np.column_stack([c[0] for c in cols_c]) if n_c else np.zeros((0, 0)))
        C.append(np.column_stack([c[1] for c in cols_c]) if n_c else np.zeros((n_u, 0)))
        B.append(np.column_stack([c[0] for c in cols_x]) if n_c else np.zeros((0, n_x)))
        D.append(np.column_stack([c[1] for c in cols_x]))
    return LinearController(A, B, C, D, how)


def _signal_row(spec: str, machines: list[str], n_x: int) -> np.ndarray:
    """A conventional damper's input ('Gi.omega - COI' or 'Ga.omega - Gb.omega') as a row on x."""
    a, b = (part.strip() for part in spec.split(" - ", 1))
    row = np.zeros(n_x)
    names = [f"{m}.omega" for m in machines]
    if a not in names or (b != "COI" and b not in names):
        raise ValueError(f"latency certification: damper input '{spec}' is not a difference of measured machine "
                         f"speeds ({', '.join(names)}) or a speed against the COI")
    row[names.index(a)] += 1.0
    if b != "COI":                           # the COI cancels in a difference of two speeds
        row[names.index(b)] -= 1.0
    return row


def _finite_difference(fn: Callable[[np.ndarray], np.ndarray], s0: np.ndarray, h: float = 1e-4) -> np.ndarray:
    cols = []
    for i in range(s0.size):
        e = np.zeros_like(s0)
        e[i] = h
        cols.append((np.asarray(fn(s0 + e)) - np.asarray(fn(s0 - e))) / (2 * h))
    return np.column_stack(cols)


def realise(ctrl, wa: WideAreaLinearModel, period: float, delay: int, alpha: float = 1.0) -> LinearController:
    """The linear realisation of ``ctrl`` at PMU period ``period`` when its frames are ``delay`` frames old
    (``alpha``: the supervisor's gain, which a controller that ``remembers_applied`` keeps in its memory)."""
    from wadc.control.acd import AdaptiveCriticWAC, TeacherLaw
    from wadc.control.lqr import LQGController
    from wadc.control.sb3_baseline import SB3Controller
    machines, n_f = wa.machines, sum(1 for o in wa.lm.outputs if o.endswith(".f"))
    n_x = len(machines) + 2 * n_f
    if isinstance(ctrl, (ConventionalWAC, MultiChannelWAC)):
        parts = ctrl.parts if isinstance(ctrl, MultiChannelWAC) else [ctrl]
        blocks = [(p.Ad, p.Bd[:, :1] @ _signal_row(p.design.input_signal, machines, n_x)[None],
                   p.Cd, p.Dd[:, :1] @ _signal_row(p.design.input_signal, machines, n_x)[None]) for p in parts]
        from scipy.linalg import block_diag
        A = block_diag(*[b[0] for b in blocks])
        B = np.vstack([b[1] for b in blocks])
        C = block_diag(*[b[2] for b in blocks])
        D = np.vstack([b[3] for b in blocks])
        return LinearController([A], [B], [C], [D], "lead-lag filters (Tustin), exact")
    if isinstance(ctrl, TeacherLaw):
        def law(x):
            x = np.asarray(x)
            return ctrl.law(x[:len(machines)], x[len(machines):], delay * period)
        D = _finite_difference(law, np.zeros(n_x), h=1e-6)   # linear below the limit: exact
        return LinearController([np.zeros((0, 0))], [np.zeros((0, n_x))], [np.zeros((D.shape[0], 0))], [D],
                                "proportional law, exact")
    if isinstance(ctrl, LQGController):
        return _lqg(ctrl, n_x, len(machines), delay, alpha)
    if isinstance(ctrl, AdaptiveCriticWAC):
        if ctrl.prior is not None:
            raise TypeError(f"cannot certify an adaptive critic with a prior ({type(ctrl.prior).__name__}): only "
                            "its correction has a realisation here; run it without the latency schedule")
        return _information_state_policy(
            n_x=ctrl.n_x, n_u=ctrl.n_u, taps=ctrl.config.u_taps, phases=ctrl.config.decide_every,
            scale=ctrl.x_scale, u_max=ctrl.config.u_max, age=delay * period,
            policy=lambda s: ctrl.policy(s)[0], with_age=True,
            how=f"action network{' and its prediction to the present' if ctrl.config.predict else ''} linearised "
                f"at rest by finite differences (frame age {delay * period:.3f} s), "
                f"decisions every {ctrl.config.decide_every} frames held")
    if isinstance(ctrl, SB3Controller):
        return _information_state_policy(
            n_x=ctrl._scaler.n_x, n_u=len(ctrl.channels), taps=0, phases=1, scale=ctrl._scaler.x_scale,
            u_max=ctrl.u_max, age=delay * period, policy=ctrl.policy,
            with_age=ctrl.config.get("frame_age", False),
            how="PPO policy linearised at rest by finite differences")
    raise TypeError(f"latency certification: no linear realisation for {type(ctrl).__name__} "
                    f"(known: lead-lag dampers, teacher law, LQG, adaptive critic, SB3 policy)")


def _information_state_policy(n_x, n_u, taps, phases, scale, u_max, age, policy, with_age, how) -> LinearController:
    """u = u_max pi(s), s = [x_k, x_prev, u_{k-1..k-taps}(, age)] (x scaled), decided every ``phases`` frames.

    Controller state: [x_prev (scaled), u taps (scaled)]; without taps the held output is the state too."""
    from wadc.control.acd import AGE_SCALE
    n_s = 2 * n_x + taps * n_u + (1 if with_age else 0)
    s0 = np.zeros(n_s)
    if with_age:
        s0[-1] = min(age / AGE_SCALE, 5.0)
    G = _finite_difference(policy, s0)               # d u_s / d s at rest (the frame age is an operating input)
    Gx, Gp, Gu = G[:, :n_x], G[:, n_x:2 * n_x], G[:, 2 * n_x:2 * n_x + taps * n_u]
    hold = taps == 0 and phases > 1
    n_c = n_x + max(taps, 1 if hold else 0) * n_u

    def step(xc, xr, p):
        xp, ut = xc[:n_x], xc[n_x:]
        if p:                                        # between decisions: hold (state unchanged)
            return xc.copy(), u_max * ut[:n_u]
        xs = scale * xr
        us = Gx @ xs + Gp @ xp + (Gu @ ut if taps else 0.0)
        if taps:
            nut = np.concatenate([us, ut[:(taps - 1) * n_u]])
        else:
            nut = us if hold else ut
        return np.concatenate([xs, nut]), u_max * us
    return _from_step(step, n_c, n_x, phases, how)


def _lqg(ctrl, n_x: int, n_m: int, delay: int, alpha: float = 1.0) -> LinearController:
    """The LQG as it runs (``LQGController.act``): filter on the newest frame, predicted over the delay with
    the inputs the plant got, alpha times its past outputs. State [z(m-1 | m-1), applied u_{k-1} ...
    u_{k-delay-1}]."""
    d = ctrl.design
    r, nu = d.Ad.shape[0], d.Bd.shape[1]
    ny = d.Cy.shape[0]

    def predict(z, us):
        for u in us:
            z = d.Ad @ z + d.Bd @ u
        return z

    def step(xc, xr, p):
        zf, ub = xc[:r], xc[r:].reshape(delay + 1, nu)
        y = np.asarray(xr)[:ny]                      # x_G, then the farm's frequency against the COI
        z = predict(zf, [ub[delay]])
        zf = z + d.M @ (y - d.Cy @ z)
        u = -d.K @ predict(zf, ub[:delay][::-1])
        return np.concatenate([zf, np.vstack([alpha * u, ub[:-1]]).ravel()]), u
    return _from_step(step, r + nu * (delay + 1), n_x, 1, "LQG filter and predictor on the applied inputs, exact")


# ---- the closed loop with delay ------------------------------------------------------------------------------
@dataclass
class PlantModel:
    """The plant seen at the PMU rate: ZOH of the wide-area linear model, and the rows that build the frame
    vector y = [x_G, per farm (f - COI), per farm V] and from it the wide-area state x."""

    Ad: np.ndarray
    Bd: np.ndarray
    Cy: np.ndarray
    n_m: int
    n_f: int
    v0: np.ndarray
    T: float
    channels: list[str]
    rotor: np.ndarray         # mask of the rotor angle and speed states

    @classmethod
    def build(cls, wa: WideAreaLinearModel, period: float, channels: list[str]) -> "PlantModel":
        from wadc.control.lqr import _zoh
        lm = wa.lm
        farms = [o[:-2] for o in lm.outputs if o.endswith(".f")]
        vrows = [o for o in lm.outputs if o.startswith("bus") and o.endswith(".v")]
        if len(vrows) != len(farms):
            raise ValueError("latency certification: the wide-area linear model lacks the farms' bus voltages "
                             "(pod.linearize_wide_area adds them)")
        rows = [wa.signal_row(f"{m}.omega - COI") for m in wa.machines]
        rows += [wa.signal_row(f"{f}.f - COI") for f in farms]
        rows += [lm.C[lm.outputs.index(v)] for v in vrows]
        B = lm.B[:, [wa.input_index(c) for c in channels]]
        Ad, Bd = _zoh(lm.A, B, period)
        rotor = np.array([n.endswith((".omega", ".delta")) and n.split(".")[0] in wa.machines for n in lm.states])
        return cls(Ad, Bd, np.array(rows), len(wa.machines), len(farms), np.asarray(wa.v0, dtype=float),
                   period, list(channels), rotor)

    def seen(self) -> tuple[np.ndarray, np.ndarray]:
        """(E0, E1): x_seen = E0 y_{k-d} + E1 y_{k-d-1} (Edot/E from two successive frames)."""
        nm, nf = self.n_m, self.n_f
        ny, nx = nm + 2 * nf, nm + 2 * nf
        E0, E1 = np.zeros((nx, ny)), np.zeros((nx, ny))
        E0[:nm, :nm] = np.eye(nm)
        for j in range(nf):
            E0[nm + 2 * j, nm + j] = 1.0
            E0[nm + 2 * j + 1, nm + nf + j] = 1.0 / (self.T * self.v0[j])
            E1[nm + 2 * j + 1, nm + nf + j] = -1.0 / (self.T * self.v0[j])
        return E0, E1


def closed_loop(plant: PlantModel, lc: LinearController, delay: int, alpha: float) -> np.ndarray:
    """One period (P frames) of plant + measurement delay + controller, as a matrix on
    [x_plant, y_{k-1} .. y_{k-delay-1}, x_c]."""
    n = plant.Ad.shape[0]
    ny = plant.Cy.shape[0]
    nb = ny * (delay + 1)
    E0, E1 = plant.seen()
    Phi = None
    for p in range(lc.period):
        Ac, Bc, Cc, Dc = lc.A[p], lc.B[p], lc.C[p], lc.D[p]
        nc = Ac.shape[0]
        N = n + nb + nc
        # y_{k-d} and y_{k-d-1} as rows on the loop state
        Gd = np.zeros((ny, N))
        if delay == 0:
            Gd[:, :n] = plant.Cy
        else:
            Gd[:, n + ny * (delay - 1):n + ny * delay] = np.eye(ny)
        Gd1 = np.zeros((ny, N))
        Gd1[:, n + ny * delay:n + ny * (delay + 1)] = np.eye(ny)
        H = E0 @ Gd + E1 @ Gd1                       # x_seen on the loop state
        U = Dc @ H
        U[:, n + nb:] += Cc
        M = np.zeros((N, N))
        M[:n, :n] = plant.Ad
        M[:n] += alpha * plant.Bd @ U
        M[n:n + ny, :n] = plant.Cy                   # the new frame enters the buffer
        if delay:
            M[n + ny:n + nb, n:n + nb - ny] = np.eye(nb - ny)
        M[n + nb:] = Bc @ H
        M[n + nb:, n + nb:] += Ac
        Phi = M if Phi is None else M @ Phi
    return Phi


@dataclass
class LoopModes:
    zeta_rotor: float         # least damped electromechanical (rotor) mode of 0.2-2 Hz
    zeta_inter_area: float    # least damped rotor mode of 0.2-1 Hz (none there: of 0.2-2 Hz; none at all: 1)
    inter_area: complex       # its eigenvalue (1/s)
    zeta_other: float         # least damped other mode of 0.2-2 Hz (drive train, controller states)
    radius: float             # largest |z| (the angle-reference mode excluded)


def _zeta(c: complex) -> float:
    return float(-c.real / abs(c))


def loop_modes(Phi: np.ndarray, T: float, rotor: np.ndarray) -> LoopModes:
    """Modes of a discrete loop matrix over T; ``rotor`` marks the plant's rotor angle/speed states among the
    plant states (the first ``rotor.size`` of the loop state). A mode is electromechanical when, of its
    participation in the plant's states, at least 0.2 is in rotor angles and speeds (as
    ``analysis.linear.electromechanical_modes``), so delay and controller states do not dilute it."""
    from scipy.linalg import eig
    z, VL, V = eig(Phi, left=True, right=True)      # left vectors directly: the delay chains are defective at z = 0
    nz = np.abs(z) > 1e-9                            # pure delays have no continuous counterpart
    s = np.full(z.shape, complex(-1e9, 0.0))
    s[nz] = np.log(z[nz].astype(complex)) / T
    keep = nz & (np.abs(s) > 1e-4)                   # the angle-reference mode (z = 1) is no oscillation
    radius = float(np.max(np.abs(z[keep])))
    band = keep & (s.imag > 2 * math.pi * BAND[0]) & (s.imag < 2 * math.pi * BAND[1])
    ia_c, rot, oth = complex(-1.0, 0.0), 1.0, 1.0
    if band.any():
        n = rotor.size
        for k in np.flatnonzero(band):
            p = np.abs(V[:n, k] * VL[:n, k].conj())
            mech = float(p[rotor].sum() / p.sum()) if p.sum() > 0 else 0.0
            zk = _zeta(s[k])
            if mech >= 0.2:
                rot = min(rot, zk)
                if s[k].imag < 2 * math.pi * INTER_AREA[1] and zk <= _zeta(ia_c):
                    ia_c = complex(s[k])
            else:
                oth = min(oth, zk)
    # no rotor mode left below 1 Hz (the feedback made it real poles, or moved it up): the inter-area mode is
    # then judged by the least damped rotor mode of the band, so a mode pushed out of 0.2-1 Hz is not "damped"
    zia = _zeta(ia_c) if ia_c != complex(-1.0, 0.0) else rot
    return LoopModes(rot, zia, ia_c, oth, radius)


# ---- the schedule ------------------------------------------------------------------------------------------------
@dataclass
class Certificate:
    delay: int                # frames
    alpha: float
    modes: LoopModes | None   # at alpha (None when alpha = 0: local control alone)
    reason: str


@dataclass
class LatencySchedule:
    """alpha(frame age) for one controller, certified on the linear plant (see the module docstring).

    Delays not computed yet are certified on first use and cached (a few eigenvalue problems each)."""

    controller: object
    plant: PlantModel
    wa: WideAreaLinearModel
    local: LoopModes                          # PSS alone (alpha = 0)
    max_delay: int = 60                       # frames (1 s at 60/s): beyond, nothing is certified
    label: str = ""
    certificates: dict[int, Certificate] = field(default_factory=dict)
    how: str = ""

    @property
    def T(self) -> float:
        return self.plant.T

    @property
    def local_decay(self) -> float:
        """Decay rate (1/s) of the squared speeds' envelope under local control alone: 2 sigma of the
        inter-area mode of PSS alone (the harm detector's yardstick)."""
        return float(-2.0 * self.local.inter_area.real)

    def delay_of(self, age: float) -> int:
        return max(0, int(math.ceil(age / self.T - 1e-6)))

    def __getstate__(self):
        # shipped to workers without the controller (which need not pickle): they use the certificates made
        # here, and between two certified delays the smaller gain of the two (:meth:`certify`)
        state = dict(self.__dict__)
        state["controller"] = None
        return state

    def certify(self, delay: int) -> Certificate:
        # the supervisor asks every frame: a certificate already made, or the smaller of its neighbours', is
        # looked up without the thread limit of a new certification (threadpoolctl reads the process's libraries
        # each time it is entered: 3 ms, more than the frame's simulation)
        if delay in self.certificates:
            return self.certificates[delay]
        if self.controller is None:
            lo = [d for d in self.certificates if d < delay]
            hi = [d for d in self.certificates if d > delay]
            if not lo or not hi:
                return Certificate(delay, 0.0, None, "outside the certified delays")
            a, b = self.certificates[max(lo)], self.certificates[min(hi)]
            return min(a, b, key=lambda c: c.alpha)
        return self._certify_new(delay)

    @_one_blas_thread
    def _certify_new(self, delay: int) -> Certificate:
        if delay > self.max_delay:
            cert = Certificate(delay, 0.0, None, f"beyond the {self.max_delay * self.T:.2f} s analysed")
            self.certificates[delay] = cert
            return cert
        lc = realise(self.controller, self.wa, self.T, delay)
        self.how = lc.how
        per_gain = getattr(self.controller, "remembers_applied", False)     # its memory holds alpha u
        cache: dict[float, tuple[bool, LoopModes, str]] = {}

        loc = self.local

        def ok(a):
            if a not in cache:
                la = realise(self.controller, self.wa, self.T, delay, a) if per_gain and a != 1.0 else lc
                m = loop_modes(closed_loop(self.plant, la, delay, a), self.T * la.period, self.plant.rotor)
                why = ""
                if m.radius >= 1.0:
                    why = f"unstable (|z| = {m.radius:.4f})"
                elif m.zeta_inter_area < max(ZETA_MIN, loc.zeta_inter_area) - TOL:
                    why = f"inter-area zeta {m.zeta_inter_area:.3f} < {max(ZETA_MIN, loc.zeta_inter_area):.3f}"
                elif m.zeta_rotor < loc.zeta_rotor - TOL:
                    why = f"an electromechanical mode at zeta {m.zeta_rotor:.3f} < PSS alone's {loc.zeta_rotor:.3f}"
                elif m.zeta_other < min(ZETA_OTHER, loc.zeta_other) - TOL:
                    why = (f"another 0.2-2 Hz mode (drive train, controller) at zeta {m.zeta_other:.3f} < "
                           f"{min(ZETA_OTHER, loc.zeta_other):.3f}")
                cache[a] = (not why, m, why)
            return cache[a]
        passing = []
        for a in ALPHAS:                             # every smaller gain must pass too: the supervisor ramps
            if not ok(a)[0]:
                break
            passing.append(a)
        if not passing:
            cert = Certificate(delay, 0.0, None, ok(ALPHAS[0])[2])
        else:
            best = max(passing, key=lambda a: (round(cache[a][1].zeta_inter_area, 4), a))
            m = cache[best][1]
            need = loc.zeta_inter_area + ZETA_GAIN
            if m.zeta_inter_area < need:
                cert = Certificate(delay, 0.0, None,
                                   f"the best certified gain (x{best:.2f}) gives inter-area zeta {m.zeta_inter_area:.3f}, "
                                   f"less than {ZETA_GAIN:g} above PSS alone's {loc.zeta_inter_area:.3f}")
            else:
                cert = Certificate(delay, best, m, "certified" if best == 1.0 and passing[-1] == 1.0 else
                                   ("most inter-area damping of the certified gains" if passing[-1] == 1.0 else
                                    f"above x{passing[-1]:.2f}: {ok(ALPHAS[len(passing)])[2]}"))
        self.certificates[delay] = cert
        return cert

    def alpha(self, age: float) -> float:
        return self.certify(self.delay_of(age)).alpha

    def certified_range(self) -> float:
        """Largest frame age (s) up to which every delay certified so far has alpha > 0 (:data:`GRID` is
        certified when the schedule is built); -1 when not even zero delay is."""
        last = -1
        for d in sorted(self.certificates):
            if self.certificates[d].alpha <= 0:
                break
            last = d
        return last * self.T if last >= 0 else -1.0

    def describe(self, delays=(0, 3, 9, 18, 30)) -> str:
        lo = self.local
        lines = [f"latency schedule {self.label}: PSS alone inter-area zeta {lo.zeta_inter_area:.3f}, "
                 f"electromechanical {lo.zeta_rotor:.3f}, other 0.2-2 Hz {lo.zeta_other:.3f}"]
        for d in delays:
            c = self.certify(d)
            m = c.modes
            lines.append(f"  {d * self.T * 1e3:5.0f} ms: alpha {c.alpha:.2f}" +
                         (f"  inter-area zeta {m.zeta_inter_area:.3f}, electromech. {m.zeta_rotor:.3f}, other {m.zeta_other:.3f}"
                          if m else "") +
                         f"  ({c.reason})")
        return "\n".join(lines)


@_one_blas_thread
def latency_schedule(controller, wa: WideAreaLinearModel, period: float, label: str = "",
                     delays=None) -> LatencySchedule:
    """Certify ``controller`` (fresh, at rest) on the wide-area linear model ``wa``; ``delays`` (frames,
    default: every frame up to :data:`FINE_UNTIL`, then every 50 ms up to 0.6 s, :data:`GRID`) are computed
    now, others on first use."""
    if delays is None:
        fine = range(int(math.floor(FINE_UNTIL / period + 1e-6)) + 1)
        delays = sorted(set(fine) | {int(round(g / period)) for g in GRID})
    plant = PlantModel.build(wa, period, list(controller.channels))
    local = loop_modes(plant.Ad, period, plant.rotor)
    sched = LatencySchedule(controller, plant, wa, local, label=label)
    for d in delays:
        sched.certify(int(d))
    return sched
