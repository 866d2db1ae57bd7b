"""Newton-Raphson power flow in polar coordinates (slack, PV and PQ buses, optional reactive limits).

Sparse (admittance matrix, Jacobian, LU) for large networks: the 2,224-bus GB network solves in well under a
second. Up to ``DENSE_MAX_BUSES`` buses the same Newton method runs on dense numpy arrays: no scipy import,
which costs more than the whole power flow of a small case (docs/benchmarks.md).

Loads are constant power here; their voltage dependence only matters in dynamics, where each load is
converted to its ZIP form at the solved voltage.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from wadc.case.schema import Case
from wadc.errors import CaseError, PowerFlowError
from wadc.network.ybus import build_ybus_csr, build_ybus_sparse

SLACK, PV, PQ = 0, 1, 2
#: networks up to this size solve on dense arrays (the Jacobian of 200 buses: 400 x 400, a few ms)
DENSE_MAX_BUSES = 200


@dataclass
class PowerFlowResult:
    V: np.ndarray              # complex bus voltages, pu
    bus_ids: list[int]
    bus_type: np.ndarray       # SLACK / PV / PQ after any Q-limit switching
    gen_p: np.ndarray          # generator P, pu on system base, in case.generator order
    gen_q: np.ndarray
    load_p: np.ndarray         # load P and Q at the solution, pu system base
    load_q: np.ndarray
    iterations: int
    max_mismatch: float
    base_mva: float

    @property
    def vm(self) -> np.ndarray:
        return np.abs(self.V)

    @property
    def va_deg(self) -> np.ndarray:
        return np.rad2deg(np.angle(self.V))

    def bus_table(self):
        import pandas as pd
        return pd.DataFrame({"bus": self.bus_ids, "v_pu": self.vm, "angle_deg": self.va_deg}).set_index("bus")


def bus_type_names(case: Case, result: PowerFlowResult) -> list[str]:
    """Each bus's role in the solution: "slack", "PV", "PQ", or "PQ (Q limit)" for a generator bus that
    reached a reactive limit and was switched to PQ."""
    gen_buses = {case.bus_index()[g.bus] for g in case.generator}
    names = {SLACK: "slack", PV: "PV", PQ: "PQ"}
    return [("PQ (Q limit)" if k == PQ and i in gen_buses else names[int(k)]) for i, k in enumerate(result.bus_type)]


def _jacobian(Y, V: np.ndarray):
    """dS/dVa and dS/dVm (MATPOWER's dSbus_dV): dense if Y is, else sparse (Y a scipy CSR matrix)."""
    Ibus = Y @ V
    if isinstance(Y, np.ndarray):
        dS_dVa = 1j * V[:, None] * (np.diag(Ibus) - Y * V[None, :]).conj()
        Vn = V / np.abs(V)
        return dS_dVa, V[:, None] * (Y * Vn[None, :]).conj() + np.diag(Ibus.conj() * Vn)
    import scipy.sparse as sp
    diagV = sp.diags(V)
    diagI = sp.diags(Ibus)
    diagVn = sp.diags(V / np.abs(V))
    dS_dVa = 1j * diagV @ (diagI - Y @ diagV).conj()
    dS_dVm = diagV @ (Y @ diagVn).conj() + diagI.conj() @ diagVn
    return dS_dVa.tocsr(), dS_dVm.tocsr()


def solve_power_flow(case: Case, tol: float = 1e-10, max_iter: int = 30,
                     enforce_q_limits: bool = True, injections: np.ndarray | None = None) -> PowerFlowResult:
    """Solve the case's power flow; raises :class:`PowerFlowError` on non-convergence.

    ``injections``: extra complex power injected at each bus (pu system base), e.g. wind farms whose
    output follows from their wind speed. A case with wind farms needs them: the network alone does not know
    a farm's output (``wadc.sim.system.case_power_flow`` finds it from the farm's model).
    """
    if case.wind_farm and injections is None:
        raise CaseError(case.source, [f"wind_farm {', '.join(f.id for f in case.wind_farm)}: a farm's output "
                                      f"follows from its model at its wind speed, which the network power flow "
                                      f"does not have; solve with wadc.sim.system.case_power_flow(case) (what "
                                      f"'wadc pf' and the simulator use), or pass the farms' injections"])
    bidx = case.bus_index()
    nb = len(case.bus)
    sbase = case.system.base_mva
    if nb <= DENSE_MAX_BUSES:
        yp, yj, yx = build_ybus_csr(case)
        Y = np.zeros((nb, nb), dtype=complex)
        Y[np.repeat(np.arange(nb), np.diff(yp)), yj] = yx
    else:
        Y = build_ybus_sparse(case)

    btype = np.full(nb, PQ)
    vset = np.array([b.v0 for b in case.bus])
    Pg = np.zeros(nb)
    gens_at: dict[int, list[int]] = {}
    for g_i, g in enumerate(case.generator):
        k = bidx[g.bus]
        gens_at.setdefault(k, []).append(g_i)
        if btype[k] != PQ and not np.isclose(vset[k], g.v_set):
            raise CaseError(case.source, [f"generator {g.id}, field 'v_set': {g.v_set} disagrees with "
                                          f"another generator on bus {g.bus} ({vset[k]})"])
        vset[k] = g.v_set
        btype[k] = SLACK if g.slack else (btype[k] if btype[k] == SLACK else PV)
        if not g.slack:
            Pg[k] += g.p_mw / sbase
    Pd = np.zeros(nb)
    Qd = np.zeros(nb)
    if injections is not None:
        Pd -= injections.real
        Qd -= injections.imag
    for ld in case.load:
        Pd[bidx[ld.bus]] += ld.p_mw / sbase
        Qd[bidx[ld.bus]] += ld.q_mvar / sbase

    qmin = np.full(nb, -np.inf)
    qmax = np.full(nb, np.inf)
    for k, gl in gens_at.items():
        if all(case.generator[g].q_min_mvar is not None for g in gl):
            qmin[k] = sum(case.generator[g].q_min_mvar for g in gl) / sbase
        if all(case.generator[g].q_max_mvar is not None for g in gl):
            qmax[k] = sum(case.generator[g].q_max_mvar for g in gl) / sbase

    va0 = np.deg2rad([b.angle0_deg for b in case.bus])
    V = vset * np.exp(1j * va0)
    Qspec = -Qd.copy()
    total_iter = 0
    for _outer in range(nb + 1):
        V, it, worst, worst_k = _newton(Y, V, btype, Pg - Pd, Qspec, tol, max_iter)
        total_iter += it
        if worst > tol:
            # legal but unusual data a non-convergence may come from (series compensation has negative x)
            odd = [br.id or f"{br.from_bus}-{br.to_bus}" for br in (*case.line, *case.transformer) if br.r < 0]
            note = f" (branches with negative resistance: {', '.join(odd[:5])})" if odd else ""
            raise PowerFlowError("power flow did not converge", total_iter, worst,
                                 f"bus {case.bus[worst_k].id}{note}")
        if not enforce_q_limits:
            break
        S = V * np.conj(Y @ V)
        Qg = S.imag + Qd
        switched = False
        for k in np.flatnonzero(btype == PV):
            if Qg[k] > qmax[k] + 1e-9 or Qg[k] < qmin[k] - 1e-9:
                btype[k] = PQ
                Qspec[k] = (qmax[k] if Qg[k] > qmax[k] else qmin[k]) - Qd[k]
                switched = True
        if not switched:
            break

    S = V * np.conj(Y @ V)
    Sg_bus = S + Pd + 1j * Qd
    gen_p = np.zeros(len(case.generator))
    gen_q = np.zeros(len(case.generator))
    for k, gl in gens_at.items():
        share = np.array([case.generator[g].mva_base for g in gl])
        share = share / share.sum()
        # several generators holding one voltage: the solution fixes only their sum. A split given per
        # generator (another engine's power flow) is kept, its difference to the solved sum shared by rating
        given = [case.generator[g].q_split_mvar for g in gl]
        if any(q is not None for q in given) and any(q is None for q in given):
            raise CaseError(case.source, [f"bus {case.bus[k].id}, field 'q_split_mvar': given for generators "
                                          f"{[case.generator[g].id for g, q in zip(gl, given) if q is not None]}"
                                          f" but not for {[case.generator[g].id for g, q in zip(gl, given) if q is None]}"
                                          f"; give it for all generators of the bus or none"])
        q_given = np.array([q / sbase for q in given]) if given[0] is not None else np.zeros(len(gl))
        q_bus = q_given + (Sg_bus[k].imag - q_given.sum()) * share
        for g, s, q in zip(gl, share, q_bus):
            gen = case.generator[g]
            gen_p[g] = Sg_bus[k].real * s if btype[k] == SLACK else gen.p_mw / sbase
            gen_q[g] = q
    return PowerFlowResult(V=V, bus_ids=[b.id for b in case.bus], bus_type=btype, gen_p=gen_p, gen_q=gen_q,
                           load_p=Pd, load_q=Qd, iterations=total_iter,
                           max_mismatch=float(np.max(np.abs(_mismatch(Y, V, btype, Pg - Pd, Qspec)), initial=0.0)),
                           base_mva=sbase)


def _mismatch(Y, V, btype, Pspec, Qspec):
    S = V * np.conj(Y @ V)
    pv_pq = np.flatnonzero(btype != SLACK)
    pq = np.flatnonzero(btype == PQ)
    return np.concatenate([S.real[pv_pq] - Pspec[pv_pq], S.imag[pq] - Qspec[pq]])


def _step(dVa, dVm, pv_pq, pq, F):
    """The Newton update of [va(pv, pq); vm(pq)], or None if the Jacobian is singular."""
    if isinstance(dVa, np.ndarray):
        J = np.block([[dVa.real[np.ix_(pv_pq, pv_pq)], dVm.real[np.ix_(pv_pq, pq)]],
                      [dVa.imag[np.ix_(pq, pv_pq)], dVm.imag[np.ix_(pq, pq)]]])
        try:
            return np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            return None
    import scipy.sparse as sp
    from scipy.sparse.linalg import MatrixRankWarning, spsolve
    J = sp.bmat([[dVa.real[pv_pq][:, pv_pq], dVm.real[pv_pq][:, pq]],
                 [dVa.imag[pq][:, pv_pq], dVm.imag[pq][:, pq]]], format="csc")
    with warnings.catch_warnings():
        warnings.simplefilter("error", MatrixRankWarning)
        try:
            return spsolve(J, -F)
        except (MatrixRankWarning, RuntimeError):
            return None


def _newton(Y, V, btype, Pspec, Qspec, tol, max_iter):
    pv_pq = np.flatnonzero(btype != SLACK)
    pq = np.flatnonzero(btype == PQ)
    va = np.angle(V)
    vm = np.abs(V)
    rows = np.concatenate([pv_pq, pq])
    it = 0
    for it in range(max_iter + 1):
        F = _mismatch(Y, V, btype, Pspec, Qspec)
        worst_i = int(np.argmax(np.abs(F))) if F.size else 0
        worst = float(abs(F[worst_i])) if F.size else 0.0
        if worst < tol or it == max_iter or not np.isfinite(worst):
            return V, it, worst, int(rows[worst_i]) if F.size else 0
        dx = _step(*_jacobian(Y, V), pv_pq, pq, F)
        if dx is None or not np.all(np.isfinite(dx)):
            return V, it, worst, int(rows[worst_i])
        va[pv_pq] += dx[:pv_pq.size]
        vm[pq] += dx[pv_pq.size:]
        V = vm * np.exp(1j * va)
    return V, it, worst, int(rows[worst_i])
