"""Bus admittance matrix and branch stamps, in per unit on the system base.

Branches use the standard pi model: a line's charging ``b`` is split half to each end, a transformer with
complex ratio ``t = ratio * exp(j phase)`` on the from side has Y_ff = (y + jb/2)/|t|^2, Y_ft = -y/conj(t),
Y_tf = -y/t, Y_tt = y + jb/2 (MATPOWER's convention; b is usually zero). Negative r, x or b are accepted
(series compensation, star-point branches of three-winding equivalents): only a zero impedance is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wadc.case.schema import Case


@dataclass
class Branches:
    """Two-port admittances of every branch (lines first, then transformers), for stamping and flows."""

    names: list[str]
    f: np.ndarray  # from-bus index
    t: np.ndarray  # to-bus index
    yff: np.ndarray
    yft: np.ndarray
    ytf: np.ndarray
    ytt: np.ndarray
    in_service: np.ndarray  # bool

    def stamp(self, nbus: int, in_service: np.ndarray | None = None) -> np.ndarray:
        """Admittance matrix of the branches in service (``in_service`` overrides the case's status)."""
        Y = np.zeros((nbus, nbus), dtype=complex)
        for k in np.flatnonzero(self.in_service if in_service is None else in_service):
            i, j = self.f[k], self.t[k]
            Y[i, i] += self.yff[k]
            Y[i, j] += self.yft[k]
            Y[j, i] += self.ytf[k]
            Y[j, j] += self.ytt[k]
        return Y

    def stamp_csr(self, nbus: int, in_service: np.ndarray | None = None, diag: np.ndarray | None = None) -> tuple:
        """The same matrix plus ``diag`` per-bus admittances as a CSR triple (indptr, indices, data), with
        every branch's entries and the whole diagonal present (zero when out of service): one pattern for
        every switching state. Built without scipy (its import is most of a short run's start-up)."""
        on = self.in_service if in_service is None else in_service
        m = np.where(on, 1.0, 0.0)
        rows = np.concatenate([self.f, self.f, self.t, self.t, np.arange(nbus)])
        cols = np.concatenate([self.f, self.t, self.f, self.t, np.arange(nbus)])
        vals = np.concatenate([self.yff * m, self.yft * m, self.ytf * m, self.ytt * m,
                               np.zeros(nbus, dtype=complex) if diag is None else diag]).astype(complex)
        return csr_triple(nbus, rows, cols, vals)

    def stamp_sparse(self, nbus: int, in_service: np.ndarray | None = None, diag: np.ndarray | None = None):
        """:meth:`stamp_csr` as a scipy CSR matrix."""
        import scipy.sparse as sp
        return sp.csr_matrix(self.stamp_csr(nbus, in_service, diag)[::-1], shape=(nbus, nbus))

    def flows(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Complex power leaving each end, S_from and S_to (pu, system base); V may be (nbus,) or (nt, nbus)."""
        Vf = V[..., self.f]
        Vt = V[..., self.t]
        If = self.yff * Vf + self.yft * Vt
        It = self.ytf * Vf + self.ytt * Vt
        on = self.in_service
        return Vf * np.conj(If) * on, Vt * np.conj(It) * on

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no branch named '{name}'; branches: {', '.join(self.names)}") from None


def build_branches(case: Case) -> Branches:
    bidx = case.bus_index()
    names, f, t, yff, yft, ytf, ytt, on = [], [], [], [], [], [], [], []
    for k, ln in enumerate(case.line):
        y = ln.circuits / complex(ln.r, ln.x)
        bc = 0.5j * ln.b * ln.circuits
        names.append(ln.id or f"line{k + 1}:{ln.from_bus}-{ln.to_bus}")
        f.append(bidx[ln.from_bus])
        t.append(bidx[ln.to_bus])
        yff.append(y + bc)
        yft.append(-y)
        ytf.append(-y)
        ytt.append(y + bc)
        on.append(ln.in_service)
    sbase = case.system.base_mva
    for k, tr in enumerate(case.transformer):
        scale = sbase / (tr.mva_base or sbase)
        y = 1.0 / (complex(tr.r, tr.x) * scale)
        bc = 0.5j * tr.b
        tap = tr.ratio * np.exp(1j * np.deg2rad(tr.phase_deg))
        names.append(tr.id or f"xfmr{k + 1}:{tr.from_bus}-{tr.to_bus}")
        f.append(bidx[tr.from_bus])
        t.append(bidx[tr.to_bus])
        yff.append((y + bc) / abs(tap) ** 2)
        yft.append(-y / np.conj(tap))
        ytf.append(-y / tap)
        ytt.append(y + bc)
        on.append(tr.in_service)
    return Branches(names, np.array(f, dtype=np.int64), np.array(t, dtype=np.int64),
                    np.array(yff, dtype=complex), np.array(yft, dtype=complex),
                    np.array(ytf, dtype=complex), np.array(ytt, dtype=complex), np.array(on, dtype=bool))


def shunt_admittance(case: Case) -> np.ndarray:
    """Fixed shunts as admittances at each bus (pu, system base)."""
    bidx = case.bus_index()
    ysh = np.zeros(len(case.bus), dtype=complex)
    for sh in case.shunt:
        ysh[bidx[sh.bus]] += complex(sh.g_mw, sh.b_mvar) / case.system.base_mva
    return ysh


def build_ybus(case: Case) -> np.ndarray:
    """Network admittance matrix: branches and fixed shunts (loads and machines excluded)."""
    Y = build_branches(case).stamp(len(case.bus))
    Y[np.diag_indices_from(Y)] += shunt_admittance(case)
    return Y


def csr_triple(n: int, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray) -> tuple:
    """(indptr, indices, data) of the n x n matrix with ``vals`` at (rows, cols): columns sorted, duplicates
    summed one after the other in the order given, as scipy's csr_matrix + sum_duplicates sum them when no
    row holds more than 16 entries (its sort of a row is then an insertion sort, stable). Longer rows: scipy's
    own construction, whose sort does not keep the order of duplicates (a sum in another order differs in
    rounding; the network's numbers stay what they were)."""
    if rows.size and np.bincount(rows, minlength=n).max() > 16:
        import scipy.sparse as sp
        Y = sp.csr_matrix((vals, (rows, cols)), shape=(n, n), dtype=complex)
        Y.sum_duplicates()
        Y.sort_indices()
        return Y.indptr.astype(np.int64), Y.indices.astype(np.int64), Y.data.astype(complex)
    order = np.lexsort((cols, rows))                  # stable: duplicates keep their order
    r, c, v = rows[order], cols[order], vals[order]
    first = np.ones(r.size, dtype=bool)
    first[1:] = (r[1:] != r[:-1]) | (c[1:] != c[:-1])
    seg = np.cumsum(first) - 1
    data = v[first].copy()
    np.add.at(data, seg[~first], v[~first])           # unbuffered, in order: x = v0; x += v1; ...
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(r[first], minlength=n), out=indptr[1:])
    return indptr, c[first].astype(np.int64), data


def build_ybus_csr(case: Case) -> tuple:
    """:func:`build_ybus` as a CSR triple (indptr, indices, data)."""
    return build_branches(case).stamp_csr(len(case.bus), diag=shunt_admittance(case))


def build_ybus_sparse(case: Case):
    """:func:`build_ybus` as a scipy CSR matrix."""
    return build_branches(case).stamp_sparse(len(case.bus), diag=shunt_admittance(case))
