"""A structure-preserving transient energy function, evaluated from the state at each instant.

The function (Bergen and Hill 1981; Narasimhamurthi and Musavi 1984; Padiyar and Sastry 1987; Pai, *Energy
Function Analysis for Power System Stability*, 1989) lives on the network with its buses kept and
every machine's internal node added. Nodes n carry phasors U_n e^{j theta_n}; Y = G + jB is the admittance
of branches, fixed shunts and, between each internal node and its terminal bus, the machine's internal
impedance. Angles are referred to the centre of inertia (COI) of the machines' internal nodes,
theta~_n = theta_n - sum_i M_i theta_i / M_T, and every term is a difference from the equilibrium s the
function is referenced to (the pre-disturbance operating point, so V(s) = 0):

    V      = KE + PE + FE + V_w                                              (pu on S_b times s)
    KE     = 1/2 sum_i M_i omega~_i^2                     M_i = 2 H_i S_i / S_b, omega~ = omega - omega_COI
    wb PE  = - sum_i Pm_i^s (theta~_i - theta~_i^s)                          mechanical work (internal nodes)
             - sum_i Q_i^s ln(U_i / U_i^s)                                   internal EMF magnitude
             - 1/2 sum_{n,m} B_nm (U_n U_m cos theta_nm - s)                  branches, shunts, machine reactances
             + int_s (sum_n Pg_n dtheta~_n + Qg_n dU_n / U_n)                 conductances (path term, see below)
             + sum_loads [int P_L(V) dtheta~_k + int_{V^s}^{V} Q_L(x)/x dx]    ZIP loads
    wb FE  = 1/2 sum_i (S_i/S_b) (E'q_i - E'q_i^s)^2 / (x_di - x'_di)       the field energy of eq. 9 (GENROU)
    wb V_w = - sum_j [P_wj^s (theta~_j - theta~_j^s) + Q_wj^s ln(V_j / V_j^s)]   farm as a negative load (eq. 12)

with Pg_n + j Qg_n = U_n sum_m G_nm U_m e^{j theta_nm}. Along undamped motion of classical machines on a
lossless network with constant-power active loads, dV/dt = 0 exactly: the gradient of PE in each bus
angle and voltage is that bus's power mismatch (zero: the network is algebraic), in each internal-node
angle it is Pe_i - Pm_i = -M_i domega_i/dt, which KE returns. Damping, exciters, governors and the farm's
controls are inputs that change V: e.g. a deviation (dP_w, dQ_w) of the farm's injection from its
equilibrium adds dP_w omega~_j + dQ_w Vdot_j / (wb V_j) to dV/dt (eq. 13, the farm seen as a negative
load; omega~_j the farm bus's frequency against the COI, pu); a damping torque D (omega - 1) removes
D omega~ (omega - 1).

Choices and approximations (what makes the function exact, and where it is not):

- Machines are the simulator's Norton sources: GENCLS a constant EMF behind ra + j x'd, GENROU the
  subtransient EMF E'' = (psi''_d - j psi''_q) e^{j delta} behind ra + j x''d (x''d = x''q). The mechanical
  work uses the angle of that internal node (where the air-gap power Te crosses into the network), so
  the mismatch with the rotor angle costs (Te - Pm)(dphi - ddelta)/dt, second order. The internal EMF
  magnitude of a GENROU varies; its term holds that node's reactive output at Q_i^s (the constant-Q
  form of the load terms), which makes s stationary, and the field energy of eq. 9 is added as the paper
  does; GENROU is not a gradient system, so V is a Lyapunov-type measure there, not a conserved quantity.
- Mechanical power and the farm's injection are held at their equilibrium values: a governor moving Pm
  or a controller moving the farm's P and Q changes V through dV/dt, as an input should.
- Transfer and shunt conductances (line r, machine ra, constant-impedance active loads) have no exact
  path-independent term. Their work is taken along the straight line in (theta~, U) from s to the present
  state (the linear-trajectory approximation of Uyemura et al. 1972 and Athay, Podmore and Virmani 1979),
  by 6-point Gauss-Legendre quadrature: a function of the state, exact when G = 0.
- ZIP loads P = P0 [z (V/V0)^2 + i V/V0 + p]: the reactive terms are exact functions of V
  (z (V^2 - V^s^2)/(2 V0^2), i (V - V^s)/V0, p ln(V/V^s)); the active term is exact for the constant-power
  share, the voltage-dependent shares (z, i) take the same straight-line path. Below a load's ``vthr`` the
  simulator turns P and I shares into impedance (faulted networks only); the function does not.
- The network is the case's as built (all branches in service): for a self-clearing fault or a line
  tripped and reclosed that is the post-disturbance network. During a fault V is not a conserved measure.
- Phase-shifting transformers would make B non-symmetric; its symmetric part is used.

"Actual" (:func:`energy_from_results`) takes internal EMFs, rotor speeds, E'q and every bus voltage from
the simulator. "Estimated" (:class:`EnergyEstimator`) takes only PMU channels: voltage phasors
(``bus<ID>.v``, ``bus<ID>.angle``) at the buses that carry PMUs, and each machine's speed and terminal P, Q
(``G1.omega``, ``G1.Pe``, ``G1.Qe``), plus the network model an operator has (branch and shunt data, load
data, machine reactances and inertias, the pre-disturbance power flow). Internal EMFs follow from terminal
quantities, E = V + (ra + j x) conj(S / V); voltages at buses without a PMU are reconstructed from the PMU
buses through the network (loads of the case model, solved by a few fixed-point sweeps from their
impedance equivalents). Default placement: every generator terminal bus and the wind farm's bus, the
smallest set that sees every source's injection, so that all other buses (no sources) follow from the
network equations. E'q is not measurable, so the estimate has no field term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from wadc._jit import njit

from wadc.models.loads import ZIPLOAD
from wadc.models.machines import GENCLS

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(6)
_GAUSS_X = 0.5 * (_GAUSS_X + 1.0)          # on [0, 1]
_GAUSS_W = 0.5 * _GAUSS_W
_SWEEPS = 5             # fixed-point sweeps of the load model in the reconstruction (contraction ~0.1 each)


@dataclass
class EnergyTerms:
    """The energy function at one instant (pu on the system base times s)."""

    kinetic: float
    potential: float
    field: float
    wind: float

    @property
    def total(self) -> float:
        return self.kinetic + self.potential + self.field + self.wind


@dataclass
class EnergyTrace:
    t: np.ndarray
    kinetic: np.ndarray
    potential: np.ndarray
    field: np.ndarray
    wind: np.ndarray

    @property
    def V_G(self) -> np.ndarray:
        """The synchronous machines' part (eq. 9): kinetic, potential and field energy."""
        return self.kinetic + self.potential + self.field

    @property
    def total(self) -> np.ndarray:
        return self.V_G + self.wind

    def rate(self) -> np.ndarray:
        """dV/dt (central differences on the recorded points)."""
        return _derivative(self.t, self.total)


def _derivative(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """dy/dt at every recorded point; an event time recorded twice is differentiated once."""
    keep = np.concatenate([[True], np.diff(t) > 1e-12])
    return np.interp(t, t[keep], np.gradient(y[keep], t[keep]))


class _EnergyFunction:
    """The formula of the module docstring on one system: network, machines, loads, farms, equilibrium."""

    def __init__(self, system):
        s = system
        self.wb = 2.0 * math.pi * s.frequency_hz
        gens = {g.id: g for g in s.case.generator}
        machines = [i for i in s.instances if i.model.role == "machine"]
        if not machines:
            raise ValueError(f"case {s.case.system.name}: the energy function needs at least one machine")
        self.machines = [m.name for m in machines]
        ng, nb = len(machines), s.nb
        self.ng, self.nb = ng, nb
        self.ratio = np.array([gens[m.name].mva_base / s.base_mva for m in machines])
        self.M = 2.0 * np.array([m.values["H"] for m in machines]) * self.ratio
        reactance = {"GENROU": "xd2", "GENCLS": "xd1"}
        for m in machines:
            if m.model.name not in reactance:
                raise ValueError(f"{m.name}: no internal-node form of machine model {m.model.name} in the "
                                 f"energy function (known: {', '.join(reactance)})")
        # internal impedance on the machine base (the Norton of sim/dae.py)
        self.z = np.array([complex(m.values.get("ra", 0.0), m.values[reactance[m.model.name]]) for m in machines])
        self.gen_bus = np.array([m.bus for m in machines])
        # GENCLS EMF magnitudes, set at initialisation (the actual function's internal nodes)
        self.emf_cls = {k: s.tables["GENCLS"][0][m.row, GENCLS.col("E")]
                        for k, m in enumerate(machines) if m.model.name == "GENCLS"}
        Y = np.zeros((ng + nb, ng + nb), dtype=complex)
        Y[ng:, ng:] = s.branches.stamp(nb) + np.diag(s.y_shunt)
        for i in range(ng):
            y, k = self.ratio[i] / self.z[i], ng + self.gen_bus[i]
            Y[i, i] += y
            Y[k, k] += y
            Y[i, k] -= y
            Y[k, i] -= y
        self.Y = Y
        self.B = 0.5 * (Y.imag + Y.imag.T)
        self.G = np.ascontiguousarray(Y.real)
        self.lossless = not np.any(self.G)
        # loads
        rows, bus = [], []
        if "ZIPLOAD" in s.tables:
            P, I = s.tables["ZIPLOAD"]
            for inst in (i for i in s.instances if i.model.role == "load"):
                rows.append(P[inst.row])
                bus.append(inst.bus)
        cols = [ZIPLOAD.col(k) for k in ("P0", "Q0", "V0", "pz", "pi", "pp", "qz", "qi", "qp")]
        self.load = np.array(rows)[:, cols] if rows else np.zeros((0, 9))
        self._ld = tuple(np.ascontiguousarray(c) for c in self.load.T)    # P0, Q0, V0, pz, pi, pp, qz, qi, qp
        self.load_node = ng + np.array(bus, dtype=np.int64)
        # field energy of the GENROU machines
        self.rou = [k for k, m in enumerate(machines) if m.model.name == "GENROU"]
        self.field_coeff = np.array([self.ratio[k] / (machines[k].values["xd"] - machines[k].values["xd1"])
                                     for k in self.rou])
        self.farm_node = ng + np.array([s.bus_position(f.bus) for f in s.case.wind_farm], dtype=int)
        self._farm = np.zeros(nb)
        self._farm[self.farm_node - ng] = 1.0
        self.Us = None

    # ---- pieces shared by the actual and the estimated function ---------------------------------------
    def load_power(self, V: np.ndarray) -> np.ndarray:
        """Complex power drawn by each load at bus voltage magnitudes V (..., nloads)."""
        P0, Q0, V0, pz, pi, pp, qz, qi, qp = self._ld
        r = V / V0
        return P0 * (pz * r * r + pi * r + pp) + 1j * Q0 * (qz * r * r + qi * r + qp)

    def coi_angles(self, U: np.ndarray) -> np.ndarray:
        """Node angles against the COI of the internal nodes; phasor ratios keep them free of wrapping."""
        rel = np.angle(U * np.conj(U[..., :1]))
        return rel - (rel[..., :self.ng] @ self.M / self.M.sum())[..., None]

    def set_equilibrium(self, Us: np.ndarray, e1q: np.ndarray | None = None) -> None:
        """Reference point: node phasors (internal nodes first) and, for the field term, E'q of the GENROUs."""
        Us = np.asarray(Us, dtype=complex)
        self.Us = Us
        self.th_s = self.coi_angles(Us)
        self.mag_s = np.abs(Us)
        S = Us * np.conj(self.Y @ Us)              # power leaving each node into the network
        self.pm_s = S[:self.ng].real               # = Te = Pm at equilibrium
        self.qint_s = S[:self.ng].imag
        # whatever a bus injects besides its loads at s: the farm, or zero (mismatch of the power flow)
        inj = S[self.ng:].copy()
        if self.load.size:
            np.add.at(inj, self.load_node - self.ng, self.load_power(self.mag_s[self.load_node]))
        self.inj_s = inj
        self.e1q_s = None if e1q is None else np.asarray(e1q, dtype=float)
        self._wb_s = 0.5 * np.real(np.conj(Us) @ (self.B @ Us))

    def evaluate(self, U: np.ndarray, omega: np.ndarray, e1q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Terms over time: U (nt, ng + nb) node phasors, omega (nt, ng) pu speeds, e1q (nt, n_GENROU)."""
        if self.Us is None:
            raise RuntimeError("energy function has no equilibrium reference: call set_equilibrium first")
        U = np.ascontiguousarray(np.atleast_2d(U), dtype=complex)
        omega = np.ascontiguousarray(np.atleast_2d(omega), dtype=float)
        out = _terms(U, omega, self.M, self.B, self.G, not self.lossless, self.th_s, self.mag_s, self.pm_s,
                     self.qint_s, self._wb_s, self.load_node, self.load, self.inj_s, self._farm,
                     _GAUSS_X, _GAUSS_W)
        kinetic, pot, wind = out[:, 0], out[:, 1], out[:, 2]
        field = np.zeros(U.shape[0])
        if e1q is not None and self.e1q_s is not None and self.rou:
            field = 0.5 * ((np.atleast_2d(e1q) - self.e1q_s) ** 2) @ self.field_coeff
        return {"kinetic": kinetic, "potential": pot / self.wb, "field": field / self.wb, "wind": wind / self.wb}


@njit(cache=True)
def _zip_work(row, Vs, V, dth):
    """int P_L dtheta + int Q_L / V dV of a ZIP load (row: P0, Q0, V0, pz, pi, pp, qz, qi, qp) from
    (theta^s, V^s) to (theta^s + dth, V) along the straight line: exact for the reactive terms (functions of
    V alone) and for constant power, the straight-line value for the voltage-dependent active shares."""
    P0, Q0, V0, pz, pi, pp, qz, qi, qp = row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8]
    d = V - Vs
    p_mean = pz * (Vs * Vs + Vs * d + d * d / 3.0) / V0 ** 2 + pi * (Vs + 0.5 * d) / V0 + pp
    return P0 * p_mean * dth + Q0 * (qz * (V * V - Vs * Vs) / (2.0 * V0 ** 2) + qi * d / V0 + qp * math.log(V / Vs))


@njit(cache=True)
def _terms(U, omega, M, B, G, lossy, th_s, mag_s, pm_s, qint_s, wb_s, load_node, load, inj_s, farm, gx, gw):
    """[kinetic, wb * potential, wb * wind] per row: the formula of the module docstring, compiled
    (one PMU frame costs microseconds, not the overhead of a hundred small array operations)."""
    nt, N = U.shape
    ng = M.size
    MT = M.sum()
    out = np.zeros((nt, 3))
    th = np.empty(N)
    mag = np.empty(N)
    for t in range(nt):
        wc = 0.0
        for i in range(ng):
            wc += M[i] * omega[t, i]
        wc /= MT
        ke = 0.0
        for i in range(ng):
            ke += 0.5 * M[i] * (omega[t, i] - wc) ** 2
        # angles against the first internal node (no wrapping), then against the COI
        ref = U[t, 0].conjugate()
        coi = 0.0
        for n in range(N):
            z = U[t, n] * ref
            th[n] = math.atan2(z.imag, z.real)
            mag[n] = abs(U[t, n])
        for i in range(ng):
            coi += M[i] * th[i]
        coi /= MT
        for n in range(N):
            th[n] -= coi + th_s[n]          # th now holds the change of the COI angle from s
        pot = wb_s
        for i in range(ng):
            pot -= pm_s[i] * th[i] + qint_s[i] * math.log(mag[i] / mag_s[i])
        for n in range(N):
            acc = 0.0
            for m in range(N):
                if B[n, m] != 0.0:
                    acc += B[n, m] * (U[t, n].conjugate() * U[t, m]).real
            pot -= 0.5 * acc
        if lossy:
            for q in range(gx.size):
                x = gx[q]
                acc = 0.0
                for n in range(N):
                    mn = mag_s[n] + x * (mag[n] - mag_s[n])
                    an = th_s[n] + x * th[n]
                    pg = 0.0
                    qg = 0.0
                    for m in range(N):
                        if G[n, m] != 0.0:
                            mm = mag_s[m] + x * (mag[m] - mag_s[m])
                            d = an - (th_s[m] + x * th[m])
                            pg += G[n, m] * mn * mm * math.cos(d)
                            qg += G[n, m] * mn * mm * math.sin(d)
                    acc += pg * th[n] + qg * (mag[n] - mag_s[n]) / mn
                pot += gw[q] * acc
        for l in range(load_node.size):
            k = load_node[l]
            pot += _zip_work(load[l], mag_s[k], mag[k], th[k])
        # constant injections at buses: the farms' go to the wind term (eq. 12), the rest (zero up to the
        # power-flow mismatch) to the potential energy
        wind = 0.0
        for b in range(N - ng):
            n = ng + b
            term = -(inj_s[b].real * th[n] + inj_s[b].imag * math.log(mag[n] / mag_s[n]))
            if farm[b] > 0.0:
                wind += term
            else:
                pot += term
        out[t, 0] = ke
        out[t, 1] = pot
        out[t, 2] = wind
    return out


@njit(cache=True)
def _reconstruct(Vk, k_idx, u_idx, Yuk, Yuu_inv, ld_bus, y_ld, load, sweeps, nb):
    """Bus voltages (nt, nb): PMU phasors where measured, elsewhere the network solution with the loads'
    characteristic, by fixed-point sweeps from their impedance equivalents at the power flow."""
    nt = Vk.shape[0]
    nu = u_idx.size
    V = np.zeros((nt, nb), dtype=np.complex128)
    rhs = np.empty(nu, dtype=np.complex128)
    inj = np.zeros(nb, dtype=np.complex128)
    for t in range(nt):
        for j in range(k_idx.size):
            V[t, k_idx[j]] = Vk[t, j]
        for sweep in range(sweeps + 1):
            for a in range(nu):
                acc = inj[u_idx[a]]
                for j in range(k_idx.size):
                    acc -= Yuk[a, j] * Vk[t, j]
                rhs[a] = acc
            for a in range(nu):
                acc = 0j
                for c in range(nu):
                    acc += Yuu_inv[a, c] * rhs[c]
                V[t, u_idx[a]] = acc
            # load current beyond its impedance equivalent, as an injection into its bus
            inj[:] = 0j
            for l in range(ld_bus.size):
                b = ld_bus[l]
                Vl = V[t, b]
                r = abs(Vl) / load[l, 2]
                S = complex(load[l, 0] * (load[l, 3] * r * r + load[l, 4] * r + load[l, 5]),
                            load[l, 1] * (load[l, 6] * r * r + load[l, 7] * r + load[l, 8]))
                inj[b] += y_ld[l] * Vl - (S / Vl).conjugate()
        inj[:] = 0j
    return V


def _internal_emf(fn: _EnergyFunction, names: list[str], get) -> tuple[np.ndarray, np.ndarray]:
    """Internal EMF phasors of the machines from the simulator's states, and E'q of the GENROUs."""
    E, e1q = [], []
    for k, name in enumerate(names):
        delta = get(f"{name}.delta")
        if k in fn.rou:
            E.append((get(f"{name}.psi2d") - 1j * get(f"{name}.psi2q")) * np.exp(1j * delta))
            e1q.append(get(f"{name}.e1q"))
        else:
            E.append(fn.emf_cls[k] * np.exp(1j * delta))
    return np.stack(E, axis=-1), (np.stack(e1q, axis=-1) if e1q else None)


def _actual_function(system) -> _EnergyFunction:
    fn = _EnergyFunction(system)

    def initial(name):
        if name in system.state_names:
            return system.x0[system.state_names.index(name)]
        return system.w0[system.signal_names.index(name)]
    E, e1q = _internal_emf(fn, fn.machines, initial)
    fn.set_equilibrium(np.concatenate([E, system.V0]), e1q)
    return fn


def energy_from_results(res) -> EnergyTrace:
    """The "actual" energy function of a simulation (full simulator state), at every recorded point."""
    fn = _actual_function(res.system)
    E, e1q = _internal_emf(fn, fn.machines, lambda n: res[n])
    U = np.concatenate([E, res.V], axis=1)
    omega = np.column_stack([res[f"{m}.omega"] for m in fn.machines])
    terms = fn.evaluate(U, omega, e1q)
    return EnergyTrace(res.t, terms["kinetic"], terms["potential"], terms["field"], terms["wind"])


class EnergyEstimator:
    """The "estimated" energy function, one PMU frame at a time (see the module docstring).

    ``pmu_buses``: bus ids that carry a PMU (voltage phasor); None = every generator terminal bus and
    every wind farm bus. They must include every bus with a machine or a farm (their injections are not
    otherwise known). ``channels`` lists the PMU channels needed (to pass as ``extra`` to
    :func:`wadc.measurements.pmu.wide_area_measurements`).
    """

    def __init__(self, system, pmu_buses: list[int] | None = None):
        fn = _EnergyFunction(system)
        self.fn = fn
        self.system = system
        case = system.case
        sources = {g.bus for g in case.generator} | {f.bus for f in case.wind_farm}
        if pmu_buses is None:
            pmu_buses = sorted(sources)
        pmu_buses = [int(b) for b in pmu_buses]
        known = set(system.bus_ids)
        bad = [b for b in pmu_buses if b not in known]
        if bad:
            raise ValueError(f"EnergyEstimator: pmu_buses {bad} are not buses of case {case.system.name}")
        missing = sorted(sources - set(pmu_buses))
        if missing:
            raise ValueError(f"EnergyEstimator: buses {missing} carry a machine or wind farm but no PMU; "
                             f"its injection cannot be reconstructed (pmu_buses must include every source bus)")
        if len(set(pmu_buses)) != len(pmu_buses):
            raise ValueError(f"EnergyEstimator: pmu_buses {pmu_buses} lists a bus twice")
        self.pmu_buses = pmu_buses
        self.channels = [f"bus{b}.{q}" for b in pmu_buses for q in ("v", "angle")]
        self.channels += [f"{m}.{q}" for m in fn.machines for q in ("omega", "Pe", "Qe")]
        # reconstruction of the other buses through the operator's network: branches, shunts and loads as
        # impedances at the power-flow voltages, corrected by the loads' own characteristic
        self._k = np.array([system.bus_position(b) for b in pmu_buses], dtype=np.int64)
        self._u = np.array([k for k in range(system.nb) if k not in set(self._k)], dtype=np.int64)
        Vpf = system.pf.V.astype(complex)
        Yr = system.branches.stamp(system.nb) + np.diag(system.y_shunt)
        self._ld_bus = fn.load_node - fn.ng
        self._y_ld = np.zeros(0, dtype=complex)
        if fn.load.size:
            y_ld = np.conj(fn.load_power(np.abs(Vpf[self._ld_bus]))) / np.abs(Vpf[self._ld_bus]) ** 2
            np.add.at(Yr, (self._ld_bus, self._ld_bus), y_ld)
            self._y_ld = y_ld
        self._Yuu_inv = np.linalg.inv(Yr[np.ix_(self._u, self._u)]) if self._u.size else np.zeros((0, 0), complex)
        self._Yuk = Yr[np.ix_(self._u, self._k)]
        self.reset()

    def _nodes(self, v: np.ndarray, ang: np.ndarray, pe: np.ndarray, qe: np.ndarray) -> np.ndarray:
        """Node phasors (nt, ng + nb) from PMU voltages at the PMU buses and machine terminal P, Q."""
        fn = self.fn
        Vk = v * np.exp(1j * ang)
        V = _reconstruct(np.ascontiguousarray(Vk), self._k, self._u, self._Yuk, self._Yuu_inv,
                         self._ld_bus, self._y_ld, fn.load, _SWEEPS, fn.nb)
        Vt = V[:, fn.gen_bus]
        I = np.conj((pe + 1j * qe) / Vt)             # machine base
        E = Vt + fn.z * I
        return np.concatenate([E, V], axis=1)

    def _split(self, X: np.ndarray) -> tuple:
        """Columns of X (nt, channels in the order of ``channels``): v, angle, omega, Pe, Qe."""
        nk = len(self.pmu_buses)
        G = X[:, 2 * nk:].reshape(X.shape[0], -1, 3)
        return X[:, 0:2 * nk:2], X[:, 1:2 * nk:2], G[:, :, 0], G[:, :, 1], G[:, :, 2]

    def _frame(self, raw) -> np.ndarray:
        self._check(raw)
        return np.array([[raw[c] for c in self.channels]], dtype=float)

    def reset(self, raw: dict[str, float] | None = None) -> None:
        """Reference the function to an equilibrium: the operator's power flow (raw None) or a
        pre-disturbance PMU frame."""
        s = self.system
        if raw is None:
            Vpf = s.pf.V.astype(complex)
            k = self._k
            v, ang = np.abs(Vpf[k])[None], np.angle(Vpf[k])[None]
            gpos = {g.id: j for j, g in enumerate(s.case.generator)}
            idx = [gpos[m] for m in self.fn.machines]
            pe = (s.pf.gen_p[idx] / self.fn.ratio)[None]
            qe = (s.pf.gen_q[idx] / self.fn.ratio)[None]
        else:
            v, ang, _, pe, qe = self._split(self._frame(raw))
        self.fn.set_equilibrium(self._nodes(v, ang, pe, qe)[0])

    def _check(self, raw) -> None:
        missing = [c for c in self.channels if c not in raw]
        if missing:
            raise KeyError(f"EnergyEstimator: PMU frame lacks channels {missing}; add estimator.channels to "
                           f"the measurements' extra channels")

    def evaluate(self, X: np.ndarray) -> dict[str, np.ndarray]:
        """Terms over rows of X (nt, channels in the order of ``channels``)."""
        v, ang, om, pe, qe = self._split(X)
        return self.fn.evaluate(self._nodes(v, ang, pe, qe), om)

    def __call__(self, raw: dict[str, float]) -> EnergyTerms:
        terms = self.evaluate(self._frame(raw))
        return EnergyTerms(**{k: float(v[0]) for k, v in terms.items()})


def energy_from_measurements(t: np.ndarray, frames: dict[str, np.ndarray], estimator: EnergyEstimator) -> EnergyTrace:
    """The estimated energy over a log of PMU frames (arrays over instants; instants before the first
    frame, NaN, are dropped)."""
    estimator._check(frames)
    t = np.asarray(t, dtype=float)
    X = np.column_stack([np.asarray(frames[c], dtype=float) for c in estimator.channels])
    have = np.all(np.isfinite(X), axis=1)
    terms = estimator.evaluate(X[have])
    return EnergyTrace(t[have], terms["kinetic"], terms["potential"], terms["field"], terms["wind"])


def agreement(actual: EnergyTrace, estimated: EnergyTrace, t_from: float) -> dict[str, float]:
    """How well an estimate follows the actual total energy from ``t_from`` on (e.g. fault clearing):
    Pearson correlation, and RMS error as a fraction of the actual peak |V|, at the estimate's instants."""
    sel = estimated.t > t_from + 1e-9
    if sel.sum() < 3:
        raise ValueError(f"energy agreement: fewer than 3 estimated points after t = {t_from} s")
    keep = np.concatenate([np.diff(actual.t) > 1e-12, [True]])    # an event time recorded twice: after it
    y = np.interp(estimated.t[sel], actual.t[keep], actual.total[keep])
    x = estimated.total[sel]
    peak = float(np.abs(y).max())
    corr = float(np.corrcoef(x, y)[0, 1]) if np.std(x) > 0 and np.std(y) > 0 else float("nan")
    return {"corr": corr, "rms_frac": float(np.sqrt(np.mean((x - y) ** 2)) / peak) if peak > 0 else float("nan")}
