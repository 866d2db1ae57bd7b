"""The transient energy function of the paper (eqs. 9-13), from trajectories of measurable quantities.

Per machine i (system base, M_i = 2 H_i S_i / S_b, omega~ = omega - omega_COI, eqs. 6-8):

    KE_i = 1/2 M_i wb omega~_i^2
    PE   = -sum_i int (Pm_i - Pe_i) wb omega~_i dt          (the integral of eq. 9 along the trajectory)
    FE_i = 1/2 (S_i/S_b) (E'q_i - E'q_i(0))^2 / (xd_i - x'd_i)
    V_G  = sum KE + PE + sum FE

and per wind farm j, seen as a negative load (eqs. 12-13), with omega~_j its terminal frequency against
the COI and E_j its voltage magnitude:

    dV_w/dt = -sum_j [dP_j wb omega~_j + dQ_j Edot_j / E_j],   dP, dQ from their values at t = 0

With constant mechanical power and no damping, d(KE + PE)/dt = 0 exactly along any trajectory (the
COI term drops out since sum M_i omega~_i = 0); damping D (omega - 1) makes it decrease.

:func:`energy_from_results` ("actual") reads a simulation; :func:`energy_from_measurements`
("estimated") uses only what the PMUs report: speeds, electrical powers and the farm's frequency,
voltage, P and Q, with Pm taken constant at its pre-disturbance value and no field term (E'q is not
measured). One routine serves both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class EnergyTrace:
    t: np.ndarray
    kinetic: np.ndarray
    potential: np.ndarray
    field: np.ndarray
    wind: np.ndarray

    @property
    def V_G(self) -> np.ndarray:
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


def _cumtrapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(y)
    dt = np.diff(t)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)
    return out


def energy(t: np.ndarray, M: np.ndarray, omega: np.ndarray, pm: np.ndarray, pe: np.ndarray, wb: float,
           e1q: np.ndarray | None = None, field_coeff: np.ndarray | None = None,
           farm_f: np.ndarray | None = None, farm_v: np.ndarray | None = None,
           farm_p: np.ndarray | None = None, farm_q: np.ndarray | None = None) -> EnergyTrace:
    """Energy terms from trajectories (rows = time; machine and farm quantities on the system base)."""
    coi = omega @ M / M.sum()
    w = omega - coi[:, None]
    kinetic = 0.5 * wb * (w ** 2) @ M
    potential = -_cumtrapz(np.sum((pm - pe) * wb * w, axis=1), t)
    field = np.zeros_like(t)
    if e1q is not None and field_coeff is not None:
        field = 0.5 * ((e1q - e1q[0]) ** 2) @ field_coeff
    wind = np.zeros_like(t)
    if farm_f is not None and farm_f.size:
        lnE = np.log(np.maximum(farm_v, 1e-6))
        dlnE = np.stack([_derivative(t, lnE[:, j]) for j in range(farm_v.shape[1])], axis=1)
        rate = -np.sum((farm_p - farm_p[0]) * wb * (farm_f - coi[:, None]) + (farm_q - farm_q[0]) * dlnE, axis=1)
        wind = _cumtrapz(rate, t)
    return EnergyTrace(t, kinetic, potential, field, wind)


def energy_from_results(res) -> EnergyTrace:
    """The "actual" energy function of a simulation (full simulator state)."""
    s = res.system
    gens = {g.id: g for g in s.case.generator}
    machines = [i for i in s.instances if i.model.role == "machine"]
    ratio = np.array([gens[m.name].mva_base / s.base_mva for m in machines])
    M = np.array([2 * m.values["H"] for m in machines]) * ratio
    omega = np.column_stack([res[f"{m.name}.omega"] for m in machines])
    pm = np.column_stack([res.W[:, m.inputs["tm"]] for m in machines]) * ratio
    # air-gap power (Te): the swing equation's own term, so that the balance is exact
    pe = np.column_stack([res[f"{m.name}.Te"] for m in machines]) * ratio
    rou = [k for k, m in enumerate(machines) if m.model.name == "GENROU"]
    e1q = coeff = None
    if rou:
        e1q = np.column_stack([res[f"{machines[k].name}.e1q"] for k in rou])
        coeff = np.array([ratio[k] / (machines[k].values["xd"] - machines[k].values["xd1"]) for k in rou])
    farms = s.case.wind_farm
    kw = {}
    if farms:
        fr = np.array([f.mva_base / s.base_mva for f in farms])
        kw = dict(farm_f=np.column_stack([res[f"{f.id}.f"] for f in farms]),
                  farm_v=np.column_stack([res[f"{f.id}.vt"] for f in farms]),
                  farm_p=np.column_stack([res[f"{f.id}.P"] for f in farms]) * fr,
                  farm_q=np.column_stack([res[f"{f.id}.Q"] for f in farms]) * fr)
    return energy(res.t, M, omega, pm, pe, 2 * math.pi * s.frequency_hz, e1q, coeff, **kw)


def energy_from_measurements(t: np.ndarray, frames: dict[str, np.ndarray], machines: list[str], M: np.ndarray,
                             machine_base: np.ndarray, farms: list[str] = (), farm_base: np.ndarray | None = None,
                             farm_buses: list[int] = (), frequency_hz: float = 60.0) -> EnergyTrace:
    """The "estimated" energy function from PMU channels (arrays over the frames received).

    ``frames`` maps channel names ('G1.omega', 'G1.Pe', 'WF.f', 'bus14.v', 'WF.P', 'WF.Q') to arrays.
    ``M`` in the same unit as :func:`energy` expects (system base, s); powers converted with the bases.
    """
    have = np.isfinite(frames[f"{machines[0]}.omega"])       # instants before the first frame carry NaN
    t = t[have]
    frames = {k: v[have] for k, v in frames.items()}
    omega = np.column_stack([frames[f"{m}.omega"] for m in machines])
    pe = np.column_stack([frames[f"{m}.Pe"] for m in machines]) * machine_base
    pm = np.broadcast_to(pe[0], pe.shape)
    kw = {}
    if farms:
        kw = dict(farm_f=np.column_stack([frames[f"{f}.f"] for f in farms]),
                  farm_v=np.column_stack([frames[f"bus{b}.v"] for b in farm_buses]),
                  farm_p=np.column_stack([frames[f"{f}.P"] for f in farms]) * farm_base,
                  farm_q=np.column_stack([frames[f"{f}.Q"] for f in farms]) * farm_base)
    return energy(t, M, omega, pm, pe, 2 * math.pi * frequency_hz, **kw)
