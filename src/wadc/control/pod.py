"""The conventional wide-area damper (the paper's "Conv. WAC", its ref. [3]): a lead-lag power oscillation
damper designed by the residue method (shared/reference/adaptive_critic.md, last sections).

    K(s) = K_w  sT_w/(1 + sT_w)  [(1 + sT_1)/(1 + sT_2)]^m,     u = K(s) y   (y a wide-area signal)

For the target mode lambda_i = sigma_i + j omega_i with residue R_i of the open-loop transfer function
from u to y, the closed-loop shift is d_lambda = R_i K(lambda_i). The compensation phi = 180 deg -
arg(R_i K_washout(j omega_i)) turns it straight to the left; split over m stages:
alpha = T_2/T_1 = (1 - sin(phi/m))/(1 + sin(phi/m)), T_1 = 1/(omega_i sqrt(alpha)). The gain starts from
the residue estimate |d_sigma| / |R_i H(j omega_i)| and is refined on the closed-loop eigenvalues of the
linearised system until the mode reaches the target damping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wadc.analysis.linear import LinearModel, _output_fn, electromechanical_modes, linearize, modes_of
from wadc.measurements.pmu import WideAreaState


@dataclass
class PODDesign:
    input_signal: str          # e.g. "G1.omega - G3.omega"
    actuator: str              # e.g. "WF.dp_wac"
    mode: complex              # open-loop target mode
    residue: complex
    phi_deg: float             # total compensation
    stages: int
    alpha: float
    T1: float
    T2: float
    Tw: float
    K: float
    damping_open: float
    damping_target: float
    damping_closed: float
    mode_closed: complex

    def transfer(self, s: complex, K: float | None = None) -> complex:
        K = self.K if K is None else K
        return K * (s * self.Tw / (1 + s * self.Tw)) * ((1 + s * self.T1) / (1 + s * self.T2)) ** self.stages

    def state_space(self, K: float | None = None):
        """(Ac, Bc, Cc, Dc) of K(s): washout then m lead-lags, realised in series."""
        K = self.K if K is None else K
        A = [[-1.0 / self.Tw]]
        B = [[1.0]]
        C = [[-1.0 / self.Tw]]
        D = [[1.0]]           # washout sTw/(1+sTw) = 1 - (1/Tw)/(s + 1/Tw)
        A, B, C, D = (np.array(M, dtype=float) for M in (A, B, C, D))
        for _ in range(self.stages):
            a = np.array([[-1.0 / self.T2]])
            b = np.array([[1.0]])
            c = np.array([[(1.0 - self.T1 / self.T2) / self.T2]])
            d = np.array([[self.T1 / self.T2]])
            # series connection: (A,B,C,D) then (a,b,c,d)
            A = np.block([[A, np.zeros((A.shape[0], 1))], [b @ C, a]])
            B = np.vstack([B, b @ D])
            C = np.hstack([d @ C, c])
            D = d @ D
        return A, B, K * C, K * D

    def describe(self) -> str:
        return "\n".join([
            f"conventional WAC (residue design): {self.input_signal} -> {self.actuator}",
            f"  target mode       {self.mode.real:+.4f} {self.mode.imag:+.4f}j  "
            f"({abs(self.mode.imag) / (2 * math.pi):.3f} Hz, zeta {self.damping_open:.4f})",
            f"  residue           |R| = {abs(self.residue):.4g}, arg R = {math.degrees(np.angle(self.residue)):.1f} deg",
            f"  compensation      phi = {self.phi_deg:.1f} deg over m = {self.stages} stages, alpha = {self.alpha:.4f}",
            f"  time constants    Tw = {self.Tw:g} s, T1 = {self.T1:.4f} s, T2 = {self.T2:.4f} s",
            f"  gain              K = {self.K:.4g}",
            f"  closed loop       {self.mode_closed.real:+.4f} {self.mode_closed.imag:+.4f}j  "
            f"(zeta {self.damping_closed:.4f}, target {self.damping_target:.4f})",
        ])


def _closed_loop_mode(lm: LinearModel, design: PODDesign, K: float, near: complex) -> complex:
    Ac, Bc, Cc, Dc = design.state_space(K)
    A, B, C = lm.A, lm.B[:, :1], lm.C[:1]
    if abs(lm.D[0, 0]) > 1e-9:
        raise ValueError("the signal responds instantly to the actuator (D != 0); choose another signal")
    Acl = np.block([[A + B @ Dc @ C, B @ Cc], [Bc @ C, Ac]])
    lam = np.linalg.eigvals(Acl)
    return complex(lam[np.argmin(np.abs(lam - near))])


def design_pod(system, actuator: str = "WF.dp_wac", signal: str = "G1.omega - G3.omega",
               target_damping: float = 0.15, stages: int = 2, Tw: float = 10.0) -> PODDesign:
    """Residue design of the conventional damper for the inter-area mode of ``system``."""
    lm = linearize(system, inputs=[actuator], outputs=[signal])
    modes = electromechanical_modes(lm.modes(), fmin=0.2, fmax=1.0)
    if not modes:
        raise ValueError("no inter-area mode between 0.2 and 1 Hz to design for")
    mode = min(modes, key=lambda m: m.frequency_hz).eigenvalue
    res = dict(lm.residues())
    lam = min(res, key=lambda k: abs(k - mode))
    R = res[lam]
    w = abs(lam.imag)
    wash = (1j * w * Tw) / (1 + 1j * w * Tw)
    phi = math.pi - np.angle(R * wash)
    phi = (phi + math.pi) % (2 * math.pi) - math.pi        # into (-180, 180]
    per = phi / stages
    if abs(per) > math.radians(70):
        raise ValueError(f"compensation {math.degrees(phi):.0f} deg needs more than {stages} stages")
    alpha = (1 - math.sin(per)) / (1 + math.sin(per))
    T1 = 1.0 / (w * math.sqrt(alpha))
    T2 = alpha * T1
    zeta0 = -lam.real / abs(lam)
    sigma_t = -target_damping * w / math.sqrt(1 - target_damping ** 2)
    d = PODDesign(signal, actuator, lam, R, math.degrees(phi), stages, alpha, T1, T2, Tw, 1.0, zeta0,
                  target_damping, zeta0, lam)
    K0 = abs(sigma_t - lam.real) / abs(R * d.transfer(1j * w, 1.0))

    def zeta(K):
        m = _track(lm, d, K, lam)
        return -m.real / abs(m)

    def _track(lm_, d_, K, start):
        m = start
        for frac in np.linspace(0, 1, 9)[1:]:
            m = _closed_loop_mode(lm_, d_, K * frac, m)
        return m

    lo, hi = 0.0, K0
    while zeta(hi) < target_damping and hi < 1e4 * K0:
        lo, hi = hi, hi * 2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if zeta(mid) < target_damping:
            lo = mid
        else:
            hi = mid
    d.K = hi
    d.mode_closed = _track(lm, d, hi, lam)
    d.damping_closed = -d.mode_closed.real / abs(d.mode_closed)
    return d


class ConventionalWAC:
    """Runs a :class:`PODDesign` at the PMU rate on measured signals (Tustin discretisation).

    The output saturates at ``u_max`` (the actuator limit every wide-area controller gets), so a large
    swing drives the damper to its limit instead of past the supervisor's out-of-range refusal. The filter
    keeps the measurement clock: a lost frame still advances it one period, on the last input received."""

    def __init__(self, design: PODDesign, period: float, u_max: float = 0.1):
        self.design = design
        self.channels = [design.actuator]
        self.period = period
        self.u_max = u_max
        Ac, Bc, Cc, Dc = design.state_space()
        from scipy.signal import cont2discrete    # here: scipy.signal pulls in stats and optimize
        self.Ad, self.Bd, self.Cd, self.Dd, _ = cont2discrete((Ac, Bc, Cc, Dc), period, method="bilinear")
        self._signal = signal_reader(design.input_signal)
        self.reset()

    def reset(self) -> None:
        self.xc = np.zeros(self.Ad.shape[0])
        self._y_last = 0.0
        self._last = None

    def act(self, state: WideAreaState) -> np.ndarray:
        y = self._signal(state)
        if self._last == state.timestamp:          # no new frame: hold the output
            return self._u
        if self._last is not None:
            missed = int(round((state.timestamp - self._last) / self.period)) - 1
            for _ in range(max(missed, 0)):       # frames lost in between: the clock runs on, input held
                self.xc = self.Ad @ self.xc + self.Bd[:, 0] * self._y_last
        self._last, self._y_last = state.timestamp, y
        u = float((self.Cd @ self.xc + self.Dd[:, 0] * y)[0])
        self.xc = self.Ad @ self.xc + self.Bd[:, 0] * y
        self._u = np.array([min(max(u, -self.u_max), self.u_max)])
        return self._u


# -- signals from PMU frames --------------------------------------------------------------------------------

def signal_reader(spec: str):
    """A function WideAreaState -> value for a wide-area signal ``"A - B"`` of two PMU channels, or
    ``"Gi.omega - COI"`` (machine speed against the centre of inertia, the x_G of the measurement layer)."""
    if " - " not in spec:
        raise ValueError(f"wide-area signal '{spec}': expected 'A - B' (two PMU channels, or a speed - COI)")
    a, b = (part.strip() for part in spec.split(" - ", 1))
    if b == "COI":
        index: list[int] = []

        def against_coi(state: WideAreaState) -> float:
            if not index:        # machine speeds are the first channels of a frame, in x_G's order
                speeds = list(state.raw)[:state.x_G.size]
                if a not in speeds:
                    raise KeyError(f"wide-area signal '{spec}': '{a}' is not a measured machine speed "
                                   f"({', '.join(speeds)})")
                index.append(speeds.index(a))
            return float(state.x_G[index[0]])
        return against_coi
    return lambda state: float(state.raw[a] - state.raw[b])


# -- the conventional damper on all six channels ------------------------------------------------------------

WAC_CHANNELS = ["G1.exc.vaux", "G2.exc.vaux", "G3.exc.vaux", "G4.exc.vaux", "WF.dp_wac", "WF.dq_wac"]
# each exciter sees its own machine's speed against the COI (what its PSS would see, wide-area referenced);
# the farm's P and Q see the inter-area speed difference, as the paper's single-channel damper
WAC_SIGNALS = ["G1.omega - COI", "G2.omega - COI", "G3.omega - COI", "G4.omega - COI",
               "G1.omega - G3.omega", "G1.omega - G3.omega"]


@dataclass
class WideAreaLinearModel:
    """The linearised plant seen from the wide-area level: the six actuators in, PMU speeds out."""

    lm: LinearModel                 # inputs: the actuators; outputs: machine speeds, farm frequencies, farm bus voltages
    machines: list[str]
    inertia: np.ndarray             # 2 H S per machine (MW s), the COI weights of the PMU layer
    v0: np.ndarray = field(default_factory=lambda: np.zeros(0))   # farm bus voltages at the operating point (pu)

    def signal_row(self, spec: str) -> np.ndarray:
        """C row of a wide-area signal (same grammar as :func:`signal_reader`) on the plant's states."""
        C, names = self.lm.C, self.lm.outputs
        a, b = (part.strip() for part in spec.split(" - ", 1))
        if a not in names:
            raise KeyError(f"wide-area signal '{spec}': '{a}' is not a linearised output ({', '.join(names)})")
        if b == "COI":
            speeds = C[[names.index(f"{m}.omega") for m in self.machines]]
            return C[names.index(a)] - self.inertia @ speeds / self.inertia.sum()
        if b not in names:
            raise KeyError(f"wide-area signal '{spec}': '{b}' is not a linearised output ({', '.join(names)})")
        return C[names.index(a)] - C[names.index(b)]

    def input_index(self, channel: str) -> int:
        if channel not in self.lm.inputs:
            raise KeyError(f"actuator '{channel}' is not an input of the linear model ({', '.join(self.lm.inputs)})")
        return self.lm.inputs.index(channel)


def linearize_wide_area(system, channels: list[str] = tuple(WAC_CHANNELS)) -> WideAreaLinearModel:
    """Linearise ``system`` once with the wide-area actuators as inputs and the PMU speeds as outputs."""
    machines = [i.name for i in system.instances if i.model.role == "machine"]
    inertia = np.array([i.values["H"] * 2 * g.mva_base for i in system.instances if i.model.role == "machine"
                        for g in system.case.generator if g.id == i.name])
    speeds = [f"{m}.omega" for m in machines] + [f"{f.id}.f" for f in system.case.wind_farm]
    # the farm's terminal voltage: the PMU layer's Edot/E (latency certification, control/certify.py)
    volts = [f"bus{f.bus}.v" for f in system.case.wind_farm]
    lm = linearize(system, inputs=list(channels), outputs=speeds + volts)
    if np.any(np.abs(lm.D) > 1e-9):
        raise ValueError("a PMU speed or voltage responds instantly to an actuator (D != 0): not a damping design "
                         "problem")
    v0 = np.array([_output_fn(system, v)(system.z0(), system.w0) for v in volts])
    return WideAreaLinearModel(lm, machines, inertia, v0)


def _inter_area_mode(A: np.ndarray, states: list[str]) -> complex:
    modes = electromechanical_modes(modes_of(A, states), fmin=0.2, fmax=1.0)
    if not modes:
        raise ValueError("no inter-area mode between 0.2 and 1 Hz to design for")
    return min(modes, key=lambda m: m.frequency_hz).eigenvalue


def _zeta(lam: complex) -> float:
    return -lam.real / abs(lam)


@dataclass
class MultiChannelPOD:
    """Sequentially designed lead-lag dampers, one per actuator (each a :class:`PODDesign`)."""

    channels: list[PODDesign]       # in design order
    mode_open: complex
    mode_closed: complex
    damping_target: float
    shares: dict[str, float]        # fraction of the damping increase asked of each channel
    min_damping_other: float        # worst damping of the other closed-loop modes (stability margin)

    def describe(self) -> str:
        lines = [f"multi-channel conventional WAC (sequential residue design, {len(self.channels)} channels):",
                 f"  inter-area mode  {self.mode_open.real:+.4f} {self.mode_open.imag:+.4f}j (zeta {_zeta(self.mode_open):.4f})"
                 f" -> {self.mode_closed.real:+.4f} {self.mode_closed.imag:+.4f}j (zeta {_zeta(self.mode_closed):.4f},"
                 f" target {self.damping_target:.4f}); worst other mode zeta {self.min_damping_other:.4f}"]
        for d in self.channels:
            lines.append(f"  {d.actuator:12s} <- {d.input_signal:20s} share {self.shares[d.actuator]:.2f}  "
                         f"|R| {abs(d.residue):.3g}  phi {d.phi_deg:+6.1f} deg  T1 {d.T1:.4f}  T2 {d.T2:.4f}  "
                         f"K {d.K:+.4g}  -> zeta {d.damping_closed:.4f}")
        return "\n".join(lines)


def _closed_loop(A: np.ndarray, B: np.ndarray, rows: list[np.ndarray], blocks: list[tuple[int, PODDesign, float]]):
    """A of the plant with dampers closed: u_k = K_k(s) y_k, y_k = rows[k] x; blocks (input, design, gain)."""
    n = A.shape[0]
    parts = [d.state_space(K) for _, d, K in blocks]
    m = sum(p[0].shape[0] for p in parts)
    Acl = np.zeros((n + m, n + m))
    Acl[:n, :n] = A
    at = n
    for (k, _, _), (Ac, Bc, Cc, Dc), row in zip(blocks, parts, [rows[b[0]] for b in blocks]):
        nc = Ac.shape[0]
        b = B[:, k]
        Acl[:n, :n] += Dc[0, 0] * np.outer(b, row)
        Acl[:n, at:at + nc] = np.outer(b, Cc[0])
        Acl[at:at + nc, :n] = np.outer(Bc[:, 0], row)
        Acl[at:at + nc, at:at + nc] = Ac
        at += nc
    return Acl


def _track(A, B, rows, fixed, k, design, K, start, steps=8) -> complex:
    """Follow the mode starting at ``start`` while channel k's gain goes from 0 to K."""
    lam = start
    for frac in np.linspace(0.0, 1.0, steps + 1)[1:]:
        ev = np.linalg.eigvals(_closed_loop(A, B, rows, fixed + [(k, design, K * frac)]))
        lam = complex(ev[np.argmin(np.abs(ev - lam))])
    return lam


def design_multichannel_pod(system=None, target_damping: float = 0.25, stages: int = 2, Tw: float = 10.0,
                            channels: list[str] = tuple(WAC_CHANNELS), signals: list[str] = tuple(WAC_SIGNALS),
                            model: WideAreaLinearModel | None = None, max_gain: float = 200.0) -> MultiChannelPOD:
    """Residue design of one lead-lag damper per actuator, channel after channel on the linear model with
    the channels already designed closed, so that their interaction is accounted for.

    The increase of inter-area damping (open loop to ``target_damping``) is shared in proportion to
    |R_k|^2, the open-loop residues from each actuator to its own signal: for a given shift, that
    minimises the sum of squared gains (the effort). Channels are designed in order of decreasing |R_k|.
    Each channel's sign is chosen so that its compensation stays within +-90 deg; its gain is found by
    bisection on the tracked closed-loop mode, at most ``max_gain`` (pu/pu).
    """
    wa = model or linearize_wide_area(system, channels)
    lm = wa.lm
    if len(signals) != len(channels):
        raise ValueError(f"{len(channels)} actuators but {len(signals)} input signals")
    A = lm.A
    B = lm.B[:, [wa.input_index(c) for c in channels]]
    rows = [wa.signal_row(s) for s in signals]
    lam0 = _inter_area_mode(A, lm.states)
    if _zeta(lam0) >= target_damping:
        raise ValueError(f"the inter-area mode is already damped to {_zeta(lam0):.3f} >= target {target_damping}")

    def residue(Acl, lam, k):
        ev, V = np.linalg.eig(Acl)
        i = int(np.argmin(np.abs(ev - lam)))
        W = np.linalg.inv(V)
        n_extra = Acl.shape[0] - A.shape[0]
        c = np.concatenate([rows[k], np.zeros(n_extra)])
        b = np.concatenate([B[:, k], np.zeros(n_extra)])
        return complex(ev[i]), complex((c @ V[:, i]) * (W[i] @ b))

    R_open = np.array([residue(A, lam0, k)[1] for k in range(len(channels))])
    weight = np.abs(R_open) ** 2
    shares = weight / weight.sum()
    order = list(np.argsort(-np.abs(R_open)))
    fixed: list[tuple[int, PODDesign, float]] = []
    designs: list[PODDesign] = []
    lam, done = lam0, 0.0
    for k in order:
        done += shares[k]
        zeta_k = _zeta(lam0) + done * (target_damping - _zeta(lam0))
        Acl = _closed_loop(A, B, rows, fixed)
        lam, R = residue(Acl, lam, k)
        w = abs(lam.imag)
        wash = (1j * w * Tw) / (1 + 1j * w * Tw)
        phi = math.pi - np.angle(R * wash)
        phi = (phi + math.pi) % (2 * math.pi) - math.pi
        sign = 1.0
        if abs(phi) > math.pi / 2:       # a negative gain needs less phase: phi - 180 deg
            sign = -1.0
            phi = phi - math.copysign(math.pi, phi)
        per = phi / stages
        alpha = (1 - math.sin(per)) / (1 + math.sin(per))
        T1 = 1.0 / (w * math.sqrt(alpha))
        d = PODDesign(signals[k], channels[k], lam, R, math.degrees(phi), stages, alpha, T1, alpha * T1, Tw,
                      0.0, _zeta(lam), zeta_k, _zeta(lam), lam)

        def zeta_at(K):
            return _zeta(_track(A, B, rows, fixed, k, d, sign * K, lam))

        if zeta_at(max_gain) < zeta_k:           # the channel cannot give its share: take the most it gives
            K = max_gain
        else:
            lo, hi = 0.0, max_gain
            for _ in range(24):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if zeta_at(mid) < zeta_k else (lo, mid)
            K = hi
        d.K = sign * K
        d.mode_closed = _track(A, B, rows, fixed, k, d, d.K, lam)
        d.damping_closed = _zeta(d.mode_closed)
        fixed.append((k, d, d.K))
        designs.append(d)
        lam = d.mode_closed
    ev = np.linalg.eigvals(_closed_loop(A, B, rows, fixed))
    others = [e for e in ev if abs(e - lam) > 1e-6 and abs(e - np.conj(lam)) > 1e-6 and abs(e) > 1e-6]
    worst = min(_zeta(complex(e)) for e in others)
    return MultiChannelPOD(designs, lam0, lam, target_damping,
                           {channels[k]: float(shares[k]) for k in range(len(channels))}, worst)


class MultiChannelWAC:
    """A :class:`MultiChannelPOD` at the PMU rate: one :class:`ConventionalWAC` filter per actuator."""

    def __init__(self, design: MultiChannelPOD, period: float, u_max: float = 0.1):
        self.design = design
        parts = sorted(design.channels, key=lambda d: WAC_CHANNELS.index(d.actuator)
                       if d.actuator in WAC_CHANNELS else len(WAC_CHANNELS))
        self.parts = [ConventionalWAC(d, period, u_max) for d in parts]
        self.channels = [d.actuator for d in parts]

    def reset(self) -> None:
        for p in self.parts:
            p.reset()

    def act(self, state: WideAreaState) -> np.ndarray:
        return np.concatenate([p.act(state) for p in self.parts])
